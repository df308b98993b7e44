"""The ISOBUS guidance backend (``vcu.driver: isobus``) against the simulated
steering controller, in process on a synchronous hub, on the simulated clock:
framing and scaling, the sign against a machine that turns, address claim
against a second claimant, every exit reason to its event and reaction, a
silent controller within its deadline, and bad frames rejected."""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers.isobus_vcu import IsobusVcu
from drivers.registry import DriverContext
from drivers.samples import Direction, SteeringCommand, VcuState
from drivers.settings import IsobusVcuSettings
from drivers.sim.clock import SimClock
from drivers.sim.field import Field, FieldSpec, PathSpec
from drivers.sim.tecu import SimulatedTecu, tecu_params
from drivers.sim.vehicle import Vehicle, VehicleGeometry
from firmware_bridge import isobus as J
from firmware_bridge.transport import SyncPort
from pipeline.config.machine import MachineConfig, load_machine
from pipeline.safety import Conditions, Severity, SupervisorMemory, SupervisorState, supervise

from .conftest import ROOT
from .test_safety_rules import good

MACHINE = ROOT / "config" / "machines" / "steer-ready-isobus.yaml"
NS = 1_000_000_000


@pytest.fixture(scope="module")
def machine() -> MachineConfig:
    return load_machine(MACHINE)


