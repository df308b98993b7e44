"""Closed-loop simulator speed: today's defaults against the renderer the issue started
from and against the previous default, in the same run, on the 001 paths A-D at each
scenario's own speed.

Three variants: ``old`` (the column renderer, every pixel, rays through 2 x 2 pixel
blocks, the receiver on a pty), ``2x2`` (the previous default faster than real time:
the wavefront renderer casting only the rays perception reads, ``sim.camera_view:
perception``, the receiver's bytes handed to the driver's parser without the pty,
``sim.gnss_link: direct``, 2 x 2 blocks each at its ray's depth), ``new`` (today's
defaults: as ``2x2`` with ``sim.render_scale: auto`` and ``sim.render_blocks: auto``,
at 640x400 rays through 4 x 4 blocks, each pixel on the disparity's slope through its ray).
Everything else is today's in all three. Each path runs ``--runs`` times with each,
interleaved so all see the same machine load; medians. The real-time factor is
``rowpilot sim``'s (simulated seconds over the wall clock of the service's run, the
field built before), and, next to it, over the process's CPU time in the service's
run (all its threads: the GNSS driver's
reader too; the metrics after it are in the costs table), which a shared machine
disturbs less. Pin it to one core for the
issue's figure::

    NUMBA_NUM_THREADS=1 taskset -c 0 python bench/sim_speed.py [--runs 3] [--speeds 1,2,3]

Then where a run's time goes (main thread CPU, per 50 s simulated): the camera's
render (march and disparity pass), the VCU firmware's inner loop, the simulated
receiver's NMEA (and the wait for the driver to parse it), the service's step,
the physics, the rest; and what a run costs around it (CPU s): its setup with the
field built and with the field already built in the process, and its metrics. Then
how far each variant's frames are from every pixel's own ray on the pixels perception
reads (frames along each path, noise off: of the pixels it reads in both, the mean and
99th percentile difference; the share it reads in only one), and, with ``--speeds``,
each path's closed-loop result with each variant at those speeds
(``bench/render_tolerance.py`` weighs such differences against the seeds' spread).

With ``--camera-models FRAMES`` only the cost per frame of the two camera models
(``sim.camera.model``: geometric, matched) on the same frames along each path::

    NUMBA_NUM_THREADS=1 taskset -c 0 python bench/sim_speed.py --camera-models 20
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

import drivers.sim.field as sim_field
import drivers.sim.gnss as sim_gnss
import drivers.sim.render as render
import drivers.sim.vcu as sim_vcu
import drivers.sim.world as sim_world
import pipeline.simulation.run as sim_run
import pipeline.step as step
from drivers import calibration as calib
from drivers.samples import DepthUnit
from drivers.sim.field import Field
from drivers.sim.render import Pose, StereoRenderer
from pipeline.config.scenario import load_scenario
from pipeline.perception.detector import build_detector
from pipeline.simulation.run import SimRun, world_spec

ROOT = Path(__file__).resolve().parents[1]
PATHS = {k: ROOT / "config" / "scenarios" / f"path-{k}.yaml" for k in "abcd"}
OLD, PREV, NEW = "old", "2x2", "new"
#: name: the scenario keys it sets (the rest as the scenario has them)
VARIANTS = {
    OLD: ("sim.renderer=column", "sim.camera_view=all", "sim.gnss_link=pty",
          "sim.render_scale=2", "sim.render_blocks=flat"),
    PREV: ("sim.renderer=wavefront", "sim.camera_view=perception", "sim.gnss_link=direct",
           "sim.render_scale=2", "sim.render_blocks=flat"),
    NEW: ("sim.renderer=wavefront", "sim.camera_view=perception", "sim.gnss_link=direct",
          "sim.render_scale=auto", "sim.render_blocks=auto"),
}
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


def one_run(path: Path, variant: str, overrides: tuple[str, ...] = (),
            acc: dict[str, float] | None = None) -> dict[str, Any]:
    """One closed-loop run of a VARIANTS entry; adds ``cpu_s`` (process) and ``main_s``
    (main thread) during the service's run to ``rowpilot sim``'s result."""
    scen = load_scenario(path, [*VARIANTS[variant], *overrides])
    cpu: dict[str, float] = {}

    def measured(run: SimRun) -> SimRun:
        real = run.service.run

        def timed(*a: Any, **k: Any) -> int:
            c0, m0 = time.process_time(), time.thread_time()
            try:
                return real(*a, **k)
            finally:
                cpu["cpu_s"] = time.process_time() - c0
                cpu["main_s"] = time.thread_time() - m0

        run.service.run = timed  # type: ignore[method-assign]
        return run

    if acc is None:
        res = measured(SimRun(scen)).run()
    else:
        with timers(acc):  # the world's periodic tasks are bound when it is built
            run = measured(SimRun(scen))
            acc.clear()
            res = run.run()
    res.update(cpu)
    return res


def run_costs(runs: int) -> None:
    """CPU s of a run's setup (field built; field already built in the process) and of
    its metrics, per path (the new variant; medians of ``runs``)."""
    print(f"\nwhat a run costs around it (CPU s, new variant, medians of {runs})")
    print(f"{'path':5} {'setup, field built':>19} {'setup, cached':>14} {'metrics':>8}")
    for key, path in PATHS.items():
        built, cached, metr = [], [], []
        for _ in range(runs):
            scen = load_scenario(path)
            sim_field._built.clear()
            c0 = time.process_time()
            SimRun(scen).world.close()
            built.append(time.process_time() - c0)
            c0 = time.process_time()
            run = SimRun(scen)
            cached.append(time.process_time() - c0)
            t: dict[str, float] = {}
            real = sim_run.metrics

            def timed(r: SimRun, _real: Callable[[SimRun], dict[str, Any]] = real,
                      _t: dict[str, float] = t) -> dict[str, Any]:
                c = time.process_time()
                try:
                    return _real(r)
                finally:
                    _t["metrics"] = time.process_time() - c

            sim_run.metrics = timed
            try:
                run.run()
            finally:
                sim_run.metrics = real
            metr.append(t["metrics"])
        print(f"{key:5} {statistics.median(built):19.3f} {statistics.median(cached):14.3f} "
              f"{statistics.median(metr):8.3f}")


def speed_table(runs: int) -> None:
    names = list(VARIANTS)
    print(f"real-time factor, {runs} runs per variant (medians), "
          f"NUMBA_NUM_THREADS={os.environ.get('NUMBA_NUM_THREADS')}, "
          f"cpus {sorted(os.sched_getaffinity(0))}")
    for n, keys in VARIANTS.items():
        print(f"  {n:10} {', '.join(k.removeprefix('sim.') for k in keys)}")
    head = " ".join(f"{n + ' x':>11}" for n in names)
    w = 12 * len(names) - 1
    print(f"{'path':5} {'m/s':>4} {'sim s':>6} | {head} {'gain':>5} | "
          f"{'x by CPU time':^{w}} | {'render ms per frame':^{w}}")
    breakdown: dict[str, dict[str, float]] = {n: defaultdict(float) for n in names}
    sim_total = dict.fromkeys(names, 0.0)
    for key, path in PATHS.items():
        for n in names:  # compile and warm each
            one_run(path, n, ("drive.distance_m=3",))
        got: dict[str, list[dict[str, Any]]] = {n: [] for n in names}
        frame_ms: dict[str, list[float]] = {n: [] for n in names}
        for _ in range(runs):
            for n in names:
                acc: dict[str, float] = defaultdict(float)
                res = one_run(path, n, acc=acc)
                got[n].append(res)
                frames = res["sim_s"] * 5.0  # one frame per 5 Hz tick
                frame_ms[n].append(1e3 * (acc["render: march"] + acc["render: disparity"])
                                   / frames)
                for k, v in acc.items():
                    breakdown[n][k] += v
                breakdown[n]["main thread, all"] += res["main_s"]
                sim_total[n] += res["sim_s"]
        speed = load_scenario(path).config.drive.speed_mps
        med = {n: {k: statistics.median(x[k] for x in got[n])
                   for k in ("realtime_factor", "sim_s", "cpu_s")} for n in names}
        rtf = " ".join(f"{med[n]['realtime_factor']:11.1f}" for n in names)
        cpu = " ".join(f"{med[n]['sim_s'] / med[n]['cpu_s']:11.1f}" for n in names)
        ms = " ".join(f"{statistics.median(frame_ms[n]):11.2f}" for n in names)
        gain = med[NEW]["realtime_factor"] / med[OLD]["realtime_factor"]
        print(f"{key:5} {speed:4.1f} {med[NEW]['sim_s']:6.1f} | {rtf} {gain:5.2f} | {cpu} | "
              f"{ms}")
    print(f"\nwhere the time goes: main-thread CPU s per {PER_SIM_S:.0f} s simulated "
          "(all paths)")
    labels = list(dict.fromkeys(lab for lab, _, _ in TIMED))
    print(f"  {'':46} " + " ".join(f"{n:>10}" for n in names))
    for lab in [*labels, "rest (service loop, clock, drivers, camera)", "main thread, all"]:
        vals = []
        for n in names:
            b = breakdown[n]
            if lab.startswith("rest"):
                v = b["main thread, all"] - sum(b[x] for x in labels)
            else:
                v = b[lab]
            vals.append(v * PER_SIM_S / sim_total[n])
        print(f"  {lab:46} " + " ".join(f"{v:10.3f}" for v in vals))


def path_world(path: Path) -> tuple[Any, Any, Field, Any, Any]:
    """A path's scenario, world spec, field, camera section and calibration."""
    scen = load_scenario(path)
    ws = world_spec(scen)
    cam = scen.machine.camera
    return (scen, ws, Field(ws.field, ws.seed), cam,
            calib.resolve(cam.calibration, cam.width_px, cam.height_px))


