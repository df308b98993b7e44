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

import functools
import json
import logging
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from drivers.frozen import evolve
from pipeline import control
from pipeline.config.loader import read_regular
from pipeline.config.machine import MIN_AB_LENGTH_M, GeoPoint, MachineConfig, ground_distance_m
from pipeline.guidance import fusion, rowlock
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory, finite_estimate
from pipeline.guidance.lines import LocalFrame, Polyline, build_line
from pipeline.guidance.rtk import (
    QUALITY_RTK_FIXED,
    RtkMemory,
    RtkReading,
    control_point,
    fix_problem,
    read_fix,
    roll_rad,
)
from pipeline.guidance.saved import (
    ActiveLine,
    LineState,
    SavedLine,
    default_folder,
    geometry,
    load_folder,
)
from pipeline.guidance.vision import RowFollow, VisionMemory, VisionReading, read_camera
from pipeline.inputs import LINE_ACTIONS, OperatorRequest, Reply
from pipeline.perception.detector import Detector
from pipeline.perception.observation import Observation, anchor_on_curve
from pipeline.safety import Event, Severity

if TYPE_CHECKING:
    from pipeline.inputs import Health, Inputs

log = logging.getLogger("rowpilot.guidance")

class CheckedGuide:
    """Base of every guide: ``update`` is :meth:`estimate` with
    :func:`finite_estimate` applied, so no guide can steer on a NaN."""

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        m, est = self.estimate(mem, inp, health, speed_mps, now_ns, engaged)
        return m, finite_estimate(est, now_ns)

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int, engaged: bool = False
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


@functools.lru_cache(maxsize=64)
def _limits(speed_bucket_mps: float, machine: MachineConfig, spacing_m: float
            ) -> tuple[float, float]:
    return rowlock.engage_limits(speed_bucket_mps, machine, spacing_m)


NOT_LOCKED = ("row_not_locked", "vision has not locked an inter-row (it needs the rows' heading)")
LIMITS_SPEED_STEP_MPS = 0.5  # the status line's engage limits, computed per this much speed
ENGAGE_FRAMES = 3  # accepted frames the engage rules hold on (the newest ones)
ENGAGE_FRAME_MAX_AGE_S = 1.0  # and no older than this


def following(f: RowFollow) -> rowlock.Approach | None:
    """The approach the law follows: the running one, or, not engaged, the one the
    rules accepted this tick (so the tick that engages already steers along it)."""
    return f.approach if f.engaged else f.plan


