"""The safety supervisor: when the machine may steer, and what to do on faults.

States (spec, issue 6): ``DISENGAGED`` (some engage condition is missing),
``READY`` (all hold; waiting for the operator), ``ENGAGED`` (steering),
``FAULT`` (a fault ended an engagement; the alarm stays until the operator
acknowledges with an engage request, which returns to DISENGAGED/READY; a
second request engages). The supervisor never engages by itself.

Failed checks become events of a severity, as in openpilot, instead of
exceptions: ``no_entry`` blocks engaging, ``warning`` alarms only,
``soft_disable`` disengages to DISENGAGED (operator action), and
``immediate_disable`` disengages to FAULT with an alarm.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

from drivers.samples import VcuState


class SupervisorState(enum.Enum):
    DISENGAGED = "DISENGAGED"
    READY = "READY"
    ENGAGED = "ENGAGED"
    FAULT = "FAULT"


class Severity(enum.Enum):
    INFO = "info"
    WARNING = "warning"
    NO_ENTRY = "no_entry"
    SOFT_DISABLE = "soft_disable"
    IMMEDIATE_DISABLE = "immediate_disable"


@dataclass(frozen=True)
class Event:
    """Something the operator and the log must know about, at tick time ``t_ns``."""

    t_ns: int
    code: str
    severity: Severity
    message: str = ""


@dataclass(frozen=True)
class Conditions:
    """Everything the supervisor decides on, computed by the step from inputs."""

    vcu_alive: bool
    vcu_state: VcuState | None
    vcu_fault_code: int
    vcu_override: bool
    was_ok: bool
    speed_mps: float | None
    min_speed_mps: float
    max_speed_mps: float
    stop_speed_mps: float
    guidance_ok: bool
    guidance_reason: str
    overruns: int
    max_overruns: int
    operator_engage: bool
    operator_disengage: bool
    command_ok: bool = True
    extra: tuple[Event, ...] = ()
    off_line: str = ""  # why the vehicle is not where the line is (offset or heading)


@dataclass(frozen=True)
class SupervisorMemory:
    state: SupervisorState = SupervisorState.DISENGAGED
    since_ns: int = 0
    fault_code: str = ""
    vcu_was_engaged: bool = False
    last_blockers: tuple[str, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class Decision:
    """The supervisor's verdict for one tick."""

    state: SupervisorState
    engage: bool
    hold_last_command: bool
    hold_straight: bool
    events: tuple[Event, ...]
    blockers: tuple[str, ...]


def _entry_blockers(c: Conditions) -> list[tuple[str, str]]:
    """Reasons the machine may not engage (code, message)."""
    out: list[tuple[str, str]] = []
    if not c.vcu_alive:
        out.append(("vcu_not_alive", "no live VCU heartbeat"))
    elif c.vcu_state is VcuState.FAULT:
        out.append(("vcu_fault", f"VCU fault 0x{c.vcu_fault_code:04X}"))
    elif c.vcu_state not in (VcuState.READY, VcuState.ENGAGED):
        out.append(("vcu_not_ready", f"VCU state {c.vcu_state}"))
    if not c.was_ok:
        out.append(("was_invalid", "wheel-angle sensor not valid"))
    if c.speed_mps is None:
        out.append(("no_speed", "speed unknown"))
    elif not c.min_speed_mps <= c.speed_mps <= c.max_speed_mps:
        out.append(("speed_out_of_range", f"speed {c.speed_mps:.2f} m/s"))
    if not c.guidance_ok:
        out.append(("no_guidance", c.guidance_reason or "no healthy guidance source"))
    elif c.off_line:
        out.append(("off_line", c.off_line))
    return out


