"""Attacks on the bus and the shell found by an independent review of the safety
hardening, each a regression test of the mechanism that closes its class
(docs/safety.md): forged VCU status frames (the switch debounced over the VCU's own
frames; a VCU heartbeat saying "not operational" believed), a node interleaving
commands (two talkers latch SEQUENCE_ERROR; the host answers another node's engage),
NMT reset communication (keeps FAULT), a failed send (latches FAULT), a VCU that
reboots during its reconfiguration (configured again).

The rig is the real Service, step and CanopenVcu on the simulated firmware's bus,
with mock camera, GNSS and WAS, on one simulated clock.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import pytest

import drivers.canopen_vcu as cv
from drivers.canopen_vcu import CanopenVcu
from drivers.errors import DriverTimeoutError
from drivers.mock import MockGnss
from drivers.registry import DriverContext
from drivers.samples import VcuState
from drivers.sim.clock import SimClock
from drivers.sim.vcu import SimulatedVcu, plant_for
from firmware_bridge import contract as C
from firmware_bridge.transport import SyncNetwork
from pipeline.app import build_devices
from pipeline.notify import Notifier
from pipeline.safety import SupervisorState
from pipeline.service import Service
from pipeline.step import Pipeline

from .helpers import mock_machine
from .scenes import TRACTOR, machine
from .test_safety_shell import Rig, SteadyGuide
from .test_vcu_contract import RAW_HOSTS, engaged_raw, ready_raw
from .vcu_rig import close_all, make_rig

TICK_S = 0.2
S = SupervisorState


@pytest.fixture(autouse=True)
def _close_rigs() -> Any:
    yield
    while RAW_HOSTS:
        RAW_HOSTS.pop().sim.close()
    close_all()


class CanRig:
    """The service on the production VCU driver and the simulated firmware; an
    attacker's network on the same bus."""

    def __init__(self) -> None:
        tractor = machine(str(TRACTOR))
        m = dataclasses.replace(mock_machine(), vcu=tractor.vcu)
        self.clock = SimClock()
        plant = plant_for(tractor.vehicle.max_wheel_angle_deg,
                          tractor.vehicle.max_wheel_rate_deg_s, 0,
                          tractor.wheel_angle.calibration)
        self.sim = SimulatedVcu(self.clock, tractor.vcu, plant)
        devices = build_devices(mock_machine(), self.clock)
        ctx = DriverContext(network_factory=self.sim.network_factory,
                            extras={"was_calibration": tractor.wheel_angle.calibration})
        self.vcu = CanopenVcu(tractor.vcu, self.clock, ctx)
        devices.vcu = self.vcu
        self.guide = SteadyGuide()
        self.svc = Service(Pipeline(m, self.guide), devices, self.clock, Notifier(""))
        self.svc.open_devices()
        gnss = devices.gnss
        assert isinstance(gnss, MockGnss)
        gnss._fixes = [dataclasses.replace(f, speed_mps=2.0, course_deg=90.0)
                       for f in gnss._fixes]
        self.attacker: SyncNetwork = self.sim.hub.network()
        self.outs: list[Any] = []
        #: when set, every real TPDO1 is shadowed at once by a forged copy whose status
        #: word is ``shadow(word)`` (the attacker wins the race by answering each frame)
        self.shadow = None
        self.forged = 0
        self.attacker.subscribe(C.TPDO1_BASE + self.fw.node_id, self._on_real_tpdo1)

    def _on_real_tpdo1(self, _c: int, d: bytearray, _t: float) -> None:
        if self.shadow is None:
            return
        word, angle, pwm, fault = C.TPDO1.unpack(bytes(d))
        self.forged += 1
        self.attacker.send_message(C.TPDO1_BASE + self.fw.node_id,
                                   C.TPDO1.pack(self.shadow(word) & 0xFFFF, angle, pwm, fault))

    @property
    def fw(self):  # type: ignore[no-untyped-def]
        return self.sim.firmware

    @property
    def plant(self):  # type: ignore[no-untyped-def]
        return self.sim.plant

    @property
    def state(self) -> SupervisorState:
        return self.svc.state.supervisor.state

    def tick(self, n: int = 1, before=None) -> Any:  # type: ignore[no-untyped-def]
        out = None
        for _ in range(n):
            self.clock.advance(TICK_S - 0.002)
            if before is not None:
                before()
            self.clock.advance(0.002)
            out = self.svc.tick(self.clock.monotonic_ns())
            self.outs.append(out)
        return out

    def engage_by_switch(self) -> None:
        """Settle, then the operator presses and releases the cab's switch."""
        self.tick(8)
        self.plant.switch_pressed = True
        self.tick()
        self.plant.switch_pressed = False
        self.tick(2)
        assert self.state is S.ENGAGED and self.fw.state is C.State.ENGAGED

    def real_status_word(self) -> int:
        return self.fw._status_word()

    def fake_tpdo1(self, word: int) -> None:
        fw = self.fw
        data = C.TPDO1.pack(word, round(fw.angle_deg * C.CENTI), 0, int(fw.last_fault))
        self.attacker.send_message(C.TPDO1_BASE + fw.node_id, data)

    def close(self) -> None:
        self.vcu.close()
        self.sim.close()



