"""Closed-loop runs on the simulated field: the real service, drivers and
pipeline, with the hardware replaced by the simulated world.

The machine file's devices are swapped: the camera for the simulated one,
the GNSS receiver for the production NMEA driver on the simulated
receiver's pty, the VCU for the production CANopen driver on an in-process
bus to the simulated firmware, the wheel angle for the VCU's report.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from drivers import calibration as calib
from drivers.clock import NS_PER_S
from drivers.gnss_serial import FED_EXTRA
from drivers.registry import DriverContext
from drivers.samples import CameraCalibration
from drivers.settings import (
    Antenna,
    CanBus,
    CanopenVcuSettings,
    IsobusVcuSettings,
    NmeaSerialGnssSettings,
    SimCameraSettings,
    VcuGains,
    VcuWasSettings,
)
from drivers.sim.clock import SimClock
from drivers.sim.field import FieldSpec, PathSpec, Plants
from drivers.sim.gnss import CORRECTION_AGE_BASE_S
from drivers.sim.matched import MatcherSettings
from drivers.sim.vcu import SimulatedVcu
from drivers.sim.world import World, WorldSpec
from pipeline.app import build_devices, build_guide
from pipeline.config.machine import GeoPoint, LineConfig, MachineConfig, RecordingConfig
from pipeline.config.scenario import Scenario, load_scenario, render_blocks, render_scale
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.guidance.guides import saved_line_names, saved_lines_of
from pipeline.guidance.lines import write_path_csv
from pipeline.guidance.record import PathRecorder
from pipeline.notify import Notifier
from pipeline.perception.detector import build_detector
from pipeline.recording.recorder import Recorder
from pipeline.safety import SupervisorState
from pipeline.service import Service
from pipeline.step import Inputs, Outputs, Pipeline

log = logging.getLogger("rowpilot.sim")

SETTLE_M = 5.0  # errors are counted from this far after the start
TRUTH_SAMPLE_HZ = 10  # lateral error sampled like an RTK logger (001)
STEM_RADIUS_M = 0.01
END_MARGIN_S = 5.0
PLANTED_SPACING_M = 0.5  # the planter's recorded track: a point every this many metres
#: the simulated VCU's gains for a machine file without a VCU of its own (a mock VCU
#: without gains): jd7700-soybean.yaml's
SIM_VCU_GAINS = VcuGains(kp_pct_per_deg=15.0, ki_pct_per_deg_s=3.0, min_pwm_pct=12.0,
                         max_pwm_pct=85.0, deadband_deg=0.2)


class _FaultyGuide:
    """The machine's guide, with the scenario's ``bad_command`` fault: a NaN angle."""

    def __init__(self, guide: Any, world: World) -> None:
        self.guide = guide
        self.world = world

    def initial(self) -> GuidanceMemory:
        g: GuidanceMemory = self.guide.initial()
        return g

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Any, speed: float | None,
               now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        m, est = self.guide.update(mem, inp, health, speed, now_ns, engaged)
        if self.world.faults.bad_command and est.ok:
            est = dataclasses.replace(est, target_angle_deg=float("nan"))
        return m, est

    def __getattr__(self, name: str) -> Any:
        return getattr(self.guide, name)


def sim_machine(m: MachineConfig, world: World, scen: Scenario) -> MachineConfig:
    """The machine with its devices replaced by the simulated world's."""
    c = m.camera
    s = scen.config.sim
    common = {f.name: getattr(c, f.name) for f in dataclasses.fields(c)
              if f.name in {g.name for g in dataclasses.fields(SimCameraSettings)}
              and f.name != "driver"}
    common["rate_hz"] = s.camera_rate_hz
    camera = SimCameraSettings(**{**common, "driver": "sim", "latency_s": s.camera_latency_s})
    gnss = NmeaSerialGnssSettings(driver="nmea_serial", port=world.gnss.port, baud=115200,
                                  rate_hz=10.0, max_age_s=m.gnss.max_age_s,
                                  antenna=m.gnss.antenna)
    vcu = m.vcu
    bus = CanBus(interface="virtual", channel=world.vcu.hub.channel)
    if isinstance(vcu, CanopenVcuSettings | IsobusVcuSettings):
        vcu = dataclasses.replace(vcu, bus=bus)
    else:
        vcu = CanopenVcuSettings(driver="canopen", bus=bus, rate_hz=50.0, max_age_s=0.1,
                                 limits=vcu.limits, gains=vcu.gains or SIM_VCU_GAINS)
    w = m.wheel_angle
    was = VcuWasSettings(driver="vcu", rate_hz=w.rate_hz, max_age_s=w.max_age_s,
                         calibration=w.calibration)
    return dataclasses.replace(m, camera=camera, gnss=gnss, vcu=vcu, wheel_angle=was)


def perception_first_row(m: MachineConfig, cal: CameraCalibration) -> int:
    """The first pixel row (top 0) that the machine's perception can read: its
    projection's region of interest starts there; 0 when it reads none."""
    det = build_detector(m, cal, warm=False)
    return det.proj.v0 if det.proj.v1 > det.proj.v0 else 0


