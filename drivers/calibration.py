"""Camera calibration from an OAK-D calibration JSON or the machine YAML.

OAK-D files are read with ``depthai.CalibrationHandler`` (imported only when
needed). We use the left mono camera (CAM_B) as the reference, because the
stereo pipeline is configured to align disparity to it (spec section 1: the
origin is the left lens), and depthai's own rescaling to the frame size.

Baseline: the board's nominal spec (7.50 cm on an OAK-D) or the measured
extrinsic translation (7.55 cm on the unit in the shared data). Rectification
on the device is computed from the *measured* extrinsics, so disparity obeys
the measured baseline; ``baseline: measured`` is the default. The 0.7 %
difference is 3 cm of range at 4.5 m.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path
from typing import Any

from drivers.errors import DriverProtocolError
from drivers.samples import CameraCalibration
from drivers.settings import CalibrationSource, Intrinsics

CM_PER_M = 100.0


def from_intrinsics(i: Intrinsics, source: str = "machine YAML") -> CameraCalibration:
    return CameraCalibration(
        fx_px=i.fx_px, fy_px=i.fy_px, cx_px=i.cx_px, cy_px=i.cy_px,
        baseline_m=i.baseline_m, width_px=i.width_px, height_px=i.height_px, source=source,
    )


def from_handler(handler: Any, width_px: int, height_px: int, measured: bool = True,
                 source: str = "device") -> CameraCalibration:
    """Read CAM_B intrinsics at (width, height) and the CAM_B-CAM_C baseline."""
    import depthai as dai

    left, right = dai.CameraBoardSocket.CAM_B, dai.CameraBoardSocket.CAM_C
    k = handler.getCameraIntrinsics(left, width_px, height_px)
    baseline_cm = handler.getBaselineDistance(right, left, not measured)
    return CameraCalibration(
        fx_px=float(k[0][0]), fy_px=float(k[1][1]), cx_px=float(k[0][2]), cy_px=float(k[1][2]),
        baseline_m=abs(float(baseline_cm)) / CM_PER_M, width_px=width_px, height_px=height_px,
        source=f"{source} ({'measured' if measured else 'nominal'} baseline)",
    )


def from_oakd_json(path: Path, width_px: int, height_px: int, measured: bool = True
                   ) -> CameraCalibration:
    """Calibration from an OAK-D EEPROM JSON, rescaled to the frame size.

    :raises DriverProtocolError: the file is missing, unreadable or not a calibration.
    """
    if not path.is_file():
        raise DriverProtocolError(f"calibration file not found: {path}")
    if "depthai" not in sys.modules:
        # host-only use: depthai's "USB protocol not available" warning is noise here
        os.environ.setdefault("DEPTHAI_LEVEL", "error")
    try:
        import depthai as dai

        handler = dai.CalibrationHandler(path)
        if not handler.hasCameraCalibration(dai.CameraBoardSocket.CAM_B):
            raise DriverProtocolError(f"{path}: no calibration for the left camera (CAM_B)")
        return from_handler(handler, width_px, height_px, measured, source=str(path))
    except DriverProtocolError:
        raise
    except Exception as exc:
        raise DriverProtocolError(f"{path}: cannot read the calibration: {exc}") from exc


def resolve(src: CalibrationSource, width_px: int, height_px: int) -> CameraCalibration:
    """The calibration a camera section describes, at the frame size.

    The file wins when it can be read; otherwise the fallback (rescaled) is
    used and its ``source`` says why.

    :raises DriverProtocolError: neither the file nor a fallback is usable.
    """
    why = "no calibration file given"
    if src.file is not None:
        try:
            return from_oakd_json(src.file, width_px, height_px, src.baseline == "measured")
        except DriverProtocolError as exc:
            why = str(exc)
            if src.fallback is None:
                raise
    if src.fallback is None:
        raise DriverProtocolError(f"no camera calibration: {why}, and no fallback")
    cal = from_intrinsics(src.fallback, source=f"fallback in the machine YAML ({why})")
    if (cal.width_px, cal.height_px) != (width_px, height_px):
        cal = cal.scaled(width_px, height_px)
    return cal