class RowFollower:
    """The row lock, the engage rules and the approach, for one machine (rows mode)."""

    def __init__(self, machine: MachineConfig) -> None:
        assert machine.perception.rows is not None
        self.m = machine
        self.cfg = machine.guidance.row_lock
        self.w = machine.perception.rows.row_spacing_m
        self.x_axle = machine.vehicle.fixed_axle_x_m
        self.fit = rowlock.fit_problem(machine.vehicle, self.cfg, self.w)

    def limits(self, speed_mps: float) -> tuple[float, float]:
        """(largest heading in deg, largest offset in m) an engage may start from: the
        smaller of those at the two ends of this speed's ``LIMITS_SPEED_STEP_MPS``
        band, within the engage speeds; (0, 0) outside them."""
        veh = self.m.vehicle
        if not math.isfinite(speed_mps) or not 0 <= speed_mps <= veh.max_engage_speed_mps:
            return 0.0, 0.0  # no engage at this speed (or going backwards)
        step = LIMITS_SPEED_STEP_MPS
        v = max(speed_mps, veh.min_engage_speed_mps)
        lo = max(math.floor(v / step) * step, veh.min_engage_speed_mps)
        hi = min(math.ceil(v / step) * step, veh.max_engage_speed_mps)
        a, b = _limits(lo, self.m, self.w), _limits(hi, self.m, self.w)
        return min(a[0], b[0]), min(a[1], b[1])

    def observe(self, f: RowFollow, o: Observation | None, speed_mps: float, yaw_rad_s: float,
                now_ns: int, engaged: bool, relock_near_m: float | None = None,
                hold_s: float | None = None) -> tuple[RowFollow, list[Event], bool]:
        """The lock after this tick's (usable) observation ``o``: (follow state,
        events, lock lost). ``relock_near_m``: where another source puts the vehicle
        against the inter-row (fused: the RTK line), for a lock lost while engaged.
        Engaged, the lock is lost when vision disagrees for ``lost_after_s``, or when
        the held estimate (``hold_s``) runs out while it disagrees."""
        cfg = self.cfg
        events: list[Event] = []
        lock, ok_ns = f.lock, f.ok_ns
        lost = False
        why = ""
        recent = f.recent
        if o is not None:
            assert o.line_offset_m is not None
            t = o.t_capture_ns if o.t_capture_ns is not None else now_ns
            lock = rowlock.predict(lock, t, speed_mps, yaw_rad_s)
            prev = lock
            psi = None if o.heading_rad is None else -o.heading_rad
            x_meas = o.nav_point_m[0] if o.nav_point_m is not None else 0.0
            before = lock.disagree_since_ns
            lock, verdict = rowlock.measure(lock, -o.line_offset_m, psi, x_meas, t, engaged,
                                            cfg, self.w, self.x_axle, relock_near_m)
            if verdict.accepted:
                ok_ns = now_ns
                jumped = (not engaged and prev.locked
                          and abs(lock.e_m - prev.e_m) > cfg.gate_row_fraction * self.w)
                frame = (lock.t_ns or t, lock.e_m, lock.psi_rad)
                # frames of another inter-row, or of before a jump, are no history
                recent = (frame,) if jumped else (*recent, frame)[-ENGAGE_FRAMES:]
            elif engaged and before is None and lock.locked:
                what = (f"an inter-row {verdict.residual_m * 100:+.0f} cm off the locked one"
                        if math.isfinite(verdict.residual_m) else "no plausible inter-row")
                events.append(Event(now_ns, "row_rejected", Severity.WARNING,
                                    f"vision saw {what}: not followed"))
            if verdict.lost:
                lost = True
                why = f"vision disagreed with the locked row for {cfg.lost_after_s:g} s"
        if (not lost and engaged and lock.disagree_since_ns is not None
                and hold_s is not None and not self.fresh(evolve(f, lock=lock, ok_ns=ok_ns),
                                                          now_ns, hold_s)):
            lost = True
            why = f"vision disagreed with the locked row until the {hold_s:g} s hold ran out"
        if lost:
            events.append(Event(now_ns, "row_lock_lost", Severity.WARNING, why))
            lock, ok_ns, recent = rowlock.RowLock(), None, ()
        return evolve(f, lock=lock, ok_ns=ok_ns, recent=recent), events, lost

    @staticmethod
    def recent(f: RowFollow, now_ns: int) -> list[tuple[int, float, float]]:
        """The lock's last frames young enough for the engage rules."""
        return [fr for fr in f.recent if (now_ns - fr[0]) / 1e9 <= ENGAGE_FRAME_MAX_AGE_S]

    def fresh(self, f: RowFollow, now_ns: int, hold_s: float) -> bool:
        """The lock took a measurement within ``hold_s``."""
        return f.lock.locked and f.ok_ns is not None and (now_ns - f.ok_ns) / 1e9 <= hold_s

    def advance(self, f: RowFollow, speed_mps: float, wheel_deg: float, now_ns: int,
                engaged: bool, pose: tuple[float, float] | None, why_no_pose: tuple[str, str],
                need_frames: bool = True
                ) -> tuple[RowFollow, list[Event], tuple[tuple[str, str], ...]]:
        """The approach after this tick: (follow state, events, entry blockers).

        Engaged: the approach accepted at the engage runs on with the distance
        travelled, and ends (``row_acquired``) where its plan does. Not engaged:
        the engage rules on ``pose`` (offset m, heading rad against the locked
        inter-row, now) and, when the pose is vision's (``need_frames``), on the
        lock's last frames; no pose: ``why_no_pose`` blocks.
        """
        events: list[Event] = []
        approach, s_m, s_t = f.approach, f.s_m, f.s_t_ns
        blockers: tuple[tuple[str, str], ...] = ()
        plan = None
        if engaged:
            if not f.engaged:  # the engagement starts: the approach the rules accepted
                approach, s_m = f.plan, 0.0
            if s_t is not None:
                s_m += abs(speed_mps) * max(0, now_ns - s_t) / 1e9
            if approach is not None and s_m >= approach.length_m:
                events.append(Event(now_ns, "row_acquired", Severity.INFO,
                                    f"approach of {approach.length_m:.1f} m over"))
                approach = None
        else:
            approach, s_m = None, 0.0
            if self.fit is not None:
                blockers = (("engage_rows_do_not_fit", self.fit),)
            elif pose is None:
                blockers = (why_no_pose,)
            elif need_frames and len(self.recent(f, now_ns)) < ENGAGE_FRAMES:
                blockers = (("row_lock_settling", f"the row lock has taken "
                             f"{len(self.recent(f, now_ns))} of the {ENGAGE_FRAMES} frames "
                             f"it needs within {ENGAGE_FRAME_MAX_AGE_S:g} s"),)
            elif abs(speed_mps) >= self.m.vehicle.min_engage_speed_mps:
                # slower: the supervisor refuses anyway (speed_out_of_range); no plan
                blockers, plan = self._rules(f, pose, speed_mps, wheel_deg, now_ns)
        return (evolve(f, engaged=engaged, approach=approach, s_m=s_m, s_t_ns=now_ns,
                       plan=plan), events, blockers)

    def _rules(self, f: RowFollow, pose: tuple[float, float], speed_mps: float,
               wheel_deg: float, now_ns: int
               ) -> tuple[tuple[tuple[str, str], ...], rowlock.Approach | None]:
        """The engage rules on the pose now and on each of the last frames the lock
        took, carried to now with the motion (one noisy frame must not decide): the
        first refusal, or the plan from ``pose``."""
        p = rowlock.plan_approach(pose[0], pose[1], speed_mps, wheel_deg, self.m, self.w)
        if p.refusal is not None:
            return (p.refusal,), None
        yaw = control.yaw_rate(self.m.vehicle, speed_mps, wheel_deg)
        for t, e, psi in self.recent(f, now_ns):
            old = rowlock.predict(rowlock.RowLock(True, e, psi, t), now_ns, speed_mps, yaw)
            q = rowlock.plan_approach(old.e_m, old.psi_rad, speed_mps, wheel_deg, self.m,
                                      self.w)
            if q.refusal is not None:
                code, msg = q.refusal
                return ((code, f"{msg} (on a frame {(now_ns - t) / 1e9:.1f} s old)"),), None
        return (), p.approach

    def track(self, f: RowFollow, speed_mps: float, now_ns: int,
              nav: tuple[float, float] | None) -> control.Track:
        """The vehicle against what it follows (the approach, else the locked
        inter-row), at the lock's time."""
        lock = f.lock
        approach = following(f)
        if approach is None:
            return control.Track(lock.e_m, lock.psi_rad, 0.0, nav)
        t = lock.t_ns if lock.t_ns is not None else now_ns
        s = f.s_m - abs(speed_mps) * max(0, now_ns - t) / 1e9
        ld = control.lookahead_m(self.m.control, speed_mps)
        er, hr, k = rowlock.reference(approach, s, ld)
        return control.Track(lock.e_m - er, lock.psi_rad - hr, k, None)


