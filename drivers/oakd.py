"""Luxonis OAK-D over depthai v3: on-device StereoDepth, disparity aligned to the
rectified left camera (the reference of spec section 1), the device's own
calibration.

Only :func:`start_device_pipeline` touches the device; it is kept thin,
because it cannot run where no OAK-D is attached. Everything around it is
pure and tested on the host with ``dai.ImgFrame`` and
``dai.CalibrationHandler``: :func:`frame_from_imgframe` turns what the queue
delivers into a :class:`DepthFrame`, :func:`find_device` fails in well under
3 s with a message saying what to check when there is no device (a plain
``dai.Device()`` searches for about 10 s).
"""

from __future__ import annotations

import logging
import os
from typing import Any

import numpy as np

from drivers.base import StereoCamera
from drivers.calibration import from_handler
from drivers.clock import NS_PER_S, Clock
from drivers.errors import DriverConnectError, DriverProtocolError
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.settings import OakdCameraSettings

log = logging.getLogger("rowpilot.oakd")

SUBPX_FRACTIONAL_BITS = 3  # OAK-D subpixel disparity: raw = 8 * d
QUEUE_SIZE = 2


def _dai() -> Any:
    os.environ.setdefault("DEPTHAI_LEVEL", "warn")
    import depthai as dai

    return dai


def find_device(dai: Any, wanted: str, search_timeout_s: float) -> Any:
    """The DeviceInfo to open, or a DriverConnectError that says what to check.

    ``getAllAvailableDevices`` answers in about half a second; only a device
    that is there is opened, with ``DEPTHAI_SEARCH_TIMEOUT`` bounding the boot.
    """
    os.environ.setdefault("DEPTHAI_SEARCH_TIMEOUT", str(int(search_timeout_s * 1000)))
    try:
        found = list(dai.Device.getAllAvailableDevices())
    except Exception as exc:
        raise DriverConnectError(f"oakd: device search failed: {exc}") from exc
    ids = [str(d.getDeviceId()) for d in found]
    if not found:
        raise DriverConnectError(
            "oakd: no OAK device found. Check the USB 3 cable and the power (or the PoE "
            "link), that udev allows vendor 03e7 for this user, and that no other program "
            "holds the camera; set DEPTHAI_SEARCH_TIMEOUT (ms) to wait longer for a booting "
            "device.")
    if wanted:
        for d, i in zip(found, ids, strict=True):
            if wanted in (i, str(getattr(d, "name", ""))):
                return d
        raise DriverConnectError(f"oakd: device {wanted!r} not found; found {', '.join(ids)}")
    return found[0]


def configure_stereo(dai: Any, stereo: Any, s: OakdCameraSettings) -> None:
    """StereoDepth settings from the machine file."""
    stereo.setRectification(True)
    stereo.setLeftRightCheck(s.lr_check)
    stereo.setExtendedDisparity(s.extended_disparity)
    stereo.setSubpixel(s.subpixel)
    stereo.setDepthAlign(dai.StereoDepthConfig.AlgorithmControl.DepthAlign.RECTIFIED_LEFT)
    median = {"off": "MEDIAN_OFF", "3x3": "KERNEL_3x3", "5x5": "KERNEL_5x5",
              "7x7": "KERNEL_7x7"}[s.median_filter]
    cfg = stereo.initialConfig
    cfg.setMedianFilter(getattr(dai.StereoDepthConfig.MedianFilter, median))
    cfg.setConfidenceThreshold(s.confidence_threshold)


def start_device_pipeline(dai: Any, info: Any, s: OakdCameraSettings
                          ) -> tuple[Any, Any, Any]:  # pragma: no cover - needs an OAK-D
    """Open the device, build and start the pipeline: (pipeline, queue, calibration)."""
    device = dai.Device(info)
    pipeline = dai.Pipeline(device)
    size = (s.width_px, s.height_px)
    left = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_B)
    right = pipeline.create(dai.node.Camera).build(dai.CameraBoardSocket.CAM_C)
    stereo = pipeline.create(dai.node.StereoDepth)
    left.requestOutput(size, fps=s.rate_hz).link(stereo.left)
    right.requestOutput(size, fps=s.rate_hz).link(stereo.right)
    configure_stereo(dai, stereo, s)
    queue = stereo.disparity.createOutputQueue(maxSize=QUEUE_SIZE, blocking=False)
    pipeline.start()
    return pipeline, queue, device.readCalibration()


def frame_from_imgframe(msg: Any, t_rx_ns: int, subpixel: bool) -> DepthFrame:
    """A depthai disparity ImgFrame as a DepthFrame.

    Subpixel disparity (RAW16) is kept as raw = 8 * d; integer disparity
    (RAW8) is scaled to the same unit. The device timestamp (host-synced,
    the host's steady clock) becomes ``t_capture_ns``.

    :raises DriverProtocolError: a frame of another type or shape.
    """
    data = np.asarray(msg.getFrame())
    if data.ndim != 2:
        raise DriverProtocolError(f"oakd: disparity frame has shape {data.shape}")
    if data.dtype == np.uint8:
        data = data.astype(np.uint16) << SUBPX_FRACTIONAL_BITS
    elif data.dtype != np.uint16:
        raise DriverProtocolError(f"oakd: disparity frame has dtype {data.dtype}")
    elif not subpixel:
        data = data << SUBPX_FRACTIONAL_BITS
    ts = msg.getTimestamp()
    t_cap = int(round(ts.total_seconds() * NS_PER_S))
    return DepthFrame(data=data, unit=DepthUnit.DISPARITY_SUBPX8, t_rx_ns=t_rx_ns,
                      seq=int(msg.getSequenceNum()), t_capture_ns=t_cap)


class OakdCamera(StereoCamera):
    """The production camera driver."""

    settings: OakdCameraSettings

    def __init__(self, settings: OakdCameraSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._queue: Any = None
        self._pipeline: Any = None
        self._handler: Any = None
        self._last: DepthFrame | None = None

    def _open(self) -> None:
        try:
            dai = _dai()
        except ImportError as exc:
            raise DriverConnectError(f"oakd: depthai is not installed: {exc}") from exc
        s = self.settings
        info = find_device(dai, s.device, s.search_timeout_s)
        try:  # pragma: no cover - needs an OAK-D
            self._pipeline, self._queue, self._handler = start_device_pipeline(dai, info, s)
        except Exception as exc:  # pragma: no cover
            raise DriverConnectError(f"oakd: cannot start the camera: {exc}") from exc

    def _read_calibration(self) -> CameraCalibration:
        s = self.settings
        if self._handler is None:
            from drivers import calibration

            return calibration.resolve(s.calibration, s.width_px, s.height_px)
        measured = s.calibration.baseline == "measured"  # pragma: no cover
        return from_handler(self._handler, s.width_px, s.height_px, measured,  # pragma: no cover
                            source="OAK-D EEPROM")

    def _latest(self) -> DepthFrame | None:  # pragma: no cover - needs an OAK-D
        msgs = self._queue.tryGetAll() if self._queue is not None else []
        if msgs:
            self._last = frame_from_imgframe(msgs[-1], self.clock.monotonic_ns(),
                                             self.settings.subpixel)
        return self._last

    def _close(self) -> None:  # pragma: no cover - needs an OAK-D
        if self._pipeline is not None:
            try:
                self._pipeline.stop()
            except Exception:
                log.exception("oakd: stopping the pipeline")
