"""Mock backends: fixed or scripted samples, no hardware, no world.

They are full backends, built by the same registry as the real drivers, and
timed by the injected clock: a mock camera "delivers" a frame every
``1 / rate_hz`` seconds of clock time, a mock VCU moves its wheel toward the
target with a first-order lag. Tests script faults through their methods.
"""

from __future__ import annotations

import itertools
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from drivers import calibration as calib
from drivers import geometry
from drivers.base import GnssReceiver, SteeringVCU, StereoCamera, WheelAngleSensor
from drivers.clock import Clock
from drivers.errors import DriverConnectError, DriverTimeoutError
from drivers.nmea import NmeaReader
from drivers.samples import (
    CameraCalibration,
    DepthFrame,
    DepthUnit,
    Direction,
    GnssFix,
    SteeringCommand,
    VcuState,
    VcuStatus,
    WheelAngle,
)
from drivers.settings import (
    MockCameraSettings,
    MockGnssSettings,
    MockVcuSettings,
    MockWasSettings,
)

SUBPX = 8.0  # OAK-D subpixel disparity: 3 fractional bits


def _period_ns(rate_hz: float) -> int:
    return int(round(1e9 / rate_hz))


class _Paced:
    """Sample index from clock time: sample k is delivered at t0 + k * period."""

    def __init__(self, clock: Clock, rate_hz: float) -> None:
        self.clock = clock
        self.period_ns = _period_ns(rate_hz)
        self.t0_ns = clock.monotonic_ns()

    def index(self) -> tuple[int, int]:
        """(index of the newest delivered sample, its delivery time)."""
        k = (self.clock.monotonic_ns() - self.t0_ns) // self.period_ns
        return k, self.t0_ns + k * self.period_ns


