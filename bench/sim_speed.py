"""Closed-loop simulator speed: the wavefront renderer against the previous (column)
renderer, in the same run, on the 001 paths A-D at each scenario's own speed.

Each path runs ``--runs`` times with each renderer, interleaved (old, new, old,
new, ...) so both see the same machine load; medians. The real-time factor is
``rowpilot sim``'s (simulated seconds over the wall clock of the service's run,
the field built before), and, next to it, over the process's CPU time (all its
threads: the GNSS driver's reader too), which a shared machine disturbs less.
Pin it to one core for the issue's figure::

    NUMBA_NUM_THREADS=1 taskset -c 0 python bench/sim_speed.py [--runs 3]

Then where a run's time goes (main thread CPU, per 50 s simulated): the camera's
render (march and disparity pass), the VCU firmware's inner loop, the simulated
receiver's NMEA (and the wait for the driver to parse it), the service's step,
the physics, the rest. Then how far the new renderer's frames are from the old
ones (frames along each path: pixels valid in both within 1/8 px, mean absolute
difference, pixels valid in only one), and, with ``--speeds``, each path's
closed-loop result with both at those speeds.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from collections import defaultdict
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

import drivers.sim.gnss as sim_gnss
import drivers.sim.render as render
import drivers.sim.vcu as sim_vcu
import drivers.sim.world as sim_world
import pipeline.step as step
from drivers import calibration as calib
from drivers.sim.field import Field
from drivers.sim.render import Pose, StereoRenderer
from pipeline.config.scenario import load_scenario
from pipeline.simulation.run import SimRun, world_spec

ROOT = Path(__file__).resolve().parents[1]
PATHS = {k: ROOT / "config" / "scenarios" / f"path-{k}.yaml" for k in "abcd"}
OLD, NEW = "column", "wavefront"
SUBPX_TOL_RAW = 1  # 1/8 px in raw OAK-D subpixel units
FRAMES_PER_PATH = 12  # frames compared per path, evenly along it
PER_SIM_S = 50.0  # the breakdown is scaled to this many simulated seconds

#: (label, module or class, attribute) timed for the breakdown
TIMED: tuple[tuple[str, Any, str], ...] = (
    ("render: march", render, "_raycast"), ("render: march", render, "_wavefront"),
    ("render: disparity", render, "_disparity"),
    ("render: disparity", render, "_disparity_rows"),
    ("VCU firmware (100 Hz)", sim_vcu.SimulatedVcu, "_step"),
    ("GNSS NMEA + driver wait", sim_gnss.SimGnss, "_emit"),
    ("service step (perception, guidance, safety)", step.Pipeline, "step"),
    ("physics (100 Hz)", sim_world.World, "_physics"),
)


@contextmanager
def timers(acc: dict[str, float]) -> Iterator[None]:
    """Add each TIMED function's main-thread CPU time (s) into ``acc``."""
    saved = []
    for label, owner, name in TIMED:
        fn = getattr(owner, name)
        saved.append((owner, name, fn))

        def timed(*a: Any, _fn: Callable[..., Any] = fn, _label: str = label,
                  **k: Any) -> Any:
            t0 = time.thread_time()
            try:
                return _fn(*a, **k)
            finally:
                acc[_label] += time.thread_time() - t0

        setattr(owner, name, timed)
    try:
        yield
    finally:
        for owner, name, fn in saved:
            setattr(owner, name, fn)


def one_run(path: Path, renderer: str, overrides: tuple[str, ...] = (),
            acc: dict[str, float] | None = None) -> dict[str, Any]:
    """One closed-loop run; adds ``cpu_s`` (process, during the service's run) and
    ``main_s`` (main thread) to ``rowpilot sim``'s result."""
    scen = load_scenario(path, [f"sim.renderer={renderer}", *overrides])
    if acc is None:
        run = SimRun(scen)
        c0, m0 = time.process_time(), time.thread_time()
        res = run.run()
    else:
        with timers(acc):  # the world's periodic tasks are bound when it is built
            run = SimRun(scen)
            acc.clear()
            c0, m0 = time.process_time(), time.thread_time()
            res = run.run()
    res["cpu_s"] = time.process_time() - c0
    res["main_s"] = time.thread_time() - m0
    return res


