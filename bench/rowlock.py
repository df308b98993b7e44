"""What the row lock adds to each frame, against rows perception in the same run.

Per 5 Hz tick with a new frame, at 640x400 on the soybean frame of
``bench/perception.py``: ``detect()`` alone; engaged, the lock's work (predict,
unwrap and gate the measurement, the approach's reference: what every engaged
tick adds); not engaged, the engage rules (the approach planned and followed in
closed loop from the pose now and from each of the last three frames: the
READY tick's cost). One thread.

    python bench/rowlock.py [--runs 200]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from functools import partial
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from perception import CONFIG, frames, median_ms

from drivers.sim.field import Field, FieldSpec
from drivers.sim.render import Pose
from pipeline.config.machine import load_machine
from pipeline.guidance.guides import RowFollower
from pipeline.guidance.vision import RowFollow
from pipeline.perception.kernels import backend, warm_up
from pipeline.perception.rows import RowDetector

NS = 1_000_000_000


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    a = ap.parse_args()
    m = load_machine(CONFIG / "jd7700-soybean.yaml")
    cfg = m.perception.rows
    assert cfg is not None
    soy = Field(FieldSpec(length_m=40.0), seed=1)
    cal, fr = frames(m, soy, (640, 400), Pose(10.0, 0.02, 0.0, 0.005))
    kern = backend("auto", 1)
    det = RowDetector(cal, m.camera.mount, cfg, m.camera.min_disparity_px, kern)
    warm_up(kern, (det.proj,))
    obs = det.detect(fr)
    assert obs.found
    rows = RowFollower(m)
    # a lock taken on three frames, then engaged with an approach from 3 cm / 1 deg
    f = RowFollow()
    for k in range(1, 4):
        f, _, _ = rows.observe(f, obs, 2.5, 0.0, k * NS // 5, False)
    f, _, blockers = rows.advance(f, 2.5, 0.0, 4 * NS // 5, False, (0.03, math.radians(1.0)),
                                  ("-", "-"))
    assert not blockers, blockers
    engaged0, _, _ = rows.advance(f, 2.5, 0.0, NS, True, None, ("-", "-"))

    def engaged_tick() -> None:
        g, _, _ = rows.observe(engaged0, obs, 2.5, 0.0, NS + NS // 5, True, hold_s=0.45)
        g, _, _ = rows.advance(g, 2.5, 0.0, NS + NS // 5, True, None, ("-", "-"))
        rows.track(g, 2.5, NS + NS // 5, None)

    def ready_tick() -> None:
        g, _, _ = rows.observe(f, obs, 2.5, 0.0, 4 * NS // 5, False)
        rows.advance(g, 2.5, 0.0, 4 * NS // 5, False, (0.03, math.radians(1.0)), ("-", "-"))

    d = median_ms(partial(det.detect, fr), a.runs)
    e = median_ms(engaged_tick, a.runs)
    r = median_ms(ready_tick, max(20, a.runs // 5))
    print("| per tick, 640x400, 1 thread | ms | with detect() |")
    print("|---|---|---|")
    print(f"| detect() | {d:.3f} | {d:.3f} |")
    print(f"| row lock, engaged (observe, approach, track) | {e:.3f} | {d + e:.3f} |")
    print(f"| engage rules, not engaged (4 closed-loop approaches) | {r:.3f} | {d + r:.3f} |")


if __name__ == "__main__":
    main()
