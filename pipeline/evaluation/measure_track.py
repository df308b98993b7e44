"""002's camera method: a vehicle's track measured by a camera on it against a
checkerboard standing in the field (spec section 6).

1. Calibrate a pinhole camera from checkerboard views (OpenCV: intrinsics,
   radial k1..k3, tangential p1, p2 -- 002's q1, q2).
2. Estimate the camera's pose against the fixed board in every frame
   (``solvePnP``); discard the frames the board is not found in, and the
   ``discard_blurred`` share spoiled by blur (variance of the Laplacian over
   the board: 002 dropped 5 %).
3. Map the camera's ground position into the line's frame (002 eq. 28: a
   rotation by the board's heading and a translation to where the board
   stands, UTM at point A by default) and take the cross-track error
   against the AB line (eq. 29) with :mod:`pipeline.evaluation.evaluate`.

The accuracy of a visual measurement against known positions is 002's
eq. 20-24: per-axis percentage error ``e = |X'/X - 1| * 100``, planar
efficiency ``(1 - e_x/100)(1 - e_z/100)`` and stereo efficiency
``(1 - e_x/100)(1 - e_y/100)(1 - e_z/100)``. :func:`render_view` draws a
board seen from a known pose (with lens distortion, blur and noise) so the
whole chain can be checked against the truth (``--range-test``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

F64 = npt.NDArray[np.float64]
U8 = npt.NDArray[np.uint8]
DISCARD_BLURRED = 0.05  # 002's share of frames spoiled by vibration
SUBPIX_WINDOW_PX = 5
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


class MeasureError(ValueError):
    """Input the method cannot use (named, with the reason)."""


@dataclass(frozen=True)
class Board:
    """A checkerboard of ``cols x rows`` squares of ``square_m`` (OpenCV finds the
    ``(cols - 1) x (rows - 1)`` inner corners). Board frame: x along a row of
    squares, y down the columns, z into the board; origin the first inner corner."""

    cols: int
    rows: int
    square_m: float

    @staticmethod
    def parse(text: str, square_m: float) -> Board:
        try:
            c, r = (int(v) for v in text.lower().split("x"))
        except ValueError as exc:
            raise MeasureError(f"--board {text!r}: expected COLSxROWS (squares), e.g. 10x7"
                               ) from exc
        if c < 3 or r < 3 or not square_m > 0:
            raise MeasureError("a board needs 3x3 squares at least and a positive square size")
        return Board(c, r, square_m)

    @property
    def inner(self) -> tuple[int, int]:
        return self.cols - 1, self.rows - 1

    def object_points(self) -> npt.NDArray[np.float32]:
        nx, ny = self.inner
        g = np.zeros((nx * ny, 3), np.float32)
        g[:, :2] = np.mgrid[0:nx, 0:ny].T.reshape(-1, 2) * self.square_m
        return g


@dataclass
class Intrinsics:
    K: F64
    dist: F64  # k1, k2, p1, p2, k3
    size: tuple[int, int]  # width, height
    rms_px: float = float("nan")
    views: int = 0

    def as_dict(self) -> dict[str, Any]:
        k1, k2, p1, p2, k3 = (float(v) for v in self.dist.ravel()[:5])
        return {"fx_px": float(self.K[0, 0]), "fy_px": float(self.K[1, 1]),
                "cx_px": float(self.K[0, 2]), "cy_px": float(self.K[1, 2]), "k1": k1, "k2": k2,
                "p1": p1, "p2": p2, "k3": k3, "width_px": self.size[0],
                "height_px": self.size[1], "reprojection_rms_px": self.rms_px,
                "views": self.views}

    @staticmethod
    def from_dict(d: dict[str, Any]) -> Intrinsics:
        K = np.array([[d["fx_px"], 0, d["cx_px"]], [0, d["fy_px"], d["cy_px"]], [0, 0, 1]],
                     float)
        dist = np.array([d["k1"], d["k2"], d["p1"], d["p2"], d["k3"]], float)
        return Intrinsics(K, dist, (int(d["width_px"]), int(d["height_px"])),
                          float(d.get("reprojection_rms_px", "nan")), int(d.get("views", 0)))


@dataclass
class Frame:
    name: str
    index: int
    found: bool
    corners: npt.NDArray[np.float32] | None = None
    sharpness: float = 0.0
    camera_in_board: F64 | None = None  # camera centre, board frame, m
    discarded: str = ""  # why ("no board", "blurred")


@dataclass
class Measurement:
    intrinsics: Intrinsics
    frames: list[Frame] = field(default_factory=list)

    @property
    def used(self) -> list[Frame]:
        return [f for f in self.frames if f.found and not f.discarded]


# --------------------------------------------------------------------------- images


def gray(img: npt.NDArray[Any]) -> U8:
    import cv2

    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)


def list_images(folder: Path) -> list[Path]:
    if not folder.is_dir():
        raise MeasureError(f"{folder}: not a folder of images")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise MeasureError(f"{folder}: no images ({', '.join(IMAGE_SUFFIXES)})")
    return files


def load(path: Path) -> U8:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise MeasureError(f"{path}: not an image OpenCV can read")
    return gray(img)


def detect(img: U8, board: Board) -> npt.NDArray[np.float32] | None:
    """The board's inner corners (sub-pixel) from its origin (:func:`_canonical`), or
    None: the classic detector refined by ``cornerSubPix`` with a window the squares'
    size allows (0.05 px on rendered boards), else the sector-based one (finds
    boards the classic misses; 0.2 px)."""
    import cv2

    pattern = board.inner
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(img, pattern, flags=flags)
    if ok:
        xy = corners.reshape(-1, 2)
        step = float(np.median(np.linalg.norm(np.diff(xy[: pattern[0]], axis=0), axis=1)))
        win = int(max(2, min(SUBPIX_WINDOW_PX, step / 4)))
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
        cv2.cornerSubPix(img, corners, (win, win), (-1, -1), crit)
        return _canonical(img, np.asarray(corners, np.float32), board)
    sb = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY
    ok, corners = cv2.findChessboardCornersSB(img, pattern, flags=sb)
    if ok:
        return _canonical(img, np.asarray(corners, np.float32).reshape(-1, 1, 2), board)
    return None


def _canonical(img: U8, corners: npt.NDArray[np.float32], board: Board
               ) -> npt.NDArray[np.float32]:
    """Detectors may return the corners from either end (a 180 deg turn of the
    board). The origin is the inner corner of the black corner square whose
    opposite corner square is white (a board with an even number of squares one
    way and an odd number the other): the first four corners enclose a black
    square then. Otherwise the order is reversed."""
    nx, _ny = board.inner
    xy = corners.reshape(-1, 2)
    quad = np.array([xy[0], xy[1], xy[nx], xy[nx + 1]])
    first = _mean_at(img, quad.mean(axis=0))
    quad2 = np.array([xy[1], xy[2], xy[nx + 1], xy[nx + 2]])
    second = _mean_at(img, quad2.mean(axis=0))  # the neighbour: the other colour
    if first > second:
        return np.ascontiguousarray(corners[::-1])
    return corners


def _mean_at(img: U8, p: F64, r: int = 1) -> float:
    h, w = img.shape
    x, y = int(round(float(p[0]))), int(round(float(p[1])))
    x0, x1, y0, y1 = max(0, x - r), min(w, x + r + 1), max(0, y - r), min(h, y + r + 1)
    return float(img[y0:y1, x0:x1].mean()) if x1 > x0 and y1 > y0 else 0.0


def sharpness(img: U8, corners: npt.NDArray[np.float32]) -> float:
    """Variance of the Laplacian over the board's bounding box (blur lowers it)."""
    import cv2

    xy = corners.reshape(-1, 2)
    x0, y0 = np.floor(xy.min(axis=0)).astype(int)
    x1, y1 = np.ceil(xy.max(axis=0)).astype(int)
    h, w = img.shape
    roi = img[max(0, y0):min(h, y1 + 1), max(0, x0):min(w, x1 + 1)]
    if roi.size < 16:
        return 0.0
    return float(cv2.Laplacian(roi, cv2.CV_64F).var())


