"""The detector a machine file asks for, ready to run on its camera's frames."""

from __future__ import annotations

from drivers.samples import CameraCalibration
from pipeline.config.machine import MachineConfig
from pipeline.perception.edge import EdgeDetector
from pipeline.perception.kernels import Kernels, backend, warm_up
from pipeline.perception.observation import PerceptionInputError
from pipeline.perception.rows import RowDetector

Detector = RowDetector | EdgeDetector


def build_detector(machine: MachineConfig, cal: CameraCalibration, mode: str | None = None,
                   kernels: Kernels | str = "auto", warm: bool = True) -> Detector:
    """A row or edge detector for ``machine`` (``mode`` overrides the file's).

    With ``warm``, numba's code is loaded or compiled now, not on the first frame.

    :raises PerceptionInputError: the mode has no section in the machine file,
        or the calibration is unusable.
    """
    p = machine.perception
    m = mode or p.mode
    k = kernels if isinstance(kernels, Kernels) else backend(kernels)
    cam = machine.camera
    det: Detector
    if m == "rows":
        if p.rows is None:
            raise PerceptionInputError("the machine file has no perception.rows section")
        det = RowDetector(cal, cam.mount, p.rows, cam.min_disparity_px, k)
    elif m == "edge":
        if p.edge is None:
            raise PerceptionInputError("the machine file has no perception.edge section")
        det = EdgeDetector(cal, cam.mount, p.edge, cam.min_disparity_px, k)
    else:
        raise PerceptionInputError(f"unknown perception mode {m!r}")
    if warm:
        from pipeline.perception.kernels import OP_COUNT, OP_COUNT_RANGE2, OP_MAX

        warm_up(k, (det.proj,), (OP_MAX,) if m == "rows" else (OP_COUNT, OP_COUNT_RANGE2))
    return det