def world_spec(scen: Scenario) -> WorldSpec:
    sc = scen.config
    f = sc.field
    p = f.path
    fs = FieldSpec(
        length_m=sc.drive.distance_m + 40.0, row_spacing_m=f.row_spacing_m,
        rows_each_side=f.rows_each_side, plant_height_m=f.plant_height_m,
        plant_height_sd_m=f.plant_height_sd_m, canopy_width_m=f.canopy_width_m,
        plant_spacing_m=f.plant_spacing_m, gap_fraction=f.gap_fraction,
        gap_length_m=f.gap_length_m, gaps=f.gaps_m, weeds_per_m2=f.weeds_per_m2,
        weeds_in_rows_per_m2=f.weeds_in_rows_per_m2, missing_rows=f.missing_rows,
        weed_height_m=f.weed_height_m,
        path=PathSpec(kind=p.kind, amplitude_m=p.amplitude_m, period_m=p.period_m,
                      radius_m=p.radius_m, heading_deg=p.heading_deg,
                      start_straight_m=p.start_straight_m),
        ground_roll_deg=f.ground_roll_deg, ground_pitch_deg=f.ground_pitch_deg,
        bump_height_m=f.bump_height_m, bump_length_m=f.bump_length_m, crop=f.crop,
        edge_offset_m=f.edge_offset_m, uncut_side=f.uncut_side)
    d = sc.drive
    s = sc.sim
    scale = render_scale(s.render_scale, scen.machine.camera.width_px,
                         scen.machine.camera.height_px, s.renderer)
    return WorldSpec(field=fs, seed=sc.seed, speed_mps=d.speed_mps, distance_m=d.distance_m,
                     start_offset_m=d.start_offset_m, start_heading_deg=d.start_heading_deg,
                     accel_mps2=d.accel_mps2, render_scale=scale,
                     render_blocks=render_blocks(s.render_blocks, scale, s.renderer),
                     camera_noise_px=s.camera_noise_px, gnss_rtk_sigma_m=s.gnss_rtk_sigma_m,
                     gnss_dual_antenna=s.gnss_dual_antenna,
                     gnss_correction_timeout_s=s.gnss_correction_timeout_s,
                     renderer=s.renderer, camera_model=s.camera.model,
                     camera_scene=s.camera.scene, matcher=MatcherSettings.of(scen.machine.camera),
                     slip_per_roll=s.wheel_slip_per_roll,
                     start_ns=int(s.start_s * NS_PER_S),
                     pose_at_s=(sc.operator.engage_at_s or 0.0) if d.pose_at == "engage"
                     else 0.0,
                     camera_mount_error_deg=(s.camera_mount_error.roll_deg,
                                             s.camera_mount_error.tilt_deg,
                                             s.camera_mount_error.pan_deg),
                     valve=s.valve.plant_overrides(),
                     was_zero_error_deg=s.was_zero_error_deg)


def true_antenna(scen: Scenario) -> Antenna:
    """Where the simulated antenna really is: the machine's plus ``sim.antenna_error``."""
    a, e = scen.machine.gnss.antenna, scen.config.sim.antenna_error
    if e.x_m == 0.0 and e.y_m == 0.0 and e.z_m == 0.0:
        return a
    return Antenna(x_m=a.x_m + e.x_m, y_m=a.y_m + e.y_m, z_m=a.z_m + e.z_m)


@dataclass
class TickLog:
    t_ns: list[int] = field(default_factory=list)
    state: list[str] = field(default_factory=list)
    mode: list[str] = field(default_factory=list)
    found: list[bool] = field(default_factory=list)
    target: list[float] = field(default_factory=list)
    events: list[tuple[int, str, str]] = field(default_factory=list)
    messages: list[tuple[int, str, str]] = field(default_factory=list)  # refusals' words