class Rig:
    """Host driver + simulated controller on one hub, a listener for every frame."""

    def __init__(self, m: MachineConfig) -> None:
        assert isinstance(m.vcu, IsobusVcuSettings)
        self.m = m
        self.clock = SimClock()
        self.sim = SimulatedTecu(self.clock, m.vcu, tecu_params(m.vehicle))
        self.tecu = self.sim.tecu
        self.tecu.speed_mps = 2.0
        self.frames: list[tuple[int, J.FrameId, bytes]] = []
        self.listener: SyncPort = self.sim.hub.port(self._heard)
        self.host = IsobusVcu(m.vcu, self.clock, DriverContext(
            extras={"vehicle": m.vehicle, "isobus_port": self.sim.port_factory}))
        self.seq = 0

    def _heard(self, can_id: int, data: bytes, extended: bool) -> None:
        self.frames.append((self.clock.now_ns, J.parse_id(can_id), data))

    def run(self, seconds: float, engage: bool | None = None, angle: float = 0.0) -> None:
        """Advance, the host sending a command every 100 ms (when ``engage`` given)."""
        end = self.clock.now_ns + int(seconds * NS)
        while self.clock.now_ns < end:
            if engage is not None:
                self.seq = (self.seq + 1) % 256
                self.host.send(SteeringCommand(engage, angle, self.seq))
            self.clock.advance_to(min(end, self.clock.now_ns + NS // 10))

    def sent_by(self, source: int, pgn: int, since_ns: int = 0) -> list[tuple[int, bytes]]:
        return [(t, d) for t, f, d in self.frames
                if f.source == source and f.pgn == pgn and t >= since_ns]

    def close(self) -> None:
        self.host.close()
        self.sim.close()


@pytest.fixture
def rig(machine: MachineConfig) -> Iterator[Rig]:
    r = Rig(machine)
    r.host.open()
    yield r
    r.close()


# --------------------------------------------------------------------------- framing


def test_identifiers_and_scaling_follow_the_spec() -> None:
    # GSC at priority 3 from 0x1C to 0x13 (PDU1: the destination in PS)
    assert J.can_id(3, J.PGN_GUIDANCE_SYSTEM_COMMAND, 0x1C, 0x13) == 0x0CAD131C
    assert J.parse_id(0x0CAD131C) == J.FrameId(3, 0xAD00, 0x1C, 0x13)
    # wheel-based speed is PDU2: broadcast, no destination
    assert J.can_id(3, J.PGN_WHEEL_BASED_SPEED, 0xF0, 0x13) == 0x0CFE48F0
    assert J.parse_id(0x0CFE48F0).destination == J.GLOBAL_ADDRESS
    assert J.encode_curvature(0.0) == 32128  # straight ahead
    assert J.encode_curvature(0.25) == 32129
    assert J.decode_curvature(32128) == 0.0
    assert J.decode_curvature(0xFFFF) is None
    assert J.encode_curvature(1e9) == J.encode_curvature(J.CURVATURE_MAX_KM)
    with pytest.raises(ValueError):
        J.encode_curvature(math.nan)
    data = J.encode_command(-12.5, J.CommandStatus.INTENDED)
    assert len(data) == 8 and data[2] == 0xFD and data[3:] == b"\xff" * 5
    assert J.decode_command(data) == J.Command(-12.5, J.CommandStatus.INTENDED)
    mi = J.MachineInfo(curvature_km=3.0, readiness=J.TwoBit.ON, exit_code=23, limit=2,
                       engage_switch=J.TwoBit.ON)
    assert J.decode_machine_info(J.encode_machine_info(mi)) == dataclasses.replace(
        mi, input_position=J.TwoBit.NOT_AVAILABLE)
    sp = J.decode_speed(J.encode_speed(2.345, J.Direction.REVERSE))
    assert sp == J.Speed(pytest.approx(2.345), J.Direction.REVERSE)  # type: ignore[arg-type]


def test_curvature_of_a_wheel_angle_front_and_rear_steered() -> None:
    """tan(delta) / L, km^-1, right positive: a front-steered machine's wheels to the
    left (positive angle) give a negative curvature; a rear-steered one's a positive."""
    k = J.curvature_from_wheel_angle(5.0, 2.8, steered_front=True)
    assert k == pytest.approx(-1000 * math.tan(math.radians(5.0)) / 2.8)
    assert J.curvature_from_wheel_angle(5.0, 3.5, steered_front=False) == pytest.approx(
        1000 * math.tan(math.radians(5.0)) / 3.5)
    for front in (True, False):
        assert J.wheel_angle_from_curvature(
            J.curvature_from_wheel_angle(-7.5, 3.1, front), 3.1, front) == pytest.approx(-7.5)
    # the spec's resolution: 0.25 km^-1 is about 0.04 deg of wheel at 2.8 m
    assert abs(J.wheel_angle_from_curvature(0.25, 2.8, True)) == pytest.approx(0.04, abs=0.001)


# --------------------------------------------------------------------------- the sign


def test_positive_curvature_turns_the_simulated_machine_right(rig: Rig) -> None:
    """The sign trap pinned: a raw Guidance System Command with a positive curvature,
    sent to the simulated controller, turns the simulated machine to the right
    driving forward (its heading falls, it moves to its right)."""
    rig.run(0.5, engage=False)
    geo = VehicleGeometry(wheelbase_m=2.8, fixed_axle_x_m=-1.1, steered_front=True,
                          track_width_m=1.5, front_axle_x_m=1.7, rear_axle_x_m=-1.1)
    fld = Field(FieldSpec(length_m=60, row_spacing_m=0.75, rows_each_side=0,
                          plant_height_m=0.4, plant_height_sd_m=0, canopy_width_m=0.3,
                          plant_spacing_m=0.5, gap_fraction=0, gap_length_m=1, gaps=(),
                          weeds_per_m2=0, weeds_in_rows_per_m2=0, missing_rows=(),
                          weed_height_m=0.2, path=PathSpec(kind="straight"),
                          ground_roll_deg=0, ground_pitch_deg=0, bump_height_m=0,
                          bump_length_m=1, crop="soybean", edge_offset_m=None,
                          uncut_side="right"), 0)
    veh = Vehicle(geo, 0.0, 0.0, 0.0)
    stranger = rig.sim.hub.port(lambda *_: None)
    cmd = J.encode_command(+40.0, J.CommandStatus.INTENDED)  # 40 km^-1: a 25 m radius
    for _ in range(30):  # 3 s at 2 m/s, a command every 100 ms
        stranger.send_frame(J.can_id(3, J.PGN_GUIDANCE_SYSTEM_COMMAND, rig.m.vcu.address,
                                     rig.tecu.address), cmd)
        for _ in range(10):
            rig.clock.advance(0.01)
            veh.step(0.01, rig.sim.angle_deg, 2.0, fld)
    assert rig.tecu.steering
    assert rig.sim.angle_deg < -3.0  # wheels to the right (left positive)
    assert veh.yaw < -0.1  # heading turned clockwise: to the right
    assert veh.reference()[1] < -0.3  # and the machine went to its right
    # the controller's estimate comes back with the same sign, and the host reads it
    # as a right wheel angle
    st = rig.host.status()
    assert st is not None and st.actual_angle_deg < -3.0
    assert J.decode_machine_info(rig.sent_by(rig.tecu.address,
                                             J.PGN_GUIDANCE_MACHINE_INFO)[-1][1]
                                 ).curvature_km > 30.0  # type: ignore[operator]


def test_host_command_for_a_right_wheel_angle_is_a_positive_curvature(rig: Rig) -> None:
    rig.run(0.5, engage=True, angle=-4.0)
    _, data = rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND)[-1]
    cmd = J.decode_command(data)
    assert cmd.status is J.CommandStatus.INTENDED
    assert cmd.curvature_km is not None and cmd.curvature_km > 20.0


# --------------------------------------------------------------------------- address claim


def test_claim_uncontested_then_commands(rig: Rig) -> None:
    """The host claims its address with its NAME and sends no command before the
    claim has stood ADDRESS_CLAIM_WAIT_S; then one every call."""
    t0 = rig.clock.now_ns
    rig.run(0.2, engage=False)
    assert not rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND)
    claims = rig.sent_by(rig.m.vcu.address, J.PGN_ADDRESS_CLAIMED)
    assert len(claims) == 1 and claims[0][0] == t0
    assert J.name_value(claims[0][1]) == rig.host.claim.name.value()
    rig.run(0.5, engage=False)
    assert rig.host.claim.state is J.ClaimState.CLAIMED
    assert rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND)
    st = rig.host.status()
    assert st is not None and st.state is VcuState.READY


