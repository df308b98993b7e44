"""A simulated field: crop rows along a centre path, weeds (between and within
the rows), gaps, missing rows, a standing-corn block with a cut edge, and
ground with roll, pitch and bumps.

World frame: X along the field (the direction of travel at the start), Y to
the left, Z up; metres. The field's *centre path* is the line the vehicle's
reference point should follow; rows are planted parallel to it (offset along
its normal), half a spacing either side of it and every spacing beyond, as a
planter would: row ``j`` (``-rows_each_side <= j < rows_each_side``) lies at
``(j + 0.5) * row_spacing_m`` from the path, left positive, so rows 0 and -1
are the two either side of the path. The whole surface (ground plus canopy) is rasterised once into
a height grid that the camera renders by ray casting.
"""

from __future__ import annotations

import collections
import math
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.jit import jit

F32 = npt.NDArray[np.float32]
F64 = npt.NDArray[Any]  # float64 arrays


@dataclass(frozen=True)
class PathSpec:
    """The centre path: ``straight``, ``sine`` (amplitude, period) or ``arc`` (radius)."""

    kind: str = "straight"
    amplitude_m: float = 0.0
    period_m: float = 50.0
    radius_m: float = 100.0
    heading_deg: float = 0.0
    start_straight_m: float = 0.0


@dataclass(frozen=True)
class FieldSpec:
    """Everything that shapes the field (all lengths in metres)."""

    length_m: float = 120.0
    row_spacing_m: float = 0.75
    rows_each_side: int = 5
    missing_rows: tuple[int, ...] = ()  # rows j (at (j + 0.5) * spacing, left +) not planted
    plant_height_m: float = 0.4
    plant_height_sd_m: float = 0.04
    canopy_width_m: float = 0.35
    plant_spacing_m: float = 0.05
    gap_fraction: float = 0.0
    gap_length_m: float = 1.5
    gaps: tuple[tuple[float, float], ...] = ()  # explicit (start, end) distances with no plants
    weeds_per_m2: float = 0.0  # between the rows, per m2 of field
    weeds_in_rows_per_m2: float = 0.0  # within the rows' band, per m2 of field
    weed_height_m: float = 0.25
    weed_width_m: float = 0.25
    path: PathSpec = field(default_factory=PathSpec)
    ground_roll_deg: float = 0.0
    ground_pitch_deg: float = 0.0
    bump_height_m: float = 0.0
    bump_length_m: float = 4.0
    # combine: standing crop on one side of an edge line parallel to the path
    crop: str = "soybean"  # soybean | corn
    edge_offset_m: float | None = None  # lateral offset of the cut edge from the path
    uncut_side: str = "right"
    stubble_height_m: float = 0.25
    cell_m: float = 0.02
    margin_m: float = 12.0
    start_x_m: float = -6.0


