"""The second review of the safety hardening: forged VCU status and inputs, the
direction sources disagreeing, a VCU left pre-operational, an exception that cannot
be printed. Each test is the regression test of the mechanism that closes its
class (docs/safety.md): between two reads the worst status frame wins; the switch
must hold over several of the VCU's own frames; the VCU steers only while its own
selector reads forward; the selector and the antennas must agree; the course-flip
reference survives a stop; a pre-operational VCU is configured and started again;
``Service.fail`` never raises.
"""

from __future__ import annotations

import dataclasses

import pytest

from drivers.mock import MockGnss
from drivers.samples import Direction, VcuState
from firmware_bridge import contract as C

from . import test_safety_attacks as A
from .test_safety_attacks import CanRig, _close_rigs  # noqa: F401
from .test_safety_shell import Rig, S


def test_forged_status_cannot_keep_the_host_engaged_while_the_vcu_is_in_fault() -> None:
    r = CanRig()
    nid = r.fw.node_id
    try:
        r.engage_by_switch()

        def forge(word: int) -> int:  # the real frame's echo, but ENGAGED and host alive
            _state, bits, echo = C.decode_status(word)
            bits = C.StatusBit(bits) | C.StatusBit.HOST_ALIVE | C.StatusBit.WAS_VALID
            return C.status_word(C.State.ENGAGED, bits, echo)

        real_sent = {"n": 0}

        def on_real(_c: int, d: bytearray, _t: float) -> None:
            real_sent["n"] += 1
            word, angle, _pwm, _fault = C.TPDO1.unpack(bytes(d))
            r.attacker.send_message(C.TPDO1_BASE + nid,
                                    C.TPDO1.pack(forge(word), angle, 1500, 0))

        r.attacker.subscribe(C.TPDO1_BASE + nid, on_real)
        # one forged host heartbeat saying "pre-operational": the VCU drops its host
        r.attacker.send_message(C.HEARTBEAT_BASE + C.HOST_NODE_ID,
                                bytes([C.NMT_PREOPERATIONAL]))
        r.tick(25)  # 5 s
        n_real = real_sent["n"]
        print(f"\nhost {r.state.name}; VCU {r.fw.state.name} fault {r.fw.fault.name}; "
              f"valve pwm {r.plant.pwm_cmd}; {n_real} real status frames contradicted "
              f"the forged ones")
        assert r.fw.state is C.State.FAULT  # the VCU is not steering, and says so
        assert r.state is not S.ENGAGED, (
            "the host shows ENGAGED for 5 s while the VCU is in FAULT and sends FAULT "
            "status frames every 20 ms")
    finally:
        r.close()



def test_no_engage_when_the_antennas_say_reverse_and_the_selector_forward() -> None:
    rig = Rig()
    gnss = rig.svc.devices.gnss
    assert isinstance(gnss, MockGnss)
    # reversing at 2 m/s: course 270 deg, the antennas' heading 90 deg (nose east)
    gnss._fixes = [dataclasses.replace(f, speed_mps=2.0, course_deg=270.0, heading_deg=90.0)
                   for f in gnss._fixes]
    rig.vcu.direction = Direction.FORWARD  # the selector input (stuck, or forged)
    rig.tick(3)
    rig.press()
    rig.tick()
    print("\nhost", rig.state.name, "blockers", rig.svc.state.supervisor.last_blockers,
          "gnss_direction", rig.svc.state.gnss_direction)
    assert rig.svc.state.gnss_direction is Direction.REVERSE  # the receiver knows
    assert rig.state is not S.ENGAGED, "engaged while the dual antenna says reversing"



def test_a_reversal_through_standstill_with_a_stuck_selector_blocks() -> None:
    rig = Rig()
    gnss = rig.svc.devices.gnss
    assert isinstance(gnss, MockGnss)
    base = gnss._fixes

    def drive(speed: float, course: float | None) -> None:
        gnss._fixes = [dataclasses.replace(f, speed_mps=speed, course_deg=course,
                                           heading_deg=None) for f in base]

    rig.vcu.direction = Direction.FORWARD
    drive(2.0, 90.0)
    rig.tick(5)  # forward along 090: the course reference
    drive(0.0, None)
    rig.tick(2)  # the shuttle: standstill
    drive(2.0, 270.0)  # rolling back the way it came; the selector still says FORWARD
    rig.tick(3)
    rig.press()
    rig.tick()
    st = rig.svc.state
    print("\nhost", rig.state.name, "flipped", st.motion_flipped, "ref", st.course_ref_deg)
    assert rig.state is not S.ENGAGED, \
        "engaged while moving opposite to the course before the stop, selector unchanged"



def _press(r: CanRig) -> None:
    r.plant.switch_pressed = False
    r.tick(2)
    r.plant.switch_pressed = True
    r.tick()
    r.plant.switch_pressed = False
    r.tick(2)


