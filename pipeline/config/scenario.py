"""Scenario files: a machine on a simulated field, a drive, a guidance mode,
faults on a timeline. Loaded as strictly as machine files; ``--set K=V``
overrides any key (``machine.K=V`` any key of the machine file)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from yaml.nodes import MappingNode, ScalarNode

from drivers.settings import param
from pipeline.config.loader import (
    ConfigError,
    ConfigProblem,
    Source,
    build,
    compose_file,
    mapping_get,
    set_path,
)
from pipeline.config.machine import MachineConfig, build_machine, compose_machine

FAULT_KINDS = (
    "camera_loss", "camera_freeze", "rtk_float", "rtk_loss", "rtk_age", "nmea_garbage",
    "gnss_silence", "position_jump", "vcu_loss", "vcu_reboot", "loop_overrun", "was_stuck",
    "was_open", "operator_override", "overspeed", "reverse", "bad_command", "clock_jump",
    "stranger_engage", "switch_held", "camera_shift", "ntrip_outage",
    # a steer-ready tractor's controller (vcu.driver: isobus): an exit with the reason
    # code in value, the operator's auto-steer switch off, a second claimant of this
    # host's address
    "tecu_exit", "tecu_disarm", "second_claimant",
    # a broken or forged controller: never follows, steers the wrong way, a speed capped
    # at 1 m/s, a stranger's machine info from the controller's address
    "tecu_no_follow", "tecu_wrong_sign", "tecu_speed_capped", "tecu_impostor",
)


@dataclass(frozen=True, kw_only=True)
class PathConfig:
    kind: Literal["straight", "sine", "arc"]
    amplitude_m: float = param(0.0, ge=0, le=50)
    period_m: float = param(50.0, gt=1, le=10000)
    radius_m: float = param(100.0, gt=5, le=100000)
    heading_deg: float = param(0.0, ge=-360, le=360, doc="direction of the field (world X = east)")
    start_straight_m: float = param(0.0, ge=0, le=1000, doc="straight run before the curve")


@dataclass(frozen=True, kw_only=True)
class FieldConfig:
    """The simulated field. Row ``j`` (``-rows_each_side <= j < rows_each_side``) is
    planted at ``(j + 0.5) * row_spacing_m`` from the centre path, left positive:
    rows 0 and -1 are the two either side of the path (the centre rows of the
    vehicle's view), 1 and -2 the next ones out."""

    row_spacing_m: float = param(gt=0.2, le=3)
    plant_height_m: float = param(gt=0.02, le=5)
    path: PathConfig
    weeds_per_m2: float = param(ge=0, le=50, doc="between the rows (near the inter-row "
                                                  "centre lines), per m2 of field")
    weeds_in_rows_per_m2: float = param(0.0, ge=0, le=50,
                                        doc="within the rows (centres across a row's "
                                            "canopy_width_m band), per m2 of field")
    missing_rows: tuple[int, ...] = param((), doc="rows j not planted, j as above")
    gap_fraction: float = param(ge=0, lt=0.9, doc="share of the row length missing")
    gap_length_m: float = param(1.5, gt=0.1, le=100)
    gaps_m: tuple[tuple[float, float], ...] = param((), doc="explicit [start, end] gaps, m")
    canopy_width_m: float = param(0.35, gt=0.02, le=2)
    plant_spacing_m: float = param(0.05, gt=0.01, le=2)
    plant_height_sd_m: float = param(0.04, ge=0, le=1)
    weed_height_m: float = param(0.25, gt=0.01, le=2)
    rows_each_side: int = param(5, ge=0, le=40)
    crop: Literal["soybean", "corn"] = param("soybean")
    edge_offset_m: float | None = param(None, ge=-30, le=30, doc="cut edge, left of the path")
    uncut_side: Literal["left", "right"] = param("right")
    ground_roll_deg: float = param(0.0, ge=-20, le=20)
    ground_pitch_deg: float = param(0.0, ge=-20, le=20)
    bump_height_m: float = param(0.0, ge=0, le=0.5)
    bump_length_m: float = param(4.0, gt=0.2, le=100)

    def check(self) -> list[tuple[str, str]]:
        n = self.rows_each_side
        out = [("missing_rows", f"row {j} is not in the field (rows -{n} .. {n - 1})")
               for j in self.missing_rows if not -n <= j < n]
        if len(set(self.missing_rows)) != len(self.missing_rows):
            out.append(("missing_rows", "a row is named twice"))
        return out


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    speed_mps: float = param(gt=0.05, le=15)
    distance_m: float = param(gt=1, le=5000)
    start_offset_m: float = param(ge=-5, le=5, doc="left of the line to follow")
    start_heading_deg: float = param(ge=-45, le=45, doc="against the line, left positive")
    pose_at: Literal["start", "engage"] = param(
        "start", doc="engage: the start offset and heading hold when the operator presses "
        "engage (operator.engage_at_s; the machine drives straight up to it)")
    accel_mps2: float = param(0.5, gt=0, le=10)


@dataclass(frozen=True, kw_only=True)
class GuidanceChoice:
    mode: Literal["rows", "edge", "rtk", "fused"]
    law: Literal["proportional", "pure_pursuit", "stanley"] | None = param(
        None, doc="overrides control.law of the machine")
    rtk_line: Literal["none", "ab", "planted", "machine", "screen"] = param(
        "none", doc="ab: through the field's start and end; planted: the planter's track; "
                    "machine: the machine file's guidance.rtk.line (e.g. a recorded path); "
                    "screen: none at the start, the operator sets it on the screen")
    rtk_line_offset_m: float = param(0.0, ge=-2, le=2,
                                     doc="the RTK line left of the rows' centre (planting bias)")

    def check(self) -> list[tuple[str, str]]:
        if self.mode in ("rtk", "fused") and self.rtk_line == "none":
            return [("rtk_line", f"mode {self.mode} needs an RTK line (ab, planted or "
                                 "machine)")]
        return []


@dataclass(frozen=True, kw_only=True)
class FaultConfig:
    at_s: float = param(ge=0, le=100000)
    kind: str
    duration_s: float = param(0.0, ge=0, le=100000)
    delay_s: float = param(0.3, ge=0, le=100, doc="loop_overrun: how long the loop hangs")
    jump_m: float = param(1.0, ge=0, le=1000, doc="position_jump: how far")
    value: float = param(0.0, ge=-1e6, le=1e6,
                         doc="a fault's own parameter (speed m/s, clock jump s, "
                             "camera_shift: m to the left)")
    ramp: bool = param(False, doc="camera_shift: value is a rate (m/s to the left): a creep")

    def check(self) -> list[tuple[str, str]]:
        if self.kind not in FAULT_KINDS:
            return [("kind", f"{self.kind!r} is not one of {', '.join(FAULT_KINDS)}")]
        return []


@dataclass(frozen=True, kw_only=True)
class OperatorConfig:
    engage_at_s: float | None = param(1.0, ge=0, le=100000, doc="press engage at this time")
    reengage_after_s: float | None = param(None, gt=0, le=1000, doc="after a disengagement")


@dataclass(frozen=True, kw_only=True)
class MountErrorConfig:
    """How far the simulated camera's mount is off the machine file's (the same
    angles as ``camera.mount``: tilt positive looking down, pan positive turning
    left, roll positive rotating the image clockwise seen from behind); degrees."""

    roll_deg: float = param(0.0, ge=-10, le=10)
    tilt_deg: float = param(0.0, ge=-10, le=10)
    pan_deg: float = param(0.0, ge=-10, le=10)


@dataclass(frozen=True, kw_only=True)
class ValveConfig:
    """The simulated proportional valve's hidden parameters (what ``rowpilot tune``
    identifies); unset: the simulated plant's own (drivers/sim/plant.py PlantParams:
    30 ms, 9 %, the same rate both ways)."""

    dead_time_s: float | None = param(None, ge=0, le=1, doc="duty to flow")
    deadband_pct: float | None = param(None, ge=0, lt=80, doc="duty with no flow, each way")
    rate_scale_left: float = param(1.0, gt=0.1, le=3, doc="the left flow (positive duty), "
                                   "times the plant's full rate")
    rate_scale_right: float = param(1.0, gt=0.1, le=3, doc="the right flow, the same")

    def plant_overrides(self) -> tuple[tuple[str, float], ...]:
        """The PlantParams fields to set (those left unset keep the plant's)."""
        out: list[tuple[str, float]] = []
        if self.dead_time_s is not None:
            out.append(("dead_time_s", self.dead_time_s))
        if self.deadband_pct is not None:
            out.append(("deadband_pct", self.deadband_pct))
        if self.rate_scale_left != 1.0:
            out.append(("rate_scale_left", self.rate_scale_left))
        if self.rate_scale_right != 1.0:
            out.append(("rate_scale_right", self.rate_scale_right))
        return tuple(out)


@dataclass(frozen=True, kw_only=True)
class AntennaErrorConfig:
    """How far the simulated GNSS antenna's phase centre is from the machine file's
    ``gnss.antenna`` (vehicle frame: x forward, y left, z up), m. The simulated receiver
    reports the true antenna; the guidance keeps the machine file's: the offsets
    ``rowpilot calibrate-antenna`` measures."""

    x_m: float = param(0.0, ge=-2, le=2, doc="forward of the machine file's")
    y_m: float = param(0.0, ge=-2, le=2, doc="left of the machine file's")
    z_m: float = param(0.0, ge=-2, le=2, doc="above the machine file's")


@dataclass(frozen=True, kw_only=True)
class SimCameraConfig:
    """How the simulated stereo camera makes its disparity (``drivers/sim/matched.py``).

    ``geometric``: the ray-cast depth as disparity with Gaussian noise
    (``sim.camera_noise_px``). ``matched``: left and right intensity images of
    the field in the light and soil of ``scene``, matched by OpenCV's semi-global
    matcher configured from the machine file's camera section (``subpixel``,
    ``lr_check``, ``extended_disparity``, ``confidence_threshold``,
    ``median_filter``; the OAK-D's defaults for a camera without them).
    """

    model: Literal["geometric", "matched"] = param(
        "geometric", doc="geometric: ideal disparity plus noise; matched: images and a "
        "semi-global matcher, as the OAK-D makes it (about 50 times the cost per frame: "
        "bench/sim_speed.py --camera-models)")
    scene: Literal["noon", "low_sun", "overcast", "wet_soil", "dry_soil", "dust"] = param(
        "noon", doc="the matched camera's light and soil: noon (clear, sun at 55 deg), "
        "low_sun (10 deg, long shadows across the rows), overcast (no sun, low contrast, "
        "gain noise), wet_soil (dark, smooth), dry_soil (bright, saturating in the sun), "
        "dust (haze and specks); the geometric camera ignores it")


@dataclass(frozen=True, kw_only=True)
class SimConfig:
    render_scale: Literal["auto", 1, 2, 4] = param(
        "auto", doc="the geometric camera's rays go through blocks of this many pixels a "
        "side (filled as sim.render_blocks says; noise and the left-right check stay per "
        "pixel). auto (default): the coarsest of 4, 2, 1 that divides the frame and "
        "leaves at least 160 x 100 rays (4 at 640x400, 2 at 320x200; at most 2 with the "
        "column renderer, which has no sloped blocks): within the simulator's tolerance, "
        "bench/render_tolerance.py")
    render_blocks: Literal["auto", "flat", "sloped"] = param(
        "auto", doc="a block's pixels: flat (at its ray's disparity) or sloped (on the "
        "tangent plane of the surface at its ray's hit, from the field's heights; exact "
        "on a plane; the wavefront renderer only). auto (default): sloped with 4 x 4 "
        "blocks of the wavefront renderer, flat otherwise. "
        "bench/render_tolerance.py: 4 x 4 flat is outside the simulator's tolerance, "
        "4 x 4 sloped and 2 x 2 flat within")
    renderer: Literal["wavefront", "column"] = param(
        "wavefront", doc="the camera's ray caster: wavefront (default, serial, the same bits "
        "everywhere) or column (the previous one, for comparisons; drivers/sim/render.py)")
    camera_rows: Literal["all", "perception"] = param(
        "all", doc="perception: the camera renders only the pixel rows from the first one "
        "the machine's perception reads (the rows above are invalid in the frames and the "
        "recording); the steering is the same, the run about 10 % faster")
    camera_view: Literal["auto", "perception", "all"] = param(
        "auto", doc="perception: the wavefront renderer casts only the rays the "
        "machine's perception can read, in each pixel row from the first column it reads "
        "and out to the farthest depth it reads (with the noise's reach); every pixel it "
        "reads keeps its bits and the rest are invalid in the frames, the recording and "
        "the screen's picture (a replay with another perception config sees them "
        "missing). all: every pixel out to the camera's range. auto (default): perception "
        "faster than real time (sim, sim-table, campaign), all at wall-clock speed "
        "(rowpilot run, where the screen and Foxglove show the picture)")
    gnss_link: Literal["auto", "pty", "direct"] = param(
        "auto", doc="how the simulated receiver reaches the production NMEA driver: pty (a "
        "serial line the driver opens, with its reader thread, as on the vehicle) or "
        "direct (the same bytes handed to the driver's parser, stamped with the simulated "
        "time; no port, no thread). auto (default): direct faster than real time, pty at "
        "wall-clock speed (rowpilot run)")
    camera_noise_px: float = param(0.05, ge=0, le=5, doc="the geometric camera's "
                                   "disparity noise, 1 sigma")
    camera: SimCameraConfig = param(SimCameraConfig(), doc="the camera model and its scene")
    camera_latency_s: float = param(0.05, ge=0, le=1)
    camera_rate_hz: float = param(15.0, gt=0, le=60)
    gnss_rtk_sigma_m: float = param(0.012, ge=0, le=1, doc="RTK fixed noise, 1 sigma")
    gnss_dual_antenna: bool = param(False)
    gnss_correction_timeout_s: float = param(
        5.0, gt=0, le=120, doc="the simulated receiver holds RTK fixed this long after its "
        "last correction, then float (an ntrip_outage)")
    wheel_slip_per_roll: float = param(0.0, ge=0, le=1, doc="side slip per unit slope")
    start_s: float = param(10.0, ge=0, le=1000, doc="simulated clock at the start")
    camera_mount_error: MountErrorConfig = param(
        MountErrorConfig(), doc="the simulated camera sits at the machine's mount plus "
                                "this; perception keeps the machine's")
    valve: ValveConfig = param(ValveConfig(), doc="the simulated valve's dead time, "
                               "deadband and rate each way")
    antenna_error: AntennaErrorConfig = param(
        AntennaErrorConfig(), doc="the simulated antenna sits at the machine's "
                                  "gnss.antenna plus this; the guidance keeps the machine's")
    was_zero_error_deg: float = param(
        0.0, ge=-10, le=10, doc="the simulated wheel-angle sensor reads this much more "
        "(deg, left positive) with the wheels straight than the machine's calibration says, "
        "beyond the sensor's own small offset; the VCU keeps the machine's calibration")


@dataclass(frozen=True, kw_only=True)
class ScenarioConfig:
    machine: Path
    seed: int = param(ge=0, le=2**31)
    field: FieldConfig
    drive: DriveConfig
    guidance: GuidanceChoice
    faults: tuple[FaultConfig, ...] = param(())
    operator: OperatorConfig = param(OperatorConfig())
    sim: SimConfig = param(SimConfig())
    description: str = param("")
    machine_set: tuple[str, ...] = param(
        (), doc="KEY=VALUE overrides of the machine file, applied before --set machine.*")


@dataclass(frozen=True)
class Scenario:
    """A loaded scenario with its machine (after every override)."""

    config: ScenarioConfig
    machine: MachineConfig
    path: Path


def _find_upward(start: Path, rel: str) -> Path | None:
    """``rel`` looked up from ``start`` and each of its parents."""
    for d in [start, *start.parents]:
        cand = d / rel
        if cand.is_file():
            return cand
    return None


def load_scenario(path: Path, overrides: list[str] | None = None) -> Scenario:
    """Load a scenario and its machine file, applying ``--set`` overrides.

    ``machine:`` is looked up from the scenario's folder upward, so both
    ``config/machines/x.yaml`` (from the project) and ``../machines/x.yaml``
    work. :raises ConfigError: every problem, with file, line and key.
    """
    node = compose_file(path)
    mach_over: list[tuple[str, str]] = []
    for item in overrides or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError([ConfigProblem("--set", 1, item, "expected KEY=VALUE")])
        if key.startswith("machine."):
            mach_over.append((key[len("machine."):], value))
        else:
            set_path(node, key, value, f"--set {key}")
    m_node = mapping_get(node, "machine")
    if not isinstance(m_node, ScalarNode) or not m_node.value:
        raise ConfigError([ConfigProblem(str(path), 1, "machine", "missing key (a machine file)")])
    found = _find_upward(path.resolve().parent, str(m_node.value))
    if found is None:
        line = int(m_node.start_mark.line) + 1
        raise ConfigError([ConfigProblem(str(path), line, "machine",
                                         f"{m_node.value} not found from {path.parent} upward")])
    m_node.value = str(found)
    ssrc = Source(str(path))
    scen = build(ScenarioConfig, node, ssrc, path.parent)
    mnode = compose_machine(found)
    if not isinstance(mnode, MappingNode):
        raise ConfigError([ConfigProblem(str(found), 1, "", "not a mapping")])
    for item in scen.machine_set:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ConfigError([ConfigProblem(str(path), 1, "machine_set",
                                             f"{item!r}: expected KEY=VALUE")])
        set_path(mnode, key, value, f"{path}: machine_set {key}")
    for key, value in mach_over:
        set_path(mnode, key, value, f"--set machine.{key}")
    machine, msrc = build_machine(mnode, found)
    problems = camera_problems(scen, machine, msrc, ssrc)
    if problems:
        raise ConfigError(problems)
    return Scenario(scen, machine, path)


#: ``sim.render_scale: auto``: the blocks the rays go through, coarsest first, and the
#: fewest rays a frame keeps across and down
AUTO_RENDER_SCALES = (4, 2, 1)
AUTO_MIN_RAYS = (160, 100)
#: the coarsest flat blocks within the simulator's tolerance (bench/render_tolerance.py):
#: ``auto``'s largest for a renderer without sloped blocks (the column renderer)
AUTO_FLAT_SCALE_MAX = 2
#: the renderers that make sloped blocks (drivers/sim/render.py)
SLOPED_RENDERERS = ("wavefront",)


def render_scale(setting: str | int, width_px: int, height_px: int,
                 renderer: str = "wavefront") -> int:
    """The side of the pixel blocks the simulated camera casts a ray through (px) for
    ``sim.render_scale``, the frame size and ``sim.renderer``: a number as it is;
    ``auto`` the coarsest of :data:`AUTO_RENDER_SCALES` that divides the frame and
    leaves at least :data:`AUTO_MIN_RAYS` rays across and down (at most
    :data:`AUTO_FLAT_SCALE_MAX` for a renderer without sloped blocks)."""
    if setting != "auto":
        return int(setting)
    for k in AUTO_RENDER_SCALES:
        if renderer not in SLOPED_RENDERERS and k > AUTO_FLAT_SCALE_MAX:
            continue
        if (width_px % k == 0 and height_px % k == 0 and width_px // k >= AUTO_MIN_RAYS[0]
                and height_px // k >= AUTO_MIN_RAYS[1]):
            return k
    return 1


def render_blocks(setting: str, scale: int, renderer: str = "wavefront") -> str:
    """How the simulated camera fills a ray's block (flat, sloped) for
    ``sim.render_blocks``, the block side ``scale`` (px) and ``sim.renderer``."""
    if setting != "auto":
        return setting
    return "sloped" if scale >= 4 and renderer in SLOPED_RENDERERS else "flat"


def camera_problems(scen: ScenarioConfig, machine: MachineConfig, msrc: Source,
                    ssrc: Source) -> list[ConfigProblem]:
    """The simulated camera against the machine's frame (located in the machine file):
    ``sim.render_scale`` must divide the frame size, and the matched camera needs a
    frame wider than its search range and no larger than the OAK-D's; sloped blocks
    need a renderer that makes them (located in the scenario's source ``ssrc``)."""
    cam, sim = machine.camera, scen.sim
    out: list[ConfigProblem] = []
    if sim.render_blocks == "sloped" and sim.renderer not in SLOPED_RENDERERS:
        out.append(ssrc.problem("sim.render_blocks", f"sloped blocks need the "
                                f"{' or '.join(SLOPED_RENDERERS)} renderer (sim.renderer: "
                                f"{sim.renderer})"))
    scale = render_scale(sim.render_scale, cam.width_px, cam.height_px, sim.renderer)
    for key, size in (("width_px", cam.width_px), ("height_px", cam.height_px)):
        if size % scale:
            out.append(msrc.problem(f"camera.{key}", f"{size} px is not a multiple of the "
                                    f"scenario's sim.render_scale ({scale})"))
    if sim.camera.model == "matched":
        from drivers.sim.matched import MatcherSettings, frame_problems

        out += [msrc.problem(f"camera.{key}", why) for key, why in
                frame_problems(cam.width_px, cam.height_px, MatcherSettings.of(cam))]
    return out