def _claim(rig: Rig, name: J.Name) -> None:
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(J.can_id(6, J.PGN_ADDRESS_CLAIMED, rig.m.vcu.address), name.to_bytes())


def test_claim_won_against_a_higher_name_is_claimed_again(rig: Rig) -> None:
    rig.run(0.5, engage=False)
    t = rig.clock.now_ns
    higher = J.Name(identity_number=0x1FFFFF, manufacturer_code=0x7FF, function=0xFF,
                    device_class=0x7F, industry_group=7)
    _claim(rig, higher)
    ours = rig.host.claim.name.value()
    again = [d for _, d in rig.sent_by(rig.m.vcu.address, J.PGN_ADDRESS_CLAIMED, t)
             if J.name_value(d) == ours]
    assert len(again) == 1  # re-claimed at once
    assert rig.host.claim.state is J.ClaimState.CLAIMED and rig.host.claim.reclaims == 1
    rig.run(0.3, engage=False)
    assert rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND, t)


def test_claim_lost_to_a_lower_name_falls_silent(rig: Rig) -> None:
    rig.run(0.5, engage=True, angle=2.0)
    t = rig.clock.now_ns
    lower = J.Name(identity_number=0, manufacturer_code=0, function=0, device_class=0,
                   industry_group=0)
    _claim(rig, lower)
    cannot = rig.sent_by(J.NULL_ADDRESS, J.PGN_ADDRESS_CLAIMED, t)
    assert len(cannot) == 1  # "cannot claim", from the null address
    rig.run(1.0, engage=True, angle=2.0)
    assert not rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND, t)
    assert rig.host.claim.state is J.ClaimState.LOST
    st = rig.host.status()
    assert st is not None and st.state is VcuState.OFFLINE  # the reaction to a lost VCU
    # a request for address claimed is answered with "cannot claim" again
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(J.can_id(6, J.PGN_REQUEST, 0x80, J.GLOBAL_ADDRESS),
                    J.PGN_ADDRESS_CLAIMED.to_bytes(3, "little"))
    assert len(rig.sent_by(J.NULL_ADDRESS, J.PGN_ADDRESS_CLAIMED, t)) == 2


