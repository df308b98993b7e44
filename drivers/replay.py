"""A camera that plays recorded frames at their recorded times.

Sources: an MCAP recording made by the service (its camera frames), or a
folder with ``index.json`` (``[{"t_s": 0.0, "file": "000000.npy", "unit":
"disparity_subpx8"}, ...]``). Frame k is delivered once the clock has run
``t_s[k] - t_s[0]`` since the camera was opened; with ``loop``, it starts
again after the last.
"""

from __future__ import annotations

import bisect
import json
from pathlib import Path
from typing import Any

import numpy as np

from drivers import calibration as calib
from drivers.base import StereoCamera
from drivers.clock import Clock
from drivers.errors import DriverConnectError
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.settings import ReplayCameraSettings


def load_folder(path: Path) -> list[tuple[float, DepthUnit, Path]]:
    index = path / "index.json"
    try:
        items = json.loads(index.read_text())
        return [(float(i["t_s"]), DepthUnit(i.get("unit", "disparity_subpx8")), path / i["file"])
                for i in items]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise DriverConnectError(f"replay camera: bad {index}: {exc}") from exc


class ReplayCamera(StereoCamera):
    settings: ReplayCameraSettings

    def __init__(self, settings: ReplayCameraSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._times: list[float] = []
        self._frames: list[tuple[DepthUnit, Any]] = []
        self._t0_ns = 0

    def _read_calibration(self) -> CameraCalibration:
        s = self.settings
        return calib.resolve(s.calibration, s.width_px, s.height_px)

    def _open(self) -> None:
        src = Path(self.settings.recording)
        if src.is_dir():
            for t, unit, f in load_folder(src):
                try:
                    self._frames.append((unit, np.load(f, allow_pickle=False)))
                except (OSError, ValueError) as exc:
                    raise DriverConnectError(f"replay camera: {f}: {exc}") from exc
                self._times.append(t)
        elif src.suffix == ".mcap":
            from drivers.mcap_frames import read_camera_frames

            for t, unit, data in read_camera_frames(src):
                self._times.append(t)
                self._frames.append((unit, data))
        else:
            raise DriverConnectError(f"replay camera: {src} is neither a folder nor .mcap")
        if not self._frames:
            raise DriverConnectError(f"replay camera: no frames in {src}")
        base = self._times[0]
        self._times = [t - base for t in self._times]
        self._t0_ns = self.clock.monotonic_ns()

    def _latest(self) -> DepthFrame | None:
        el = (self.clock.monotonic_ns() - self._t0_ns) / 1e9
        span = self._times[-1] + (self._times[1] - self._times[0] if len(self._times) > 1
                                  else 1.0)
        lap = 0
        if self.settings.loop and el > span:
            lap, el = int(el // span), el % span
        k = bisect.bisect_right(self._times, el) - 1
        if k < 0:
            return None
        unit, data = self._frames[k]
        t = self._t0_ns + int((lap * span + self._times[k]) * 1e9)
        return DepthFrame(data=data, unit=unit, t_rx_ns=t, seq=lap * len(self._frames) + k,
                          t_capture_ns=t)
