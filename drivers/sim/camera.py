"""The simulated stereo camera backend (``camera.driver: sim``).

Frames are captured at the camera's rate on the simulated clock and
delivered after its latency; a frame is rendered only when the service asks
for the newest one, from the vehicle's pose at the frame's capture time.
"""

from __future__ import annotations

import math
from typing import Any

from drivers import calibration as calib
from drivers.base import StereoCamera
from drivers.clock import Clock
from drivers.errors import DriverConnectError, DriverTimeoutError
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.settings import SimCameraSettings


class SimCamera(StereoCamera):
    settings: SimCameraSettings

    def __init__(self, settings: SimCameraSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self.world: Any = getattr(context, "world", None)
        self._cache: tuple[int, DepthFrame] | None = None
        self.frames_rendered = 0

    def _read_calibration(self) -> CameraCalibration:
        s = self.settings
        return calib.resolve(s.calibration, s.width_px, s.height_px)

    def _open(self) -> None:
        if self.world is None:
            raise DriverConnectError("sim camera: no simulated world in the driver context")
        self.world.attach_camera(self)

    def _latest(self) -> DepthFrame | None:
        w = self.world
        now = self.clock.monotonic_ns()
        s = self.settings
        if w.faults.camera_lost:
            raise DriverTimeoutError("sim camera: no frames (camera_loss)")
        if w.faults.camera_frozen and self._cache is not None:
            return self._cache[1]
        period_ns = int(round(1e9 / s.rate_hz))
        latency_ns = int(round(s.latency_s * 1e9))
        k = math.floor((now - latency_ns - w.t0_ns) / period_ns)
        if k < 0:
            return None
        if self._cache is not None and self._cache[0] == k:
            return self._cache[1]
        t_cap = w.t0_ns + k * period_ns
        data = w.render(t_cap, k)
        frame = DepthFrame(data=data, unit=DepthUnit.DISPARITY_SUBPX8,
                           t_rx_ns=t_cap + latency_ns, seq=k, t_capture_ns=t_cap)
        self._cache = (k, frame)
        self.frames_rendered += 1
        return frame