#: the frames compared against every pixel's own ray: name, (render_scale, blocks, view)
FRAME_VARIANTS = {"old": (2, "flat", False), "2x2": (2, "flat", True),
                  "4x4 flat": (4, "flat", True), "new": (4, "sloped", True)}


def frame_diffs() -> None:
    """The frames of each variant against every pixel's own ray (the truth the blocks
    approximate; no noise in either, so only the geometry differs), on the pixels
    perception reads, along each path."""
    print("\nframes against every pixel's own ray, on the pixels perception reads (noise "
          "off): mean and p99 |disparity difference| px of the pixels read in both, and "
          "the share read in only one")
    names = list(FRAME_VARIANTS)
    print(f"{'path':5} " + " ".join(f"{n:>26}" for n in names))
    for key, path in PATHS.items():
        scen, ws, fld, cam, cal = path_world(path)
        proj = build_detector(scen.machine, cal, warm=False).proj
        _, _, win = proj.windows(DepthUnit.DISPARITY_SUBPX8)
        lo, hi = win[..., 0].astype(np.int64), win[..., 1].astype(np.int64)
        flat = np.zeros(cal.width_px * cal.height_px, bool)
        flat[proj.candidates] = True
        cand = flat.reshape(cal.height_px, cal.width_px)

        def renderer(scale: int, blocks: str, view: bool, _cam: Any = cam, _ws: Any = ws,
                     _cal: Any = cal, _proj: Any = proj) -> StereoRenderer:
            r = StereoRenderer(_cal, _cam.mount, noise_px=0.0,
                               min_disparity_px=_cam.min_disparity_px, seed=_ws.seed,
                               render_scale=scale, blocks=blocks,
                               renderer="wavefront" if view else "column")
            if view:
                r.set_view(*_proj.row_reach())
            return r

        truth = renderer(1, "flat", False)
        rs = {n: renderer(*v) for n, v in FRAME_VARIANTS.items()}
        got: dict[str, list[tuple[float, float, float]]] = {n: [] for n in names}
        for i, s in enumerate(np.linspace(2.0, ws.distance_m - 2.0, FRAMES_PER_PATH)):
            x, y, yaw = fld.path.point(float(s))
            pose = Pose(x, y, fld.ground_at(x, y), yaw)
            a = truth.render(fld, pose, i).astype(np.int64)
            ra = (a >= lo) & (a <= hi) & cand
            for n, r in rs.items():
                b = r.render(fld, pose, i).astype(np.int64)
                rb = (b >= lo) & (b <= hi) & cand
                d = np.abs(a - b)[ra & rb] / render.SUBPX
                got[n].append((float(d.mean()), float(np.percentile(d, 99)),
                               float((ra != rb).sum() / max(1, (ra | rb).sum()))))
        cells = []
        for n in names:
            m = np.mean(got[n], axis=0)
            cells.append(f"{m[0]:8.4f} {m[1]:7.3f} {100 * m[2]:8.2f}%")
        print(f"{key:5} " + " ".join(f"{c:>26}" for c in cells))


