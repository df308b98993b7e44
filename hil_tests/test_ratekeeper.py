"""Loop timing on absolute deadlines, under an injected clock (no sleeping)."""

from __future__ import annotations

from drivers.clock import ManualClock
from pipeline.ratekeeper import RateKeeper

PERIOD_NS = 200_000_000


def test_ticks_land_on_absolute_deadlines_despite_compute_time() -> None:
    clk = ManualClock(start_ns=0)
    rk = RateKeeper(5.0, clk)
    starts = []
    for k in range(10):
        starts.append(rk.start_tick())
        clk.advance(0.013 * (k % 3))  # varying compute time
        assert rk.keep_time() is False
    assert starts == [k * PERIOD_NS for k in range(10)]
    assert clk.now_ns == 10 * PERIOD_NS  # no drift
    assert rk.overruns == 0 and rk.jitter_stats_ms() == (0.0, 0.0, 0.0)


def test_overrun_is_counted_and_missed_deadlines_are_skipped() -> None:
    clk = ManualClock(start_ns=0)
    rk = RateKeeper(5.0, clk)
    rk.start_tick()
    clk.advance(0.45)  # misses the deadlines at 0.2 and 0.4
    assert rk.keep_time() is True
    assert rk.overruns == 2 and rk.consecutive_overruns == 2  # two deadlines in a row
    rk.start_tick()  # starts at once, late by 50 ms against the 0.4 s deadline
    assert abs(rk.lag_s - 0.05) < 1e-9
    assert rk.keep_time() is False  # finishes in time: back on the grid
    assert clk.now_ns == 600_000_000
    assert rk.consecutive_overruns == 0


def test_consecutive_overruns() -> None:
    clk = ManualClock(start_ns=0)
    rk = RateKeeper(5.0, clk)
    for expected in (1, 2, 3):
        rk.start_tick()
        clk.advance(0.25)
        assert rk.keep_time() is True
        assert rk.consecutive_overruns == expected


def test_jitter_statistics() -> None:
    clk = ManualClock(start_ns=0)
    rk = RateKeeper(10.0, clk)
    for k in range(100):
        clk.advance(0.001 if k == 50 else 0.0)  # one tick starts 1 ms late
        rk.start_tick()
        rk.keep_time()
    p50, _p99, mx = rk.jitter_stats_ms()
    assert p50 == 0.0 and abs(mx - 1.0) < 1e-6