# --------------------------------------------------------------------------- status


def test_engaged_follows_and_reports_the_curvature(rig: Rig) -> None:
    rig.run(0.5, engage=False)
    st = rig.host.status()
    assert st is not None and st.state is VcuState.READY
    rig.run(2.0, engage=True, angle=3.0)
    st = rig.host.status()
    assert st is not None and st.state is VcuState.ENGAGED and st.exit_code == 0
    assert st.actual_angle_deg == pytest.approx(3.0, abs=0.05)
    assert st.echo_seq == rig.seq and st.host_alive
    assert st.machine_speed_mps == pytest.approx(2.0, abs=0.001)
    assert st.direction is Direction.FORWARD


def test_controller_refuses_until_the_operator_arms_it(rig: Rig) -> None:
    rig.tecu.armed = False
    rig.run(1.0, engage=True, angle=3.0)
    st = rig.host.status()
    assert st is not None and st.state is VcuState.NOT_READY and not rig.tecu.steering
    assert rig.sim.angle_deg == 0.0
    rig.tecu.armed = True
    rig.run(0.3, engage=False)
    rig.run(1.5, engage=True, angle=3.0)
    assert rig.tecu.steering and rig.sim.angle_deg > 2.0


def test_controller_rate_limit_and_dead_time(rig: Rig) -> None:
    p = rig.tecu.p
    rig.run(0.5, engage=False)
    rig.run(0.1, engage=True, angle=20.0)
    start = rig.clock.now_ns
    log: list[tuple[int, float]] = []
    while rig.clock.now_ns < start + NS:
        rig.host.send(SteeringCommand(True, 20.0, 1))
        for _ in range(10):
            rig.clock.advance(0.01)
            log.append((rig.clock.now_ns, rig.sim.angle_deg))
    rates = [(b - a) / ((tb - ta) / NS) for (ta, a), (tb, b) in itertools.pairwise(log)]
    assert max(rates) <= p.max_rate_deg_s * 1.001
    assert log[-1][1] == pytest.approx(min(20.0, p.max_rate_deg_s * 1.1), abs=p.max_rate_deg_s)


def test_silent_controller_is_seen_within_its_deadline(rig: Rig) -> None:
    """Guidance Machine Info stale after 150 ms: OFFLINE, the lost VCU's state."""
    rig.run(1.0, engage=True, angle=1.0)
    last = rig.sent_by(rig.tecu.address, J.PGN_GUIDANCE_MACHINE_INFO)[-1][0]
    rig.sim.crash()
    seen = None
    while rig.clock.now_ns < last + NS:
        rig.clock.advance(0.005)
        st = rig.host.status()
        assert st is not None
        if st.state is VcuState.OFFLINE:
            seen = rig.clock.now_ns
            break
    assert seen is not None
    assert (seen - last) / NS == pytest.approx(J.GUIDANCE_MACHINE_INFO_STALE_S, abs=0.006)


