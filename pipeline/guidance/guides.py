"""The guidance sources: vision, RTK, and both fused, each ending in the
configured steering law.

Every guide is pure: ``update(memory, inputs, health, speed, now)`` returns
the new memory and a :class:`GuidanceEstimate` naming the mode (``vision``,
``rtk``, ``fused`` or ``none``) and the reason for it, so the operator and the
log always know what steers and why.

Every guide derives from :class:`CheckedGuide`, whose ``update`` passes each
estimate through :func:`finite_estimate`: an estimate with ``ok`` carries a
finite offset, heading error and target angle, or it is turned into
``ok=False`` (reason ``guidance_nonfinite``) with an event. The fused filter
is reset to its prior when its state is ever not finite, and the learned bias
is bounded (:func:`check_bias`) when it is read and when it is saved.
"""

from __future__ import annotations

import json
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline import control
from pipeline.config.loader import read_regular
from pipeline.config.machine import MachineConfig
from pipeline.guidance import fusion
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory, finite_estimate
from pipeline.guidance.lines import LocalFrame, Polyline, build_line
from pipeline.guidance.rtk import RtkMemory, RtkReading, read_fix
from pipeline.guidance.vision import VisionMemory, VisionReading, read_camera
from pipeline.perception.detector import Detector
from pipeline.perception.observation import Observation, anchor_on_curve
from pipeline.safety import Event, Severity

if TYPE_CHECKING:
    from pipeline.step import Health, Inputs

log = logging.getLogger("rowpilot.guidance")

class CheckedGuide:
    """Base of every guide: ``update`` is :meth:`estimate` with
    :func:`finite_estimate` applied, so no guide can steer on a NaN."""

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int) -> tuple[GuidanceMemory, GuidanceEstimate]:
        m, est = self.estimate(mem, inp, health, speed_mps, now_ns)
        return m, finite_estimate(est, now_ns)

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        raise NotImplementedError


class Steerer:
    """The control law with latency compensation (limits are the step's)."""

    def __init__(self, machine: MachineConfig) -> None:
        self.m = machine

    def angle_deg(self, track: control.Track, t_meas_ns: int | None, inp: Inputs,
                  speed_mps: float | None, now_ns: int) -> float:
        v = speed_mps or 0.0
        wheel = inp.was.angle_deg if inp.was is not None else 0.0
        c = self.m.control
        if c.latency_compensation:
            age = 0.0 if t_meas_ns is None else max(0.0, (now_ns - t_meas_ns) / 1e9)
            track = control.predict(track, self.m.vehicle, v, wheel, age + c.command_latency_s)
        return control.steer_deg(c, self.m.vehicle, track, v)


def vision_track(o: Observation) -> control.Track:
    """The vehicle against the rows (or edge line) an observation sees."""
    assert o.line_offset_m is not None
    return control.Track(-o.line_offset_m, -(o.heading_rad or 0.0), 0.0, o.nav_point_m)


def _vision_ok(r: VisionReading, min_quality: float) -> bool:
    return r.held is not None and r.held.quality >= min_quality


