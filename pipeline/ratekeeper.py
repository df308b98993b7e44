"""A fixed-rate loop on absolute monotonic deadlines.

Tick k is due at ``t0 + k * period``; the loop sleeps until that deadline
(never a fixed sleep), so jitter does not accumulate. A tick that ends after
the next deadline is an overrun: the missed deadlines are skipped (no burst
of catch-up ticks) and counted. Jitter is the lateness of each tick's start
against its deadline.
"""

from __future__ import annotations

from collections import deque

from drivers.clock import Clock

JITTER_WINDOW_TICKS = 3000  # the statistics cover the last 10 min at 5 Hz


class RateKeeper:
    """Keeps a loop at ``rate_hz`` on ``clock``.

    :ivar frame: ticks started so far.
    :ivar overruns: deadlines missed in total.
    :ivar consecutive_overruns: deadlines missed in a row (0 after an on-time tick); one
        hang over two deadlines counts two.
    :ivar lag_s: how late the current tick started, seconds.
    """

    def __init__(self, rate_hz: float, clock: Clock) -> None:
        if not rate_hz > 0:
            raise ValueError("rate_hz must be positive")
        self.clock = clock
        self.period_ns = int(round(1e9 / rate_hz))
        self.next_ns = clock.monotonic_ns()
        self.frame = 0
        self.overruns = 0
        self.consecutive_overruns = 0
        self.lag_s = 0.0
        self.jitter_s: deque[float] = deque(maxlen=JITTER_WINDOW_TICKS)

    @property
    def deadline_ns(self) -> int:
        """When the current tick was due."""
        return self.next_ns

    def start_tick(self) -> int:
        """Mark the start of a tick; returns the tick's scheduled time (ns)."""
        now = self.clock.monotonic_ns()
        self.lag_s = max(0.0, (now - self.next_ns) / 1e9)
        self.jitter_s.append(self.lag_s)
        self.frame += 1
        return self.next_ns

    def keep_time(self) -> bool:
        """End a tick: sleep to the next deadline. Returns True if the tick overran."""
        self.next_ns += self.period_ns
        now = self.clock.monotonic_ns()
        if now > self.next_ns:
            missed = (now - self.next_ns) // self.period_ns + 1
            self.overruns += int(missed)
            self.consecutive_overruns += int(missed)
            self.next_ns += int(missed) * self.period_ns
            # start the next tick now, late; its deadline is the missed one
            self.next_ns -= self.period_ns
            return True
        self.consecutive_overruns = 0
        self.clock.sleep_until(self.next_ns)
        return False

    def remaining_s(self) -> float:
        """Time left until the next deadline (negative when late)."""
        return (self.next_ns + self.period_ns - self.clock.monotonic_ns()) / 1e9

    def jitter_stats_ms(self) -> tuple[float, float, float]:
        """(p50, p99, max) start lateness over the window, milliseconds."""
        if not self.jitter_s:
            return 0.0, 0.0, 0.0
        xs = sorted(self.jitter_s)
        n = len(xs)

        def pct(p: float) -> float:
            return xs[min(n - 1, int(p * (n - 1) + 0.5))] * 1e3

        return pct(0.50), pct(0.99), xs[-1] * 1e3
