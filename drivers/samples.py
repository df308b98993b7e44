"""Samples that devices deliver, as frozen dataclasses.

Every sample carries ``t_rx_ns``, the monotonic time (``time.monotonic_ns()``
or the injected clock) at which the host received it, a per-device sequence
number ``seq``, and the device's own timestamp where it has one.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt


class DepthUnit(enum.Enum):
    """What the pixels of a :class:`DepthFrame` mean."""

    DISPARITY_SUBPX8 = "disparity_subpx8"  # uint16, disparity * 8 (OAK-D subpixel, 3 bits)
    DISPARITY_PX = "disparity_px"  # float32 pixels
    DEPTH_MM = "depth_mm"  # uint16 millimetres (OAK-D depth output)
    DEPTH_M = "depth_m"  # float32 metres

    @property
    def is_disparity(self) -> bool:
        return self in (DepthUnit.DISPARITY_SUBPX8, DepthUnit.DISPARITY_PX)


#: dtype each unit must arrive in
UNIT_DTYPES: dict[DepthUnit, tuple[type[np.generic], ...]] = {
    DepthUnit.DISPARITY_SUBPX8: (np.uint16,),
    DepthUnit.DISPARITY_PX: (np.float32, np.float64),
    DepthUnit.DEPTH_MM: (np.uint16,),
    DepthUnit.DEPTH_M: (np.float32, np.float64),
}


@dataclass(frozen=True)
class CameraCalibration:
    """Rectified pinhole model of the reference (left) camera at one frame size.

    :ivar fx_px, fy_px: focal lengths in pixels.
    :ivar cx_px, cy_px: principal point in pixels.
    :ivar baseline_m: distance between the rectified optical centres.
    :ivar width_px, height_px: the frame size these numbers belong to.
    :ivar source: where the numbers came from (file, device, fallback).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    baseline_m: float
    width_px: int
    height_px: int
    source: str = ""

    def problems(self) -> list[str]:
        """What is wrong with these numbers (empty when usable)."""
        out = []
        for name in ("fx_px", "fy_px", "cx_px", "cy_px", "baseline_m"):
            v = getattr(self, name)
            if not math.isfinite(v):
                out.append(f"{name} is not finite")
        if not (self.fx_px > 0 and self.fy_px > 0):
            out.append("focal lengths must be positive")
        if not self.baseline_m > 0:
            out.append("baseline must be positive")
        if self.width_px <= 0 or self.height_px <= 0:
            out.append("frame size must be positive")
        return out

    def scaled(self, width_px: int, height_px: int) -> CameraCalibration:
        """The same camera at another resolution (pure scaling, same aspect)."""
        sx = width_px / self.width_px
        sy = height_px / self.height_px
        return CameraCalibration(
            fx_px=self.fx_px * sx,
            fy_px=self.fy_px * sy,
            cx_px=(self.cx_px + 0.5) * sx - 0.5,
            cy_px=(self.cy_px + 0.5) * sy - 0.5,
            baseline_m=self.baseline_m,
            width_px=width_px,
            height_px=height_px,
            source=f"{self.source} scaled to {width_px}x{height_px}",
        )


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One disparity or depth image.

    :ivar data: H x W array, read-only; invalid pixels are 0 (integer units)
        or non-positive / non-finite (float units).
    :ivar unit: what the values mean.
    :ivar t_rx_ns: host monotonic time of reception.
    :ivar t_capture_ns: capture time on the host's monotonic clock, when the
        device provides one (depthai does), else None.
    """

    data: npt.NDArray[Any]
    unit: DepthUnit
    t_rx_ns: int
    seq: int
    t_capture_ns: int | None = None


@dataclass(frozen=True)
class GnssFix:
    """One position solution, merged from the sentences of one epoch.

    Angles in degrees (course and heading clockwise from true north), speeds
    in m/s, sigmas in metres (1 sigma, from GST). Fields a receiver did not
    send are None.

    :ivar quality: GGA fix quality 0-8 (1 GPS, 2 DGPS, 4 RTK fixed, 5 RTK float).
    :ivar age_s: age of differential corrections.
    :ivar roll_deg: from a dual-antenna receiver (Trimble ``PTNL,AVR``), right side
        down positive.
    """

    t_rx_ns: int
    seq: int
    time_utc: str | None
    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None
    quality: int
    satellites: int | None
    hdop: float | None
    age_s: float | None
    speed_mps: float | None
    course_deg: float | None
    heading_deg: float | None
    sigma_lat_m: float | None
    sigma_lon_m: float | None
    sigma_alt_m: float | None
    talker: str = ""
    roll_deg: float | None = None  # dual antenna (PTNL,AVR), right side down positive
    #: epochs before this one whose final word was not RTK fixed (the reader's count):
    #: a consumer reading only the newest fix sees, by its growth, the ones between
    not_fixed_epochs: int = 0

    @property
    def has_position(self) -> bool:
        return self.lat_deg is not None and self.lon_deg is not None and self.quality > 0


class CorrectionState(enum.Enum):
    """Where the RTK correction stream (NTRIP client or simulated source) is."""

    OFF = "off"  # none configured: the receiver gets its corrections some other way
    CONNECTING = "connecting"  # opening the connection, sending the request
    STREAMING = "streaming"  # RTCM3 frames arrive and are written to the receiver
    STALLED = "stalled"  # connected, but nothing came for longer than the timeout
    BACKOFF = "backoff"  # waiting to reconnect after a lost or failed connection
    REFUSED = "refused"  # login or mountpoint refused: no retries until the config changes
    UNKNOWN = "unknown"  # the driver could not say (its status read failed): not trusted


@dataclass(frozen=True)
class CorrectionStatus:
    """The correction stream at ``t_ns`` (host monotonic clock), for the status line,
    the recording and the step.

    :ivar age_s: since the last RTCM3 *observation* frame (legacy 1001-1004/1009-1012
        or MSM 1071-1137, :data:`drivers.ntrip.OBSERVATION_TYPES`) was written to the
        receiver, s (``inf`` before the first): station, antenna, bias and text
        messages are forwarded but do not make it young.
    :ivar bytes_per_s: RTCM3 bytes forwarded per second over the last few seconds.
    :ivar frames: RTCM3 frames forwarded since the start.
    :ivar reconnects: connections made after the first one.
    :ivar message: the last error or refusal, for the operator (never a password).
    """

    t_ns: int
    state: CorrectionState
    age_s: float
    bytes_per_s: float
    frames: int = 0
    reconnects: int = 0
    message: str = ""


def all_finite(*values: float | None) -> bool:
    """Every value given is finite or None (absent): the check at every boundary
    where a number from outside enters."""
    return all(v is None or math.isfinite(v) for v in values)


class VcuState(enum.IntEnum):
    """State of the steering VCU (low bits of its status word)."""

    BOOT = 0
    READY = 1
    ENGAGED = 2
    FAULT = 3
    OFFLINE = 4  # host-side: no heartbeat
    NOT_READY = 5  # alive, but its steering is not armed or is locked out (ISOBUS)


class Direction(enum.IntEnum):
    """The direction of travel the machine's own selector reports (shuttle lever)."""

    UNKNOWN = 0
    FORWARD = 1
    REVERSE = -1


