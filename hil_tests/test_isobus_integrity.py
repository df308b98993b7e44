"""Issue 16's review: the ISOBUS host must not trust what it cannot check. The
controller's NAME bound from its claim (a stranger at its address, a lost
claim, two senders are faults), impossible estimated curvatures, the speed
sources, padded requests, 11-bit frames counted, the tracking and the speed
cross-check in the step, and the command period from the last real send."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.samples import Direction
from firmware_bridge import isobus as J
from pipeline.config.machine import load_machine

from . import test_isobus as base
from .test_isobus import NS, Rig

machine = base.machine  # the fixtures, shared
rig = base.rig


def _codes(rig: Rig) -> set[str]:
    st = rig.host.status()
    assert st is not None
    return {c for c, _ in st.integrity}


def test_controller_name_is_bound_and_a_clean_link_has_no_fault(rig: Rig) -> None:
    rig.run(1.0, engage=True, angle=1.0)
    assert rig.host.counters["tecu_name_bound"] == 1
    assert _codes(rig) == set()


def test_machine_info_before_the_controllers_claim_is_not_trusted(rig: Rig) -> None:
    rig.tecu.power_off()  # nobody answers the request: the NAME stays unknown
    rig.host.close()
    rig.host.open()
    port = rig.sim.hub.port(lambda *_: None)
    mi = J.MachineInfo(curvature_km=0.0, readiness=J.TwoBit.ON, engage_switch=J.TwoBit.ON)
    port.send_frame(J.can_id(3, J.PGN_GUIDANCE_MACHINE_INFO, rig.tecu.address),
                    J.encode_machine_info(mi))
    assert rig.host.status() is None
    assert rig.host.counters["rejected:unclaimed"] == 1


def test_another_name_at_the_controllers_address_is_a_fault(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    port = rig.sim.hub.port(lambda *_: None)
    other = J.Name(identity_number=5, manufacturer_code=5, function=0x82, device_class=0)
    port.send_frame(J.can_id(6, J.PGN_ADDRESS_CLAIMED, rig.tecu.address), other.to_bytes())
    assert "tecu_name_conflict" in _codes(rig)
    rig.run(0.5, engage=True, angle=1.0)
    assert "tecu_name_conflict" in _codes(rig)  # latched


def test_the_controllers_cannot_claim_is_a_fault(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    lower = J.Name(identity_number=0, manufacturer_code=0, function=0, device_class=0,
                   industry_group=0)
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(J.can_id(6, J.PGN_ADDRESS_CLAIMED, rig.tecu.address), lower.to_bytes())
    codes = _codes(rig)
    # the lower NAME wins: the controller says "cannot claim"; both are seen
    assert {"tecu_claim_lost", "tecu_name_conflict"} <= codes


def test_two_senders_of_machine_info_are_a_fault(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    assert _codes(rig) == set()
    rig.sim.impostor_machine_info()
    rig.run(0.2, engage=True, angle=1.0)
    assert "tecu_two_senders" in _codes(rig)


def test_a_lower_name_taking_this_hosts_address_is_named(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    rig.sim.stranger_claim()
    assert "isobus_address_lost" in _codes(rig)


def test_padded_request_for_address_claimed_is_answered(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    t = rig.clock.now_ns
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(J.can_id(6, J.PGN_REQUEST, 0x80, J.GLOBAL_ADDRESS),
                    J.PGN_ADDRESS_CLAIMED.to_bytes(3, "little") + b"\xff" * 5)
    assert rig.sent_by(rig.m.vcu.address, J.PGN_ADDRESS_CLAIMED, t)
    assert rig.host.counters["rejected:garbled"] == 0
    assert J.request_pgn(b"\x00\xee\x00\xff\xff\xff\xff\xff") == J.PGN_ADDRESS_CLAIMED
    assert J.request_pgn(b"\x00\xee") is None
    assert J.request_pgn(bytes(9)) is None


def test_standard_id_frames_are_counted(rig: Rig) -> None:
    rig.run(0.3, engage=False)
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(0x123, bytes(8))
    assert rig.host.counters["rejected:standard_id"] == 1


@pytest.mark.parametrize("raw", [0x0000, 0xFAFF])
def test_impossible_estimated_curvature_is_no_wheel_angle(rig: Rig, raw: int) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    assert rig.host.was_valid()
    port = rig.sim.hub.port(lambda *_: None)
    rig.tecu.power_off()  # its frames would overwrite the bad one
    data = bytearray(J.encode_machine_info(J.MachineInfo(curvature_km=0.0,
                                                         readiness=J.TwoBit.ON)))
    data[0:2] = raw.to_bytes(2, "little")
    rig.clock.advance_to(rig.clock.now_ns + NS // 10)
    port.send_frame(J.can_id(3, J.PGN_GUIDANCE_MACHINE_INFO, rig.tecu.address), bytes(data))
    assert not rig.host.was_valid()


def test_a_selected_speed_without_direction_falls_through_to_wheel_speed(rig: Rig) -> None:
    rig.tecu.power_off()  # the speeds come from this test only
    port = rig.sim.hub.port(lambda *_: None)
    t = rig.m.vcu.tractor_address
    mi = J.encode_machine_info(J.MachineInfo(curvature_km=0.0, readiness=J.TwoBit.ON))
    for _ in range(3):
        rig.clock.advance_to(rig.clock.now_ns + NS // 10)
        port.send_frame(J.can_id(3, J.PGN_GUIDANCE_MACHINE_INFO, rig.tecu.address), mi)
        port.send_frame(J.can_id(3, J.PGN_MACHINE_SELECTED_SPEED, t),
                        J.encode_speed(2.0, J.Direction.NOT_AVAILABLE))
        port.send_frame(J.can_id(3, J.PGN_WHEEL_BASED_SPEED, t),
                        J.encode_speed(2.1, J.Direction.FORWARD))
    st = rig.host.status()
    assert st is not None and st.direction is Direction.FORWARD
    assert st.machine_speed_mps == pytest.approx(2.1, abs=0.01)


class _FakeClock:
    def __init__(self) -> None:
        self.now = 0

    def monotonic_ns(self) -> int:
        return self.now

    def sleep_until(self, t_ns: int) -> None:
        self.now = max(self.now, t_ns)


class _FakeVcu:
    def __init__(self, clock: _FakeClock) -> None:
        self.clock = clock
        self.sent: list[int] = []

    def command_period_s(self) -> float:
        return J.GUIDANCE_PERIOD_S

    def send(self) -> None:
        self.sent.append(self.clock.now)

    repeat_command = send

    def last_command_ns(self) -> int | None:
        return self.sent[-1] if self.sent else None


@pytest.mark.parametrize("work_ms", [0, 10, 60, 90])
def test_command_gaps_stay_within_the_period_when_the_tick_takes_time(work_ms: int) -> None:
    """The loop's repeat is scheduled from the last real send, not the tick's start:
    with a 60 ms step the gaps reached 169 ms."""
    import threading
    from types import SimpleNamespace

    from pipeline.service import Service

    clock = _FakeClock()
    vcu = _FakeVcu(clock)
    period_ns = 200_000_000
    svc = SimpleNamespace(rate=SimpleNamespace(period_ns=period_ns), clock=clock,
                          devices=SimpleNamespace(vcu=vcu), _stop=threading.Event(),
                          _guarded=lambda code, fn: fn())
    for k in range(10):
        tick = k * period_ns
        clock.now = max(clock.now, tick)
        clock.now += work_ms * 1_000_000  # the tick's work, then its own command
        vcu.send()
        Service._repeat_commands(svc, tick)  # type: ignore[arg-type]
    gaps = [b - a for a, b in zip(vcu.sent, vcu.sent[1:], strict=False)]
    assert max(gaps) <= J.GUIDANCE_PERIOD_S * NS
    assert len(vcu.sent) <= 10 * 4  # not a burst


def test_rate_limit_never_starts_beyond_the_lock() -> None:
    from pipeline.control import limit

    assert limit(0.0, 87.5, 35.0, 30.0, 0.2) == pytest.approx(29.0)
    assert limit(0.0, -87.5, 35.0, 30.0, 0.2) == pytest.approx(-29.0)
    assert limit(10.0, 5.0, 35.0, 30.0, 0.2) == pytest.approx(10.0)  # unchanged inside


@pytest.mark.parametrize(("body", "key"), [("  address: 0xF0\n", "vcu.address"),
                                           ("  tecu_address: 0xF0\n", "vcu.tecu_address")])
def test_an_address_shared_with_the_tractor_is_refused(tmp_path: Path, body: str,
                                                       key: str) -> None:
    from pipeline.config.loader import ConfigError

    f = tmp_path / "m.yaml"
    f.write_text(f"extends: {base.MACHINE}\nvcu:\n{body}")
    with pytest.raises(ConfigError) as exc:
        load_machine(f)
    assert key in "\n".join(str(p) for p in exc.value.problems)


def test_a_mock_vcu_file_keeps_the_extended_machines_gains(tmp_path: Path) -> None:
    from .conftest import ROOT

    corn = ROOT / "config" / "machines" / "jd9660sts-corn.yaml"
    f = tmp_path / "m.yaml"
    f.write_text(f"extends: {corn}\nvcu: {{driver: mock}}\n")
    m = load_machine(f)
    want = load_machine(corn).vcu
    assert m.vcu.driver == "mock" and m.vcu.gains is not None
    assert m.vcu.gains == want.gains  # type: ignore[union-attr]


def test_a_missing_isobus_key_names_the_file_choosing_the_driver(tmp_path: Path) -> None:
    from pipeline.config.loader import ConfigError

    from .conftest import ROOT

    f = tmp_path / "m.yaml"
    f.write_text(f"extends: {ROOT / 'config/machines/jd7700-soybean.yaml'}\n"
                 "vcu:\n  driver: isobus\n  bus: {interface: virtual, channel: x}\n")
    with pytest.raises(ConfigError) as exc:
        load_machine(f)
    names = [p for p in exc.value.problems if "vcu.name" in str(p)]
    assert names and all(str(f) in str(p) for p in names), exc.value.problems


def test_gnss_speed_only_refuses_with_the_reason_named() -> None:
    """vcu.speed_source: gnss on a single-antenna receiver: no engage, and the refusal
    says why (no direction selector on a steer-ready tractor)."""
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import SimRun

    from .conftest import ROOT

    scen = load_scenario(ROOT / "config" / "scenarios" / "isobus" / "path-c.yaml",
                         ["drive.distance_m=6", "machine.vcu.speed_source=gnss"])
    run = SimRun(scen)
    res = run.run()
    assert res["engaged_share"] == 0.0
    msgs = [m for _, code, m in run.ticks.messages if code == "direction_unknown"]
    assert msgs and "second antenna" in msgs[0]


def test_the_simulated_controller_falls_silent_after_losing_its_claim(rig: Rig) -> None:
    rig.run(0.6, engage=True, angle=1.0)
    lower = J.Name(identity_number=0, manufacturer_code=0, function=0, device_class=0,
                   industry_group=0)
    port = rig.sim.hub.port(lambda *_: None)
    port.send_frame(J.can_id(6, J.PGN_ADDRESS_CLAIMED, rig.tecu.address), lower.to_bytes())
    t = rig.clock.now_ns
    rig.run(1.0, engage=True, angle=1.0)
    assert rig.sent_by(J.NULL_ADDRESS, J.PGN_ADDRESS_CLAIMED, t - 1) or \
        rig.tecu.claim.state is J.ClaimState.LOST
    heard = [f for tn, f, _ in rig.frames if tn > t and f.source in (
        rig.tecu.address, rig.m.vcu.tractor_address)]
    assert heard == []  # no machine info, no speeds: silent


def test_a_file_switching_to_isobus_does_not_inherit_the_canopen_bus(tmp_path: Path) -> None:
    from pipeline.config.loader import ConfigError

    from .conftest import ROOT

    f = tmp_path / "m.yaml"
    f.write_text(f"extends: {ROOT / 'config/machines/jd7700-soybean.yaml'}\n"
                 "vcu:\n  driver: isobus\n  name: {identity_number: 1, manufacturer_code: 1, "
                 "function: 0x81, device_class: 0}\n")
    with pytest.raises(ConfigError) as exc:
        load_machine(f)
    assert any("vcu.bus" in str(p) for p in exc.value.problems)


def test_the_sign_by_hand_not_through_the_shared_conversion(rig: Rig) -> None:
    """The host's and the controller's conversions both live in firmware_bridge/isobus.py;
    here each side is checked against numbers written by hand (0.25 km^-1 per bit,
    offset -8032, right positive; rowpilot's angles left positive)."""
    import math

    wheelbase = rig.m.vehicle.wheelbase_m
    rig.run(0.6, engage=False)  # the claim (250 ms), then the controller's reset
    rig.run(0.5, engage=True, angle=-4.0)  # wheels 4 deg to the right
    _, data = rig.sent_by(rig.m.vcu.address, J.PGN_GUIDANCE_SYSTEM_COMMAND)[-1]
    km = int.from_bytes(data[0:2], "little") * 0.25 - 8032.0
    assert km == pytest.approx(1000.0 * math.tan(math.radians(4.0)) / wheelbase, abs=0.25)
    # the controller, given +40 km^-1 by raw bytes, turns its wheels right by atan(0.04 L)
    raw = round((40.0 + 8032.0) / 0.25)
    frame = raw.to_bytes(2, "little") + bytes([0xFD]) + b"\xff" * 5
    stranger = rig.sim.hub.port(lambda *_: None)
    for _ in range(30):
        stranger.send_frame(J.can_id(3, J.PGN_GUIDANCE_SYSTEM_COMMAND, rig.m.vcu.address,
                                     rig.tecu.address), frame)
        for _ in range(10):
            rig.clock.advance(0.01)
    assert rig.tecu.steering
    want = -math.degrees(math.atan(0.040 * rig.tecu.p.wheelbase_m))
    assert rig.sim.angle_deg == pytest.approx(want, abs=0.1)