def _seen(o: Observation | None) -> str:
    """``vision_<reason>`` for a frame perception found nothing in, or ""."""
    if o is None or o.found or o.reason == "ok":
        return ""
    return f"vision_{o.reason}"


class VisionGuide(CheckedGuide):
    """Vision only (``source: rows`` or ``edge``); rows are followed through the row
    lock (:class:`RowFollower`)."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        self.m = machine
        self.detector = detector
        self.steer = Steerer(machine)
        self.rows = (RowFollower(machine) if machine.perception.mode == "rows"
                     and machine.perception.rows is not None else None)

    def initial(self) -> GuidanceMemory:
        return VisionMemory(follow=RowFollow() if self.rows is not None else None)

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int, engaged: bool = False
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, VisionMemory)
        g = self.m.guidance
        m, r = read_camera(self.detector, mem, inp, health, now_ns, g.vision_hold_s)
        if self.rows is not None:
            return self._rows(m, r, inp, health, speed_mps, now_ns, engaged)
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

    def _rows(self, m: VisionMemory, r: VisionReading, inp: Inputs, health: Health,
              speed_mps: float | None, now_ns: int, engaged: bool
              ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert self.rows is not None
        g = self.m.guidance
        v = speed_mps or 0.0
        wheel = inp.was.angle_deg if inp.was is not None else 0.0
        yaw = control.yaw_rate(self.m.vehicle, v, wheel)
        o = r.observation
        usable = (o if o is not None and o.found and o.line_offset_m is not None
                  and o.quality >= g.vision_min_quality else None)
        f0 = m.follow if m.follow is not None else RowFollow()
        f, ev, lost = self.rows.observe(f0, usable, v, yaw, now_ns, engaged,
                                        hold_s=g.vision_hold_s)
        fresh = self.rows.fresh(f, now_ns, g.vision_hold_s) and health.camera.alive
        pose = None
        if fresh:
            now_lock = rowlock.predict(f.lock, now_ns, v, yaw)
            pose = (now_lock.e_m, now_lock.psi_rad)
        f, ev2, blockers = self.rows.advance(f, v, wheel, now_ns, engaged, pose, NOT_LOCKED)
        m = evolve(m, follow=f)
        events = (*r.events, *ev, *ev2)
        held = m.last
        detail = {"row_lock": f.lock, "approach": f.approach}
        if lost or not fresh or held is None:
            reason = ("row_lock_lost" if lost else _seen(o) or r.reason if r.reason != "ok"
                      else "row_not_locked" if not f.lock.locked else "vision_row_rejected")
            seen = _seen(o)
            if blockers and blockers[0][0] == NOT_LOCKED[0] and seen:
                blockers = ((NOT_LOCKED[0], f"{NOT_LOCKED[1]}: perception says "
                             f"{seen.removeprefix('vision_')}"),)
            return m, GuidanceEstimate(ok=False, mode="none", reason=reason,
                                       observation=o, events=events, detail=detail,
                                       entry_blockers=blockers)
        nav = None
        if held.nav_point_m is not None:
            nav = (held.nav_point_m[0], held.nav_point_m[1] + f.lock.shift_rows * self.rows.w)
        track = self.rows.track(f, v, now_ns, nav)
        angle = self.steer.angle_deg(track, f.lock.t_ns, inp, speed_mps, now_ns)
        return m, GuidanceEstimate(
            ok=True, mode="vision", reason="ok", lateral_offset_m=f.lock.e_m,
            heading_error_rad=f.lock.psi_rad, target_angle_deg=angle, quality=held.quality,
            observation=o, events=events, detail=detail, entry_blockers=blockers)


# The learned row-to-line bias, as read from and written to ``rtk.bias_file``.
# A planter that drove a quarter of a row off its line planted the neighbour's
# row: a larger bias is a filter that locked onto the wrong row, not a planting
# offset. In edge mode the machine file has no row spacing: 30-inch corn's.
BIAS_LIMIT_ROW_FRACTION = 0.25
BIAS_SEEN_GAIN = 0.3  # the frames' implied bias, averaged (about 3 frames)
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
    lines: LineState = field(default_factory=LineState)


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

    def read(self, mem: RtkMemory, inp: Inputs, health: Health, now_ns: int,
             active: ActiveLine | None = None) -> tuple[RtkMemory, RtkReading]:
        frame, line = ((active.frame, active.polyline) if active is not None
                       else (self.frame, self.line))
        return read_fix(self.m.guidance.rtk, frame, line, self.m.gnss.antenna, mem,
                        inp.fix, health.gnss.alive, now_ns, inp.corrections)


class RtkGuide(_RtkBase):
    """RTK only (``source: rtk``): the line, moved by the field's saved bias; or the
    line set or picked on the operator's screen, moved by the nudges."""

    def __init__(self, machine: MachineConfig,
                 saved_lines: dict[str, SavedLine] | None = None) -> None:
        super().__init__(machine)
        self.saved_lines: dict[str, SavedLine] = (
            saved_lines if saved_lines is not None else
            load_folder(default_folder(machine.operator.lines_dir),
                        machine.guidance.rtk.projection))

    def initial(self) -> GuidanceMemory:
        return RtkGuideMemory()

    def estimate(self, mem: GuidanceMemory, inp: Inputs, health: Health,
                 speed_mps: float | None, now_ns: int, engaged: bool = False
                 ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, RtkGuideMemory)
        replies: tuple[Reply, ...] = ()
        if inp.requests:
            mem, replies = self._line_requests(mem, inp, health, engaged)
        m, est = self._estimate(mem, inp, health, speed_mps, now_ns)
        if m.lines == LineState():  # untouched by the screen: the outputs as ever
            return m, evolve(est, replies=replies) if replies else est
        line = self._line_detail(m.lines)
        detail = dict(est.detail) if isinstance(est.detail, dict) else {}
        if line is not None:
            detail["line"] = line
        return m, evolve(est, replies=replies, detail=detail)

    def _line_detail(self, ls: LineState) -> dict[str, Any] | None:
        """The line for the screen (None: no line at all)."""
        if ls.active is None and self.line is None:
            return ({"name": None, "kind": None, "a_pending": True, "nudge_m": 0.0}
                    if ls.a_point is not None else None)
        if ls.active is not None:
            sl = ls.active.line
            name, kind, origin = sl.name, sl.kind, ls.active.origin
            pts = [list(p) for p in sl.points[:2]] if sl.kind != "path" else []
            heading = sl.heading_deg
        else:
            cfg = self.m.guidance.rtk.line
            assert cfg is not None
            name, kind, origin = "machine file", cfg.kind, "machine"
            pts = [[q.lat_deg, q.lon_deg] for q in (cfg.a, cfg.b) if q is not None]
            heading = cfg.heading_deg
        return {"name": name, "kind": kind, "origin": origin, "points": pts,
                "heading_deg": heading, "nudge_m": ls.nudge_m,
                "a_pending": ls.a_point is not None}

    def _here(self, mem: RtkGuideMemory, inp: Inputs, health: Health
              ) -> tuple[float, float, float | None] | str:
        """The control point now (lat, lon, yaw rad or None), or why it is unknown."""
        fix = inp.fix
        cfg = self.m.guidance.rtk
        if fix is None or not health.gnss.alive:
            return "no live GNSS fix"
        if fix_problem(fix) is not None or fix.lat_deg is None or fix.lon_deg is None:
            return "the GNSS fix is not usable"
        if fix.quality != QUALITY_RTK_FIXED:
            return f"a line needs RTK fixed (the receiver says quality {fix.quality})"
        yaw = mem.rtk.last_yaw
        ant = self.m.gnss.antenna
        if yaw is None and (ant.x_m != 0.0 or ant.y_m != 0.0):
            return "the heading is not known yet: drive a few metres first"
        roll = roll_rad(cfg, fix)
        if roll is None:
            return "no roll from the receiver (guidance.rtk.roll_source)"
        frame = LocalFrame(fix.lat_deg, fix.lon_deg, cfg.projection)
        x, y = control_point(0.0, 0.0, yaw, ant, roll)
        lat, lon = frame.to_geodetic(x, y)
        return lat, lon, yaw

    def _line_requests(self, mem: RtkGuideMemory, inp: Inputs, health: Health,
                       engaged: bool) -> tuple[RtkGuideMemory, tuple[Reply, ...]]:
        """The screen's line actions, in order: each changes ``mem.lines`` or is
        refused with the reason. Only a nudge (and marking A) while engaged: a new
        line under a steering machine is a jump of the target."""
        op = self.m.operator
        replies: list[Reply] = []
        nudged = False
        for r in inp.requests:
            if r.action not in LINE_ACTIONS:
                continue
            ls = mem.lines

            def no(why: str, r: OperatorRequest = r) -> None:
                replies.append(Reply(r.id, r.action, False, why))

            def yes(msg: str, r: OperatorRequest = r) -> None:
                replies.append(Reply(r.id, r.action, True, msg))

            if r.action == "nudge":
                if ls.active is None and self.line is None:
                    no("no line to nudge")
                    continue
                if nudged:  # a flood of nudges must not jump the line
                    no(f"one nudge per tick ({1.0 / self.m.service.rate_hz:g} s)")
                    continue
                nudged = True
                assert isinstance(r.value, float)
                new = ls.nudge_m + r.value * op.nudge_step_m
                if abs(new) > op.max_nudge_m + 1e-9:
                    no(f"the nudges are at their limit ({op.max_nudge_m * 100:.0f} cm, "
                       "operator.max_nudge_m)")
                    continue
                new = round(new, 6)
                mem = replace(mem, lines=replace(ls, nudge_m=new))
                side = "left" if r.value > 0 else "right"
                yes(f"line moved {op.nudge_step_m * 100:.0f} cm {side} "
                    f"(now {new * 100:+.0f} cm)")
                continue
            if r.action != "set_a" and engaged:
                no("disengage before changing the line")
                continue
            if r.action == "clear_line":
                mem = replace(mem, lines=replace(ls, active=None, a_point=None, nudge_m=0.0))
                mem = replace(mem, rtk=_new_frame(mem.rtk), last_good=None)
                yes("back to the machine file's line" if self.line is not None
                    else "no line")
                continue
            if r.action == "pick_line":
                sl = self.saved_lines.get(str(r.value))
                if sl is None:
                    no(f"no saved line {r.value!r}")
                    continue
                mem = self._follow(mem, sl, "saved")
                yes(f"following the saved line {sl.name}")
                continue
            here = self._here(mem, inp, health)
            if isinstance(here, str):
                no(here)
                continue
            lat, lon, yaw = here
            if r.action == "set_a":
                mem = replace(mem, lines=replace(ls, a_point=(lat, lon)))
                yes(f"A set at {lat:.7f}, {lon:.7f}; drive to B")
            elif r.action == "set_a_heading":
                if yaw is None:
                    no("the heading is not known yet: drive a few metres first")
                    continue
                heading = (90.0 - math.degrees(yaw)) % 360.0
                sl = SavedLine(f"screen-{ls.lines_set + 1}", "a_heading", ((lat, lon),),
                               round(heading, 6))
                mem = self._follow(mem, sl, "screen")
                yes(f"line A+heading {heading:.1f} deg set")
            else:  # set_b
                if ls.a_point is None:
                    no("set A first")
                    continue
                a = GeoPoint(lat_deg=ls.a_point[0], lon_deg=ls.a_point[1])
                length = ground_distance_m(a, GeoPoint(lat_deg=lat, lon_deg=lon))
                if not length >= MIN_AB_LENGTH_M:
                    no(f"B is {length:.1f} m from A: drive at least {MIN_AB_LENGTH_M:g} m "
                       "from A before setting B")
                    continue
                sl = SavedLine(f"screen-{ls.lines_set + 1}", "ab", (ls.a_point, (lat, lon)))
                mem = self._follow(mem, sl, "screen")
                yes(f"line AB set ({length:.0f} m)")
        return mem, tuple(replies)

    def _follow(self, mem: RtkGuideMemory, sl: SavedLine, origin: str) -> RtkGuideMemory:
        frame, poly = geometry(sl, self.m.guidance.rtk.projection)
        ls = mem.lines
        return replace(mem, rtk=_new_frame(mem.rtk), last_good=None, lines=LineState(
            active=ActiveLine(sl, frame, poly, origin), a_point=None, nudge_m=0.0,
            lines_set=ls.lines_set + (origin == "screen")))

    def _estimate(self, mem: RtkGuideMemory, inp: Inputs, health: Health,
                  speed_mps: float | None, now_ns: int
                  ) -> tuple[RtkGuideMemory, GuidanceEstimate]:
        ls = mem.lines
        rm, r = self.read(mem.rtk, inp, health, now_ns, ls.active)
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
        # the field's bias belongs to the machine file's line; a screen's line has none
        bias = self.bias_m if ls.active is None else 0.0
        track = control.Track(r.offset_m - bias - ls.nudge_m, r.heading_err_rad or 0.0,
                              r.curvature_per_m)
        angle = self.steer.angle_deg(track, r.t_ns, inp, speed_mps, now_ns)
        return m, GuidanceEstimate(
            ok=True, mode="rtk", reason="ok", lateral_offset_m=track.offset_m,
            heading_error_rad=track.heading_err_rad, target_angle_deg=angle,
            quality=1.0 / (1.0 + r.sigma_m * 100), detail={"rtk": r, "bias_m": bias},
            events=events)