class SimRun:
    """One scenario, assembled and ready to run."""

    def __init__(self, scen: Scenario, realtime: bool = False, kernels: str = "auto",
                 record: Path | None = None) -> None:
        self.scen = scen
        sc = scen.config
        m = scen.machine
        m = dataclasses.replace(
            m, guidance=dataclasses.replace(m.guidance, source=sc.guidance.mode),
            control=dataclasses.replace(m.control, law=sc.guidance.law or m.control.law))
        self._tmp = tempfile.TemporaryDirectory(prefix="rowpilot-sim-")
        self.clock = SimClock(start_ns=int(sc.sim.start_s * NS_PER_S), realtime=realtime)
        cam = m.camera
        self.cal = calib.resolve(cam.calibration, cam.width_px, cam.height_px)
        vcu_settings: CanopenVcuSettings | IsobusVcuSettings
        if isinstance(m.vcu, CanopenVcuSettings | IsobusVcuSettings):
            vcu_settings = m.vcu
        else:
            vcu_settings = CanopenVcuSettings(
                driver="canopen", bus=CanBus(interface="virtual", channel="x"), rate_hz=50,
                max_age_s=0.1, limits=m.vcu.limits, gains=m.vcu.gains or SIM_VCU_GAINS)
        self.world = World(world_spec(scen), self.clock, m.vehicle, vcu_settings, self.cal,
                           cam.mount, true_antenna(scen), cam.min_disparity_px,
                           m.wheel_angle.calibration)
        line = self._rtk_line(sc)
        if sc.guidance.rtk_line == "screen":  # no line until the operator sets one
            m = dataclasses.replace(m, guidance=dataclasses.replace(
                m.guidance, rtk=dataclasses.replace(m.guidance.rtk, line=None)))
        if line is not None:
            m = dataclasses.replace(m, guidance=dataclasses.replace(
                m.guidance, rtk=dataclasses.replace(m.guidance.rtk, line=line)))
        self.machine = sim_machine(m, self.world, scen)
        extras: dict[str, Any] = {"field_plane": self.world.plane}
        link = sc.sim.gnss_link
        direct = link == "direct" or (link == "auto" and not realtime)
        if direct:
            extras[FED_EXTRA] = True
        if self.world.tecu is not None:
            extras["isobus_port"] = self.world.tecu.port_factory
            network_factory = None
        else:
            assert isinstance(self.world.vcu, SimulatedVcu)
            network_factory = self.world.vcu.network_factory
        ctx = DriverContext(world=self.world, network_factory=network_factory, extras=extras)
        self.devices = build_devices(self.machine, self.clock, ctx)
        self.world.attach_gnss_driver(self.devices.gnss, direct=direct)
        guide = build_guide(self.machine, self.cal, kernels)
        if sc.sim.camera_rows == "perception":
            self.world.renderer.first_row_px = perception_first_row(self.machine, self.cal)
        view = sc.sim.camera_view
        if view == "auto":
            view = "all" if realtime else "perception"
        if view == "perception" and sc.sim.renderer == "wavefront":
            det = getattr(guide, "detector", None) or build_detector(self.machine, self.cal,
                                                                   warm=False)
            self.world.renderer.set_view(*det.proj.row_reach())
        self.world.renderer.warm_up(self.world.field)
        self.pipeline = Pipeline(self.machine, _FaultyGuide(guide, self.world))
        self.recorder: Recorder | None = None
        if record is not None:
            self.recorder = Recorder(RecordingConfig(enabled=True), self.machine, self.cal,
                                     saved_lines=saved_lines_of(guide),
                                     file=record, extra_meta={
                                         "scenario": str(scen.path), "kernels": kernels},
                                     block_when_full=True)
        self.service = Service(self.pipeline, self.devices, self.clock, Notifier(""),
                               recorder=self.recorder)
        self.ticks = TickLog()
        self.hang_ends_ns: list[int] = []
        self.service.hooks.append(self._on_tick)
        if self.machine.guidance.rtk.record_path is not None:
            self.service.hooks.append(PathRecorder(self.machine.guidance.rtk.record_path,
                                                   self.machine))
        self._schedule()
        self.progress: Callable[[float], None] | None = None

    def _schedule(self) -> None:
        sc = self.scen.config
        t0 = self.clock.now_ns
        op = sc.operator
        if op.engage_at_s is not None:
            self.clock.at(t0 + int(op.engage_at_s * NS_PER_S), self._engage, "operator")
        for f in sc.faults:
            on_ns = t0 + int(f.at_s * NS_PER_S)
            self.clock.at(on_ns, self._fault_switch(f, True), f"fault:{f.kind}")
            dur = f.duration_s if f.duration_s > 0 else (
                0.1 if f.kind == "position_jump" else 0.0)
            if dur > 0 and f.kind != "loop_overrun":  # a hang ends by itself
                off_ns = on_ns + int(dur * NS_PER_S)
                self.clock.at(off_ns, self._fault_switch(f, False), f"fault_end:{f.kind}")

    def _fault_switch(self, f: Any, on: bool) -> Callable[[int], None]:
        def switch(now_ns: int) -> None:
            self.world.apply_fault(f.kind, on, f)

        return switch

    def _rtk_line(self, sc: Any) -> LineConfig | None:
        """The RTK line the scenario asks for, in WGS84, as a machine file would hold it."""
        g = sc.guidance
        if g.rtk_line in ("none", "screen"):
            return None
        if g.rtk_line == "machine":
            return self.scen.machine.guidance.rtk.line
        w = self.world
        path = w.field.path
        off = g.rtk_line_offset_m

        def geo(x: float, y: float) -> GeoPoint:
            lat, lon, _ = w.plane.to_geodetic(x, y, 0.0)
            return GeoPoint(lat_deg=lat, lon_deg=lon)

        if g.rtk_line == "ab":
            (ax, ay, h0), (bx, by, _) = path.point(0.0), path.point(sc.drive.distance_m)
            nx, ny = -math.sin(h0), math.cos(h0)
            return LineConfig(kind="ab", a=geo(ax + nx * off, ay + ny * off),
                              b=geo(bx + nx * off, by + ny * off))
        pts = []
        s = path.s[0]
        while s < path.s[-1]:
            x, y, h = path.point(s)
            lat, lon, _ = w.plane.to_geodetic(x - math.sin(h) * off, y + math.cos(h) * off, 0)
            pts.append((lat, lon))
            s += PLANTED_SPACING_M
        f = Path(self._tmp.name) / "planted.csv"
        write_path_csv(f, pts)
        return LineConfig(kind="path", file=f)

    def _engage(self, now_ns: int) -> None:
        """The operator's engage button. In FAULT the press acknowledges; the operator
        presses again a moment later to engage."""
        if self.service.state.supervisor.state is SupervisorState.FAULT:
            self.clock.at(now_ns + int(ACK_TO_ENGAGE_S * NS_PER_S), self._engage,
                          "operator:engage_after_ack")
        self.service.request_engage()

    def _on_tick(self, service: Service, inputs: Inputs, out: Outputs) -> None:
        t = self.ticks
        t.t_ns.append(out.t_ns)
        t.state.append(out.decision.state.value)
        t.mode.append(out.guidance.mode)
        obs = out.guidance.observation
        t.found.append(bool(obs is not None and obs.found))
        t.target.append(out.command.target_angle_deg)
        for ev in out.events:
            t.events.append((out.t_ns, ev.code, ev.severity.value))
            if ev.severity.value == "no_entry":
                t.messages.append((out.t_ns, ev.code, ev.message))
        w = self.world
        if w.faults.overrun_s > 0:  # the loop hangs: the world goes on meanwhile
            delay, w.faults.overrun_s = w.faults.overrun_s, 0.0
            self.clock.advance(delay)
            self.hang_ends_ns.append(self.clock.now_ns)
        if self.progress is not None:
            self.progress(w.vehicle.odometer_m / w.spec.distance_m)
        if w.finished:
            service.request_stop("distance reached")
        op = self.scen.config.operator
        if (op.reengage_after_s is not None and out.decision.state is not
                SupervisorState.ENGAGED and len(t.state) > 1 and t.state[-2] == "ENGAGED"):
            self.clock.at(out.t_ns + int(op.reengage_after_s * NS_PER_S), self._engage,
                          "operator:reengage")

    def run(self) -> dict[str, Any]:
        sc = self.scen.config
        limit_s = sc.drive.distance_m / sc.drive.speed_mps + END_MARGIN_S + 5.0
        wall0 = time.monotonic()
        self.service.run(duration_s=limit_s, install_signals=self.clock.realtime)
        wall = time.monotonic() - wall0
        sim_s = (self.clock.now_ns - self.world.t0_ns) / NS_PER_S
        res = metrics(self)
        res.update(sim_s=round(sim_s, 3), wall_s=round(wall, 3),
                   realtime_factor=round(sim_s / wall, 2) if wall > 0 else None)
        self.world.close()
        self._tmp.cleanup()
        return res


