"""The pure step of the 5 Hz service: ``step(state, inputs, now) -> (state, outputs)``.

No sockets, clocks or randomness: everything comes in through
:class:`Inputs`, so a recorded run replays bit-exactly. The shell
(:mod:`pipeline.service`) collects the inputs, sends the command and
heartbeat, and publishes the status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from drivers.samples import (
    DepthFrame,
    GnssFix,
    SteeringCommand,
    VcuState,
    VcuStatus,
    WheelAngle,
)
from pipeline.config.machine import MachineConfig
from pipeline.control import limit
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory, Guide
from pipeline.health import InputHealth, InputSpec, assess
from pipeline.safety import Conditions, Decision, Event, SupervisorMemory, supervise

SEQ_MODULO = 256
ACCEL_FILTER = 0.5  # first-order filter on the acceleration between fixes


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


@dataclass(frozen=True, eq=False)
class Inputs:
    """The newest sample of every input at tick time ``t_ns`` (None: none yet).

    :ivar operator_engage: the operator asked to engage during the last period.
    :ivar overruns: deadlines missed in a row before this tick.
    :ivar errors: ``"kind:ErrorName"`` for every input that raised this tick.
    """

    t_ns: int
    frame: DepthFrame | None
    fix: GnssFix | None
    vcu: VcuStatus | None
    was: WheelAngle | None
    operator_engage: bool = False
    operator_disengage: bool = False
    overruns: int = 0
    errors: tuple[str, ...] = ()


@dataclass(frozen=True)
class Health:
    camera: InputHealth = field(default_factory=InputHealth)
    gnss: InputHealth = field(default_factory=InputHealth)
    vcu: InputHealth = field(default_factory=InputHealth)
    was: InputHealth = field(default_factory=InputHealth)


@dataclass(frozen=True)
class State:
    """Everything carried from one tick to the next."""

    seq: int = 0
    tick: int = 0
    health: Health = field(default_factory=Health)
    supervisor: SupervisorMemory = field(default_factory=SupervisorMemory)
    guidance: GuidanceMemory = field(default_factory=GuidanceMemory)
    last_command: SteeringCommand = SteeringCommand(False, 0.0, 0)
    last_speed_mps: float | None = None
    last_engage_switch: bool = False
    reversing: bool = False
    last_course_deg: float | None = None
    fix_speed_mps: float | None = None  # the last fix's, signed
    fix_t_ns: int | None = None
    accel_mps2: float = 0.0


@dataclass(frozen=True)
class Outputs:
    """What one tick decided: the command and why."""

    t_ns: int
    tick: int
    command: SteeringCommand
    decision: Decision
    guidance: GuidanceEstimate
    speed_mps: float | None
    inputs_alive: tuple[bool, bool, bool, bool]  # camera, gnss, vcu, was

    @property
    def events(self) -> tuple[Event, ...]:
        return self.decision.events


class Pipeline:
    """The step, with what it precomputes from the machine config."""

    def __init__(self, machine: MachineConfig, guide: Guide) -> None:
        self.machine = machine
        self.guide = guide
        m = machine
        self.specs = (
            InputSpec("camera", m.camera.rate_hz, m.camera.max_age_s),
            InputSpec("gnss", m.gnss.rate_hz, m.gnss.max_age_s),
            InputSpec("vcu", m.vcu.rate_hz, m.vcu.max_age_s),
            InputSpec("was", m.wheel_angle.rate_hz, m.wheel_angle.max_age_s),
        )
        self.max_angle_deg = min(m.vcu.limits.max_angle_deg, m.vehicle.max_wheel_angle_deg)

    def initial_state(self) -> State:
        return State(guidance=self.guide.initial())

    def _health(self, prev: Health, inp: Inputs, now: int) -> Health:
        errs = {e.split(":", 1)[0] for e in inp.errors}
        samples = (inp.frame, inp.fix, inp.vcu, inp.was)
        olds = (prev.camera, prev.gnss, prev.vcu, prev.was)
        new = [
            assess(spec, old, None if s is None else s.seq, None if s is None else s.t_rx_ns,
                   now, spec.name in errs)
            for spec, old, s in zip(self.specs, olds, samples, strict=False)
        ]
        return Health(*new)

    def step(self, state: State, inp: Inputs, now_ns: int) -> tuple[State, Outputs]:
        """One tick. ``now_ns`` is the tick's monotonic time."""
        m = self.machine
        health = self._health(state.health, inp, now_ns)

        # speed: from a live fix, extrapolated to now with the acceleration between
        # fixes (the receiver's latency must not delay an overspeed); held briefly when
        # the fix drops; negative when the course over ground flips (reversing: no
        # vehicle turns 120 deg in one fix)
        sf = m.safety
        reversing = state.reversing
        course = state.last_course_deg
        v_fix, t_fix, accel = state.fix_speed_mps, state.fix_t_ns, state.accel_mps2
        fix = inp.fix
        if (health.gnss.alive and health.gnss.new_sample and fix is not None
                and fix.speed_mps is not None and math.isfinite(fix.speed_mps)):
            if fix.course_deg is not None and fix.speed_mps >= sf.stop_speed_mps:
                if course is not None and abs(_wrap_deg(fix.course_deg - course)) > 120.0:
                    reversing = not reversing
                course = fix.course_deg
            v_new = -fix.speed_mps if reversing else fix.speed_mps
            if v_fix is not None and t_fix is not None and fix.t_rx_ns > t_fix:
                a = (v_new - v_fix) / ((fix.t_rx_ns - t_fix) / 1e9)
                a = max(-sf.max_accel_mps2, min(sf.max_accel_mps2, a))
                accel += ACCEL_FILTER * (a - accel)
            v_fix, t_fix = v_new, fix.t_rx_ns
        speed: float | None
        if v_fix is None or t_fix is None:
            speed = None
        elif health.gnss.alive or health.gnss.age_s <= sf.speed_hold_s:
            ahead = min(max(0.0, (now_ns - t_fix) / 1e9), sf.speed_hold_s)
            speed = v_fix + accel * ahead
            if (speed < 0) != (v_fix < 0):  # extrapolation never reverses the machine
                speed = 0.0
        else:
            speed = None

        gmem, est = self.guide.update(state.guidance, inp, health, speed, now_ns)

        vcu = inp.vcu
        vcu_alive = (health.vcu.alive and vcu is not None
                     and vcu.heartbeat_age_s <= m.vcu.heartbeat_timeout_s
                     and vcu.state is not VcuState.OFFLINE)
        was_ok = health.was.alive and inp.was is not None and inp.was.valid
        switch = bool(vcu.engage_switch) if vcu is not None else False
        engage_req = inp.operator_engage or (switch and not state.last_engage_switch)

        target = est.target_angle_deg
        command_ok = target is not None and math.isfinite(target)
        off_line = ""
        if est.ok and est.lateral_offset_m is not None \
                and abs(est.lateral_offset_m) > sf.max_offset_m:
            off_line = (f"{est.lateral_offset_m:+.2f} m off the line "
                        f"(safety.max_offset_m {sf.max_offset_m:g})")
        elif est.ok and est.heading_error_rad is not None \
                and abs(math.degrees(est.heading_error_rad)) > sf.max_heading_error_deg:
            off_line = (f"{math.degrees(est.heading_error_rad):+.1f} deg across the line "
                        f"(safety.max_heading_error_deg {sf.max_heading_error_deg:g})")
        cond = Conditions(
            vcu_alive=vcu_alive,
            vcu_state=vcu.state if vcu is not None else None,
            vcu_fault_code=vcu.fault_code if vcu is not None else 0,
            vcu_override=bool(vcu.override) if vcu is not None else False,
            was_ok=was_ok,
            speed_mps=speed,
            min_speed_mps=m.vehicle.min_engage_speed_mps,
            stop_speed_mps=sf.stop_speed_mps,
            max_speed_mps=m.vehicle.max_engage_speed_mps,
            guidance_ok=est.ok,
            guidance_reason=est.reason,
            overruns=inp.overruns,
            max_overruns=m.service.max_consecutive_overruns,
            operator_engage=engage_req,
            operator_disengage=inp.operator_disengage,
            command_ok=command_ok or not est.ok,
            extra=est.events,
            off_line=off_line,
        )
        smem, decision = supervise(state.supervisor, cond, now_ns)

        seq = (state.seq + 1) % SEQ_MODULO
        if decision.engage and decision.hold_last_command:
            angle = state.last_command.target_angle_deg
        elif decision.engage and decision.hold_straight:
            angle = 0.0
        elif decision.engage and command_ok:
            assert target is not None
            prev = state.last_command.target_angle_deg if state.last_command.engage else (
                inp.was.angle_deg if inp.was is not None else 0.0)
            dt = 1.0 / m.service.rate_hz
            angle = limit(target, prev, self.max_angle_deg, m.vehicle.max_wheel_rate_deg_s, dt)
        else:
            angle = 0.0
        cmd = SteeringCommand(engage=decision.engage, target_angle_deg=angle, seq=seq)
        new_state = replace(
            state, seq=seq, tick=state.tick + 1, health=health, supervisor=smem,
            guidance=gmem, last_command=cmd, last_speed_mps=speed, last_engage_switch=switch,
            reversing=reversing, last_course_deg=course, fix_speed_mps=v_fix, fix_t_ns=t_fix,
            accel_mps2=accel,
        )
        out = Outputs(
            t_ns=now_ns, tick=new_state.tick, command=cmd, decision=decision, guidance=est,
            speed_mps=speed,
            inputs_alive=(health.camera.alive, health.gnss.alive, health.vcu.alive,
                          health.was.alive),
        )
        return new_state, out
