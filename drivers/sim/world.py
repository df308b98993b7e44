"""The simulated world: field, vehicle, steering (VCU firmware on the plant),
stereo camera, RTK receiver and the fault timeline, on one simulated clock.

Order within each 10 ms step: the VCU's inner loop moves the steering, then
the vehicle moves with the resulting wheel angle. The receiver emits at
10 Hz, the camera captures at its rate, the service ticks at 5 Hz; all on
the clock, so a run is a deterministic function of its seed.
"""

from __future__ import annotations

import bisect
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.geodesy import TangentPlane
from drivers.samples import CameraCalibration
from drivers.settings import Antenna, CanopenVcuSettings, IsobusVcuSettings, Mount, WasCalibration
from drivers.sim.clock import SimClock
from drivers.sim.field import FieldSpec, field_for
from drivers.sim.gnss import SimGnss
from drivers.sim.matched import CAMERA_MODELS, SCENES, MatchedCamera, MatcherSettings
from drivers.sim.plant import SteeringPlant
from drivers.sim.render import Pose, StereoRenderer
from drivers.sim.tecu import SimulatedTecu, tecu_params
from drivers.sim.vcu import SENSOR_OFFSET_COUNTS, SimulatedVcu, plant_for
from drivers.sim.vehicle import Vehicle, VehicleGeometry

PHYSICS_HZ = 100
FIELD_ORIGIN = (41.5749, -93.7506, 280.0)  # the tangent plane of every simulated field


@dataclass
class WorldFaults:
    camera_lost: bool = False
    camera_frozen: bool = False
    bad_command: bool = False
    overrun_s: float = 0.0
    speed_override_mps: float | None = None
    #: camera_shift with ramp: the camera creeps sideways at this rate (m/s) since then
    camera_creep: tuple[float, int] | None = None
    log: list[tuple[float, str, str]] = field(default_factory=list)  # (t_s, kind, on/off)


@dataclass
class Truth:
    """What really happened, sampled at the physics rate."""

    t_ns: list[int] = field(default_factory=list)
    x: list[float] = field(default_factory=list)
    y: list[float] = field(default_factory=list)
    yaw: list[float] = field(default_factory=list)
    odo: list[float] = field(default_factory=list)
    wheel_deg: list[float] = field(default_factory=list)

    def wheels(self, geo: VehicleGeometry) -> np.ndarray:
        """(n, 8): world x, y of the front-left, front-right, rear-left, rear-right tyres."""
        x, y, yaw = np.array(self.x), np.array(self.y), np.array(self.yaw)
        c, s = np.cos(yaw), np.sin(yaw)
        h = geo.track_width_m / 2
        out = []
        for ax, ay in ((geo.front_axle_x_m, h), (geo.front_axle_x_m, -h),
                       (geo.rear_axle_x_m, h), (geo.rear_axle_x_m, -h)):
            out += [x + c * ax - s * ay, y + s * ax + c * ay]
        return np.column_stack(out)


@dataclass(frozen=True)
class WorldSpec:
    field: FieldSpec
    seed: int
    speed_mps: float
    distance_m: float
    start_offset_m: float
    start_heading_deg: float
    accel_mps2: float
    render_scale: int
    camera_noise_px: float
    render_blocks: str
    gnss_rtk_sigma_m: float
    gnss_dual_antenna: bool
    slip_per_roll: float
    start_ns: int
    pose_at_s: float = 0.0  # the start offset and heading hold this long after the start
    #: (roll, tilt, pan) in degrees: the simulated camera sits at the machine's
    #: mount plus this, while perception keeps the machine's mount
    camera_mount_error_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gnss_correction_timeout_s: float = 5.0  # the receiver's RTK fixed without corrections
    renderer: str = "wavefront"  # drivers.sim.render.RENDERERS
    camera_model: str = "geometric"  # drivers.sim.matched.CAMERA_MODELS
    camera_scene: str = "noon"  # drivers.sim.matched.SCENES (the matched camera's)
    #: the matched camera's StereoDepth settings
    matcher: MatcherSettings = dataclasses.field(default_factory=MatcherSettings)
    #: the hidden valve (drivers.sim.plant.PlantParams fields: dead_time_s, deadband_pct,
    #: rate_scale_left, rate_scale_right); empty: the plant's defaults
    valve: tuple[tuple[str, float], ...] = ()
    #: the potentiometer reads this much more (deg of the machine's calibration, left
    #: positive) with the wheels straight than the calibration says
    was_zero_error_deg: float = 0.0