@dataclass(frozen=True)
class VcuStatus:
    """What the VCU reports, plus the host's view of its liveness.

    :ivar actual_angle_deg: wheel angle, left positive.
    :ivar pwm_duty_pct: signed valve duty, positive steers left.
    :ivar heartbeat_age_s: time since the VCU's last heartbeat when read.
    :ivar override: the operator is steering (torque or angle disagreement).
    :ivar engage_switch: the operator's engage button is pressed (None: not known,
        e.g. before the VCU's first status report).
    :ivar echo_seq: the last command counter the VCU accepted (None: none yet,
        or a VCU that does not report it).
    :ivar host_alive: the VCU's own verdict on this host (heartbeat and commands
        within its timeouts).
    :ivar direction: the direction selector the VCU reads.
    :ivar foreign_commands: command frames from another node heard on the bus since
        the last status.
    :ivar exit_code: an ISOBUS steering controller's exit reason code (0: none; the
        table is ``firmware_bridge/isobus.py``).
    :ivar limit_status: an ISOBUS steering controller's guidance limit status (0: none).
    :ivar machine_speed_mps: the tractor's own speed (machine selected or wheel-based),
        negative reversing; None: not reported (GNSS speed is used).
    """

    t_rx_ns: int
    seq: int
    state: VcuState
    actual_angle_deg: float
    was_raw_counts: int
    pwm_duty_pct: float
    fault_code: int
    heartbeat_age_s: float
    valve_ready: bool = True
    override: bool = False
    engage_switch: bool | None = None
    emcy_code: int = 0
    echo_seq: int | None = None
    host_alive: bool = False
    direction: Direction = Direction.UNKNOWN
    foreign_commands: int = 0
    exit_code: int = 0
    limit_status: int = 0
    machine_speed_mps: float | None = None
    #: faults of the link's integrity (code, message), latched by the driver: a
    #: stranger posing as the controller, a lost claim (an immediate disable)
    integrity: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True)
class WheelAngle:
    """Wheel-angle sensor reading, angle left positive."""

    t_rx_ns: int
    seq: int
    angle_deg: float
    raw_counts: int
    valid: bool


@dataclass(frozen=True)
class SteeringCommand:
    """What the host asks of the VCU on one tick.

    :ivar engage: request engaged (True) or disengaged with the valve neutral.
    :ivar target_angle_deg: wheel angle, left positive.
    :ivar seq: rolling counter 0-255, one step per tick; a frozen counter
        means a hung host.
    :ivar fault_reset: the operator acknowledged a fault: the VCU may leave FAULT.
    """

    engage: bool
    target_angle_deg: float
    seq: int
    fault_reset: bool = False
