"""The 5 Hz service on mock devices: input faults, shutdown order, signals."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from drivers.errors import DriverProtocolError
from drivers.mock import MockCamera, MockVcu
from drivers.samples import DepthFrame, DepthUnit, SteeringCommand

from .conftest import ROOT
from .helpers import mock_service


def test_broken_input_samples_do_not_stop_the_loop() -> None:
    svc, _clk = mock_service()
    cam = svc.devices.camera
    assert isinstance(cam, MockCamera)
    bad = [
        DepthFrame(np.zeros((10, 10), np.uint16), DepthUnit.DISPARITY_SUBPX8, 0, 1),
        DepthFrame(np.zeros((400, 640), np.float32), DepthUnit.DISPARITY_SUBPX8, 0, 2),
        DepthFrame(np.zeros((400, 640, 3), np.uint16), DepthUnit.DISPARITY_SUBPX8, 0, 3),
    ]
    calls = {"n": 0}

    def inject(service, inputs, outputs):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        k = calls["n"]
        if k <= len(bad):
            cam.override = bad[k - 1]
        elif k == len(bad) + 1:
            cam.override = None
            cam.fail_next = OSError("USB hiccup")

    svc.hooks.append(inject)
    assert svc.run(duration_s=3.0, install_signals=False) == 0
    assert svc.state.tick == 15
    assert svc.counters["input_error:camera"] == 4
    assert cam.counters["rejected:shape"] == 2 and cam.counters["rejected:dtype"] == 1
    assert svc.state.health.camera.alive  # recovered


def test_a_failing_step_disengages_and_the_loop_goes_on(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    """The loop goes on after a failing step; the disengage and the FAULT latch are
    checked while engaged in test_safety_shell.py."""
    svc, _clk = mock_service()
    real = svc.pipeline.step
    n = {"k": 0}

    def flaky(state, inputs, now):  # type: ignore[no-untyped-def]
        n["k"] += 1
        if n["k"] == 3:
            raise ZeroDivisionError("bug")
        return real(state, inputs, now)

    monkeypatch.setattr(svc.pipeline, "step", flaky)
    assert svc.run(duration_s=2.0, install_signals=False) == 0
    assert svc.counters["step_error"] == 1 and svc.state.tick == 9  # the other 9 ticks
    assert svc.state.supervisor.state.value == "FAULT"
    assert svc.state.supervisor.fault_code == "step_error"
    vcu = svc.devices.vcu
    assert isinstance(vcu, MockVcu)
    assert [c.seq for c in vcu.sent[:-1]] == list(range(1, 11))  # the counter went on


def test_heartbeat_and_command_every_tick_with_a_moving_counter() -> None:
    svc, _clk = mock_service()
    svc.run(duration_s=2.0, install_signals=False)
    vcu = svc.devices.vcu
    assert isinstance(vcu, MockVcu)
    loop_cmds = vcu.sent[:-1]  # the last one is the shutdown disengage
    assert [c.seq for c in loop_cmds] == list(range(1, 11))
    assert vcu.heartbeats == 11  # ten ticks and one at shutdown


def test_rejected_command_is_never_sent() -> None:
    svc, _clk = mock_service()
    vcu = svc.devices.vcu
    vcu.open()
    for cmd in (SteeringCommand(True, float("nan"), 1), SteeringCommand(True, 80.0, 2),
                SteeringCommand(True, 1.0, 300)):
        try:
            vcu.send(cmd)
        except Exception as exc:
            assert type(exc).__name__ == "CommandRejected"
    assert isinstance(vcu, MockVcu) and vcu.sent == []
    assert vcu.counters["rejected:not_finite"] == 1 and vcu.counters["rejected:range"] == 1


def test_stop_disengages_before_flushing_and_closing() -> None:
    svc, _clk = mock_service()

    class Rec:
        def __init__(self) -> None:
            self.closed_after: list[str] = []

        def write_tick(self, inputs, outputs):  # type: ignore[no-untyped-def]
            pass

        def close(self, timeout_s: float | None = None) -> None:
            vcu = svc.devices.vcu
            assert isinstance(vcu, MockVcu)
            self.closed_after = list(svc.actions)
            assert vcu.sent[-1].engage is False  # the valve is neutral before the flush

    svc.recorder = Rec()

    def stop_at_5(service, inputs, outputs):  # type: ignore[no-untyped-def]
        if outputs.tick == 5:
            service.request_stop("test")

    svc.hooks.append(stop_at_5)
    assert svc.run(install_signals=False) == 0
    assert svc.actions == ["disengage", "stopping", "flush", "close"]
    assert not svc.devices.camera.is_open and not svc.devices.vcu.is_open


def test_bring_up_failure_exits_1_with_devices_closed() -> None:
    svc, _clk = mock_service()
    cam = svc.devices.camera

    def broken() -> None:
        raise DriverProtocolError("no device")

    cam._open = broken  # type: ignore[method-assign]
    assert svc.run(duration_s=1.0, install_signals=False) == 1
    assert not svc.devices.vcu.is_open


def test_sigterm_in_a_real_process_exits_0_within_1s(tmp_path: Path) -> None:
    sock_path = tmp_path / "notify.sock"
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(str(sock_path))
    sock.settimeout(30)
    env = {**os.environ, "NOTIFY_SOCKET": str(sock_path), "DEPTHAI_LEVEL": "error"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "run", "--config", str(ROOT / "config/mock.yaml")],
        cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        msgs = []
        while not any(m.startswith("READY=1") for m in msgs):
            msgs.append(sock.recv(4096).decode())
        while "WATCHDOG=1" not in msgs:
            msgs.append(sock.recv(4096).decode())
        t0 = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        code = proc.wait(timeout=5)
        elapsed = time.monotonic() - t0
        sock.settimeout(0.5)
        while True:
            try:
                msgs.append(sock.recv(4096).decode())
            except TimeoutError:
                break
    finally:
        proc.kill()
        sock.close()
    assert code == 0
    assert elapsed < 1.0, f"took {elapsed:.2f} s to stop"
    assert msgs[-1] == "STOPPING=1"


def test_vision_is_built_from_the_camera_s_own_calibration_once_open() -> None:
    """``rowpilot run``: the device's calibration (read after open) makes the detector;
    a bring-up hook that fails leaves the devices closed and exits 1."""
    from pipeline.guidance.guides import VisionGuide
    from pipeline.runner import use_camera_calibration

    svc, _clk = mock_service()
    machine = svc.pipeline.machine
    seen: list[object] = []
    svc.on_open.append(lambda s: use_camera_calibration(s, machine))
    svc.on_open.append(lambda s: seen.append(s.pipeline.guide))

    def stop(service, inputs, outputs):  # type: ignore[no-untyped-def]
        service.request_stop("test")

    svc.hooks.append(stop)
    assert svc.run(install_signals=False) == 0
    assert isinstance(seen[0], VisionGuide)

    svc2, _ = mock_service()

    def broken(s):  # type: ignore[no-untyped-def]
        raise RuntimeError("calibration unreadable")

    svc2.on_open.append(broken)
    assert svc2.run(duration_s=1.0, install_signals=False) == 1
    assert not svc2.devices.camera.is_open and svc2.actions[0] == "disengage"
