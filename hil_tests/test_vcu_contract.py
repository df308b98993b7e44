"""The host VCU driver against the simulated VCU firmware on the in-process bus:
bring-up, engage, steer, every fault of the contract with its EMCY and state,
recovery only by a new engage request (times on the simulated clock)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from drivers.canopen_vcu import CanopenVcu
from drivers.errors import CommandRejected, DriverProtocolError
from drivers.registry import DriverContext
from drivers.samples import SteeringCommand, VcuState
from firmware_bridge import contract as C

from .vcu_rig import Rig, close_all, make_rig


@pytest.fixture(autouse=True)
def _close_rigs():  # type: ignore[no-untyped-def]
    yield
    close_all()


def engaged(rig: Rig, target: float = 0.0) -> Rig:
    rig.run(0.5)
    rig.target_deg = target
    rig.engage = True
    rig.run(0.5)
    assert rig.status().state is VcuState.ENGAGED
    return rig


def emcy_codes(rig: Rig) -> list[int]:
    return [e.code for e in rig.vcu.emcy]


def test_bring_up_pushes_and_reads_back_the_machine_parameters() -> None:
    rig = make_rig()
    m = rig.machine
    fw = rig.fw
    assert fw.is_configured and fw.node.nmt.state == "OPERATIONAL"
    assert fw.p.max_angle_deg == m.vcu.limits.max_angle_deg
    assert fw.p.kp == pytest.approx(m.vcu.gains.kp_pct_per_deg)
    assert fw.p.counts_per_deg == pytest.approx(m.wheel_angle.calibration.counts_per_deg)
    assert fw.p.host_timeout_s == pytest.approx(m.vcu.host_timeout_ms / 1000)
    rig.run(0.3)
    st = rig.status()
    assert st.state is VcuState.READY and st.heartbeat_age_s < 0.05


def test_identity_mismatch_is_refused() -> None:
    rig = make_rig()
    fw_od = rig.fw.node.object_dictionary
    fw_od[0x1018][2].default = 0x1234  # another product
    rig.fw.node.data_store.pop(0x1018, None)
    ctx = DriverContext(network_factory=rig.sim.network_factory)
    other = CanopenVcu(rig.machine.vcu, rig.clock, ctx)
    with pytest.raises(DriverProtocolError, match="not a rowpilot VCU"):
        other.open()


def test_parameter_out_of_range_is_refused_by_the_vcu() -> None:
    rig = make_rig()
    m = rig.machine
    bad = replace(m.vcu, gains=replace(m.vcu.gains, max_pwm_pct=100.0, min_pwm_pct=0.0))
    ok = CanopenVcu(bad, rig.clock, DriverContext(network_factory=rig.sim.network_factory))
    ok.open()  # 100 % is within the contract
    node = ok.node
    assert node is not None
    import canopen

    with pytest.raises(canopen.SdoAbortedError):
        node.sdo[0x2200][1].raw = 9000  # 90 deg: above the object's high limit


def test_engage_and_steer_to_a_target() -> None:
    rig = engaged(make_rig(), 0.0)
    rig.target_deg = 12.0
    t = rig.run_until(lambda: abs(rig.status().actual_angle_deg - 12.0) < 0.5, 2.0)
    # 12 deg at the 30 deg/s rate limit takes 0.4 s, plus the valve's dead time
    assert 0.35 < t < 1.0
    rig.run(1.0)
    st = rig.status()
    assert abs(st.actual_angle_deg - 12.0) < 0.4 and abs(rig.plant.angle_deg - 12.0) < 0.6
    rig.target_deg = -8.0
    rig.run(1.5)
    assert abs(rig.status().actual_angle_deg + 8.0) < 0.4


def test_valve_is_neutral_unless_engaged() -> None:
    rig = make_rig()
    rig.target_deg = 10.0
    rig.run(1.0)
    assert rig.plant.pwm_cmd == 0.0 and abs(rig.plant.angle_deg) < 0.1


def test_disengage_request_returns_to_ready_with_the_valve_neutral() -> None:
    rig = engaged(make_rig(), 5.0)
    rig.engage = False
    rig.run(0.3)
    assert rig.status().state is VcuState.READY and rig.plant.pwm_cmd == 0.0


def _fault_reaction(rig: Rig, cause, want: C.Fault) -> float:  # type: ignore[no-untyped-def]
    cause(rig)
    t = rig.run_until(lambda: rig.fw.state is C.State.FAULT, 1.0, 0.005)
    assert rig.fw.fault is want
    assert rig.plant.pwm_cmd == 0.0
    rig.run(0.05)
    assert int(want) in emcy_codes(rig)
    assert rig.status().state is VcuState.FAULT
    assert rig.status().fault_code == int(want)
    return t


def test_host_heartbeat_lost() -> None:
    rig = engaged(make_rig(), 3.0)

    def cause(r: Rig) -> None:
        r.vcu.send_heartbeat = lambda: None  # type: ignore[method-assign]

    t = _fault_reaction(rig, cause, C.Fault.HOST_HEARTBEAT_LOST)
    assert t <= rig.machine.vcu.host_timeout_ms / 1000 + 0.01


def test_host_silent_neutralises_within_the_timeout_of_the_last_frame() -> None:
    rig = engaged(make_rig(), 3.0)
    rig.host_alive = False
    last = max(rig.fw.last_valid_cmd_ns or 0, rig.fw.last_host_hb_ns or 0)
    rig.run_until(lambda: rig.fw.state is C.State.FAULT, 1.0, 0.001)
    after_last_s = (rig.clock.now_ns - last) / 1e9
    assert after_last_s <= rig.machine.vcu.host_timeout_ms / 1000 + 0.011
    assert rig.plant.pwm_cmd == 0.0


def test_frozen_sequence_counter_counts_as_no_command() -> None:
    rig = engaged(make_rig(), 3.0)

    def cause(r: Rig) -> None:
        r.freeze_counter = True

    _fault_reaction(rig, cause, C.Fault.COMMAND_TIMEOUT)


def test_was_open_circuit() -> None:
    rig = engaged(make_rig(), 3.0)

    def cause(r: Rig) -> None:
        r.plant.was_open = True

    t = _fault_reaction(rig, cause, C.Fault.WAS_OUT_OF_RANGE)
    assert t <= 0.05


def test_was_stuck_while_steering() -> None:
    rig = engaged(make_rig(), 0.0)
    rig.target_deg = 15.0  # the valve drives hard

    def cause(r: Rig) -> None:
        r.plant.freeze_sensor()

    t = _fault_reaction(rig, cause, C.Fault.WAS_STUCK)
    assert t <= rig.fw.p.stuck_time_s + 0.05  # hard driving without the sensor moving


def test_starting_to_steer_is_not_a_stuck_sensor() -> None:
    for seed in range(5):
        rig = engaged(make_rig(seed), 0.0)
        rig.target_deg = 2.0 + seed
        rig.run(1.0)
        assert rig.fw.state is C.State.ENGAGED


def test_hard_reversals_are_not_a_stuck_sensor() -> None:
    """The wheel stands still for a moment as the valve reverses from full flow;
    the valve model's delayed flow must not count that as travel unseen."""
    for seed in range(3):
        rig = engaged(make_rig(seed), 0.0)
        for k in range(12):
            rig.target_deg = 15.0 if k % 2 == 0 else -15.0
            rig.run(0.3 + 0.05 * seed)
            assert rig.fw.state is C.State.ENGAGED, (seed, k, rig.fw.fault)


