"""The guidance sources: vision, RTK, and both fused, each ending in the
configured steering law.

Every guide is pure: ``update(memory, inputs, health, speed, now)`` returns
the new memory and a :class:`GuidanceEstimate` naming the mode (``vision``,
``rtk``, ``fused`` or ``none``) and the reason for it, so the operator and the
log always know what steers and why.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pipeline import control
from pipeline.config.machine import MachineConfig
from pipeline.guidance import fusion
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.guidance.lines import LocalFrame, Polyline, build_line
from pipeline.guidance.rtk import RtkMemory, RtkReading, read_fix
from pipeline.guidance.vision import VisionMemory, VisionReading, read_camera
from pipeline.perception.detector import Detector
from pipeline.perception.observation import Observation, anchor_on_curve
from pipeline.safety import Event, Severity

if TYPE_CHECKING:
    from pipeline.step import Health, Inputs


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


class VisionGuide:
    """Vision only (``source: rows`` or ``edge``)."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        self.m = machine
        self.detector = detector
        self.steer = Steerer(machine)

    def initial(self) -> GuidanceMemory:
        return VisionMemory()

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int) -> tuple[GuidanceMemory, GuidanceEstimate]:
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


def load_bias(path: Path | None) -> tuple[float, float | None]:
    """(bias, its sigma) saved for this field, or (0, None)."""
    if path is None or not path.is_file():
        return 0.0, None
    try:
        d = json.loads(path.read_text())
        return float(d["bias_m"]), float(d.get("bias_sigma_m", 0.05))
    except (OSError, ValueError, KeyError, TypeError):
        return 0.0, None


def save_bias(path: Path, bias_m: float, sigma_m: float) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps({"bias_m": bias_m, "bias_sigma_m": sigma_m}))
    tmp.replace(path)


@dataclass(frozen=True)
class RtkGuideMemory(GuidanceMemory):
    rtk: RtkMemory = field(default_factory=RtkMemory)
    last_good: RtkReading | None = None
    last_good_ns: int | None = None


class _RtkBase:
    def __init__(self, machine: MachineConfig) -> None:
        self.m = machine
        cfg = machine.guidance.rtk
        self.frame: LocalFrame | None = None
        self.line: Polyline | None = None
        if cfg.line is not None:
            self.frame, self.line = build_line(cfg.line, cfg.projection)
        self.bias_m, self.bias_sigma_m = load_bias(cfg.bias_file)
        self.steer = Steerer(machine)

    def read(self, mem: RtkMemory, inp: Inputs, health: Health, now_ns: int
             ) -> tuple[RtkMemory, RtkReading]:
        return read_fix(self.m.guidance.rtk, self.frame, self.line, self.m.gnss.antenna, mem,
                        inp.fix, health.gnss.alive, now_ns)


class RtkGuide(_RtkBase):
    """RTK only (``source: rtk``): the line, moved by the field's saved bias."""

    def initial(self) -> GuidanceMemory:
        return RtkGuideMemory()

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, RtkGuideMemory)
        rm, r = self.read(mem.rtk, inp, health, now_ns)
        m = replace(mem, rtk=rm)
        hold_ns = int(self.m.guidance.rtk.lost_after_s * 1e9)
        events = _jump_events(r, now_ns)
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
        f = fusion.initial(self.m.guidance.fusion, self.bias_m, self.bias_sigma_m)
        return FusedMemory(filt=f)

    def learned_bias(self, mem: GuidanceMemory) -> tuple[float, float] | None:
        if isinstance(mem, FusedMemory) and mem.filt.initialised:
            return mem.filt.bias_m, mem.filt.bias_sigma_m
        return None

    def on_shutdown(self, mem: GuidanceMemory) -> None:
        """Save the learned row-to-line bias for this field (``rtk.bias_file``)."""
        path = self.m.guidance.rtk.bias_file
        learned = self.learned_bias(mem)
        if path is not None and learned is not None:
            save_bias(path, *learned)

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, FusedMemory)
        g = self.m.guidance
        fc = g.fusion
        vm, vr = read_camera(self.detector, mem.vision, inp, health, now_ns, g.vision_hold_s)
        rm, rr = self.read(mem.rtk, inp, health, now_ns)
        curv = rr.curvature_per_m if rr.offset_m is not None else mem.curvature_per_m
        v = speed_mps or 0.0
        wheel = inp.was.angle_deg if inp.was is not None else 0.0
        f = fusion.predict(mem.filt, fc, now_ns, v, control.yaw_rate(self.m.vehicle, v, wheel),
                           curv)
        events: list[Event] = [*vr.events, *_jump_events(rr, now_ns)]
        rtk_good, vis_good = mem.rtk_good_ns, mem.vision_good_ns
        if rr.usable and rr.new and rr.offset_m is not None:
            f, ok = fusion.measure_rtk(f, fc, rr.offset_m, rr.heading_err_rad, rr.sigma_m)
            if ok:
                rtk_good = now_ns
        o = vr.observation
        if (o is not None and o.found and o.line_offset_m is not None
                and o.quality >= g.vision_min_quality):
            # the rows curve with the RTK line: take that curvature out of the
            # straight fit, or the bias learns the curve; and filter the line where
            # vision anchored it, so the heading's error is not extrapolated
            xa, ya, hd = anchor_on_curve(o, curv)
            f, ok = fusion.measure_vision(f, fc, -ya, None if hd is None else -hd, o.quality,
                                          x_anchor_m=xa)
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


def _jump_events(r: RtkReading, now_ns: int) -> tuple[Event, ...]:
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
    return fusion.FilterState(f.x, tuple(P.reshape(-1)), f.t_ns, False, 0, 0)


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


