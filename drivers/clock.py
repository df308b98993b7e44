"""Clocks: the only source of time for drivers and the service.

Production code uses :class:`MonotonicClock`. The simulator injects its own
clock (``drivers.sim.world.SimClock``) so that a run is deterministic and
faster than real time. Wall-clock time is never used for control.
"""

from __future__ import annotations

import threading
import time
from typing import Protocol

NS_PER_S = 1_000_000_000


class Clock(Protocol):
    """Monotonic time in integer nanoseconds, and a way to wait for it."""

    def monotonic_ns(self) -> int:
        """Now, on a clock that never steps back."""
        ...

    def sleep_until(self, deadline_ns: int) -> None:
        """Return at ``deadline_ns`` or soon after, or early when woken."""
        ...

    def wake(self) -> None:
        """Make a pending :meth:`sleep_until` return now (signal handling)."""
        ...


class MonotonicClock:
    """``time.monotonic_ns`` with an interruptible sleep."""

    def __init__(self) -> None:
        self._event = threading.Event()

    def monotonic_ns(self) -> int:
        return time.monotonic_ns()

    def sleep_until(self, deadline_ns: int) -> None:
        remaining_s = (deadline_ns - time.monotonic_ns()) / 1e9
        if remaining_s > 0:
            self._event.wait(remaining_s)
        self._event.clear()

    def wake(self) -> None:
        self._event.set()


class ManualClock:
    """A clock that moves only when told to; sleeping jumps to the deadline.

    For unit tests of timing logic: no real sleeping at all.
    """

    def __init__(self, start_ns: int = 1_000_000_000) -> None:
        self.now_ns = start_ns
        self.woken = False

    def monotonic_ns(self) -> int:
        return self.now_ns

    def sleep_until(self, deadline_ns: int) -> None:
        if self.woken:
            self.woken = False
            return
        self.now_ns = max(self.now_ns, deadline_ns)

    def wake(self) -> None:
        self.woken = True

    def advance(self, dt_s: float) -> None:
        self.now_ns += int(round(dt_s * 1e9))