class VisionGuide(CheckedGuide):
    """Vision only (``source: rows`` or ``edge``)."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        self.m = machine
        self.detector = detector
        self.steer = Steerer(machine)

    def initial(self) -> GuidanceMemory:
        return VisionMemory()

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, VisionMemory)
        g = self.m.guidance
        m, r = read_camera(self.detector, mem, inp, health, now_ns, g.vision_hold_s)
        if not _vision_ok(r, g.vision_min_quality):
            reason = r.reason if r.held is None else "vision_low_quality"
            return m, GuidanceEstimate(ok=False, mode="none", reason=reason,
                                       observation=r.observation, events=r.events)
        o = r.held
        assert o is not None
        track = vision_track(o)
        angle = self.steer.angle_deg(track, o.t_capture_ns, inp, speed_mps, now_ns)
        return m, GuidanceEstimate(
            ok=True, mode="vision", reason="ok", lateral_offset_m=track.offset_m,
            heading_error_rad=track.heading_err_rad, target_angle_deg=angle,
            quality=o.quality, observation=r.observation, events=r.events)


# The learned row-to-line bias, as read from and written to ``rtk.bias_file``.
# A planter that drove a quarter of a row off its line planted the neighbour's
# row: a larger bias is a filter that locked onto the wrong row, not a planting
# offset. In edge mode the machine file has no row spacing: 30-inch corn's.
BIAS_LIMIT_ROW_FRACTION = 0.25
EDGE_ROW_SPACING_M = 0.76
BIAS_SIGMA_FLOOR_M = 1e-4  # a smaller (positive) sigma is raised to this: it would freeze the bias
BIAS_SIGMA_MAX_M = 10.0  # FusionConfig.bias_prior_m's own maximum
BIAS_DEFAULT_SIGMA_M = 0.05  # a file without a sigma (an older one)
MAX_BIAS_FILE_BYTES = 4096


class BiasFileError(ValueError):
    """A bias (read or about to be saved) outside the bounds; the message says why."""


def bias_limit_m(machine: MachineConfig) -> float:
    """The largest row-to-line bias believed: a quarter of the row spacing."""
    rows = machine.perception.rows
    spacing = rows.row_spacing_m if rows is not None else EDGE_ROW_SPACING_M
    return BIAS_LIMIT_ROW_FRACTION * spacing


def check_bias(bias_m: Any, sigma_m: Any, limit_m: float) -> str | None:
    """Why (bias, sigma) cannot be used, or None: both plain finite numbers,
    ``|bias| <= limit_m``, ``0 < sigma <= BIAS_SIGMA_MAX_M``."""
    for name, v in (("bias_m", bias_m), ("bias_sigma_m", sigma_m)):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            return f"{name} is {v!r}, not a number"
        if not math.isfinite(v):
            return f"{name} is {v!r}, not a finite number"
    if not abs(bias_m) <= limit_m:
        return (f"bias_m {bias_m:g} m is beyond {limit_m:g} m (a quarter of the row "
                "spacing): the filter followed the wrong row")
    if not 0.0 < sigma_m <= BIAS_SIGMA_MAX_M:
        return f"bias_sigma_m {sigma_m:g} m is outside (0, {BIAS_SIGMA_MAX_M:g}] m"
    return None


def load_bias(path: Path | None, limit_m: float) -> tuple[float, float | None]:
    """(bias, its sigma) saved for this field, or (0, None): the prior, also when
    the file is unreadable or out of bounds (logged; never raised)."""
    if path is None or not path.exists():
        return 0.0, None

    def refuse(why: str) -> tuple[float, float | None]:
        log.warning("bias file %s refused (%s): starting from the prior", path, why)
        return 0.0, None

    try:
        d = json.loads(read_regular(path, MAX_BIAS_FILE_BYTES).decode("utf-8"))
    except (OSError, ValueError) as exc:
        return refuse(f"{type(exc).__name__}: {exc}")
    if not isinstance(d, dict) or "bias_m" not in d:
        return refuse("not an object with bias_m")
    bias, sigma = d["bias_m"], d.get("bias_sigma_m", BIAS_DEFAULT_SIGMA_M)
    why = check_bias(bias, sigma, limit_m)
    if why is not None:
        return refuse(why)
    return float(bias), max(float(sigma), BIAS_SIGMA_FLOOR_M)


def save_bias(path: Path, bias_m: float, sigma_m: float, limit_m: float) -> None:
    """Write (bias, sigma) for the next start, atomically.

    :raises BiasFileError: when they fail :func:`check_bias` (nothing is written).
    """
    why = check_bias(bias_m, sigma_m, limit_m)
    if why is not None:
        raise BiasFileError(f"{path}: not saved: {why}")
    tmp = path.with_suffix(path.suffix + ".tmp")
    sigma = max(float(sigma_m), BIAS_SIGMA_FLOOR_M)
    tmp.write_text(json.dumps({"bias_m": float(bias_m), "bias_sigma_m": sigma},
                              allow_nan=False))
    tmp.replace(path)


@dataclass(frozen=True)
class RtkGuideMemory(GuidanceMemory):
    rtk: RtkMemory = field(default_factory=RtkMemory)
    last_good: RtkReading | None = None
    last_good_ns: int | None = None


class _RtkBase(CheckedGuide):
    def __init__(self, machine: MachineConfig) -> None:
        self.m = machine
        cfg = machine.guidance.rtk
        self.frame: LocalFrame | None = None
        self.line: Polyline | None = None
        if cfg.line is not None:
            self.frame, self.line = build_line(cfg.line, cfg.projection)
        self.bias_limit_m = bias_limit_m(machine)
        self.bias_m, self.bias_sigma_m = load_bias(cfg.bias_file, self.bias_limit_m)
        self.steer = Steerer(machine)

    def read(self, mem: RtkMemory, inp: Inputs, health: Health, now_ns: int
             ) -> tuple[RtkMemory, RtkReading]:
        return read_fix(self.m.guidance.rtk, self.frame, self.line, self.m.gnss.antenna, mem,
                        inp.fix, health.gnss.alive, now_ns)


class RtkGuide(_RtkBase):
    """RTK only (``source: rtk``): the line, moved by the field's saved bias."""

    def initial(self) -> GuidanceMemory:
        return RtkGuideMemory()

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, RtkGuideMemory)
        rm, r = self.read(mem.rtk, inp, health, now_ns)
        m = replace(mem, rtk=rm)
        hold_ns = int(self.m.guidance.rtk.lost_after_s * 1e9)
        events = _rtk_events(r, now_ns)
        if r.usable:
            m = replace(m, last_good=r, last_good_ns=now_ns)
        elif (r.reason in ("rtk_jump_dropped",) and mem.last_good is not None
              and mem.last_good_ns is not None and now_ns - mem.last_good_ns <= hold_ns):
            r = mem.last_good  # a dropped sample: steer on the last good one, predicted
        else:
            return m, GuidanceEstimate(ok=False, mode="none", reason=r.reason,
                                       detail={"rtk": r}, events=events)
        assert r.offset_m is not None
        track = control.Track(r.offset_m - self.bias_m, r.heading_err_rad or 0.0,
                              r.curvature_per_m)
        angle = self.steer.angle_deg(track, r.t_ns, inp, speed_mps, now_ns)
        return m, GuidanceEstimate(
            ok=True, mode="rtk", reason="ok", lateral_offset_m=track.offset_m,
            heading_error_rad=track.heading_err_rad, target_angle_deg=angle,
            quality=1.0 / (1.0 + r.sigma_m * 100), detail={"rtk": r, "bias_m": self.bias_m},
            events=events)


