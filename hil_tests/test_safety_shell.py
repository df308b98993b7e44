"""Safety hardening of the step and the daemon's shell (docs/safety.md), one
regression test per class of hole, on mock devices driven tick by tick.

The mock VCU keeps the contract's rules (echoed counter, fault reset edge,
disengage always taken); the cross-process and firmware rules are in
test_vcu_contract.py and the interleavings in test_safety_props.py.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import pytest

from drivers.errors import DriverTimeoutError
from drivers.mock import MockGnss, MockVcu
from drivers.samples import Direction, VcuState
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.safety import SupervisorState
from pipeline.service import SHUTDOWN_BUDGET_S, Service

from .helpers import mock_service

TICK_S = 0.2
S = SupervisorState


class SteadyGuide:
    """A healthy source asking for ``target`` (deg); the test may make it NaN."""

    def __init__(self) -> None:
        self.target = 1.0
        self.offset = 0.02

    def initial(self) -> GuidanceMemory:
        return GuidanceMemory()

    def update(self, mem: GuidanceMemory, inp: Any, health: Any, speed: float | None,
               now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        return mem, GuidanceEstimate(ok=True, mode="rtk", reason="rtk_fixed",
                                     lateral_offset_m=self.offset, heading_error_rad=0.0,
                                     target_angle_deg=self.target)


class Rig:
    """A service on mock devices, moving at 2 m/s, ticked by hand."""

    def __init__(self) -> None:
        self.guide = SteadyGuide()
        self.svc, self.clk = mock_service(guide=self.guide)
        self.svc.open_devices()
        gnss = self.svc.devices.gnss
        assert isinstance(gnss, MockGnss)
        gnss._fixes = [dataclasses.replace(f, speed_mps=2.0, course_deg=90.0)
                       for f in gnss._fixes]
        vcu = self.svc.devices.vcu
        assert isinstance(vcu, MockVcu)
        self.vcu = vcu
        self.outs: list[Any] = []

    def tick(self, n: int = 1) -> Any:
        out = None
        for _ in range(n):
            self.clk.advance(TICK_S)
            out = self.svc.tick(self.clk.monotonic_ns())
            self.outs.append(out)
        return out

    @property
    def state(self) -> SupervisorState:
        return self.svc.state.supervisor.state

    def press(self) -> None:
        """The cab's switch: released for a tick, pressed for a tick, released."""
        self.vcu.engage_switch = False
        self.tick()
        self.vcu.engage_switch = True
        self.tick()
        self.vcu.engage_switch = False

    def engage(self) -> None:
        self.tick(3)
        self.press()
        self.tick()
        assert self.state is S.ENGAGED and self.vcu.state is VcuState.ENGAGED


def events(rig: Rig) -> list[str]:
    return [e.code for o in rig.outs if o is not None for e in o.events]


# ------------------------------------------------------------ 1. engaging by itself


def test_a_held_switch_never_engages_without_a_release_first() -> None:
    """At start (a restart by systemd with the switch down) the switch must be seen
    released before a press counts."""
    rig = Rig()
    rig.vcu.engage_switch = True
    rig.tick(10)
    assert rig.state is not S.ENGAGED and rig.vcu.state is VcuState.READY
    rig.vcu.engage_switch = False
    rig.tick()
    rig.vcu.engage_switch = True
    rig.tick(2)
    assert rig.state is S.ENGAGED


def test_a_status_without_the_switch_is_not_a_release() -> None:
    """A VCU still booting reports no switch (None): that arms nothing, so the held
    switch is no press once the switch is reported again."""
    rig = Rig()
    rig.vcu.engage_switch = True  # held since before the start
    rig.tick(3)
    rig.vcu.engage_switch = None  # type: ignore[assignment]
    rig.tick(2)
    rig.vcu.engage_switch = True
    rig.tick(3)
    assert rig.state is not S.ENGAGED and rig.vcu.state is not VcuState.ENGAGED


def test_a_failed_status_read_is_not_a_release() -> None:
    rig = Rig()
    rig.engage()
    rig.vcu.engage_switch = True  # the operator holds the switch down
    rig.svc.request_disengage()
    rig.tick()
    assert rig.state is S.DISENGAGED
    real = rig.vcu._status

    def fail_once() -> Any:
        rig.vcu._status = real  # type: ignore[method-assign]
        raise DriverTimeoutError("no status this tick")

    rig.vcu._status = fail_once  # type: ignore[method-assign]
    rig.tick(5)
    assert rig.svc.counters["input_error:vcu"] == 1
    assert rig.state is not S.ENGAGED and rig.vcu.state is not VcuState.ENGAGED