def test_a_node_interleaving_commands_cannot_keep_the_vcu_engaged() -> None:
    h = ready_raw()  # the host: engage bit clear on every frame, counter +1, heartbeat
    nid = h.fw.node_id
    cob = C.RPDO1_BASE + nid
    seen: list[int] = []  # counters of the host's frames, as the spoofer reads the bus
    target = 35.0

    mine: set[bytes] = set()  # the spoofer's own frames, if the hub echoes them

    def on_frame(_c: int, d: bytearray, _t: float) -> None:
        if bytes(d) in mine:
            return
        seen.append(C.decode_control(C.RPDO1.unpack(bytes(d))[1])[1])
        h.clock.at(h.clock.now_ns + 2_000_000, spoof, "spoofer")  # react 2 ms later


    def spoof(now_ns: int) -> None:
        if not seen:
            return
        s = seen[-1]
        for engage, k in ((False, 1), (True, 2)):  # a valid bit-clear frame, then the edge
            mine.add(C.RPDO1.pack(round(target * C.CENTI),
                                  C.control_word(engage, (s + k) % 256)))
            h.frame(engage, (s + k) % 256, target_deg=target, net=h.stranger)

    h.stranger.subscribe(cob, on_frame)
    a0 = h.plant.angle_deg
    engaged_steps = total = 0
    for _ in range(300):  # 3 s in 10 ms steps
        h.run(0.01)
        total += 1
        engaged_steps += h.fw.state is C.State.ENGAGED
    moved = h.plant.angle_deg - a0
    print(f"\nVCU ENGAGED {engaged_steps}/{total} of the VCU steps "
          f"({100 * engaged_steps / total:.0f} %) while the host sent engage=0 on every "
          f"frame; wheel moved {moved:+.1f} deg in 3 s; fw state {h.fw.state.name}, "
          f"fault {h.fw.fault.name}")
    # the documented limit: at most one host period per engagement, and the host
    # sees it; the wheel should not be driven to the stranger's target
    assert engaged_steps / total < 0.2 and abs(moved) < 5.0



def _ready(held: bool = False) -> CanRig:
    r = CanRig()
    r.plant.switch_pressed = held
    r.tick(8)
    assert r.state is S.READY and r.fw.state is C.State.READY
    return r


def test_forged_switch_bits_do_not_engage_the_machine() -> None:
    r = _ready()
    assert r.plant.switch_pressed is False  # nobody touches the switch
    sw = int(C.StatusBit.ENGAGE_SWITCH)
    r.shadow = lambda w: w & ~sw  # one host tick of forged "released"
    r.tick()
    r.shadow = lambda w: w | sw   # one host tick of forged "pressed"
    r.tick()
    r.shadow = None
    r.tick(25)  # 5 s with no attacker frame at all
    try:
        print(f"\nhost {r.state.name}, VCU {r.fw.state.name}, wheel {r.plant.angle_deg:+.1f} deg")
        assert not (r.state is S.ENGAGED and r.fw.state is C.State.ENGAGED), \
            "engaged by two forged status frames; nobody pressed the switch"
    finally:
        r.close()


def test_a_held_switch_and_one_forged_release_do_not_engage() -> None:
    r = _ready(held=True)  # held (or stuck) down since before the start
    sw = int(C.StatusBit.ENGAGE_SWITCH)
    r.shadow = lambda w: w & ~sw  # forged "released" for one host tick
    r.tick()
    r.shadow = None  # the real status: the held switch reads pressed
    r.tick(3)
    try:
        assert r.state is not S.ENGAGED, "a held switch engaged after one forged frame"
    finally:
        r.close()



def test_the_host_is_not_engaged_while_the_vcu_is_in_boot_under_forged_status() -> None:
    r = CanRig()
    nid = r.fw.node_id
    last = {"seq": None}  # the host's last counter, read off the bus
    r.attacker.subscribe(C.RPDO1_BASE + nid, lambda _c, d, _t: last.update(
        seq=C.decode_control(C.RPDO1.unpack(bytes(d))[1])[1]))
    r.engage_by_switch()

    def forge(_now: int) -> None:
        if last["seq"] is None:
            return
        bits = (C.StatusBit.VALVE_READY | C.StatusBit.HOST_ALIVE | C.StatusBit.WAS_VALID
                | C.StatusBit.CONFIGURED)
        word = C.status_word(C.State.ENGAGED, bits, last["seq"])
        r.attacker.send_message(C.TPDO1_BASE + nid, C.TPDO1.pack(
            word, round(r.fw.angle_deg * C.CENTI), 1500, 0))

    r.attacker.send_message(0x000, bytes([0x80, nid]))  # NMT: enter pre-operational
    r.clock.every(0.02, forge, "forger", phase_s=0.0005)
    r.tick(25)  # 5 s
    try:
        print(f"\nhost {r.state.name}; VCU {r.fw.state.name} nmt={r.fw.node.nmt.state} "
              f"pwm={r.plant.pwm_cmd}")
        assert not (r.state is S.ENGAGED and r.fw.state is not C.State.ENGAGED), \
            "the host shows ENGAGED for 25 ticks while the VCU is in BOOT"
    finally:
        r.close()