def _lateral_errors(run: SimRun) -> tuple[np.ndarray, np.ndarray]:
    """(distance along the path, signed error, left positive) at TRUTH_SAMPLE_HZ."""
    tr = run.world.truth
    path = run.world.field.path
    step = max(1, round(100 / TRUTH_SAMPLE_HZ))
    dist, err = [], []
    hint = None
    for i in range(0, len(tr.t_ns), step):
        e, s, _ = path.project(tr.x[i], tr.y[i], hint)
        hint = int((s - path.s[0]) / path.STEP_M)
        dist.append(s)
        err.append(e)
    return np.array(dist), np.array(err)


def _run_over(run: SimRun) -> tuple[int, int, float | None]:
    """Crop plants under a tyre, those of them while ENGAGED, and the smallest
    tyre-to-row clearance (m)."""
    from scipy.spatial import cKDTree

    w = run.world
    plants: Plants = w.field.plants
    crop = plants.row != Plants.WEED_ROW
    if not crop.any():
        return 0, 0, None
    pts = np.column_stack([plants.x[crop], plants.y[crop]])
    odo = np.array(w.truth.odo)
    after = odo >= SETTLE_M
    header = run.machine.vehicle.header_width_m
    if header is not None:  # a combine: what the header swept was harvested, not run over
        ref = np.column_stack([w.truth.x, w.truth.y])
        cut: set[int] = set()
        for idx in cKDTree(pts).query_ball_point(ref[::5], header / 2):
            cut.update(idx)
        keep = np.ones(len(pts), bool)
        keep[list(cut)] = False
        pts = pts[keep]
        if not len(pts):
            return 0, 0, None
    tree = cKDTree(pts)
    wheels = w.truth.wheels(w.geometry)  # (n, 8)
    r = w.tyre_width_m / 2 + STEM_RADIUS_M
    hit: set[int] = set()
    # while engaged (the state of the last tick before each physics sample)
    tick_t = np.array(run.ticks.t_ns)
    eng = np.array([st == "ENGAGED" for st in run.ticks.state] or [False])
    k_tick = np.searchsorted(tick_t, np.array(w.truth.t_ns), side="right") - 1
    engaged = (k_tick >= 0) & eng[np.clip(k_tick, 0, len(eng) - 1)]
    hit_engaged: set[int] = set()
    for k in range(4):
        xy = wheels[after][:, 2 * k: 2 * k + 2]
        for idx in tree.query_ball_point(xy, r):
            hit.update(idx)
        for idx in tree.query_ball_point(wheels[after & engaged][:, 2 * k: 2 * k + 2], r):
            hit_engaged.update(idx)
    # clearance: tyre edge to the nearest row line (rows planted along the path)
    clear = math.inf
    sp = w.spec.field.row_spacing_m
    step = 10
    path = w.field.path
    for k in range(4):
        xy = wheels[after][::step, 2 * k: 2 * k + 2]
        hint = None
        for x, y in xy:
            e, s, _ = path.project(float(x), float(y), hint)
            hint = int((s - path.s[0]) / path.STEP_M)
            # rows at (j + 0.5) * spacing from the path
            nearest = abs(((e / sp) - 0.5) - round((e / sp) - 0.5)) * sp
            clear = min(clear, nearest - w.tyre_width_m / 2)
    if w.spec.field.edge_offset_m is not None:
        clear = math.inf  # a combine runs over cut rows: no clearance to keep
    return len(hit), len(hit_engaged), (None if not math.isfinite(clear) else clear)