# --------------------------------------------------------------------------- method


def calibrate(images: Iterable[U8], board: Board) -> Intrinsics:
    """Intrinsics and distortion (k1, k2, p1, p2, k3) from checkerboard views."""
    import cv2

    obj, pts = [], []
    size: tuple[int, int] | None = None
    for img in images:
        if size is None:
            size = (img.shape[1], img.shape[0])
        elif (img.shape[1], img.shape[0]) != size:
            raise MeasureError("calibration images differ in size")
        c = detect(img, board)
        if c is not None:
            obj.append(board.object_points())
            pts.append(c)
    if size is None or len(obj) < 3:
        raise MeasureError(f"the board ({board.cols}x{board.rows} squares) was found in "
                           f"{len(obj)} calibration images; 3 at least are needed")
    rms, K, dist, _r, _t = cv2.calibrateCamera(obj, pts, size, None, None)
    return Intrinsics(np.asarray(K, float), np.asarray(dist, float).ravel()[:5], size,
                      float(rms), len(obj))


def camera_in_board(corners: npt.NDArray[np.float32], board: Board, intr: Intrinsics) -> F64:
    """The camera's centre in the board frame (m), from one view."""
    import cv2

    ok, rvec, tvec = cv2.solvePnP(board.object_points(), corners, intr.K, intr.dist,
                                  flags=cv2.SOLVEPNP_ITERATIVE)
    if not ok:
        raise MeasureError("solvePnP failed")
    R, _ = cv2.Rodrigues(rvec)
    return np.asarray(-R.T @ tvec.reshape(3), float)