class MockCamera(StereoCamera):
    """Plays ``.npy`` frames in a loop, or a flat ground seen through the mount.

    ``fail_next`` (tests): raise this exception from the next read.
    ``frozen``: keep delivering the same frame stamp (a stuck device).
    """

    settings: MockCameraSettings

    def __init__(self, settings: MockCameraSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._frames: list[npt.NDArray[np.generic]] = []
        self._pace: _Paced | None = None
        self.fail_next: Exception | None = None
        self.frozen = False
        self.override: DepthFrame | None = None

    def _read_calibration(self) -> CameraCalibration:
        s = self.settings
        return calib.resolve(s.calibration, s.width_px, s.height_px)

    def _open(self) -> None:
        s = self.settings
        unit = DepthUnit(s.unit)
        for p in s.frames:
            try:
                a = np.load(Path(p), allow_pickle=False)
            except (OSError, ValueError) as exc:
                raise DriverConnectError(f"mock camera: cannot load {p}: {exc}") from exc
            self._frames.append(a)
        if not self._frames:
            self._frames.append(self._flat_ground(unit))
        self._pace = _Paced(self.clock, s.rate_hz)

    def _flat_ground(self, unit: DepthUnit) -> npt.NDArray[np.generic]:
        cal = self.calibration()
        z = geometry.flat_ground_depth(cal, self.settings.mount)
        with np.errstate(divide="ignore"):
            d = np.where(np.isfinite(z), cal.fx_px * cal.baseline_m / z, 0.0)
        if unit is DepthUnit.DISPARITY_SUBPX8:
            return np.round(d * SUBPX).astype(np.uint16)
        if unit is DepthUnit.DISPARITY_PX:
            return d.astype(np.float32)
        if unit is DepthUnit.DEPTH_MM:
            return np.where(np.isfinite(z), np.round(z * 1000), 0).astype(np.uint16)
        return np.where(np.isfinite(z), z, 0).astype(np.float32)

    def _latest(self) -> DepthFrame | None:
        if self.fail_next is not None:
            exc, self.fail_next = self.fail_next, None
            raise exc
        if self.override is not None:
            return self.override
        assert self._pace is not None
        k, t = self._pace.index()
        if self.frozen:
            k, t = 0, self._pace.t0_ns
        data = self._frames[k % len(self._frames)]
        return DepthFrame(data=data, unit=DepthUnit(self.settings.unit), t_rx_ns=t, seq=k,
                          t_capture_ns=t)


class MockGnss(GnssReceiver):
    """A fixed fix at ``rate_hz``, or an NMEA log played line by line through
    the production parser (one epoch per period)."""

    settings: MockGnssSettings

    def __init__(self, settings: MockGnssSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self._fixes: list[GnssFix] = []
        self._pace: _Paced | None = None
        self.silent = False

    def _open(self) -> None:
        s = self.settings
        if s.nmea_file is not None:
            reader = NmeaReader()
            try:
                data = Path(s.nmea_file).read_bytes()
            except OSError as exc:
                raise DriverConnectError(f"mock gnss: {exc}") from exc
            self._fixes = [f for f in reader.feed(data, 0) + reader.finish() if f.has_position]
            self.counters.update(reader.counters)
            if not self._fixes:
                raise DriverConnectError(f"mock gnss: no fix with a position in {s.nmea_file}")
        else:
            self._fixes = [GnssFix(
                t_rx_ns=0, seq=0, time_utc=None, lat_deg=s.lat_deg, lon_deg=s.lon_deg,
                alt_m=300.0, quality=4, satellites=20, hdop=0.6, age_s=1.0, speed_mps=0.0,
                course_deg=None, heading_deg=None, sigma_lat_m=0.01, sigma_lon_m=0.01,
                sigma_alt_m=0.02, talker="GN")]
        self._pace = _Paced(self.clock, s.rate_hz)

    def _latest(self) -> GnssFix | None:
        assert self._pace is not None
        if self.silent:
            return None
        k, t = self._pace.index()
        base = self._fixes[k % len(self._fixes)]
        from dataclasses import replace

        return replace(base, t_rx_ns=t, seq=k)


class MockVcu(SteeringVCU):
    """A VCU that follows the commanded angle with a first-order lag.

    State machine as the real contract: READY after open; ENGAGED on an
    engage edge while not faulted and not overridden; any disengage command
    returns to READY; a fault (``inject_fault``) latches FAULT until a fault
    reset edge after the fault is cleared (to READY). It echoes the counter of
    the last command and reports the host alive once commands and heartbeats
    arrive. ``dead`` stops the heartbeat; ``direction`` is the selector it reads.
    """

    settings: MockVcuSettings

    def __init__(self, settings: MockVcuSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self.state = VcuState.BOOT
        self.angle_deg = 0.0
        self.target_deg = 0.0
        self.fault_code = 0
        self.fault_active = False
        self.dead = False
        self.override = False
        self.engage_switch = False
        self.sent: list[SteeringCommand] = []
        self.heartbeats = 0
        self._t_ns = 0
        self._last_hb_ns = 0
        self._was_engage = False
        self._was_reset = False
        self._seq = itertools.count()
        self.echo_seq: int | None = None
        self.direction = Direction.FORWARD

    def _open(self) -> None:
        self._t_ns = self.clock.monotonic_ns()
        self._last_hb_ns = self._t_ns
        self.state = VcuState.READY

    def _advance(self) -> None:
        now = self.clock.monotonic_ns()
        dt = max(0.0, (now - self._t_ns) / 1e9)
        self._t_ns = now
        if not self.dead:
            self._last_hb_ns = now
        if self.state is VcuState.ENGAGED:
            a = 1.0 - np.exp(-dt / self.settings.angle_time_constant_s)
            self.angle_deg += float(a) * (self.target_deg - self.angle_deg)

    def inject_fault(self, code: int) -> None:
        self._advance()
        self.fault_code, self.fault_active, self.state = code, True, VcuState.FAULT

    def clear_fault(self) -> None:
        self.fault_active = False

    def _send(self, cmd: SteeringCommand) -> None:
        if self.dead:
            raise DriverTimeoutError("mock vcu: no answer")
        self._advance()
        self.sent.append(cmd)
        rising = cmd.engage and not self._was_engage
        reset = cmd.fault_reset and not self._was_reset
        self._was_engage, self._was_reset = cmd.engage, cmd.fault_reset
        self.echo_seq = cmd.seq
        if self.state is VcuState.FAULT:
            if reset and not self.fault_active:
                self.state, self.fault_code = VcuState.READY, 0
        elif cmd.engage and self.state is VcuState.READY and rising and not self.override:
            self.state = VcuState.ENGAGED
        elif not cmd.engage and self.state is VcuState.ENGAGED:
            self.state = VcuState.READY
        if self.override and self.state is VcuState.ENGAGED:
            self.state = VcuState.READY
        self.target_deg = cmd.target_angle_deg if self.state is VcuState.ENGAGED else 0.0

    def _send_heartbeat(self) -> None:
        self.heartbeats += 1

    def _status(self) -> VcuStatus | None:
        self._advance()
        age = (self._t_ns - self._last_hb_ns) / 1e9
        return VcuStatus(
            t_rx_ns=self._last_hb_ns, seq=next(self._seq),
            state=VcuState.OFFLINE if self.dead else self.state,
            actual_angle_deg=self.angle_deg, was_raw_counts=int(2048 + 20 * self.angle_deg),
            pwm_duty_pct=0.0, fault_code=self.fault_code, heartbeat_age_s=age,
            override=self.override, engage_switch=self.engage_switch,
            echo_seq=self.echo_seq, host_alive=self.echo_seq is not None and self.heartbeats > 0,
            direction=self.direction,
        )


class MockWheelAngle(WheelAngleSensor):
    """The mock VCU's wheel angle when there is one, else a fixed angle."""

    settings: MockWasSettings

    def _open(self) -> None:
        self._seq = itertools.count()

    def _latest(self) -> WheelAngle | None:
        vcu = getattr(self.context, "vcu", None)
        angle = vcu.angle_deg if isinstance(vcu, MockVcu) else self.settings.angle_deg
        c = self.settings.calibration
        counts = int(round(c.zero_counts + c.counts_per_deg * angle))
        return WheelAngle(t_rx_ns=self.clock.monotonic_ns(), seq=next(self._seq),
                          angle_deg=angle, raw_counts=counts,
                          valid=c.min_counts <= counts <= c.max_counts)
