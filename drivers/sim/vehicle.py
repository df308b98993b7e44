"""The simulated vehicle: a kinematic bicycle, front- or rear-wheel steer.

The state is the fixed axle's centre (the rear axle of a front-steered
tractor, the front axle of a rear-steered combine) and the heading; the
fixed axle moves along the heading at speed v, and the yaw rate is
``v * tan(delta) / L`` (front steer) or ``-v * tan(delta) / L`` (rear steer:
rear wheels turned left push the tail left and the nose right). On a slope
the vehicle may slide sideways. Attitude (roll, pitch) and height follow the
ground under the wheels.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.sim.field import Field
from drivers.sim.render import Pose

ATTITUDE_EVERY = 5  # physics steps between ground-contact updates (20 Hz at 100 Hz)
#: math's functions, looked up once (a step runs at the physics' 100 Hz)
_cos, _sin, _tan, _radians = math.cos, math.sin, math.tan, math.radians


@dataclass
class VehicleGeometry:
    wheelbase_m: float
    fixed_axle_x_m: float  # in the vehicle frame (origin: reference point)
    steered_front: bool
    track_width_m: float
    front_axle_x_m: float
    rear_axle_x_m: float


class Vehicle:
    def __init__(self, geo: VehicleGeometry, x: float, y: float, yaw: float,
                 slip_per_roll: float = 0.0) -> None:
        self.geo = geo
        c, s = math.cos(yaw), math.sin(yaw)
        # the state is the fixed axle; (x, y) given for the reference point
        self.ax = x + c * geo.fixed_axle_x_m
        self.ay = y + s * geo.fixed_axle_x_m
        self.yaw = yaw
        self.speed_mps = 0.0
        self.slip_per_roll = slip_per_roll
        self.roll = 0.0
        self.pitch = 0.0
        self.z = 0.0
        self.odometer_m = 0.0
        self._steps = 0

    def reference(self) -> tuple[float, float]:
        """World position of the vehicle reference point."""
        d = -self.geo.fixed_axle_x_m
        yaw = self.yaw
        return (self.ax + _cos(yaw) * d, self.ay + _sin(yaw) * d)

    def point(self, x_v: float, y_v: float) -> tuple[float, float]:
        """World position of a point given in the vehicle frame (flat)."""
        rx, ry = self.reference()
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        return rx + c * x_v - s * y_v, ry + s * x_v + c * y_v

    def step(self, dt: float, wheel_angle_deg: float, speed_mps: float, fld: Field) -> None:
        self.speed_mps = speed_mps
        g = self.geo
        omega = speed_mps * _tan(_radians(wheel_angle_deg)) / g.wheelbase_m
        if not g.steered_front:
            omega = -omega
        yaw = self.yaw
        c, s = _cos(yaw), _sin(yaw)
        a_speed = abs(speed_mps)
        slip = self.slip_per_roll * _tan(self.roll) * a_speed  # downhill (right)
        self.ax += (c * speed_mps + s * slip) * dt
        self.ay += (s * speed_mps - c * slip) * dt
        self.yaw = yaw + omega * dt
        self.odometer_m += a_speed * dt
        steps = self._steps = self._steps + 1
        if steps % ATTITUDE_EVERY == 0:  # the ground changes slowly under the wheels
            self._attitude(fld)

    def _attitude(self, fld: Field) -> None:
        g = self.geo
        half = g.track_width_m / 2
        # the four tyres as point() gives them, the reference and the heading's
        # cosine and sine taken once
        rx, ry = self.reference()
        c, s = _cos(self.yaw), _sin(self.yaw)
        fx, bx, nh = g.front_axle_x_m, g.rear_axle_x_m, -half
        # front left, front right, rear left, rear right: (x_v, y_v) to the world as
        # rx + c x_v - s y_v, ry + s x_v + c y_v, the heights in one call
        fl, fr, rl, rr = fld.ground_at4(
            rx + c * fx - s * half, ry + s * fx + c * half,
            rx + c * fx - s * nh, ry + s * fx + c * nh,
            rx + c * bx - s * half, ry + s * bx + c * half,
            rx + c * bx - s * nh, ry + s * bx + c * nh)
        # roll positive: right side down; pitch positive: nose down
        self.roll = math.atan2(((fl + rl) - (fr + rr)) / 2, g.track_width_m)
        self.pitch = math.atan2(((rl + rr) - (fl + fr)) / 2, g.wheelbase_m)
        self.z = (fl + fr + rl + rr) / 4

    def pose(self) -> Pose:
        x, y = self.reference()
        return Pose(x, y, self.z, self.yaw, self.roll, self.pitch)
