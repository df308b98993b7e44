"""RTK measurements against the guidance line (spec section 4).

Each new fix becomes the control point's position (the antenna's lever arm
removed, turned by the heading and the roll when a roll source is
configured: on 0.4 deg of roll a 2.2 m high antenna moves 1.5 cm sideways),
its cross-track error, and its heading error when a heading is known (a dual
antenna's HDT, else the course over ground above a minimum speed). A fix is
usable only when it is RTK fixed with corrections younger than the limit;
a fix inconsistent with the last one moved by the speed is a position jump
and is dropped (two in a row: RTK lost). A fix with a non-finite or
impossible number in any field used here (position, speed, course, heading,
roll, sigmas, correction age) is rejected whole (``rtk_bad_fix``) and counted
in ``RtkMemory.bad_fixes``; nothing of it reaches the memory.

With a correction stream configured (an NTRIP client), its own age of the last
RTCM3 frame must be within the limit too (``rtk_no_corrections``): the receiver
may go on saying "fixed" for a while after its corrections stopped.

Hysteresis: once the receiver has said anything but RTK fixed (float, DGPS, no
fix, old corrections, silence, a position jump), RTK fixed must hold for
``fixed_hold_s`` before the fix is usable again (``rtk_settling``), so a fix
flapping beside trees does not flap the steering mode. A receiver that has said
nothing but fixed since the start is trusted at once. The operator's alarm
(``rtk_degraded`` / ``rtk_restored`` events) comes at most once per
``alarm_min_interval_s``; the changes in between are summed into the next one.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

from drivers.samples import CorrectionState, CorrectionStatus, GnssFix
from drivers.settings import Antenna
from pipeline.config.machine import RtkConfig
from pipeline.guidance.lines import LocalFrame, Polyline

QUALITY_RTK_FIXED = 4
SIGMA_BY_QUALITY_M = {4: 0.02, 5: 0.3, 2: 1.0, 1: 3.0}
JUMPS_FOR_LOSS = 2


def wrap(a: float) -> float:
    return math.atan2(math.sin(a), math.cos(a))


@dataclass(frozen=True)
class RtkMemory:
    last_x: float | None = None
    last_y: float | None = None
    last_t_ns: int | None = None
    last_seq: int | None = None
    last_speed: float = 0.0
    last_yaw: float | None = None
    jumps_in_row: int = 0
    last_good_ns: int | None = None
    hint: int | None = None
    course_prev_deg: float | None = None
    bad_fixes: int = 0  # fixes rejected for a non-finite or impossible value
    degraded_seen: bool = False  # the receiver has said something other than RTK fixed
    fixed_since_ns: int | None = None  # the current run of RTK fixed began then
    alarm_state: str = ""  # the operator was last told: "fixed", "degraded" ("": nothing)
    alarm_ns: int | None = None  # and when
    alarm_cur: str = ""  # what the alarm would say now
    alarm_changes: int = 0  # changes of alarm_cur since the last alarm
    #: the last fix taken: (seq, lat, lon)
    last_pos: tuple[int, float | None, float | None] | None = None
    not_fixed_seen: int | None = None  # the reader's count of epochs not RTK fixed, last seen
    jump_ns: tuple[int, ...] = ()  # when the recent dropped jumps came
    dropped_seq: int | None = None  # the last fix dropped as a jump
    jump_events_ns: int | None = None  # the last rtk_jump_dropped event
    jump_events_held: int = 0  # dropped jumps since, not yet told


@dataclass(frozen=True)
class RtkReading:
    """This tick's RTK view. ``usable``: fixed, fresh, young corrections, no jump."""

    usable: bool
    reason: str
    offset_m: float | None = None
    heading_err_rad: float | None = None
    sigma_m: float = 1.0
    yaw_rad: float | None = None
    curvature_per_m: float = 0.0
    x_m: float | None = None
    y_m: float | None = None
    new: bool = False
    t_ns: int | None = None
    reverse: bool = False
    jump: bool = False
    alarm: tuple[str, str] | None = None  # (event code, message) for the operator
    #: a jump's event: "" held back (rate limit), else the count to add to it; None: none
    jump_note: str | None = None


def control_point(x: float, y: float, yaw: float | None, ant: Antenna, roll_rad: float
                  ) -> tuple[float, float]:
    """Ground position of the vehicle reference point from the antenna's (east, north)."""
    if yaw is None:
        return x, y
    # antenna offset in the vehicle frame, the lateral part moved by the roll
    # (roll positive: right side down, so a high antenna moves right)
    ax = ant.x_m
    ay = ant.y_m * math.cos(roll_rad) - ant.z_m * math.sin(roll_rad)
    c, s = math.cos(yaw), math.sin(yaw)
    return x - (c * ax - s * ay), y - (s * ax + c * ay)