def measure(frames: Sequence[tuple[str, U8]], board: Board, intr: Intrinsics,
            discard_blurred: float = DISCARD_BLURRED) -> Measurement:
    """Pose of every frame; the frames without a board and the blurriest
    ``discard_blurred`` share of the rest are discarded."""
    if not 0 <= discard_blurred < 1:
        raise MeasureError("the blurred share to discard must be in [0, 1)")
    out = Measurement(intr)
    for i, (name, img) in enumerate(frames):
        if (img.shape[1], img.shape[0]) != intr.size:
            out.frames.append(Frame(name, i, False, discarded="size differs from calibration"))
            continue
        c = detect(img, board)
        if c is None:
            out.frames.append(Frame(name, i, False, discarded="no board"))
            continue
        out.frames.append(Frame(name, i, True, c, sharpness(img, c),
                                camera_in_board(c, board, intr)))
    found = [f for f in out.frames if f.found]
    n_drop = int(round(discard_blurred * len(found)))
    for f in sorted(found, key=lambda f: f.sharpness)[:n_drop]:
        f.discarded = "blurred"
    return out


def to_ground(c_board: F64, board_heading_deg: float, board_e_m: float = 0.0,
              board_n_m: float = 0.0) -> tuple[float, float]:
    """002 eq. 28: the camera's ground position (east, north) from its board-frame
    position, the board's x axis heading ``board_heading_deg`` (clockwise from
    north), the board standing at (``board_e_m``, ``board_n_m``). The board's y
    axis points down, so its z axis is x turned 90 deg to the left."""
    h = math.radians(board_heading_deg)
    ux = (math.sin(h), math.cos(h))
    uz = (-math.cos(h), math.sin(h))
    x, z = float(c_board[0]), float(c_board[2])
    return board_e_m + x * ux[0] + z * uz[0], board_n_m + x * ux[1] + z * uz[1]


def axis_errors_pct(measured: F64, true: F64) -> tuple[float, float, float, float, float]:
    """002 eq. 20-24: (e_x, e_y, e_z) in %, planar and stereo efficiency in %.
    An axis whose true value is ~0 is compared on the board's scale (error in
    percent of the range) instead of dividing by zero."""
    rng = float(np.linalg.norm(true))
    e = []
    for m, t in zip(measured, true, strict=True):
        denom = t if abs(t) > 1e-3 * rng else rng
        e.append(abs((m - t) / denom) * 100 if denom else 0.0)
    ex, ey, ez = e
    planar = (1 - ex / 100) * (1 - ez / 100) * 100
    stereo = (1 - ex / 100) * (1 - ey / 100) * (1 - ez / 100) * 100
    return ex, ey, ez, planar, stereo