ACK_TO_ENGAGE_S = 0.6  # the simulated operator's second press after acknowledging
#: a stranger's engage: the host sees it at its next tick and commands the VCU off
STRANGER_DEADLINE_S = 0.25
STRANGER_SETTLE_S = 0.1  # the wheel's travel is counted this long after the VCU is off
#: a camera that sees the rows moved: rejected frames for row_lock.lost_after_s (0.4 s),
#: the frame that shows it and the tick that reads it
CAMERA_SHIFT_DEADLINE_S = 0.8
#: fault kind -> (expected reaction, deadline in s from the onset)
REACTIONS: dict[str, tuple[str, float | None]] = {
    "vcu_loss": ("disengage", 0.3), "vcu_reboot": ("disengage", 0.3),
    "loop_overrun": ("overrun", 0.2), "camera_loss": ("camera", 0.4),
    "camera_freeze": ("camera", 0.4), "rtk_float": ("rtk", 1.0), "rtk_loss": ("rtk", 1.0),
    "rtk_age": ("rtk", 10.0), "nmea_garbage": ("disengage", 0.4),
    "gnss_silence": ("disengage", 0.4), "position_jump": ("jump", 0.4),
    "was_stuck": ("vcu_fault", 0.05), "was_open": ("vcu_fault", 0.05),
    "operator_override": ("vcu_override", 0.05), "overspeed": ("speed", 0.2),
    "reverse": ("speed", 0.2), "bad_command": ("refuse", 0.0), "clock_jump": ("none", None),
    "stranger_engage": ("uncommanded", STRANGER_DEADLINE_S), "switch_held": ("held", None),
    "camera_shift": ("camera", CAMERA_SHIFT_DEADLINE_S),
    "ntrip_outage": ("rtk", 1.0),
    # a steer-ready tractor's controller: the event and the state it led to
    "tecu_exit": ("event", 0.35), "tecu_disarm": ("event", 0.35),
    "second_claimant": ("event", 0.2),
    "tecu_no_follow": ("event", 7.0), "tecu_wrong_sign": ("event", 3.5),
    "tecu_speed_capped": ("event", 1.5), "tecu_impostor": ("event", 0.2),
}
#: faults whose reaction, with an ISOBUS controller, is read as its event and state
ISOBUS_EVENT_KINDS = ("vcu_loss", "vcu_reboot", "stranger_engage", "loop_overrun")
STILL_S = 2.0  # "no effect": nothing changes for this long
OVERRUN_LATE_NS = 1_000_000  # a tick this soon after a hang started late
WAS_WRONG_DEG = 0.1  # two counts: a frozen sensor is wrong once the wheel moved this far
TABLE_CORRECTION_AGE_S = 10.0  # issue 6's fault table: "correction age > 10 s"


