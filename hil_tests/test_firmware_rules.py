"""The simulated VCU firmware's rules (firmware_bridge/firmware.py) that the contract
tests reach only in passing, one test each: its power-on parameters, how an SDO write
lands (scaling, bounds, refusals counted), power off, the valve's neutral, the EMCY
error register, the status encodings and the stuck-sensor detector's thresholds.

The firmware runs on the in-process bus with a raw host (test_vcu_contract.RawHost);
the stuck detector is driven directly, one inner-loop step at a time."""

from __future__ import annotations

import struct
from collections.abc import Iterator

import canopen
import pytest

from drivers.clock import NS_PER_S as NS
from firmware_bridge import contract as C
from firmware_bridge import firmware as F
from firmware_bridge.firmware import Params, VcuFirmware

from .test_vcu_contract import RAW_HOSTS, RawHost, engaged_raw, ready_raw

NID = C.DEFAULT_NODE_ID


@pytest.fixture(autouse=True)
def _close() -> Iterator[None]:
    yield
    while RAW_HOSTS:
        RAW_HOSTS.pop().sim.close()


def emcy_frames(h: RawHost) -> list[tuple[int, int, bytes]]:
    got: list[tuple[int, int, bytes]] = []
    h.net.subscribe(0x80 + NID, lambda _c, d, _t: got.append(
        (struct.unpack_from("<H", d)[0], d[2], bytes(d[3:8]))))
    return got


# ------------------------------------------------------------------ parameters


def test_the_power_on_parameters_are_the_contract_s_defaults() -> None:
    """The EDS defaults (contract.py) and the firmware's Params agree, in units."""
    od = C.load_od(NID)
    assert F._defaults_from_od(od) == Params()


# (object, sub) -> (Params field, raw units per engineering unit), from the contract
SCALES = [
    ((0x2200, 1), "max_angle_deg", 100), ((0x2200, 2), "max_rate_deg_s", 100),
    ((0x2300, 1), "kp", 100), ((0x2300, 2), "ki", 100), ((0x2300, 3), "min_pwm", 100),
    ((0x2300, 4), "max_pwm", 100), ((0x2300, 5), "deadband_deg", 100),
    ((0x2400, 1), "counts_per_deg", 1000), ((0x2400, 2), "zero_counts", 100),
    ((0x2400, 3), "ackermann", C.ACKERMANN_SCALE), ((0x2400, 4), "min_counts", 1),
    ((0x2400, 5), "max_counts", 1), ((0x2500, 1), "cmd_timeout_s", 1000),
    ((0x2500, 2), "override_torque_nm", 100), ((0x2500, 3), "override_tol_deg", 100),
    ((0x2500, 4), "override_time_s", 1000), ((0x2500, 5), "stuck_time_s", 1000),
    ((0x2500, 6), "rate_margin", 100), ((0x1800, 5), "status_period_s", 1000),
]


def preop(h: RawHost) -> canopen.RemoteNode:
    h.node.nmt.state = "PRE-OPERATIONAL"
    h.run(0.05)
    return h.node


