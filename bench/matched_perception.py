"""Row perception on the two camera models' frames: the navigation point's lateral
error against the rows' truth over frames of straight soybean rows seen from random
poses (offset +-0.2 m, heading +-3 deg), for the geometric camera (as the scenarios
render it) and the matched camera in each light and soil case
(``drivers/sim/matched.py``), with the machine file's StereoDepth settings; and the
fitted line's heading error and its offset's error at the vehicle (x = 0), which the
row lock and the engage rules read (a heading error dy/dx moves that offset by
dy/dx times the navigation point's distance)::

    python bench/matched_perception.py [--frames 30]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np

from drivers.samples import DepthFrame, DepthUnit
from drivers.sim.matched import SCENES, MatchedCamera, MatcherSettings
from drivers.sim.render import Pose, StereoRenderer
from hil_tests.scenes import TRACTOR, calibration, field, line_in_vehicle, machine
from pipeline.config.scenario import render_blocks, render_scale
from pipeline.perception.rows import RowDetector

POSE_SEED = 5
FIRST_X_M, STEP_X_M = 8.0, 1.3  # the frames' positions along the field
MAX_OFFSET_M, MAX_YAW_DEG = 0.2, 3.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    args = ap.parse_args()
    m = machine(str(TRACTOR))
    assert m.perception.rows is not None
    cal = calibration(m)
    fld = field(plant_height_m=0.4)
    det = RowDetector(cal, m.camera.mount, m.perception.rows, m.camera.min_disparity_px)
    rng = np.random.default_rng(POSE_SEED)
    poses = [(FIRST_X_M + STEP_X_M * k, rng.uniform(-MAX_OFFSET_M, MAX_OFFSET_M),
              rng.uniform(-MAX_YAW_DEG, MAX_YAW_DEG)) for k in range(args.frames)]
    scale = render_scale("auto", cal.width_px, cal.height_px)  # as the scenarios have it
    geo = StereoRenderer(cal, m.camera.mount, render_scale=scale,
                         blocks=render_blocks("auto", scale))
    full = StereoRenderer(cal, m.camera.mount, render_scale=1)
    print("| camera | scene | found | coverage | median cm | p95 cm | max cm | quality, min | "
          "heading sd mrad | heading max mrad | offset at x=0 p95 cm |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for name in ["-", *SCENES]:
        cam = None if name == "-" else MatchedCamera(full, MatcherSettings.of(m.camera),
                                                     SCENES[name], seed=1)
        errs, quality, cover, head, off0 = [], [], [], [], []
        for k, (x, y, yaw) in enumerate(poses):
            pose = Pose(x, y, fld.ground_at(x, y), math.radians(yaw))
            d = geo.render(fld, pose, k) if cam is None else cam.render(fld, pose, k)
            cover.append(float(np.mean(d > 0)))
            o = det.detect(DepthFrame(data=d, unit=DepthUnit.DISPARITY_SUBPX8, t_rx_ns=0,
                                      seq=k))
            if o.found and o.nav_point_m is not None:
                xn, yn = o.nav_point_m
                errs.append(abs(yn - line_in_vehicle(y, math.radians(yaw), xn)) * 100)
                quality.append(o.quality)
                if o.heading_rad is not None and o.line_offset_m is not None:
                    # the rows (world Y = 0) run at -yaw in the vehicle frame
                    head.append((o.heading_rad + math.radians(yaw)) * 1000)
                    off0.append(abs(o.line_offset_m - line_in_vehicle(y, math.radians(yaw),
                                                                       0.0)) * 100)
        e = np.array(errs) if errs else np.array([math.nan])
        h = np.array(head) if head else np.array([math.nan])
        z = np.array(off0) if off0 else np.array([math.nan])
        print(f"| {'geometric' if cam is None else 'matched'} | {name} | {len(errs)}/"
              f"{len(poses)} | {np.mean(cover) * 100:.0f} % | {np.median(e):.2f} | "
              f"{np.percentile(e, 95):.2f} | {e.max():.2f} | "
              f"{min(quality) if quality else math.nan:.3f} | {np.std(h):.1f} | "
              f"{np.abs(h).max():.1f} | {np.percentile(z, 95):.2f} |", flush=True)


if __name__ == "__main__":
    main()
