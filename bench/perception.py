"""Perception speed against the baseline a competent user would write, in one run.

Rows: the baseline reprojects with ``cv2.reprojectImageTo3D``, transforms with a
matrix product, keeps the points in the map's box, builds the map with
``scipy.stats.binned_statistic_2d`` (max), smooths it 1 x 3 along travel with
``np.nanmedian`` (``scipy.ndimage.median_filter`` does not skip blank cells,
and the method needs it to), and correlates with ``np.corrcoef`` per delay,
searching from the centre outward. Edge: the same reprojection and transform,
``np.histogram2d`` for the density grid, ``np.convolve`` per grid row,
``np.polyfit`` for the line. Both pipelines run single-threaded
(``cv2.setNumThreads(1)``, one BLAS thread); rowpilot's frame binning on two
threads is shown as an extra row. Frames are rendered by the simulator's
camera from a soybean field and a standing-corn block at 640x400 and
1280x800. Each row checks that both give the same map (cells within 1 mm) or
grid, and the same delay or edge column.

Then where rows' time goes at 640x400 (soybean), on one and two threads: each
stage of ``RowDetector.detect`` timed on its own, the stages and the whole
call interleaved run by run, medians; "Python glue" is the whole call less
the stages (detect's and maps()' own arrays, counts and the observation).

    python bench/perception.py [--runs 200] [--baseline-runs 15]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings
from dataclasses import replace
from functools import partial
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("DEPTHAI_LEVEL", "error")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2
import numpy as np
from scipy.stats import binned_statistic_2d

from drivers import geometry
from drivers.calibration import from_intrinsics
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.sim.field import Field, FieldSpec
from drivers.sim.render import Pose, StereoRenderer
from pipeline.config.machine import MachineConfig, load_machine
from pipeline.perception.edge import EdgeDetector
from pipeline.perception.kernels import EMPTY, OP_MAX, backend, warm_up
from pipeline.perception.projection import check_frame
from pipeline.perception.rows import RowDetector, crop_model, search_order

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config" / "machines"
V = np.array([-1.0, -2.0, 0.0, 2.0, 1.0])


def median_ms(fn, runs: int) -> float:  # type: ignore[no-untyped-def]
    fn()
    ts = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts) * 1e3)


def q_matrix(cal: CameraCalibration) -> np.ndarray:
    return np.array([[1, 0, 0, -cal.cx_px], [0, 1, 0, -cal.cy_px], [0, 0, 0, cal.fx_px],
                     [0, 0, 1 / cal.baseline_m, 0]], np.float64)


def baseline_points(raw: np.ndarray, cal: CameraCalibration, m: MachineConfig) -> np.ndarray:
    disp = raw.astype(np.float32) / 8
    xyz = cv2.reprojectImageTo3D(disp, q_matrix(cal))
    valid = disp >= m.camera.min_disparity_px
    R, t = geometry.mount_transform(m.camera.mount)
    return xyz[valid].astype(np.float64) @ R.T + t


def baseline_rows(raw: np.ndarray, cal: CameraCalibration, m: MachineConfig
                  ) -> tuple[np.ndarray, int, int]:
    cfg = m.perception.rows
    assert cfg is not None
    r, nf, nl = cfg.cell_m, cfg.map_cells_forward, cfg.map_cells_lateral
    x_edges = cfg.lookahead_m - nf * r / 2 + np.arange(nf + 1) * r
    y_edges = -nl * r / 2 + np.arange(nl + 1) * r
    p = baseline_points(raw, cal, m)
    keep = ((p[:, 2] >= cfg.min_height_m) & (p[:, 2] <= cfg.max_height_m)
            & (p[:, 0] >= x_edges[0]) & (p[:, 0] < x_edges[-1])
            & (p[:, 1] >= y_edges[0]) & (p[:, 1] < y_edges[-1]))
    p = p[keep]
    stat = binned_statistic_2d(p[:, 0], p[:, 1], p[:, 2], statistic="max",
                               bins=[x_edges, y_edges]).statistic
    pad = np.full((nf + 2, nl), np.nan)
    pad[1:-1] = stat
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        smooth = np.nanmedian(np.stack([pad[:-2], pad[1:-1], pad[2:]]), axis=0)
    g = crop_model(cfg)
    n_delays = int(round(cfg.row_spacing_m / r))
    need = cfg.min_valid_fraction * g.size
    for i in search_order(nf):
        h = smooth[i]
        cs = np.full(n_delays, np.nan)
        for tau in range(n_delays):
            w = h[tau:tau + g.size]
            ok = ~np.isnan(w)
            if ok.sum() >= need and np.nanstd(w) > 0:
                cs[tau] = np.corrcoef(w[ok], g[ok])[0, 1]
        if np.isfinite(cs).any() and np.nanmax(cs) > cfg.threshold:
            return stat, i, int(np.nanargmax(cs))
    return stat, -1, -1


def baseline_edge(raw: np.ndarray, cal: CameraCalibration, m: MachineConfig
                  ) -> tuple[np.ndarray, float]:
    e = m.perception.edge
    assert e is not None
    mount = m.camera.mount
    p = baseline_points(raw, cal, m)
    xg, yg = p[:, 0] - mount.x_m, p[:, 1] - mount.y_m
    keep = (p[:, 2] >= e.band_min_m) & (p[:, 2] <= e.band_max_m)
    dens, _, _ = np.histogram2d(xg[keep], yg[keep], bins=[e.cells_forward, e.cells_lateral],
                                range=[[e.forward_min_m, e.forward_max_m],
                                       [e.lateral_min_m, e.lateral_max_m]])
    if e.uncut_side == "right":
        dens = dens[:, ::-1]
    grad = np.array([np.convolve(row, V[::-1], mode="same") for row in dens])
    gmax = grad.max()
    cols, rows = [], []
    for r, g in enumerate(grad):
        c = int(np.argmax(g))
        if g[c] >= e.gradient_fraction * gmax:
            cols.append(c)
            rows.append(r)
    if len(rows) >= 2:
        np.polyfit(rows, cols, 1)
    nc = dens.shape[1]
    lo, hi = int(round(e.border_fraction * nc)), nc - int(round(e.border_fraction * nc))
    prof = dens.sum(axis=0)[lo:hi]
    gp = np.convolve(prof, V[::-1], mode="same")
    return dens, float(np.argmax(gp) + lo)


def rows_stages(det: RowDetector, fr: DepthFrame, runs: int) -> dict[str, float]:
    """Median ms of each stage of ``det.detect(fr)`` (a frame where rows are found),
    the stages and the whole call interleaved in every run."""
    cfg, k, proj = det.cfg, det.k, det.proj
    nf, nl = cfg.map_cells_forward, cfg.map_cells_lateral
    obs = det.detect(fr)
    acc = obs.detail.accepted
    assert acc is not None, "the stage table needs a frame where rows are found"
    m = np.full((nf, nl), EMPTY, np.float32)
    smooth = obs.detail.smooth_map
    order, rows = det.order, det.heading_rows
    best, tau = np.empty(order.size), np.empty(order.size)

    def binning() -> None:  # as maps() does it
        out = np.full((nf, nl), EMPTY, np.float32)
        k.bin_points(fr.data, fr.unit, proj, cfg.cell_m, cfg.cell_m, OP_MAX, out)

    def median() -> None:
        k.median3(m, np.empty((nf, nl)), np.empty((nf, nl)))

    def search() -> None:
        k.search(smooth, det.model, det.n_delays, det.min_valid, order, cfg.threshold, True,
                 best, tau, det._c)

    def heading_search() -> None:
        k.search(smooth, det.model, det.n_delays, det.min_valid, rows, cfg.threshold, False,
                 best, tau, det._c)

    stages = {"input checks": partial(check_frame, fr, det.cal), "binning": binning,
              "1x3 median": median, "correlation search": search,
              "heading sections: correlation": heading_search,
              "heading": partial(det.heading, smooth, acc), "detect": partial(det.detect, fr)}
    k.bin_points(fr.data, fr.unit, proj, cfg.cell_m, cfg.cell_m, OP_MAX, m)
    ts: dict[str, list[float]] = {name: [] for name in stages}
    for _ in range(runs):
        for name, fn in stages.items():
            t0 = time.perf_counter()
            fn()
            ts[name].append(time.perf_counter() - t0)
    ms = {name: float(np.median(v) * 1e3) for name, v in ts.items()}
    ms["heading sections: line fit (Python)"] = (ms.pop("heading")
                                                 - ms["heading sections: correlation"])
    ms["Python glue"] = ms["detect"] - sum(v for n, v in ms.items() if n != "detect")
    ms["detect"] = ms.pop("detect")
    return ms


def frames(m: MachineConfig, fld: Field, size: tuple[int, int], pose: Pose
           ) -> tuple[CameraCalibration, DepthFrame]:
    fb = m.camera.calibration.fallback
    assert fb is not None
    cal = from_intrinsics(fb, "bench").scaled(*size)
    r = StereoRenderer(cal, m.camera.mount, render_scale=1)
    data = r.render(fld, pose, 0)
    return cal, DepthFrame(data, DepthUnit.DISPARITY_SUBPX8, 0, 0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--baseline-runs", type=int, default=15)
    a = ap.parse_args()
    cv2.setNumThreads(1)
    tractor = load_machine(CONFIG / "jd7700-soybean.yaml")
    combine = load_machine(CONFIG / "jd9660sts-corn.yaml")
    soy = Field(FieldSpec(length_m=40.0), seed=1)
    corn = Field(FieldSpec(length_m=40.0, crop="corn", row_spacing_m=0.76, rows_each_side=8,
                           plant_height_m=2.4, plant_height_sd_m=0.15, canopy_width_m=0.55,
                           plant_spacing_m=0.2, edge_offset_m=3.04), seed=2)
    rows_out = []
    stage_ms = {}
    for size in ((640, 400), (1280, 800)):
        cal, fr = frames(tractor, soy, size, Pose(10.0, 0.06, 0.0, 0.02))
        cfg = tractor.perception.rows
        assert cfg is not None
        results = {}
        for name, kern in (("1 thread", backend("auto", 1)), ("2 threads", backend("auto", 2))):
            det = RowDetector(cal, tractor.camera.mount, cfg, tractor.camera.min_disparity_px,
                              kern)
            warm_up(kern, (det.proj,))
            obs = det.detect(fr)
            # the same work as the baseline: map, smoothing and the search (no heading)
            search_only = RowDetector(cal, tractor.camera.mount,
                                      replace(cfg, min_heading_sections=10**6),
                                      tractor.camera.min_disparity_px, kern)
            results[name] = (median_ms(partial(det.detect, fr), a.runs),
                             median_ms(partial(search_only.detect, fr), a.runs), obs, det)
            if size == (640, 400):
                stage_ms[name] = rows_stages(det, fr, a.runs)
        base_ms = median_ms(partial(baseline_rows, fr.data, cal, tractor), a.baseline_runs)
        stat, bi, btau = baseline_rows(fr.data, cal, tractor)
        obs, det = results["1 thread"][2], results["1 thread"][3]
        raw, *_ = det.maps(fr)
        both = np.isfinite(raw) & np.isfinite(stat)
        same_cells = float((np.abs(raw[both] - stat[both]) <= 0.001).mean())
        same_blank = float((np.isfinite(raw) == np.isfinite(stat)).mean())
        acc = obs.detail.accepted
        our_tau = int(np.nanargmax(obs.detail.correlation)) if acc is not None else -1
        check = (f"map cells within 1 mm: {same_cells * 100:.2f} %, same blanks "
                 f"{same_blank * 100:.2f} %; section {acc.index if acc else -1}/{bi}, "
                 f"delay {our_tau}/{btau}")
        for name, (full, search, _, _) in results.items():
            rows_out.append((f"rows {size[0]}x{size[1]}", f"rowpilot, {name}", search, full,
                             base_ms, check))
        # edge
        cal, fr = frames(combine, corn, size, Pose(10.0, 0.0, 0.0, 0.0))
        e = combine.perception.edge
        assert e is not None
        seed_grid = replace(e, cells_lateral=37, range_compensation=False)
        for name, th in (("1 thread", 1), ("2 threads", 2)):
            kern = backend("auto", th)
            det_e = EdgeDetector(cal, combine.camera.mount, seed_grid, 0.5, kern)
            from pipeline.perception.kernels import OP_COUNT

            warm_up(kern, (det_e.proj,), (OP_COUNT,))
            ms = median_ms(partial(det_e.detect, fr), a.runs)
            if th == 1:
                seed_machine = replace(combine, perception=replace(combine.perception,
                                                                   edge=seed_grid))
                base_e = median_ms(partial(baseline_edge, fr.data, cal, seed_machine),
                                   a.baseline_runs)
                bd, bcol = baseline_edge(fr.data, cal, seed_machine)
                o = det_e.detect(fr)
                ours = o.detail.density if o.detail is not None else None
                same = float((ours == bd).mean()) if ours is not None else 0.0
                prof = o.detail.profile_col if o.detail is not None else None
                check_e = (f"grid cells equal: {same * 100:.2f} %; edge column "
                           f"{prof if prof is None else round(prof, 2)}/{bcol:.0f}")
            rows_out.append((f"edge {size[0]}x{size[1]}", f"rowpilot, {name}", ms, ms, base_e,
                             check_e))
    print(f"{'pipeline':16} {'implementation':20} {'same work ms':>12} {'full ms':>9} "
          f"{'baseline ms':>11} {'ratio':>7}  check")
    for task, impl, same_ms, full_ms, base_ms, check in rows_out:
        print(f"{task:16} {impl:20} {same_ms:12.3f} {full_ms:9.3f} {base_ms:11.2f} "
              f"{base_ms / same_ms:6.1f}x  {check}")
    print("same work: what the baseline does (rows: map, smoothing, centre-out search; edge:"
          " the whole method on 000's 37 x 50 grid); full: rows with the heading estimate.")
    print("goal: >= 50x at 640x400, single-threaded.")
    print()
    names = list(stage_ms)
    print(f"{'rows 640x400: where detect() goes':44}" + "".join(f"{n:>19}" for n in names))
    for stage in stage_ms[names[0]]:
        cells = "".join(f"{stage_ms[n][stage]:10.3f} ms "
                        f"{stage_ms[n][stage] / stage_ms[n]['detect']:5.0%}" for n in names)
        print(f"{stage:44}{cells}")
    print("binning: the map filled, pixels to points, the box test and the max per cell; 1x3 "
          "median: with the raw map's NaN blanks; heading: the sections' correlation, then "
          "the line through their points.")


if __name__ == "__main__":
    main()
