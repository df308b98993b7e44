"""Synthetic stereo frames rendered from known scenes, for perception tests."""

from __future__ import annotations

import functools
import math

from drivers.calibration import from_intrinsics
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.sim.field import Field, FieldSpec
from drivers.sim.render import Pose, StereoRenderer
from pipeline.config.machine import MachineConfig, load_machine

from .conftest import CONFIG

TRACTOR = CONFIG / "machines" / "jd7700-soybean.yaml"
COMBINE = CONFIG / "machines" / "jd9660sts-corn.yaml"
CORN = dict(crop="corn", row_spacing_m=0.76, rows_each_side=8, plant_height_m=2.4,
            plant_height_sd_m=0.15, canopy_width_m=0.55, plant_spacing_m=0.2,
            edge_offset_m=3.04, uncut_side="right", length_m=60.0)


@functools.cache
def machine(path: str = str(TRACTOR)) -> MachineConfig:
    from pathlib import Path

    return load_machine(Path(path))


def calibration(m: MachineConfig) -> CameraCalibration:
    """The machine's fallback intrinsics: the same on every clone."""
    fb = m.camera.calibration.fallback
    assert fb is not None
    return from_intrinsics(fb, "test")


@functools.cache
def field(seed: int = 1, **kw: object) -> Field:
    spec = FieldSpec(**{"length_m": 60.0, **kw})  # type: ignore[arg-type]
    return Field(spec, seed)


def render(m: MachineConfig, fld: Field, y: float = 0.0, yaw_deg: float = 0.0,
           x: float = 10.0, noise_px: float = 0.05) -> DepthFrame:
    r = StereoRenderer(calibration(m), m.camera.mount, noise_px=noise_px, render_scale=1)
    data = r.render(fld, Pose(x, y, fld.ground_at(x, y), math.radians(yaw_deg)), 0)
    return DepthFrame(data=data, unit=DepthUnit.DISPARITY_SUBPX8, t_rx_ns=0, seq=0)


def line_in_vehicle(y_vehicle: float, yaw_rad: float, x_v: float, line_y: float = 0.0) -> float:
    """Lateral position, in the vehicle frame at forward distance x_v, of the
    straight world line Y = line_y, for a vehicle at (., y_vehicle, yaw)."""
    return (line_y - y_vehicle - x_v * math.sin(yaw_rad)) / math.cos(yaw_rad)
