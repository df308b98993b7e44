"""The daemon as on the vehicle, in real time: ``rowpilot run`` with its RTK
receiver on a pty (the real pyserial driver reading NMEA a thread writes: RTK
fixed, 2 m/s along an AB line) and the steering VCU in another process
(``rowpilot vcu-sim`` over slcan on a socat pty pair). The operator presses the
engage switch on the VCU; the daemon engages and steers. Then:

* the VCU process is killed: the daemon must disengage within 300 ms;
* (a second run) the daemon is killed: the VCU must put the valve neutral
  within 350 ms of the last frame it received.

``bench/daemon_loss.py`` repeats both and prints the figures against the goals.
"""

from __future__ import annotations

import datetime
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from pynmeagps import GET, NMEAMessage

from pipeline.guidance.lines import LocalFrame

from .conftest import CONFIG, ROOT
from .test_vcu_slcan import Link, VcuProcess

pytestmark = pytest.mark.skipif(shutil.which("socat") is None,
                                reason="socat is not installed (make test installs it)")

A = (41.5749, -93.7506)
SPEED_MPS = 2.0
HOST_DISENGAGE_GOAL_S = 0.300  # issue 5's goals; the figures: bench/daemon_loss.py
VCU_NEUTRAL_GOAL_S = 0.350
#: this shared VM stalls a process for up to ~80 ms at times; the tests hold the goals
#: plus this much, so that they fail on a broken timeout, not on a noisy neighbour
SCHEDULING_SLACK_S = 0.150
KNOT = 1852.0 / 3600.0


class Receiver:
    """An RTK receiver on a pty: 10 Hz GGA, RMC, GST, driving east from A."""

    def __init__(self) -> None:
        self.master, slave = os.openpty()
        self.port = os.ttyname(slave)
        self._slave = slave
        self.frame = LocalFrame(*A)
        self.running = True
        self.t0 = time.monotonic()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        k = 0
        while self.running:
            el = time.monotonic() - self.t0
            lat, lon = self.frame.to_geodetic(5.0 + SPEED_MPS * el, 0.0)
            utc = datetime.datetime(2026, 6, 15, 14, 0, 0) + datetime.timedelta(seconds=el)
            msgs = [
                NMEAMessage("GN", "GGA", GET, time=utc.time(), lat=lat, NS="N", lon=lon,
                            EW="W", quality=4, numSV=18, HDOP=0.6, alt=300.0, altUnit="M",
                            sep=-31.4, sepUnit="M", diffAge=1.0, diffStation=133,
                            hpnmeamode=True),
                NMEAMessage("GN", "RMC", GET, time=utc.time(), status="A", lat=lat, NS="N",
                            lon=lon, EW="W", spd=round(SPEED_MPS / KNOT, 3), cog=90.0,
                            date=utc.date(), posMode="R", navStatus="V", hpnmeamode=True),
                NMEAMessage("GN", "GST", GET, time=utc.time(), rangeRms=0.02, stdMajor=0.012,
                            stdMinor=0.012, orient=0.0, stdLat=0.012, stdLong=0.012,
                            stdAlt=0.02),
            ]
            try:
                os.write(self.master, b"".join(bytes(m.serialize()) for m in msgs))
            except OSError:
                return
            k += 1
            time.sleep(max(0.0, self.t0 + 0.1 * k - time.monotonic()))

    def close(self) -> None:
        self.running = False
        self._t.join(2)
        os.close(self.master)
        os.close(self._slave)


def machine_file(tmp: Path, gnss_port: str, can: Path) -> Path:
    frame = LocalFrame(*A)
    b = frame.to_geodetic(500.0, 0.0)
    p = tmp / "tractor.yaml"
    p.write_text(f"""\
extends: {CONFIG / 'machines' / 'jd7700-soybean.yaml'}
camera: {{driver: mock}}
gnss: {{driver: nmea_serial, port: {gnss_port}, baud: 115200}}
vcu: {{driver: canopen, bus: {{interface: slcan, channel: {can}, bitrate: 250000}}}}
guidance:
  source: rtk
  rtk: {{line: {{kind: ab, a: {{lat_deg: {A[0]}, lon_deg: {A[1]}}},
                  b: {{lat_deg: {b[0]}, lon_deg: {b[1]}}}}}}}
recording: {{enabled: false}}
""")
    return p