def roll_rad(cfg: RtkConfig, fix: GnssFix) -> float | None:
    """The roll to correct the lever arm with (right side down positive); None when
    the configured source (a dual antenna) sent none."""
    if cfg.roll_source == "fixed":
        return math.radians(cfg.roll_fixed_deg)
    if cfg.roll_source == "dual_antenna":
        if fix.roll_deg is None:
            return None
        return math.radians(-fix.roll_deg if cfg.roll_invert else fix.roll_deg)
    return 0.0


def fix_problem(fix: GnssFix) -> str | None:
    """Why a fix cannot be used at all (a number that is not finite or not
    possible), or None. Absent fields (None) are fine."""
    values = {"lat_deg": fix.lat_deg, "lon_deg": fix.lon_deg, "speed_mps": fix.speed_mps,
              "course_deg": fix.course_deg, "heading_deg": fix.heading_deg,
              "roll_deg": fix.roll_deg, "sigma_lat_m": fix.sigma_lat_m,
              "sigma_lon_m": fix.sigma_lon_m, "age_s": fix.age_s}
    for name, v in values.items():
        if v is not None and not math.isfinite(v):
            return f"{name} is {v}"
    if fix.lat_deg is not None and not -90.0 <= fix.lat_deg <= 90.0:
        return f"lat_deg is {fix.lat_deg}"
    if fix.lon_deg is not None and not -180.0 <= fix.lon_deg <= 180.0:
        return f"lon_deg is {fix.lon_deg}"
    for name in ("sigma_lat_m", "sigma_lon_m", "age_s"):
        v = values[name]
        if v is not None and v < 0:
            return f"{name} is {v}"
    return None


#: reasons that say nothing about the fix's quality: they neither start the hold
#: nor reach the operator's alarm (the fix's own quality is still checked)
NEUTRAL_REASONS = frozenset({"ok", "rtk_jump_dropped", "rtk_no_line"})
#: this many dropped jumps within JUMP_WINDOW_S: the receiver is not trusted either
#: (the hold starts); one outlier now and then does not
JUMPS_DEGRADED = 3
JUMP_WINDOW_S = 5.0


def quality_problem(cfg: RtkConfig, fix: GnssFix, corrections: CorrectionStatus | None
                    ) -> str | None:
    """Why this fix is not RTK fixed on young corrections (None: it is)."""
    if fix.quality != QUALITY_RTK_FIXED:
        return "rtk_float" if fix.quality == 5 else "rtk_not_fixed"
    if fix.age_s is not None and not fix.age_s <= cfg.max_correction_age_s:
        return "rtk_correction_age"
    if corrections is not None and corrections.state is not CorrectionState.OFF \
            and not 0.0 <= corrections.age_s <= cfg.max_correction_age_s:
        return "rtk_no_corrections"  # (a status that could not be read: UNKNOWN, age inf)
    return None


def read_fix(cfg: RtkConfig, frame: LocalFrame | None, line: Polyline | None, ant: Antenna,
             mem: RtkMemory, fix: GnssFix | None, alive: bool, now_ns: int,
             corrections: CorrectionStatus | None = None) -> tuple[RtkMemory, RtkReading]:
    """One tick of RTK (pure): the fix against the line, then the hysteresis on RTK
    fixed and the operator's alarm."""
    mem_in = mem
    if fix is not None and fix.seq == mem.last_seq and mem.last_pos is not None \
            and mem.last_pos[0] == fix.seq and (fix.lat_deg, fix.lon_deg) != mem.last_pos[1:]:
        # the same seq with another position (a source that revises a fix in place):
        # a new sample, checked for a jump like any other
        mem_in = replace(mem, last_seq=None)
    m, r = _read_fix(cfg, frame, line, ant, mem_in, fix, alive, now_ns, corrections)
    valid = fix is not None and fix_problem(fix) is None  # (a rejected fix leaves nothing)
    if valid:
        assert fix is not None
        m = replace(m, last_pos=(fix.seq, fix.lat_deg, fix.lon_deg))
    degraded = r.reason not in NEUTRAL_REASONS and not (
        r.reason == "rtk_stale" and mem.last_seq is None)  # no fix yet at the start
    if valid and alive and fix is not None and fix.has_position:
        # the fix's own word, whatever else was wrong with it (a float fix that also
        # jumped is a loss of RTK fixed, not only a dropped sample); a quality reason
        # is already degraded above
        degraded = degraded or (r.reason in NEUTRAL_REASONS
                                and quality_problem(cfg, fix, corrections) is not None)
        # epochs between two ticks that were not RTK fixed (the tick reads the newest)
        seen = mem.not_fixed_seen if mem.not_fixed_seen is not None else 0
        # more epochs not fixed than last time; or fewer: a new reader, whose history
        # is unknown
        degraded = degraded or fix.not_fixed_epochs != seen
        m = replace(m, not_fixed_seen=fix.not_fixed_epochs)
    if r.jump:
        window = int(JUMP_WINDOW_S * 1e9)
        m = replace(m, jump_ns=(*(t for t in m.jump_ns if now_ns - t < window), now_ns))
        degraded = degraded or len(m.jump_ns) >= JUMPS_DEGRADED
    if degraded:
        m = replace(m, degraded_seen=True, fixed_since_ns=None)
    hold_ns = int(cfg.fixed_hold_s * 1e9)
    if r.usable:
        since = m.fixed_since_ns if m.fixed_since_ns is not None else now_ns
        m = replace(m, fixed_since_ns=since)
        if m.degraded_seen and now_ns - since < hold_ns:
            r = replace(r, usable=False, reason="rtk_settling")
        else:
            m = replace(m, last_good_ns=now_ns)
    elif r.reason == "rtk_jump_dropped" and m.degraded_seen and (
            m.fixed_since_ns is None or now_ns - m.fixed_since_ns < hold_ns):
        # a dropped sample in the hold: nothing to bridge (the guides steer on the last
        # good fix through a dropped one only once RTK is trusted)
        r = replace(r, reason="rtk_settling")
    m, r = _jump_events(cfg, m, r, now_ns)
    return _alarm(cfg, m, r, now_ns, degraded)