def test_was_implausible_rate() -> None:
    rig = engaged(make_rig(), 3.0)

    def cause(r: Rig) -> None:
        r.plant.was_frozen_counts = r.plant.was_counts() + 300  # a 15 deg jump

    t = _fault_reaction(rig, cause, C.Fault.WAS_IMPLAUSIBLE_RATE)
    assert t <= 0.05


def test_operator_torque_disengages_without_latching() -> None:
    rig = engaged(make_rig(), 3.0)
    rig.plant.torque_nm = 5.0
    t = rig.run_until(lambda: rig.fw.state is C.State.READY, 0.5, 0.005)
    assert t <= 0.05
    rig.run(0.05)
    st = rig.status()
    assert st.override and st.state is VcuState.READY
    assert int(C.Fault.OPERATOR_OVERRIDE) in emcy_codes(rig)
    assert rig.plant.pwm_cmd == 0.0


def test_operator_turning_the_wheel_against_the_valve() -> None:
    rig = engaged(make_rig(), 2.0)
    rig.run(0.5)
    rig.plant.operator_rate_deg_s = -60.0  # turns hard right while the VCU holds 2 deg
    t = rig.run_until(lambda: rig.fw.state is C.State.READY, 0.5, 0.005)
    assert t <= 0.15
    assert rig.fw.last_fault is C.Fault.OPERATOR_OVERRIDE