def _new_frame(m: RtkMemory) -> RtkMemory:
    """The RTK memory for another line's frame: what was measured in the old frame
    (the last position, the nearest segment, a dropped jump) forgotten; the
    receiver's history (the RTK fixed hysteresis, the alarms) kept."""
    return replace(m, last_x=None, last_y=None, last_t_ns=None, hint=None, jumps_in_row=0,
                   dropped_seq=None)


@dataclass(frozen=True)
class FusedMemory(GuidanceMemory):
    vision: VisionMemory = field(default_factory=VisionMemory)
    rtk: RtkMemory = field(default_factory=RtkMemory)
    filt: fusion.FilterState = field(default_factory=fusion.FilterState)
    rtk_good_ns: int | None = None
    vision_good_ns: int | None = None
    curvature_per_m: float = 0.0
    mode: str = "none"
    follow: RowFollow | None = None  # rows mode: the row lock and the approach
    bias_out: bool = False  # vision disagreed with a healthy RTK about the row: not used
    bias_at_engage: float | None = None  # the learned bias when this engagement began
    bias_seen: float | None = None  # the bias the last frames imply (vision against RTK)


class FusedGuide(_RtkBase):
    """Vision and RTK in one filter (``source: fused``)."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        super().__init__(machine)
        self.detector = detector
        self.rows = (RowFollower(machine) if machine.perception.mode == "rows"
                     and machine.perception.rows is not None else None)

    def initial(self) -> GuidanceMemory:
        return FusedMemory(filt=self.prior(),
                           follow=RowFollow() if self.rows is not None else None)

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
                 speed_mps: float | None, now_ns: int, engaged: bool = False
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
        usable = (o is not None and o.found and o.line_offset_m is not None
                  and o.quality >= g.vision_min_quality)
        fol = mem.follow
        bias_seen = mem.bias_seen if engaged else None
        shift_m = 0.0
        disagree: tuple[str, str] | None = None
        if self.rows is not None and fol is not None:
            yaw = control.yaw_rate(self.m.vehicle, v, wheel)
            hint = None
            if engaged and f.initialised and rtk_ok_now(rr):
                hint = f.x[0] - f.x[2]  # the fused offset from the rows, RTK-borne
            fol, ev, _ = self.rows.observe(fol, o if usable else None, v, yaw, now_ns, engaged,
                                           hint)
            events += ev
            usable = usable and fol.ok_ns == now_ns  # the lock took it
            shift_m = fol.lock.shift_rows * self.rows.w
        # vision and a healthy RTK fix disagree about the row: vision's rows more than the
        # bias limit (a quarter of the spacing) from the RTK line, or the filter refusing
        # a fixed, unjumped RTK fix again and again (vision dragged it away: a camera
        # that moved). RTK keeps the row: vision is not used until the engagement ends
        why_out = ""
        if f.initialised and abs(f.x[2]) > self.bias_limit_m:
            why_out = (f"vision's rows are {f.x[2] * 100:+.0f} cm from the RTK line, beyond "
                       f"{self.bias_limit_m * 100:.0f} cm")
        elif f.gated_rtk >= fc.max_gated and rr.usable and rr.reason == "ok":
            why_out = "the filter, led by vision, refuses a fixed RTK fix"
        elif (engaged and mem.bias_at_engage is not None and mem.bias_seen is not None
              and abs(mem.bias_seen - mem.bias_at_engage) > fc.max_bias_change_m):
            why_out = (f"the rows moved {(mem.bias_seen - mem.bias_at_engage) * 100:+.0f} cm "
                       "against the RTK line since the engage")
        bias_out = mem.bias_out or bool(why_out)
        if bias_out and not mem.bias_out:
            events.append(Event(now_ns, "row_lock_lost", Severity.WARNING,
                                f"{why_out}: vision not used, RTK keeps the row"))
            # the offset and the bias start again from RTK and the field's saved bias
            # (the heading is kept: RTK may not measure it)
            f = _reset_offset(_reset_bias(f, self.prior()))
            if rr.usable and rr.new and rr.offset_m is not None:
                f, _ = fusion.measure_rtk(f, fc, rr.offset_m, rr.heading_err_rad, rr.sigma_m)
                rtk_good = now_ns
        if bias_out and not engaged:
            bias_out = False  # a new engagement: vision may join again
        if usable and not bias_out:
            assert o is not None
            # the rows curve with the RTK line: take that curvature out of the
            # straight fit, or the bias learns the curve; and filter the line where
            # vision anchored it, so the heading's error is not extrapolated
            xa, ya, hd = anchor_on_curve(o, curv)
            e_vis = -ya - shift_m  # against the locked inter-row
            if self.rows is not None and f.initialised and rr.usable:
                e_p, psi_p, b_p = f.x
                rows_off = round((e_vis - (e_p - b_p + psi_p * xa)) / self.rows.w)
                if rows_off != 0:  # the RTK line's row is not the one the wheels are in
                    disagree = ("engage_rows_disagree_rtk",
                                f"the inter-row the wheels are in is {rows_off:+d} rows from "
                                "the one the RTK line leads along")
            if rr.usable and rr.new and rr.offset_m is not None:
                # the bias this frame alone implies (the RTK line's offset minus the rows'),
                # averaged over a few frames: the rows moving against the line shows here
                # long before the filter's slowly walking bias follows
                now_bias = rr.offset_m - (e_vis - f.x[1] * xa)
                bias_seen = (now_bias if bias_seen is None
                             else bias_seen + BIAS_SEEN_GAIN * (now_bias - bias_seen))
            f0 = f
            f, ok = fusion.measure_vision(f, fc, e_vis, None if hd is None else -hd, o.quality,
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
                  and f.gated_vision < fc.max_gated and health.camera.alive and not bias_out)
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
        e, psi, b = f.x
        steerable = mode != "none" and f.initialised
        blockers: tuple[tuple[str, str], ...] = ()
        detail: dict[str, Any] = {"bias_m": b, "bias_sigma_m": f.bias_sigma_m,
                                  "rtk_offset_m": e}
        if self.rows is not None and fol is not None:
            pose = (e - b, psi) if steerable else None
            fol, ev, blockers = self.rows.advance(
                fol, v, wheel, now_ns, engaged, pose,
                ("fused_not_ready", f"no source steers: {reason}"),
                need_frames=mode in ("vision", "fused"))
            events += ev
            if disagree is not None and not engaged:
                blockers = (*blockers, disagree)
            detail.update(row_lock=fol.lock, approach=fol.approach)
        at_engage = (None if not engaged else mem.bias_at_engage
                     if mem.bias_at_engage is not None else b if f.initialised else None)
        if at_engage is None:
            bias_seen = None
        elif bias_seen is None:
            bias_seen = at_engage
        m = FusedMemory(vm, rm, f, rtk_good, vis_good, curv, mode, fol, bias_out, at_engage,
                        bias_seen)
        if not steerable:
            return m, GuidanceEstimate(ok=False, mode="none", reason=reason,
                                       observation=o, events=tuple(events), detail=detail,
                                       entry_blockers=blockers)
        track = control.Track(e - b, psi, curv)
        approach = following(fol) if fol is not None else None
        if fol is not None and approach is not None:
            ld = control.lookahead_m(self.m.control, v)
            er, hr, k = rowlock.reference(approach, fol.s_m, ld)
            track = control.Track(e - b - er, psi - hr, curv + k)
        angle = self.steer.angle_deg(track, now_ns, inp, speed_mps, now_ns)
        q = o.quality if o is not None else None
        return m, GuidanceEstimate(
            ok=True, mode=mode, reason=reason, lateral_offset_m=e - b, heading_error_rad=psi,
            target_angle_deg=angle, quality=q, observation=o, events=tuple(events),
            detail=detail, entry_blockers=blockers)


def rtk_ok_now(r: RtkReading) -> bool:
    """This tick's fix is one RTK may steer on."""
    return bool(r.usable and r.offset_m is not None)