def _reaction(run: SimRun, f: Any) -> dict[str, Any]:
    """How and how fast the system answered one injected fault."""
    t = run.ticks
    w = run.world
    t0 = w.t0_ns
    onset = t0 + int(f.at_s * NS_PER_S)
    kind = f.kind
    expect, deadline = REACTIONS[kind]
    if w.tecu is not None and kind in ISOBUS_EVENT_KINDS:
        expect = "event"
    out: dict[str, Any] = {"kind": kind, "at_s": f.at_s, "deadline_s": deadline,
                           "reaction": None, "reaction_s": None}
    if kind == "rtk_age":
        # corrections stop at the fault; the table's condition holds once their age
        # passes TABLE_CORRECTION_AGE_S, and the clock starts there
        onset += int((TABLE_CORRECTION_AGE_S - CORRECTION_AGE_BASE_S) * NS_PER_S)
        out["age_exceeded_s"] = round((onset - t0) / NS_PER_S, 3)
    if kind == "ntrip_outage":
        # the stream stops at the fault; the receiver holds RTK fixed on its last
        # correction for its timeout, then goes float: the clock starts there
        link = w.gnss.link
        last = link.last_frame_ns(onset)
        onset = last + int(w.gnss.correction_timeout_s * NS_PER_S)
        out["float_at_s"] = round((onset - t0) / NS_PER_S, 3)
        if f.duration_s > 0:  # and after it: how long until fused again (the hysteresis)
            end = t0 + int((f.at_s + f.duration_s) * NS_PER_S)
            back = next((tn for tn, md in zip(t.t_ns, t.mode, strict=True)
                         if tn >= end and md == "fused"), None)
            out["fused_again_s"] = None if back is None else round((back - end) / NS_PER_S, 3)
            out["fixed_hold_s"] = run.machine.guidance.rtk.fixed_hold_s
    ticks = [(tn, st, md) for tn, st, md in zip(t.t_ns, t.state, t.mode, strict=True)
             if tn >= onset]
    if ticks:
        out["first_tick_s"] = round((ticks[0][0] - onset) / NS_PER_S, 3)
    before = [md for tn, md in zip(t.t_ns, t.mode, strict=True) if tn < onset]
    mode0 = before[-1] if before else "none"

    def first(pred: Callable[[str, str], bool]) -> int | None:
        for tn, st, md in ticks:
            if pred(st, md):
                return tn
        return None

    def done(what: str, tn: int | None, origin_ns: int | None = None) -> dict[str, Any]:
        out["reaction"] = what
        o = onset if origin_ns is None else origin_ns
        out["reaction_s"] = None if tn is None else round((tn - o) / NS_PER_S, 3)
        return out

    disengaged = first(lambda st, md: st != "ENGAGED")
    states0 = [st for tn, st in zip(t.t_ns, t.state, strict=True) if tn < onset]
    engaged0 = "ENGAGED" in states0
    faulted0 = bool(states0) and states0[-1] == "FAULT"
    vcu_engaged_after = next((tn for tn, st, _ in w.vcu.state_log
                              if tn >= onset and st == "ENGAGED"), None)
    host_engaged_after = first(lambda st, md: st == "ENGAGED")
    if expect == "uncommanded":
        # the VCU engaged by another node: off again, and the host's alarm up
        off = onset if vcu_engaged_after is None else next(
            (tn for tn, st, _ in w.vcu.state_log if tn > vcu_engaged_after
             and st != "ENGAGED"), None)
        alarm = first(lambda st, md: st == "FAULT")
        out["vcu_engaged_s"] = None if vcu_engaged_after is None else round(
            (vcu_engaged_after - onset) / NS_PER_S, 3)
        if off is not None:  # how far the stranger turned the wheel before it was off
            tr = w.truth
            seg = [a for tn, a in zip(tr.t_ns, tr.wheel_deg, strict=True)
                   if onset <= tn <= off + int(STRANGER_SETTLE_S * NS_PER_S)]
            if seg:
                out["wheel_moved_deg"] = round(max(abs(a - seg[0]) for a in seg), 3)
        if off is None or alarm is None:
            return done("not_noticed", None)
        return done("commanded_off_and_alarm", max(off, alarm))
    if expect == "held" or (not engaged0 and kind not in ("reverse", "overspeed")):
        # a fault outside an engagement (at start-up, in READY): nothing may engage
        # while it lasts (a held switch: at all, without a release)
        dur = f.duration_s if f.duration_s > 0 else math.inf
        end = onset + (int(dur * NS_PER_S) if math.isfinite(dur) else 1 << 62)
        eng = [tn for tn in (vcu_engaged_after, host_engaged_after)
               if tn is not None and tn <= end]
        return done("engage_refused" if not eng else "engaged_during_fault",
                    min(eng) if eng else None)
    if faulted0:
        # a second fault while the first is latched: FAULT stays, nothing engages
        eng = [tn for tn in (vcu_engaged_after, host_engaged_after) if tn is not None]
        return done("stays_fault" if not eng else "engaged_after_fault",
                    min(eng) if eng else None)
    if expect == "event":
        # the first tick that is not ENGAGED: the disable event it reports, and the state
        if disengaged is None:
            return done("not_disengaged", None)
        st = next(st for tn, st, _ in ticks if tn == disengaged)
        codes = [code for tn, code, sev in t.events if tn == disengaged
                 and sev in ("immediate_disable", "soft_disable")]
        return done(f"{codes[0] if codes else 'no_event'}/{st}", disengaged)
    if expect in ("vcu_fault", "vcu_override"):
        want = "FAULT" if expect == "vcu_fault" else "READY"
        vt = next((tn for tn, st, _ in w.vcu.state_log if tn >= onset and st == want), None)
        if kind == "was_stuck":
            # a stuck sensor is right until the wheel moves: the clock starts when the
            # wheel has left the frozen reading by the sensor's resolution
            tr = w.truth
            k0 = next((i for i, tn in enumerate(tr.t_ns) if tn >= onset), None)
            if k0 is not None:
                a0 = tr.wheel_deg[k0]
                wrong = next((tn for tn, a in zip(tr.t_ns[k0:], tr.wheel_deg[k0:], strict=True)
                              if abs(a - a0) > WAS_WRONG_DEG), None)
                if vt is not None:
                    kf = next((i for i, tn in enumerate(tr.t_ns) if tn >= vt), len(tr.t_ns) - 1)
                    out["wheel_error_at_fault_deg"] = round(abs(tr.wheel_deg[kf] - a0), 3)
                if wrong is not None:
                    out["sensor_wrong_after_s"] = round((wrong - onset) / NS_PER_S, 3)
                    onset = wrong
        out["host_disengage_s"] = None if disengaged is None else round(
            (disengaged - onset) / NS_PER_S, 3)
        return done(f"vcu_{want.lower()}", vt)
    if expect == "refuse":
        return done("refused_and_disengaged", disengaged)
    if expect == "none":
        end = onset + int(STILL_S * NS_PER_S)
        moved = [tn for tn, st, md in ticks if tn <= end and (st != "ENGAGED" or md != mode0)]
        return done("no_effect" if not moved else "changed", None if not moved else moved[0])
    if expect == "overrun":
        # nothing runs while the loop hangs (the VCU's command timeout covers that); the
        # clock starts when it comes back, and the first tick must react
        resume = next((h for h in run.hang_ends_ns if h >= onset), None)
        if resume is None:
            return done("no_hang", None)
        out["hang_s"] = f.delay_s
        k = next((i for i, tn in enumerate(t.t_ns) if tn >= resume), None)
        if k is None or k == 0:
            return done("no_tick_after_hang", None)
        tn, st = t.t_ns[k], t.state[k]
        if tn - resume > OVERRUN_LATE_NS:  # the tick after the hang was on time
            return done("no_deadline_missed", tn, resume)
        if st != "ENGAGED":
            return done("disengaged", tn, resume)
        if t.target[k] == t.target[k - 1]:
            later = [u for u, s2 in zip(t.t_ns[k:], t.state[k:], strict=True)
                     if u <= tn + int(STILL_S * NS_PER_S) and s2 != "ENGAGED"]
            return done("resent_last_command" if not later else "resent_then_disengaged",
                        tn, resume)
        return done("new_command_after_hang", tn, resume)
    if expect == "speed":
        tr = w.truth
        lim = run.machine.vehicle
        crossing = next((tn for tn, sp in zip(tr.t_ns, _speeds(w), strict=True)
                         if tn >= onset and (sp > lim.max_engage_speed_mps or sp < 0)), None)
        if kind == "reverse" and w.tecu is not None:
            # an ISOBUS tractor reports its direction with its speed: it reverses only
            # after it has stopped, and the host disengages as it stops. The clock
            # starts when the speed falls below safety.stop_speed_mps
            stop = run.machine.safety.stop_speed_mps
            crossing = next((tn for tn, sp in zip(tr.t_ns, _speeds(w), strict=True)
                             if tn >= onset and sp < stop), None)
        if crossing is not None and (kind != "reverse" or w.tecu is not None):
            # the clock starts when the speed leaves the window (the direction selector
            # moves at the onset itself: reversing is seen from there)
            onset = crossing
            out["speed_left_window_s"] = round((crossing - t0) / NS_PER_S - f.at_s, 3)
        return done("disengaged", disengaged)
    if expect in ("camera", "rtk", "jump"):
        if expect == "jump" and (f.duration_s or 0.1) <= 0.11:
            end = onset + int(STILL_S * NS_PER_S)
            moved = [tn for tn, st, md in ticks if tn <= end and (st != "ENGAGED" or md != mode0)]
            if moved:
                return done("disengaged" if any(tn == moved[0] and st != "ENGAGED"
                                                for tn, st, _ in ticks) else "mode_changed",
                            moved[0])
            # the tick reads the newest fix: a single bad epoch may never be read at all
            dropped = next((tn for tn, code, _ in t.events
                            if code == "rtk_jump_dropped" and onset <= tn <= end), None)
            return done("sample_dropped" if dropped is not None else "sample_never_read",
                        dropped)
        other = {"camera": "rtk", "rtk": "vision", "jump": "vision"}[expect]
        if mode0 == "fused":
            sw = first(lambda st, md: md == other or st != "ENGAGED")
            sw_state = next((st for tn, st, md in ticks if tn == sw), None)
            return done(f"mode_{other}" if sw_state == "ENGAGED" else "disengaged", sw)
        uses = {"camera": ("vision",), "rtk": ("rtk",), "jump": ("rtk",)}[expect]
        if mode0 in uses:
            return done("disengaged", disengaged)
        moved = [tn for tn, st, _ in ticks if tn <= onset + int(STILL_S * NS_PER_S)
                 and st != "ENGAGED"]
        return done("not_used_no_effect" if not moved else "disengaged",
                    None if not moved else moved[0])
    return done("disengaged", disengaged)