def _jump_events(cfg: RtkConfig, m: RtkMemory, r: RtkReading, now_ns: int
                 ) -> tuple[RtkMemory, RtkReading]:
    """Dropped jumps reach the operator at most once per ``alarm_min_interval_s``,
    the ones between counted into the next (``jump_note``)."""
    if not r.jump:
        return m, r
    if m.jump_events_ns is not None and now_ns - m.jump_events_ns < int(
            cfg.alarm_min_interval_s * 1e9):
        return replace(m, jump_events_held=m.jump_events_held + 1), replace(r, jump_note="")
    more = f" ({m.jump_events_held + 1} in {(now_ns - m.jump_events_ns) / 1e9:.0f} s)" \
        if m.jump_events_ns is not None and m.jump_events_held else ""
    return (replace(m, jump_events_ns=now_ns, jump_events_held=0),
            replace(r, jump_note=more or " "))


def _alarm(cfg: RtkConfig, m: RtkMemory, r: RtkReading, now_ns: int, degraded: bool
           ) -> tuple[RtkMemory, RtkReading]:
    """The operator's RTK alarm, rate-limited to one per ``alarm_min_interval_s``:
    "degraded" whenever the hold (re)starts (``degraded``, the hysteresis' own
    decision), "fixed" once RTK is usable again."""
    cur = "fixed" if r.usable else "degraded" if degraded else m.alarm_cur
    changes = m.alarm_changes + (1 if cur != m.alarm_cur and m.alarm_cur else 0)
    m = replace(m, alarm_cur=cur, alarm_changes=changes)
    if not cur or cur == m.alarm_state:
        return m, r
    if not m.alarm_state:  # the first state of the run: shown in the status, no alarm
        return replace(m, alarm_state=cur, alarm_ns=now_ns, alarm_changes=0), r
    if m.alarm_ns is not None and now_ns - m.alarm_ns < int(cfg.alarm_min_interval_s * 1e9):
        return m, r  # too soon after the last one: summed into the next
    more = (f" ({changes} changes in {(now_ns - (m.alarm_ns or now_ns)) / 1e9:.0f} s)"
            if changes > 1 else "")
    why = (r.reason if r.reason not in NEUTRAL_REASONS | {"rtk_settling"}
           else "RTK fixed did not hold")
    alarm = (("rtk_restored", f"RTK fixed again{more}") if cur == "fixed" else
             ("rtk_degraded", f"RTK not usable: {why}{more}"))
    return (replace(m, alarm_state=cur, alarm_ns=now_ns, alarm_changes=0),
            replace(r, alarm=alarm))