@dataclass(frozen=True)
class FusedMemory(GuidanceMemory):
    vision: VisionMemory = field(default_factory=VisionMemory)
    rtk: RtkMemory = field(default_factory=RtkMemory)
    filt: fusion.FilterState = field(default_factory=fusion.FilterState)
    rtk_good_ns: int | None = None
    vision_good_ns: int | None = None
    curvature_per_m: float = 0.0
    mode: str = "none"


class FusedGuide(_RtkBase):
    """Vision and RTK in one filter (``source: fused``)."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        super().__init__(machine)
        self.detector = detector

    def initial(self) -> GuidanceMemory:
        return FusedMemory(filt=self.prior())

    def prior(self) -> fusion.FilterState:
        """The filter at the start: the field's saved bias (or none) and nothing else."""
        return fusion.initial(self.m.guidance.fusion, self.bias_m, self.bias_sigma_m)

    def learned_bias(self, mem: GuidanceMemory) -> tuple[float, float] | None:
        if isinstance(mem, FusedMemory) and mem.filt.initialised:
            return mem.filt.bias_m, mem.filt.bias_sigma_m
        return None

    def on_shutdown(self, mem: GuidanceMemory) -> None:
        """Save the learned row-to-line bias for this field (``rtk.bias_file``);
        a bias out of bounds is logged and not saved (the old file stays)."""
        path = self.m.guidance.rtk.bias_file
        learned = self.learned_bias(mem)
        if path is not None and learned is not None:
            try:
                save_bias(path, *learned, self.bias_limit_m)
            except BiasFileError as exc:
                log.error("%s", exc)

    def _guard(self, f: fusion.FilterState, now_ns: int, stage: str, events: list[Event]
               ) -> fusion.FilterState:
        """``f``, or the prior (with an event) when any of it is not finite."""
        if fusion.is_finite(f):
            return f
        events.append(Event(now_ns, "fusion_reset", Severity.WARNING,
                            f"the fusion filter's state is not finite after {stage}: "
                            "reset to the prior"))
        return replace(self.prior(), t_ns=now_ns, rejected_nonfinite=f.rejected_nonfinite,
                       resets=f.resets + 1)

    def _measured(self, before: fusion.FilterState, after: fusion.FilterState, source: str,
                  now_ns: int, events: list[Event]) -> fusion.FilterState:
        if after.rejected_nonfinite > before.rejected_nonfinite:
            events.append(Event(now_ns, f"{source}_nonfinite", Severity.WARNING,
                                f"a non-finite {source} measurement was rejected"))
        return self._guard(after, now_ns, f"the {source} update", events)

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, FusedMemory)
        g = self.m.guidance
        fc = g.fusion
        vm, vr = read_camera(self.detector, mem.vision, inp, health, now_ns, g.vision_hold_s)
        rm, rr = self.read(mem.rtk, inp, health, now_ns)
        curv = rr.curvature_per_m if rr.offset_m is not None else mem.curvature_per_m
        v = speed_mps or 0.0
        wheel = inp.was.angle_deg if inp.was is not None else 0.0
        events: list[Event] = [*vr.events, *_rtk_events(rr, now_ns)]
        f = self._guard(mem.filt, now_ns, "the last tick", events)
        f = fusion.predict(f, fc, now_ns, v, control.yaw_rate(self.m.vehicle, v, wheel), curv)
        f = self._measured(mem.filt, f, "motion", now_ns, events)
        rtk_good, vis_good = mem.rtk_good_ns, mem.vision_good_ns
        if rr.usable and rr.new and rr.offset_m is not None:
            f0 = f
            f, ok = fusion.measure_rtk(f, fc, rr.offset_m, rr.heading_err_rad, rr.sigma_m)
            f = self._measured(f0, f, "rtk", now_ns, events)
            if ok:
                rtk_good = now_ns
        o = vr.observation
        if (o is not None and o.found and o.line_offset_m is not None
                and o.quality >= g.vision_min_quality):
            # the rows curve with the RTK line: take that curvature out of the
            # straight fit, or the bias learns the curve; and filter the line where
            # vision anchored it, so the heading's error is not extrapolated
            xa, ya, hd = anchor_on_curve(o, curv)
            f0 = f
            f, ok = fusion.measure_vision(f, fc, -ya, None if hd is None else -hd, o.quality,
                                          x_anchor_m=xa)
            f = self._measured(f0, f, "vision", now_ns, events)
            if ok:
                vis_good = now_ns
        hold_r = int(g.rtk.lost_after_s * 1e9)
        hold_v = int(g.vision_hold_s * 1e9)
        rtk_ok = (rtk_good is not None and now_ns - rtk_good <= hold_r
                  and f.gated_rtk < fc.max_gated and rr.reason != "rtk_position_jump"
                  and (rr.usable or rr.reason in ("rtk_jump_dropped",)))
        vis_ok = (vis_good is not None and now_ns - vis_good <= hold_v
                  and f.gated_vision < fc.max_gated and health.camera.alive)
        if f.gated_vision >= fc.max_gated and not rtk_ok:
            f = _reset_offset(f)  # vision alone disagrees with an old state: follow vision
        if f.gated_rtk >= fc.max_gated and not vis_ok:
            f = _reset_offset(f)
        mode = ("fused" if rtk_ok and vis_ok else "vision" if vis_ok else
                "rtk" if rtk_ok else "none")
        reason = "ok" if mode == "fused" else (
            (rr.reason if rr.reason != "ok" else "rtk_gated") if mode == "vision" else
            (vr.reason if vr.reason != "ok" else "vision_gated") if mode == "rtk" else
            f"{rr.reason}+{vr.reason}")
        if mode != mem.mode and mem.mode != "none":
            sev = Severity.WARNING if mode != "fused" else Severity.INFO
            events.append(Event(now_ns, f"mode_{mode}", sev, reason))
        m = FusedMemory(vm, rm, f, rtk_good, vis_good, curv, mode)
        if mode == "none" or not f.initialised:
            return m, GuidanceEstimate(ok=False, mode="none", reason=reason,
                                       observation=o, events=tuple(events))
        e, psi, b = f.x
        track = control.Track(e - b, psi, curv)
        angle = self.steer.angle_deg(track, now_ns, inp, speed_mps, now_ns)
        q = o.quality if o is not None else None
        return m, GuidanceEstimate(
            ok=True, mode=mode, reason=reason, lateral_offset_m=e - b, heading_error_rad=psi,
            target_angle_deg=angle, quality=q, observation=o, events=tuple(events),
            detail={"bias_m": b, "bias_sigma_m": f.bias_sigma_m, "rtk_offset_m": e})