def _disable_events(c: Conditions, mem: SupervisorMemory, t_ns: int) -> list[Event]:
    """Reasons to stop steering now, while engaged."""
    ev: list[Event] = []
    imm = Severity.IMMEDIATE_DISABLE
    if not c.vcu_alive:
        ev.append(Event(t_ns, "vcu_lost", imm, "VCU heartbeat lost"))
    elif c.vcu_state is VcuState.FAULT:
        ev.append(Event(t_ns, "vcu_fault", imm, f"VCU fault 0x{c.vcu_fault_code:04X}"))
    elif c.vcu_state is VcuState.BOOT:
        ev.append(Event(t_ns, "vcu_reboot", imm, "VCU rebooted"))
    elif c.vcu_override:
        ev.append(Event(t_ns, "operator_override", Severity.SOFT_DISABLE,
                        "operator steered; disengaged"))
    elif mem.vcu_was_engaged and c.vcu_state is VcuState.READY:
        ev.append(Event(t_ns, "vcu_disengaged", imm, "VCU left ENGAGED on its own"))
    if not c.was_ok:
        ev.append(Event(t_ns, "was_invalid", imm, "wheel-angle sensor not valid"))
    if c.overruns >= c.max_overruns:
        ev.append(Event(t_ns, "loop_overrun", imm, f"{c.overruns} deadlines missed in a row"))
    if c.speed_mps is None:
        ev.append(Event(t_ns, "no_speed", imm, "speed unknown"))
    elif c.speed_mps < 0:
        ev.append(Event(t_ns, "reverse", imm, "reversing"))
    elif c.speed_mps < c.stop_speed_mps:
        # stopping: the next motion may be backwards, and GNSS cannot tell yet
        ev.append(Event(t_ns, "stopped", Severity.SOFT_DISABLE,
                        f"speed {c.speed_mps:.2f} m/s: direction of travel unknown"))
    elif c.speed_mps > c.max_speed_mps:
        ev.append(Event(t_ns, "overspeed", imm, f"speed {c.speed_mps:.2f} m/s"))
    if not c.guidance_ok:
        ev.append(Event(t_ns, "no_guidance", imm, c.guidance_reason or "no healthy source"))
    elif c.off_line:  # a wrong or broken line, or a vehicle far off it: do not steer there
        ev.append(Event(t_ns, "off_line", imm, c.off_line))
    if not c.command_ok:
        ev.append(Event(t_ns, "bad_command", imm, "the control law produced no valid angle"))
    if c.operator_disengage:
        ev.append(Event(t_ns, "operator_disengage", Severity.SOFT_DISABLE, "operator request"))
    return ev


def supervise(mem: SupervisorMemory, c: Conditions, t_ns: int
              ) -> tuple[SupervisorMemory, Decision]:
    """One supervisor step (pure)."""
    events: list[Event] = list(c.extra)
    S = SupervisorState
    state = mem.state
    blockers = _entry_blockers(c)
    blocker_codes = tuple(code for code, _ in blockers)
    hold_last = False
    hold_straight = False
    fault_code = mem.fault_code

    if state is S.ENGAGED:
        disable = _disable_events(c, mem, t_ns)
        events += disable
        if any(e.severity is Severity.IMMEDIATE_DISABLE for e in disable):
            state = S.FAULT
            fault_code = next(e.code for e in disable
                              if e.severity is Severity.IMMEDIATE_DISABLE)
        elif any(e.severity is Severity.SOFT_DISABLE for e in disable):
            state = S.DISENGAGED
        else:
            hold_last = c.overruns == 1
            hold_straight = c.speed_mps is not None and c.speed_mps < c.min_speed_mps
    elif state is S.FAULT:
        if c.operator_engage:
            events.append(Event(t_ns, "fault_acknowledged", Severity.INFO, fault_code))
            state = S.READY if not blockers else S.DISENGAGED
            fault_code = ""
    else:
        state = S.READY if not blockers else S.DISENGAGED
        if c.operator_engage:
            if blockers:
                for code, msg in blockers:
                    events.append(Event(t_ns, code, Severity.NO_ENTRY, msg))
            else:
                events.append(Event(t_ns, "engaged", Severity.INFO, "operator request"))
                state = S.ENGAGED
    if state is not mem.state and state is S.FAULT:
        events.append(Event(t_ns, "alarm", Severity.WARNING, f"disengaged: {fault_code}"))
    engaged = state is S.ENGAGED
    new = SupervisorMemory(
        state=state,
        since_ns=t_ns if state is not mem.state else mem.since_ns,
        fault_code=fault_code,
        vcu_was_engaged=engaged and c.vcu_state is VcuState.ENGAGED,
        last_blockers=blocker_codes,
    )
    return new, Decision(state, engaged, hold_last, hold_straight, tuple(events), blocker_codes)