class CentrePath:
    """A dense polyline with arc length, tangent and normal."""

    STEP_M = 0.05

    def __init__(self, spec: PathSpec, length_m: float, start_x_m: float) -> None:
        self.spec = spec
        n = int(math.ceil((length_m - start_x_m) / self.STEP_M)) + 1
        s = start_x_m + np.arange(n) * self.STEP_M
        if spec.kind == "straight":
            x, y = s.copy(), np.zeros_like(s)
        elif spec.kind == "sine":
            x = s.copy()
            # the sine joins the straight lead-in at a trough, so the rows have no kink
            # there (a planter cannot turn on the spot): y = A (1 - cos), the same
            # amplitude and period about a centre A to the left
            ds = np.clip(s - spec.start_straight_m, 0, None)
            y = spec.amplitude_m * (1.0 - np.cos(2 * np.pi * ds / spec.period_m))
        elif spec.kind == "arc":
            r = spec.radius_m
            a = np.clip(s - spec.start_straight_m, 0, None) / r
            x = np.where(s < spec.start_straight_m, s, spec.start_straight_m + r * np.sin(a))
            y = np.where(s < spec.start_straight_m, 0.0, r * (1 - np.cos(a)))
        else:
            raise ValueError(f"unknown path kind {spec.kind!r}")
        h = math.radians(spec.heading_deg)
        c, sn = math.cos(h), math.sin(h)
        self.x = c * x - sn * y
        self.y = sn * x + c * y
        dx, dy = np.gradient(self.x), np.gradient(self.y)
        norm = np.hypot(dx, dy)
        self.tx, self.ty = dx / norm, dy / norm
        self.nx, self.ny = -self.ty, self.tx  # left normal
        seg = np.hypot(np.diff(self.x), np.diff(self.y))
        self.s = np.concatenate([[0.0], np.cumsum(seg)]) + start_x_m

    def point(self, s_m: float) -> tuple[float, float, float]:
        """(x, y, heading_rad) at arc length s."""
        i = float(np.clip((s_m - self.s[0]) / self.STEP_M, 0, len(self.s) - 1.001))
        k = int(i)
        f = i - k
        x = self.x[k] + f * (self.x[k + 1] - self.x[k])
        y = self.y[k] + f * (self.y[k + 1] - self.y[k])
        return float(x), float(y), float(math.atan2(self.ty[k], self.tx[k]))

    def project(self, x: float, y: float, hint: int | None = None) -> tuple[float, float, float]:
        """(signed lateral offset, left positive; arc length; path heading) of a point."""
        if hint is None:
            lo, hi = 0, len(self.x)
        else:
            lo, hi = max(0, hint - 400), min(len(self.x), hint + 400)
        d2 = (self.x[lo:hi] - x) ** 2 + (self.y[lo:hi] - y) ** 2
        k = lo + int(np.argmin(d2))
        k = min(max(k, 0), len(self.x) - 2)
        # refine on the segment k..k+1 (and k-1..k)
        best = (math.inf, 0.0, 0.0, 0.0)
        for j in (k - 1, k):
            if j < 0 or j + 1 >= len(self.x):
                continue
            ax, ay = self.x[j], self.y[j]
            bx, by = self.x[j + 1], self.y[j + 1]
            vx, vy = bx - ax, by - ay
            L2 = vx * vx + vy * vy
            t = min(1.0, max(0.0, ((x - ax) * vx + (y - ay) * vy) / L2))
            px, py = ax + t * vx, ay + t * vy
            d2j = (x - px) ** 2 + (y - py) ** 2
            if d2j < best[0]:
                cross = vx * (y - ay) - vy * (x - ax)
                L = math.sqrt(L2)
                best = (d2j, math.copysign(math.sqrt(d2j), cross), self.s[j] + t * L,
                        math.atan2(vy, vx))
        return best[1], best[2], best[3]


@dataclass
class Plants:
    """Plant centres, heights and canopy radii (world frame)."""

    x: F64
    y: F64
    height: F64
    radius: F64
    row: npt.NDArray[np.int32]  # row index (-n..n-1), or a large value for weeds
    s: F64  # arc length along the path

    WEED_ROW = 999


PLANT_FLOOR_M = 0.05  # no crop plant is lower than this (or half the mean height)
IN_ROW_WEED_STREAM = 0x1E3D  # the random stream of the in-row weeds (apart from the rest)


