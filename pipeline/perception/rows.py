"""Crop-row detection from a stereo elevation map (spec section 2, seed 001).

1. Valid pixels to vehicle-frame points; 2. an elevation map of ``r`` cells
ahead of the vehicle, centred laterally on its axis and longitudinally on the
look-ahead, each cell the crop height there (max, or the 90th percentile),
blank (NaN) where empty; 3. a 1 x 3 median along the travel direction over
the non-blank neighbours, which also fills blanks; 4. the crop model
``g(i) = cos(2 pi r i / w)`` for ``0 <= i <= periods * w / r`` (or a
rectangular wave); 5. for a cross-section h (one lateral line of the map),
the Pearson correlation ``c(tau)`` over the non-blank cells for tau over one
period (erratum: seed eq. 12 drops the squares in the denominator); 6. the
model realigned at the best tau puts its middle trough, between the two
centre rows, at the navigation point; 7. cross-sections are tried from the
centre outwards (i, i-1, i+1, i-2 ...) and the first whose best c exceeds the
threshold is accepted; 8. ``phi = atan(y_n / x_n)``.

Beyond the seed: the best tau is refined to a fraction of a cell by a
parabola through its neighbours, and the direction of the rows is estimated
by a line through the navigation points of several accepted cross-sections.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers import detmath
from drivers.samples import CameraCalibration, DepthFrame
from drivers.settings import Mount
from pipeline.config.machine import RowsConfig
from pipeline.perception.kernels import EMPTY, OP_MAX, Kernels, backend
from pipeline.perception.observation import Observation, PerceptionInputError, slope_sensitivity_m
from pipeline.perception.projection import (
    Box,
    Projection,
    check_calibration,
    check_frame,
    points_in_box,
)

F64 = npt.NDArray[Any]  # float64 arrays (numpy typing cannot follow the dtype)
HEADING_OUTLIER_M = 0.06  # a section's point this far from the fitted line is dropped
P90 = 0.9
SPREAD_QUANTILES = (0.05, 0.95)  # a map's height spread: between these quantiles
MAD_TO_SIGMA = 1.4826  # median absolute deviation to the standard deviation (Gaussian)


def crop_model(cfg: RowsConfig) -> F64:
    """The model series g(i), i = 0 .. floor(periods * w / r), row crests at 0 and k*w."""
    n = int(math.floor(cfg.model_periods * cfg.row_spacing_m / cfg.cell_m + 1e-9)) + 1
    phase = np.arange(n) * cfg.cell_m / cfg.row_spacing_m  # in periods
    if cfg.model == "cosine":
        # math.cos, not numpy's: numpy picks SIMD cosines by CPU, and a recording
        # must replay bit for bit on another machine
        return np.array([math.cos(2 * math.pi * float(p)) for p in phase])
    frac = phase % 1.0
    half = cfg.rect_row_fraction / 2
    return np.where((frac < half) | (frac > 1 - half), 1.0, 0.0)


def _line_fit(x: F64, y: F64) -> tuple[float, float]:
    """Least-squares y = a + b x."""
    xm, ym = float(x.mean()), float(y.mean())
    # correctly rounded sums (not BLAS: the same bits on every CPU), of Python floats
    # (the same products as numpy's); a non-finite one goes the way of detmath.dot
    dx = [v - xm for v in x.tolist()]
    try:
        sxx = math.fsum([d * d for d in dx])
        sxy = math.fsum([d * (v - ym) for d, v in zip(dx, y.tolist(), strict=True)])
    except (ValueError, OverflowError):
        dxa = x - xm
        sxx, sxy = detmath.dot(dxa, dxa), detmath.dot(dxa, y - ym)
    b = sxy / sxx if sxx > 0 else 0.0
    return float(ym - b * xm), b


def _section_index(f: SectionFit) -> int:
    return f.index


def search_order(n: int) -> list[int]:
    """Centre first, then alternately below and above: c, c-1, c+1, c-2, ..."""
    c = n // 2
    out = [c]
    for k in range(1, n):
        for i in (c - k, c + k):
            if 0 <= i < n:
                out.append(i)
    return out[:n]


def height_spread_m(smooth: F64, filled: npt.NDArray[np.bool_]) -> float:
    """Height spread across the rows (m): the quantiles :data:`SPREAD_QUANTILES`
    apart, over the filled cells of every cross-section (row of ``smooth``) less
    its own least-squares line across the map (a side slope or a mount roll)."""
    j = np.arange(smooth.shape[1], dtype=np.float64)[None, :]
    w = filled.astype(np.float64)
    z = np.where(filled, smooth, 0.0)
    n = w.sum(axis=1, keepdims=True)
    sj, sz = (w * j).sum(axis=1, keepdims=True), z.sum(axis=1, keepdims=True)
    sjj, sjz = (w * j * j).sum(axis=1, keepdims=True), (z * j).sum(axis=1, keepdims=True)
    den = n * sjj - sj * sj
    b = np.divide(n * sjz - sj * sz, den, out=np.zeros_like(den), where=den > 0)
    a = np.divide(sz - b * sj, n, out=np.zeros_like(n), where=n > 0)
    res = (z - a - b * j)[filled]
    if res.size == 0:
        return 0.0
    lo, hi = np.quantile(res, SPREAD_QUANTILES)
    return float(hi - lo)


def along_row_noise_m(raw: F64) -> float:
    """Elevation noise (m, one sigma) from the raw map's differences between
    neighbouring cells along the travel direction, where rows are continuous:
    a robust (MAD) sigma of the differences over sqrt(2). 0 when none."""
    d = raw[1:] - raw[:-1]
    d = d[np.isfinite(d)]
    if d.size == 0:
        return 0.0
    mad = float(np.median(np.abs(d - np.median(d))))
    return MAD_TO_SIGMA * mad / math.sqrt(2.0)


@dataclass(frozen=True)
class SectionFit:
    """The best alignment of the model with one cross-section."""

    index: int
    x_m: float
    c: float
    tau: float
    y_m: float


@dataclass(frozen=True, eq=False)
class RowsDetail:
    """Intermediate results, for pictures and tests."""

    raw_map: F64
    smooth_map: F64
    x_edges_m: F64
    y_edges_m: F64
    accepted: SectionFit | None
    correlation: F64 | None
    model: F64
    heading_points: tuple[SectionFit, ...]
    heading_line: tuple[float, float] | None  # y = a + b x


class RowDetector:
    """Everything precomputed for one calibration, mount and rows config."""

    def __init__(self, cal: CameraCalibration, mount: Mount, cfg: RowsConfig,
                 min_disparity_px: float, kernels: Kernels | str = "auto") -> None:
        check_calibration(cal)
        self.cal = cal
        self.cfg = cfg
        self.k = kernels if isinstance(kernels, Kernels) else backend(kernels)
        r = cfg.cell_m
        nf, nl = cfg.map_cells_forward, cfg.map_cells_lateral
        x_min = cfg.lookahead_m - nf * r / 2
        y_min = -nl * r / 2
        self.box = Box(x_min, x_min + nf * r, y_min, y_min + nl * r, cfg.min_height_m,
                       cfg.max_height_m)
        self.proj = Projection(cal, mount, self.box, min_disparity_px)
        self.min_disparity_px = min_disparity_px
        self.model = crop_model(cfg)
        self.n_delays = int(round(cfg.row_spacing_m / r))
        if self.model.size + self.n_delays - 1 > nl:
            raise PerceptionInputError(
                f"the map ({nl} cells) is narrower than the model ({self.model.size}) plus "
                f"one period of delays ({self.n_delays}); widen map_cells_lateral")
        # the model's middle: 1.5 periods for 3 periods, the trough between the centre rows
        self.trough = cfg.model_periods * cfg.row_spacing_m / r / 2
        self.min_valid = int(math.ceil(cfg.min_valid_fraction * self.model.size))
        self.order = np.array(search_order(nf), np.int64)
        stride = cfg.heading_stride_cells
        self.heading_rows = np.arange(stride // 2, nf, stride, dtype=np.int64)
        self.x_edges = x_min + np.arange(nf + 1) * r
        self.y_edges = y_min + np.arange(nl + 1) * r
        self._c = np.empty(self.n_delays)
        self._map = np.empty((nf, nl), np.float32)  # the map as built (maps' scratch)
        # scratch of the heading's search (overwritten by every call)
        self._heading_best = np.empty(self.heading_rows.size)
        self._heading_tau = np.empty(self.heading_rows.size)
        self._heading_index = self.heading_rows.tolist()

    # ----------------------------------------------------------------- stages

    def maps(self, frame: DepthFrame) -> tuple[F64, F64, int, int]:
        """(raw elevation map with NaN blanks, smoothed map, pixels in their window,
        points binned)."""
        cfg = self.cfg
        nf, nl = cfg.map_cells_forward, cfg.map_cells_lateral
        if cfg.height_stat == "max":
            m = self._map  # (scratch: only the smoothed copies leave)
            m.fill(EMPTY)
            valid, binned = self.k.bin_points(frame.data, frame.unit, self.proj, cfg.cell_m,
                                              cfg.cell_m, OP_MAX, m)
        else:
            p90, valid, binned = self._percentile_map(frame)
            m = np.where(np.isnan(p90), EMPTY, p90).astype(np.float32)
        raw, smooth = np.empty((nf, nl)), np.empty((nf, nl))
        self.k.median3(m, raw, smooth)
        return raw, smooth, valid, binned

    def _percentile_map(self, frame: DepthFrame) -> tuple[F64, int, int]:
        """90th-percentile height per cell (numpy; slower than max)."""
        cfg = self.cfg
        pts = points_in_box(self.proj, frame)
        b = self.box
        nf, nl = cfg.map_cells_forward, cfg.map_cells_lateral
        fi = ((pts[:, 0] - b.x_min) / cfg.cell_m).astype(np.int64)
        fj = ((pts[:, 1] - b.y_min) / cfg.cell_m).astype(np.int64)
        cell = fi * nl + fj
        z = pts[:, 2]
        m = np.full(nf * nl, np.nan)
        if cell.size:
            order = np.lexsort((z, cell))
            cell, z = cell[order], z[order]
            starts = np.flatnonzero(np.r_[True, cell[1:] != cell[:-1]])
            counts = np.diff(np.r_[starts, cell.size])
            pick = starts + np.floor(P90 * (counts - 1)).astype(np.int64)
            m[cell[starts]] = z[pick]
        return m.reshape(nf, nl), int(pts.shape[0]), int(pts.shape[0])

    def _fit(self, i: int, c: float, tau: float) -> SectionFit:
        r = self.cfg.cell_m
        y = self.box.y_min + (tau + self.trough + 0.5) * r
        x = self.box.x_min + (i + 0.5) * r
        return SectionFit(i, float(x), float(c), float(tau), float(y))

    def fit_section(self, smooth: F64, i: int) -> SectionFit | None:
        """Best model alignment for cross-section i (None: too blank or flat)."""
        best, tau = np.empty(1), np.empty(1)
        self.k.search(smooth, self.model, self.n_delays, self.min_valid,
                      np.array([i], np.int64), 2.0, False, best, tau, self._c)
        if not np.isfinite(best[0]):
            return None
        return self._fit(i, best[0], tau[0])

    def heading(self, smooth: F64, ref: SectionFit) -> tuple[float | None, tuple[SectionFit, ...],
                                                                tuple[float, float] | None]:
        """Direction of the rows from the accepted sections sampled across the map."""
        cfg = self.cfg
        w = cfg.row_spacing_m
        best, tau = self._heading_best, self._heading_tau
        self.k.search(smooth, self.model, self.n_delays, self.min_valid, self.heading_rows,
                      cfg.threshold, False, best, tau, self._c)
        # (Python floats from here: the same IEEE operations as numpy's on each element,
        # without numpy's cost per scalar)
        thr, ri = cfg.threshold, ref.index
        others = [self._fit(i, b, t) for i, b, t in zip(self._heading_index,
                                                       best.tolist(), tau.tolist(),
                                                       strict=True)
                  if i != ri and b > thr]
        if len(others) + 1 < cfg.min_heading_sections:
            return None, (ref, *others), None
        # in index order: the heading rows are in order, the reference goes among them
        k0 = bisect.bisect_left(others, ri, key=_section_index)
        fits = [*others[:k0], ref, *others[k0:]]
        # unwrap by whole row spacings, outward from the reference section
        x = [f.x_m for f in fits]
        y = [f.y_m for f in fits]
        for order in (range(k0 + 1, len(fits)), range(k0 - 1, -1, -1)):
            prev = k0
            for k in order:
                y[k] -= w * round((y[k] - y[prev]) / w)
                prev = k
        keep = [True] * len(x)
        a = b = 0.0
        for _ in range(4):
            if sum(keep) < cfg.min_heading_sections:
                return None, tuple(fits), None
            a, b = _line_fit(np.array([v for v, k in zip(x, keep, strict=True) if k]),
                             np.array([v for v, k in zip(y, keep, strict=True) if k]))
            new = [abs(yi - (a + b * xi)) <= HEADING_OUTLIER_M
                   for xi, yi in zip(x, y, strict=True)]
            if new == keep:
                break
            keep = new
        if sum(keep) < cfg.min_heading_sections:
            return None, tuple(fits), None
        # the line through the reference section's own point, with the fitted slope
        a = float(ref.y_m - b * ref.x_m)
        used = tuple(f for f, k in zip(fits, keep, strict=True) if k)
        return float(math.atan(b)), used, (a, float(b))

    def why_not_found(self, raw: F64, smooth: F64) -> str:
        """Why no cross-section passed: one of
        :data:`~pipeline.perception.observation.ROWS_REASONS`, from the maps alone.

        ``too_few_cells``: no cross-section has a window of ``min_valid`` filled
        cells at any delay (the search's own test); ``no_inter_row``: at least
        ``closed_canopy_fraction`` of the usable sections' cells stand
        ``covered_height_m`` above the ground plane; ``flat_map``: their height
        spread (:func:`height_spread_m`) is at most ``flat_spread_per_noise``
        times the noise along the rows (:func:`along_row_noise_m`);
        ``low_correlation``: otherwise.
        """
        cfg = self.cfg
        filled = ~np.isnan(smooth)
        m, nd = self.model.size, self.n_delays
        cs = np.concatenate([np.zeros((filled.shape[0], 1)), np.cumsum(filled, axis=1)], axis=1)
        usable = ((cs[:, m:m + nd] - cs[:, :nd]) >= self.min_valid).any(axis=1)
        if not usable.any():
            return "too_few_cells"
        z, ok = smooth[usable], filled[usable]
        if np.count_nonzero(z[ok] >= cfg.covered_height_m) >= cfg.closed_canopy_fraction * ok.sum():
            return "no_inter_row"
        if height_spread_m(z, ok) <= cfg.flat_spread_per_noise * along_row_noise_m(raw):
            return "flat_map"
        return "low_correlation"

    # ----------------------------------------------------------------- the frame

    def detect(self, frame: DepthFrame) -> Observation:
        """One frame to one observation (``found = False`` when no section passes,
        with the reason in ``reason``; ``ok`` when found).

        :raises PerceptionInputError: the frame cannot be used (before any work).
        """
        check_frame(frame, self.cal)
        raw, smooth, valid, binned = self.maps(frame)
        cfg = self.cfg
        order = self.order
        best, tau = np.empty(order.size), np.empty(order.size)
        tried = self.k.search(smooth, self.model, self.n_delays, self.min_valid, order,
                              cfg.threshold, True, best, tau, self._c)
        accepted: SectionFit | None = None
        if tried and best[tried - 1] > cfg.threshold:
            accepted = self._fit(int(order[tried - 1]), best[tried - 1], tau[tried - 1])
        fin = best[:tried][np.isfinite(best[:tried])]
        best_c = float(fin.max()) if fin.size else 0.0
        corr = self._c.copy() if accepted is not None else None
        counts = {"valid_pixels": valid, "points": binned,
                  "cells": self.k.count_not_nan(raw), "sections_tried": tried}
        if accepted is None:
            detail = RowsDetail(raw, smooth, self.x_edges, self.y_edges, None, None,
                                self.model, (), None)
            return Observation("rows", False, None, None, None, None, best_c, counts,
                               frame.t_capture_ns, frame.seq, detail,
                               reason=self.why_not_found(raw, smooth))
        heading, used, line = self.heading(smooth, accepted)
        counts["sections_accepted"] = len(used)
        xn, yn = accepted.x_m, accepted.y_m
        offset = yn - (line[1] * xn if line is not None else 0.0)
        detail = RowsDetail(raw, smooth, self.x_edges, self.y_edges, accepted, corr,
                            self.model, used, line)
        return Observation(
            mode="rows", found=True, nav_point_m=(xn, yn), bearing_rad=math.atan2(yn, xn),
            heading_rad=heading, line_offset_m=offset, quality=accepted.c, counts=counts,
            t_capture_ns=frame.t_capture_ns, frame_seq=frame.seq, detail=detail,
            fit_geometry=None if line is None else
            (xn, slope_sensitivity_m([f.x_m for f in used])))
