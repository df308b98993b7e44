"""The inner loops of perception, twice: numba-compiled loops, and numpy.

The numba backend is the fast path; the numpy backend needs nothing compiled
and is used when numba is missing or ``ROWPILOT_JIT=0``. Both pass the same
tests; they agree to float32 rounding, not bit for bit (numba is allowed to
contract multiply-adds and to reorder the correlation sums). A given build
and backend is deterministic, so replays are bit-exact. numba's machine code
is cached on disk and loaded or compiled by :func:`warm_up` before the
service's first tick.

Frame kinds: ``KIND_TABLE`` for uint16 frames looked up in a table of camera
depth z_c per raw value (OAK-D subpixel disparity, or depth in mm);
``KIND_DISPARITY`` for float disparity in pixels; ``KIND_DEPTH`` for float
depth in metres. Ops: ``OP_MAX`` keeps the highest z per cell (elevation
map), ``OP_COUNT`` counts points (density grid), ``OP_COUNT_RANGE2`` counts
points weighted by their squared ground range (range-compensated density).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.jit import ENABLED as HAVE_NUMBA
from drivers.jit import jit, jit_parallel, numba, prange

KIND_TABLE, KIND_DISPARITY, KIND_DEPTH = 0, 1, 2
OP_MAX, OP_COUNT, OP_COUNT_RANGE2 = 0, 1, 2

#: the empty value of an elevation map while it is built (finite, so fastmath is safe)
EMPTY = np.float32(-1e30)


# --------------------------------------------------------------------------- pixel binning


#: a pixel the max loop does not bin gets this cell index (negative: its scatter skips it)
NO_CELL = -1
#: the max loop updates the cells of a row from this many stretches in turn
SCATTER_WAYS = 4
#: float32 holds every integer up to this: the max loop's limit on cells and on pixels a row
F32_EXACT_INT = 2**24


def _make_max_loop(kind: int) -> Callable[..., tuple[int, int]]:
    """The elevation-map loop (``OP_MAX``) for one frame kind (a compile-time
    constant): the points, cells and heights of the one-pass loop
    (:func:`_make_count_loop`'s arithmetic), bit for bit.

    Per image row, over the row's candidate span ``ulo[v] <= u < uhi[v]``:
    first the window test alone, for the first and last pixel in their window
    (branch-free, vectorised): the passes after it visit only the stretch
    between them, since no pixel outside it can be counted or binned (the same
    points, counts and cells; a third of a typical span is cut). Then three
    passes over that stretch: z_c by table, division or as is (scalar: a table
    read is a gather); then the window test, the point and its cell,
    branch-free so that the compiler vectorises it (float32 throughout; counts
    summed as float32 and cell numbers computed as float32, exact below
    :data:`F32_EXACT_INT`); then the max into the cells (scalar, skipping
    :data:`NO_CELL`; the max does not depend on the order). Returns (pixels in
    their window, points binned).
    """

    def max_loop(frame: Any, table: Any, k_px_m: float, wlo: Any, whi: Any, us: Any,
                 base: Any, du: Any, tx: float, ty: float, tz: float, x0: float, y0: float,
                 inv_x: float, inv_y: float, zmin: float, zmax: float, v0: int, v1: int,
                 vstep: int, ulo: Any, uhi: Any, out: Any) -> tuple[int, int]:
        nl = out.shape[1]
        fnf = np.float32(out.shape[0])
        fnl = np.float32(nl)
        flat = out.reshape(-1)
        w = frame.shape[1]
        zc_row = np.empty(w, np.float32)
        cell_row = np.empty(w, np.int32)
        z_row = np.empty(w, np.float32)
        dx = du[0]
        dy = du[1]
        dz = du[2]
        one = np.float32(1.0)
        zero = np.float32(0.0)
        no_cell = np.float32(NO_CELL)
        valid = 0
        binned = 0
        for v in range(v0, v1, vstep):
            a = ulo[v]
            n = uhi[v] - a
            if n <= 0:
                continue
            # views from 0: the compiler then knows that no index is negative
            raw_v = frame[v, a:a + n]
            lo_v = wlo[v, a:a + n]
            hi_v = whi[v, a:a + n]
            # the first and last pixel in their window (int32 lanes: 8 to a vector;
            # the row is narrower than F32_EXACT_INT); none: nothing in this row
            first = np.int32(n)
            last = np.int32(-1)
            for i in range(n):
                ok = (raw_v[i] >= lo_v[i]) & (raw_v[i] <= hi_v[i])
                first = min(first, np.int32(i) if ok else np.int32(n))
                last = max(last, np.int32(i) if ok else np.int32(-1))
            if last < first:
                continue
            a += first
            n = last + 1 - first
            raw_v = frame[v, a:a + n]
            lo_v = wlo[v, a:a + n]
            hi_v = whi[v, a:a + n]
            u_v = us[a:a + n]
            zc_v = zc_row[:n]
            cell_v = cell_row[:n]
            z_v = z_row[:n]
            for i in range(n):
                if kind == KIND_TABLE:
                    zc_v[i] = table[raw_v[i]]
                elif kind == KIND_DISPARITY:
                    zc_v[i] = k_px_m / raw_v[i]
                else:
                    zc_v[i] = raw_v[i]
            bx = base[v, 0]
            by = base[v, 1]
            bz = base[v, 2]
            n_valid = zero
            n_binned = zero
            for i in range(n):
                raw = raw_v[i]
                ok = (raw >= lo_v[i]) & (raw <= hi_v[i])
                zc = zc_v[i]
                fu = u_v[i]
                z = tz + zc * (bz + fu * dz)
                x = tx + zc * (bx + fu * dx)
                y = ty + zc * (by + fu * dy)
                fi = (x - x0) * inv_x
                fj = (y - y0) * inv_y
                inside = (ok & (z >= zmin) & (z <= zmax) & (fi >= 0) & (fi < fnf) & (fj >= 0)
                          & (fj < fnl))
                n_valid += one if ok else zero
                n_binned += one if inside else zero
                cell = np.floor(fi) * fnl + np.floor(fj)  # exact: below F32_EXACT_INT
                cell_v[i] = np.int32(cell if inside else no_cell)
                z_v[i] = z
            valid += int(n_valid)
            binned += int(n_binned)
            # SCATTER_WAYS stretches of the row in turn: neighbouring pixels often
            # share a cell, and one read-max-write would wait on the one before
            q = n // SCATTER_WAYS
            # (k >= 0 rather than k != NO_CELL: the compiler then drops the
            # negative-index wrap-around of every update)
            for i in range(q):
                for s in range(SCATTER_WAYS):
                    k = cell_v[i + s * q]
                    if k >= 0:
                        flat[k] = max(flat[k], z_v[i + s * q])
            for i in range(q * SCATTER_WAYS, n):
                k = cell_v[i]
                if k >= 0:
                    flat[k] = max(flat[k], z_v[i])
        return valid, binned

    return max_loop


def _make_count_loop(kind: int, op: int) -> Callable[..., tuple[int, int]]:
    """The counting loop (``OP_COUNT``, ``OP_COUNT_RANGE2``) for one frame kind and op
    (compile-time constants), one pass per pixel; the arguments of
    :func:`_make_max_loop` (``us`` unused)."""

    def count_loop(frame: Any, table: Any, k_px_m: float, wlo: Any, whi: Any, us: Any,
                   base: Any, du: Any, tx: float, ty: float, tz: float, x0: float, y0: float,
                   inv_x: float, inv_y: float, zmin: float, zmax: float, v0: int, v1: int,
                   vstep: int, ulo: Any, uhi: Any, out: Any) -> tuple[int, int]:
        nf = out.shape[0]
        nl = out.shape[1]
        flat = out.reshape(-1)
        dx = du[0]
        dy = du[1]
        dz = du[2]
        valid = 0
        binned = 0
        for v in range(v0, v1, vstep):
            bx = base[v, 0]
            by = base[v, 1]
            bz = base[v, 2]
            for u in range(ulo[v], uhi[v]):
                raw = frame[v, u]
                if raw < wlo[v, u] or raw > whi[v, u]:
                    continue
                if kind == KIND_TABLE:
                    zc = table[raw]
                elif kind == KIND_DISPARITY:
                    zc = k_px_m / raw
                else:
                    zc = raw
                valid += 1
                fu = np.float32(u)
                z = tz + zc * (bz + fu * dz)
                x = tx + zc * (bx + fu * dx)
                y = ty + zc * (by + fu * dy)
                fi = (x - x0) * inv_x
                fj = (y - y0) * inv_y
                if z >= zmin and z <= zmax and fi >= 0 and fi < nf and fj >= 0 and fj < nl:
                    k = int(fi) * nl + int(fj)
                    binned += 1
                    if op == OP_COUNT:
                        flat[k] += 1.0
                    else:
                        flat[k] += (x - tx) * (x - tx) + (y - ty) * (y - ty)
        return valid, binned

    return count_loop


def _make_bin_parallel(inner: Callable[..., tuple[int, int]], op: int
                       ) -> Callable[..., tuple[int, int]]:
    """Image rows dealt round-robin to ``parts.shape[0]`` threads, each into its own
    map (filled here with the op's empty value), then merged (max or sum) into
    ``out``: the same map whatever the thread count for max and counts."""

    def bin_parallel(frame: Any, table: Any, k_px_m: float, wlo: Any, whi: Any, us: Any,
                     base: Any, du: Any, tx: float, ty: float, tz: float, x0: float,
                     y0: float, inv_x: float, inv_y: float, zmin: float, zmax: float, v0: int,
                     v1: int, ulo: Any, uhi: Any, parts: Any, out: Any) -> tuple[int, int]:
        nt = parts.shape[0]
        valid = np.zeros(nt, np.int64)
        binned = np.zeros(nt, np.int64)
        for c in prange(nt):
            part = parts[c]
            part[:] = EMPTY if op == OP_MAX else 0.0
            a, b = inner(frame, table, k_px_m, wlo, whi, us, base, du, tx, ty, tz, x0, y0,
                         inv_x, inv_y, zmin, zmax, v0 + c, v1, nt, ulo, uhi, part)
            valid[c] = a
            binned[c] = b
        flat = out.reshape(-1)
        for c in range(nt):
            part = parts[c].reshape(-1)
            for k in range(flat.shape[0]):
                if op == OP_MAX:
                    flat[k] = max(flat[k], part[k])
                else:
                    flat[k] += part[k]
        return valid.sum(), binned.sum()

    return bin_parallel


_BIN_JIT: dict[tuple[int, int, bool], Callable[..., tuple[int, int]]] = {}


def _bin_jit(kind: int, op: int, parallel: bool = False) -> Callable[..., tuple[int, int]]:
    fn = _BIN_JIT.get((kind, op, parallel))
    if fn is None:
        loop = _make_max_loop(kind) if op == OP_MAX else _make_count_loop(kind, op)
        inner = jit(loop, fastmath=True)
        fn = jit_parallel(_make_bin_parallel(inner, op)) if parallel else inner
        _BIN_JIT[(kind, op, parallel)] = fn
    return fn


def _bin_numpy(frame: Any, kind: int, table: Any, k_px_m: float, win: Any, base: Any,
               du: Any, t: Any, x0: float, y0: float, inv_x: float, inv_y: float,
               zmin: float, zmax: float, idx: Any, op: int, out: Any) -> tuple[int, int]:
    f32 = np.float32
    w = frame.shape[1]
    raw = frame.reshape(-1)[idx]
    wv = win.reshape(-1, 2)[idx]
    inside = (raw >= wv[:, 0]) & (raw <= wv[:, 1])
    raw = raw[inside]
    pix = idx[inside]
    if kind == KIND_TABLE:
        zc = table[raw]
    elif kind == KIND_DISPARITY:
        zc = (f32(k_px_m) / raw).astype(f32)
    else:
        zc = raw.astype(f32)
    b = base[pix // w]
    fu = (pix % w).astype(f32)
    z = t[2] + zc * (b[:, 2] + fu * du[2])
    x = t[0] + zc * (b[:, 0] + fu * du[0])
    y = t[1] + zc * (b[:, 1] + fu * du[1])
    fi = (x - f32(x0)) * f32(inv_x)
    fj = (y - f32(y0)) * f32(inv_y)
    nf, nl = out.shape
    keep = (z >= zmin) & (z <= zmax) & (fi >= 0) & (fi < nf) & (fj >= 0) & (fj < nl)
    k = fi[keep].astype(np.int64) * nl + fj[keep].astype(np.int64)
    flat = out.reshape(-1)
    if op == OP_MAX:
        np.maximum.at(flat, k, z[keep])
    elif op == OP_COUNT:
        np.add.at(flat, k, f32(1.0))
    else:
        ddx, ddy = x[keep] - t[0], y[keep] - t[1]
        np.add.at(flat, k, ddx * ddx + ddy * ddy)
    return int(zc.size), int(keep.sum())


# --------------------------------------------------------------------------- frame check


def _any_nonzero_loop(a: Any) -> bool:
    # from the bottom row up (the ground nearest the camera: seldom all invalid), a
    # whole row at a time (branch-free, so that the compiler vectorises it)
    for v in range(a.shape[0] - 1, -1, -1):
        row = a[v]
        hit = False
        for u in range(row.shape[0]):
            hit |= row[u] != 0
        if hit:
            return True
    return False


_any_nonzero_jit = jit(_any_nonzero_loop)


def any_nonzero(a: npt.NDArray[Any]) -> bool:
    """Whether any element of the 2-D array ``a`` is non-zero; compiled, it stops at
    the first row with one (numpy's ``any`` reads the whole frame)."""
    if HAVE_NUMBA and a.ndim == 2:
        return bool(_any_nonzero_jit(a))
    return bool(a.any())


def _count_not_nan_loop(a: Any) -> int:
    n = 0
    for i in range(a.shape[0]):
        row = a[i]
        for j in range(row.shape[0]):
            n += row[j] == row[j]
    return n


_count_not_nan_jit = jit(_count_not_nan_loop)


# --------------------------------------------------------------------------- 1x3 median


def _median3_loop(m: Any, raw: Any, out: Any) -> None:
    """Median along axis 0 over the non-blank of (i-1, i, i+1); border cells use
    the neighbours they have; all blank stays blank (NaN). ``m`` is the map as
    built (float32, :data:`EMPTY` = blank); ``raw`` receives it as float64 with
    NaN for blanks, ``out`` the smoothed map.

    Branch-free over a map row, so that the compiler vectorises it: of two
    non-blank cells the mean, of one the cell itself, both as the sum of the
    non-blank (blanks as 0.0, which adds exactly: a height is never -0.0); of
    three the min/max median."""
    nf = m.shape[0]
    nl = m.shape[1]
    for i in range(nf):
        mi = m[i]
        ri = raw[i]
        for j in range(nl):
            ri[j] = mi[j] if mi[j] != EMPTY else np.nan
    blank = np.empty(nl)
    blank[:] = np.nan
    for i in range(nf):
        ra = raw[i]
        rb = raw[i - 1] if i > 0 else blank
        rc = raw[i + 1] if i + 1 < nf else blank
        oi = out[i]
        for j in range(nl):
            a = ra[j]
            b = rb[j]
            c = rc[j]
            va = a == a
            vb = b == b
            vc = c == c
            n = np.int8(va) + np.int8(vb) + np.int8(vc)
            total = (b if vb else 0.0) + (a if va else 0.0) + (c if vc else 0.0)
            med = max(min(b, a), min(max(b, a), c))
            mean = 0.5 * total if n == 2 else total
            oi[j] = med if n == 3 else (mean if n > 0 else np.nan)


_median3_jit = jit(_median3_loop)


def _median3_numpy(m: Any, raw: Any, out: Any) -> None:
    raw[:] = np.where(m == EMPTY, np.nan, m.astype(np.float64))
    pad = np.full((m.shape[0] + 2, m.shape[1]), np.nan)
    pad[1:-1] = raw
    stack = np.stack([pad[:-2], pad[1:-1], pad[2:]])
    s = np.sort(stack, axis=0)  # NaN sorts last
    n = np.count_nonzero(~np.isnan(stack), axis=0)
    res = np.where(n == 3, s[1], np.where(n == 2, 0.5 * (s[0] + s[1]), s[0]))
    out[:] = np.where(n == 0, np.nan, res)


# --------------------------------------------------------------------------- correlation

NO_VARIANCE = 1e-12


def _ncc_loop(hv: Any, mv: Any, g: Any, n_delays: int, min_valid: int, out: Any) -> None:
    """Pearson correlation of the model ``g`` with the window at each delay tau.

    ``hv`` is the cross-section with blanks set to 0 and ``mv`` its mask (1 =
    not blank): the sums run over the non-blank cells only, without a branch,
    so the compiler vectorises them. A window with fewer than ``min_valid``
    non-blank cells, or with no variance, gives NaN."""
    m = g.shape[0]
    for tau in range(n_delays):
        n = 0.0
        sh = 0.0
        sg = 0.0
        shh = 0.0
        sgg = 0.0
        shg = 0.0
        for i in range(m):
            a = hv[tau + i]
            w = mv[tau + i]
            gi = g[i]
            n += w
            sh += a
            sg += w * gi
            shh += a * a
            sgg += w * gi * gi
            shg += a * gi
        if n < min_valid:
            out[tau] = np.nan
            continue
        vh = shh - sh * sh / n
        vg = sgg - sg * sg / n
        if vh <= NO_VARIANCE or vg <= NO_VARIANCE:
            out[tau] = np.nan
            continue
        out[tau] = (shg - sh * sg / n) / math.sqrt(vh * vg)


def _ncc_numpy(h: Any, g: Any, n_delays: int, min_valid: int, out: Any) -> None:
    m = g.shape[0]
    win = np.lib.stride_tricks.sliding_window_view(h, m)[:n_delays]
    ok = ~np.isnan(win)
    hv = np.where(ok, win, 0.0)
    gv = np.where(ok, g[None, :], 0.0)
    n = ok.sum(axis=1)
    sh, sg = hv.sum(axis=1), gv.sum(axis=1)
    shh, sgg, shg = (hv * hv).sum(axis=1), (gv * gv).sum(axis=1), (hv * gv).sum(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        nn = np.maximum(n, 1)
        vh = shh - sh * sh / nn
        vg = sgg - sg * sg / nn
        c = (shg - sh * sg / nn) / np.sqrt(vh * vg)
    bad = (n < min_valid) | (vh <= NO_VARIANCE) | (vg <= NO_VARIANCE)
    out[:] = np.where(bad, np.nan, c)


def _best_tau_loop(c: Any) -> tuple[float, float]:
    """Max of the correlation curve and its sub-cell position (parabola through
    the neighbours; NaN, NaN when every delay is unusable)."""
    n = c.shape[0]
    t = -1
    best = -2.0
    for i in range(n):
        if c[i] == c[i] and c[i] > best:
            best = c[i]
            t = i
    if t < 0:
        return np.nan, np.nan
    frac = 0.0
    if 0 < t < n - 1:
        a = c[t - 1]
        b = c[t + 1]
        den = a - 2.0 * best + b
        if a == a and b == b and den < 0.0:
            frac = min(0.5, max(-0.5, 0.5 * (a - b) / den))
    return best, t + frac


_ncc_jit = jit(_ncc_loop, fastmath=True)
_best_tau_jit = jit(_best_tau_loop)


def _search_loop(smooth: Any, g: Any, n_delays: int, min_valid: int, rows: Any,
                 threshold: float, stop_at_first: bool, best_c: Any, tau: Any,
                 curve: Any) -> int:
    nl = smooth.shape[1]
    c = np.empty(n_delays)
    hv = np.empty(nl)
    mv = np.empty(nl)
    for k in range(rows.shape[0]):
        row = smooth[rows[k]]
        for j in range(nl):
            ok = row[j] == row[j]
            hv[j] = row[j] if ok else 0.0
            mv[j] = 1.0 if ok else 0.0
        _ncc_jit(hv, mv, g, n_delays, min_valid, c)
        b, t = _best_tau_jit(c)
        best_c[k] = b
        tau[k] = t
        if stop_at_first and b > threshold:
            curve[:] = c
            return k + 1
    n: int = rows.shape[0]
    return n


_search_jit = jit(_search_loop)


# --------------------------------------------------------------------------- backends


#: a compiled binning loop and the arguments it takes before the frame's own
_BinCall = tuple[Callable[..., tuple[int, int]], tuple[Any, ...]]


class Kernels:
    """One backend's kernels behind one interface (this one: numpy)."""

    name = "numpy"

    def bin_points(self, frame: npt.NDArray[Any], unit: Any, proj: Any, cell_x: float,
                   cell_y: float, op: int, out: npt.NDArray[np.float32]) -> tuple[int, int]:
        """Bin a frame's pixels that can reach the projection's box into ``out``
        (float32, (forward, lateral) cells, holding :data:`EMPTY` for max or 0
        for counts where nothing is yet). Returns (pixels in their window,
        points binned)."""
        kind, table, win = proj.windows(unit)
        b = proj.box
        return _bin_numpy(frame, kind, table, proj.k_px_m, win, proj.base, proj.du, proj.t32,
                          b.x_min, b.y_min, 1.0 / cell_x, 1.0 / cell_y, b.z_min, b.z_max,
                          proj.candidates, op, out)

    def count_not_nan(self, a: npt.NDArray[np.float64]) -> int:
        """How many elements of the 2-D array ``a`` are not NaN (a map's filled cells)."""
        return int(np.count_nonzero(~np.isnan(a)))

    def median3(self, m: npt.NDArray[np.float32], raw: npt.NDArray[np.float64],
                out: npt.NDArray[np.float64]) -> None:
        """1 x 3 median along the travel axis over non-blank neighbours; ``m`` as
        built (:data:`EMPTY` = blank), ``raw`` gets it with NaN blanks."""
        _median3_numpy(m, raw, out)

    def search(self, smooth: npt.NDArray[np.float64], g: npt.NDArray[np.float64],
               n_delays: int, min_valid: int, rows: npt.NDArray[np.int64], threshold: float,
               stop_at_first: bool, best_c: npt.NDArray[np.float64],
               tau: npt.NDArray[np.float64], curve: npt.NDArray[np.float64]) -> int:
        """Fit the model to the cross-sections ``rows`` in order.

        Fills ``best_c[k]`` (NaN: unusable) and ``tau[k]`` (sub-cell delay) for
        every row tried; with ``stop_at_first``, stops at the first whose best
        c exceeds ``threshold`` and leaves its correlation curve in ``curve``.
        Returns the number of rows tried.
        """
        c = np.empty(n_delays)
        for k in range(rows.size):
            _ncc_numpy(smooth[rows[k]], g, n_delays, min_valid, c)
            best_c[k], tau[k] = _best_tau_loop(c)
            if stop_at_first and best_c[k] > threshold:
                curve[:] = c
                return k + 1
        return int(rows.size)


class NumbaKernels(Kernels):
    """The compiled loops; ``threads > 1`` bins a frame on that many threads."""

    name = "numba"

    def __init__(self, threads: int = 1) -> None:
        self.threads = max(1, threads)
        self._parts: dict[tuple[int, ...], npt.NDArray[np.float32]] = {}
        self._calls: dict[tuple[int, Any, float, float, int], tuple[Any, _BinCall]] = {}
        self._split: dict[tuple[int, Any], tuple[Any, npt.NDArray[Any], npt.NDArray[Any],
                                                 npt.NDArray[np.float32]]] = {}

    def _bin_call(self, proj: Any, unit: Any, cell_x: float, cell_y: float, op: int
                  ) -> _BinCall:
        """The loop and its leading arguments for one projection, unit, cell size and
        op, built once; the windows split into contiguous lo and hi once per
        projection and unit."""
        key = (id(proj), unit, cell_x, cell_y, op)
        got = self._calls.get(key)
        if got is not None and got[0] is proj:
            return got[1]
        kind, table, win = proj.windows(unit)
        split = self._split.get((id(proj), unit))
        if split is None or split[0] is not proj:
            split = self._split[(id(proj), unit)] = (
                proj, np.ascontiguousarray(win[..., 0]), np.ascontiguousarray(win[..., 1]),
                np.arange(win.shape[1], dtype=np.float32))
        t, b = proj.t32, proj.box
        f32 = np.float32
        args = (table, f32(proj.k_px_m), *split[1:], proj.base, proj.du, t[0], t[1], t[2],
                f32(b.x_min), f32(b.y_min), f32(1.0 / cell_x), f32(1.0 / cell_y),
                f32(b.z_min), f32(b.z_max), proj.v0, proj.v1)
        call = (_bin_jit(kind, op, self.threads > 1), args)
        self._calls[key] = (proj, call)  # proj held, so that its id is not reused
        return call

    def bin_points(self, frame: npt.NDArray[Any], unit: Any, proj: Any, cell_x: float,
                   cell_y: float, op: int, out: npt.NDArray[np.float32]) -> tuple[int, int]:
        if op == OP_MAX and max(out.size, frame.shape[1]) > F32_EXACT_INT:
            raise ValueError(f"the max loop counts cells and pixels a row in float32: at "
                             f"most {F32_EXACT_INT}")
        fn, args = self._bin_call(proj, unit, cell_x, cell_y, op)
        if self.threads == 1:
            return fn(frame, *args, 1, proj.ulo, proj.uhi, out)
        shape = (self.threads, *out.shape)
        parts = self._parts.get(shape)
        if parts is None:
            parts = self._parts[shape] = np.empty(shape, np.float32)
        return fn(frame, *args, proj.ulo, proj.uhi, parts, out)

    def count_not_nan(self, a: npt.NDArray[np.float64]) -> int:
        return int(_count_not_nan_jit(a))

    def median3(self, m: npt.NDArray[np.float32], raw: npt.NDArray[np.float64],
                out: npt.NDArray[np.float64]) -> None:
        _median3_jit(m, raw, out)

    def search(self, smooth: npt.NDArray[np.float64], g: npt.NDArray[np.float64],
               n_delays: int, min_valid: int, rows: npt.NDArray[np.int64], threshold: float,
               stop_at_first: bool, best_c: npt.NDArray[np.float64],
               tau: npt.NDArray[np.float64], curve: npt.NDArray[np.float64]) -> int:
        n = _search_jit(smooth, g, n_delays, min_valid, rows, threshold, stop_at_first,
                        best_c, tau, curve)
        return int(n)


def backend(name: str = "auto", threads: int = 1) -> Kernels:
    """``numba``, ``numpy`` or ``auto``: numba when available and enabled, unless
    ``ROWPILOT_KERNELS=numpy`` asks for the plain path."""
    if name == "auto":
        name = os.environ.get("ROWPILOT_KERNELS", "auto")
    if name == "numba" or (name == "auto" and HAVE_NUMBA):
        if numba is None or not HAVE_NUMBA:
            raise RuntimeError("numba is not installed, or ROWPILOT_JIT=0 turned it off")
        return NumbaKernels(threads)
    if name in ("numpy", "auto"):
        return Kernels()
    raise ValueError(f"unknown kernel backend {name!r}")


def warm_up(k: Kernels, projections: tuple[Any, ...] = (), ops: tuple[int, ...] = (OP_MAX,)
            ) -> None:
    """Compile (or load from the on-disk cache) what the service will call, so that
    the first tick does not pay for it."""
    for proj in projections:  # check_frame's, whichever the backend
        any_nonzero(np.zeros((proj.cal.height_px, proj.cal.width_px), np.uint16))
    if not isinstance(k, NumbaKernels):
        return
    from drivers.samples import DepthUnit

    for proj in projections:
        for unit in DepthUnit:
            dtype = np.uint16 if unit in (DepthUnit.DISPARITY_SUBPX8, DepthUnit.DEPTH_MM) \
                else np.float32
            frame = np.zeros((proj.cal.height_px, proj.cal.width_px), dtype)
            for op in ops:
                k.bin_points(frame, unit, proj, 1.0, 1.0, op, np.zeros((2, 2), np.float32))
    m = np.zeros((3, 3), np.float32)
    k.median3(m, np.zeros((3, 3)), np.zeros((3, 3)))
    k.count_not_nan(np.zeros((3, 3)))
    k.search(np.zeros((2, 8)), np.zeros(4), 2, 1, np.zeros(1, np.int64), 0.5, True,
             np.zeros(1), np.zeros(1), np.zeros(2))