def plant_rows(spec: FieldSpec, path: CentrePath, rng: np.random.Generator,
               rng_in_rows: np.random.Generator | None = None) -> Plants:
    """Crop plants along every row (gaps and missing rows removed), weeds between
    the rows and weeds within the rows (world frame, m).

    ``rng_in_rows`` draws the in-row weeds (default ``rng``): a stream of their own
    leaves the crop, the between-row weeds and the ground as they are without them.
    A missing row's plants are drawn and dropped, so the other rows are unchanged.
    """
    n_rows = spec.rows_each_side
    offsets = (np.arange(-n_rows, n_rows) + 0.5) * spec.row_spacing_m
    s_all = np.arange(path.s[0] + 0.5, spec.length_m, spec.plant_spacing_m)
    idx = np.clip(((s_all - path.s[0]) / CentrePath.STEP_M).astype(int), 0, len(path.s) - 1)
    cx, cy, nx, ny = path.x[idx], path.y[idx], path.nx[idx], path.ny[idx]
    keep = np.ones(s_all.size, bool)
    if spec.gap_fraction > 0:
        n_gaps = int(spec.gap_fraction * spec.length_m / spec.gap_length_m)
        for g0 in rng.uniform(5.0, spec.length_m - spec.gap_length_m, n_gaps):
            keep &= ~((s_all >= g0) & (s_all < g0 + spec.gap_length_m))
    for g0, g1 in spec.gaps:
        keep &= ~((s_all >= g0) & (s_all < g1))
    xs: list[F64] = []
    ys: list[F64] = []
    hs: list[F64] = []
    rs: list[F64] = []
    rows: list[npt.NDArray[np.int32]] = []
    ss: list[F64] = []
    columns: tuple[list[Any], ...] = (xs, ys, hs, rs, rows, ss)
    half = spec.canopy_width_m / 2
    floor = min(PLANT_FLOOR_M, 0.5 * spec.plant_height_m)
    missing = set(spec.missing_rows)
    for k, off in enumerate(offsets):
        row_keep = keep.copy()
        if spec.edge_offset_m is not None:
            standing = off < spec.edge_offset_m if spec.uncut_side == "right" \
                else off > spec.edge_offset_m
            if not standing:
                continue
        m = int(row_keep.sum())
        jitter = rng.normal(0, 0.01, m)
        height = np.clip(rng.normal(spec.plant_height_m, spec.plant_height_sd_m, m), floor, None)
        radius = np.clip(rng.normal(half, 0.1 * half, m), 0.02, None)
        if k - n_rows in missing:
            continue
        xs.append(cx[row_keep] + nx[row_keep] * (off + jitter))
        ys.append(cy[row_keep] + ny[row_keep] * (off + jitter))
        hs.append(height)
        rs.append(radius)
        rows.append(np.full(m, k - n_rows, np.int32))
        ss.append(s_all[row_keep])
    if spec.weeds_per_m2 > 0:
        width = 2 * n_rows * spec.row_spacing_m
        n = rng.poisson(spec.weeds_per_m2 * width * spec.length_m)
        ws = rng.uniform(path.s[0] + 2.0, spec.length_m, n)
        # between rows: centred on an inter-row line, away from the crop
        lane = rng.integers(-n_rows + 1, n_rows, n) * spec.row_spacing_m
        lat = lane + rng.uniform(-0.15, 0.15, n) * spec.row_spacing_m
        for a, b in zip(columns, _weeds(spec, path, rng, ws, lat), strict=True):
            a.append(b)
    if spec.weeds_in_rows_per_m2 > 0:
        r2 = rng if rng_in_rows is None else rng_in_rows
        width = 2 * n_rows * spec.row_spacing_m
        n = r2.poisson(spec.weeds_in_rows_per_m2 * width * spec.length_m)
        ws = r2.uniform(path.s[0] + 2.0, spec.length_m, n)
        # within a row: the centre anywhere across the row's band (its canopy width)
        lat = ((r2.integers(-n_rows, n_rows, n) + 0.5) * spec.row_spacing_m
               + r2.uniform(-half, half, n))
        for a, b in zip(columns, _weeds(spec, path, r2, ws, lat), strict=True):
            a.append(b)
    if not xs:  # a bare field
        e = np.zeros(0)
        return Plants(e, e, e, e, np.zeros(0, np.int32), e)
    cat = np.concatenate
    return Plants(cat(xs), cat(ys), cat(hs), cat(rs), cat(rows), cat(ss))


def _weeds(spec: FieldSpec, path: CentrePath, rng: np.random.Generator, s_m: F64,
           lat_m: F64) -> tuple[F64, F64, F64, F64, npt.NDArray[np.int32], F64]:
    """Weeds at arc lengths ``s_m`` and lateral offsets ``lat_m`` (left of the path):
    (x, y, height, radius, row = WEED_ROW, s), world frame, m."""
    n = s_m.size
    wi = np.clip(((s_m - path.s[0]) / CentrePath.STEP_M).astype(int), 0, len(path.s) - 1)
    return (path.x[wi] + path.nx[wi] * lat_m, path.y[wi] + path.ny[wi] * lat_m,
            np.clip(rng.normal(spec.weed_height_m, 0.05, n), 0.03, None),
            np.clip(rng.normal(spec.weed_width_m / 2, 0.03, n), 0.03, None),
            np.full(n, Plants.WEED_ROW, np.int32), s_m)


def _stamp_loop(grid: F32, x0: float, y0: float, cell: float, px: F64, py: F64, ph: F64,
                pr: F64, ground: F32, profile: int) -> None:
    """Rasterise domes (max-combined) onto the grid, above the local ground."""
    ny, nx = grid.shape
    for k in range(px.shape[0]):
        r = pr[k]
        ci = (px[k] - x0) / cell
        cj = (py[k] - y0) / cell
        rr = r / cell
        i0 = max(0, int(ci - rr) - 1)
        i1 = min(nx, int(ci + rr) + 2)
        j0 = max(0, int(cj - rr) - 1)
        j1 = min(ny, int(cj + rr) + 2)
        for j in range(j0, j1):
            for i in range(i0, i1):
                dx = (i - ci) * cell
                dy = (j - cj) * cell
                q = (dx * dx + dy * dy) / (r * r)
                if q >= 1.0:
                    continue
                # soybean: a dome; corn: a steep-sided column
                h = ph[k] * math.sqrt(1.0 - q) if profile == 0 else ph[k] * (1.0 - q * q)
                z = ground[j, i] + h
                if z > grid[j, i]:
                    grid[j, i] = z


_stamp = jit(_stamp_loop)