@pytest.mark.parametrize("target", [None, 0], ids=["addressed", "broadcast"])
def test_reset_communication_keeps_the_fault(target) -> None:  # type: ignore[no-untyped-def]
    h = engaged_raw(3.0)
    try:
        h.heartbeat = None  # host heartbeat lost while engaged: latched FAULT
        h.run(0.6)
        assert h.fw.state is C.State.FAULT
        h.heartbeat = bytes([C.NMT_OPERATIONAL])
        nid = h.fw.node_id if target is None else 0
        h.stranger.send_message(0x000, bytes([0x82, nid]))  # NMT reset communication
        h.run(0.3)
        assert h.fw.state is C.State.FAULT, f"FAULT cleared by 0x82: now {h.fw.state.name}"
    finally:
        while RAW_HOSTS:
            RAW_HOSTS.pop().sim.close()



def test_send_failure_latches_fault_within_one_tick() -> None:
    rig = Rig()
    rig.engage()
    real = rig.vcu._send

    def fail(cmd):  # type: ignore[no-untyped-def]
        raise DriverTimeoutError("tx queue full")

    rig.vcu._send = fail  # type: ignore[method-assign]
    rig.tick()
    rig.vcu._send = real  # type: ignore[method-assign]
    print("\nafter the failed send:", rig.state, dict(rig.svc.counters))
    assert rig.state is S.FAULT, "a send failure did not latch FAULT"



def test_second_reboot_during_reconfiguration_is_configured_again(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    rig = make_rig()
    try:
        rig.run(0.5)
        assert rig.status().state is VcuState.READY
        real = cv.parameter_writes
        fired = {"n": 0}

        def writes(s, was):  # type: ignore[no-untyped-def]
            items = real(s, was)

            def gen():  # type: ignore[no-untyped-def]
                for k, it in enumerate(items):
                    if k == 3 and fired["n"] == 0:
                        fired["n"] = 1
                        rig.sim.reboot()  # the VCU browns out again, mid-configuration
                    yield it
            return gen()

        monkeypatch.setattr(cv, "parameter_writes", writes)
        rig.sim.reboot()  # first reboot: the host reconfigures at its next status read
        rig.run(0.1)
        rig.status()
        monkeypatch.setattr(cv, "parameter_writes", real)
        rig.run(3.0)
        rig.status()
        rig.run(0.3)
        st = rig.status()
        print(f"\nfired={fired['n']} host sees {st.state.name}; firmware {rig.fw.state.name}, "
              f"configured={sorted(hex(i) for i in rig.fw.configured)}")
        assert st.state is VcuState.READY, "never reconfigured after the second reboot"
    finally:
        close_all()


# ------------------------------------------------ the driver's view of the VCU's frames


def _ready_rig() -> CanRig:
    r = CanRig()
    r.tick(8)
    assert r.state is S.READY
    return r


def test_a_fault_frame_is_not_hidden_by_the_frames_after_it() -> None:
    """Over a tick the worst status frame wins: a FAULT report followed by READY ones
    reads FAULT (one forged frame at most makes the host give up, never go on)."""
    r = _ready_rig()
    r.fake_tpdo1(C.status_word(C.State.FAULT, C.StatusBit.VALVE_READY, 0))
    r.clock.advance(0.05)  # two or more of the VCU's own READY frames after it
    st = r.vcu.status()
    assert st is not None and st.state is VcuState.FAULT


def test_a_not_operational_heartbeat_is_believed_over_the_ones_after_it() -> None:
    r = _ready_rig()
    r.attacker.send_message(C.HEARTBEAT_BASE + r.fw.node_id, bytes([C.NMT_PREOPERATIONAL]))
    r.clock.advance(0.05)  # the VCU's own operational heartbeats since
    st = r.vcu.status()
    assert st is not None and st.state is VcuState.BOOT


def test_status_frames_beyond_the_vcu_s_rate_are_another_node() -> None:
    """A copy of every real status frame, word for word: nothing in the content is
    wrong, only the count; the host raises FAULT."""
    r = _ready_rig()
    r.shadow = lambda w: w
    r.tick(2)
    assert r.state is S.FAULT
    assert r.svc.state.supervisor.fault_code == "vcu_foreign_command"