# --------------------------------------------------------------------------- synthetic views


def look_at(camera_in_board: F64, target_in_board: F64) -> tuple[F64, F64]:
    """(rvec, tvec) of a level camera at ``camera_in_board`` looking at the target
    (board frame: y down, so the camera's y is the board's y)."""
    import cv2

    z = target_in_board - camera_in_board
    z = z / np.linalg.norm(z)
    down = np.array([0.0, 1.0, 0.0])
    x = np.cross(down, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.vstack([x, y, z])  # board -> camera
    t = np.asarray(-R @ camera_in_board, np.float64)
    rvec, _ = cv2.Rodrigues(R)
    return np.asarray(rvec, np.float64).reshape(3), t


def render_view(board: Board, intr: Intrinsics, rvec: F64, tvec: F64, blur_px: float = 0.0,
                noise: float = 2.0, seed: int = 0, margin_squares: int = 1) -> U8:
    """The board as the (distorted) camera sees it: every pixel's ray, undistorted,
    meets the board plane; squares black and white, a white margin, grey beyond;
    then optical blur (Gaussian, sigma ``blur_px``) and sensor noise."""
    import cv2

    w, h = intr.size
    norm = _pixel_rays(intr)
    R, _ = cv2.Rodrigues(np.asarray(rvec, float))
    Rt = R.T
    c = -Rt @ np.asarray(tvec, float)  # camera centre, board frame
    rays = np.c_[norm, np.ones(len(norm))] @ Rt.T  # ray directions, board frame
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        s = -c[2] / rays[:, 2]
        px = c[0] + s * rays[:, 0]
        py = c[1] + s * rays[:, 1]
    q = board.square_m
    # board coordinates in squares, square (i, j) = [i, i+1) x [j, j+1) black when i + j
    # is even; the first inner corner at (1, 1). Each pixel is box-filtered over its
    # footprint on the board (an exact filtered checker), so edges and corners fall
    # between pixels as a real lens and sensor put them
    u = (px / q + 1).reshape(h, w)
    v = (py / q + 1).reshape(h, w)
    ok = (s > 0).reshape(h, w) & np.isfinite(u) & np.isfinite(v)
    u = np.where(ok, u, -1e6)
    v = np.where(ok, v, -1e6)
    fu = _footprint(u)
    fv = _footprint(v)
    black = (0.5 + 0.5 * _filtered_square(u, fu) * _filtered_square(v, fv)) \
        * _filtered_inside(u, fu, 0, board.cols) * _filtered_inside(v, fv, 0, board.rows)
    card = _filtered_inside(u, fu, -margin_squares, board.cols + margin_squares) \
        * _filtered_inside(v, fv, -margin_squares, board.rows + margin_squares)
    img: F64 = np.asarray(110.0 + card * (235.0 - 110.0) - black * (235.0 - 20.0), np.float64)
    if blur_px > 0:
        img = np.asarray(cv2.GaussianBlur(img, (0, 0), blur_px), np.float64)
    rng = np.random.default_rng(seed)
    img = img + rng.normal(0, noise, img.shape)
    return np.clip(np.round(img), 0, 255).astype(np.uint8)


_RAYS: dict[bytes, F64] = {}


def _footprint(u: F64) -> F64:
    """A pixel's extent in board squares along one board axis."""
    gy, gx = np.gradient(u)
    return np.asarray(np.clip(np.abs(gx) + np.abs(gy), 1e-6, 4.0), np.float64)


def _filtered_square(p: F64, w: F64) -> F64:
    """The box-filtered square wave: +1 on [2k, 2k+1), -1 on [2k+1, 2k+2)."""
    def tri(x: F64) -> F64:  # the square wave's integral, a triangle wave
        f = x / 2 - np.floor(x / 2)
        return 2 * np.abs(f - 0.5)

    with np.errstate(invalid="ignore"):
        # integral of the square wave from 0 to x is 1 - tri(x) (up to a constant)
        return (tri(p - w / 2) - tri(p + w / 2)) / w


def _filtered_inside(p: F64, w: F64, lo: float, hi: float) -> F64:
    return np.clip((np.minimum(p + w / 2, hi) - np.maximum(p - w / 2, lo)) / w, 0.0, 1.0)


def _pixel_rays(intr: Intrinsics) -> F64:
    """Every pixel's undistorted normalised coordinates (cached per camera)."""
    import cv2

    key = intr.K.tobytes() + intr.dist.tobytes() + bytes(str(intr.size), "ascii")
    if key not in _RAYS:
        w, h = intr.size
        uv = np.stack(np.meshgrid(np.arange(w, dtype=np.float64),
                                  np.arange(h, dtype=np.float64)), -1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-9)
        _RAYS.clear()
        _RAYS[key] = np.asarray(cv2.undistortPoints(uv, intr.K, intr.dist, None, None, None,
                                                    crit), np.float64).reshape(-1, 2)
    return _RAYS[key]


@dataclass
class RangeRow:
    distance_m: float
    position_error_m: float
    e_x_pct: float
    e_y_pct: float
    e_z_pct: float
    planar_pct: float
    stereo_pct: float
    found: int
    views: int


RANGE_CAMERA = Intrinsics(np.array([[1400.0, 0, 959.5], [0, 1400.0, 539.5], [0, 0, 1]]),
                          np.array([-0.12, 0.05, 0.0005, -0.0003, 0.0]), (1920, 1080))
RANGE_BOARD = Board(10, 7, 0.25)  # 2.5 m x 1.75 m, 9 x 6 inner corners


def range_test(distances_m: Sequence[float] = (5, 10, 15, 20, 25), views: int = 4,
               seed: int = 1, blur_px: float = 0.7, noise: float = 2.0
               ) -> tuple[Intrinsics, list[RangeRow]]:
    """002's efficiency test on rendered views: calibrate from views at 3-8 m, then
    measure the camera's position at each distance (a few lateral offsets and
    heights) against the truth (eq. 20-24)."""
    rng = np.random.default_rng(seed)
    truth = RANGE_CAMERA
    board = RANGE_BOARD
    centre = np.array([(board.cols - 2) * board.square_m / 2,
                       (board.rows - 2) * board.square_m / 2, 0.0])
    cal_imgs = []
    for k in range(12):
        d = 3.0 + 5.0 * k / 11
        cam = centre + np.array([rng.uniform(-0.8, 0.8) * d, rng.uniform(-0.3, 0.3) * d, -d])
        aim = centre + np.array([rng.uniform(-0.3, 0.3) * d, rng.uniform(-0.2, 0.2) * d, 0])
        rv, tv = look_at(cam, aim)
        cal_imgs.append(render_view(board, truth, rv, tv, blur_px, noise, seed + k))
    intr = calibrate(cal_imgs, board)
    rows = []
    for d in distances_m:
        errs, pct, found = [], [], 0
        for v in range(views):
            lateral = (v - (views - 1) / 2) * 0.15 * d
            cam = centre + np.array([lateral, -1.2 + 0.1 * v, -float(d)])
            rv, tv = look_at(cam, centre)
            img = render_view(board, truth, rv, tv, blur_px, noise, seed + 100 + v)
            c = detect(img, board)
            if c is None:
                continue
            found += 1
            m = camera_in_board(c, board, intr)
            errs.append(float(np.linalg.norm(m - cam)))
            pct.append(axis_errors_pct(m, cam))
        a = np.array(pct) if pct else np.full((1, 5), np.nan)
        ex, ey, ez, planar, stereo = (float(v) for v in a.mean(axis=0))
        rows.append(RangeRow(float(d), float(np.mean(errs)) if errs else float("nan"),
                             ex, ey, ez, planar, stereo, found, views))
    return intr, rows
