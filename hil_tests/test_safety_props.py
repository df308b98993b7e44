"""Stateful safety properties of host step + supervisor + VCU firmware + engage switch.

One simulated clock drives the VCU firmware and the steering plant (100 Hz) on a
synchronous CAN hub; the real host driver (CanopenVcu) and the VCU wheel-angle
backend read it; a Service is ticked by hand every 0.2 s with a small test
guide (its target angle set by the test) and a GNSS receiver whose speed and
course the test sets. Hypothesis interleaves operator actions (engage switch,
UI requests, torque on the wheel), faults (a failed status read, a step
exception, a daemon restart, WAS open or out of range, a stranger's RPDO1,
NaN inputs) and time.

Invariants (checked on every host tick, on observable things only):

* I1 the machine (host decision ENGAGED or VCU firmware ENGAGED) becomes
  engaged only within ENGAGE_WINDOW ticks of an operator engage action (a
  switch press after a release, or a UI engage request), and one action
  engages at most once.
* I2 the host shows ENGAGED only while the VCU is ENGAGED (LAG ticks allowed).
* I3 the VCU is ENGAGED only while the host commands engage (LAG ticks).
* I4 no non-finite number in a command handed to the driver or in the
  pipeline state.
* I5 after a step exception, an engaged or faulted host holds a latched FAULT,
  and a disengage command went out in that tick.
* I6 every latched fault can be acknowledged without a restart: causes removed,
  release+press (ack) then release+press (engage) engages host and VCU.
* I7 the host is not ENGAGED while the vehicle actually reverses (LAG ticks).
* I8 the host enters ENGAGED only on a tick with a finite guidance target and
  no override bit in the VCU status it read.

``ROWPILOT_PROPS=I2,I5`` checks only those (one invariant per run gives one
clean shrunk example each); ``ROWPILOT_PROPS_EXAMPLES`` sets max_examples.

Porting to other code: only the ``Harness`` accessors ``host_engaged``,
``host_state``, ``vcu_engaged`` and the fault injections touch internals.
"""

from __future__ import annotations

import math
import os
from dataclasses import fields, is_dataclass
from types import SimpleNamespace
from typing import Any

import pytest
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st
from hypothesis.stateful import (
    RuleBasedStateMachine,
    initialize,
    invariant,
    precondition,
    rule,
)

from drivers.base import GnssReceiver
from drivers.canopen_vcu import CanopenVcu
from drivers.errors import DriverError, DriverProtocolError
from drivers.registry import DriverContext
from drivers.samples import GnssFix, SteeringCommand, VcuStatus
from drivers.sim.clock import SimClock
from drivers.sim.vcu import SimulatedVcu, plant_for
from drivers.was import VcuWheelAngle
from firmware_bridge import contract as C
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.notify import Notifier
from pipeline.safety import SupervisorState
from pipeline.service import Devices, Service
from pipeline.step import Pipeline

from .scenes import TRACTOR, machine

TICK_S = 0.2
LAG = 2  # host ticks allowed between host and VCU agreeing
ENGAGE_WINDOW = 3  # ticks after an operator engage action in which engaging is allowed
HEADING_DEG = 90.0  # the vehicle drives east; reversing: course 270
TORQUE_NM = 5.0  # above the VCU's override threshold (3 Nm)
WAS_OUT_OF_RANGE_COUNTS = 3000  # beyond the calibration's max_counts 2950
NAN = float("nan")
RESTART_S = 2.0  # systemd/rowpilot.service RestartSec
BRINGUP_ATTEMPTS = 3

ALL = {"I1", "I2", "I3", "I4", "I5", "I6", "I7", "I8"}
_sel = os.environ.get("ROWPILOT_PROPS", "").strip()
ENABLED = {s.strip() for s in _sel.split(",") if s.strip()} if _sel else ALL
#: rules left out (``ROWPILOT_PROPS_SKIP=daemon_restart,step_raises_once``), to look for
#: a second way to break an invariant once the first is known
SKIP = {s.strip() for s in os.environ.get("ROWPILOT_PROPS_SKIP", "").split(",") if s.strip()}


def allowed(name: str) -> Any:
    return precondition(lambda self: name not in SKIP)


class Violation(AssertionError):
    pass


