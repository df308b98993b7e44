"""Loop timing on the real clock: 600 ticks at 5 Hz on mock devices.

Prints p50/p99/max start jitter (ms) and CPU time per tick for the service's
rate keeper (absolute monotonic deadlines), and, as baselines in the same
run: the same work paced by a plain ``time.sleep(period)`` loop, whose
lateness accumulates; and the machine's own floor, the same deadline loop
doing no work at all (on a shared VM the hypervisor's stalls show up here,
and nothing a process does can go below it). Targets: p99 jitter <= 2 ms,
CPU <= 2 % of one core.

    python bench/loop.py [--ticks 600] [--baseline-ticks 100] [--floor-ticks 300]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
os.environ.setdefault("DEPTHAI_LEVEL", "error")

from drivers.clock import MonotonicClock
from pipeline.app import build_devices, build_guide
from pipeline.config.machine import load_machine
from pipeline.notify import Notifier
from pipeline.service import Service
from pipeline.step import Pipeline

CONFIG = Path(__file__).resolve().parents[1] / "config" / "mock.yaml"
SETTLE_S = 2.0  # depthai's import starts threads that are busy for about a second


def cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def pct(xs: list[float], p: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(p * (len(s) - 1) + 0.5))]


def run_service(ticks: int) -> tuple[list[float], float, float]:
    m = load_machine(CONFIG)
    clock = MonotonicClock()
    svc = Service(Pipeline(m, build_guide(m)), build_devices(m, clock), clock, Notifier(""))
    svc.open_devices()
    svc.tick(clock.monotonic_ns())  # warm-up outside the measurement
    time.sleep(SETTLE_S)
    period = 1.0 / m.service.rate_hz
    t0, c0 = time.monotonic(), cpu_s()
    svc.run(duration_s=ticks * period - period / 2, install_signals=False)
    wall, cpu = time.monotonic() - t0, cpu_s() - c0
    assert svc.rate is not None
    return list(svc.rate.jitter_s), cpu / max(1, svc.rate.frame), cpu / wall


def run_sleep_baseline(ticks: int) -> tuple[list[float], float, float]:
    m = load_machine(CONFIG)
    clock = MonotonicClock()
    svc = Service(Pipeline(m, build_guide(m)), build_devices(m, clock), clock, Notifier(""))
    svc.open_devices()
    svc.tick(clock.monotonic_ns())
    time.sleep(SETTLE_S)
    period = 1.0 / m.service.rate_hz
    t_start = time.monotonic()
    late: list[float] = []
    t0, c0 = time.monotonic(), cpu_s()
    for k in range(ticks):
        late.append(time.monotonic() - (t_start + k * period))
        svc.tick(clock.monotonic_ns())
        time.sleep(period)
    wall, cpu = time.monotonic() - t0, cpu_s() - c0
    return late, cpu / ticks, cpu / wall


def run_floor(ticks: int) -> tuple[list[float], float, float]:
    clock = MonotonicClock()
    from pipeline.ratekeeper import RateKeeper

    rk = RateKeeper(5.0, clock)
    t0, c0 = time.monotonic(), cpu_s()
    for _ in range(ticks):
        rk.start_tick()
        rk.keep_time()
    wall, cpu = time.monotonic() - t0, cpu_s() - c0
    return list(rk.jitter_s), cpu / ticks, cpu / wall


def stalls_during(seconds: float) -> float:
    """Longest gap a spinning thread sees in ``seconds`` (vCPU preemption), ms."""
    end = time.monotonic() + seconds
    last = worst = time.monotonic()
    worst = 0.0
    while (t := time.monotonic()) < end:
        worst = max(worst, t - last)
        last = t
    return worst * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=600)
    ap.add_argument("--baseline-ticks", type=int, default=100)
    ap.add_argument("--floor-ticks", type=int, default=300)
    a = ap.parse_args()
    rows = []
    for name, fn, n in (("rowpilot RateKeeper", run_service, a.ticks),
                        ("baseline time.sleep(period)", run_sleep_baseline, a.baseline_ticks),
                        ("floor: deadline loop, no work", run_floor, a.floor_ticks)):
        jit, cpu_tick, share = fn(n)
        ms = [x * 1e3 for x in jit]
        rows.append((name, n, pct(ms, 0.5), pct(ms, 0.99), max(ms), cpu_tick * 1e3, share * 100))
    print(f"{'loop':30} {'ticks':>6} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
          f"{'CPU ms/tick':>12} {'CPU % core':>11}")
    for r in rows:
        print(f"{r[0]:30} {r[1]:6d} {r[2]:8.3f} {r[3]:8.3f} {r[4]:8.3f} {r[5]:12.3f} {r[6]:11.2f}")
    print("targets: p99 jitter <= 2 ms, CPU <= 2 % of one core (rowpilot row)")
    print(f"longest stall of a spinning thread in 5 s on this machine: {stalls_during(5):.1f} ms")


if __name__ == "__main__":
    main()