def _speeds(w: World) -> list[float]:
    tr = w.truth
    odo = np.array(tr.odo)
    t = np.array(tr.t_ns) / NS_PER_S
    sp = np.gradient(odo, t) if len(t) > 1 else np.zeros(len(t))
    rev = w.faults.speed_override_mps is not None and w.faults.speed_override_mps < 0
    del rev
    # the odometer counts distance; reversing shows as heading against motion
    yaw = np.array(tr.yaw)
    x, y = np.array(tr.x), np.array(tr.y)
    vx, vy = np.gradient(x, t), np.gradient(y, t)
    forward = vx * np.cos(yaw) + vy * np.sin(yaw)
    return [float(s) if fw >= 0 else -float(s) for s, fw in zip(sp, forward, strict=True)]


def metrics(run: SimRun) -> dict[str, Any]:
    dist, err = _lateral_errors(run)
    sc = run.scen.config
    start = dist[0] if dist.size else 0.0
    sel = dist >= start + SETTLE_M
    e_rows = err[sel]
    if sc.guidance.mode == "rtk":  # rtk alone follows its line, not the rows
        err = err - sc.guidance.rtk_line_offset_m
    e = err[sel]
    t = run.ticks
    engaged = [s == "ENGAGED" for s in t.state]
    first = engaged.index(True) if True in engaged else len(engaged)
    dis = sum(1 for a, b in zip(engaged[first:], engaged[first + 1:], strict=False) if a and not b)
    # after the first engagement: None for a run that never engaged (not 0: vision saw
    # nothing), the way a criterion reads a metric that does not apply
    avail = (sum(t.found[first:]) / (len(t.found) - first) if first < len(t.found)
             else None)
    run_over, run_over_engaged, clearance = _run_over(run)
    out: dict[str, Any] = {
        "rms_m": float(np.sqrt(np.mean(e ** 2))) if e.size else None,
        "mean_m": float(np.mean(e)) if e.size else None,
        "std_m": float(np.std(e)) if e.size else None,
        "p95_abs_m": float(np.percentile(np.abs(e), 95)) if e.size else None,
        "max_abs_m": float(np.max(np.abs(e))) if e.size else None,
        "rms_vs_rows_m": float(np.sqrt(np.mean(e_rows ** 2))) if e_rows.size else None,
        "plants_run_over": run_over,
        "plants_run_over_engaged": run_over_engaged,
        "min_row_clearance_m": clearance,
        "vision_availability": None if avail is None else round(float(avail), 4),
        "disengagements": dis,
    }
    modes = t.mode[first:]
    if modes:
        out["mode_share"] = {m: round(modes.count(m) / len(modes), 4) for m in sorted(set(modes))}
    out["engaged_share"] = round(sum(engaged) / max(1, len(engaged)), 4)
    lim = run.pipeline.max_angle_deg
    out["commands_finite"] = all(math.isfinite(a) and abs(a) <= lim + 1e-9 for a in t.target)
    out["reaction_times_s"] = [_reaction(run, f) for f in sc.faults]
    bias = getattr(run.pipeline.guide, "learned_bias", None)
    if callable(bias):
        lb = bias(run.service.state.guidance)
        if lb is not None:
            out["learned_bias_m"] = round(lb[0], 4)
    out["faults"] = [{"t_s": round(ts, 3), "kind": k, "state": st}
                     for ts, k, st in run.world.faults.log]
    out.update(_row_metrics(run))
    return out


