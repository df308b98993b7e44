"""Guidance lines in a local metric frame (spec section 4).

A line is a polyline in east-north metres: an AB line (extended far past A
and B), A plus a heading, or a recorded path. The frame is a tangent plane
at point A (exact, through ECEF) or UTM (pyproj). Cross-track error of a
point is its signed distance to the line, left of the direction of travel
positive: for a straight line through A with direction B - A this is
``(A*x + B*y + C) / sqrt(A^2 + B^2)`` of the spec.

A line comes from outside (the machine file's points, a recorded CSV): every
point must be a finite latitude/longitude, an AB line at least
``MIN_AB_LENGTH_M`` long, a path file at most ``MAX_PATH_FILE_BYTES`` and two
distinct points at least; otherwise :class:`LineError` names the file and why.
"""

from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers.geodesy import TangentPlane
from pipeline.config.loader import read_regular
from pipeline.config.machine import MIN_AB_LENGTH_M, LineConfig

EXTEND_M = 5000.0  # an AB line continues this far beyond A and B
SEARCH_SEGMENTS = 200  # the nearest segment is looked for this far around the last one
MAX_POINT_TURN_DEG = 90.0  # a recorded path that turns more at one point turns back on itself
MAX_PATH_FILE_BYTES = 64 << 20  # a pass of 100 km at 0.5 m is 200000 rows, ~6 MB


class LineError(ValueError):
    """A guidance line that cannot be followed (its file, and why)."""


