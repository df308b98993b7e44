"""WGS84 geodetic coordinates and a local east-north-up tangent plane.

Exact (through ECEF), so a simulated receiver and the RTK guidance agree to
well below a millimetre over a field. Angles in degrees, lengths in metres.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

A_M = 6378137.0  # WGS84 semi-major axis
F = 1 / 298.257223563
E2 = F * (2 - F)
B_M = A_M * (1 - F)
EP2 = (A_M * A_M - B_M * B_M) / (B_M * B_M)


def geodetic_to_ecef(lat_deg: float, lon_deg: float, h_m: float) -> tuple[float, float, float]:
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    s, c = math.sin(lat), math.cos(lat)
    n = A_M / math.sqrt(1 - E2 * s * s)
    return ((n + h_m) * c * math.cos(lon), (n + h_m) * c * math.sin(lon),
            (n * (1 - E2) + h_m) * s)


def ecef_to_geodetic(x: float, y: float, z: float) -> tuple[float, float, float]:
    """Bowring's method, refined twice (sub-micrometre on the Earth's surface)."""
    lon = math.atan2(y, x)
    p = math.hypot(x, y)
    th = math.atan2(z * A_M, p * B_M)
    lat = math.atan2(z + EP2 * B_M * math.sin(th) ** 3, p - E2 * A_M * math.cos(th) ** 3)
    for _ in range(2):
        s = math.sin(lat)
        n = A_M / math.sqrt(1 - E2 * s * s)
        h = p / math.cos(lat) - n
        lat = math.atan2(z, p * (1 - E2 * n / (n + h)))
    s = math.sin(lat)
    n = A_M / math.sqrt(1 - E2 * s * s)
    h = p / math.cos(lat) - n
    return math.degrees(lat), math.degrees(lon), h


@dataclass(frozen=True)
class TangentPlane:
    """East-north-up coordinates about an origin (for a field: point A)."""

    lat0_deg: float
    lon0_deg: float
    h0_m: float = 0.0

    def _rot(self) -> tuple[float, float, float, float]:
        la, lo = math.radians(self.lat0_deg), math.radians(self.lon0_deg)
        return math.sin(la), math.cos(la), math.sin(lo), math.cos(lo)

    @functools.cached_property
    def _frame(self) -> tuple[float, float, float, float, float, float, float]:
        """:meth:`_rot` and the origin's ECEF position, worked out on first use (a
        plane that cannot be, e.g. at an infinite latitude, raises at each use, as
        before) and kept: every conversion needs them."""
        return (*self._rot(), *geodetic_to_ecef(self.lat0_deg, self.lon0_deg, self.h0_m))

    def to_enu(self, lat_deg: float, lon_deg: float, h_m: float | None = None
               ) -> tuple[float, float, float]:
        h = self.h0_m if h_m is None else h_m
        x, y, z = geodetic_to_ecef(lat_deg, lon_deg, h)
        sl, cl, so, co, x0, y0, z0 = self._frame
        dx, dy, dz = x - x0, y - y0, z - z0
        e = -so * dx + co * dy
        n = -sl * co * dx - sl * so * dy + cl * dz
        u = cl * co * dx + cl * so * dy + sl * dz
        return e, n, u

    def to_geodetic(self, e: float, n: float, u: float = 0.0) -> tuple[float, float, float]:
        sl, cl, so, co, x0, y0, z0 = self._frame
        dx = -so * e - sl * co * n + cl * co * u
        dy = co * e - sl * so * n + cl * so * u
        dz = cl * n + sl * u
        return ecef_to_geodetic(x0 + dx, y0 + dy, z0 + dz)
