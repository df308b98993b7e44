"""The ISOBUS host driver and ``rowpilot tecu-sim`` in separate processes, over
slcan on a socat pty pair, in real time (as on the tractor, where the steering
controller is the tractor's own box)."""

from __future__ import annotations

import shutil
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from drivers.clock import MonotonicClock
from drivers.isobus_vcu import IsobusVcu
from drivers.registry import DriverContext
from drivers.samples import SteeringCommand, VcuState
from drivers.settings import CanBus, IsobusVcuSettings
from firmware_bridge import isobus as J
from pipeline.config.machine import load_machine

from .conftest import ROOT
from .test_vcu_slcan import Link, SimProcess

pytestmark = pytest.mark.skipif(shutil.which("socat") is None,
                                reason="socat is not installed (make test installs it)")

MACHINE = ROOT / "config" / "machines" / "steer-ready-isobus.yaml"


@pytest.fixture
def link(tmp_path: Path) -> Iterator[Link]:
    lk = Link(tmp_path)
    yield lk
    lk.close()


class TecuProcess(SimProcess):
    def __init__(self, channel: Path, *extra: str) -> None:
        super().__init__("tecu-sim", "--interface", "slcan", "--channel", str(channel),
                         "--config", str(MACHINE), "--stdin", *extra)


def host(link: Link) -> IsobusVcu:
    m = load_machine(MACHINE)
    assert isinstance(m.vcu, IsobusVcuSettings)
    s = m.vcu.__class__(**{**m.vcu.__dict__, "bus": CanBus(interface="slcan",
                                                            channel=str(link.a))})
    v = IsobusVcu(s, MonotonicClock(), DriverContext(extras={"vehicle": m.vehicle}))
    v.open()
    return v


def drive(v: IsobusVcu, seconds: float, engage: bool, angle: float = 0.0) -> None:
    """The host's command every 100 ms, in real time."""
    end = time.monotonic() + seconds
    seq = 0
    while time.monotonic() < end:
        seq = (seq + 1) % 256
        v.send(SteeringCommand(engage, angle, seq))
        time.sleep(J.GUIDANCE_PERIOD_S)


def test_host_and_controller_across_processes(link: Link) -> None:
    tecu = TecuProcess(link.b, "--speed", "2.0")
    v = host(link)
    try:
        drive(v, 0.8, engage=False)
        assert v.claim.state is J.ClaimState.CLAIMED
        st = v.status()
        assert st is not None and st.state is VcuState.READY, st
        assert st.machine_speed_mps == pytest.approx(2.0, abs=0.01)
        drive(v, 1.5, engage=True, angle=3.0)
        st = v.status()
        assert st is not None and st.state is VcuState.ENGAGED, st
        assert st.actual_angle_deg == pytest.approx(3.0, abs=0.1)
        tecu.wait_for(lambda e: e["event"] == "state" and e["state"] == "ENGAGED")
        # the host goes quiet: the controller times out (exit 5) on its own
        time.sleep(0.6)
        tecu.wait_for(lambda e: e["event"] == "state" and e["exit_code"] == 5)
        st = v.status()
        assert st is not None and st.exit_code == 5 and st.state is VcuState.READY
        drive(v, 0.4, engage=False)  # "not intended": the exit is reset
        st = v.status()
        assert st is not None and st.exit_code == 0
        # the operator overrides on the tractor: exit 3 reaches the host
        drive(v, 0.5, engage=True, angle=1.0)
        tecu.tell("override")
        drive(v, 0.4, engage=True, angle=1.0)
        st = v.status()
        assert st is not None and st.exit_code == 3 and st.override
        # the controller dies: the host sees stale machine info within 150 ms of the last
        tecu.kill()
        t_kill = time.monotonic()
        seen = None
        while time.monotonic() < t_kill + 2.0:
            st = v.status()
            if st is not None and st.state is VcuState.OFFLINE:
                seen = st
                break
            time.sleep(0.005)
        assert seen is not None
        assert seen.heartbeat_age_s <= J.GUIDANCE_MACHINE_INFO_STALE_S + 0.03
        assert time.monotonic() - t_kill <= J.GUIDANCE_PERIOD_S + J.GUIDANCE_MACHINE_INFO_STALE_S \
            + 0.05
        assert v.counters["rejected:garbled"] == 0
    finally:
        v.close()
        tecu.close()