class LocalFrame:
    """WGS84 to local east-north metres (and back)."""

    def __init__(self, lat0: float, lon0: float, projection: str = "tangent",
                 h0_m: float = 0.0) -> None:
        self.projection = projection
        self.plane = TangentPlane(lat0, lon0, h0_m)
        self._utm: Any = None
        self._origin = (0.0, 0.0)
        if projection == "utm":
            from pyproj import CRS, Transformer

            zone = int((lon0 + 180) // 6) + 1
            crs = CRS.from_dict({"proj": "utm", "zone": zone, "south": lat0 < 0,
                                 "ellps": "WGS84"})
            self._utm = Transformer.from_crs("EPSG:4326", crs, always_xy=True)
            self._utm_inv = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
            e0, n0 = self._utm.transform(lon0, lat0)
            self._origin = (float(e0), float(n0))

    def to_local(self, lat: float, lon: float, h: float | None = None) -> tuple[float, float]:
        if self._utm is not None:
            e, n = self._utm.transform(lon, lat)
            return float(e) - self._origin[0], float(n) - self._origin[1]
        e, n, _ = self.plane.to_enu(lat, lon, h)
        return e, n

    def to_geodetic(self, e: float, n: float) -> tuple[float, float]:
        if self._utm is not None:
            lon, lat = self._utm_inv.transform(e + self._origin[0], n + self._origin[1])
            return float(lat), float(lon)
        lat, lon, _ = self.plane.to_geodetic(e, n, 0.0)
        return lat, lon


@dataclass(frozen=True)
class Projection:
    offset_m: float  # left of the line positive
    s_m: float  # along the line from its start
    heading_rad: float  # the line's direction (east = 0, north = pi/2)
    curvature_per_m: float  # left turns positive
    segment: int


class Polyline:
    """A guidance line: points (east, north) in metres, in driving order."""

    def __init__(self, pts: npt.NDArray[np.float64]) -> None:
        if len(pts) < 2:
            raise ValueError("a line needs two points at least")
        if not np.isfinite(pts).all():
            raise ValueError("a line's points must be finite")
        keep = np.r_[True, np.hypot(*np.diff(pts, axis=0).T) > 1e-6]
        self.p = np.ascontiguousarray(pts[keep])
        if len(self.p) < 2:
            raise ValueError("a line needs two distinct points at least")
        d = np.diff(self.p, axis=0)
        self.seg_len = np.hypot(d[:, 0], d[:, 1])
        self.heading = np.arctan2(d[:, 1], d[:, 0])
        self.s0 = np.r_[0.0, np.cumsum(self.seg_len)]
        # curvature per segment from the heading change to the next one
        dh = np.angle(np.exp(1j * np.diff(self.heading))) if len(self.heading) > 1 \
            else np.zeros(0)
        self.turn_rad = dh  # heading change from each segment to the next
        k = np.zeros(len(self.heading))
        if len(dh):
            k[:-1] = dh / np.maximum(self.seg_len[:-1], 1e-6)
            k[-1] = k[-2]
        self.curv = k

    def project(self, x: float, y: float, hint: int | None = None) -> Projection:
        n = len(self.seg_len)
        if hint is None or n <= 2 * SEARCH_SEGMENTS:
            lo, hi = 0, n
        else:
            lo, hi = max(0, hint - SEARCH_SEGMENTS), min(n, hint + SEARCH_SEGMENTS)
        a = self.p[lo:hi]
        d = self.p[lo + 1:hi + 1] - a
        L2 = np.maximum((d * d).sum(axis=1), 1e-12)
        t = np.clip(((x - a[:, 0]) * d[:, 0] + (y - a[:, 1]) * d[:, 1]) / L2, 0.0, 1.0)
        px, py = a[:, 0] + t * d[:, 0], a[:, 1] + t * d[:, 1]
        dist2 = (x - px) ** 2 + (y - py) ** 2
        k = int(np.argmin(dist2))
        i = lo + k
        dx, dy = d[k]
        cross = dx * (y - a[k, 1]) - dy * (x - a[k, 0])
        off = math.copysign(math.sqrt(float(dist2[k])), cross)
        return Projection(off, float(self.s0[i] + t[k] * self.seg_len[i]),
                          float(self.heading[i]), float(self.curv[i]), i)


def straight(ax: float, ay: float, heading: float) -> Polyline:
    c, s = math.cos(heading), math.sin(heading)
    return Polyline(np.array([[ax - c * EXTEND_M, ay - s * EXTEND_M], [ax, ay],
                              [ax + c * EXTEND_M, ay + s * EXTEND_M]]))


def _geo_point(lat: float, lon: float, where: str) -> tuple[float, float]:
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise ValueError(f"{where}: ({lat}, {lon}) is not a finite latitude, longitude")
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
        raise ValueError(f"{where}: ({lat}, {lon}) is not a latitude, longitude")
    return lat, lon


def read_path_csv(path: Path) -> list[tuple[float, float]]:
    """``lat_deg,lon_deg`` rows (a header row is allowed); every point finite and
    on the globe, the file at most :data:`MAX_PATH_FILE_BYTES`."""
    out: list[tuple[float, float]] = []
    try:
        text = read_regular(path, MAX_PATH_FILE_BYTES).decode("utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(str(exc)) from exc
    for n, row in enumerate(csv.reader(io.StringIO(text, newline="")), start=1):
        if not row or row[0].strip().startswith("#"):
            continue
        try:
            lat, lon = float(row[0]), float(row[1])
        except ValueError:
            if out:  # only a header may fail to parse
                raise
            continue
        out.append(_geo_point(lat, lon, f"row {n}"))
    return out


def build_line(cfg: LineConfig, projection: str) -> tuple[LocalFrame, Polyline]:
    """The frame (anchored at point A, or the path's first point) and the line."""
    if cfg.kind == "path":
        assert cfg.file is not None
        try:
            pts = read_path_csv(cfg.file)
        except (OSError, ValueError, IndexError) as exc:
            raise LineError(f"{cfg.file}: cannot read the path: {exc}") from exc
        if len(pts) < 2:
            raise LineError(f"{cfg.file}: a recorded path needs two points")
        frame = LocalFrame(pts[0][0], pts[0][1], projection)
        try:
            line = Polyline(np.array([frame.to_local(la, lo) for la, lo in pts]))
        except ValueError as exc:
            raise LineError(f"{cfg.file}: {exc}") from exc
        turn = np.degrees(np.abs(line.turn_rad))
        if turn.size and float(turn.max()) > MAX_POINT_TURN_DEG:
            k = int(np.argmax(turn))
            raise LineError(
                f"{cfg.file}: the path turns {turn[k]:.0f} deg at point {k + 2} "
                f"(more than {MAX_POINT_TURN_DEG:g}): it goes back on itself; two "
                "recordings in one file? Follow one pass per file")
        return frame, line
    assert cfg.a is not None
    try:
        _geo_point(cfg.a.lat_deg, cfg.a.lon_deg, "point A")
        if cfg.b is not None:
            _geo_point(cfg.b.lat_deg, cfg.b.lon_deg, "point B")
        if cfg.heading_deg is not None and not math.isfinite(cfg.heading_deg):
            raise ValueError(f"heading {cfg.heading_deg} is not finite")
    except ValueError as exc:
        raise LineError(f"guidance line: {exc}") from exc
    frame = LocalFrame(cfg.a.lat_deg, cfg.a.lon_deg, projection)
    if cfg.kind == "ab":
        assert cfg.b is not None
        bx, by = frame.to_local(cfg.b.lat_deg, cfg.b.lon_deg)
        length = math.hypot(bx, by)
        if not length >= MIN_AB_LENGTH_M:  # the config check's rule, for lines built in code
            raise LineError(f"guidance line: B is {length:.2f} m from A: an AB line must be "
                            f"at least {MIN_AB_LENGTH_M:g} m long")
        return frame, straight(0.0, 0.0, math.atan2(by, bx))
    assert cfg.heading_deg is not None
    return frame, straight(0.0, 0.0, math.radians(90.0 - cfg.heading_deg))


def write_path_csv(path: Path, pts: list[tuple[float, float]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["lat_deg", "lon_deg"])
        for la, lo in pts:
            w.writerow([f"{la:.9f}", f"{lo:.9f}"])
