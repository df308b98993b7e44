"""The simulated steering: proportional valve, cylinder, end stops, and the
wheel-angle potentiometer, with the faults a scenario can inject.

Valve: no flow inside the deadband, flow linear in duty beyond it up to
saturation, applied after a dead time (exact within an integration step: a
duty that takes effect inside a step flows only for the rest of it), with a
rate of its own for each direction (``rate_scale_left``/``_right``: a valve
or cylinder that is faster one way). Cylinder: flow to wheel-angle rate,
stopped by the end stops. Sensor: potentiometer counts with an offset, a
gain error, a mild cubic non-linearity and noise, 12-bit. Direction
selector: the forward/reverse shuttle the VCU reads as a digital input.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from firmware_bridge.contract import Input

ADC_MAX_COUNTS = 4095
DIRECTION_INPUTS = {"forward": Input.FORWARD, "reverse": Input.REVERSE,
                    "unknown": Input(0)}  # unknown: neither contact (a broken wire)
_DIRECTION_BITS = {k: int(v) for k, v in DIRECTION_INPUTS.items()}  # the same, as ints


@dataclass(frozen=True)
class PlantParams:
    max_angle_deg: float = 35.0  # end stops (mechanical, slightly beyond the VCU limit)
    max_rate_deg_s: float = 32.0  # at full valve opening
    deadband_pct: float = 9.0
    saturation_pct: float = 90.0
    dead_time_s: float = 0.03
    counts_per_deg: float = 20.0  # the true sensor; the VCU's calibration may differ
    zero_counts: float = 2050.0
    cubic_counts: float = 0.0002  # counts per deg^3
    noise_counts: float = 0.6
    rate_scale_left: float = 1.0  # the left (positive duty) flow, times max_rate_deg_s
    rate_scale_right: float = 1.0  # the right (negative duty) flow, times max_rate_deg_s


_isfinite, _copysign = math.isfinite, math.copysign  # (the loop's, looked up once)

#: the sensor's noise is drawn this many samples at a time (the same stream as one by one)
NOISE_BLOCK = 1024

#: a delayed duty taking effect this close to a step's start counts for the whole step,
#: this close to its end for none of it (the firmware's own steps land on the plant's:
#: their float sums differ by ~1e-15)
STEP_EPS_S = 1e-9


class SteeringPlant:
    """Implements the firmware's SteeringIO; :meth:`advance` integrates it."""

    def __init__(self, p: PlantParams = PlantParams(), seed: int = 0) -> None:
        self.p = p
        self.rng = np.random.default_rng(seed)  # the sensor's noise only (see _noise)
        self._noise: list[float] = []  # drawn, not yet used, the next last
        self.angle_deg = 0.0
        self.t_s = 0.0
        self.pwm_cmd = 0.0
        self._delay: collections.deque[tuple[float, float]] = collections.deque()
        self.pwm_applied = 0.0
        # faults and operator inputs, set by scenarios and tests
        self.was_frozen_counts: int | None = None
        self.was_open = False
        self.torque_nm = 0.0
        self.operator_rate_deg_s = 0.0
        self.switch_pressed = False
        self.valve_dead = False
        self.direction = "forward"  # the shuttle lever: "forward" | "reverse" | "unknown"
        self.ground_speed_mps = 0.0  # the machine's (what its GNSS receiver says), m/s

    # SteeringIO
    def was_counts(self) -> int:
        if self.was_open:
            return 0
        if self.was_frozen_counts is not None:
            return self.was_frozen_counts
        p = self.p
        a = self.angle_deg
        c = p.zero_counts + p.counts_per_deg * a + p.cubic_counts * a ** 3
        noise = self._noise
        if not noise:
            # a block of standard normals is the stream one call per sample would give
            noise += reversed(self.rng.standard_normal(NOISE_BLOCK).tolist())
        c += p.noise_counts * noise.pop()
        r = round(c)  # clipped to the ADC: min(ADC_MAX_COUNTS, max(0, r)), as comparisons
        if type(r) is not int:  # (round() of a float is an int: int() only when it is not)
            r = int(r)
        return r if 0 < r < ADC_MAX_COUNTS else 0 if r <= 0 else ADC_MAX_COUNTS

    def steering_torque_nm(self) -> float:
        return self.torque_nm

    def set_pwm(self, duty_pct: float) -> None:
        if not _isfinite(duty_pct):
            duty_pct = 0.0
        # max(-100.0, min(100.0, duty)), as comparisons (it runs at the inner loop's rate)
        d = duty_pct if duty_pct < 100.0 else 100.0
        self.pwm_cmd = d = d if d > -100.0 else -100.0
        self._delay.append((self.t_s + self.p.dead_time_s, d))

    def engage_switch(self) -> bool:
        return self.switch_pressed

    def direction_input(self) -> int:
        return _DIRECTION_BITS.get(self.direction, 0)

    # physics
    def flow_rate_deg_s(self, duty: float) -> float:
        p = self.p
        a = abs(duty)
        if a <= p.deadband_pct or self.valve_dead:
            return 0.0
        frac = (a - p.deadband_pct) / (p.saturation_pct - p.deadband_pct)
        if not frac < 1.0:  # min(1.0, frac), as a comparison
            frac = 1.0
        scale = p.rate_scale_left if duty > 0 else p.rate_scale_right
        return _copysign(frac * p.max_rate_deg_s * scale, duty)

    def advance(self, dt_s: float) -> None:
        """Integrate ``dt_s``: the delayed duties that take effect within the step flow
        from their own instant (those within STEP_EPS_S of its start: the whole step;
        of its end: from the next step, as the firmware's steps land on the plant's)."""
        t0 = self.t_s
        t1 = self.t_s = t0 + dt_s
        end = t1 - STEP_EPS_S
        travel = 0.0
        seg_start = t0
        delay = self._delay
        # a duty taking effect at this step's end (within STEP_EPS_S) flows from the next
        while delay and delay[0][0] <= end:
            t_on, duty = delay.popleft()
            if t0 + STEP_EPS_S < t_on < end:
                # the previous duty flowed up to t_on: integrate that part first
                travel += (self.flow_rate_deg_s(self.pwm_applied)
                           + self.operator_rate_deg_s) * (t_on - seg_start)
                seg_start = t_on
            self.pwm_applied = duty
        rate = self.flow_rate_deg_s(self.pwm_applied) + self.operator_rate_deg_s
        lim = self.p.max_angle_deg
        if seg_start == t0:  # no change inside the step: the whole step at one rate
            a = self.angle_deg + rate * dt_s
        else:
            travel += rate * (t1 - seg_start)
            a = self.angle_deg + travel
        # within the end stops: max(-lim, min(lim, a)), as comparisons
        a = a if a < lim else lim
        self.angle_deg = a if a > -lim else -lim

    def freeze_sensor(self) -> None:
        """``was_stuck``: the potentiometer's wiper sticks at its present value."""
        self.was_frozen_counts = self.was_counts()