def speed_table(runs: int) -> None:
    print(f"real-time factor, {runs} runs per renderer (medians), "
          f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS')}, "
          f"cpus {sorted(os.sched_getaffinity(0))}")
    print(f"{'path':5} {'speed':>6} {'sim s':>6} | {'old x':>7} {'new x':>7} {'gain':>5} | "
          f"{'old x cpu':>9} {'new x cpu':>9} | {'old ms/frame':>12} {'new ms/frame':>12}")
    breakdown: dict[str, dict[str, float]] = {OLD: defaultdict(float), NEW: defaultdict(float)}
    sim_total = {OLD: 0.0, NEW: 0.0}
    for key, path in PATHS.items():
        one_run(path, OLD, ("drive.distance_m=3",))  # compile and warm both
        one_run(path, NEW, ("drive.distance_m=3",))
        got: dict[str, list[dict[str, Any]]] = {OLD: [], NEW: []}
        frame_ms: dict[str, list[float]] = {OLD: [], NEW: []}
        for _ in range(runs):
            for r in (OLD, NEW):
                acc: dict[str, float] = defaultdict(float)
                res = one_run(path, r, acc=acc)
                got[r].append(res)
                frames = res["sim_s"] * 5.0  # one frame per 5 Hz tick
                frame_ms[r].append(1e3 * (acc["render: march"] + acc["render: disparity"])
                                   / frames)
                for k, v in acc.items():
                    breakdown[r][k] += v
                breakdown[r]["main thread, all"] += res["main_s"]
                sim_total[r] += res["sim_s"]
        speed = load_scenario(path).config.drive.speed_mps
        med = {r: {k: statistics.median(x[k] for x in got[r])
                   for k in ("realtime_factor", "sim_s", "cpu_s")} for r in got}
        cpu_x = {r: med[r]["sim_s"] / med[r]["cpu_s"] for r in med}
        print(f"{key:5} {speed:6.1f} {med[NEW]['sim_s']:6.1f} | "
              f"{med[OLD]['realtime_factor']:7.1f} {med[NEW]['realtime_factor']:7.1f} "
              f"{med[NEW]['realtime_factor'] / med[OLD]['realtime_factor']:5.2f} | "
              f"{cpu_x[OLD]:9.1f} {cpu_x[NEW]:9.1f} | "
              f"{statistics.median(frame_ms[OLD]):12.2f} "
              f"{statistics.median(frame_ms[NEW]):12.2f}")
    print(f"\nwhere the time goes: main-thread CPU s per {PER_SIM_S:.0f} s simulated "
          "(all paths)")
    labels = [lab for lab, _, _ in TIMED]
    labels = list(dict.fromkeys(labels))
    print(f"  {'':46} {'old':>7} {'new':>7}")
    for lab in [*labels, "rest (service loop, clock, drivers, camera)", "main thread, all"]:
        vals = []
        for r in (OLD, NEW):
            b = breakdown[r]
            if lab.startswith("rest"):
                v = b["main thread, all"] - sum(b[x] for x in labels)
            else:
                v = b[lab]
            vals.append(v * PER_SIM_S / sim_total[r])
        print(f"  {lab:46} {vals[0]:7.3f} {vals[1]:7.3f}")


def frame_diffs() -> None:
    print("\nframes, new against old (noise 0.05 px, render_scale 2, as the scenarios)")
    print(f"{'path':5} {'within 1/8 px':>14} {'mean |diff| px':>15} {'valid in one':>13}")
    for key, path in PATHS.items():
        scen = load_scenario(path)
        ws = world_spec(scen)
        fld = Field(ws.field, ws.seed)
        cam = scen.machine.camera
        cal = calib.resolve(cam.calibration, cam.width_px, cam.height_px)
        rs = {r: StereoRenderer(cal, cam.mount, noise_px=ws.camera_noise_px,
                                min_disparity_px=cam.min_disparity_px, seed=ws.seed,
                                render_scale=ws.render_scale, renderer=r) for r in (OLD, NEW)}
        within, mean_abs, one = [], [], []
        for i, s in enumerate(np.linspace(2.0, ws.distance_m - 2.0, FRAMES_PER_PATH)):
            x, y, yaw = fld.path.point(float(s))
            pose = Pose(x, y, fld.ground_at(x, y), yaw)
            a = rs[OLD].render(fld, pose, i).astype(np.int64)
            b = rs[NEW].render(fld, pose, i).astype(np.int64)
            both = (a > 0) & (b > 0)
            d = np.abs(a - b)[both]
            within.append(float((d <= SUBPX_TOL_RAW).mean()))
            mean_abs.append(float(d.mean()) / render.SUBPX)
            one.append(float(((a > 0) != (b > 0)).mean()))
        print(f"{key:5} {100 * np.mean(within):13.4f}% {np.mean(mean_abs):15.2e} "
              f"{100 * np.mean(one):12.4f}%")


def closed_loop(speeds: list[float]) -> None:
    print("\nclosed loop, old against new (RMS lateral error m, plants run over, "
          "max |error| m)")
    print(f"{'path':5} {'m/s':>4} | {'old rms':>9} {'new rms':>9} | {'old run over':>12} "
          f"{'new run over':>12} | {'old max':>8} {'new max':>8}")
    for key, path in PATHS.items():
        for v in speeds:
            o = (f"drive.speed_mps={v}",)
            a, b = one_run(path, OLD, o), one_run(path, NEW, o)
            print(f"{key:5} {v:4.1f} | {a['rms_m']:9.5f} {b['rms_m']:9.5f} | "
                  f"{a['plants_run_over']:12d} {b['plants_run_over']:12d} | "
                  f"{a['max_abs_m']:8.4f} {b['max_abs_m']:8.4f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per path and renderer")
    ap.add_argument("--speeds", default="", metavar="V,V,...",
                    help="also compare the closed-loop results at these speeds (m/s)")
    ap.add_argument("--no-frames", action="store_true", help="skip the frame comparison")
    args = ap.parse_args()
    speed_table(args.runs)
    if not args.no_frames:
        frame_diffs()
    if args.speeds:
        closed_loop([float(v) for v in args.speeds.split(",")])


if __name__ == "__main__":
    main()