def _rtk_events(r: RtkReading, now_ns: int) -> tuple[Event, ...]:
    alarm = () if r.alarm is None else (
        Event(now_ns, r.alarm[0], Severity.WARNING if r.alarm[0] == "rtk_degraded"
              else Severity.INFO, r.alarm[1]),)
    return alarm + _fix_events(r, now_ns)


def _fix_events(r: RtkReading, now_ns: int) -> tuple[Event, ...]:
    if r.reason == "rtk_bad_fix" and r.new:
        return (Event(now_ns, "rtk_bad_fix", Severity.WARNING,
                      "GNSS fix with a non-finite or impossible value: rejected"),)
    if r.jump and r.reason != "rtk_position_jump":
        if not r.jump_note:  # held back by the rate limit (or no note: none)
            return ()
        return (Event(now_ns, "rtk_jump_dropped", Severity.WARNING,
                      "GNSS position jumped against the motion: sample dropped"
                      + r.jump_note.rstrip()),)
    if r.reason == "rtk_position_jump":
        return (Event(now_ns, "rtk_position_jump", Severity.WARNING,
                      "GNSS position jumped twice in a row: RTK lost"),)
    return ()


def _reset_bias(f: fusion.FilterState, prior: fusion.FilterState) -> fusion.FilterState:
    """``f`` with the row-to-line bias and its variance back at the prior's."""
    P = f.P
    P[2, :] = 0.0
    P[:, 2] = 0.0
    P[2, 2] = prior.P[2, 2]
    return replace(f, x=(f.x[0], f.x[1], prior.x[2]), p=tuple(P.reshape(-1).tolist()))