def test_bad_frames_are_rejected_and_counted(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    before = rig.host.status()
    assert before is not None
    port = rig.sim.hub.port(lambda *_: None)
    good = J.encode_machine_info(J.MachineInfo(curvature_km=-500.0, readiness=J.TwoBit.ON))
    # another source posing as the controller, a short frame, an 11-bit frame
    port.send_frame(J.can_id(3, J.PGN_GUIDANCE_MACHINE_INFO, 0x55), good)
    port.send_frame(J.can_id(3, J.PGN_GUIDANCE_MACHINE_INFO, rig.tecu.address), good[:5])
    port.send_frame(0x123, good)
    port.send_frame(J.can_id(3, J.PGN_WHEEL_BASED_SPEED, 0x66),
                    J.encode_speed(9.0, J.Direction.REVERSE))
    c = rig.host.counters
    assert c["rejected:foreign_source"] == 2 and c["rejected:garbled"] == 1
    after = rig.host.status()
    assert after is not None and after.seq == before.seq
    assert after.machine_speed_mps == pytest.approx(2.0, abs=0.01)


def test_a_stranger_commanding_the_controller_is_reported(rig: Rig) -> None:
    rig.run(1.0, engage=True, angle=1.0)
    rig.host.status()
    rig.sim.stranger_frame(True, 20.0)
    st = rig.host.status()
    assert st is not None and st.foreign_commands == 1
    rig.run(0.3, engage=True, angle=1.0)
    st = rig.host.status()
    assert st is not None and st.exit_code == 25  # the controller's own answer


def test_speed_from_the_tractor_and_gnss_otherwise(rig: Rig, machine: MachineConfig) -> None:
    rig.tecu.speed_mps = -0.6
    rig.run(0.6, engage=False)
    st = rig.host.status()
    assert st is not None and st.machine_speed_mps == pytest.approx(-0.6, abs=0.001)
    assert st.direction is Direction.REVERSE
    rig.tecu.tractor_address = 0x77  # the speed now comes from nobody we listen to
    rig.run(0.5, engage=False)
    st = rig.host.status()
    assert st is not None and st.machine_speed_mps is None
    assert st.direction is Direction.UNKNOWN


# --------------------------------------------------------------------------- exit reasons


def _conditions(**kw: Any) -> Conditions:
    """test_safety_rules' good conditions, engaged (an ENGAGED VCU)."""
    return good(**{"vcu_state": VcuState.ENGAGED, **kw})


EXIT_CODES = [r.code for r in J.EXIT_REASONS] + [40]  # 40: reserved, unknown to the table


@pytest.mark.parametrize("code", EXIT_CODES)
def test_every_exit_reason_becomes_its_event_and_reaction(rig: Rig, code: int) -> None:
    """The controller exits with the code; the host's status carries it; the
    supervisor emits the table's event with its reaction and refuses to engage."""
    row = J.exit_reason(code)
    assert row is not None
    rig.run(0.5, engage=False)
    rig.run(0.5, engage=True, angle=1.0)
    assert rig.tecu.steering
    rig.tecu.forced_exit = code
    rig.run(0.3, engage=True, angle=1.0)
    assert not rig.tecu.steering
    st = rig.host.status()
    assert st is not None and st.exit_code == code and st.state is VcuState.READY
    engaged = SupervisorMemory(state=SupervisorState.ENGAGED, vcu_was_engaged=True)
    c = _conditions(vcu_state=st.state, vcu_exit_code=st.exit_code,
                    vcu_override=st.override)
    mem, d = supervise(engaged, c, 0)
    ev = [e for e in d.events if e.code == row.event]
    assert ev, [e.code for e in d.events]
    if row.reaction is J.Reaction.SOFT:
        assert ev[0].severity is Severity.SOFT_DISABLE and mem.state is SupervisorState.DISENGAGED
    else:
        assert ev[0].severity is Severity.IMMEDIATE_DISABLE and mem.state is SupervisorState.FAULT
        assert mem.fault_code == row.event
    assert not d.engage
    _, d = supervise(SupervisorMemory(), dataclasses.replace(c, operator_engage=True,
                                                             vcu_state=VcuState.READY), 1)
    assert not d.engage and row.event in d.blockers
    # the exit holds until this host sends "not intended" and the cause is gone
    rig.tecu.forced_exit = None
    rig.run(0.3, engage=True, angle=1.0)
    assert not rig.tecu.steering and rig.tecu.exit_code == code
    rig.run(0.3, engage=False)
    st = rig.host.status()
    assert st is not None and st.exit_code == 0


def test_every_exit_event_has_a_fault_table_row() -> None:
    from pipeline.simulation import faulttable as ft

    covered = {int(f["value"]) for c in ft.CASES for f in c.faults if f["kind"] == "tecu_exit"}
    assert covered >= set(EXIT_CODES)


def test_limit_status_operator_limited_and_fault() -> None:
    engaged = SupervisorMemory(state=SupervisorState.ENGAGED, vcu_was_engaged=True)
    mem, d = supervise(engaged, _conditions(vcu_limit_status=1), 0)
    assert mem.state is SupervisorState.DISENGAGED and "tecu_operator_limited" in [
        e.code for e in d.events]
    mem, d = supervise(engaged, _conditions(vcu_limit_status=6), 0)
    assert mem.state is SupervisorState.FAULT and mem.fault_code == "tecu_limit_fault"
    mem, d = supervise(engaged, _conditions(vcu_limit_status=2), 0)  # saturated: steering on
    assert mem.state is SupervisorState.ENGAGED


def test_guidance_command_every_100_ms_from_the_loop(tmp_path: Path) -> None:
    """A closed-loop run with the ISOBUS machine: the host's commands are 100 ms apart
    (the loop ticks at 5 Hz and repeats between ticks), on the simulated clock."""
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import SimRun

    scen = load_scenario(ROOT / "config" / "scenarios" / "isobus" / "path-c.yaml",
                         ["drive.distance_m=12"])
    run = SimRun(scen)
    assert run.world.tecu is not None
    heard: list[int] = []
    last: list[bytes] = []
    host = run.machine.vcu
    assert isinstance(host, IsobusVcuSettings)

    def listen(can_id: int, data: bytes, extended: bool) -> None:
        f = J.parse_id(can_id)
        if f.pgn == J.PGN_GUIDANCE_SYSTEM_COMMAND and f.source == host.address:
            heard.append(run.clock.now_ns)
            last[:] = [data]

    run.world.tecu.hub.port(listen)
    res = run.run()
    assert res["steered"]
    # (the last frame is the shutdown's disengage, sent at once after the last tick's)
    assert J.decode_command(last[0]).status is J.CommandStatus.NOT_INTENDED
    gaps = [(b - a) / NS for a, b in itertools.pairwise(heard[:-1])]
    assert len(gaps) > 40
    # at most 100 ms apart; the last repeat goes just before the next tick (its own
    # command leaves after its work, unknown in advance): at most 3 per 200 ms tick
    assert max(gaps) <= J.GUIDANCE_PERIOD_S + 0.002
    assert len(heard) <= 3 * (len(run.ticks.t_ns) + 1)


def test_machine_file_isobus_keys_are_checked(tmp_path: Path) -> None:
    """New keys load strictly: the machine info's staleness against the timeout, the
    two addresses, a NAME field out of range; errors name the file and the key."""
    from pipeline.config.loader import ConfigError

    for body, key in (("  heartbeat_timeout_s: 0.2\n", "vcu.heartbeat_timeout_s"),
                      ("  address: 0x13\n", "vcu.address"),
                      ("  name: {identity_number: 0x200000, manufacturer_code: 1, "
                       "function: 0x81}\n", "identity_number"),
                      ("  speed_source: radar\n", "speed_source")):
        f = tmp_path / "m.yaml"
        f.write_text(f"extends: {MACHINE}\nvcu:\n{body}")
        with pytest.raises(ConfigError) as exc:
            load_machine(f)
        text = "\n".join(str(p) for p in exc.value.problems)
        assert key in text and str(f) in text, text


def test_tractor_speed_is_extrapolated_to_the_read(rig: Rig) -> None:
    """A speed message is up to 100 ms old at a read: the speed is carried to the read
    with the acceleration between the last two (an overspeed does not wait)."""
    rig.run(0.5, engage=False)
    for _ in range(6):  # 1 m/s^2, a new speed every 100 ms
        rig.tecu.speed_mps += 0.1
        rig.run(0.1, engage=False)
    last_t, data = rig.sent_by(J.DEFAULT_TRACTOR_ADDRESS, J.PGN_MACHINE_SELECTED_SPEED)[-1]
    sent = J.decode_speed(data).speed_mps
    assert sent is not None
    rig.clock.advance_to(last_t + NS // 20)  # 50 ms after the last message
    st = rig.host.status()
    assert st is not None and st.machine_speed_mps == pytest.approx(sent + 0.05, abs=0.005)
