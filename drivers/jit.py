"""numba, when it is there: ``jit`` compiles with an on-disk cache, else it is a no-op.

``ROWPILOT_JIT=0`` turns compilation off (the numpy paths of perception are
then used, and the simulator's loops run as plain Python, slowly).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any, TypeVar, cast

F = TypeVar("F", bound=Callable[..., Any])

numba: Any
try:  # pragma: no cover - depends on the machine
    import numba

    ENABLED = os.environ.get("ROWPILOT_JIT", "1") != "0"
except ImportError:  # pragma: no cover
    numba = None
    ENABLED = False

__all__ = ["ENABLED", "FASTMATH", "jit", "jit_inline", "jit_parallel", "numba", "prange"]


#: fastmath without the no-NaN/no-inf assumptions (callers use finite sentinels);
#: "reassoc" lets sums be reordered and vectorised
FASTMATH = frozenset({"nsz", "arcp", "contract", "afn", "reassoc"})


def jit(fn: F, fastmath: bool = False) -> F:
    """numba.njit(cache=True, nogil=True) when enabled, else the function itself."""
    if numba is None or not ENABLED:
        return fn
    flags: Any = set(FASTMATH) if fastmath else False
    return cast(F, numba.njit(cache=True, nogil=True, error_model="numpy",
                              fastmath=flags)(fn))


def jit_inline(fn: F) -> F:
    """A small helper compiled into its callers (numba ``inline="always"``)."""
    if numba is None or not ENABLED:
        return fn
    return cast(F, numba.njit(inline="always", error_model="numpy")(fn))


def jit_parallel(fn: F, fastmath: bool = False) -> F:
    """As :func:`jit`, with ``parallel=True`` (``prange`` loops use every core)."""
    if numba is None or not ENABLED:
        return fn
    flags: Any = set(FASTMATH) if fastmath else False
    return cast(F, numba.njit(cache=True, nogil=True, parallel=True, error_model="numpy",
                              fastmath=flags)(fn))


#: numba.prange inside compiled code (numba needs the object itself), else range
prange: Callable[..., range] = numba.prange if numba is not None and ENABLED else range