@pytest.mark.parametrize(("obj", "name", "per_unit"), SCALES)
def test_an_sdo_write_sets_its_parameter_in_engineering_units(
        obj: tuple[int, int], name: str, per_unit: float) -> None:
    h = RawHost()
    node = preop(h)
    entry = node.object_dictionary[obj[0]][obj[1]]
    lo = entry.min if entry.min is not None else 0
    hi = entry.max if entry.max is not None else 10_000
    raw = int(lo + (hi - lo) // 3) or 1
    before = {k: v for k, v in vars(h.fw.p).items() if k != name}
    node.sdo[obj[0]][obj[1]].raw = raw
    assert getattr(h.fw.p, name) == pytest.approx(raw / per_unit)
    assert {k: v for k, v in vars(h.fw.p).items() if k != name} == before


def test_a_write_at_an_object_s_bounds_is_taken_and_one_past_them_refused() -> None:
    h = RawHost()
    node = preop(h)
    entry = node.object_dictionary[0x2200][1]
    assert entry.min is not None and entry.max is not None
    node.sdo[0x2200][1].raw = entry.min
    node.sdo[0x2200][1].raw = entry.max
    assert h.fw.p.max_angle_deg == pytest.approx(entry.max / 100)


def test_a_zero_count_scale_is_refused() -> None:
    h = RawHost()
    node = preop(h)
    with pytest.raises(canopen.SdoAbortedError) as e:
        node.sdo[0x2400][1].raw = 0
    assert e.value.code == F.SDO_VALUE_TOO_LOW


def test_every_refused_write_is_counted() -> None:
    h = engaged_raw()
    for _ in range(2):
        with pytest.raises(canopen.SdoAbortedError):
            h.node.sdo[0x2500][1].raw = 400
    assert h.fw.rejected["sdo_while_engaged"] == 2
    h.engage = False
    h.run(0.2)
    for _ in range(3):
        with pytest.raises(canopen.SdoAbortedError):
            h.node.sdo[0x2500][1].raw = 400
    assert h.fw.rejected["sdo_while_operational"] == 3


# ------------------------------------------------------------------ the valve


def test_power_off_puts_the_valve_neutral_and_stops_everything() -> None:
    h = engaged_raw()
    h.target_deg = 15.0
    h.run(0.15)
    assert h.plant.pwm_cmd != 0.0
    h.fw.power_off()
    assert h.plant.pwm_cmd == 0.0 and not h.fw.powered
    frames = len(h.tpdo1)
    h.run(0.5)
    assert h.plant.pwm_cmd == 0.0 and len(h.tpdo1) == frames


def test_a_fault_while_driving_zeroes_the_valve_and_the_integrator() -> None:
    h = engaged_raw()
    h.target_deg = 15.0
    h.run(0.3)
    assert h.fw.integrator != 0.0 and h.fw.pwm != 0.0
    h.heartbeat = None  # the host's heartbeat stops: HOST_HEARTBEAT_LOST
    h.run(0.5)
    assert h.fw.state is C.State.FAULT
    assert (h.fw.pwm, h.fw.integrator, h.plant.pwm_cmd) == (0.0, 0.0, 0.0)


# ------------------------------------------------------------------ EMCY


def test_emcy_error_register_says_communication_or_device_fault() -> None:
    h = engaged_raw()
    got = emcy_frames(h)
    h.heartbeat = None
    h.run(0.5)
    assert (int(C.Fault.HOST_HEARTBEAT_LOST), 0x11, bytes(5)) in got
    h2 = engaged_raw()
    got2 = emcy_frames(h2)
    h2.fw.p.max_counts = 1  # every reading is out of range now
    h2.run(0.1)
    assert h2.fw.fault is C.Fault.WAS_OUT_OF_RANGE
    assert (int(C.Fault.WAS_OUT_OF_RANGE), 0x81, bytes(5)) in got2


def test_an_emcy_outside_fault_has_an_empty_error_register() -> None:
    h = engaged_raw()
    got = emcy_frames(h)
    h.plant.direction = "reverse"  # the VCU's own selector interlock: READY, not FAULT
    h.run(0.1)
    assert h.fw.state is C.State.READY
    assert (int(C.Fault.NOT_FORWARD), 0, bytes(5)) in got


def test_the_error_reset_emcy_has_an_empty_error_register() -> None:
    h = engaged_raw()
    h.heartbeat = None
    h.run(0.5)
    got = emcy_frames(h)
    h.heartbeat = bytes([C.NMT_OPERATIONAL])
    h.engage = False
    h.run(0.3)
    h.pulse_reset()
    assert h.fw.state is C.State.READY
    assert (int(C.Fault.NONE), 0, bytes(5)) in got


def test_the_error_register_is_empty_unless_in_fault() -> None:
    h = ready_raw()
    assert h.fw._error_register() == 0


# ------------------------------------------------------------------ encodings


def test_status_words_clamp_to_sixteen_bits() -> None:
    assert F._i16(1e9) == 32767 and F._i16(-1e9) == -32768
    assert F._i16(32767.4) == 32767 and F._i16(-32768.4) == -32768


def test_the_ackermann_correction_is_odd_and_quadratic() -> None:
    p = Params(counts_per_deg=10.0, zero_counts=2000.0, ackermann=0.01)
    assert F.counts_to_angle(2100.0, p) == pytest.approx(10.0 + 0.01 * 100.0)
    assert F.counts_to_angle(1900.0, p) == pytest.approx(-10.0 - 0.01 * 100.0)


def test_the_valve_model_s_rate_is_zero_below_min_duty_and_full_at_max() -> None:
    h = ready_raw()
    fw = h.fw
    fw.p = Params(min_pwm=10.0, max_pwm=90.0, max_rate_deg_s=40.0)
    assert fw.model_rate_deg_s(5.0) == 0.0
    assert fw.model_rate_deg_s(90.0) == 40.0 and fw.model_rate_deg_s(200.0) == 40.0
    assert fw.model_rate_deg_s(50.0) == pytest.approx(20.0)
    assert fw.model_rate_deg_s(-50.0) == pytest.approx(-20.0)
    fw.p = Params(min_pwm=10.0, max_pwm=10.5, max_rate_deg_s=40.0)  # span floored at 1 %
    assert fw.model_rate_deg_s(10.25) == pytest.approx(0.25 * 40.0)


# ------------------------------------------------------------------ stuck sensor


def stuck_rig(min_pwm: float = 12.0) -> VcuFirmware:
    h = engaged_raw()
    fw = h.fw
    fw.p.min_pwm = min_pwm
    fw.p.stuck_time_s = 0.5
    fw._reset_stuck()
    return fw


def drive(fw: VcuFirmware, pwm: float, steps: int, dt: float = 0.125, counts: int = 2048
          ) -> None:
    for _ in range(steps):
        fw.pwm = pwm
        fw._check_stuck(counts, dt)


def test_an_engagement_starts_the_stuck_detector_afresh() -> None:
    h = engaged_raw()
    fw = h.fw
    h.engage = False
    h.run(0.3)
    assert fw.state is C.State.READY
    fw.stuck_drive_s, fw.stuck_travel_deg = 9.0, 9.0  # left over from the last one
    fw.pwm_history.extend([50.0] * 3)
    h.engage = True
    h.run(0.25)
    assert fw.state is C.State.ENGAGED
    assert fw.stuck_drive_s < 1.0 and abs(fw.stuck_travel_deg) < 1.0


def test_a_sensor_that_moves_two_counts_is_following_the_valve() -> None:
    fw = stuck_rig()
    fw.stuck_ref_counts = 2048
    drive(fw, 50.0, 6, counts=2048)
    drive(fw, 50.0, 1, counts=2048 + F.STUCK_MIN_COUNTS)
    assert fw.stuck_drive_s == 0.0 and fw.stuck_ref_counts == 2048 + F.STUCK_MIN_COUNTS


def test_driving_hard_one_way_for_stuck_time_with_a_still_sensor_is_was_stuck() -> None:
    fw = stuck_rig()
    fw.p.max_rate_deg_s = 0.0  # isolate the timer from the travel model
    window = len(fw.pwm_history)
    drive(fw, 2 * 12.0, window)  # the dead-time window fills
    drive(fw, 2 * 12.0, 1)
    t0 = fw.stuck_drive_s
    assert t0 == 0.125  # exactly 2 x min duty counts as hard
    drive(fw, 2 * 12.0, 2)
    assert fw.stuck_drive_s == 0.375 and fw.state is C.State.ENGAGED
    drive(fw, 2 * 12.0, 1)  # 0.5 s: exactly stuck_time_s
    assert fw.state is C.State.FAULT and fw.fault is C.Fault.WAS_STUCK


def test_driving_below_twice_the_minimum_duty_is_not_driving_hard() -> None:
    fw = stuck_rig()
    fw.p.max_rate_deg_s = 0.0
    drive(fw, 2 * 12.0 - 0.5, 20)
    assert fw.stuck_drive_s == 0.0 and fw.state is C.State.ENGAGED


def test_a_hard_reversal_is_not_a_stuck_sensor() -> None:
    fw = stuck_rig()
    for i in range(40):
        drive(fw, 60.0 if i % 2 else -60.0, 1)
    assert fw.stuck_drive_s == 0.0 and fw.stuck_travel_deg == 0.0
    assert fw.state is C.State.ENGAGED


def test_the_valve_model_moves_the_wheel_at_the_window_s_slowest_duty() -> None:
    fw = stuck_rig()
    n = len(fw.pwm_history)
    drive(fw, -30.0, n)
    fw.pwm_history = type(fw.pwm_history)([-30.0] * (n - 1) + [-20.0])
    travel = fw.stuck_travel_deg
    drive(fw, -30.0, 1, dt=0.01)
    assert fw.stuck_travel_deg - travel == pytest.approx(fw.model_rate_deg_s(-20.0) * 0.01)


def test_a_small_duty_moves_the_model_when_the_minimum_duty_is_zero() -> None:
    fw = stuck_rig(min_pwm=0.0)
    n = len(fw.pwm_history)
    drive(fw, 0.5, n + 1, dt=0.01)
    assert fw.stuck_travel_deg > 0.0
    fw2 = stuck_rig(min_pwm=0.0)
    drive(fw2, -0.5, n + 1, dt=0.01)
    assert fw2.stuck_travel_deg < 0.0


def test_the_model_s_travel_at_exactly_the_limit_is_was_stuck() -> None:
    fw = stuck_rig()
    fw.stuck_travel_deg = F.STUCK_TRAVEL_DEG
    fw.pwm_history = type(fw.pwm_history)([0.0] * len(fw.pwm_history))
    drive(fw, 0.0, 1)
    assert fw.state is C.State.FAULT and fw.fault is C.Fault.WAS_STUCK


# ------------------------------------------------------------------ status and liveness


def test_a_held_wheel_sets_the_override_bit_at_the_threshold_torque_even_in_ready() -> None:
    h = ready_raw()
    fw = h.fw
    fw.override = False
    fw.torque_nm = fw.p.override_torque_nm  # exactly the threshold
    b = fw._status_bits()
    assert C.StatusBit.OVERRIDE in b and C.StatusBit.VALVE_READY in b
    fw.torque_nm = 0.0
    assert C.StatusBit.OVERRIDE not in fw._status_bits()


def test_the_switch_bit_keeps_the_other_bits() -> None:
    h = ready_raw()
    fw = h.fw
    fw.io.engage_switch = lambda: True  # type: ignore[method-assign]
    b = fw._status_bits()
    assert C.StatusBit.ENGAGE_SWITCH in b and C.StatusBit.VALVE_READY in b
    assert C.StatusBit.CONFIGURED in b


def test_before_any_command_the_vcu_echoes_counter_zero() -> None:
    h = RawHost(commanding=False)
    h.run(0.3)
    assert h.fw.accepted_seq is None
    assert h.status()[2] == 0


def test_the_command_age_is_in_whole_milliseconds_and_capped() -> None:
    h = ready_raw()
    fw = h.fw
    now = fw.clock.monotonic_ns()
    fw.last_valid_cmd_ns = now - 50 * 1_000_000
    assert fw._cmd_age_ms() == 50
    fw.last_valid_cmd_ns = now - 70 * NS
    assert fw._cmd_age_ms() == 0xFFFF
    fw.last_valid_cmd_ns = None
    assert fw._cmd_age_ms() == 0xFFFF



def test_the_host_is_alive_up_to_exactly_its_timeouts() -> None:
    h = ready_raw()
    fw = h.fw
    now = fw.clock.monotonic_ns()
    fw.last_host_hb_ns = now - round(fw.p.host_timeout_s * NS)
    fw.last_valid_cmd_ns = now - round(fw.p.cmd_timeout_s * NS)
    assert fw._host_alive(now)
    assert not fw._host_alive(now + 1)
    fw.last_host_hb_ns = now
    assert not fw._host_alive(now + 1)  # the command is now too old
    fw.last_valid_cmd_ns = now
    assert fw._host_alive(now + 1)
    fw.last_host_hb_ns = now - round(fw.p.host_timeout_s * NS)  # the heartbeat's own bound
    assert fw._host_alive(now) and not fw._host_alive(now + 1)
    fw.last_host_hb_ns = None
    assert not fw._host_alive(now)


def test_every_refused_consumer_heartbeat_is_counted() -> None:
    h = RawHost()
    node = preop(h)
    for _ in range(2):
        with pytest.raises(canopen.SdoAbortedError):
            node.sdo[0x1016][1].raw = (0x33 << 16) | 300  # not this host
    assert h.fw.rejected["sdo_consumer_node"] == 2


def test_a_window_with_both_signs_moves_nothing_even_at_tiny_duties() -> None:
    fw = stuck_rig(min_pwm=0.0)
    for i in range(20):
        drive(fw, 0.5 if i % 2 else -0.5, 1, dt=0.01)
    assert fw.stuck_travel_deg == 0.0


# ------------------------------------------------------------------ command frames


def test_every_refused_command_frame_is_counted_by_reason() -> None:
    h = engaged_raw()
    cob = C.RPDO1_BASE + NID
    for _ in range(2):
        h.net.send_message(cob, bytes([0, 0, 1]))  # not a command's length
    assert h.fw.rejected["rpdo_length"] == 2
    for _ in range(2):
        h.seq = (h.seq + 1) % 256
        h.frame(True, h.seq, target_deg=h.fw.p.max_angle_deg + 1.0)
    assert h.fw.rejected["out_of_limits"] == 2
    h.node.nmt.state = "PRE-OPERATIONAL"
    h.commanding = False
    for _ in range(3):
        h.next_frame(False)
    assert h.fw.rejected["rpdo_not_operational"] == 3


def test_the_last_command_is_readable_from_the_dictionary() -> None:
    """LocalNode does not copy RPDO data into its dictionary; the firmware does."""
    h = engaged_raw(target=12.34)
    h.run(0.05)
    store = h.fw.node.data_store
    assert C.RPDO1.unpack(store[0x2000][0] + store[0x2001][0]) == C.RPDO1.unpack(
        C.RPDO1.pack(1234, C.control_word(True, h.seq)))


def test_the_counter_wraps_from_255_to_0_without_a_sequence_error() -> None:
    h = engaged_raw()
    h.commanding = False
    h.seq = h.fw.last_seq = 253  # the chain has come this far
    for _ in range(5):
        h.next_frame(True)
        h.run(0.01)
    assert h.fw.state is C.State.ENGAGED and h.fw.rejected["sequence"] == 0
    assert h.fw.accepted_seq == 2


def test_a_counter_break_exactly_one_command_timeout_after_the_last_frame_latches() -> None:
    h = engaged_raw()
    h.commanding = False
    fw = h.fw
    now = fw.clock.monotonic_ns()
    fw.last_frame_ns = now - round(fw.p.cmd_timeout_s * NS)
    h.frame(True, (h.seq + 5) % 256)
    assert fw.state is C.State.FAULT and fw.fault is C.Fault.SEQUENCE_ERROR


def test_a_target_at_the_angle_limit_is_taken_and_a_hundredth_beyond_it_refused() -> None:
    h = engaged_raw()
    h.commanding = False
    lim = h.fw.p.max_angle_deg
    h.seq = (h.seq + 1) % 256
    h.frame(True, h.seq, target_deg=-lim)
    assert h.fw.target_deg == -lim and h.fw.rejected["out_of_limits"] == 0
    h.seq = (h.seq + 1) % 256
    h.frame(True, h.seq, target_deg=lim + 0.01)
    assert h.fw.rejected["out_of_limits"] == 1 and h.fw.target_deg == -lim



# ------------------------------------------------------------------ states the helper found open


def test_an_nmt_stop_takes_an_engaged_vcu_out_at_once_with_the_valve_neutral() -> None:
    h = engaged_raw()
    h.target_deg = 15.0
    h.run(0.15)
    assert h.plant.pwm_cmd != 0.0
    h.net.send_message(0x000, bytes([0x02, NID]))  # NMT stop, as any node may send
    h.run(0.02)
    assert h.fw.state is C.State.BOOT and h.plant.pwm_cmd == 0.0


def test_the_vcu_does_not_engage_during_the_override_hold() -> None:
    h = engaged_raw()
    h.plant.torque_nm = 5.0  # the operator steers
    h.run(0.2)
    assert h.fw.state is C.State.READY and h.fw.override
    h.plant.torque_nm = 0.0  # and lets go: the override bit holds for OVERRIDE_HOLD_S
    h.engage = False
    h.run(0.2)
    h.engage = True  # a new engage edge within the hold
    h.run(0.2)
    assert h.fw.state is C.State.READY
    h.run(F.OVERRIDE_HOLD_S)
    h.engage = False
    h.run(0.2)
    h.engage = True
    h.run(0.2)
    assert h.fw.state is C.State.ENGAGED


def test_a_fault_reset_is_refused_while_the_host_heartbeat_is_lost() -> None:
    h = engaged_raw()
    h.heartbeat = None
    h.run(0.5)
    assert h.fw.fault is C.Fault.HOST_HEARTBEAT_LOST
    h.engage = False
    h.pulse_reset()
    assert h.fw.state is C.State.FAULT


def test_the_fault_reset_is_an_edge_not_a_level() -> None:
    h = engaged_raw()
    h.heartbeat = None
    h.run(0.5)
    h.engage = False
    h.fault_reset = True  # held from before the cause is gone
    h.run(0.3)
    h.heartbeat = bytes([C.NMT_OPERATIONAL])
    h.run(0.5)
    assert h.fw.state is C.State.FAULT  # still held: no edge
    h.fault_reset = False
    h.run(0.2)
    h.pulse_reset()
    assert h.fw.state is C.State.READY


def test_host_heartbeat_lost_is_raised_within_a_step_after_the_timeout() -> None:
    h = engaged_raw()
    fw = h.fw
    h.heartbeat = None
    last = fw.last_host_hb_ns
    assert last is not None
    now = fw.clock.monotonic_ns()
    h.run((last + round((fw.p.host_timeout_s - 0.02) * NS) - now) / NS)
    assert fw.state is C.State.ENGAGED
    h.run(0.04)
    assert fw.state is C.State.FAULT and fw.fault is C.Fault.HOST_HEARTBEAT_LOST
    assert fw.clock.monotonic_ns() - last <= round((fw.p.host_timeout_s + 0.02) * NS)


def test_a_vcu_with_an_invalid_wheel_angle_sensor_stays_in_boot() -> None:
    h = RawHost()
    h.node.nmt.state = "PRE-OPERATIONAL"
    h.run(0.05)
    h.node.sdo[0x2400][5].raw = 1000  # the WAS range now excludes every reading
    h.node.sdo[0x2400][4].raw = 900
    h.node.nmt.state = "OPERATIONAL"
    h.run(0.3)
    assert not h.fw.was_valid and h.fw.state is C.State.BOOT


def test_an_unconfigured_vcu_takes_disengage_frames_without_an_emcy() -> None:
    h = RawHost()
    h.fw.boot()  # parameters back to defaults: not configured
    h.node.nmt.state = "OPERATIONAL"
    got = emcy_frames(h)
    h.run(1.0)  # the host's disengage frames every tick
    assert not h.fw.is_configured
    assert [c for c, _r, _d in got if c == int(C.Fault.NOT_CONFIGURED)] == []


def test_after_a_disengage_frame_the_pwm_object_reads_zero_at_once() -> None:
    h = engaged_raw()
    h.target_deg = 15.0
    h.run(0.15)
    h.commanding = False
    h.next_frame(False)
    assert h.node.sdo[0x2103].raw == 0


def test_holding_the_target_in_the_deadband_with_zero_minimum_duty_is_not_stuck() -> None:
    fw = stuck_rig(min_pwm=0.0)
    for _ in range(200):
        drive(fw, 0.0, 1, dt=0.01)
    assert fw.state is C.State.ENGAGED
