"""The pure step of the 5 Hz service: ``step(state, inputs, now) -> (state, outputs)``.

No sockets, clocks or randomness: everything comes in through
:class:`Inputs`, so a recorded run replays bit-exactly. The shell
(:mod:`pipeline.service`) collects the inputs, sends the command and
heartbeat, and publishes the status.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from drivers.clock import NS_PER_S
from drivers.frozen import evolve
from drivers.samples import Direction, SteeringCommand, VcuState, all_finite
from firmware_bridge import isobus
from firmware_bridge.contract import ENGAGE_CONFIRM_TICKS
from pipeline.config.machine import MachineConfig
from pipeline.control import limit
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory, Guide, finite_estimate
from pipeline.health import InputSpec, assess
from pipeline.inputs import LINE_ACTIONS, Health, Inputs, OperatorRequest, Reply
from pipeline.safety import (
    Conditions,
    Decision,
    Event,
    SupervisorMemory,
    SupervisorState,
    latch_fault,
    supervise,
)

__all__ = ["Health", "Inputs", "Outputs", "Pipeline", "State"]

DISENGAGE_WINS = "a disengage came in the same tick: not engaged (press engage again)"
UI_ENGAGE_OFF = ("engage from the screen is off (operator.ui_engage: false): use the "
                 "cab's engage switch")

SEQ_MODULO = 256
ACCEL_FILTER = 0.5  # first-order filter on the acceleration between fixes
DUAL_ANTENNA_FORWARD_DEG = 90.0  # course within this of the antennas' heading: forward
COURSE_FLIP_DEG = 120.0  # no vehicle turns this far between two fixes: the motion reversed
# An ISOBUS steering controller must follow the command (its Machine Info says what the
# wheel does). The wheel is expected between the host's last two commands (the newer
# one sent one tick, 200 ms, ago), widened by the tolerance: a fixed part (the
# controller's own control error and resolution) and what the wheel moves at the
# machine's full rate in the lag the band does not cover (the controller's dead time,
# <= 100 ms, plus the machine info's age, <= 150 ms, beyond the 200 ms tick). The
# simulated controller follows within 0.02 deg. Out of the band for the window: a fault.
TRACK_TOLERANCE_DEG = 1.0
TRACK_LAG_S = 0.05  # s: 100 ms + 150 ms - 200 ms
TRACK_WINDOW_S = 0.6  # s: out of the band this long (3 ticks after the first)
# The tractor's speed replaces GNSS's (no latency, the machine's direction); both fresh,
# they must agree within the larger of an absolute and a relative tolerance (wheel slip)
# for at most SPEED_DISAGREE_S, else a fault; the overspeed check takes the larger.
SPEED_AGREE_TOL_MPS = 0.5
SPEED_AGREE_REL = 0.25
SPEED_DISAGREE_S = 1.0
DIRECTION_UNKNOWN_ISOBUS = (
    "direction of travel unknown: the tractor sends no speed with its direction "
    "(machine selected or wheel-based speed; or vcu.speed_source is gnss) and the GNSS "
    "receiver has no second antenna for a heading; no engage without a known direction")


def _speed_against_gnss(machine_v: float, gnss_v: float | None, since_ns: int | None,
                        now_ns: int, max_speed_mps: float
                        ) -> tuple[list[tuple[str, str]], int | None]:
    """The tractor's speed (m/s, signed) against a fresh GNSS speed (None: none fresh):
    the faults (a lasting disagreement, an overspeed only GNSS sees) and since when
    they disagree (ns, None: they agree)."""
    if gnss_v is None:
        return [], None
    faults: list[tuple[str, str]] = []
    gm, mm = abs(gnss_v), abs(machine_v)
    tol = max(SPEED_AGREE_TOL_MPS, SPEED_AGREE_REL * max(gm, mm))
    since = None
    if abs(gm - mm) > tol:
        since = now_ns if since_ns is None else since_ns
        if (now_ns - since) / NS_PER_S >= SPEED_DISAGREE_S:
            faults.append(("speed_disagree", f"tractor speed {mm:.2f} m/s, GNSS {gm:.2f} m/s "
                                             f"for {(now_ns - since) / NS_PER_S:.1f} s"))
    if gm > max_speed_mps and gm > mm:
        faults.append(("overspeed", f"speed {gm:.2f} m/s (GNSS; the tractor says {mm:.2f})"))
    return faults, since


def _tracking(a0_deg: float, a1_deg: float, actual_deg: float, limited: bool,
              max_rate_deg_s: float, since_ns: int | None, now_ns: int
              ) -> tuple[tuple[str, str] | None, int | None]:
    """Whether the wheel (deg) lies between the last two commands (``a0``, ``a1``;
    ``limited``: the controller says it stops short, on the same side), within the
    tolerance: the fault once out of the band for the window, and since when it is
    out (ns, None: within)."""
    lo, hi = min(a0_deg, a1_deg), max(a0_deg, a1_deg)
    if limited:
        lo, hi = min(lo, 0.0), max(hi, 0.0)
    tol = TRACK_TOLERANCE_DEG + max_rate_deg_s * TRACK_LAG_S
    if max(lo - actual_deg, actual_deg - hi, 0.0) <= tol:
        return None, None
    since = now_ns if since_ns is None else since_ns
    if (now_ns - since) / NS_PER_S < TRACK_WINDOW_S:
        return None, since
    return ("tecu_not_following",
            f"the steering controller does not follow the command: wheel {actual_deg:+.1f} "
            f"deg, commanded {a1_deg:+.1f} deg (tolerance {tol:.1f} deg) for "
            f"{(now_ns - since) / NS_PER_S:.1f} s"), since


def _replies(requests: tuple[OperatorRequest, ...], est: GuidanceEstimate,
             decision: Decision, engaged_before: bool, ui_engage: bool,
             disengage: bool = False) -> tuple[Reply, ...]:
    """The answer to each of the screen's requests this tick: the guide's to the line
    actions (or a refusal where it has no line), the supervisor's to the others
    (``disengage``: a disengage came this tick, from the screen or the shell)."""
    # the guide answers its requests in order; ids are the screen's (two requests may
    # share one): each request takes the first unused answer to its id and action
    from_guide: dict[tuple[int, str], list[Reply]] = {}
    for rep in est.replies:
        from_guide.setdefault((rep.id, rep.action), []).append(rep)
    refused = "; ".join(decision.blocker_messages) or "refused"
    acked = any(e.code == "fault_acknowledged" for e in decision.events)
    engaged = decision.state is SupervisorState.ENGAGED
    out: list[Reply] = []
    for r in requests:
        if r.action in LINE_ACTIONS:
            mine = from_guide.get((r.id, r.action))
            out.append(mine.pop(0) if mine else Reply(
                r.id, r.action, False, f"{est.mode} guidance has no line to change"
                if est.mode != "none" else "this guidance has no line to change"))
        elif r.action == "engage":
            if not ui_engage:
                out.append(Reply(r.id, r.action, False, UI_ENGAGE_OFF))
            elif engaged:
                out.append(Reply(r.id, r.action, True,
                                 "already engaged" if engaged_before else "engaged"))
            elif acked:
                out.append(Reply(r.id, r.action, False,
                                 "fault acknowledged; press engage again to engage"))
            elif decision.state is SupervisorState.FAULT:
                out.append(Reply(r.id, r.action, False, "in FAULT: acknowledge it first"))
            elif disengage:
                out.append(Reply(r.id, r.action, False, DISENGAGE_WINS))
            else:
                out.append(Reply(r.id, r.action, False, refused))
        elif r.action == "disengage":
            out.append(Reply(r.id, r.action, True,
                             "disengaged" if engaged_before else "not engaged"))
        else:  # acknowledge
            out.append(Reply(r.id, r.action, acked,
                             "fault acknowledged" if acked else "no fault to acknowledge"))
    return tuple(out)


def _wrap_deg(a: float) -> float:
    """``a`` in [-180, 180] (deg), exactly: IEEE remainder, no rounding."""
    return math.remainder(a, 360.0)


@dataclass(frozen=True)
class State:
    """Everything carried from one tick to the next."""

    seq: int = 0
    tick: int = 0
    health: Health = field(default_factory=Health)
    supervisor: SupervisorMemory = field(default_factory=SupervisorMemory)
    guidance: GuidanceMemory = field(default_factory=GuidanceMemory)
    last_command: SteeringCommand = SteeringCommand(False, 0.0, 0)
    prior_command: SteeringCommand = SteeringCommand(False, 0.0, 0)  # the one before
    track_bad_since_ns: int | None = None  # the ISOBUS wheel out of the command's band
    speed_disagree_since_ns: int | None = None  # the tractor's speed against GNSS's
    #: the engage switch was seen released (by a fresh VCU status) since its last
    #: press: only then is the next "pressed" a press. Unknown readings never arm it.
    switch_armed: bool = False
    #: forward / reverse from the receiver's own heading (dual antenna), else unknown
    gnss_direction: Direction = Direction.UNKNOWN
    #: the course over ground while moving, and whether it has turned round since the
    #: selector last moved (the motion reversed without the lever: a wiring fault, a
    #: forged selector, or rolling back): a plausibility check, never the source
    course_ref_deg: float | None = None
    motion_flipped: bool = False
    last_selector: Direction = Direction.UNKNOWN  # the VCU's last direction reading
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
    #: what became of each of this tick's operator requests (the screen's), in order
    replies: tuple[Reply, ...] = ()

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
        #: the tracking check (a steering controller that decides on its own whether it
        #: follows: ISOBUS); the CANopen VCU is this host's own firmware
        self.check_tracking = m.vcu.driver == "isobus"

    def initial_state(self) -> State:
        return State(guidance=self.guide.initial())

    def after_failure(self, state: State, code: str, message: str, now_ns: int) -> State:
        """The state after an exception outside the pure path (the step itself, a
        hook, the shell): the supervisor's memory kept, FAULT latched (the alarm is
        emitted at the next tick), the switch disarmed, and the next command counter
        taken by the disengage the shell sends now (``state.last_command``)."""
        seq = (state.seq + 1) % SEQ_MODULO
        return replace(state, seq=seq, switch_armed=False,
                       last_command=SteeringCommand(False, 0.0, seq),
                       supervisor=latch_fault(state.supervisor, code, message, now_ns))

    def _health(self, prev: Health, inp: Inputs, now: int) -> Health:
        errs = {e.split(":", 1)[0] for e in inp.errors}
        samples = (inp.frame, inp.fix, inp.vcu, inp.was)
        olds = (prev.camera, prev.gnss, prev.vcu, prev.was)
        new = [
            assess(spec, old, None if s is None else s.seq, None if s is None else s.t_rx_ns,
                   now, spec.name in errs)
            for spec, old, s in zip(self.specs, olds, samples, strict=True)
        ]
        return Health(*new)

    def step(self, state: State, inp: Inputs, now_ns: int) -> tuple[State, Outputs]:
        """One tick. ``now_ns`` is the tick's monotonic time."""
        m = self.machine
        health = self._health(state.health, inp, now_ns)

        sf = m.safety
        vcu = inp.vcu
        vcu_alive = (health.vcu.alive and vcu is not None
                     and vcu.heartbeat_age_s <= m.vcu.heartbeat_timeout_s
                     and vcu.state is not VcuState.OFFLINE)
        # direction of travel: from an absolute source only. The VCU reads the machine's
        # direction selector; else the receiver's heading (two antennas) against its
        # course. Course flips alone cannot tell a machine started while reversing.
        gnss_dir = state.gnss_direction
        fix = inp.fix
        new_fix = (health.gnss.alive and health.gnss.new_sample and fix is not None
                   and fix.speed_mps is not None and math.isfinite(fix.speed_mps))
        if new_fix and fix is not None and fix.speed_mps is not None:
            if (fix.course_deg is not None and fix.heading_deg is not None
                    and fix.speed_mps >= sf.stop_speed_mps
                    and all_finite(fix.course_deg, fix.heading_deg)):
                gnss_dir = (Direction.FORWARD
                            if abs(_wrap_deg(fix.course_deg - fix.heading_deg))
                            < DUAL_ANTENNA_FORWARD_DEG else Direction.REVERSE)
            elif fix.speed_mps < sf.stop_speed_mps:
                gnss_dir = Direction.UNKNOWN  # standing: the next motion may go either way
        vcu_dir = vcu.direction if (vcu_alive and vcu is not None) else Direction.UNKNOWN
        course_ref, flipped = state.course_ref_deg, state.motion_flipped
        if vcu_dir is not state.last_selector:  # the lever moved: the motion may turn
            course_ref, flipped = None, False
        # the reference is kept across a stop (every real reversal passes through one;
        # no tractor turns round on the spot): only the lever resets it
        if (new_fix and fix is not None and fix.speed_mps is not None
                and fix.speed_mps >= sf.stop_speed_mps and fix.course_deg is not None
                and math.isfinite(fix.course_deg)):
            if (course_ref is not None
                    and abs(_wrap_deg(fix.course_deg - course_ref)) > COURSE_FLIP_DEG):
                flipped = not flipped
            course_ref = fix.course_deg
        if not health.gnss.alive:
            gnss_dir = Direction.UNKNOWN
        direction = vcu_dir if vcu_dir is not Direction.UNKNOWN else gnss_dir
        if gnss_dir is not Direction.UNKNOWN and direction is not gnss_dir:
            direction = Direction.UNKNOWN  # the selector and the antennas disagree
        if flipped:
            direction = Direction.UNKNOWN

        # speed: from a live fix, extrapolated to now with the acceleration between
        # fixes (the receiver's latency must not delay an overspeed); held briefly when
        # the fix drops; negative when reversing
        v_fix, t_fix, accel = state.fix_speed_mps, state.fix_t_ns, state.accel_mps2
        if new_fix and fix is not None and fix.speed_mps is not None:
            v_new = -fix.speed_mps if direction is Direction.REVERSE else fix.speed_mps
            if v_fix is not None and t_fix is not None and fix.t_rx_ns > t_fix:
                a = (v_new - v_fix) / ((fix.t_rx_ns - t_fix) / NS_PER_S)
                a = max(-sf.max_accel_mps2, min(sf.max_accel_mps2, a))
                accel += ACCEL_FILTER * (a - accel)
            v_fix, t_fix = v_new, fix.t_rx_ns
        # (held from the last *new* fix: a receiver repeating its last sentence with
        # fresh stamps is no speed after the hold)
        speed: float | None
        if v_fix is None or t_fix is None:
            speed = None
        elif health.gnss.alive or (now_ns - t_fix) / NS_PER_S <= sf.speed_hold_s:
            ahead = min(max(0.0, (now_ns - t_fix) / NS_PER_S), sf.speed_hold_s)
            speed = v_fix + accel * ahead
            if (speed < 0) != (v_fix < 0):  # extrapolation never reverses the machine
                speed = 0.0
        else:
            speed = None
        if speed is not None and not math.isfinite(speed):
            speed = None
        steering_faults: list[tuple[str, str]] = []
        if vcu is not None:
            steering_faults += list(vcu.integrity)
        # the tractor's own speed (ISOBUS machine selected or wheel-based), when it
        # reports one: no receiver latency, and its sign is the machine's direction;
        # checked against a fresh GNSS speed (a capped or forged one hides an overspeed)
        machine_v = vcu.machine_speed_mps if (vcu_alive and vcu is not None) else None
        disagree_since = None
        if machine_v is not None and math.isfinite(machine_v):
            gnss_v = speed if health.gnss.alive else None
            faults, disagree_since = _speed_against_gnss(
                machine_v, gnss_v, state.speed_disagree_since_ns, now_ns,
                m.vehicle.max_engage_speed_mps)
            steering_faults += faults
            speed = machine_v

        # (ISOBUS: no direction selector; without the tractor's own speed and direction
        # the direction comes from a second antenna only: say so when refusing)
        direction_entry: tuple[tuple[str, str], ...] = ()
        if self.check_tracking and direction is Direction.UNKNOWN and machine_v is None:
            direction_entry = (("direction_unknown", DIRECTION_UNKNOWN_ISOBUS),)
        engaged_before = state.supervisor.state is SupervisorState.ENGAGED
        gmem, est = self.guide.update(state.guidance, inp, health, speed, now_ns,
                                      engaged=engaged_before)

        est = finite_estimate(est, now_ns)  # whatever guide this is (a no-op on a checked one)
        was_ok = health.was.alive and inp.was is not None and inp.was.valid
        # the engage switch: a press is "pressed" after a "released", both read from a
        # fresh VCU status that carries the switch; a failed, stale or switchless read
        # (a VCU still booting) is neither, so it never makes a held switch look pressed
        armed = state.switch_armed
        switch_press = False
        if vcu_alive and vcu is not None:
            if vcu.engage_switch is False:
                armed = True
            elif vcu.engage_switch is True and armed:
                switch_press, armed = True, False
        # the operator's screen: engage only where the machine file allows it (the cab's
        # switch stays the primary); every request gets its reply below
        screen = [r for r in inp.requests if r.action in ("engage", "disengage", "acknowledge")]
        screen_engage = m.operator.ui_engage and any(r.action == "engage" for r in screen)
        screen_disengage = any(r.action == "disengage" for r in screen)
        screen_ack = any(r.action == "acknowledge" for r in screen)
        engage_req = inp.operator_engage or switch_press or screen_engage
        # the VCU follows this host: it echoes the counter of the host's last command
        # (one tick late at most), sees the host alive and, when engaged, says so
        echo = vcu.echo_seq if vcu is not None else None
        recent = {state.seq, (state.seq - 1) % SEQ_MODULO}
        echo_ok = not vcu_alive or state.tick == 0 or echo is None or echo in recent
        host_alive = bool(vcu is not None and vcu.host_alive)
        confirms = (vcu_alive and vcu is not None and vcu.state is VcuState.ENGAGED
                    and host_alive and echo == state.seq)

        # the command the control law asks for, limited: computed before the decision
        # so that an engage is refused when it would not be valid
        target = est.target_angle_deg
        candidate: float | None = None
        if target is not None and math.isfinite(target):
            prev = state.last_command.target_angle_deg if state.last_command.engage else (
                inp.was.angle_deg if inp.was is not None else 0.0)
            dt = 1.0 / m.service.rate_hz
            candidate = limit(target, prev, self.max_angle_deg,
                              m.vehicle.max_wheel_rate_deg_s, dt)
        command_ok = candidate is not None and math.isfinite(candidate)
        # the ISOBUS controller follows the command: the wheel it reports lies between
        # the last two commands sent, within the tolerance, after the dead time
        track_since = None
        if (self.check_tracking and engaged_before and state.last_command.engage
                and state.prior_command.engage and was_ok and inp.was is not None):
            limited = vcu is not None and vcu.limit_status in (
                isobus.LimitStatus.LIMITED_HIGH, isobus.LimitStatus.LIMITED_LOW)
            fault, track_since = _tracking(
                state.prior_command.target_angle_deg, state.last_command.target_angle_deg,
                inp.was.angle_deg, limited, m.vehicle.max_wheel_rate_deg_s,
                state.track_bad_since_ns, now_ns)
            if fault is not None:
                steering_faults.append(fault)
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
            operator_disengage=inp.operator_disengage or screen_disengage,
            operator_acknowledge=screen_ack,
            command_ok=command_ok or not est.ok,
            extra=est.events,
            off_line=off_line,
            vcu_confirms=confirms,
            vcu_echo_ok=echo_ok,
            vcu_host_alive=host_alive,
            direction=direction,
            confirm_ticks=ENGAGE_CONFIRM_TICKS,
            foreign_command=vcu is not None and vcu.foreign_commands > 0,
            guidance_entry=est.entry_blockers + direction_entry,
            vcu_exit_code=vcu.exit_code if vcu is not None else 0,
            vcu_limit_status=vcu.limit_status if vcu is not None else 0,
            steering_faults=tuple(steering_faults),
        )
        smem, decision = supervise(state.supervisor, cond, now_ns)

        seq = (state.seq + 1) % SEQ_MODULO
        if decision.engage and decision.hold_last_command:
            angle = state.last_command.target_angle_deg
        elif decision.engage and decision.hold_straight:
            angle = 0.0
        elif decision.engage and candidate is not None:
            angle = candidate
        else:
            angle = 0.0
        engage = decision.engage
        if not math.isfinite(angle):  # unreachable by the checks above; never sent
            angle, engage = 0.0, False
            smem = latch_fault(smem, "bad_command", "a non-finite angle reached the command",
                               now_ns)
        cmd = SteeringCommand(engage=engage, target_angle_deg=angle, seq=seq,
                              fault_reset=decision.fault_reset)
        new_state = evolve(
            state, seq=seq, tick=state.tick + 1, health=health, supervisor=smem,
            guidance=gmem, last_command=cmd, prior_command=state.last_command,
            track_bad_since_ns=track_since, speed_disagree_since_ns=disagree_since,
            switch_armed=armed,
            gnss_direction=gnss_dir, course_ref_deg=course_ref, motion_flipped=flipped,
            last_selector=vcu_dir,
            fix_speed_mps=v_fix, fix_t_ns=t_fix,
            accel_mps2=accel,
        )
        out = Outputs(
            t_ns=now_ns, tick=new_state.tick, command=cmd, decision=decision, guidance=est,
            speed_mps=speed,
            inputs_alive=(health.camera.alive, health.gnss.alive, health.vcu.alive,
                          health.was.alive),
            replies=(_replies(inp.requests, est, decision, engaged_before,
                              m.operator.ui_engage, cond.operator_disengage)
                     if inp.requests else ()),
        )
        return new_state, out