def true_mount(mount: Mount, error_deg: tuple[float, float, float]) -> Mount:
    """Where the camera really is: ``mount`` with (roll, tilt, pan) errors added (deg)."""
    roll, tilt, pan = error_deg
    if roll == 0.0 and tilt == 0.0 and pan == 0.0:
        return mount
    return dataclasses.replace(mount, roll_deg=mount.roll_deg + roll,
                               tilt_deg=mount.tilt_deg + tilt, pan_deg=mount.pan_deg + pan)


class World:
    def __init__(self, spec: WorldSpec, clock: SimClock, vehicle_cfg: Any,
                 vcu_settings: CanopenVcuSettings | IsobusVcuSettings,
                 cal: CameraCalibration, mount: Mount,
                 antenna: Antenna, min_disparity_px: float,
                 was_calibration: WasCalibration | None = None) -> None:
        self.spec = spec
        self.clock = clock
        self.t0_ns = clock.now_ns
        self.field = field_for(spec.field, spec.seed)
        v = vehicle_cfg
        self.geometry = VehicleGeometry(
            wheelbase_m=v.wheelbase_m, fixed_axle_x_m=v.fixed_axle_x_m,
            steered_front=v.steered_axle == "front", track_width_m=v.track_width_m,
            front_axle_x_m=v.front_axle_x_m, rear_axle_x_m=v.rear_axle_x_m)
        self.tyre_width_m = v.tyre_width_m
        # the pose at pose_at_s (the operator's engage), reached driving straight
        ahead = spec.speed_mps * spec.pose_at_s
        x0, y0, path_yaw = self.field.path.point(ahead)
        nx, ny = -math.sin(path_yaw), math.cos(path_yaw)
        yaw = path_yaw + math.radians(spec.start_heading_deg)
        self.vehicle = Vehicle(self.geometry,
                               x0 + nx * spec.start_offset_m - ahead * math.cos(yaw),
                               y0 + ny * spec.start_offset_m - ahead * math.sin(yaw), yaw,
                               spec.slip_per_roll)
        self.vehicle._attitude(self.field)
        self.vehicle.speed_mps = spec.speed_mps  # already rolling at the start
        over = {} if was_calibration is None or spec.was_zero_error_deg == 0.0 else {
            "zero_counts": was_calibration.zero_counts + SENSOR_OFFSET_COUNTS
            + spec.was_zero_error_deg * was_calibration.counts_per_deg}
        self.plant: SteeringPlant = plant_for(v.max_wheel_angle_deg, v.max_wheel_rate_deg_s,
                                              spec.seed, was_calibration, **over,
                                              **dict(spec.valve))
        # the steering: our VCU firmware on the valve model, or a steer-ready tractor's
        # own controller (ISOBUS); the physics reads the wheel angle from ``steering``
        self.vcu: SimulatedVcu | SimulatedTecu
        self.tecu: SimulatedTecu | None = None
        if isinstance(vcu_settings, IsobusVcuSettings):
            self.tecu = SimulatedTecu(clock, vcu_settings, tecu_params(v))
            self.tecu.set_speed(spec.speed_mps)
            self.vcu = self.tecu
            self.steering: SteeringPlant | SimulatedTecu = self.tecu
        else:
            self.vcu = SimulatedVcu(clock, vcu_settings, self.plant)
            self.steering = self.plant
        self.camera_mount = true_mount(mount, spec.camera_mount_error_deg)
        self.renderer = StereoRenderer(cal, self.camera_mount, noise_px=spec.camera_noise_px,
                                       min_disparity_px=min_disparity_px, seed=spec.seed,
                                       render_scale=spec.render_scale,
                                       renderer=spec.renderer, blocks=spec.render_blocks)
        self._mount_t = self.renderer.t_mount.copy()  # camera_shift moves it from here
        if spec.camera_model not in CAMERA_MODELS:
            raise ValueError(f"camera model must be one of {', '.join(CAMERA_MODELS)}")
        self.matched: MatchedCamera | None = None
        if spec.camera_model == "matched":
            self.matched = MatchedCamera(self.renderer, spec.matcher, SCENES[spec.camera_scene],
                                         seed=spec.seed)
        self.plane = TangentPlane(*FIELD_ORIGIN)
        self.gnss = SimGnss(clock, self.plane, antenna, self.pose_speed_at, spec.seed,
                            spec.gnss_rtk_sigma_m, spec.gnss_dual_antenna,
                            correction_timeout_s=spec.gnss_correction_timeout_s)
        self.faults = WorldFaults()
        self.truth = Truth()
        self._hist_t: list[int] = []
        #: (x, y, z, yaw, roll, pitch, speed): the Pose's fields and the speed (a Pose is
        #: made only when one is asked for, at the sensors' rates)
        self._hist: list[tuple[float, float, float, float, float, float, float]] = []
        self.speed_mps = spec.speed_mps
        self.camera: Any = None
        self.gnss_driver: Any = None
        self.finished = False
        self.dt_s = 1.0 / PHYSICS_HZ
        self._record(clock.now_ns)
        clock.every(self.dt_s, self._physics, "physics", phase_s=self.dt_s / 2 + 1e-6)

    # ----------------------------------------------------------------- wiring

    def attach_camera(self, cam: Any) -> None:
        self.camera = cam

    def attach_gnss_driver(self, drv: Any, direct: bool = False) -> None:
        """Make every write wait until the production driver has parsed it, and let the
        driver report the simulated correction link. ``direct``: the driver has no port
        (``drivers.gnss_serial.FED_EXTRA``); the receiver's bytes go straight to its
        parser, stamped with the simulated time, and are lost while it is closed, as on
        a line nobody reads."""
        self.gnss_driver = drv
        drv.correction_source = self.gnss.link
        if direct:
            clock = self.clock

            def feed(data: bytes) -> None:
                if drv.is_open:
                    drv.feed(data, clock.now_ns)

            self.gnss.sink = feed
            return

        def sync(total: int) -> None:
            if not drv.is_open:
                return
            if not drv.wait_consumed(total, timeout_s=2.0):
                raise RuntimeError("the GNSS driver did not read the simulated receiver")

        self.gnss.sync = sync

    def close(self) -> None:
        self.gnss.close()
        self.vcu.close()

    # ----------------------------------------------------------------- physics

    def _physics(self, now_ns: int) -> None:
        if self.finished:
            return
        faults, spec, v, dt = self.faults, self.spec, self.vehicle, self.dt_s
        if faults.camera_creep is not None:
            rate, since = faults.camera_creep
            self.renderer.t_mount = self._mount_t + np.array(
                [0.0, rate * (now_ns - since) / 1e9, 0.0])
        override = faults.speed_override_mps
        target = override if override is not None else spec.speed_mps
        dv = spec.accel_mps2 * dt
        # the speed's change limited to +-dv: max(-dv, min(dv, change)), as comparisons
        change = target - v.speed_mps
        if not change < dv:
            change = dv
        if not change > -dv:
            change = -dv
        speed = v.speed_mps + change
        v.step(dt, self.steering.angle_deg, speed, self.field)
        if self.tecu is not None:
            self.tecu.set_speed(speed)
        self._record(now_ns)
        if v.odometer_m >= spec.distance_m:
            self.finished = True

    def _record(self, now_ns: int) -> None:
        v = self.vehicle
        x, y = v.reference()  # the pose's position (Vehicle.pose)
        yaw = v.yaw
        hist_t = self._hist_t
        hist_t.append(now_ns)
        self._hist.append((x, y, v.z, yaw, v.roll, v.pitch, v.speed_mps))
        if len(hist_t) > 2000:  # 20 s of history is plenty for latency and GNSS
            del hist_t[:1000]
            del self._hist[:1000]
        t = self.truth
        t.t_ns.append(now_ns)
        t.x.append(x)
        t.y.append(y)
        t.yaw.append(yaw)
        t.odo.append(v.odometer_m)
        t.wheel_deg.append(self.steering.angle_deg)

    def pose_speed_at(self, t_ns: int) -> tuple[Pose, float]:
        """The vehicle's pose (interpolated) and speed at ``t_ns``."""
        k = bisect.bisect_right(self._hist_t, t_ns)
        if k <= 0:
            h = self._hist[0]
            return Pose(*h[:6]), h[6]
        if k >= len(self._hist_t):
            h = self._hist[-1]
            return Pose(*h[:6]), h[6]
        t0, t1 = self._hist_t[k - 1], self._hist_t[k]
        a = (t_ns - t0) / (t1 - t0) if t1 > t0 else 0.0
        x0, y0, z0, yaw0, roll0, pitch0, s0 = self._hist[k - 1]
        x1, y1, z1, yaw1, roll1, pitch1, s1 = self._hist[k]
        # each u + a * (w - u), written out (a nested function's seven calls cost more)
        return (Pose(x0 + a * (x1 - x0), y0 + a * (y1 - y0), z0 + a * (z1 - z0),
                     yaw0 + a * (yaw1 - yaw0), roll0 + a * (roll1 - roll0),
                     pitch0 + a * (pitch1 - pitch0)),
                s0 + a * (s1 - s0))

    def render(self, t_capture_ns: int, frame_index: int) -> np.ndarray:
        pose, _ = self.pose_speed_at(t_capture_ns)
        if self.matched is not None:
            return self.matched.render(self.field, pose, frame_index)
        return self.renderer.render(self.field, pose, frame_index)

    # ----------------------------------------------------------------- faults

    def apply_fault(self, kind: str, on: bool, f: Any) -> None:
        """Start (``on``) or end one fault of the scenario's timeline."""
        self.faults.log.append(((self.clock.now_ns - self.t0_ns) / 1e9, kind,
                                "on" if on else "off"))
        g = self.gnss.fault
        # (getattr: tests apply faults to a stand-in world that has no steering of its own)
        if getattr(self, "tecu", None) is not None and self._apply_tecu_fault(kind, on, f):
            return
        if kind == "camera_loss":
            self.faults.camera_lost = on
        elif kind == "camera_freeze":
            self.faults.camera_frozen = on
        elif kind == "camera_shift":
            # the camera knocked sideways on its bracket (ramp: creeping at value m/s):
            # it sees the rows moved
            r = self.renderer
            if on:
                if f.ramp:
                    self.faults.camera_creep = (f.value, self.clock.now_ns)
                else:
                    r.t_mount = r.t_mount + np.array([0.0, f.value, 0.0])
            else:
                r.t_mount = self._mount_t
                self.faults.camera_creep = None
        elif kind == "rtk_float":
            g.quality = 5 if on else None
        elif kind == "rtk_loss":
            g.quality = 1 if on else None
        elif kind == "rtk_age":
            g.corrections_lost_ns = self.clock.now_ns if on else None
        elif kind == "ntrip_outage":
            self.gnss.link.set_outage(on, self.clock.now_ns)
        elif kind == "nmea_garbage":
            g.garbage = on
        elif kind == "gnss_silence":
            g.silent = on
        elif kind == "position_jump":
            g.jump_m = f.jump_m if on else 0.0
        elif kind == "vcu_loss":
            if on:
                self.vcu.crash()
        elif kind == "vcu_reboot":
            if on:
                self.vcu.reboot()
        elif kind == "loop_overrun":
            if on:  # the next tick hangs this long (once)
                self.faults.overrun_s = f.delay_s
        elif kind == "was_stuck":
            if on:
                self.plant.freeze_sensor()
            else:
                self.plant.was_frozen_counts = None
        elif kind == "was_open":
            self.plant.was_open = on
        elif kind == "operator_override":
            self.plant.torque_nm = 5.0 if on else 0.0
        elif kind == "overspeed":
            self.faults.speed_override_mps = (f.value or 6.0) if on else None
        elif kind == "reverse":
            self.faults.speed_override_mps = -(f.value or 0.5) if on else None
            self.plant.direction = "reverse" if on else "forward"  # the shuttle lever too
        elif kind == "bad_command":
            self.faults.bad_command = on
        elif kind == "stranger_engage" and on:
            self.vcu.stranger_frame(engage=True, target_deg=f.value or 20.0)
        elif kind == "switch_held":
            self.plant.switch_pressed = on
        elif kind == "clock_jump" and on:
            # the wall clock and the receiver's UTC jump; nothing may use them to steer
            self.gnss.t0_ns -= int((f.value or 3600.0) * 1e9)

    def _apply_tecu_fault(self, kind: str, on: bool, f: Any) -> bool:
        """The faults that reach a steer-ready tractor's controller differently from
        the VCU's; False: not one of them (the common handling applies)."""
        tecu = self.tecu
        assert tecu is not None
        t = tecu.tecu
        if kind == "tecu_exit":  # the controller exits with this reason code
            t.forced_exit = int(f.value) if on else None
        elif kind == "tecu_disarm":  # the operator switches the tractor's auto-steer off
            t.armed = not on
        elif kind == "operator_override":
            t.override = on
        elif kind == "switch_held":
            t.switch_pressed = on
        elif kind == "reverse":
            self.faults.speed_override_mps = -(f.value or 0.5) if on else None
        elif kind == "second_claimant" and on:
            tecu.stranger_claim()
        elif kind == "stranger_engage" and on:
            tecu.stranger_frame(engage=True, target_deg=f.value or 20.0)
        elif kind == "tecu_no_follow":
            t.broken = "frozen" if on else None
        elif kind == "tecu_wrong_sign":
            t.broken = "wrong_sign" if on else None
        elif kind == "tecu_speed_capped":
            t.broken = "capped_speed" if on else None
        elif kind == "tecu_impostor" and on:
            tecu.impostor_machine_info()
        else:
            # no wheel-angle sensor of ours to break (the tractor's own): was_* do nothing
            return kind in ("was_stuck", "was_open")
        return True
