"""Input freshness: a declared rate and maximum age per input.

Pure: the state of each input is carried from tick to tick. An input is
*alive* when its newest sample is younger than ``max_age_s`` and its
sequence number moved within that age (a frozen device repeating its last
sample with new stamps is caught by the sequence check); *rate_ok* when the
measured sample interval is within twice the declared one.
"""

from __future__ import annotations

from dataclasses import dataclass

RATE_EWMA_ALPHA = 0.2
RATE_TOLERANCE = 2.0  # measured interval may be this many times the declared one


@dataclass(frozen=True)
class InputSpec:
    name: str
    rate_hz: float
    max_age_s: float


@dataclass(frozen=True)
class InputHealth:
    """What the loop knows of one input after a tick."""

    last_seq: int | None = None
    last_change_ns: int | None = None
    last_rx_ns: int | None = None
    interval_s: float | None = None
    alive: bool = False
    rate_ok: bool = False
    age_s: float = float("inf")
    new_sample: bool = False
    errors: int = 0


def assess(spec: InputSpec, prev: InputHealth, seq: int | None, t_rx_ns: int | None,
           now_ns: int, error: bool = False) -> InputHealth:
    """Update one input's health from its newest sample (None if absent)."""
    errors = prev.errors + (1 if error else 0)
    if seq is None or t_rx_ns is None:
        age = (now_ns - prev.last_rx_ns) / 1e9 if prev.last_rx_ns is not None else float("inf")
        return InputHealth(prev.last_seq, prev.last_change_ns, prev.last_rx_ns, prev.interval_s,
                           alive=False, rate_ok=False, age_s=age, new_sample=False, errors=errors)
    new = seq != prev.last_seq
    change_ns = now_ns if new or prev.last_change_ns is None else prev.last_change_ns
    interval = prev.interval_s
    if new and prev.last_rx_ns is not None and t_rx_ns > prev.last_rx_ns:
        dt = (t_rx_ns - prev.last_rx_ns) / 1e9
        if prev.last_seq is not None and seq > prev.last_seq:
            dt /= seq - prev.last_seq  # several samples between two ticks
        interval = dt if interval is None else interval + RATE_EWMA_ALPHA * (dt - interval)
    age = max(0.0, (now_ns - t_rx_ns) / 1e9)
    stuck_s = (now_ns - change_ns) / 1e9
    alive = age <= spec.max_age_s and stuck_s <= spec.max_age_s
    rate_ok = alive and (interval is None or interval <= RATE_TOLERANCE / spec.rate_hz)
    return InputHealth(seq, change_ns, t_rx_ns, interval, alive, rate_ok, age, new, errors)