def test_command_beyond_the_limits_is_not_applied() -> None:
    rig = engaged(make_rig(), 3.0)
    with pytest.raises(CommandRejected):
        rig.vcu.send(SteeringCommand(True, 50.0, 7))  # the host refuses to send it
    node = rig.vcu.node
    assert node is not None
    rpdo = node.rpdo[1]
    rpdo["Target wheel angle"].raw = 5000  # sent anyway, by a stranger on the bus
    rpdo["Control word"].raw = C.control_word(True, (rig.seq + 100) % 256)
    rpdo.transmit()
    rig.run(0.02)
    assert int(C.Fault.COMMAND_OUT_OF_LIMITS) in rig.fw.emcy_sent
    assert rig.fw.target_deg == pytest.approx(3.0)


def test_engage_before_configuration_is_refused() -> None:
    rig = make_rig()
    rig.fw.configured.clear()
    rig.run(0.3)
    rig.engage = True
    rig.run(0.5)
    assert rig.fw.state is not C.State.ENGAGED
    assert int(C.Fault.NOT_CONFIGURED) in rig.fw.emcy_sent


def test_recovery_only_by_a_new_engage_request() -> None:
    rig = engaged(make_rig(), 3.0)
    rig.plant.was_open = True
    rig.run(0.1)
    assert rig.fw.state is C.State.FAULT
    rig.plant.was_open = False  # the cause is gone
    rig.run(1.0)
    assert rig.fw.state is C.State.FAULT  # engage is still held: no new request
    rig.engage = False
    rig.run(0.4)
    assert rig.fw.state is C.State.FAULT
    rig.engage = True  # a new request: rising edge
    rig.run(0.4)
    assert rig.fw.state is C.State.ENGAGED
    assert int(C.Fault.NONE) in rig.fw.emcy_sent  # error reset


def test_vcu_reboot_is_seen_and_reconfigured() -> None:
    rig = engaged(make_rig(), 3.0)
    rig.sim.reboot()
    rig.run(0.01)
    assert rig.vcu.bootups == 1
    st = rig.status()  # reconfigures inline
    assert st.state in (VcuState.BOOT, VcuState.READY)
    rig.engage = False
    rig.run(0.5)
    assert rig.fw.is_configured and rig.status().state is VcuState.READY


def test_vcu_crash_is_seen_as_offline() -> None:
    rig = engaged(make_rig(), 3.0)
    rig.sim.crash()
    t = rig.run_until(lambda: rig.status().state is VcuState.OFFLINE, 1.0, 0.005)
    assert t <= rig.machine.vcu.heartbeat_timeout_s + 0.01


def test_stranger_frames_are_ignored() -> None:
    rig = engaged(make_rig(), 3.0)
    net = rig.sim.hub.network()  # a stranger on the bus
    for cob, data in ((0x181, b"\x01"), (0x7FF, b""), (C.EMCY_BASE + rig.fw.node_id, b"\x01"),
                      (C.TPDO1_BASE + 0x21, bytes(8))):
        net.send_message(cob, data)
    rig.run(0.3)
    assert rig.status().state is VcuState.ENGAGED
    assert rig.vcu.counters["rejected:emcy_short"] == 1


def test_generated_files_are_current() -> None:
    assert C.EDS_PATH.read_text() == C.eds_text()
    assert Path(C.DOC_PATH).read_text() == C.doc_text()
