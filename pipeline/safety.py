"""The safety supervisor: when the machine may steer, and what to do on faults.

States (spec, issue 6): ``DISENGAGED`` (some engage condition is missing),
``READY`` (all hold; waiting for the operator), ``ENGAGED`` (steering),
``FAULT`` (a fault ended an engagement, or the daemon itself failed; the alarm
stays until the operator acknowledges with an engage press, which returns to
DISENGAGED/READY and asks the VCU to reset its own fault; a second press
engages). The supervisor never engages by itself. The invariants it keeps are
written down in ``docs/safety.md``.

Entry is never weaker than staying engaged: every condition that would end an
engagement also blocks one (:func:`_blockers` is built from the same checks
as :func:`_disable_events`), so a new disable check cannot be forgotten at
entry.

Failed checks become events of a severity, as in openpilot, instead of
exceptions: ``no_entry`` blocks engaging, ``warning`` alarms only,
``soft_disable`` disengages to DISENGAGED (operator action), and
``immediate_disable`` disengages to FAULT with an alarm.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace

from drivers.frozen import evolve
from drivers.samples import Direction, VcuState
from firmware_bridge import isobus

#: guidance reasons that are faults of their own name (not "no_guidance")
GUIDANCE_FAULTS = frozenset({"row_lock_lost"})
UNCOMMANDED_TICKS = 1  # ticks the VCU may report ENGAGED after the host stopped asking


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
    """Everything the supervisor decides on, computed by the step from inputs.

    :ivar operator_engage: an operator engage *press* this tick (a switch
        release seen before it, or a request from the operator's screen).
    :ivar vcu_confirms: the VCU reports ENGAGED, echoes the counter of the
        host's last command and sees the host alive.
    :ivar vcu_echo_ok: the VCU's echoed counter is the host's own (or it has
        none yet): nobody else is commanding it.
    :ivar direction: the direction of travel (UNKNOWN blocks, REVERSE disengages).
    :ivar off_line: why the vehicle is not where the line is (offset or heading), or "".

    Every field is required: a check the step forgets to fill must not default to
    "all is well".
    """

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
    #: the operator acknowledged a fault from the screen: like an engage press in
    #: FAULT (or on a VCU fault the host never latched), and never an engage
    operator_acknowledge: bool
    command_ok: bool
    extra: tuple[Event, ...]
    off_line: str
    vcu_confirms: bool
    vcu_echo_ok: bool
    vcu_host_alive: bool
    direction: Direction
    confirm_ticks: int
    foreign_command: bool  # another node's command frame heard on the bus
    #: the guidance source's reasons not to engage now (code, message): entry only
    guidance_entry: tuple[tuple[str, str], ...]
    #: an ISOBUS steering controller's exit reason code and guidance limit status (0:
    #: none; always 0 for the CANopen VCU)
    vcu_exit_code: int
    vcu_limit_status: int
    #: faults found by the step or the VCU driver that end steering at once (code,
    #: message): an ISOBUS controller not following the command, a stranger posing as
    #: it, the tractor's speed disagreeing with GNSS (none for the CANopen VCU)
    steering_faults: tuple[tuple[str, str], ...]


@dataclass(frozen=True)
class SupervisorMemory:
    """What the supervisor carries between ticks.

    :ivar unconfirmed_ticks: ticks in a row ENGAGED without the VCU's confirmation.
    :ivar uncommanded_ticks: ticks in a row the VCU reports ENGAGED while the host
        does not command it.
    :ivar pending: events to emit at the next tick (a fault latched outside the step).
    """

    state: SupervisorState = SupervisorState.DISENGAGED
    since_ns: int = 0
    fault_code: str = ""
    vcu_was_engaged: bool = False
    last_blockers: tuple[str, ...] = field(default_factory=tuple)
    unconfirmed_ticks: int = 0
    uncommanded_ticks: int = 0
    pending: tuple[Event, ...] = ()


@dataclass(frozen=True)
class Decision:
    """The supervisor's verdict for one tick.

    :ivar fault_reset: ask the VCU to leave its FAULT (the operator acknowledged).
    :ivar blocker_messages: each blocker's reason in words, in the order of ``blockers``.
    """

    state: SupervisorState
    engage: bool
    hold_last_command: bool
    hold_straight: bool
    events: tuple[Event, ...]
    blockers: tuple[str, ...]
    fault_reset: bool = False
    blocker_messages: tuple[str, ...] = ()


def latch_fault(mem: SupervisorMemory, code: str, message: str, t_ns: int
                ) -> SupervisorMemory:
    """The supervisor memory after a fault latched outside :func:`supervise` (an
    exception in the step or the shell): FAULT, the alarm emitted at the next
    tick, everything else kept. A FAULT already latched keeps its first code."""
    if mem.state is SupervisorState.FAULT:
        return replace(mem, pending=(*mem.pending, Event(t_ns, code, Severity.WARNING,
                                                         message)))
    alarm = Event(t_ns, "alarm", Severity.WARNING, f"disengaged: {code}")
    # (the engaged-only counters need no reset: the next tick in FAULT clears them)
    return replace(mem, state=SupervisorState.FAULT, since_ns=t_ns, fault_code=code,
                   pending=(*mem.pending,
                            Event(t_ns, code, Severity.IMMEDIATE_DISABLE, message), alarm))


def _vcu_ready_blockers(c: Conditions) -> list[tuple[str, str]]:
    """Entry only: the VCU must be READY (or already ENGAGED) and see this host."""
    out: list[tuple[str, str]] = []
    if not c.vcu_alive:
        out.append(("vcu_not_alive", "no live VCU heartbeat"))
    elif c.vcu_state is VcuState.FAULT:
        out.append(("vcu_fault", f"VCU fault 0x{c.vcu_fault_code:04X}"))
    elif c.vcu_state not in (VcuState.READY, VcuState.ENGAGED):
        out.append(("vcu_not_ready", f"VCU state {c.vcu_state}"))
    elif not c.vcu_host_alive:
        out.append(("vcu_host_not_alive", "the VCU does not see this host yet"))
    if not c.vcu_echo_ok:
        out.append(("vcu_foreign_command", "the VCU took a command counter this host "
                                           "did not send"))
    return out


def _blockers(c: Conditions, mem: SupervisorMemory, t_ns: int) -> list[tuple[str, str]]:
    """Reasons the machine may not engage (code, message): the entry-only checks,
    then every check that would disengage an engaged machine."""
    out = _vcu_ready_blockers(c)
    out += list(c.guidance_entry)
    if c.speed_mps is not None and math.isfinite(c.speed_mps) \
            and 0 <= c.speed_mps < c.min_speed_mps:
        out.append(("speed_out_of_range", f"speed {c.speed_mps:.2f} m/s"))
    # not "left ENGAGED on its own": that is no reason against engaging. (The stored
    # unconfirmed count is always below confirm_ticks: reaching it is a FAULT.)
    as_if_engaged = evolve(mem, vcu_was_engaged=False)
    out += [(e.code, e.message) for e in _disable_events(c, as_if_engaged, t_ns)]
    first: dict[str, str] = {}
    for code, msg in out:  # each code once, with its first message
        first.setdefault(code, msg)
    return list(first.items())


def _disable_events(c: Conditions, mem: SupervisorMemory, t_ns: int) -> list[Event]:
    """Reasons to stop steering now, while engaged (and, through :func:`_blockers`,
    not to start)."""
    ev: list[Event] = []
    imm = Severity.IMMEDIATE_DISABLE
    if not c.vcu_alive:
        ev.append(Event(t_ns, "vcu_lost", imm, "VCU heartbeat lost"))
    elif c.vcu_state is VcuState.FAULT:
        ev.append(Event(t_ns, "vcu_fault", imm, f"VCU fault 0x{c.vcu_fault_code:04X}"))
    elif c.vcu_state is VcuState.BOOT:
        ev.append(Event(t_ns, "vcu_reboot", imm, "VCU rebooted"))
    elif c.vcu_state is VcuState.NOT_READY:
        ev.append(Event(t_ns, "vcu_not_ready", imm, "the tractor's steering is not armed "
                                                    "or is locked out"))
    elif c.vcu_override:
        ev.append(Event(t_ns, "operator_override", Severity.SOFT_DISABLE,
                        "operator steered; disengaged"))
    elif (row := isobus.exit_reason(c.vcu_exit_code)) is not None:
        sev = Severity.SOFT_DISABLE if row.reaction is isobus.Reaction.SOFT else imm
        ev.append(Event(t_ns, row.event, sev, f"steering controller exit {c.vcu_exit_code}: "
                                              f"{row.text}"))
    elif c.vcu_limit_status == isobus.LimitStatus.OPERATOR_LIMITED:
        ev.append(Event(t_ns, "tecu_operator_limited", Severity.SOFT_DISABLE,
                        "the operator limits the steering controller"))
    elif c.vcu_limit_status == isobus.LimitStatus.NON_RECOVERABLE_FAULT:
        ev.append(Event(t_ns, "tecu_limit_fault", imm,
                        "the steering controller reports a non-recoverable fault"))
    elif mem.vcu_was_engaged and c.vcu_state is VcuState.READY:
        ev.append(Event(t_ns, "vcu_disengaged", imm, "VCU left ENGAGED on its own"))
    elif mem.unconfirmed_ticks >= c.confirm_ticks:
        ev.append(Event(t_ns, "vcu_not_engaged", imm,
                        f"the VCU has not confirmed the engagement in {c.confirm_ticks} "
                        "ticks (refused, or not following this host's commands)"))
    for code, msg in c.steering_faults:
        ev.append(Event(t_ns, code, imm, msg))
    if not c.was_ok:
        ev.append(Event(t_ns, "was_invalid", imm, "wheel-angle sensor not valid"))
    if c.overruns >= c.max_overruns:
        ev.append(Event(t_ns, "loop_overrun", imm, f"{c.overruns} deadlines missed in a row"))
    if c.direction is Direction.REVERSE:
        ev.append(Event(t_ns, "reverse", imm, "reversing"))
    elif c.direction is not Direction.FORWARD:
        ev.append(Event(t_ns, "direction_unknown", imm, "direction of travel unknown"))
    if c.speed_mps is None or not math.isfinite(c.speed_mps):
        ev.append(Event(t_ns, "no_speed", imm, "speed unknown"))
    elif c.speed_mps < 0:
        if c.direction is not Direction.REVERSE:
            ev.append(Event(t_ns, "reverse", imm, "reversing"))
    elif c.speed_mps < c.stop_speed_mps:
        # stopping: the next motion may be backwards
        ev.append(Event(t_ns, "stopped", Severity.SOFT_DISABLE,
                        f"speed {c.speed_mps:.2f} m/s: stopping"))
    elif c.speed_mps > c.max_speed_mps:
        ev.append(Event(t_ns, "overspeed", imm, f"speed {c.speed_mps:.2f} m/s"))
    if not c.guidance_ok:
        code = c.guidance_reason if c.guidance_reason in GUIDANCE_FAULTS else "no_guidance"
        ev.append(Event(t_ns, code, imm, c.guidance_reason or "no healthy source"))
    elif c.off_line:  # a wrong or broken line, or a vehicle far off it: do not steer there
        ev.append(Event(t_ns, "off_line", imm, c.off_line))
    if not c.command_ok:
        ev.append(Event(t_ns, "bad_command", imm, "the control law produced no valid angle"))
    if not c.vcu_echo_ok:
        ev.append(Event(t_ns, "vcu_foreign_command", imm,
                        "the VCU took a command counter this host did not send"))
    elif c.foreign_command:
        ev.append(Event(t_ns, "vcu_foreign_command", imm,
                        "another node sent the VCU a command"))
    if c.operator_disengage:
        ev.append(Event(t_ns, "operator_disengage", Severity.SOFT_DISABLE, "operator request"))
    return ev


def supervise(mem: SupervisorMemory, c: Conditions, t_ns: int
              ) -> tuple[SupervisorMemory, Decision]:
    """One supervisor step (pure)."""
    events: list[Event] = [*mem.pending, *c.extra]
    S = SupervisorState
    state = mem.state
    blockers = _blockers(c, mem, t_ns)
    blocker_codes = tuple(code for code, _ in blockers)
    hold_last = False
    hold_straight = False
    fault_reset = False
    fault_code = mem.fault_code
    unconfirmed = mem.unconfirmed_ticks
    # the VCU steering while this host did not command it on the last tick: a stranger
    # on the bus, or a VCU that ignores the disengage. The status is read 200 ms after
    # the last command and the VCU reports every 20 ms, so one such tick is enough.
    uncommanded = (mem.uncommanded_ticks + 1
                   if state is not S.ENGAGED and c.vcu_alive and c.vcu_state is VcuState.ENGAGED
                   else 0)
    vcu_latched = c.vcu_alive and c.vcu_state is VcuState.FAULT

    if state is S.ENGAGED:
        unconfirmed = 0 if c.vcu_confirms else unconfirmed + 1
        disable = _disable_events(c, evolve(mem, unconfirmed_ticks=unconfirmed), t_ns)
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
    elif uncommanded >= UNCOMMANDED_TICKS and state is not S.FAULT:
        code = "vcu_engaged_uncommanded"
        events.append(Event(t_ns, code, Severity.IMMEDIATE_DISABLE,
                            "the VCU reports ENGAGED while this host commands disengage"))
        state, fault_code = S.FAULT, code
    elif c.foreign_command and state is not S.FAULT:
        code = "vcu_foreign_command"  # someone else commands the VCU: the alarm
        events.append(Event(t_ns, code, Severity.IMMEDIATE_DISABLE,
                            "another node sent the VCU a command"))
        state, fault_code = S.FAULT, code
    elif state is S.FAULT:
        if c.operator_engage or c.operator_acknowledge:
            # the acknowledgement: the host's alarm goes, and the VCU is asked to leave
            # its own FAULT (it does so only once its cause is gone)
            events.append(Event(t_ns, "fault_acknowledged", Severity.INFO, fault_code))
            state = S.READY if not blockers else S.DISENGAGED
            fault_code = ""
            fault_reset = True
    else:
        state = S.READY if not blockers else S.DISENGAGED
        if (c.operator_engage or c.operator_acknowledge) and vcu_latched:
            # a VCU fault the host never latched (at start-up, in READY): the press
            # acknowledges it; engaging takes another press
            events.append(Event(t_ns, "fault_acknowledged", Severity.INFO,
                                f"VCU fault 0x{c.vcu_fault_code:04X}"))
            fault_reset = True
        elif c.operator_engage:
            if blockers:
                for code, msg in blockers:
                    events.append(Event(t_ns, code, Severity.NO_ENTRY, msg))
            else:
                events.append(Event(t_ns, "engaged", Severity.INFO, "operator request"))
                state = S.ENGAGED
                unconfirmed = 0
    if state is not mem.state and state is S.FAULT:
        events.append(Event(t_ns, "alarm", Severity.WARNING, f"disengaged: {fault_code}"))
    engaged = state is S.ENGAGED
    new = SupervisorMemory(
        state=state,
        since_ns=t_ns if state is not mem.state else mem.since_ns,
        fault_code=fault_code,
        vcu_was_engaged=engaged and c.vcu_state is VcuState.ENGAGED,
        last_blockers=blocker_codes,
        unconfirmed_ticks=unconfirmed if engaged else 0,
        uncommanded_ticks=uncommanded,
    )
    return new, Decision(state, engaged, hold_last, hold_straight, tuple(events),
                         blocker_codes, fault_reset, tuple(m for _, m in blockers))