BLOCK_CELLS = 8  # the coarse grid of the renderer's empty-space skipping


def block_max(grid: F32, b: int) -> F32:
    """Max height over b x b blocks, then over each block's 3 x 3 neighbourhood:
    a ray above it for one block's length is above everything it passes."""
    ny, nx = grid.shape
    py, px = -ny % b, -nx % b
    g = np.pad(grid, ((0, py), (0, px)), constant_values=-1e9)
    m = g.reshape(g.shape[0] // b, b, g.shape[1] // b, b).max(axis=(1, 3))
    p = np.pad(m, 1, constant_values=-1e9)
    out = np.full_like(m, -1e9)
    for dj in (0, 1, 2):
        for di in (0, 1, 2):
            np.maximum(out, p[dj:dj + m.shape[0], di:di + m.shape[1]], out=out)
    return np.ascontiguousarray(out.astype(np.float32))


class Field:
    """The rasterised field, ready to be rendered."""

    def __init__(self, spec: FieldSpec, seed: int) -> None:
        self.spec = spec
        rng = np.random.default_rng(seed)
        self.path = CentrePath(spec.path, spec.length_m + 20.0, spec.start_x_m)
        self.plants = plant_rows(spec, self.path, rng,
                                 np.random.default_rng((seed, IN_ROW_WEED_STREAM)))
        cell = spec.cell_m
        m = spec.margin_m
        px, py = self.path.x, self.path.y
        self.x0 = float(px.min() - m)
        self.y0 = float(py.min() - m)
        nx = int(math.ceil((px.max() + m - self.x0) / cell)) + 1
        ny = int(math.ceil((py.max() + m - self.y0) / cell)) + 1
        self.cell = cell
        xs = self.x0 + np.arange(nx) * cell
        ys = self.y0 + np.arange(ny) * cell
        self.ground = self._ground(xs, ys, rng).astype(np.float32)
        grid = self.ground.copy()
        if spec.crop == "corn" and spec.edge_offset_m is not None:
            self._stubble(grid, xs, ys)
        profile = 1 if spec.crop == "corn" else 0
        p = self.plants
        _stamp(grid, self.x0, self.y0, cell, p.x, p.y, p.height, p.radius, self.ground, profile)
        self.height = grid
        self.z_min = float(self.ground.min()) - 0.01
        self.z_max = float(grid.max()) + 0.01
        self.block_max = block_max(grid, BLOCK_CELLS)

    def _ground(self, xs: F64, ys: F64, rng: np.random.Generator) -> F64:
        s = self.spec
        g = (np.tan(np.radians(s.ground_pitch_deg)) * xs[None, :]
             + np.tan(np.radians(s.ground_roll_deg)) * ys[:, None])
        if s.bump_height_m > 0:
            for _ in range(6):
                kx = 2 * np.pi / (s.bump_length_m * rng.uniform(0.6, 1.6))
                ky = 2 * np.pi / (s.bump_length_m * rng.uniform(0.6, 1.6))
                a = s.bump_height_m / 3 * rng.uniform(0.5, 1.0)
                ph1, ph2 = rng.uniform(0, 2 * np.pi, 2)
                g = g + a * np.sin(kx * xs[None, :] + ph1) * np.sin(ky * ys[:, None] + ph2)
        return np.asarray(g)

    def _stubble(self, grid: F32, xs: F64, ys: F64) -> None:
        """Cut side of the edge: stubble rows at the crop's spacing."""
        s = self.spec
        assert s.edge_offset_m is not None
        # lateral coordinate of every cell relative to the path (straight paths)
        lat = ys[:, None] - np.interp(xs, self.path.x, self.path.y)[None, :]
        rel = lat - s.edge_offset_m
        cut = rel > 0 if s.uncut_side == "right" else rel < 0
        phase = np.abs(((lat / s.row_spacing_m) - 0.5) % 1.0 - 0.5)
        stub = np.where(cut & (phase < 0.08), s.stubble_height_m, 0.0)
        np.maximum(grid, self.ground + stub.astype(np.float32), out=grid)

    def height_at(self, x: float, y: float) -> float:
        """Surface height (ground + canopy) by bilinear interpolation."""
        return _bilinear(self.height, self.x0, self.y0, self.cell, x, y)

    def ground_at(self, x: float, y: float) -> float:
        return _bilinear(self.ground, self.x0, self.y0, self.cell, x, y)

    def ground_at4(self, xa: float, ya: float, xb: float, yb: float, xc: float, yc: float,
                   xd: float, yd: float) -> tuple[float, float, float, float]:
        """:meth:`ground_at` at four points (the physics' tyres), in one compiled call
        when all are Python floats (each as ground_at has it)."""
        g, x0, y0, cell = self.ground, self.x0, self.y0, self.cell
        if (type(x0) is float and type(y0) is float and type(cell) is float
                and type(xa) is float and type(ya) is float and type(xb) is float
                and type(yb) is float and type(xc) is float and type(yc) is float
                and type(xd) is float and type(yd) is float):
            return _bilinear4_f32(g, x0, y0, cell, xa, ya, xb, yb, xc, yc, xd, yd)
        return (_bilinear(g, x0, y0, cell, xa, ya), _bilinear(g, x0, y0, cell, xb, yb),
                _bilinear(g, x0, y0, cell, xc, yc), _bilinear(g, x0, y0, cell, xd, yd))


def _bilinear(g: F32, x0: float, y0: float, cell: float, x: float, y: float) -> float:
    if (type(x) is float and type(y) is float and type(x0) is float
            and type(y0) is float and type(cell) is float):
        return _bilinear_f32(g, x0, y0, cell, x, y)  # the simulator's (fast) case
    # otherwise as numpy has it (a numpy float64 among them: float64 weights and sum)
    fi = (x - x0) / cell
    fj = (y - y0) / cell
    ny, nx = g.shape
    i = min(max(int(fi), 0), nx - 2)
    j = min(max(int(fj), 0), ny - 2)
    a, b = fi - i, fj - j
    v = ((1 - a) * (1 - b) * g[j, i] + a * (1 - b) * g[j, i + 1]
         + (1 - a) * b * g[j + 1, i] + a * b * g[j + 1, i + 1])
    return float(v)


def _bilinear_f32_loop(g: F32, x0: float, y0: float, cell: float, x: float,
                       y: float) -> float:
    """:func:`_bilinear` of Python floats, compiled: numpy does a Python float times a
    float32 in float32 (the weight rounded to float32 first), so this does, in the
    same order."""
    fi = (x - x0) / cell
    fj = (y - y0) / cell
    if not (math.isfinite(fi) and math.isfinite(fj)):
        raise ValueError("a height asked for at a position that is not finite")
    ny, nx = g.shape
    i = min(max(int(fi), 0), nx - 2)
    j = min(max(int(fj), 0), ny - 2)
    a, b = fi - i, fj - j
    v = (np.float32((1 - a) * (1 - b)) * g[j, i] + np.float32(a * (1 - b)) * g[j, i + 1]
         + np.float32((1 - a) * b) * g[j + 1, i] + np.float32(a * b) * g[j + 1, i + 1])
    return float(v)


_bilinear_f32 = jit(_bilinear_f32_loop)


def _bilinear4_f32_loop(g: F32, x0: float, y0: float, cell: float, xa: float, ya: float,
                        xb: float, yb: float, xc: float, yc: float, xd: float,
                        yd: float) -> tuple[float, float, float, float]:
    """:func:`_bilinear_f32` at four points, in that order (one call from Python, not
    four: the physics asks for its four tyres every 50 ms)."""
    return (_bilinear_f32(g, x0, y0, cell, xa, ya), _bilinear_f32(g, x0, y0, cell, xb, yb),
            _bilinear_f32(g, x0, y0, cell, xc, yc), _bilinear_f32(g, x0, y0, cell, xd, yd))


_bilinear4_f32 = jit(_bilinear4_f32_loop)


#: fields kept built per process (about 100 MB each at the 001 paths' size): runs of one
#: campaign or table on the same field and seed build it once
FIELD_CACHE_SIZE = 2
_built: collections.OrderedDict[tuple[FieldSpec, int], Field] = collections.OrderedDict()
_built_lock = threading.Lock()


def field_for(spec: FieldSpec, seed: int) -> Field:
    """``Field(spec, seed)``, built once per process for the last FIELD_CACHE_SIZE
    (spec, seed): a field is a function of them, and its arrays are made read-only so
    that no run can change the one the next run gets."""
    key = (spec, seed)
    with _built_lock:
        fld = _built.get(key)
        if fld is not None:
            _built.move_to_end(key)
            return fld
    fld = Field(spec, seed)
    for arr in (fld.height, fld.ground, fld.block_max, fld.path.x, fld.path.y, fld.path.s,
                fld.path.tx, fld.path.ty, fld.path.nx, fld.path.ny,
                *vars(fld.plants).values()):
        arr.flags.writeable = False
    with _built_lock:
        _built[key] = fld
        while len(_built) > FIELD_CACHE_SIZE:
            _built.popitem(last=False)
    return fld