def closed_loop(speeds: list[float]) -> None:
    print("\nclosed loop, each variant, the vehicle on the path at the operator's engage "
          "(drive.pose_at: engage): RMS lateral error mm, plants run over, max |error| mm; "
          "bench/render_tolerance.py weighs the differences against the seeds' spread")
    names = list(VARIANTS)
    print(f"{'path':5} {'m/s':>4} | " + " | ".join(f"{n + ' rms, over, max':>21}"
                                                    for n in names))
    for key, path in PATHS.items():
        for v in speeds:
            o = (f"drive.speed_mps={v}", "drive.pose_at=engage")
            res = [one_run(path, n, o) for n in names]
            print(f"{key:5} {v:4.1f} | " + " | ".join(
                f"{1e3 * r['rms_m']:7.2f} {r['plants_run_over']:5d} {1e3 * r['max_abs_m']:7.2f}"
                for r in res))


CAMERA_MODELS_START_M = 10.0  # the first frame's distance along the path


def camera_models(frames: int) -> None:
    """CPU ms per frame of the two camera models (``sim.camera.model``), the same
    frames along each path, interleaved (the geometric camera casting the rays
    perception reads, as ``sim.camera_view: auto`` has it, and every ray at full
    resolution, the matched camera's march): consecutive frames as a run asks for them
    (one a service tick at the scenario's speed, from 10 m in); the matched camera's
    split into its two images (march, shading, shadow map, sensor) and the matcher
    (SGBM, the checks, the median)."""
    from drivers.sim.matched import SCENES, MatchedCamera, MatcherSettings, match

    print(f"\ncamera models: CPU ms per frame (median of {frames} frames per path)")
    print(f"{'path':5} {'geometric':>10} {'geo 1:1':>8} | {'matched':>8} {'images':>7} "
          f"{'matcher':>8} | {'ratio':>6}")
    for key, path in PATHS.items():
        scen, ws, fld, cam, cal = path_world(path)
        geo = {k: StereoRenderer(cal, cam.mount, noise_px=ws.camera_noise_px,
                                 min_disparity_px=cam.min_disparity_px, seed=ws.seed,
                                 render_scale=k, blocks=ws.render_blocks if k > 1 else "flat")
               for k in (ws.render_scale, 1)}
        # the geometric camera as a run renders it: the rays perception reads
        det = build_detector(scen.machine, cal, warm=False)
        geo[ws.render_scale].set_view(*det.proj.row_reach())
        mc = MatchedCamera(geo[1], MatcherSettings.of(cam), SCENES["noon"], seed=ws.seed)
        t: dict[str, list[float]] = defaultdict(list)
        step_m = ws.speed_mps / scen.machine.service.rate_hz
        for i in range(frames + 1):
            sd = CAMERA_MODELS_START_M + i * step_m
            x, y, yaw = fld.path.point(float(sd))
            pose = Pose(x, y, fld.ground_at(x, y), yaw)
            c0 = time.process_time()
            geo[ws.render_scale].render(fld, pose, i)
            c1 = time.process_time()
            geo[1].render(fld, pose, i)
            c2 = time.process_time()
            left, right = mc.images(fld, pose, i)
            c3 = time.process_time()
            match(left, right, mc.matcher, geo[1].min_disparity_px)
            c4 = time.process_time()
            for name, dt in (("geo", c1 - c0), ("geo1", c2 - c1), ("images", c3 - c2),
                             ("matcher", c4 - c3)):
                t[name].append(dt)
        med = {k: statistics.median(v[1:]) * 1e3 for k, v in t.items()}  # first: warm-up
        total = med["images"] + med["matcher"]
        print(f"{key:5} {med['geo']:10.1f} {med['geo1']:8.1f} | {total:8.1f} "
              f"{med['images']:7.1f} {med['matcher']:8.1f} | {total / med['geo']:6.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=3, help="runs per path and renderer")
    ap.add_argument("--speeds", default="", metavar="V,V,...",
                    help="also compare the closed-loop results at these speeds (m/s)")
    ap.add_argument("--no-frames", action="store_true", help="skip the frame comparison")
    ap.add_argument("--camera-models", type=int, default=0, metavar="FRAMES",
                    help="only the cost per frame of the geometric and matched cameras, "
                    "over this many frames per path")
    args = ap.parse_args()
    if args.camera_models:
        camera_models(args.camera_models)
        return
    speed_table(args.runs)
    run_costs(args.runs)
    if not args.no_frames:
        frame_diffs()
    if args.speeds:
        closed_loop([float(v) for v in args.speeds.split(",")])


if __name__ == "__main__":
    main()
