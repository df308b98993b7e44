"""The OAK-D backend around the device: frames via dai.ImgFrame, calibration via
dai.CalibrationHandler (the real EEPROM dump), and a fast, clear failure when no
camera is attached."""

from __future__ import annotations

import datetime
import time

import numpy as np
import pytest

dai = pytest.importorskip("depthai")

from drivers.errors import DriverConnectError  # noqa: E402
from drivers.oakd import OakdCamera, configure_stereo, find_device, frame_from_imgframe  # noqa: E402
from drivers.samples import DepthUnit  # noqa: E402

from .conftest import shared  # noqa: E402
from .scenes import TRACTOR, machine  # noqa: E402


def imgframe(arr: np.ndarray, kind, seq: int = 5, t_s: float = 12.5):  # type: ignore[no-untyped-def]
    f = dai.ImgFrame()
    f.setFrame(arr)
    f.setWidth(arr.shape[1])
    f.setHeight(arr.shape[0])
    f.setType(kind)
    f.setSequenceNum(seq)
    f.setTimestamp(datetime.timedelta(seconds=t_s))
    return f


def test_subpixel_disparity_frame() -> None:
    arr = (np.arange(640 * 400) % 760).astype(np.uint16).reshape(400, 640)
    fr = frame_from_imgframe(imgframe(arr, dai.ImgFrame.Type.RAW16), 99, subpixel=True)
    assert fr.unit is DepthUnit.DISPARITY_SUBPX8 and fr.seq == 5 and fr.t_rx_ns == 99
    assert np.array_equal(fr.data, arr) and fr.t_capture_ns == 12_500_000_000


def test_integer_disparity_frame_is_scaled_to_subpixel_units() -> None:
    arr = (np.arange(640 * 400) % 95).astype(np.uint8).reshape(400, 640)
    fr = frame_from_imgframe(imgframe(arr, dai.ImgFrame.Type.RAW8), 0, subpixel=False)
    assert fr.data.dtype == np.uint16 and np.array_equal(fr.data, arr.astype(np.uint16) * 8)


def test_device_timestamps_are_on_the_hosts_monotonic_clock() -> None:
    now = dai.Clock.now().total_seconds()
    assert abs(now - time.monotonic()) < 1.0


def test_calibration_of_the_device_through_the_handler() -> None:
    from drivers.calibration import from_handler

    h = dai.CalibrationHandler(shared("oakd", "OAK-D_BW1098OBC_14442C10218CCCD200.json"))
    cal = from_handler(h, 640, 400, measured=True)
    assert cal.fx_px == pytest.approx(430.34, abs=0.05) and cal.width_px == 640


def test_no_device_fails_fast_and_says_what_to_check(monkeypatch) -> None:  # type: ignore[no-untyped-def]
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK device is attached")
    m = machine(str(TRACTOR))
    cam = OakdCamera(m.camera)
    t0 = time.monotonic()
    with pytest.raises(DriverConnectError) as info:
        cam.open()
    assert time.monotonic() - t0 < 3.0
    msg = str(info.value)
    assert "USB" in msg and "DEPTHAI_SEARCH_TIMEOUT" in msg
    with pytest.raises(DriverConnectError):
        find_device(dai, "14442C10218CCCD200", 1.0)


def test_stereo_settings_are_applied() -> None:
    m = machine(str(TRACTOR))

    class Recorder:
        def __init__(self) -> None:
            self.calls: list[tuple[str, object]] = []
            self.initialConfig = self

        def __getattr__(self, name: str):  # type: ignore[no-untyped-def]
            return lambda *a: self.calls.append((name, a[0] if a else None))

    rec = Recorder()
    configure_stereo(dai, rec, m.camera)  # type: ignore[arg-type]
    calls = dict(rec.calls)
    assert calls["setLeftRightCheck"] is True and calls["setSubpixel"] is True
    assert calls["setConfidenceThreshold"] == 200
    assert calls["setDepthAlign"] == \
        dai.StereoDepthConfig.AlgorithmControl.DepthAlign.RECTIFIED_LEFT