def _rtk_events(r: RtkReading, now_ns: int) -> tuple[Event, ...]:
    if r.reason == "rtk_bad_fix" and r.new:
        return (Event(now_ns, "rtk_bad_fix", Severity.WARNING,
                      "GNSS fix with a non-finite or impossible value: rejected"),)
    if r.reason == "rtk_jump_dropped":
        return (Event(now_ns, "rtk_jump_dropped", Severity.WARNING,
                      "GNSS position jumped against the motion: sample dropped"),)
    if r.reason == "rtk_position_jump":
        return (Event(now_ns, "rtk_position_jump", Severity.WARNING,
                      "GNSS position jumped twice in a row: RTK lost"),)
    return ()


def _reset_offset(f: fusion.FilterState) -> fusion.FilterState:
    P = f.P
    P[0, :] = 0.0
    P[:, 0] = 0.0
    P[0, 0] = fusion.BIG
    return replace(f, p=tuple(P.reshape(-1)), initialised=False, gated_vision=0, gated_rtk=0)


def build(machine: MachineConfig, detector: Detector | None) -> Any:
    """The guide for ``machine.guidance.source`` (vision needs a detector)."""
    src = machine.guidance.source or machine.perception.mode
    if src in ("rows", "edge"):
        assert detector is not None
        return VisionGuide(machine, detector)
    if src == "rtk":
        return RtkGuide(machine)
    assert detector is not None
    return FusedGuide(machine, detector)