def _reset_offset(f: fusion.FilterState) -> fusion.FilterState:
    P = f.P
    P[0, :] = 0.0
    P[:, 0] = 0.0
    P[0, 0] = fusion.BIG
    return replace(f, p=tuple(P.reshape(-1)), initialised=False, gated_vision=0, gated_rtk=0)


def build(machine: MachineConfig, detector: Detector | None,
          saved_lines: dict[str, SavedLine] | None = None) -> Any:
    """The guide for ``machine.guidance.source`` (vision needs a detector).
    ``saved_lines``: the lines the screen may pick (None: read from the folder)."""
    src = machine.guidance.source or machine.perception.mode
    if src in ("rows", "edge"):
        assert detector is not None
        return VisionGuide(machine, detector)
    if src == "rtk":
        return RtkGuide(machine, saved_lines)
    assert detector is not None
    return FusedGuide(machine, detector)




def saved_lines_of(guide: Any) -> dict[str, SavedLine]:
    """The saved lines the screen may pick (a wrapped guide's too; {}: none)."""
    inner = getattr(guide, "guide", guide)
    saved = getattr(inner, "saved_lines", None)
    return dict(saved) if isinstance(saved, dict) else {}


def saved_line_names(guide: Any) -> list[str]:
    """The names of the saved lines the screen may pick."""
    return sorted(saved_lines_of(guide))