def test_a_step_exception_keeps_the_supervisor_memory_and_latches_fault(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Engaged, the step raises: the command right after is a disengage, FAULT is
    latched (not wiped to DISENGAGED), a held switch does not re-engage, and the
    operator's acknowledge then a press engage again."""
    rig = Rig()
    rig.engage()
    rig.vcu.engage_switch = True  # held down through the failure
    real = rig.svc.pipeline.step
    calls = {"n": 0}

    def flaky(state: Any, inputs: Any, now: int) -> Any:
        calls["n"] += 1
        if calls["n"] == 1:
            raise ZeroDivisionError("bug")
        return real(state, inputs, now)

    monkeypatch.setattr(rig.svc.pipeline, "step", flaky)
    n_sent = len(rig.vcu.sent)
    assert rig.tick() is None
    assert rig.vcu.sent[n_sent].engage is False  # the disengage, this very tick
    assert rig.vcu.state is VcuState.READY
    assert rig.state is S.FAULT and rig.svc.state.supervisor.fault_code == "step_error"
    rig.tick(5)
    assert rig.state is S.FAULT  # held switch: no ack, no engage
    assert "alarm" in events(rig) and "step_error" in events(rig)
    rig.press()  # acknowledge
    rig.tick()
    assert rig.state is S.READY
    rig.press()
    rig.tick()
    assert rig.state is S.ENGAGED


@pytest.mark.parametrize("where", ["hook", "status_sink"])
def test_an_exception_in_the_shell_disengages_and_latches_fault(where: str) -> None:
    rig = Rig()
    rig.engage()
    boom = {"on": True}

    def broken(*args: Any) -> None:
        if boom["on"]:
            boom["on"] = False
            raise RuntimeError(f"{where} broke")

    if where == "hook":
        rig.svc.hooks.append(broken)
        rig.tick()
    else:
        rig.svc.status_sink = broken
        rig.svc._publish_status()
    assert rig.vcu.sent[-1].engage is False and rig.vcu.state is VcuState.READY
    assert rig.state is S.FAULT
    rig.tick(3)
    assert rig.state is S.FAULT and not rig.vcu.sent[-1].engage


# ------------------------------------------------- 2. ENGAGED while the VCU is not


def test_a_vcu_that_refuses_the_engage_ends_the_engagement_within_the_confirm_ticks(
        ) -> None:
    from firmware_bridge.contract import ENGAGE_CONFIRM_TICKS

    rig = Rig()
    rig.tick(3)
    rig.vcu.override = True  # the operator's hand on the wheel: the VCU refuses
    rig.vcu.engage_switch = False
    rig.tick()
    rig.vcu.override = False
    # the override bit clears in the status but the VCU refuses anyway (stays READY)
    rig.vcu._was_engage = True  # it never sees a rising edge
    rig.vcu.engage_switch = True
    rig.tick()
    assert rig.state is S.ENGAGED and rig.vcu.state is VcuState.READY
    rig.tick(ENGAGE_CONFIRM_TICKS)
    assert rig.state is S.FAULT
    assert rig.svc.state.supervisor.fault_code in ("vcu_not_engaged", "vcu_disengaged")


def test_engaging_is_refused_with_the_override_bit_set() -> None:
    rig = Rig()
    rig.tick(3)
    rig.vcu.override = True
    rig.press()
    rig.tick()
    assert rig.state is not S.ENGAGED
    assert "operator_override" in rig.svc.state.supervisor.last_blockers


def test_engaging_is_refused_without_a_valid_command_angle() -> None:
    rig = Rig()
    rig.guide.target = math.nan
    rig.tick(3)
    rig.press()
    rig.tick()
    assert rig.state is not S.ENGAGED and rig.vcu.state is not VcuState.ENGAGED
    assert all(math.isfinite(c.target_angle_deg) for c in rig.vcu.sent)


# ------------------------------------------ 3. the VCU steering while host disengaged


def test_a_vcu_engaged_by_someone_else_latches_fault_and_is_commanded_off() -> None:
    rig = Rig()
    rig.tick(3)
    real = rig.vcu._status

    def stranger() -> Any:  # a stranger's frames engage it again before every read
        rig.vcu.state = VcuState.ENGAGED
        return real()

    rig.vcu._status = stranger  # type: ignore[method-assign]
    rig.tick()
    assert rig.state is S.FAULT
    assert rig.svc.state.supervisor.fault_code == "vcu_engaged_uncommanded"
    assert not rig.vcu.sent[-1].engage
    rig.vcu._status = real  # type: ignore[method-assign]
    rig.tick()
    assert rig.vcu.state is VcuState.READY and rig.state is S.FAULT


def test_an_echoed_counter_the_host_did_not_send_disengages() -> None:
    rig = Rig()
    rig.engage()
    real = rig.vcu._status

    def foreign() -> Any:
        return dataclasses.replace(real(), echo_seq=(rig.svc.state.seq + 77) % 256)

    rig.vcu._status = foreign  # type: ignore[method-assign]
    rig.tick()
    assert rig.state is S.FAULT and not rig.vcu.sent[-1].engage


# ---------------------------------------------------------------- 5. a way back


def test_a_latched_vcu_fault_is_acknowledged_by_the_operator_for_host_and_vcu() -> None:
    rig = Rig()
    rig.engage()
    rig.vcu.inject_fault(0xFF10)
    rig.tick()
    assert rig.state is S.FAULT
    rig.vcu.clear_fault()
    rig.press()  # acknowledge: the host's alarm and the VCU's fault reset
    rig.tick()
    assert any(c.fault_reset for c in rig.vcu.sent)
    assert rig.vcu.state is VcuState.READY and rig.state is S.READY
    rig.press()
    rig.tick()
    assert rig.state is S.ENGAGED and rig.vcu.state is VcuState.ENGAGED


def test_a_vcu_fault_at_start_up_is_acknowledged_by_a_press_not_engaged() -> None:
    rig = Rig()
    rig.vcu.inject_fault(0xFF10)
    rig.vcu.clear_fault()
    rig.tick(3)
    assert "vcu_fault" in rig.svc.state.supervisor.last_blockers
    rig.press()
    rig.tick()
    assert rig.vcu.state is VcuState.READY and rig.state is not S.ENGAGED
    rig.press()
    rig.tick()
    assert rig.state is S.ENGAGED


# ------------------------------------------------------------ 7. direction of travel


@pytest.mark.parametrize("direction", [Direction.REVERSE, Direction.UNKNOWN])
def test_no_engage_unless_the_direction_selector_reads_forward(direction: Direction) -> None:
    """A receiver with no course, a daemon started while reversing: the direction
    comes from the VCU's selector input (or two antennas), never from course flips."""
    rig = Rig()
    rig.vcu.direction = direction
    rig.tick(3)
    rig.press()
    rig.tick()
    assert rig.state is not S.ENGAGED
    code = "reverse" if direction is Direction.REVERSE else "direction_unknown"
    assert code in rig.svc.state.supervisor.last_blockers


def test_the_selector_going_to_reverse_disengages_at_once() -> None:
    rig = Rig()
    rig.engage()
    rig.vcu.direction = Direction.REVERSE
    rig.tick()
    assert rig.state is S.FAULT and rig.svc.state.supervisor.fault_code == "reverse"


# ------------------------------------------------------------------ 8. the shell


def test_the_shutdown_budget_holds_with_a_hung_recorder() -> None:
    import threading
    import time

    svc, _ = mock_service()
    release = threading.Event()

    class Hung:
        def write_tick(self, inputs: Any, outputs: Any) -> None:
            pass

        def close(self, timeout_s: float | None = None) -> None:
            release.wait(30)  # a disk that never answers, ignoring the timeout

    svc.recorder = Hung()

    def stop(service: Service, inputs: Any, outputs: Any) -> None:
        service.request_stop("test")

    svc.hooks.append(stop)
    t0 = time.monotonic()
    assert svc.run(install_signals=False) == 0
    took = time.monotonic() - t0
    release.set()
    assert svc.counters["shutdown_budget_exceeded"] == 1
    assert svc.shutdown_s is not None and svc.shutdown_s <= SHUTDOWN_BUDGET_S + 0.2
    assert took < SHUTDOWN_BUDGET_S + 1.0
    vcu = svc.devices.vcu
    assert isinstance(vcu, MockVcu) and vcu.sent[-1].engage is False


def test_a_fresh_state_is_disarmed_so_a_held_switch_is_no_press() -> None:
    """What a restart starts from: the switch not armed, whatever else is ready."""
    from pipeline.step import State

    rig = Rig()
    rig.tick(3)
    rig.vcu.engage_switch = True  # held through the restart
    rig.svc.state = dataclasses.replace(rig.svc.state, switch_armed=State().switch_armed)
    rig.tick(3)
    assert rig.state is not S.ENGAGED and rig.vcu.state is not VcuState.ENGAGED


def test_a_guide_that_is_not_checked_is_checked_by_the_step() -> None:
    """The step applies the guides' final finiteness check to whatever guide it has:
    a NaN offset with a valid angle is no guidance."""
    rig = Rig()
    rig.guide.offset = math.nan
    rig.tick(3)
    rig.press()
    rig.tick()
    assert rig.state is not S.ENGAGED and rig.vcu.state is not VcuState.ENGAGED
    assert "no_guidance" in rig.svc.state.supervisor.last_blockers