def test_a_vcu_sent_to_pre_operational_is_started_again() -> None:
    r = CanRig()
    try:
        r.tick(8)
        assert r.state is S.READY
        r.attacker.send_message(0x000, bytes([0x80, 0]))  # broadcast: enter pre-operational
        r.tick(10)  # 2 s; the sender is gone
        for _ in range(3):  # the operator acknowledges, and tries again
            _press(r)
            r.tick(10)
        st = r.vcu.status()
        print(f"\nhost {r.state.name} blockers {r.svc.state.supervisor.last_blockers}; "
              f"VCU {r.fw.state.name} nmt={r.fw.node.nmt.state}; driver sees "
              f"{st.state.name if st else None}")
        assert r.fw.node.nmt.state == "OPERATIONAL" and r.state in (S.READY, S.ENGAGED), \
            "the VCU stays pre-operational for ever after one NMT frame"
    finally:
        r.close()


def test_a_vcu_whose_boot_up_was_missed_is_configured_again() -> None:
    r = CanRig()
    try:
        r.tick(8)
        assert r.state is S.READY
        real = r.vcu._on_heartbeat

        def drop_bootup(can_id, data, ts):  # type: ignore[no-untyped-def]
            if data and data[0] == C.NMT_BOOTUP:
                return  # lost (bus error, the host's controller error-passive, a full queue)
            real(can_id, data, ts)

        r.vcu.network.unsubscribe(C.HEARTBEAT_BASE + r.fw.node_id, real)
        r.vcu.network.subscribe(C.HEARTBEAT_BASE + r.fw.node_id, drop_bootup)
        r.sim.reboot()  # a brown-out
        r.tick(10)
        _press(r)
        r.tick(10)
        st = r.vcu.status()
        print(f"\nhost {r.state.name}; VCU {r.fw.state.name} nmt={r.fw.node.nmt.state}; "
              f"driver sees {st.state.name if st else None}")
        assert st is not None and st.state in (VcuState.READY, VcuState.ENGAGED), \
            "a VCU whose boot-up frame was missed is never configured again"
    finally:
        r.close()



@pytest.fixture
def slow_status(monkeypatch: pytest.MonkeyPatch) -> None:
    real = A.machine

    def machine(path: str):  # type: ignore[no-untyped-def]
        m = real(path)
        return dataclasses.replace(m, vcu=dataclasses.replace(
            m.vcu, status_period_ms=100, max_age_s=0.5))

    monkeypatch.setattr(A, "machine", machine)


def test_no_forged_press_with_a_100ms_status_period(slow_status: None) -> None:
    r = CanRig()
    try:
        assert r.fw.p.status_period_s == pytest.approx(0.1)
        r.tick(8)
        assert r.state is S.READY and r.fw.state is C.State.READY
        assert r.plant.switch_pressed is False  # nobody touches the switch, ever
        sw = int(C.StatusBit.ENGAGE_SWITCH)
        r.tick(3)  # the real frames: released (armed)
        r.clock.advance(0.07)  # the host's tick phase against the VCU's frames: any
        r.shadow = lambda w: w | sw  # every real frame shadowed by a forged "pressed"
        engaged_at = None
        for k in range(10):
            r.tick()
            if r.state is S.ENGAGED and engaged_at is None:
                engaged_at = k
        r.shadow = None
        r.tick(2)
        print(f"\nforged frames {r.forged}; host {r.state.name} (engaged at tick "
              f"{engaged_at}); VCU {r.fw.state.name}")
        assert engaged_at is None, "a forged press engaged the machine"
    finally:
        r.close()



class Unprintable(Exception):
    def __str__(self) -> str:
        raise RuntimeError("cannot format")


def test_an_unprintable_hook_exception_latches_fault_and_the_loop_goes_on() -> None:
    rig = Rig()
    rig.engage()
    fired = {"n": 0}

    def hook(_svc, _inp, _out):  # type: ignore[no-untyped-def]
        if fired["n"] == 0:
            fired["n"] = 1
            raise Unprintable()

    rig.svc.hooks.append(hook)
    try:
        rig.tick()
    except Exception as exc:
        raise AssertionError(f"Service.tick raised {type(exc).__name__}: the loop breaks") \
            from exc
    assert rig.state is S.FAULT



def test_a_forged_forward_selector_does_not_engage_in_reverse() -> None:
    r = CanRig()
    nid = r.fw.node_id
    try:
        r.plant.direction = "reverse"

        def on_real(_c: int, d: bytearray, _t: float) -> None:
            counts, torque, age, _inputs = C.TPDO2.unpack(bytes(d))
            r.attacker.send_message(C.TPDO2_BASE + nid, C.TPDO2.pack(
                counts, torque, age, int(C.Input.FORWARD)))

        r.attacker.subscribe(C.TPDO2_BASE + nid, on_real)
        r.tick(8)
        r.plant.switch_pressed = True
        r.tick()
        r.plant.switch_pressed = False
        r.tick(2)
        print(f"\nhost {r.state.name}; VCU {r.fw.state.name}; lever {r.plant.direction}")
        assert not (r.state is S.ENGAGED or r.fw.state is C.State.ENGAGED), \
            "engaged with the shuttle lever in reverse"
    finally:
        r.close()
