"""One simulated clock for the world, the sensors, the VCU and the service.

Periodic tasks (physics and the VCU's inner loop at 100 Hz, the GNSS at
10 Hz, ...) are registered with their period and phase. ``sleep_until(t)``
runs every task due up to ``t`` in time order (ties in registration order),
then sets now to ``t``: the service's rate keeper sleeping to its next
deadline is what moves the world. A run is therefore a deterministic
function of the seed, and as fast as the machine can compute it; with
``realtime=True`` the clock also waits for the wall clock, as a daemon on the
simulated field would.
"""

from __future__ import annotations

import heapq
import itertools
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from drivers.clock import NS_PER_S

log = logging.getLogger(__name__)

#: a realtime clock this far behind the wall clock says so, and again each time its
#: lag doubles (the machine cannot keep up: matched camera frames, a loaded CPU), s
REALTIME_LAG_WARN_S = 1.0


@dataclass(order=True)
class _Task:
    due_ns: int
    order: int
    period_ns: int = field(compare=False)
    fn: Callable[[int], None] = field(compare=False)
    name: str = field(compare=False)
    active: bool = field(default=True, compare=False)


class SimClock:
    """A discrete-event clock implementing :class:`drivers.clock.Clock`."""

    def __init__(self, start_ns: int = 10 * NS_PER_S, realtime: bool = False,
                 wall_ns: Callable[[], int] = time.monotonic_ns) -> None:
        self.now_ns = start_ns
        self.realtime = realtime
        self._wall_ns = wall_ns
        #: realtime: the most the simulated clock fell behind the wall clock, s (the
        #: world waits for the service's computation, so nothing acts on old data; the
        #: run is only slower than real time)
        self.lag_s = 0.0
        self._lag_warn_s = REALTIME_LAG_WARN_S
        #: (due, order, task): tuples compare faster than the dataclass (same order)
        self._heap: list[tuple[int, int, _Task]] = []
        self._order = itertools.count()
        self._woken = threading.Event()
        #: realtime: the wall and simulated clocks at the first advance (the run's start,
        #: after its set-up), which the simulated clock then keeps pace with
        self._wall0: int | None = None
        self._sim0 = start_ns
        self.running_task: str | None = None

    def monotonic_ns(self) -> int:
        return self.now_ns

    def every(self, period_s: float, fn: Callable[[int], None], name: str = "",
              phase_s: float = 0.0) -> _Task:
        """Run ``fn(now_ns)`` every ``period_s``, first at now + ``phase_s``."""
        t = _Task(self.now_ns + int(round(phase_s * NS_PER_S)), next(self._order),
                  int(round(period_s * NS_PER_S)), fn, name or getattr(fn, "__name__", "task"))
        heapq.heappush(self._heap, (t.due_ns, t.order, t))
        return t

    def at(self, t_ns: int, fn: Callable[[int], None], name: str = "") -> _Task:
        """Run ``fn(now_ns)`` once at ``t_ns``."""
        t = _Task(t_ns, next(self._order), 0, fn, name or "once")
        heapq.heappush(self._heap, (t.due_ns, t.order, t))
        return t

    def advance_to(self, deadline_ns: int) -> None:
        """Run every task due up to ``deadline_ns``; now becomes ``deadline_ns``."""
        heap = self._heap
        if self.realtime and self._wall0 is None:
            self._wall0, self._sim0 = self._wall_ns(), self.now_ns
        pop, push, order = heapq.heappop, heapq.heappush, self._order
        while heap and heap[0][0] <= deadline_ns:
            task = pop(heap)[2]
            if not task.active:
                continue
            now = self.now_ns
            if task.due_ns > now:
                self.now_ns = now = task.due_ns
            self.running_task = task.name
            task.fn(now)
            self.running_task = None
            period = task.period_ns
            if period > 0 and task.active:
                due = task.due_ns = task.due_ns + period
                o = task.order = next(order)
                push(heap, (due, o, task))
        if deadline_ns > self.now_ns:
            self.now_ns = deadline_ns
        if self.realtime and self._wall0 is not None:
            wall_target = self._wall0 + (self.now_ns - self._sim0)
            wall = self._wall_ns()
            wait = (wall_target - wall) / NS_PER_S
            if wait > 0:
                self._woken.wait(wait)
            else:
                self._behind(-wait, wall)

    def _behind(self, lag_s: float, wall_ns: int) -> None:
        self.lag_s = max(self.lag_s, lag_s)
        if lag_s >= self._lag_warn_s and self._wall0 is not None:
            self._lag_warn_s = 2.0 * lag_s
            factor = (self.now_ns - self._sim0) / max(wall_ns - self._wall0, 1)
            log.warning("the simulated clock is %.1f s behind the wall clock: this machine "
                        "runs it at %.2fx real time (the world waits for each tick, so "
                        "nothing steers on old data)", lag_s, factor)

    def advance(self, dt_s: float) -> None:
        self.advance_to(self.now_ns + int(round(dt_s * NS_PER_S)))

    def sleep_until(self, deadline_ns: int) -> None:
        if self._woken.is_set():
            self._woken.clear()
            return
        self.advance_to(deadline_ns)

    def wake(self) -> None:
        self._woken.set()