def _read_fix(cfg: RtkConfig, frame: LocalFrame | None, line: Polyline | None, ant: Antenna,
              mem: RtkMemory, fix: GnssFix | None, alive: bool, now_ns: int,
              corrections: CorrectionStatus | None) -> tuple[RtkMemory, RtkReading]:
    def lost(reason: str, m: RtkMemory) -> tuple[RtkMemory, RtkReading]:
        return m, RtkReading(False, reason)

    if fix is None or not alive:
        return lost("rtk_stale", mem)
    if fix_problem(fix) is not None:
        if fix.seq == mem.last_seq:  # counted when it came
            return mem, RtkReading(False, "rtk_bad_fix")
        return (replace(mem, last_seq=fix.seq, bad_fixes=mem.bad_fixes + 1),
                RtkReading(False, "rtk_bad_fix", new=True))
    if not fix.has_position:
        return lost("rtk_no_fix", mem)
    new = fix.seq != mem.last_seq
    if not new and fix.seq == mem.dropped_seq:
        # the fix dropped as a jump, read again (the tick is faster than the receiver):
        # still dropped, not a sample to steer on
        return mem, RtkReading(False, "rtk_jump_dropped")
    course = fix.course_deg
    speed = fix.speed_mps or 0.0
    reverse = False
    if new and course is not None and mem.course_prev_deg is not None \
            and speed >= cfg.min_course_speed_mps:
        # a vehicle cannot turn more than 120 deg in one fix interval: it reversed
        reverse = abs(wrap(math.radians(course - mem.course_prev_deg))) > math.radians(120)
    if fix.heading_deg is not None:
        yaw: float | None = math.radians(90.0 - fix.heading_deg)
    elif course is not None and speed >= cfg.min_course_speed_mps:
        yaw = math.radians(90.0 - course)
        if reverse or (mem.last_yaw is not None
                       and abs(wrap(yaw - mem.last_yaw)) > math.radians(120)):
            yaw = wrap(yaw + math.pi)  # moving backwards: the body points the other way
    else:
        yaw = mem.last_yaw
    if frame is None or line is None:
        return replace(mem, last_seq=fix.seq, last_speed=speed, last_yaw=yaw,
                       course_prev_deg=course if new else mem.course_prev_deg), \
            RtkReading(False, "rtk_no_line", yaw_rad=yaw, new=new, reverse=reverse)
    assert fix.lat_deg is not None and fix.lon_deg is not None
    ax, ay = frame.to_local(fix.lat_deg, fix.lon_deg)
    roll = roll_rad(cfg, fix)
    if roll is None:  # on a slope the antenna's height moves it sideways
        return replace(mem, last_seq=fix.seq), RtkReading(False, "rtk_no_roll", new=new)
    x, y = control_point(ax, ay, yaw, ant, roll)
    m = replace(mem, last_seq=fix.seq, last_speed=speed, last_yaw=yaw,
                course_prev_deg=course if new else mem.course_prev_deg)
    jump = False
    if new and mem.last_x is not None and mem.last_t_ns is not None and mem.last_y is not None:
        dt = max(0.0, (fix.t_rx_ns - mem.last_t_ns) / 1e9)
        py_yaw = mem.last_yaw if mem.last_yaw is not None else 0.0
        px = mem.last_x + mem.last_speed * dt * math.cos(py_yaw)
        py = mem.last_y + mem.last_speed * dt * math.sin(py_yaw)
        # the speed may be off by a tenth; beyond that and the threshold: a jump
        # (written so that a NaN distance is a jump too)
        if not math.hypot(x - px, y - py) <= cfg.jump_threshold_m + 0.1 * mem.last_speed * dt:
            jump = True
    if jump:
        m = replace(m, jumps_in_row=m.jumps_in_row + 1)
        if m.jumps_in_row >= JUMPS_FOR_LOSS:
            # a real relocation: start again from here
            m = replace(m, last_x=x, last_y=y, last_t_ns=fix.t_rx_ns)
            return m, RtkReading(False, "rtk_position_jump", jump=True, reverse=reverse)
        return (replace(m, dropped_seq=fix.seq),
                RtkReading(False, "rtk_jump_dropped", jump=True, reverse=reverse))
    if new:
        m = replace(m, last_x=x, last_y=y, last_t_ns=fix.t_rx_ns, jumps_in_row=0)
    proj = line.project(x, y, mem.hint)
    m = replace(m, hint=proj.segment)
    herr = None if yaw is None else wrap(yaw - proj.heading_rad)
    sig = SIGMA_BY_QUALITY_M.get(fix.quality, 3.0)
    if fix.sigma_lat_m is not None and fix.sigma_lon_m is not None:
        sig = max(math.hypot(fix.sigma_lat_m, fix.sigma_lon_m) / math.sqrt(2), 1e-3)
    base = RtkReading(False, "", proj.offset_m, herr, sig, yaw, proj.curvature_per_m, x, y,
                      new, fix.t_rx_ns, reverse)
    why = quality_problem(cfg, fix, corrections)
    if why is not None:
        return m, replace(base, reason=why)
    return m, replace(base, usable=True, reason="ok")
