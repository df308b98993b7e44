"""Steering laws: from the offset and heading error against the line to a
wheel angle (outer loop, at the service rate; the VCU closes the angle loop).

* ``proportional``: seed 001's ``delta = a * phi``, phi the bearing of the
  navigation point (kept for comparison);
* ``pure_pursuit``: the arc from the fixed axle to the line's point at a
  look-ahead that grows with speed (for vision, at most as far as the
  navigation point: the camera's line is not extrapolated beyond it);
* ``stanley``: heading error plus ``atan(k e / (v + v0))``, both at the steered
  axle.

Front- and rear-steered machines differ in sign and in which axle is fixed:
the fixed axle moves along the heading, the yaw rate is ``v tan(delta) / L``
for front steer and ``-v tan(delta) / L`` for rear steer. Latency is
compensated by predicting the offset and heading to when the command acts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pipeline.config.machine import ControlConfig, VehicleConfig

MIN_LOOKAHEAD_M = 1.0  # pure pursuit never aims closer than this


@dataclass(frozen=True)
class Track:
    """The vehicle against the line to follow, at the reference point.

    :ivar offset_m: left of the line positive.
    :ivar heading_err_rad: vehicle heading minus line heading, left positive.
    :ivar curvature_per_m: the line's, left turns positive.
    :ivar nav_point: (x, y) in the vehicle frame, for the proportional law.
    """

    offset_m: float
    heading_err_rad: float
    curvature_per_m: float = 0.0
    nav_point: tuple[float, float] | None = None


def yaw_rate(v: VehicleConfig, speed_mps: float, wheel_deg: float) -> float:
    r = speed_mps * math.tan(math.radians(wheel_deg)) / v.wheelbase_m
    return r if v.steered_axle == "front" else -r


def predict(t: Track, v: VehicleConfig, speed_mps: float, wheel_deg: float, dt_s: float
            ) -> Track:
    """The track ``dt_s`` later, the vehicle turning at its present wheel angle."""
    if dt_s <= 0:
        return t
    w = yaw_rate(v, speed_mps, wheel_deg)
    psi = t.heading_err_rad + (w - speed_mps * t.curvature_per_m) * dt_s
    e = t.offset_m + speed_mps * math.sin(0.5 * (psi + t.heading_err_rad)) * dt_s
    nav = None
    if t.nav_point is not None:  # the point moves toward the vehicle and turns with it
        x, y = t.nav_point
        x -= speed_mps * dt_s
        a = -w * dt_s
        nav = (x * math.cos(a) - y * math.sin(a), x * math.sin(a) + y * math.cos(a))
    return Track(e, psi, t.curvature_per_m, nav)


def lookahead_m(c: ControlConfig, speed_mps: float) -> float:
    return min(c.lookahead_max_m, max(c.lookahead_min_m, c.lookahead_min_m
                                      + c.lookahead_time_s * abs(speed_mps)))


def _line_point(t: Track, x_from: float, dist: float) -> tuple[float, float]:
    """The line's point ``dist`` ahead of the vehicle-frame point (x_from, 0), in the
    vehicle frame (small-angle arc of the line)."""
    psi, e, k = t.heading_err_rad, t.offset_m, t.curvature_per_m
    # the line in the vehicle frame: it passes (0, -e / cos psi) at heading -psi
    x = x_from + dist * math.cos(psi)
    y = -e / max(math.cos(psi), 0.1) - x * math.tan(psi) + 0.5 * k * x * x
    return x, y


def steer_deg(c: ControlConfig, v: VehicleConfig, t: Track, speed_mps: float) -> float:
    """The wheel angle the law asks for (deg, left positive), before limits."""
    front = v.steered_axle == "front"
    sign = 1.0 if front else -1.0
    L = v.wheelbase_m
    if c.law == "proportional":
        if t.nav_point is not None:
            xn, yn = t.nav_point
        else:
            xn, yn = _line_point(t, 0.0, c.lookahead_min_m)
        return sign * c.proportional_gain * math.degrees(math.atan2(yn, max(xn, 0.1)))
    xf = v.fixed_axle_x_m
    if c.law == "pure_pursuit":
        ld = lookahead_m(c, speed_mps)
        if t.nav_point is not None:
            # vision: the target is never beyond the farthest point the camera measured
            ld = min(ld, max(MIN_LOOKAHEAD_M, t.nav_point[0] - xf))
        tx, ty = _line_point(t, xf, ld)
        dx, dy = tx - xf, ty
        alpha = math.atan2(dy, dx)
        dist = math.hypot(dx, dy)
        curvature = 2.0 * math.sin(alpha) / max(dist, 0.1)  # the arc from the fixed axle
        return sign * math.degrees(math.atan(L * curvature))
    # stanley. Front steer: at the steered axle, its offset and its heading against
    # the line's tangent there; in a steady turn the steered wheel lies along the
    # line, so no curvature term is needed. Rear steer: the steered axle swings out
    # of the turn, so the law holds the fixed front axle instead (stable: the offset
    # obeys e'' + (v/L) e' + (v k/L) e = 0) with the line's curvature fed forward.
    if front:
        e_s, psi_s = _at_axle(t, v.steered_axle_x_m)
        ff = 0.0
    else:
        e_s, psi_s = _at_axle(t, xf)
        ff = math.atan(L * t.curvature_per_m)
    cross = math.atan2(c.stanley_gain * e_s, abs(speed_mps) + c.stanley_softening_mps)
    return sign * math.degrees(-psi_s - cross + ff)


def _at_axle(t: Track, x: float) -> tuple[float, float]:
    """(offset, heading error) of the vehicle-frame point (x, 0) against the line."""
    psi, e, k = t.heading_err_rad, t.offset_m, t.curvature_per_m
    y = -e / max(math.cos(psi), 0.1) - x * math.tan(psi) + 0.5 * k * x * x
    slope = -math.tan(psi) + k * x  # the line's direction in the vehicle frame
    return -y * math.cos(math.atan(slope)), -math.atan(slope)


def limit(angle_deg: float, prev_deg: float, max_deg: float, rate_deg_s: float, dt_s: float
          ) -> float:
    """Clamp to the angle limit and, from the previous command, to the rate limit. The
    base of the rate limit is clamped to the lock too: a reading beyond it (a wheel
    sensor or an estimated curvature out of range) never yields a command beyond it."""
    a = max(-max_deg, min(max_deg, angle_deg))
    # (a NaN stays NaN: the caller refuses a non-finite command)
    base = prev_deg if math.isnan(prev_deg) else max(-max_deg, min(max_deg, prev_deg))
    step = rate_deg_s * dt_s
    return max(base - step, min(base + step, a))