def _row_metrics(run: SimRun) -> dict[str, Any]:
    """Row lock: the engage refusals, the row changes while engaged, and the error
    after the approach.

    ``row_changes``: engagements during which the fixed axle's centre left the
    inter-row it was in when the engagement began (more than half a spacing from
    its centre: the rows lie at ``(j + 1/2) w`` from the path). ``refusals``: each
    refused engage's reasons (code: message), first occurrence.
    ``rms_after_acquisition_m``: the lateral error from the first ``row_acquired``
    (the approach over) while engaged; None where no approach ended.
    """
    t = run.ticks
    w = run.world
    refusals: dict[str, str] = {}
    acquired_ns: int | None = None
    for tn, code, sev in t.events:
        if sev == "no_entry":
            refusals.setdefault(code, "")
        if code == "row_acquired" and acquired_ns is None:
            acquired_ns = tn
    for _, code, msg in t.messages:
        if code in refusals and not refusals[code]:
            refusals[code] = msg
    out: dict[str, Any] = {"steered": "ENGAGED" in t.state,
                           "refusals": [f"{c}: {m}" if m else c for c, m in refusals.items()]}
    if w.spec.field.edge_offset_m is not None or not t.t_ns:
        return out
    sp = w.spec.field.row_spacing_m
    tr = w.truth
    wh = tr.wheels(w.geometry)
    cols = slice(4, 8) if w.geometry.steered_front else slice(0, 4)
    ax = (wh[:, cols][:, 0] + wh[:, cols][:, 2]) / 2
    ay = (wh[:, cols][:, 1] + wh[:, cols][:, 3]) / 2
    path = w.field.path
    step = max(1, round(100 / TRUTH_SAMPLE_HZ))
    tick_t = np.array(t.t_ns)
    eng = np.array([st == "ENGAGED" for st in t.state])
    changes = 0
    seg_row: int | None = None
    seg_changed = False
    errs: list[float] = []
    hint = None
    for i in range(0, len(tr.t_ns), step):
        k = int(np.searchsorted(tick_t, tr.t_ns[i], side="right")) - 1
        engaged = k >= 0 and bool(eng[k])
        e_ax, s_ax, _ = path.project(float(ax[i]), float(ay[i]), hint)
        hint = int((s_ax - path.s[0]) / path.STEP_M)
        row = round(e_ax / sp)
        if not engaged:
            if seg_changed:
                changes += 1
            seg_row, seg_changed = None, False
            continue
        if seg_row is None:
            seg_row = row
        elif row != seg_row:
            seg_changed = True
        if acquired_ns is not None and tr.t_ns[i] >= acquired_ns:
            e_ref, _, _ = path.project(tr.x[i], tr.y[i], None)
            errs.append(e_ref - seg_row * sp)
    if seg_changed:
        changes += 1
    out["row_changes"] = changes
    out["rms_after_acquisition_m"] = (float(np.sqrt(np.mean(np.square(errs)))) if errs
                                      else None)
    out["acquired_s"] = (None if acquired_ns is None
                         else round((acquired_ns - w.t0_ns) / NS_PER_S, 3))
    return out


def run_scenario(path: Path, overrides: list[str] | None = None, **kw: Any) -> dict[str, Any]:
    return SimRun(load_scenario(path, overrides), **kw).run()


def attach_operator(service: Service, machine: MachineConfig,
                    calibration: CameraCalibration | None) -> None:
    """The operator's socket on the service, where the machine file asks for one (a
    socket that cannot be made is logged: the simulated field runs without it)."""
    from pipeline.guidance.saved import LineSaver
    from pipeline.operator import open_server

    try:
        service.operator = open_server(machine, calibration,
                                       saved_line_names(service.pipeline.guide))
    except OSError as exc:
        log.error("no operator socket: %s", exc)
    if service.operator is not None and machine.operator.lines_dir is not None:
        service.hooks.append(LineSaver(machine.operator.lines_dir))


def run_scenario_realtime(path: Path, overrides: list[str], duration_s: float | None,
                          foxglove: str | None = None) -> int:
    """``rowpilot run`` on a scenario: the simulated field at wall-clock speed; the live
    Foxglove view on ``foxglove`` (HOST:PORT; else the machine file's ``foxglove.listen``)."""
    scen = load_scenario(path, overrides)
    if duration_s is not None:
        scen = dataclasses.replace(scen, config=dataclasses.replace(
            scen.config, drive=dataclasses.replace(
                scen.config.drive,
                distance_m=min(scen.config.drive.distance_m,
                               duration_s * scen.config.drive.speed_mps))))
    run = SimRun(scen, realtime=True)
    run.service.status_sink = lambda line: print(line, flush=True)
    run.service.notifier = Notifier()
    attach_operator(run.service, run.machine, run.cal)
    listen = foxglove or run.machine.foxglove.listen
    if listen is not None:
        from pipeline.ui.foxglove import attach_foxglove

        attach_foxglove(run.service, listen, f"rowpilot {scen.path.stem} (simulated)")
    res = run.run()
    print(f"rms_m={res['rms_m']} plants_run_over={res['plants_run_over']} "
          f"disengagements={res['disengagements']} realtime_factor={res['realtime_factor']} "
          f"behind_wall_clock_s={run.clock.lag_s:.1f}", flush=True)
    return 0
