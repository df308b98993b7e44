"""Wheel-angle sensor backends: a separate CANopen analog-input node described
by the real SYS TEC IO-X4 EDS (kacanopen, BSD-3; see shared/data/PROVENANCE.md),
and the VCU's own report."""

from __future__ import annotations

import canopen
import pytest

from drivers.clock import ManualClock
from drivers.errors import DriverProtocolError
from drivers.registry import DriverContext
from drivers.settings import CanBus, CanopenAiWasSettings, WasCalibration
from drivers.was import CanopenAiWheelAngle, counts_to_angle
from firmware_bridge.transport import SyncHub

from .conftest import shared

IOX4 = ("canopen", "eds", "kacanopen_SysTecElectronic_So-1064_CANopen_Io_X4_3001003_IoX4_8AI.eds")
CAL = WasCalibration(counts_per_deg=90.0, zero_counts=12000, ackermann_gain=0.001,
                     min_counts=8000, max_counts=16000)


def settings(eds, **over) -> CanopenAiWasSettings:  # type: ignore[no-untyped-def]
    return CanopenAiWasSettings(**{"driver": "canopen_ai", "rate_hz": 50, "max_age_s": 0.1,
                                   "calibration": CAL, "bus": CanBus(interface="virtual",
                                                                     channel="x"),
                                   "node_id": 0x30, "eds": eds, **over})


def test_iox4_node_through_its_eds() -> None:
    eds = shared(*IOX4)
    hub = SyncHub()
    node = canopen.LocalNode(0x30, canopen.import_od(str(eds), 0x30))
    hub.network().add_node(node)
    node.tpdo.read(from_od=True)
    clock = ManualClock()
    drv = CanopenAiWheelAngle(settings(eds), clock,
                              DriverContext(network_factory=lambda b: hub.network()))
    drv.open()
    assert drv.latest() is None
    for counts, want in ((12000, 0.0), (12900, 10.0 + 0.001 * 100), (11100, -10.0 - 0.1)):
        node.tpdo[1][0].raw = counts  # analog input 1 (0x7130:1)
        node.tpdo[1].transmit()
        r = drv.latest()
        assert r is not None and r.raw_counts == counts and r.valid
        assert r.angle_deg == pytest.approx(want, abs=1e-9)
    node.tpdo[1][0].raw = 200  # a broken wire
    node.tpdo[1].transmit()
    r = drv.latest()
    assert r is not None and not r.valid
    drv.close()
    hub.close()


def test_an_input_the_pdo_does_not_carry_is_refused() -> None:
    eds = shared(*IOX4)
    hub = SyncHub()
    drv = CanopenAiWheelAngle(settings(eds, input_subindex=3), ManualClock(),
                              DriverContext(network_factory=lambda b: hub.network()))
    with pytest.raises(DriverProtocolError, match="does not map"):
        drv.open()
    hub.close()


def test_counts_to_angle_is_the_vcus() -> None:
    from firmware_bridge.firmware import Params
    from firmware_bridge.firmware import counts_to_angle as fw

    p = Params(counts_per_deg=CAL.counts_per_deg, zero_counts=CAL.zero_counts,
               ackermann=CAL.ackermann_gain)
    for c in (8000, 11000, 12000, 13333, 16000):
        assert counts_to_angle(c, CAL) == pytest.approx(fw(c, p))
