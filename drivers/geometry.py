"""Camera mounting geometry shared by perception and the simulator.

Frames (spec section 1):

* camera optical frame (OpenCV): x right, y down, z forward, origin at the
  left (reference) lens;
* vehicle frame (ISO 8855): x forward, y left, z up, origin on the ground
  under the vehicle reference point.

The mount is six numbers. A camera with all three angles zero looks straight
ahead, level, with its image rows horizontal. The rotation from camera to
vehicle coordinates is

    R = Rz(pan) @ Ry(tilt) @ Rx(roll) @ R0

where R0 maps the optical axes onto the vehicle axes (z_c -> x, x_c -> -y,
y_c -> -z) and Rx, Ry, Rz are right-handed rotations about the vehicle's x,
y and z axes. With the vehicle's y pointing left, a positive rotation about y
lowers the optical axis, so *tilt is positive looking down*; *pan is positive
turning left*; *roll is positive with the camera's right side down*. A point
is ``p_vehicle = R @ p_camera + (x_m, y_m, z_m)``.

This replaces the seed's equations 5-8 (001), whose axis order and signs are
ambiguous; hil_tests/test_geometry.py proves it: a flat ground seen through
any mount comes out at z = 0.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

from drivers import detmath
from drivers.samples import CameraCalibration
from drivers.settings import Mount

F64 = npt.NDArray[np.float64]

#: optical axes onto vehicle axes for a level camera looking forward
R0: F64 = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def rot_x(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> F64:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def mount_rotation(roll_deg: float, tilt_deg: float, pan_deg: float) -> F64:
    """Camera-to-vehicle rotation for the given mount angles (degrees)."""
    return detmath.chain(rot_z(math.radians(pan_deg)), rot_y(math.radians(tilt_deg)),
                         rot_x(math.radians(roll_deg)), R0)


def mount_transform(mount: Mount) -> tuple[F64, F64]:
    """(R, t): camera-to-vehicle rotation and lens position in metres."""
    R = mount_rotation(mount.roll_deg, mount.tilt_deg, mount.pan_deg)
    t = np.array([mount.x_m, mount.y_m, mount.z_m])
    return R, t


def camera_rays(cal: CameraCalibration) -> F64:
    """Per-pixel rays in the camera frame with z_c = 1, shape (H, W, 3)."""
    u = np.arange(cal.width_px, dtype=np.float64)
    v = np.arange(cal.height_px, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    rays = np.empty((cal.height_px, cal.width_px, 3))
    rays[..., 0] = (uu - cal.cx_px) / cal.fx_px
    rays[..., 1] = (vv - cal.cy_px) / cal.fy_px
    rays[..., 2] = 1.0
    return rays


def vehicle_rays(cal: CameraCalibration, mount: Mount) -> F64:
    """Per-pixel rays rotated into the vehicle frame (length such that z_c = 1)."""
    R, _ = mount_transform(mount)
    return detmath.rotate_rows(camera_rays(cal), R)


def flat_ground_depth(cal: CameraCalibration, mount: Mount, ground_z_m: float = 0.0) -> F64:
    """Camera depth z_c (m) of a flat ground at height ``ground_z_m``; inf above the horizon."""
    rays = vehicle_rays(cal, mount)
    rz = rays[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (ground_z_m - mount.z_m) / rz
    return np.where((rz < 0) & (s > 0), s, np.inf)


def depth_resolution_m(z_m: float, f_px: float, baseline_m: float, d_min_px: float = 1.0) -> float:
    """Depth step for a disparity step ``d_min_px`` at range ``z_m`` (002, eq. 30).

    ``dz = z^2 * d_min / (f * b)``; f = 13235.88 px, b = 0.950 m, z = 25 m and
    d_min = 1 px give 49.7 mm.
    """
    return z_m * z_m * d_min_px / (f_px * baseline_m)
