"""The steering laws' geometry (pipeline/control.py), checked against what each law
is defined to do, not against its own formulas: pure pursuit's wheel angle puts
the fixed axle on an arc through a point of the line at the look-ahead; Stanley
steers by the heading error plus ``atan(k e / (v + v0))`` at its axle; the
prediction is the kinematic model over the latency; the limiter clamps angle and
rate."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from pipeline.config.machine import ControlConfig, VehicleConfig, load_machine
from pipeline.control import (
    MIN_LOOKAHEAD_M,
    Track,
    limit,
    lookahead_m,
    predict,
    steer_deg,
    yaw_rate,
)

ROOT = Path(__file__).resolve().parents[1]


def vehicle(**kw: Any) -> VehicleConfig:
    v = load_machine(ROOT / "config" / "mock.yaml").vehicle
    return dataclasses.replace(v, **kw)


def control(**kw: Any) -> ControlConfig:
    return dataclasses.replace(ControlConfig(), **kw)


def line_y(t: Track, x: float) -> float:
    """The straight line of ``t`` (curvature 0) in the vehicle frame: through the point
    ``offset`` to the right of the vehicle, perpendicular, at heading ``-psi``."""
    e, psi = t.offset_m, t.heading_err_rad
    px, py = -e * math.sin(psi), -e * math.cos(psi)  # the foot of the perpendicular
    return py + (x - px) * math.tan(-psi)


# ------------------------------------------------------------------ kinematics


def test_yaw_rate_is_v_tan_delta_over_l_and_reversed_for_rear_steer() -> None:
    f = vehicle(steered_axle="front", wheelbase_m=2.5)
    r = vehicle(steered_axle="rear", wheelbase_m=2.5)
    assert yaw_rate(f, 3.0, 10.0) == pytest.approx(3.0 * math.tan(math.radians(10)) / 2.5)
    assert yaw_rate(r, 3.0, 10.0) == pytest.approx(-yaw_rate(f, 3.0, 10.0))


@pytest.mark.parametrize("axle", ["front", "rear"])
def test_prediction_turns_the_heading_by_the_yaw_less_the_line_s_own_turn(axle: str) -> None:
    v = vehicle(steered_axle=axle, wheelbase_m=2.5)
    t = Track(0.1, 0.05, curvature_per_m=0.02)
    p = predict(t, v, 2.0, 8.0, 0.3)
    w = yaw_rate(v, 2.0, 8.0)
    assert p.heading_err_rad == pytest.approx(0.05 + (w - 2.0 * 0.02) * 0.3, rel=1e-12)
    assert p.curvature_per_m == 0.02


def test_prediction_moves_the_offset_along_the_mean_heading() -> None:
    v = vehicle(steered_axle="front", wheelbase_m=2.5)
    t = Track(0.1, 0.05)
    p = predict(t, v, 2.0, 8.0, 0.3)
    mean = 0.5 * (t.heading_err_rad + p.heading_err_rad)
    assert p.offset_m == pytest.approx(0.1 + 2.0 * math.sin(mean) * 0.3, rel=1e-12)


def test_prediction_moves_the_navigation_point_rigidly() -> None:
    """The point ahead comes nearer by the distance travelled and turns against the
    yaw over dt: a rigid motion (its distance kept, its bearing turned by the yaw)."""
    v = vehicle(steered_axle="front", wheelbase_m=2.5)
    x, y, speed, dt = 8.0, 1.5, 3.0, 0.3
    t = Track(0.0, 0.0, nav_point=(x, y))
    p = predict(t, v, speed, 20.0, dt)
    assert p.nav_point is not None
    xn, yn = p.nav_point
    moved = (x - speed * dt, y)
    a = yaw_rate(v, speed, 20.0) * dt
    assert math.hypot(xn, yn) == pytest.approx(math.hypot(*moved), rel=1e-12)
    assert math.atan2(yn, xn) == pytest.approx(math.atan2(moved[1], moved[0]) - a, rel=1e-12)


def test_prediction_keeps_a_missing_navigation_point_missing_and_zero_dt_is_identity() -> None:
    v = vehicle()
    t = Track(0.1, 0.05)
    assert predict(t, v, 2.0, 5.0, 0.2).nav_point is None
    assert predict(t, v, 2.0, 5.0, 0.0) is t
    assert predict(t, v, 2.0, 5.0, -0.1) is t


# ------------------------------------------------------------------ look-ahead


def test_lookahead_grows_with_speed_between_its_bounds_in_either_direction() -> None:
    c = control(lookahead_min_m=3.0, lookahead_time_s=1.2, lookahead_max_m=8.0)
    assert lookahead_m(c, 0.0) == 3.0
    assert lookahead_m(c, 2.0) == pytest.approx(3.0 + 2.4)
    assert lookahead_m(c, -2.0) == pytest.approx(3.0 + 2.4)
    assert lookahead_m(c, 10.0) == 8.0


# ------------------------------------------------------------------ pure pursuit


def pp_check(c: ControlConfig, v: VehicleConfig, t: Track, speed: float, ld: float) -> None:
    """The wheel angle puts the fixed axle on the arc through the line's point that
    lies ``ld`` along the line ahead of it (chord geometry: k = 2 dy / (dx^2 + dy^2))."""
    delta = steer_deg(c, v, t, speed)
    sign = 1.0 if v.steered_axle == "front" else -1.0
    k_arc = sign * math.tan(math.radians(delta)) / v.wheelbase_m
    xf = v.fixed_axle_x_m
    tx = xf + ld * math.cos(t.heading_err_rad)
    ty = line_y(t, tx)
    dx, dy = tx - xf, ty
    assert k_arc == pytest.approx(2.0 * dy / (dx * dx + dy * dy), rel=1e-9, abs=1e-12)


@pytest.mark.parametrize("axle", ["front", "rear"])
@pytest.mark.parametrize(("e", "psi"), [(0.3, 0.0), (-0.2, 0.15), (0.5, -0.3), (0.0, 0.2)])
def test_pure_pursuit_aims_the_fixed_axle_at_the_line_at_the_lookahead(
        axle: str, e: float, psi: float) -> None:
    c = control(law="pure_pursuit", lookahead_min_m=3.0, lookahead_time_s=1.0,
                lookahead_max_m=8.0)
    v = vehicle(steered_axle=axle, wheelbase_m=2.8)
    pp_check(c, v, Track(e, psi), 2.0, 5.0)


def test_pure_pursuit_at_a_short_lookahead_still_aims_at_the_line() -> None:
    c = control(law="pure_pursuit", lookahead_min_m=0.6, lookahead_time_s=0.0,
                lookahead_max_m=0.6)
    v = vehicle(steered_axle="front", wheelbase_m=2.8)
    pp_check(c, v, Track(0.02, 0.0), 1.0, 0.6)


def test_pure_pursuit_on_vision_never_aims_beyond_the_navigation_point() -> None:
    c = control(law="pure_pursuit", lookahead_min_m=3.0, lookahead_time_s=2.0,
                lookahead_max_m=20.0)
    v = vehicle(steered_axle="front", wheelbase_m=2.8)
    xf = v.fixed_axle_x_m
    t = Track(0.2, 0.05, nav_point=(xf + 4.0, 0.0))
    pp_check(c, v, t, 3.0, 4.0)  # 9 m at 3 m/s, capped at the point 4 m ahead
    near = Track(0.2, 0.05, nav_point=(xf + 0.3, 0.0))
    pp_check(c, v, near, 3.0, MIN_LOOKAHEAD_M)  # never nearer than MIN_LOOKAHEAD_M


def test_pure_pursuit_on_the_line_steers_straight_and_left_of_it_steers_right() -> None:
    c = control(law="pure_pursuit")
    v = vehicle(steered_axle="front")
    assert steer_deg(c, v, Track(0.0, 0.0), 2.0) == pytest.approx(0.0, abs=1e-12)
    assert steer_deg(c, v, Track(0.3, 0.0), 2.0) < 0.0
    rear = vehicle(steered_axle="rear")
    assert steer_deg(c, rear, Track(0.3, 0.0), 2.0) > 0.0


# ------------------------------------------------------------------ Stanley


@pytest.mark.parametrize(("e", "psi", "speed"), [(0.3, 0.0, 2.0), (-0.2, 0.1, 3.0),
                                                  (0.1, -0.2, -1.0), (0.0, 0.05, 0.0)])
def test_stanley_front_steer_is_heading_error_plus_atan_of_the_axle_offset(
        e: float, psi: float, speed: float) -> None:
    c = control(law="stanley", stanley_gain=1.5, stanley_softening_mps=0.5)
    v = vehicle(steered_axle="front", wheelbase_m=2.8)
    xs = v.steered_axle_x_m
    e_s = e + xs * math.sin(psi)  # the steered axle's own offset from the line
    want = math.degrees(-psi - math.atan2(1.5 * e_s, abs(speed) + 0.5))
    assert steer_deg(c, v, Track(e, psi), speed) == pytest.approx(want, rel=1e-9, abs=1e-12)


def test_stanley_rear_steer_holds_the_fixed_axle_and_feeds_the_curvature_forward() -> None:
    c = control(law="stanley", stanley_gain=1.0, stanley_softening_mps=0.5)
    v = vehicle(steered_axle="rear", wheelbase_m=2.8)
    xf = v.fixed_axle_x_m
    e, psi = 0.2, 0.1
    e_f = e + xf * math.sin(psi)
    want = -math.degrees(-psi - math.atan2(e_f, 2.0 + 0.5))
    assert steer_deg(c, v, Track(e, psi), 2.0) == pytest.approx(want, rel=1e-9)
    # on a left curve of 0.05 1/m, the reference point on it: the front axle 1.7 m
    # ahead lies off the arc (y = k x^2 / 2, slope k x), and the turn is fed forward
    k = 0.05
    y, slope = 0.5 * k * xf * xf, k * xf
    e_f, psi_f = -y / math.hypot(1.0, slope), -math.atan(slope)
    want = -math.degrees(-psi_f - math.atan2(e_f, 2.5) + math.atan(2.8 * k))
    curved = steer_deg(c, v, Track(0.0, 0.0, curvature_per_m=k), 2.0)
    assert curved == pytest.approx(want, rel=1e-9)


# ------------------------------------------------------------------ proportional


def test_proportional_steers_by_the_bearing_of_the_navigation_point() -> None:
    c = control(law="proportional", proportional_gain=0.8)
    v = vehicle(steered_axle="front")
    assert steer_deg(c, v, Track(0.0, 0.0, nav_point=(6.0, 0.5)), 2.0) == pytest.approx(
        0.8 * math.degrees(math.atan2(0.5, 6.0)))
    assert steer_deg(c, v, Track(0.0, 0.0, nav_point=(0.5, 0.5)), 2.0) == pytest.approx(
        0.8 * 45.0)
    rear = vehicle(steered_axle="rear")
    assert steer_deg(c, rear, Track(0.0, 0.0, nav_point=(6.0, 0.5)), 2.0) == pytest.approx(
        -0.8 * math.degrees(math.atan2(0.5, 6.0)))


def test_proportional_without_a_point_aims_at_the_line_at_the_minimum_lookahead() -> None:
    c = control(law="proportional", proportional_gain=1.0, lookahead_min_m=3.0)
    v = vehicle(steered_axle="front")
    t = Track(0.4, 0.1)
    x = 3.0 * math.cos(0.1)
    want = math.degrees(math.atan2(line_y(t, x), x))
    assert steer_deg(c, v, t, 2.0) == pytest.approx(want, rel=1e-9)


# ------------------------------------------------------------------ limits


def test_the_limiter_clamps_the_angle_then_the_rate() -> None:
    assert limit(50.0, 30.0, 35.0, 30.0, 0.2) == 35.0
    assert limit(-50.0, -34.0, 35.0, 30.0, 0.2) == -35.0
    assert limit(20.0, 0.0, 35.0, 30.0, 0.2) == pytest.approx(6.0)
    assert limit(-20.0, 0.0, 35.0, 30.0, 0.2) == pytest.approx(-6.0)
    assert limit(3.0, 0.0, 35.0, 30.0, 0.2) == 3.0
    assert limit(50.0, 0.0, 35.0, 30.0, 0.2) == pytest.approx(6.0)
