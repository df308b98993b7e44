"""Frames and stereo geometry (spec section 1): the mount rotation is proved by
a flat ground coming out flat, for the configured mounts and arbitrary ones."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import geometry
from drivers.calibration import from_intrinsics, from_oakd_json, resolve
from drivers.errors import DriverProtocolError
from drivers.samples import CameraCalibration, DepthFrame, DepthUnit
from drivers.settings import Mount
from pipeline.perception.projection import Box, Projection, frame_to_vehicle_points, points_in_box

from .conftest import shared
from .scenes import COMBINE, TRACTOR, calibration, machine

OAKD_JSON = ("oakd", "OAK-D_BW1098OBC_14442C10218CCCD200.json")


def flat_ground_frame(cal: CameraCalibration, mount: Mount) -> DepthFrame:
    z = geometry.flat_ground_depth(cal, mount)
    d = np.where(np.isfinite(z), cal.fx_px * cal.baseline_m / z, 0.0)
    return DepthFrame(d.astype(np.float64).astype(np.float32), DepthUnit.DISPARITY_PX, 0, 0)


def roi_points(cal: CameraCalibration, mount: Mount, box: Box) -> np.ndarray:
    frame = flat_ground_frame(cal, mount)
    pts = frame_to_vehicle_points(frame, cal, mount, 0.05)
    keep = ((pts[:, 0] >= box.x_min) & (pts[:, 0] <= box.x_max)
            & (pts[:, 1] >= box.y_min) & (pts[:, 1] <= box.y_max))
    return pts[keep]


@pytest.mark.parametrize("path", [TRACTOR, COMBINE])
def test_flat_ground_through_the_configured_mount_is_flat(path) -> None:  # type: ignore[no-untyped-def]
    m = machine(str(path))
    cal = calibration(m)
    mount = m.camera.mount
    if m.perception.rows is not None:
        r = m.perception.rows
        half = r.map_cells_forward * r.cell_m / 2
        box = Box(r.lookahead_m - half, r.lookahead_m + half, -1.5, 1.5, -1, 1)
    else:
        e = m.perception.edge
        assert e is not None
        box = Box(mount.x_m + 3, mount.x_m + e.forward_max_m, mount.y_m + e.lateral_min_m,
                  mount.y_m + e.lateral_max_m, -1, 1)
    pts = roi_points(cal, mount, box)
    assert len(pts) > 5000
    assert np.abs(pts[:, 2]).max() < 0.01


def test_the_kernel_path_agrees_with_the_plain_transform() -> None:
    m = machine(str(TRACTOR))
    cal = calibration(m)
    box = Box(3.0, 6.0, -1.5, 1.5, -0.5, 1.0)
    proj = Projection(cal, m.camera.mount, box, 0.5)
    frame = flat_ground_frame(cal, m.camera.mount)
    a = points_in_box(proj, frame)
    b = frame_to_vehicle_points(frame, cal, m.camera.mount, 0.5)
    inb = b[(b[:, 0] >= 3) & (b[:, 0] < 6) & (b[:, 1] >= -1.5) & (b[:, 1] < 1.5)]
    assert abs(len(a) - len(inb)) <= 2
    assert np.abs(a[:, 2]).max() < 0.01


@settings(max_examples=40, deadline=None)
@given(roll=st.floats(-10, 10), tilt=st.floats(5, 60), pan=st.floats(-45, 45),
       height=st.floats(0.8, 3.5), y=st.floats(-2, 2))
def test_flat_ground_through_any_mount_is_flat(roll: float, tilt: float, pan: float,
                                               height: float, y: float) -> None:
    cal = CameraCalibration(430.3, 430.2, 322.0, 199.2, 0.0755, 640, 400)
    mount = Mount(roll_deg=roll, tilt_deg=tilt, pan_deg=pan, x_m=2.0, y_m=y, z_m=height)
    frame = flat_ground_frame(cal, mount)
    pts = frame_to_vehicle_points(frame, cal, mount, 0.05)
    near = pts[np.hypot(pts[:, 0] - 2.0, pts[:, 1] - y) < 12.0]  # a 12 m region of interest
    if len(near):
        assert np.abs(near[:, 2]).max() < 0.01


def test_tilt_is_positive_looking_down_and_pan_positive_turning_left() -> None:
    R = geometry.mount_rotation(0, 30, 0)
    optical = R @ np.array([0.0, 0.0, 1.0])
    assert optical[2] < 0 and optical[0] > 0  # forward and down
    R = geometry.mount_rotation(0, 0, 20)
    optical = R @ np.array([0.0, 0.0, 1.0])
    assert optical[1] > 0  # to the left
    R = geometry.mount_rotation(10, 0, 0)
    right = R @ np.array([1.0, 0.0, 0.0])  # the camera's x axis: its right side
    assert right[2] < 0  # roll positive: right side down


def test_depth_resolution_worked_example() -> None:
    # 002 eq. 30: f = 13235.88 px, b = 0.950 m, z = 25 m, d_min = 1 px -> 49.7 mm
    dz = geometry.depth_resolution_m(25.0, 13235.88, 0.950, 1.0)
    assert dz == pytest.approx(0.0497, abs=5e-5)


def test_oakd_calibration_from_the_real_eeprom_dump() -> None:
    # real OAK-D (BW1098OBC) calibration, depthai-frc, MIT; see shared/data/PROVENANCE.md
    path = shared(*OAKD_JSON)
    cal = from_oakd_json(path, 640, 400, measured=True)
    assert cal.fx_px == pytest.approx(430.34, abs=0.05)
    assert cal.baseline_m == pytest.approx(0.07551, abs=1e-5)
    nominal = from_oakd_json(path, 640, 400, measured=False)
    assert nominal.baseline_m == pytest.approx(0.0750, abs=1e-5)
    big = from_oakd_json(path, 1280, 800)
    assert big.fx_px == pytest.approx(2 * cal.fx_px, rel=1e-6)
    # the machine file's fallback holds the same numbers
    fb = machine(str(TRACTOR)).camera.calibration.fallback
    assert fb is not None
    assert fb.fx_px == pytest.approx(cal.fx_px, abs=0.01)
    assert fb.baseline_m == pytest.approx(cal.baseline_m, abs=1e-5)


def test_calibration_falls_back_and_says_why(tmp_path) -> None:  # type: ignore[no-untyped-def]
    src = machine(str(TRACTOR)).camera.calibration
    from dataclasses import replace

    missing = replace(src, file=tmp_path / "nope.json")
    cal = resolve(missing, 1280, 800)
    assert "fallback" in cal.source and "not found" in cal.source
    assert cal.fx_px == pytest.approx(2 * 430.345, rel=1e-6)
    with pytest.raises(DriverProtocolError, match="not found"):
        resolve(replace(missing, fallback=None), 640, 400)
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(DriverProtocolError):
        from_oakd_json(bad, 640, 400)


def test_intrinsics_rescale_keeps_the_optical_centre() -> None:
    c = from_intrinsics(machine(str(TRACTOR)).camera.calibration.fallback)  # type: ignore[arg-type]
    d = c.scaled(1280, 800).scaled(640, 400)
    assert d.cx_px == pytest.approx(c.cx_px) and d.fx_px == pytest.approx(c.fx_px)
    assert math.isclose(c.scaled(1280, 800).cx_px, 644.59, abs_tol=0.01)