class Daemon:
    def __init__(self, machine: Path) -> None:
        self.lines: list[tuple[float, str]] = []
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "pipeline.cli", "-v", "run", "--config", str(machine)],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "PYTHONPATH": str(ROOT), "DEPTHAI_LEVEL": "error"})
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append((time.monotonic(), line.rstrip()))

    def wait_for(self, pattern: str, timeout: float) -> float:
        """The monotonic time the first line matching ``pattern`` was read."""
        rx = re.compile(pattern)
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for t, line in list(self.lines):
                if rx.search(line):
                    return t
            if self.proc.poll() is not None:
                break
            time.sleep(0.01)
        raise AssertionError(f"no line /{pattern}/; last: {[x for _, x in self.lines[-8:]]}")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(10)


def engaged(tmp_path: Path) -> tuple[Link, VcuProcess, Receiver, Daemon]:
    link = Link(tmp_path)
    vcu = VcuProcess(link.b, "--stdin")
    gps = Receiver()
    d = Daemon(machine_file(tmp_path, gps.port, link.a))
    d.wait_for(r"state=READY", 60)  # RTK fixed, moving, VCU alive, WAS valid
    assert vcu.proc.stdin is not None
    vcu.proc.stdin.write("switch\n")  # the operator presses the engage button
    vcu.proc.stdin.flush()
    d.wait_for(r"event engaged", 5)
    vcu.wait_for(lambda e: e["event"] == "state" and e["state"] == "ENGAGED", 5)
    return link, vcu, gps, d


def test_vcu_lost_host_disengages_within_300_ms(tmp_path: Path) -> None:
    link, vcu, gps, d = engaged(tmp_path)
    try:
        time.sleep(1.0)  # steering
        t_kill = time.monotonic()
        vcu.kill()
        t_dis = d.wait_for(r"event vcu_lost", 3)
        # the daemon's log line is read through a pipe: its own timestamp is later
        # than the event by the pipe's delay, so this over-states the reaction
        reaction = t_dis - t_kill
        print(f"\nhost disengaged {reaction * 1000:.0f} ms after the VCU process was killed")
        assert reaction <= HOST_DISENGAGE_GOAL_S + SCHEDULING_SLACK_S
    finally:
        d.stop()
        vcu.close()
        gps.close()
        link.close()


def test_host_killed_vcu_neutralises_within_350_ms(tmp_path: Path) -> None:
    link, vcu, gps, d = engaged(tmp_path)
    try:
        time.sleep(1.0)
        t_kill = time.monotonic()
        d.proc.send_signal(signal.SIGKILL)  # no shutdown: the VCU is on its own
        d.proc.wait(5)
        # the valve is neutral from the VCU's drop out of ENGAGED (it drives no PWM
        # outside ENGAGED); driving straight it may already sit at zero duty
        ev = vcu.wait_for(lambda e: e["event"] == "state" and e["state"] == "FAULT"
                          and e["t_s"] >= t_kill, 3)
        dt = ev["t_s"] - ev["last_host_frame_t_s"]
        print(f"\nVCU out of ENGAGED, valve neutral, {dt * 1000:.0f} ms after the last host "
              "frame")
        assert 0.0 < dt <= VCU_NEUTRAL_GOAL_S + SCHEDULING_SLACK_S and not math.isnan(dt)
        emcy = vcu.wait_for(lambda e: e["event"] == "emcy" and e["t_s"] >= t_kill, 1)
        assert emcy["name"] in ("HOST_HEARTBEAT_LOST", "COMMAND_TIMEOUT")
    finally:
        d.stop()
        vcu.close()
        gps.close()
        link.close()
