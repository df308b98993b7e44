"""Is a coarser ray grid within the simulator's own tolerance? The closed loop with the
geometric camera's rays cast through blocks of 1 x 1, 2 x 2 or 4 x 4 pixels
(``sim.render_scale``), each block's pixels at its ray's disparity or on the disparity's
slope through it (``sim.render_blocks``: flat, sloped), against what the simulator
leaves to chance: the noise seed (the camera's, the receiver's).

Variants are named by scale, ``s`` for sloped blocks: ``1`` (every pixel its own ray:
the truth the others approximate), ``2`` (the previous default), ``4``, ``4s`` (the
default at 640x400). For each 001 path (A-D) and speed, the same ``--seeds`` runs with each
(the vehicle on the path at the operator's engage, ``drive.pose_at: engage``, as
``bench/sim_speed.py --speeds`` has it).

Per path and speed and metric, over the seeds in which every variant steered: the
mean of each variant, the seeds' standard deviation at ``1``, and each variant's
distance from ``1`` in those standard deviations. A variant is within tolerance when
those distances are of the size chance gives (per metric, over its cells on average at
most :data:`MEAN_SD_MAX`, in any one at most :data:`CELL_SD_MAX`: with six seeds a mean
is itself uncertain by 0.4 sd), it runs over no plant, and it refuses no more presses
than ``1`` does, give or take what ``2`` does (a press near the limit of the engage
rules goes either way with any change of the frames). With no cell to judge (fewer
than two seeds, or too few runs steered) a variant is not judged::

    python bench/render_tolerance.py [--seeds 6] [--first-seed 1] [--speeds 1,2,3]
        [--variants 1,2,4,4s] [--paths abcd] [--jobs N (default: every core)]
        [--json-out runs.jsonl]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("NUMBA_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ROOT = Path(__file__).resolve().parents[1]
PATHS = {k: ROOT / "config" / "scenarios" / f"path-{k}.yaml" for k in "abcd"}
#: metrics compared (rowpilot sim --json keys), over runs that steered
METRICS = ("rms_m", "p95_abs_m", "max_abs_m", "min_row_clearance_m")
TRUTH, PREVIOUS = "1", "2"  # every pixel its own ray; the previous default
MEAN_SD_MAX = 0.5  # the largest mean over the cells of |mean - truth| / seed sd
CELL_SD_MAX = 1.5  # the largest in any one cell
Key = tuple[str, float, int, str]  # path, speed m/s, seed, variant


def overrides(variant: str) -> list[str]:
    """The scenario keys of a variant name (scale, ``s``: sloped blocks)."""
    return [f"sim.render_scale={variant.rstrip('s')}",
            f"sim.render_blocks={'sloped' if variant.endswith('s') else 'flat'}"]


def one(key: Key) -> dict[str, Any]:
    """One closed-loop run: ``rowpilot sim --json``'s metrics with the run's key."""
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import SimRun

    path, speed, seed, variant = key
    scen = load_scenario(PATHS[path], [f"drive.speed_mps={speed}", "drive.pose_at=engage",
                                       f"seed={seed}", *overrides(variant)])
    res = SimRun(scen).run()
    out = {k: res.get(k) for k in (*METRICS, "plants_run_over_engaged", "steered",
                                   "row_changes", "disengagements", "refusals")}
    out.update(path=path, speed=speed, seed=seed, variant=variant)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=6, help="noise seeds per path and speed")
    ap.add_argument("--first-seed", type=int, default=1, help="the seeds from this one")
    ap.add_argument("--speeds", default="1,2,3", metavar="V,V,...")
    ap.add_argument("--variants", default="1,2,4,4s", metavar="V,V,...")
    ap.add_argument("--paths", default="abcd")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--json-out", type=Path, help="write every run's result (JSON lines)")
    a = ap.parse_args()
    speeds = [float(v) for v in a.speeds.split(",")]
    variants = a.variants.split(",")
    if TRUTH not in variants or PREVIOUS not in variants:
        ap.error(f"--variants must hold {TRUTH} and {PREVIOUS}")
    seeds = range(a.first_seed, a.first_seed + a.seeds)
    keys = [(p, v, i, n) for p in a.paths for v in speeds for i in seeds for n in variants]
    with ProcessPoolExecutor(a.jobs) as ex:
        runs = list(ex.map(one, keys, chunksize=1))
    if a.json_out:
        a.json_out.write_text("".join(json.dumps(r) + "\n" for r in runs))
    by = {(r["path"], r["speed"], r["seed"], r["variant"]): r for r in runs}
    others = [n for n in variants if n != TRUTH]
    ratios: dict[tuple[str, str], list[float]] = {(m, n): [] for m in METRICS for n in others}
    for m in METRICS:
        print(f"\n{m} (mm): mean over the seeds in which every variant steered; the seeds' "
              f"sd at {TRUTH}; each variant's |mean - {TRUTH}'s| / sd")
        print(f"{'path':4} {'m/s':>4} {'n':>2} | " + " ".join(f"{n:>7}" for n in variants)
              + f" | {'sd':>6} | " + " ".join(f"{n:>6}" for n in others))
        for p in a.paths:
            for v in speeds:
                both = [i for i in seeds
                        if all(by[(p, v, i, n)]["steered"] for n in variants)]
                vals = {n: [by[(p, v, i, n)][m] for i in both] for n in variants}
                if len(both) < 2 or any(x is None for xs in vals.values() for x in xs):
                    print(f"{p:4} {v:4.1f} {len(both):2d} | too few runs steered")
                    continue
                mean = {n: statistics.fmean(xs) for n, xs in vals.items()}
                sd = statistics.stdev(vals[TRUTH])
                dist = {n: abs(mean[n] - mean[TRUTH]) for n in others}
                ratio = {n: dist[n] / sd if sd > 0 else (0.0 if dist[n] == 0 else math.inf)
                         for n in others}
                for n in others:
                    ratios[(m, n)].append(ratio[n])
                print(f"{p:4} {v:4.1f} {len(both):2d} | "
                      + " ".join(f"{1000 * mean[n]:7.2f}" for n in variants)
                      + f" | {1000 * sd:6.2f} | " + " ".join(f"{ratio[n]:6.2f}" for n in others))
    print(f"\nevery run of each variant ({len(runs) // len(variants)} each): plants run over "
          f"while engaged, row changes, disengagements, refused presses (runs that did not "
          f"steer), and the runs whose steering (engaged or refused) differs from {TRUTH}'s")
    refused: dict[str, int] = {}
    plants: dict[str, int] = {}
    for n in variants:
        rs = [r for r in runs if r["variant"] == n]
        differ = sum(r["steered"] != by[(r["path"], r["speed"], r["seed"], TRUTH)]["steered"]
                     for r in rs)
        refused[n] = sum(not r["steered"] for r in rs)
        plants[n] = sum(r["plants_run_over_engaged"] or 0 for r in rs)
        print(f"  {n:>3}: {plants[n]} plants, {sum(r['row_changes'] or 0 for r in rs)} row "
              f"changes, {sum(r['disengagements'] or 0 for r in rs)} disengagements, "
              f"{refused[n]} refused, {differ} differ")
    print(f"\nverdict: |mean - {TRUTH}'s| / seed sd per metric, the mean over the cells and "
          f"the largest (within: at most {MEAN_SD_MAX} and {CELL_SD_MAX}, no plant, refusals "
          f"as {TRUTH}'s give or take {PREVIOUS}'s difference)")
    slack = max(1, abs(refused[PREVIOUS] - refused[TRUTH]))
    for n in others:
        cells = [f"{m} {statistics.fmean(ratios[(m, n)]):.2f} / {max(ratios[(m, n)]):.2f}"
                 for m in METRICS if ratios[(m, n)]]
        mine = [ratios[(m, n)] for m in METRICS if ratios[(m, n)]]
        if not mine:  # no cell had two seeds that every variant steered: no evidence
            print(f"  {n:>3}: no cell to judge (too few runs steered); NOT judged")
            continue
        ok = (all(statistics.fmean(r) <= MEAN_SD_MAX and max(r) <= CELL_SD_MAX for r in mine)
              and plants[n] == 0 and refused[n] <= refused[TRUTH] + slack)
        print(f"  {n:>3}: {', '.join(cells)}; {'within tolerance' if ok else 'NOT within'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