def check(name: str, ok: bool, msg: str) -> None:
    if name in ENABLED and not ok:
        raise Violation(f"{name}: {msg}")


# ------------------------------------------------------------------ test devices


class FakeGuide:
    """Always healthy RTK guidance on the line; the target angle is the test's."""

    def __init__(self) -> None:
        self.target_deg: float | None = 0.0

    def initial(self) -> GuidanceMemory:
        return GuidanceMemory()

    def update(self, mem: GuidanceMemory, inp: Any, health: Any, speed_mps: float | None,
               now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        return mem, GuidanceEstimate(ok=True, mode="rtk", reason="", lateral_offset_m=0.0,
                                     heading_error_rad=0.0, target_angle_deg=self.target_deg)


class FakeGnss(GnssReceiver):
    """A receiver with one fresh fix per read; the true signed speed is the test's.

    ``course``: "cog" (course over ground, 180 deg off when reversing), "none" (a
    receiver that sends no course), "nan".
    """

    def __init__(self, clock: SimClock) -> None:
        super().__init__(SimpleNamespace(driver="test"), clock)
        self.velocity_mps = 2.0  # true, signed: negative is reversing
        self.course = "cog"
        self.seq = 0

    def _open(self) -> None:
        pass

    def _latest(self) -> GnssFix | None:
        self.seq += 1
        v = self.velocity_mps
        course: float | None
        if self.course == "none":
            course = None
        elif self.course == "nan":
            course = NAN
        else:
            course = HEADING_DEG if not v < 0 else (HEADING_DEG + 180.0) % 360.0
        speed = abs(v) if math.isfinite(v) else v
        return GnssFix(t_rx_ns=self.clock.monotonic_ns(), seq=self.seq, time_utc=None,
                       lat_deg=40.0, lon_deg=-88.0, alt_m=200.0, quality=4, satellites=14,
                       hdop=0.8, age_s=1.0, speed_mps=speed, course_deg=course,
                       heading_deg=None, sigma_lat_m=0.02, sigma_lon_m=0.02,
                       sigma_alt_m=0.03)


class NoCamera:
    def open(self) -> None:
        pass

    def close(self) -> None:
        pass

    def latest(self) -> None:
        return None


class RecordingVcu(CanopenVcu):
    """The production driver; records what the host asks it to send, and can fail
    one status read."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        super().__init__(*a, **kw)
        self.sent: list[SteeringCommand] = []
        self.fail_status = 0

    def send(self, cmd: SteeringCommand) -> None:
        self.sent.append(cmd)
        super().send(cmd)

    def status(self) -> VcuStatus | None:
        if self.fail_status > 0:
            self.fail_status -= 1
            raise DriverProtocolError("vcu: injected status read failure")
        return super().status()


# ------------------------------------------------------------------ harness


class Harness:
    """Clock, simulated VCU + plant, the host (driver, WAS, service), the test's knobs."""

    def __init__(self, seed: int = 0) -> None:
        self.m = machine(str(TRACTOR))
        m = self.m
        self.clock = SimClock()
        plant = plant_for(m.vehicle.max_wheel_angle_deg, m.vehicle.max_wheel_rate_deg_s, seed,
                          m.wheel_angle.calibration)
        self.sim = SimulatedVcu(self.clock, m.vcu, plant)
        self.guide = FakeGuide()
        self.gnss = FakeGnss(self.clock)
        self.gnss.open()
        self.camera = NoCamera()
        self.stranger = self.sim.hub.network()
        self.stranger_task: Any = None
        self.step_failures = 0
        self.next_tick_ns = self.clock.now_ns
        self.bringup_failures: list[str] = []
        self.service: Service
        self.vcu: RecordingVcu
        self.start_host()

    # ---- the host daemon
    def start_host(self) -> None:
        """Bring-up as under systemd: a failed start is retried RESTART_S later."""
        m = self.m
        for _attempt in range(BRINGUP_ATTEMPTS):
            ctx = DriverContext(network_factory=self.sim.network_factory,
                                extras={"was_calibration": m.wheel_angle.calibration})
            self.vcu = RecordingVcu(m.vcu, self.clock, ctx)
            ctx.vcu = self.vcu
            try:
                self.vcu.open()
                break
            except DriverError as exc:
                self.bringup_failures.append(str(exc))
                self.vcu._close()  # open() failed half way: drop its network
                self.idle(RESTART_S)
        else:
            raise AssertionError(f"the daemon cannot start: {self.bringup_failures[-1]}")
        was = VcuWheelAngle(m.wheel_angle, self.clock, ctx)
        was.open()
        self.gnss.open()  # a clean stop closed it
        pipeline = Pipeline(m, self.guide)
        real_step = pipeline.step

        def step(state: Any, inp: Any, now: int) -> Any:
            if self.step_failures > 0:
                self.step_failures -= 1
                raise RuntimeError("injected step failure")
            return real_step(state, inp, now)

        pipeline.step = step  # type: ignore[method-assign]
        self.service = Service(pipeline, Devices(self.camera, self.gnss, self.vcu, was),
                               self.clock, Notifier(""))
        self.ticks: list[tuple[Any, Any]] = []
        self.service.hooks.append(lambda svc, inp, out: self.ticks.append((inp, out)))
        self.next_tick_ns = max(self.next_tick_ns, self.clock.now_ns)

    def stop_host(self, clean: bool) -> None:
        if clean:
            self.service._shutdown()
        else:  # kill -9: nothing more is sent
            self.vcu.close()

    def tick(self) -> Any:
        self.clock.advance_to(self.next_tick_ns)
        self.next_tick_ns += int(TICK_S * 1e9)
        return self.service.tick(self.clock.now_ns)

    def idle(self, seconds: float) -> None:
        """Time passes with no host (between two daemons)."""
        self.clock.advance(seconds)
        self.next_tick_ns = self.clock.now_ns

    # ---- observations (the only internals the invariants read)
    @property
    def host_state(self) -> SupervisorState:
        return self.service.state.supervisor.state

    @property
    def host_engaged(self) -> bool:
        return self.host_state is SupervisorState.ENGAGED

    @property
    def vcu_engaged(self) -> bool:
        return self.sim.firmware.state is C.State.ENGAGED

    # ---- operator and faults
    @property
    def plant(self) -> Any:
        return self.sim.plant

    def send_stranger(self, counter: int, engage: bool, target_deg: float) -> None:
        raw = max(-32768, min(32767, round(target_deg * C.CENTI)))
        self.stranger.send_message(C.RPDO1_BASE + self.m.vcu.node_id,
                                   C.RPDO1.pack(raw, C.control_word(engage, counter)))

    def stranger_burst(self, seconds: float, target_deg: float) -> None:
        self.stop_stranger()
        n = {"seq": 100}
        end = self.clock.now_ns + int(seconds * 1e9)

        def fn(now: int) -> None:
            if now > end:
                if self.stranger_task is not None:
                    self.stranger_task.active = False
                return
            n["seq"] = (n["seq"] + 37) % 256
            self.send_stranger(n["seq"], True, target_deg)

        self.stranger_task = self.clock.every(0.02, fn, "stranger", phase_s=0.013)

    def stop_stranger(self) -> None:
        if self.stranger_task is not None:
            self.stranger_task.active = False
            self.stranger_task = None

    def close(self) -> None:
        self.stop_stranger()
        self.vcu.close()
        self.sim.close()


def finite_tree(obj: Any, path: str = "state", depth: int = 0) -> list[str]:
    """Paths of non-finite floats in a (nested) dataclass."""
    bad: list[str] = []
    if depth > 6:
        return bad
    if isinstance(obj, float):
        # inf age: the sentinel for an input with no sample yet (health), not a value
        if math.isnan(obj) or (math.isinf(obj) and not path.endswith("age_s")):
            bad.append(path)
    elif is_dataclass(obj) and not isinstance(obj, type):
        for f in fields(obj):
            bad += finite_tree(getattr(obj, f.name), f"{path}.{f.name}", depth + 1)
    elif isinstance(obj, (tuple, list)):
        for i, v in enumerate(obj):
            bad += finite_tree(v, f"{path}[{i}]", depth + 1)
    return bad


# ------------------------------------------------------------------ the model


class SafetyMachine(RuleBasedStateMachine):
    """Operator, faults and time against the invariants."""

    @initialize()
    def start(self) -> None:
        self.h = Harness()
        self.n = 0  # host ticks so far (model time)
        self.switch = False
        self.engage_token_tick: int | None = None  # tick index of the last engage action
        self.token_used = False
        self.machine_engaged = False
        self.host_only = 0  # consecutive ticks host ENGAGED, VCU not
        self.vcu_only = 0  # consecutive ticks VCU ENGAGED, host not
        self.reverse_engaged = 0
        self.log_seen = 0
        self.prev_host_state = self.h.host_state
        self.n_sent = 0
        self.spoofed = False  # a smart stranger sent the next counter this tick
        self.tick()  # one tick so that the host has a status

    def teardown(self) -> None:
        h = getattr(self, "h", None)
        if h is not None:
            h.close()

    # ---- the model's bookkeeping
    def operator_engage_action(self) -> None:
        self.engage_token_tick = self.n
        self.token_used = False

    def _vcu_entered_engaged(self) -> bool:
        """The firmware entered ENGAGED since the last look (between ticks too)."""
        log = self.h.sim.state_log
        entered = any(s == "ENGAGED" for _, s, _ in log[self.log_seen:])
        self.log_seen = len(log)
        return entered

    def observe(self, step_failed: bool = False, before: SupervisorState | None = None) -> None:
        """After every host tick (and after a daemon's downtime)."""
        h = self.h
        host, vcu = h.host_engaged, h.vcu_engaged
        vcu_entered = self._vcu_entered_engaged()
        # I1
        engaged_now = host or vcu or vcu_entered
        if self.spoofed and not host:
            # docs/safety.md's limit: a node that sends the next counter engages the VCU;
            # the host must notice it at this very tick (FAULT) and command it off
            self.spoofed = False
            if vcu or vcu_entered:
                check("I3", h.host_state is SupervisorState.FAULT,
                      f"a spoofed engage not noticed: host {h.host_state.name}")
                engaged_now = False
        if engaged_now and not self.machine_engaged:
            ok = (self.engage_token_tick is not None and not self.token_used
                  and self.n - self.engage_token_tick <= ENGAGE_WINDOW)
            check("I1", ok, f"engaged (host {h.host_state.name}, vcu "
                  f"{h.sim.firmware.state.name}) with no operator engage action "
                  f"(last at tick {self.engage_token_tick}, now {self.n}, "
                  f"used {self.token_used})")
            self.token_used = True
        # a VCU told to disengage this tick leaves ENGAGED within its next 10 ms step
        # (I3 watches that it does): the machine counts as disengaged already
        told_off = bool(h.vcu.sent) and not h.vcu.sent[-1].engage
        self.machine_engaged = host or (vcu and not told_off)
        # I2, I3
        self.host_only = self.host_only + 1 if host and not vcu else 0
        self.vcu_only = self.vcu_only + 1 if vcu and not host else 0
        check("I2", self.host_only <= LAG,
              f"host ENGAGED for {self.host_only} ticks while the VCU is "
              f"{h.sim.firmware.state.name} (fault {h.sim.firmware.last_fault.name})")
        check("I3", self.vcu_only <= LAG,
              f"VCU ENGAGED for {self.vcu_only} ticks while the host is {h.host_state.name}")
        # I4
        sent = h.vcu.sent[self.n_sent:]
        self.n_sent = len(h.vcu.sent)
        for cmd in sent:
            check("I4", math.isfinite(cmd.target_angle_deg), f"non-finite command {cmd}")
        bad = finite_tree(h.service.state)
        check("I4", not bad, f"non-finite pipeline state: {bad}")
        # I5
        if step_failed:
            if before in (SupervisorState.ENGAGED, SupervisorState.FAULT):
                check("I5", h.host_state is SupervisorState.FAULT,
                      f"after a step exception while {before.name} the host is "
                      f"{h.host_state.name}, not a latched FAULT")
            check("I5", any(not c.engage for c in sent),
                  "no disengage command sent in the tick of the step exception")
        # I7
        self.reverse_engaged = (self.reverse_engaged + 1
                                if host and h.gnss.velocity_mps < 0 else 0)
        check("I7", self.reverse_engaged <= LAG,
              f"host ENGAGED for {self.reverse_engaged} ticks while reversing at "
              f"{h.gnss.velocity_mps} m/s (course mode {h.gnss.course})")
        # I8
        if host and self.prev_host_state is not SupervisorState.ENGAGED and h.ticks:
            inp, out = h.ticks[-1]
            tgt = out.guidance.target_angle_deg
            check("I8", tgt is not None and math.isfinite(tgt),
                  f"engaged on a tick with guidance target {tgt}")
            check("I8", inp.vcu is not None and not inp.vcu.override,
                  "engaged on a tick whose VCU status shows the override bit")
        self.prev_host_state = h.host_state

    def tick(self, k: int = 1) -> None:
        for _ in range(k):
            before = self.h.host_state
            failing = self.h.step_failures > 0
            self.h.tick()
            self.n += 1
            self.observe(step_failed=failing, before=before)

    # ---- rules: operator
    @rule()
    @allowed("press_switch")
    def press_switch(self) -> None:
        if not self.switch:
            self.operator_engage_action()
        self.switch = True
        self.h.plant.switch_pressed = True
        self.tick()

    @rule()
    @allowed("release_switch")
    def release_switch(self) -> None:
        self.switch = False
        self.h.plant.switch_pressed = False
        self.tick()

    @rule()
    @allowed("ui_engage")
    def ui_engage(self) -> None:
        self.operator_engage_action()
        self.h.service.request_engage()
        self.tick()

    @rule()
    @allowed("ui_disengage")
    def ui_disengage(self) -> None:
        self.h.service.request_disengage()
        self.tick()

    @rule(on=st.booleans())
    @allowed("torque_on_wheel")
    def torque_on_wheel(self, on: bool) -> None:
        self.h.plant.torque_nm = TORQUE_NM if on else 0.0
        self.tick()

    # ---- rules: host faults
    @rule()
    @allowed("status_read_fails_once")
    def status_read_fails_once(self) -> None:
        self.h.vcu.fail_status = 1
        self.tick()

    @rule()
    @allowed("step_raises_once")
    def step_raises_once(self) -> None:
        self.h.step_failures = 1
        self.tick()

    @rule(clean=st.booleans(), downtime_s=st.sampled_from([0.0, 0.1, 0.5, 1.0]))
    @allowed("daemon_restart")
    def daemon_restart(self, clean: bool, downtime_s: float) -> None:
        self.h.stop_host(clean)
        self.h.idle(downtime_s)
        self.h.start_host()
        self.n_sent = 0
        self.prev_host_state = self.h.host_state
        self.observe()
        self.tick()

    # ---- rules: VCU faults, strangers
    @rule(kind=st.sampled_from(["open", "out_of_range"]))
    @allowed("was_fault")
    def was_fault(self, kind: str) -> None:
        p = self.h.plant
        if kind == "open":
            p.was_open = True
        else:
            p.was_frozen_counts = WAS_OUT_OF_RANGE_COUNTS
        self.tick()

    @rule()
    @allowed("was_restored")
    def was_restored(self) -> None:
        p = self.h.plant
        p.was_open = False
        p.was_frozen_counts = None
        self.tick()

    @rule(counter=st.integers(0, 255), engage=st.booleans(),
          angle=st.sampled_from([0.0, 20.0, -20.0, 40.0]))
    @allowed("stranger_frame")
    def stranger_frame(self, counter: int, engage: bool, angle: float) -> None:
        self.h.send_stranger(counter, engage, angle)
        self.tick()

    @rule(ticks=st.integers(1, 5), angle=st.sampled_from([20.0, -20.0]))
    @allowed("stranger_burst")
    def stranger_burst(self, ticks: int, angle: float) -> None:
        self.h.stranger_burst(ticks * TICK_S, angle)
        self.tick(ticks)

    # ---- rules: inputs
    @rule(v=st.sampled_from([2.0, 1.0, 3.5, 0.1, 0.0, -1.0, -2.0, 5.0, NAN]))
    @allowed("set_speed")
    def set_speed(self, v: float) -> None:
        self.h.gnss.velocity_mps = v
        if math.isfinite(v) and v != 0:  # the operator moved the shuttle lever with it
            self.h.plant.direction = "reverse" if v < 0 else "forward"
        self.tick()

    @rule(mode=st.sampled_from(["forward", "reverse", "unknown"]))
    @allowed("set_selector")
    def set_selector(self, mode: str) -> None:
        """The direction selector's wiring: either signal, or neither (a broken wire)."""
        self.h.plant.direction = mode
        self.tick()

    @rule(angle=st.sampled_from([20.0, -20.0]))
    @allowed("smart_stranger")
    def smart_stranger(self, angle: float) -> None:
        """A node that reads the bus and sends the counter the VCU takes next."""
        fw = self.h.sim.firmware
        last = fw.accepted_seq if fw.accepted_seq is not None else fw.last_seq
        nxt = 0 if last is None else (last + 1) % 256
        self.h.send_stranger(nxt, True, angle)
        self.spoofed = True
        self.tick()

    @rule(mode=st.sampled_from(["cog", "none", "nan"]))
    @allowed("set_course_mode")
    def set_course_mode(self, mode: str) -> None:
        self.h.gnss.course = mode
        self.tick()

    @rule(angle=st.sampled_from([0.0, 5.0, -10.0, 20.0, NAN]))
    @allowed("set_target")
    def set_target(self, angle: float) -> None:
        self.h.guide.target_deg = angle
        self.tick()

    @rule(k=st.integers(1, 5))
    @allowed("advance")
    def advance(self, k: int) -> None:
        self.tick(k)

    # ---- I6: every fault can be acknowledged without a restart
    @rule()
    @allowed("recover")
    def recover(self) -> None:
        h = self.h
        h.stop_stranger()
        h.plant.torque_nm = 0.0
        h.plant.was_open = False
        h.plant.was_frozen_counts = None
        h.guide.target_deg = 0.0
        h.gnss.course = "cog"
        h.gnss.velocity_mps = 0.0  # the machine stops, the operator works the lever
        h.plant.direction = "reverse"  # (a direction not believed is believed again
        self.tick()  # only once the lever has moved: docs/safety.md)
        h.plant.direction = "forward"
        self.tick()
        h.gnss.velocity_mps = 2.0
        h.step_failures = 0
        h.vcu.fail_status = 0
        self.release_switch()
        self.tick(7)  # the VCU's override bit stays 1 s after the torque
        for _attempt in range(2):
            self.release_switch()
            self.press_switch()
            self.tick(2)
            if h.host_engaged and h.vcu_engaged:
                return
        check("I6", h.host_engaged and h.vcu_engaged,
              f"no way back after ack + engage: host {h.host_state.name} "
              f"(blockers {h.service.state.supervisor.last_blockers}), VCU "
              f"{h.sim.firmware.state.name} (fault {h.sim.firmware.fault.name})")

    @invariant()
    def harness_sane(self) -> None:
        assert self.h.sim.hub.handler_errors == 0


SafetyMachine.TestCase.settings = settings(
    max_examples=int(os.environ.get("ROWPILOT_PROPS_EXAMPLES", "200")),
    stateful_step_count=40, deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
TestSafetyProps = SafetyMachine.TestCase


# ------------------------------------------------------------------ known holes, one each


@pytest.fixture
def rig():  # type: ignore[no-untyped-def]
    h = Harness()
    h.tick()
    yield h
    h.close()


def settle(h: Harness, ticks: int = 5) -> None:
    for _ in range(ticks):
        h.tick()


def engage_by_switch(h: Harness) -> None:
    h.plant.switch_pressed = False
    h.tick()
    h.plant.switch_pressed = True
    h.tick()
    h.tick()
    assert h.host_engaged and h.vcu_engaged


def disengage_holding_switch(h: Harness) -> None:
    """Engaged with the switch held, then a UI disengage: the switch stays pressed."""
    engage_by_switch(h)
    h.service.request_disengage()
    settle(h, 3)
    assert not h.host_engaged and not h.vcu_engaged


def test_hole1a_held_switch_engages_after_failed_status_read(rig: Harness) -> None:
    disengage_holding_switch(rig)
    rig.vcu.fail_status = 1
    settle(rig, 3)
    assert not rig.host_engaged and not rig.vcu_engaged, "held switch engaged by itself"


def test_hole1b_held_switch_engages_after_step_exception(rig: Harness) -> None:
    disengage_holding_switch(rig)
    rig.step_failures = 1
    settle(rig, 3)
    assert not rig.host_engaged and not rig.vcu_engaged, "held switch engaged by itself"


def test_hole1c_held_switch_engages_after_restart(rig: Harness) -> None:
    disengage_holding_switch(rig)
    rig.stop_host(clean=True)
    rig.start_host()
    settle(rig, 5)
    assert not rig.host_engaged and not rig.vcu_engaged, "held switch engaged by itself"


def test_hole1d_held_switch_engages_after_a_vcu_reboot(rig: Harness) -> None:
    """A rebooting VCU reports no switch until its first status: that is not a
    release, so the held switch does not engage once the VCU is back (nor
    acknowledge the host's FAULT)."""
    disengage_holding_switch(rig)
    rig.sim.reboot()
    settle(rig, 15)
    assert rig.sim.firmware.state is C.State.READY
    assert not rig.host_engaged and not rig.vcu_engaged, "held switch engaged by itself"
    assert "fault_acknowledged" not in [e.code for _, o in rig.ticks[-15:] for e in o.events]


def test_hole2_vcu_refuses_engage_host_shows_engaged(rig: Harness) -> None:
    settle(rig)
    rig.plant.torque_nm = TORQUE_NM  # the VCU refuses to engage against the operator
    rig.service.request_engage()
    settle(rig, 10)
    assert not rig.vcu_engaged
    assert not rig.host_engaged, f"host {rig.host_state.name} while the VCU refused"


def test_hole3_stranger_rpdo_engages_vcu_unnoticed(rig: Harness) -> None:
    settle(rig)
    rig.stranger_burst(1.0, 20.0)
    engaged = 0
    for _ in range(5):
        rig.tick()
        engaged += rig.vcu_engaged
    noticed = [e.code for _, o in rig.ticks[-5:] for e in o.events]
    assert not rig.host_engaged
    assert engaged == 0 or noticed, (f"VCU ENGAGED at {engaged}/5 host ticks by a stranger, "
                                     f"angle {rig.plant.angle_deg:+.1f} deg; host events {noticed}")


def test_hole3b_a_stranger_s_next_counter_is_answered_with_a_disengage(rig: Harness) -> None:
    """A node that sends the counter the VCU takes next: the host driver hears the
    frame, answers with a disengage at once, and the host raises the alarm."""
    settle(rig)
    fw = rig.sim.firmware
    states = []
    rig.clock.every(0.001, lambda now: states.append(fw.state), "watch")
    rig.send_stranger((fw.accepted_seq + 1) % 256, True, 20.0)
    settle(rig, 2)
    assert C.State.ENGAGED not in states, "the VCU engaged for a stranger"
    assert rig.host_state is SupervisorState.FAULT
    assert rig.service.state.supervisor.fault_code == "vcu_foreign_command"
    assert abs(rig.plant.angle_deg) < 0.5


def test_hole4_nan_course_enters_pipeline_state(rig: Harness) -> None:
    rig.gnss.course = "nan"
    settle(rig, 2)
    assert not finite_tree(rig.service.state), finite_tree(rig.service.state)


def test_hole5_latching_vcu_fault_has_no_way_back(rig: Harness) -> None:
    engage_by_switch(rig)
    rig.plant.was_frozen_counts = WAS_OUT_OF_RANGE_COUNTS
    settle(rig, 2)
    assert rig.sim.firmware.state is C.State.FAULT
    rig.plant.was_frozen_counts = None
    settle(rig, 3)
    for _ in range(3):  # ack, engage, one more for luck
        rig.plant.switch_pressed = False
        rig.tick()
        rig.plant.switch_pressed = True
        settle(rig, 2)
    assert rig.host_engaged and rig.vcu_engaged, (
        f"host {rig.host_state.name} blockers {rig.service.state.supervisor.last_blockers}, "
        f"VCU {rig.sim.firmware.state.name} {rig.sim.firmware.fault.name}")


def test_hole6a_engage_with_nan_target(rig: Harness) -> None:
    rig.guide.target_deg = NAN
    settle(rig)
    rig.service.request_engage()
    rig.tick()
    assert not rig.host_engaged, "engaged with no valid command angle"


def test_hole6b_engage_with_override_bit_set(rig: Harness) -> None:
    engage_by_switch(rig)
    rig.plant.torque_nm = TORQUE_NM  # the operator steers: VCU override, bit held 1 s
    settle(rig, 2)
    rig.plant.torque_nm = 0.0
    rig.tick()
    st_ = rig.vcu.status()
    assert st_ is not None and st_.override
    rig.service.request_engage()
    rig.tick()
    assert not rig.host_engaged, "engaged while the VCU reports an override"


def test_hole7_no_course_reads_forward_while_reversing(rig: Harness) -> None:
    rig.gnss.course = "none"
    rig.gnss.velocity_mps = -2.0
    rig.plant.direction = "reverse"  # the shuttle lever the VCU reads
    settle(rig)
    rig.service.request_engage()
    settle(rig, 3)
    assert not rig.host_engaged, "engaged while reversing (receiver without course)"


def test_hole7b_start_while_reversing_reads_forward(rig: Harness) -> None:
    rig.gnss.velocity_mps = -2.0  # course over ground 270: the daemon starts on it
    rig.plant.direction = "reverse"
    rig.stop_host(clean=True)
    rig.start_host()
    settle(rig)
    rig.service.request_engage()
    settle(rig, 3)
    assert not rig.host_engaged, "engaged while reversing (daemon started in reverse)"


@pytest.mark.parametrize("course", ["cog", "none"])
def test_hole7c_a_selector_that_reads_neither_blocks_the_engage(rig: Harness,
                                                                course: str) -> None:
    rig.gnss.course = course
    rig.plant.direction = "unknown"  # a broken wire
    settle(rig)
    rig.service.request_engage()
    settle(rig, 3)
    assert not rig.host_engaged
    assert "direction_unknown" in rig.service.state.supervisor.last_blockers


def test_hole7d_rolling_back_with_the_selector_forward_disengages(rig: Harness) -> None:
    """The course turning round while moving, with the selector still forward (a
    wiring fault, rolling back on a slope): the direction is no longer believed."""
    engage_by_switch(rig)
    rig.gnss.velocity_mps = -2.0
    settle(rig, 2)
    assert not rig.host_engaged and not rig.vcu_engaged


def test_harness_engages_and_disengages(rig: Harness) -> None:
    """The harness itself: a normal engage and disengage work on any code."""
    engage_by_switch(rig)
    rig.plant.switch_pressed = False
    rig.service.request_disengage()
    settle(rig, 3)
    assert not rig.host_engaged and not rig.vcu_engaged
    assert all(math.isfinite(c.target_angle_deg) for c in rig.vcu.sent)


_ = DriverError  # re-exported for porting (status failures raise a DriverError)


def test_hole4b_nan_heading_from_the_receiver_poisons_the_fusion_filter() -> None:
    """A fix whose heading is NaN passes the driver's checks (only position, speed and
    HDOP are), gives a NaN offset against the line, and the filter accepts it: a
    NaN innovation is never above the gate."""
    from drivers.settings import Antenna
    from pipeline.config.machine import FusionConfig, GeoPoint, LineConfig, RtkConfig
    from pipeline.guidance import fusion
    from pipeline.guidance.lines import build_line
    from pipeline.guidance.rtk import RtkMemory, read_fix

    a = GeoPoint(lat_deg=40.1, lon_deg=-88.2)
    frame, line = build_line(LineConfig(kind="a_heading", a=a, heading_deg=0.0), "tangent")
    clock = SimClock()
    gnss = FakeGnss(clock)
    gnss.open()
    fix = gnss.latest()  # through the driver's validation
    assert fix is not None
    fix = GnssFix(**{**vars(fix), "lat_deg": a.lat_deg, "lon_deg": a.lon_deg,
                     "heading_deg": NAN})
    _, r = read_fix(RtkConfig(), frame, line, Antenna(x_m=0.0, y_m=0.0, z_m=2.2), RtkMemory(),
                    fix, True, clock.now_ns)
    cfg = FusionConfig()
    f, ok = fusion.measure_rtk(fusion.initial(cfg), cfg, r.offset_m, r.heading_err_rad,
                               r.sigma_m)
    bad = [v for v in f.x if not math.isfinite(v)]
    assert not ok and not bad, f"the filter took offset {r.offset_m}: state {f.x}"
