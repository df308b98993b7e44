"""The cut/uncut crop edge from a stereo density grid (spec section 3, seed 000).

1. Points in the ground frame under the lens (axes as the vehicle's),
   restricted to a lateral and forward window and a height band; 2. a density
   grid (points per cell; optionally range-compensated); 3. the gradient mask
   ``V = [-1, -2, 0, 2, 1]`` applied laterally to each grid row, oriented from
   the cut side to the uncut side, so the edge is a positive peak; rows whose
   peak is below 5 % of the grid's largest are dropped; 4. with several rows
   of crop in view, the edge is the peak with the largest peak-to-peak
   difference (its rise to the fall that follows it), and density on the uncut
   side beyond it is multiplied by the reduction coefficient before the offset
   is computed; 5. a line fitted through the edge cells by perpendicular
   distances, weighted by density; 6. the confidence index CI = Mx * Cx; 7. the
   offset from the cumulative density profile (20 % of the grid ignored at each
   lateral border) after the gradient mask, the plain profile peak as a
   cross-check.

Distances in the confidence index are in lateral grid cells, as in 000's
Table 1 (whose three cases are tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers import detmath
from drivers.jit import jit
from drivers.samples import CameraCalibration, DepthFrame
from drivers.settings import Mount
from pipeline.config.machine import EdgeConfig
from pipeline.perception.kernels import OP_COUNT, OP_COUNT_RANGE2, Kernels, NumbaKernels, backend
from pipeline.perception.observation import Observation, slope_sensitivity_m
from pipeline.perception.projection import Box, Projection, check_calibration, check_frame

F64 = npt.NDArray[Any]  # float64 arrays (numpy typing cannot follow the dtype)
V_MASK = np.array([-1.0, -2.0, 0.0, 2.0, 1.0])
RANGE_REF_M = 5.0  # range compensation: densities scaled to what they would be at 5 m


@dataclass(frozen=True)
class Confidence:
    """The confidence index and its parts (000, eqs. 3-9)."""

    n: int
    moment: float
    d_max: float
    d_min_density: float
    mo_max: float
    mx: float
    sigma_d: float
    d_mean: float
    cx: float
    ci: float


def confidence_from_summary(n: int, moment: float, d_max: float, density_min: float,
                            sigma_d: float, d_mean: float = float("nan")) -> Confidence:
    """CI from the summary numbers of 000's Table 1.

    ``MoMax = n * d_max^2 / (2 * D_min)``, ``Mx = 1 - M / MoMax``,
    ``Cx = min(1, 0.8 + 0.2 / sigma_d)``, ``CI = Mx * Cx``.
    """
    mo_max = n * d_max * d_max / (2.0 * density_min) if density_min > 0 else math.inf
    mx = 1.0 - moment / mo_max if mo_max > 0 and math.isfinite(mo_max) else 1.0
    mx = min(1.0, max(0.0, mx))
    cx = 1.0 if sigma_d <= 0 else min(1.0, 0.8 + 0.2 / sigma_d)
    return Confidence(n, moment, d_max, density_min, mo_max, mx, sigma_d, d_mean, cx, mx * cx)


def confidence_index(d: F64, density: F64) -> Confidence:
    """CI from the perpendicular distances d_i (cells) and densities D_i of the
    valid cells (cells of zero density do not count toward D_min)."""
    n = int(d.size)
    if n < 2:
        return confidence_from_summary(n, 0.0, 0.0, 1.0, 0.0, 0.0)
    dens = np.where(density > 0, density, np.nan)
    moment = float(np.nansum(d * d / dens))
    dmin = float(np.nanmin(dens)) if np.isfinite(dens).any() else 0.0
    return confidence_from_summary(n, moment, float(d.max()), dmin, float(np.std(d, ddof=1)),
                                   float(d.mean()))


def fit_line(x: F64, y: F64, w: F64) -> tuple[float, float, float]:
    """Weighted total-least-squares line ``a x + b y + c = 0`` with (a, b) a unit normal."""
    sw = float(w.sum())
    xm, ym = float((w * x).sum() / sw), float((w * y).sum() / sw)
    dx, dy = x - xm, y - ym
    # the normal: the covariance's smallest eigenvector, in closed form (LAPACK's
    # eigh differs in the last bits between CPUs)
    a, b = detmath.smallest_eigvec_sym2(float((w * dx * dx).sum()) / sw,
                                        float((w * dx * dy).sum()) / sw,
                                        float((w * dy * dy).sum()) / sw)
    return a, b, -(a * xm + b * ym)


def _edge_rows_loop(g: Any, thr: float, peaks: Any, p2p: Any, falls: Any) -> int:
    """Per grid row: the positive gradient peak with the largest peak-to-peak
    difference (peak minus the lowest value before the next peak). Writes the
    sub-cell peak column (NaN: none above ``thr``), its peak-to-peak value and
    the column where its fall ends. Returns the rows that have a peak."""
    nr = g.shape[0]
    nc = g.shape[1]
    found = 0
    for r in range(nr):
        best = -1.0
        bc = -1
        bf = nc
        c = 1
        while c < nc - 1:
            v = g[r, c]
            if v >= thr and v >= g[r, c - 1] and v > g[r, c + 1]:
                lo = v
                lc = c
                k = c + 1
                while k < nc:
                    w = g[r, k]
                    if w < lo:
                        lo = w
                        lc = k
                    if w >= thr and k + 1 < nc and w >= g[r, k - 1] and w > g[r, k + 1]:
                        break
                    k += 1
                if v - lo > best:
                    best = v - lo
                    bc = c
                    bf = lc
                c = k
            else:
                c += 1
        if bc < 0:
            peaks[r] = np.nan
            p2p[r] = 0.0
            falls[r] = nc
            continue
        a = g[r, bc - 1]
        b = g[r, bc + 1]
        den = a - 2.0 * g[r, bc] + b
        frac = 0.5 * (a - b) / den if den < 0 else 0.0
        peaks[r] = bc + min(0.5, max(-0.5, frac))
        p2p[r] = best
        falls[r] = bf
        found += 1
    return found


_edge_rows_jit = jit(_edge_rows_loop)


def _correlate_rows(d: F64) -> F64:
    """V applied along each row (same size, zero padding): G[c] = sum V[k] D[c+k-2]."""
    pad = np.zeros((d.shape[0], d.shape[1] + 4))
    pad[:, 2:-2] = d
    g = np.zeros_like(d)
    for k, v in enumerate(V_MASK):
        if v:
            g += v * pad[:, k:k + d.shape[1]]
    return g


def _deskewed_profile(d: F64, dcol_drow: float, r_ref: float) -> F64:
    """Column sums after shifting row r by ``dcol_drow * (r - r_ref)`` columns
    (linear interpolation, zero outside)."""
    nr, nc = d.shape
    pos = np.arange(nc)[None, :] + dcol_drow * (np.arange(nr)[:, None] - r_ref)
    i0 = np.floor(pos).astype(np.int64)
    f = pos - i0
    pad = np.zeros((nr, nc + 2))
    pad[:, 1:-1] = d
    a = np.take_along_axis(pad, np.clip(i0 + 1, 0, nc + 1), axis=1)
    b = np.take_along_axis(pad, np.clip(i0 + 2, 0, nc + 1), axis=1)
    out = (1 - f) * a + f * b
    out[(pos < 0) | (pos > nc - 1)] = 0.0
    return np.asarray(out.sum(axis=0))


def _peak_to_peak(profile: F64) -> tuple[float | None, float]:
    """Sub-cell column of the largest rise-to-fall difference of V * profile."""
    g = _correlate_rows(profile[None, :])[0]
    n = g.size
    best, bc = -math.inf, -1
    for c in range(1, n - 1):
        if g[c] > 0 and g[c] >= g[c - 1] and g[c] > g[c + 1]:
            after = g[c + 1:]
            drop = g[c] - float(after.min()) if after.size else g[c]
            if drop > best:
                best, bc = drop, c
    if bc < 0:
        return None, 0.0
    a, b = g[bc - 1], g[bc + 1]
    den = a - 2 * g[bc] + b
    frac = float(np.clip(0.5 * (a - b) / den, -0.5, 0.5)) if den < 0 else 0.0
    return bc + frac, float(best)


@dataclass(frozen=True, eq=False)
class EdgeDetail:
    density: F64  # oriented: columns run from the cut side to the uncut side
    gradient: F64
    weighted: F64
    edge_cols: F64  # per grid row, NaN where dropped
    line: tuple[float, float, float] | None  # in (column, row) cell coordinates
    profile_col: float | None
    profile_peak_col: float | None
    confidence: Confidence | None
    lateral_edges_m: F64
    forward_edges_m: F64
    flip: bool


class EdgeDetector:
    """Everything precomputed for one calibration, mount and edge config."""

    def __init__(self, cal: CameraCalibration, mount: Mount, cfg: EdgeConfig,
                 min_disparity_px: float, kernels: Kernels | str = "auto") -> None:
        check_calibration(cal)
        self.cal = cal
        self.cfg = cfg
        self.mount = mount
        self.lookahead_m = cfg.lookahead_m
        self.k = kernels if isinstance(kernels, Kernels) else backend(kernels)
        self.box = Box(mount.x_m + cfg.forward_min_m, mount.x_m + cfg.forward_max_m,
                       mount.y_m + cfg.lateral_min_m, mount.y_m + cfg.lateral_max_m,
                       cfg.band_min_m, cfg.band_max_m)
        self.proj = Projection(cal, mount, self.box, min_disparity_px)
        self.cell_x = (cfg.forward_max_m - cfg.forward_min_m) / cfg.cells_forward
        self.cell_y = (cfg.lateral_max_m - cfg.lateral_min_m) / cfg.cells_lateral
        # oriented columns run from the cut side to the uncut side
        self.flip = cfg.uncut_side == "right"
        self.rows_fn = _edge_rows_jit if isinstance(self.k, NumbaKernels) else _edge_rows_loop
        self.lat_edges = cfg.lateral_min_m + np.arange(cfg.cells_lateral + 1) * self.cell_y
        self.fwd_edges = cfg.forward_min_m + np.arange(cfg.cells_forward + 1) * self.cell_x

    def col_to_lateral_m(self, col: float) -> float:
        """Oriented (sub-cell) column to the lateral position under the lens, m."""
        c = self.cfg.cells_lateral - 1 - col if self.flip else col
        return self.cfg.lateral_min_m + (c + 0.5) * self.cell_y

    def density(self, frame: DepthFrame) -> tuple[F64, int, int]:
        cfg = self.cfg
        g = np.zeros((cfg.cells_forward, cfg.cells_lateral), np.float32)
        op = OP_COUNT_RANGE2 if cfg.range_compensation else OP_COUNT
        valid, binned = self.k.bin_points(frame.data, frame.unit, self.proj, self.cell_x,
                                          self.cell_y, op, g)
        d = g.astype(np.float64)
        if cfg.range_compensation:
            d /= RANGE_REF_M ** 2
        return (d[:, ::-1] if self.flip else d), valid, binned

    def detect(self, frame: DepthFrame) -> Observation:
        """One frame to one edge observation (``found = False`` when weak or absent).

        :raises PerceptionInputError: the frame cannot be used (before any work).
        """
        check_frame(frame, self.cal)
        cfg = self.cfg
        dens, valid, binned = self.density(frame)
        grad = _correlate_rows(dens)
        gmax = float(grad.max()) if grad.size else 0.0
        nr, nc = dens.shape
        peaks = np.empty(nr)
        p2p = np.empty(nr)
        falls = np.empty(nr, np.int64)
        counts = {"valid_pixels": valid, "points": binned,
                  "cells": int(np.count_nonzero(dens))}
        nothing = Observation("edge", False, None, None, None, None, 0.0, counts,
                              frame.t_capture_ns, frame.seq)
        if gmax <= 0:
            return replace(
                nothing, reason="too_few_cells" if counts["cells"] < cfg.min_cells
                else "no_gradient")
        self.rows_fn(grad, cfg.gradient_fraction * gmax, peaks, p2p, falls)
        ok = np.isfinite(peaks)
        counts["edge_cells"] = int(ok.sum())
        # down-weight the uncut side past each row's chosen edge (inner rows)
        weighted = dens.copy()
        cols = np.arange(nc)
        inner = cols[None, :] > falls[:, None]
        weighted[inner & ok[:, None]] *= cfg.reduction_coefficient
        lo, hi = int(round(cfg.border_fraction * nc)), nc - int(round(cfg.border_fraction * nc))
        if ok.sum() < max(2, cfg.min_cells):
            return Observation("edge", False, None, None, None, None, 0.0, counts,
                               frame.t_capture_ns, frame.seq,
                               EdgeDetail(dens, grad, weighted, peaks, None, None, None, None,
                                          self.lat_edges, self.fwd_edges, self.flip),
                               reason="few_edge_rows")
        rows = np.flatnonzero(ok).astype(np.float64)
        c_edge = peaks[ok]
        inside = np.clip(np.ceil(c_edge).astype(np.int64), 0, nc - 1)
        w = dens[ok.nonzero()[0], inside]
        w_fit = np.where(w > 0, w, 1e-6)
        a, b, c = fit_line(c_edge, rows, w_fit)
        dist = np.abs(a * c_edge + b * rows + c) / math.hypot(a, b)
        conf = confidence_index(dist, w)
        if abs(a) < 1e-9:  # a line along the grid rows is no edge
            return replace(nothing, reason="no_edge_line")
        dcol_drow = -b / a  # columns per row along the line
        # offset (step 7), from the cumulative density profile; the rows are first
        # shifted along the fitted line so that a slanted edge does not smear the
        # profile (the seed summed plain columns, which assumes a parallel edge)
        mass = weighted[:, lo:hi].sum(axis=1)
        r_ref = float((mass * np.arange(nr)).sum() / mass.sum()) if mass.sum() > 0 \
            else float(rows.mean())
        profile = _deskewed_profile(weighted, dcol_drow, r_ref)
        core = profile[lo:hi]
        pcol, _ = _peak_to_peak(core)
        prof_col = None if pcol is None else pcol + lo
        peak_col = float(np.argmax(core)) + lo if core.any() else None
        detail = EdgeDetail(dens, grad, weighted, peaks, (a, b, c), prof_col, peak_col, conf,
                            self.lat_edges, self.fwd_edges, self.flip)
        if prof_col is None:
            return Observation("edge", False, None, None, None, None, conf.ci, counts,
                               frame.t_capture_ns, frame.seq, detail, reason="no_profile_edge")
        sign = -1.0 if self.flip else 1.0
        slope = sign * dcol_drow * self.cell_y / self.cell_x  # lateral m per forward m
        mount = self.mount
        x_ref = mount.x_m + cfg.forward_min_m + (r_ref + 0.5) * self.cell_x
        y_ref = mount.y_m + self.col_to_lateral_m(prof_col)
        edge_at0 = y_ref - slope * x_ref
        line0 = edge_at0 - cfg.target_y_m
        xl = self.lookahead_m
        yl = line0 + slope * xl
        found = conf.ci >= cfg.min_ci
        return Observation(
            mode="edge", found=found, nav_point_m=(xl, yl) if found else None,
            bearing_rad=math.atan2(yl, xl) if found else None,
            heading_rad=math.atan(slope) if found else None,
            line_offset_m=line0 if found else None, quality=conf.ci, counts=counts,
            t_capture_ns=frame.t_capture_ns, frame_seq=frame.seq, detail=detail,
            fit_geometry=(x_ref, slope_sensitivity_m(
                mount.x_m + cfg.forward_min_m + (rows + 0.5) * self.cell_x, w_fit)),
            reason="ok" if found else "low_confidence")
