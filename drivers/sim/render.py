"""An OAK-D-like stereo camera rendered by ray casting against the field's heights.

For each pixel of the left (reference) camera, the ray is marched through the
slab of heights the field spans and stopped where it first goes below the
surface (secant refinement between the last two samples). The column's
pixels are processed bottom to top, each starting just before the hit of the
pixel below it: in a height field the hit distance grows up a column, so the
march is short. With ``render_scale`` 2 or 4 the rays are cast through the centres
of 2 x 2 or 4 x 4 pixel blocks (4 or 16 times fewer rays), and noise and the
left-right check are still applied per pixel. A block's pixels are either
``flat`` (each at its ray's disparity) or ``sloped`` (the wavefront renderer only;
the column renderer refuses them): on the tangent plane of the
surface at its ray's hit (the field's bilinear heights give the plane), whose
disparity is affine in the pixel, so a sloped block is exact wherever the surface
is flat across it; a surface seen edge on, or steeper than :data:`SLOPE_MAX_PX`,
is flat. The scenarios' ``auto`` (``pipeline.config.scenario.render_scale``) takes
4 x 4 sloped blocks at 640x400 and 2 x 2 flat ones at 320x200;
``bench/render_tolerance.py`` measures both within the simulator's tolerance
(4 x 4 flat blocks are not).
Camera depth becomes disparity ``f * b / z`` with Gaussian disparity noise
(so depth noise grows with the square of range), pixels hidden from the right
camera are invalidated (left-right check), small disparities
(far range, sky) are invalid, and the result is quantised to 1/8 px as the
OAK-D's subpixel mode delivers it (uint16, raw = 8 * d).

Two renderers (``StereoRenderer(renderer=...)``, the scenario's ``sim.renderer``):

- ``wavefront`` (the default): the same march, done a pixel row at a time from
  the bottom of the image up (every pixel still starts from the hit of the one
  below it), starting half a step before that hit and backing off one step at a
  time; the disparity pass runs the left-right check once per row of ray blocks
  and divides once per ray. Serial, no fastmath: the same bits on any machine
  and for any ``NUMBA_NUM_THREADS``.
- ``column``: the previous renderer (a column per thread, fastmath, 1.5 steps
  of margin, 4-step back-off), kept so that ``bench/sim_speed.py`` and the tests
  compare the two in one run.

A view (:meth:`StereoRenderer.set_view`, the scenario's ``sim.camera_view``) has the
wavefront renderer cast only the rays a reader of the frames can use: in each row
from the first column it reads, out to the farthest depth it reads; the pixels it
reads keep their bits (a sloped block's pixel within ``SLOPE_MAX_PX * (scale - 1)``
of its ray's disparity: the view casts that much further).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from drivers import geometry
from drivers.jit import jit, jit_inline, jit_parallel, prange
from drivers.samples import CameraCalibration
from drivers.settings import Mount
from drivers.sim.field import BLOCK_CELLS, Field

SUBPX = 8.0
RAW_MAX = 65535.0  # the largest raw subpixel disparity (uint16)
NOISE_BANK_SIZE = 1 << 20  # standard normals, indexed with a per-frame offset
MARGIN_STEPS = 1.5  # a pixel's march starts this many steps before the hit of the one below
STEP_CELLS = 1.5  # march step in height-grid cells (the hit is refined by a secant)
#: the wavefront renderer's margin and back-off, in march steps (see the module's doc)
WAVEFRONT_MARGIN_STEPS = 0.5
WAVEFRONT_BACKOFF_STEPS = 1.0
RENDERERS = ("wavefront", "column")
RENDER_SCALES = (1, 2, 4)  # the sides (px) of the pixel blocks a ray can be cast through
#: a block's pixels: at its ray's disparity (flat) or on its slope (sloped, see the doc)
BLOCKS = ("flat", "sloped")
#: the steepest slope a sloped block keeps (px of disparity per px, across and down): a
#: pixel is then within SLOPE_MAX_PX * (scale - 1) of its ray's disparity
SLOPE_MAX_PX = 0.25
#: the least a sloped block's surface faces its ray: -(n . D) of the upward normal
#: (-dh/dx, -dh/dy, 1) and the ray (z_c = 1); less, seen edge on: flat
SLOPE_MIN_FACING = 1e-3
#: a view's margin beyond the smallest disparity its reader keeps (px): its window's
#: rounding and the quantisation's half step, with room to spare
VIEW_MARGIN_PX = 0.25


def _height(g: npt.NDArray[np.float32], x0: float, y0: float, inv: float, x: float,
            y: float) -> float:
    fi = (x - x0) * inv
    fj = (y - y0) * inv
    ny, nx = g.shape
    if fi < 0.0 or fj < 0.0 or fi >= nx - 1 or fj >= ny - 1:
        return -1e9
    i = int(fi)
    j = int(fj)
    a = fi - i
    b = fj - j
    return float((1 - a) * (1 - b) * g[j, i] + a * (1 - b) * g[j, i + 1]
                 + (1 - a) * b * g[j + 1, i] + a * b * g[j + 1, i + 1])


_height_jit = jit_inline(_height)


def _gradient(g: npt.NDArray[np.float32], x0: float, y0: float, inv: float, x: float,
              y: float) -> tuple[float, float]:
    """The slope (dh/dx, dh/dy) of :func:`_height`'s bilinear surface at (x, y); 0, 0
    outside the grid."""
    fi = (x - x0) * inv
    fj = (y - y0) * inv
    ny, nx = g.shape
    if fi < 0.0 or fj < 0.0 or fi >= nx - 1 or fj >= ny - 1:
        return 0.0, 0.0
    i = int(fi)
    j = int(fj)
    a = fi - i
    b = fj - j
    dha = (1 - b) * (g[j, i + 1] - g[j, i]) + b * (g[j + 1, i + 1] - g[j + 1, i])
    dhb = (1 - a) * (g[j + 1, i] - g[j, i]) + a * (g[j + 1, i + 1] - g[j, i + 1])
    return float(dha * inv), float(dhb * inv)


_gradient_jit = jit_inline(_gradient)


def _raycast_loop(g: npt.NDArray[np.float32], bmax: npt.NDArray[np.float32], block: int,
                  x0: float, y0: float, cell: float,
                  zmin: float, zmax: float, ox: float, oy: float, oz: float,
                  R: npt.NDArray[np.float64], rays: npt.NDArray[np.float64], max_s: float,
                  out: npt.NDArray[np.float32]) -> None:
    H = out.shape[0]
    W = out.shape[1]
    inv = 1.0 / cell
    inv_b = 1.0 / (cell * block)
    nbj = bmax.shape[0]
    nbi = bmax.shape[1]
    for u in prange(W):
        prev = -1.0
        for v in range(H - 1, -1, -1):
            rx = rays[v, u, 0]
            ry = rays[v, u, 1]
            rz = rays[v, u, 2]
            dx = R[0, 0] * rx + R[0, 1] * ry + R[0, 2] * rz
            dy = R[1, 0] * rx + R[1, 1] * ry + R[1, 2] * rz
            dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2] * rz
            if oz > zmax:
                if dz >= 0.0:
                    out[v, u] = 0.0
                    prev = -1.0
                    continue
                s0 = (zmax - oz) / dz
            else:
                s0 = 0.0
            s1 = max_s
            if dz < 0.0:
                s1 = min(max_s, (zmin - oz) / dz)
            elif dz > 0.0:  # going up: nothing is hit once above the highest point
                s1 = min(max_s, (zmax - oz) / dz)
            if s1 <= s0:
                out[v, u] = 0.0
                prev = -1.0
                continue
            hor = math.sqrt(dx * dx + dy * dy)
            step = STEP_CELLS * cell / max(hor, 1e-6)
            coarse = block * cell / max(hor, 1e-6)
            s = s0
            if prev > 0.0:
                s = max(s0, prev - MARGIN_STEPS * step)
            f = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
            while f <= 0.0 and s > s0:  # started below the surface: back off
                s = max(s0, s - 4.0 * step)
                f = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
            hit = -1.0
            if f <= 0.0:
                hit = s
            else:
                while s < s1:
                    # empty-space skipping: a block's length at once while the ray
                    # stays above the highest point around it
                    bi = int((ox + s * dx - x0) * inv_b)
                    bj = int((oy + s * dy - y0) * inv_b)
                    top = -1e9
                    if 0 <= bi < nbi and 0 <= bj < nbj:
                        top = bmax[bj, bi]
                    if min(oz + s * dz, oz + (s + coarse) * dz) > top:
                        s += coarse
                        f = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
                        continue
                    s2 = s + step
                    f2 = oz + s2 * dz - _height_jit(g, x0, y0, inv, ox + s2 * dx, oy + s2 * dy)
                    if f2 <= 0.0:
                        hit = s + step * f / (f - f2)
                        break
                    s = s2
                    f = f2
            out[v, u] = hit if hit > 0.0 else 0.0
            # a ray that reached the end of its march without a hit: the one above it
            # cannot hit nearer (the column's hits only grow upward) so it starts there too
            prev = hit if hit > 0.0 else s


_raycast = jit_parallel(_raycast_loop, fastmath=True)


def _disparity_loop(zc: npt.NDArray[np.float32], scale: int, k_px_m: float, min_disp: float,
                    noise: npt.NDArray[np.float32], offset: int, sigma_px: float,
                    out: npt.NDArray[np.uint16]) -> None:
    """Depth (at 1/scale resolution) to noisy, quantised, full-resolution disparity
    with the left-right occlusion check."""
    H = out.shape[0]
    W = out.shape[1]
    mask = noise.shape[0] - 1  # a power of two
    for v in prange(H):
        reach = 1e18  # leftmost right-image column seen so far, scanning right to left
        base = offset + v * W
        vz = v // scale
        for u in range(W - 1, -1, -1):
            z = zc[vz, u // scale]
            if z <= 0.0:
                out[v, u] = 0
                continue
            d = k_px_m / z
            xr = u - d
            if xr >= reach - 0.5:  # hidden from the right camera by something nearer
                out[v, u] = 0
                continue
            reach = min(reach, xr)
            if xr < 0.0:  # outside the right camera's view
                out[v, u] = 0
                continue
            dn = d + sigma_px * noise[(base + u) & mask]
            if dn < min_disp:
                out[v, u] = 0
            else:
                out[v, u] = min(65535, int(dn * SUBPX + 0.5))


_disparity = jit_parallel(_disparity_loop)


def _wavefront_loop(g: npt.NDArray[np.float32], bmax: npt.NDArray[np.float32], block: int,
                    x0: float, y0: float, cell: float, zmin: float, zmax: float, ox: float,
                    oy: float, oz: float, R: npt.NDArray[np.float64],
                    rays: npt.NDArray[np.float64], col0: npt.NDArray[np.int64],
                    zlim: npt.NDArray[np.float64], out: npt.NDArray[np.float32],
                    sloped: bool, k_fx: float, k_fy: float,
                    slope: npt.NDArray[np.float32]) -> None:
    """Camera depth z_c (m, 0: no hit) of every ray, a pixel row at a time from the
    bottom up; the march of :func:`_raycast_loop` with the wavefront margin and
    back-off. Row v's rays left of ``col0[v]`` are not cast and the others march to
    ``zlim[v]`` (the view; all and max range without one). A copy, not an inline
    function shared with the column renderer: that compiles about 30 % slower here,
    and the column renderer stays as it was.

    A row is three passes over its rays: each ray's set-up and first height (no ray
    waits on another), the march from there, and with ``sloped`` the slopes at the
    hits; the arithmetic of one pass over each ray in turn, so the same bits, and
    about 10 % faster (the set-ups and slopes of neighbouring rays overlap)."""
    H = out.shape[0]
    W = out.shape[1]
    inv = 1.0 / cell
    inv_b = 1.0 / (cell * block)
    nbj = bmax.shape[0]
    nbi = bmax.shape[1]
    prev = np.full(W, -1.0)  # per column: the hit (or end of march) of the ray below
    # per ray of the row: direction, march interval, step, coarse step, start, height
    # above the surface there, cast (False: nothing to march), hit (m of z_c, or -1)
    r_dx = np.zeros(W)
    r_dy = np.zeros(W)
    r_dz = np.zeros(W)
    r_s0 = np.zeros(W)
    r_s1 = np.zeros(W)
    r_step = np.zeros(W)
    r_coarse = np.zeros(W)
    r_s = np.zeros(W)
    r_f = np.zeros(W)
    r_go = np.zeros(W, np.bool_)
    r_hit = np.zeros(W)
    for v in range(H - 1, -1, -1):
        max_s = zlim[v]
        c0 = min(col0[v], W)
        for u in range(c0):
            out[v, u] = 0.0
            prev[u] = -1.0
        for u in range(c0, W):  # 1. set-up and the first height
            rx = rays[v, u, 0]
            ry = rays[v, u, 1]
            rz = rays[v, u, 2]
            dx = R[0, 0] * rx + R[0, 1] * ry + R[0, 2] * rz
            dy = R[1, 0] * rx + R[1, 1] * ry + R[1, 2] * rz
            dz = R[2, 0] * rx + R[2, 1] * ry + R[2, 2] * rz
            r_dx[u] = dx
            r_dy[u] = dy
            r_dz[u] = dz
            go = True
            s0 = 0.0
            if oz > zmax:
                if dz >= 0.0:
                    go = False
                else:
                    s0 = (zmax - oz) / dz
            s1 = max_s
            if dz < 0.0:
                s1 = min(max_s, (zmin - oz) / dz)
            elif dz > 0.0:
                s1 = min(max_s, (zmax - oz) / dz)
            if s1 <= s0:
                go = False
            r_go[u] = go
            if not go:
                continue
            hor = max(math.sqrt(dx * dx + dy * dy), 1e-6)
            step = STEP_CELLS * cell / hor
            s = s0
            p = prev[u]
            if p > 0.0:
                s = max(s0, p - WAVEFRONT_MARGIN_STEPS * step)
            r_s0[u] = s0
            r_s1[u] = s1
            r_step[u] = step
            r_coarse[u] = block * cell / hor
            r_s[u] = s
            r_f[u] = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
        for u in range(c0, W):  # 2. the march
            if not r_go[u]:
                out[v, u] = 0.0
                prev[u] = -1.0
                continue
            dx = r_dx[u]
            dy = r_dy[u]
            dz = r_dz[u]
            s0 = r_s0[u]
            s1 = r_s1[u]
            step = r_step[u]
            coarse = r_coarse[u]
            s = r_s[u]
            f = r_f[u]
            while f <= 0.0 and s > s0:  # started below the surface: back off
                s = max(s0, s - WAVEFRONT_BACKOFF_STEPS * step)
                f = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
            hit = -1.0
            if f <= 0.0:
                hit = s
            else:
                while s < s1:
                    bi = int((ox + s * dx - x0) * inv_b)
                    bj = int((oy + s * dy - y0) * inv_b)
                    top = -1e9
                    if 0 <= bi < nbi and 0 <= bj < nbj:
                        top = bmax[bj, bi]
                    if min(oz + s * dz, oz + (s + coarse) * dz) > top:
                        s += coarse
                        f = oz + s * dz - _height_jit(g, x0, y0, inv, ox + s * dx, oy + s * dy)
                        continue
                    s2 = s + step
                    f2 = oz + s2 * dz - _height_jit(g, x0, y0, inv, ox + s2 * dx, oy + s2 * dy)
                    if f2 <= 0.0:
                        hit = s + step * f / (f - f2)
                        break
                    s = s2
                    f = f2
            out[v, u] = hit if hit > 0.0 else 0.0
            prev[u] = hit if hit > 0.0 else s
            r_hit[u] = hit
        if not sloped:
            continue
        for u in range(c0, W):  # 3. the slopes
            if not r_go[u]:
                continue  # (nothing reads a ray's slope where it has no depth)
            # the disparity's change per pixel across and down on the surface's
            # tangent plane n.X = c at the hit: d = k n.r / c (camera frame, z_c = 1
            # rays), 0 for a surface seen edge on or steeper than SLOPE_MAX_PX
            hit = r_hit[u]
            su = 0.0
            sv = 0.0
            if hit > 0.0:
                dx = r_dx[u]
                dy = r_dy[u]
                dz = r_dz[u]
                gx, gy = _gradient_jit(g, x0, y0, inv, ox + hit * dx, oy + hit * dy)
                nd = dz - gx * dx - gy * dy  # (-gx, -gy, 1) . D: < 0 facing the camera
                if nd < -SLOPE_MIN_FACING:
                    c = hit * nd
                    su = k_fx * (R[2, 0] - gx * R[0, 0] - gy * R[1, 0]) / c
                    sv = k_fy * (R[2, 1] - gx * R[0, 1] - gy * R[1, 1]) / c
                    if abs(su) > SLOPE_MAX_PX or abs(sv) > SLOPE_MAX_PX:
                        su = 0.0
                        sv = 0.0
            slope[v, u, 0] = su
            slope[v, u, 1] = sv


_wavefront = jit(_wavefront_loop)


#: a pixel's disparity where it has none (no hit, hidden, outside the right camera):
#: far below any minimum disparity, so the quantisation's test drops it
_NO_DISPARITY = -1e9


def _disparity_rows_loop(zc: npt.NDArray[np.float32], sloped: bool,
                         slope: npt.NDArray[np.float32], scale: int, k_px_m: float,
                         min_disp: float, noise: npt.NDArray[np.float32], offset: int,
                         sigma_px: float, col0: npt.NDArray[np.int64],
                         out: npt.NDArray[np.uint16]) -> None:
    """As :func:`_disparity_loop`, bit for bit with flat blocks: the left-right check
    of a row of ray blocks is done once for its ``scale`` pixel rows (on the block
    row's middle), ``f * b / z`` once per ray, then noise and quantisation per pixel.
    With ``sloped`` each block's pixels lie on the tangent plane of the surface at its
    ray's hit: ``slope`` holds per ray the disparity's change per pixel across and
    down (:func:`_wavefront_loop`). The rays left of ``col0`` (per ray row) were not
    cast: their pixels are invalid."""
    W = out.shape[1]
    h = zc.shape[0]
    w = zc.shape[1]
    mask = noise.shape[0] - 1  # a power of two
    half = 0.5 * (scale - 1)
    d = np.zeros(W)  # the block row's middle, per pixel column (px, or _NO_DISPARITY)
    sv_u = np.zeros(W)  # the slope down, per pixel column (px/px; 0: flat)
    for vz in range(h):
        c0 = min(col0[vz], w)
        if c0 == w:  # nothing cast in this row
            for r in range(scale):
                out[vz * scale + r, :] = 0
            continue
        u0 = c0 * scale
        n = W - u0
        # views from 0: the compiler then knows that no index is negative (and
        # vectorises the per-pixel loop below)
        d_v = d[u0:]
        sv_v = sv_u[u0:]
        for j in range(w - c0):  # each ray's disparity on its block's pixel columns
            z = zc[vz, c0 + j]
            sv = slope[vz, c0 + j, 1] if sloped else 0.0
            su = slope[vz, c0 + j, 0] if sloped else 0.0
            dd = k_px_m / z if z > 0.0 else 0.0
            for k in range(scale):
                sv_v[j * scale + k] = sv
                d_v[j * scale + k] = dd + su * (k - half) if z > 0.0 else _NO_DISPARITY
        # the left-right check, right to left: a pixel with a disparity (> -1 px:
        # d > 0 and |su| * (k - half) <= SLOPE_MAX_PX * 1.5) keeps it if it is the
        # leftmost in the right image so far and inside the right image
        reach = 1e18  # leftmost right-image column seen so far
        for i in range(n - 1, -1, -1):
            du = d_v[i]
            if du == _NO_DISPARITY:
                continue
            xr = (u0 + i) - du
            if xr >= reach - 0.5:  # hidden from the right camera by something nearer
                d_v[i] = _NO_DISPARITY
                continue
            reach = xr
            if xr < 0.0:  # outside the right camera's view
                d_v[i] = _NO_DISPARITY
        for r in range(scale):
            v = vz * scale + r
            dv = r - half
            orow = out[v]
            for u in range(u0):
                orow[u] = 0
            o_v = orow[u0:]
            start = (offset + v * W + u0) & mask
            if start + n <= mask + 1:  # the row's noise is contiguous in the bank
                nz = noise[start:start + n]
                for i in range(n):
                    dn = d_v[i] + sv_v[i] * dv + sigma_px * nz[i]
                    q = np.int32(min(max(dn * SUBPX + 0.5, 0.0), RAW_MAX))
                    o_v[i] = q if dn >= min_disp else 0
            else:
                for i in range(n):
                    dn = d_v[i] + sv_v[i] * dv + sigma_px * noise[(start + i) & mask]
                    q = np.int32(min(max(dn * SUBPX + 0.5, 0.0), RAW_MAX))
                    o_v[i] = q if dn >= min_disp else 0


_disparity_rows = jit(_disparity_rows_loop)


@dataclass(frozen=True)
class Pose:
    """Vehicle pose in the world: position of the reference point (on the
    ground), yaw (heading, left positive from the world X axis), roll (right
    side down positive), pitch (nose down positive); radians."""

    x: float
    y: float
    z: float
    yaw: float
    roll: float = 0.0
    pitch: float = 0.0

    def rotation(self) -> npt.NDArray[np.float64]:
        """Vehicle-to-world rotation (ISO 8855 vehicle axes)."""
        return geometry.rot_z(self.yaw) @ geometry.rot_y(self.pitch) @ geometry.rot_x(self.roll)


class StereoRenderer:
    """Renders left-camera depth and OAK-D disparity for a camera on a vehicle."""

    def __init__(self, cal: CameraCalibration, mount: Mount, max_range_m: float = 20.0,
                 noise_px: float = 0.05, min_disparity_px: float = 0.5, seed: int = 0,
                 render_scale: int = 1, renderer: str = "wavefront",
                 blocks: str = "flat") -> None:
        if render_scale not in RENDER_SCALES or (cal.width_px % render_scale
                                                 or cal.height_px % render_scale):
            raise ValueError("render_scale must be 1, 2 or 4 and divide the frame size")
        if blocks not in BLOCKS:
            raise ValueError(f"blocks must be one of {', '.join(BLOCKS)}")
        if renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {', '.join(RENDERERS)}")
        if blocks == "sloped" and renderer != "wavefront":
            raise ValueError("sloped blocks need the wavefront renderer")
        self.renderer = renderer
        #: each block's pixels on the disparity's slope (wavefront renderer, scale > 1)
        self.sloped = blocks == "sloped" and render_scale > 1
        #: pixel rows above the block row holding this one are not rendered (0: invalid); see
        #: ``sim.camera_rows``
        self.first_row_px = 0
        self.cal = cal
        self.mount = mount
        self.scale = render_scale
        self.R_mount, self.t_mount = geometry.mount_transform(mount)
        ray_cal = cal.scaled(cal.width_px // render_scale, cal.height_px // render_scale)
        self.rays = np.ascontiguousarray(geometry.camera_rays(ray_cal))
        self.max_range_m = max_range_m
        self.noise_px = noise_px
        self.min_disparity_px = min_disparity_px
        self.k_px_m = cal.fx_px * cal.baseline_m
        rng = np.random.default_rng(seed)
        self.noise = rng.standard_normal(NOISE_BANK_SIZE).astype(np.float32)
        self._rng = rng
        # the view (set_view), per ray row: the first ray column cast (the width: none)
        # and how far the rays march (m of z_c)
        h = self.rays.shape[0]
        #: per ray of the last depth(), sloped: the disparity's change per pixel (px/px)
        #: across and down its block
        self._slope = np.zeros((h, self.rays.shape[1], 2) if self.sloped else (h, 1, 2),
                               np.float32)
        #: the depth the slopes are of (the last depth()'s), sloped
        self._slope_of: npt.NDArray[np.float32] | None = None
        self._col0 = np.zeros(h, np.int64)
        self._zlim = np.full(h, float(max_range_m))

    def set_view(self, first_col_px: npt.ArrayLike, max_depth_m: npt.ArrayLike) -> None:
        """Render only the pixels a reader of the frames can use (wavefront renderer):
        per pixel row v, the first column it reads, ``first_col_px[v]`` (the width or
        more: none), and the largest camera depth z_c it reads, ``max_depth_m[v]`` (m).
        The rays march that far, plus what noise and quantisation can bring into the
        reader's range (:data:`VIEW_MARGIN_PX`, the noise bank's largest value); the
        rest is invalid (0). Nearer or further left, nothing can hide a pixel from
        the right camera, and a pixel cast has every pixel below it cast at least as
        far: so every pixel the reader can use keeps its bits (a column's hits grow
        upward)."""
        if self.renderer != "wavefront":
            raise ValueError("a view needs the wavefront renderer")
        W, H, s = self.cal.width_px, self.cal.height_px, self.scale
        first = np.asarray(first_col_px, np.int64)
        zmax = np.asarray(max_depth_m, np.float64)
        if first.shape != (H,) or zmax.shape != (H,) or not np.all(np.isfinite(zmax)):
            raise ValueError(f"a view needs {H} finite values per pixel row")
        read = (first < W) & (zmax > 0.0)
        margin = VIEW_MARGIN_PX + self.noise_px * float(np.abs(self.noise).max())
        if self.sloped:  # a block's pixel can be this much nearer than its ray
            margin += SLOPE_MAX_PX * (s - 1)
        with np.errstate(divide="ignore"):
            d_far = self.k_px_m / np.where(read, zmax, 1.0) - margin
            far = np.where(d_far > 0.0, self.k_px_m / np.where(d_far > 0.0, d_far, 1.0),
                           math.inf)
        far = np.where(read, np.minimum(far, self.max_range_m), 0.0)
        col = np.where(read, np.maximum(first, 0), W) // s
        # per ray row, the most of its pixel rows; each at least as much as those above
        self._col0 = np.minimum.accumulate(col.reshape(-1, s).min(axis=1))
        self._zlim = np.maximum.accumulate(far.reshape(-1, s).max(axis=1))

    def _view_cols(self) -> npt.NDArray[np.int64]:
        """The first ray column cast per ray row, none above :attr:`first_row_px`."""
        col0 = self._col0.copy()
        col0[:self.first_row_px // self.scale] = self.rays.shape[1]
        return col0

    def camera_pose(self, pose: Pose) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """(camera-to-world rotation, lens position in the world)."""
        Rv = pose.rotation()
        o = np.array([pose.x, pose.y, pose.z]) + Rv @ self.t_mount
        return Rv @ self.R_mount, o

    def depth(self, fld: Field, pose: Pose) -> npt.NDArray[np.float32]:
        """Camera depth z_c per pixel (m), 0 where the ray hits nothing (and in the
        rows above the block row of :attr:`first_row_px`)."""
        R, o = self.camera_pose(pose)
        h, w = self.rays.shape[:2]
        out = np.zeros((h, w), np.float32)
        # rows are marched bottom up, each from the one below: the rows kept are the
        # same whether the ones above are marched or not
        v0 = min(h, self.first_row_px // self.scale)
        # the ray parameter is z_c (rays have z_c = 1); max range along the optical axis
        args = (fld.height, fld.block_max, BLOCK_CELLS, fld.x0, fld.y0, fld.cell, fld.z_min,
                fld.z_max, float(o[0]), float(o[1]), float(o[2]), np.ascontiguousarray(R),
                self.rays[v0:])
        if self.renderer == "wavefront":
            _wavefront(*args, self._col0[v0:], self._zlim[v0:], out[v0:], self.sloped,
                       self.k_px_m / self.cal.fx_px, self.k_px_m / self.cal.fy_px,
                       self._slope[v0:])
        else:
            _raycast(*args, self.max_range_m, out[v0:])
        self._slope_of = out if self.sloped else None
        return out

    def depth_full(self, fld: Field, pose: Pose) -> npt.NDArray[np.float32]:
        """Camera depth at the full frame size (blocks of ``scale`` pixels)."""
        z = self.depth(fld, pose)
        if self.scale == 1:
            return z
        return np.ascontiguousarray(np.repeat(np.repeat(z, self.scale, 0), self.scale, 1))

    def disparity(self, zc: npt.NDArray[np.float32], frame_index: int) -> npt.NDArray[np.uint16]:
        """OAK-D raw subpixel disparity (uint16, 8 * d px; 0 = invalid) from the
        depth of :meth:`depth` (at 1/scale resolution); with sloped blocks, of the last
        one (its rays' slopes are kept for it alone).

        :raises ValueError: sloped blocks and another depth than the last one.
        """
        if self.sloped and zc is not self._slope_of:
            raise ValueError("sloped blocks need the depth of the last depth() call "
                             "(its rays' slopes)")
        # the wavefront pass writes every pixel
        new = np.empty if self.renderer == "wavefront" else np.zeros
        out = new((self.cal.height_px, self.cal.width_px), np.uint16)
        offset = int(frame_index * 104729) % self.noise.shape[0]
        args = (zc, self.scale, self.k_px_m, self.min_disparity_px, self.noise, offset,
                self.noise_px)
        if self.renderer == "wavefront":
            _disparity_rows(zc, self.sloped, self._slope, *args[1:], self._view_cols(), out)
        else:
            _disparity(*args, out)
        return out

    def warm_up(self, fld: Field) -> None:
        """Load (or compile) the renderer's machine code now, with one frame rendered
        and dropped, so that the first frame of a run does not pay for it (a frame
        leaves nothing behind that the next one reads)."""
        try:
            self.render(fld, Pose(fld.x0, fld.y0, fld.z_max + 1.0, 0.0), 0)
        finally:
            self._slope_of = None

    def render(self, fld: Field, pose: Pose, frame_index: int) -> npt.NDArray[np.uint16]:
        """OAK-D raw subpixel disparity of the field seen from ``pose`` (world frame);
        ``frame_index`` picks the frame's noise."""
        return self.disparity(self.depth(fld, pose), frame_index)
