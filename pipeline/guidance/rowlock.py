"""Row lock: which inter-row vision follows, the engage rules, and the approach.

Crop rows are periodic: the detector finds *an* inter-row (the trough nearest
the middle of its map, 4.5 m ahead), and a machine pointing more than half a
row spacing across over that distance sees the neighbour's. So the inter-row
is chosen once, where the wheels are, and kept:

* **Identity.** While the machine is not engaged, each found observation
  locks the inter-row whose centre is nearest the fixed axle (the offset at x =
  0 extrapolated along the rows' heading to the axle, taken modulo the row
  spacing). Once engaged the lock is kept: the estimate of the vehicle against
  the locked inter-row (offset at the reference point, heading) moves with the
  vehicle's own motion between frames (speed and yaw rate), and each new
  measurement is unwrapped by whole row spacings to the candidate nearest that
  prediction. A measurement still more than ``gate_row_fraction`` of a spacing
  off is rejected and counted, never taken as a jump; rejections for
  ``lost_after_s`` are ``row_lock_lost``.
* **Engage rules** (:func:`plan_approach`): from the vehicle's offset and
  heading against the locked inter-row, the approach is a quintic in distance
  along the rows, from the present offset and heading to the inter-row centre
  with zero heading and curvature, as short as the machine allows (its
  curvature at most ``acquire_max_wheel_angle_deg``'s, its curvature rate at
  ``acquire_rate_fraction`` of the wheel's rate at this speed). Every tyre
  (both axles, both sides) must stay ``tyre_clearance_m`` clear of the row
  lines, now and along the whole approach; otherwise engaging is refused, with
  the tyre and the distance in the message. The rows' lines lie half a spacing
  either side of each inter-row centre.
* **Approach** (:func:`reference`): while engaged, the law follows the
  planned path (offset, tangent and the curvature to its point a look-ahead
  on), not a step to the inter-row centre; the approach ends where the plan
  does (``row_acquired``).

All of it is pure and uses only ``+ - * /``, ``sqrt`` and :mod:`math` on
scalars, so a recording replays it bit for bit.

Frames: vehicle offset ``e`` (m, the reference point left of the inter-row
centre positive) and heading ``psi`` (rad, vehicle minus rows, left positive),
as :class:`pipeline.control.Track`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.frozen import evolve
from pipeline import control
from pipeline.config.machine import MachineConfig, RowLockConfig, VehicleConfig

APPROACH_SAMPLES = 33  # points along a candidate approach checked for the tyres
APPROACH_CANDIDATES = 24  # approach lengths tried, geometric from acquire_min_m to _max_m
MAX_OFFSET_SPACINGS = 4.0  # a measured offset beyond this many spacings is no row
MAX_HEADING_DEG = 45.0  # nor one this far across the rows
MAX_AHEAD_M = 50.0  # nor a line read farther ahead than this
MAX_YAW_RATE_RAD_S = 2.0  # a yaw rate beyond this is taken as this (no tractor turns faster)
MAX_PLAN_HEADING_DEG = 30.0  # no approach is planned from farther across the rows
MM_ROUNDING = 1e-6  # a clearance of 9.9999999 mm (float error) reads as 10 mm
LIMIT_BISECTIONS = 7  # for the status line's engage limits (1/128 of the range)
SIM_SUBSTEPS = 4  # kinematic steps per control tick in the engage rule's prediction
SIM_CANDIDATES = 3  # approaches (the shortest within the limits) checked in closed loop
MAX_LIMIT_DEG = 20.0  # the heading limit is searched up to this
APPROACH_SETTLE_S = 1.0  # the prediction runs on this long after the approach's end


@dataclass(frozen=True)
class RowLock:
    """The locked inter-row and the vehicle against it.

    :ivar locked: an inter-row is chosen.
    :ivar e_m: the reference point's offset from the locked inter-row centre (m).
    :ivar psi_rad: vehicle heading minus the rows' (rad).
    :ivar t_ns: when ``e_m`` and ``psi_rad`` hold (a capture time, or a prediction's).
    :ivar shift_rows: whole row spacings the last measurement was moved by.
    :ivar accepted: measurements taken; ``rejected``: refused (nearer another row).
    :ivar disagree_since_ns: the first rejection of the current run of them.
    """

    locked: bool = False
    e_m: float = 0.0
    psi_rad: float = 0.0
    t_ns: int | None = None
    last_ok_ns: int | None = None
    shift_rows: int = 0
    accepted: int = 0
    rejected: int = 0
    disagree_since_ns: int | None = None


@dataclass(frozen=True)
class Verdict:
    """What :func:`measure` made of one measurement."""

    accepted: bool
    shift_rows: int  # whole spacings added to the measured offset
    residual_m: float  # measured (unwrapped) minus predicted offset
    lost: bool  # the disagreement has lasted lost_after_s


def predict(lock: RowLock, t_ns: int, speed_mps: float, yaw_rate_rad_s: float) -> RowLock:
    """The lock moved to ``t_ns`` with the vehicle's motion (straight rows assumed
    between frames: their curvature comes back with the next heading)."""
    if lock.t_ns is None or not lock.locked or t_ns <= lock.t_ns:
        return lock
    if not (math.isfinite(speed_mps) and math.isfinite(yaw_rate_rad_s)):
        speed_mps, yaw_rate_rad_s = 0.0, 0.0
    yaw_rate_rad_s = max(-MAX_YAW_RATE_RAD_S, min(MAX_YAW_RATE_RAD_S, yaw_rate_rad_s))
    dt = (t_ns - lock.t_ns) / 1e9
    psi2 = lock.psi_rad + yaw_rate_rad_s * dt
    e2 = lock.e_m + speed_mps * math.sin(0.5 * (lock.psi_rad + psi2)) * dt
    return evolve(lock, e_m=e2, psi_rad=psi2, t_ns=t_ns)


def nearest_axle_shift(e_m: float, psi_rad: float, x_axle_m: float, spacing_m: float) -> int:
    """Whole spacings ``k`` such that ``e - k w`` puts the fixed axle nearest an
    inter-row centre: the inter-row the wheels are in."""
    e_axle = e_m + x_axle_m * math.tan(psi_rad)
    return round(e_axle / spacing_m)


def plausible(e_m: float, psi_rad: float | None, x_meas_m: float, spacing_m: float) -> bool:
    """A measurement a camera could make: finite, within ``MAX_OFFSET_SPACINGS``
    spacings and ``MAX_HEADING_DEG`` of the rows, read ahead of the vehicle."""
    if not (math.isfinite(e_m) and math.isfinite(x_meas_m)) or abs(x_meas_m) > MAX_AHEAD_M:
        return False
    if psi_rad is not None and not (math.isfinite(psi_rad)
                                    and abs(psi_rad) <= math.radians(MAX_HEADING_DEG)):
        return False
    return abs(e_m) <= MAX_OFFSET_SPACINGS * spacing_m


def measure(lock: RowLock, e_m: float, psi_rad: float | None, x_meas_m: float,
            t_ns: int, engaged: bool, cfg: RowLockConfig, spacing_m: float,
            x_axle_m: float, relock_near_m: float | None = None) -> tuple[RowLock, Verdict]:
    """One measurement of the vehicle against *an* inter-row: offset ``e_m`` at
    the reference point (read at ``x_meas_m`` ahead when the heading is unknown),
    heading ``psi_rad`` or None; ``lock`` already predicted to ``t_ns``.

    Not engaged: the inter-row nearest the fixed axle is locked (a measurement
    without a heading cannot say which that is: not taken). Engaged: unwrapped to
    the candidate nearest the prediction, gated. Engaged with the lock lost,
    nothing is locked again until the engagement ends, unless another source
    says where the inter-row is (``relock_near_m``, the offset from it: the RTK
    line in fused mode); then only within the gate of that. A measurement that
    is not :func:`plausible` is rejected.
    """
    w = spacing_m
    if not plausible(e_m, psi_rad, x_meas_m, w):
        return _reject(lock, t_ns, engaged and lock.locked, 0, math.inf, cfg)
    if engaged and not lock.locked:
        if relock_near_m is None or psi_rad is None or not math.isfinite(relock_near_m):
            return lock, Verdict(False, 0, 0.0, False)
        k = round((e_m - relock_near_m) / w)
        if abs(e_m - k * w - relock_near_m) > cfg.gate_row_fraction * w:
            return lock, Verdict(False, k, e_m - k * w - relock_near_m, False)
        return _lock_on(lock, e_m, psi_rad, t_ns, k, w)
    if not engaged:
        if psi_rad is None:
            return lock, Verdict(False, 0, 0.0, False)
        return _lock_on(lock, e_m, psi_rad, t_ns, nearest_axle_shift(e_m, psi_rad, x_axle_m, w),
                        w)
    psi_p = lock.psi_rad
    if psi_rad is not None and abs(psi_rad - psi_p) > math.radians(cfg.gate_heading_deg):
        # a heading that jumped: taken, it would carry the lock sideways between frames
        return _reject(lock, t_ns, True, 0, math.inf, cfg)
    if psi_rad is None:
        # only the line's position x_meas ahead is known (the vehicle is e + x tan(psi)
        # off it there): compare it there, and carry it back along the predicted heading
        ahead = x_meas_m * math.tan(psi_p)
        k = round((e_m - (lock.e_m + ahead)) / w)
        e_u = e_m - k * w - ahead
    else:
        k = round((e_m - lock.e_m) / w)
        e_u = e_m - k * w
    resid = e_u - lock.e_m
    if abs(resid) <= cfg.gate_row_fraction * w:
        new = evolve(lock, e_m=e_u, psi_rad=psi_p if psi_rad is None else psi_rad,
                     t_ns=t_ns, last_ok_ns=t_ns, shift_rows=k, accepted=lock.accepted + 1,
                     disagree_since_ns=None)
        return new, Verdict(True, k, resid, False)
    return _reject(lock, t_ns, True, k, resid, cfg)


def _lock_on(lock: RowLock, e_m: float, psi_rad: float, t_ns: int, k: int, w: float
             ) -> tuple[RowLock, Verdict]:
    """A new lock on the inter-row ``k`` spacings from the measured one."""
    new = RowLock(True, e_m - k * w, psi_rad, t_ns, t_ns, k, lock.accepted + 1,
                  lock.rejected, None)
    return new, Verdict(True, k, 0.0, False)


def _reject(lock: RowLock, t_ns: int, counts: bool, k: int, resid: float,
            cfg: RowLockConfig) -> tuple[RowLock, Verdict]:
    """A measurement refused; engaged (``counts``), the disagreement runs on."""
    if not counts:
        return evolve(lock, rejected=lock.rejected + 1), Verdict(False, k, resid, False)
    since = lock.disagree_since_ns if lock.disagree_since_ns is not None else t_ns
    new = evolve(lock, rejected=lock.rejected + 1, disagree_since_ns=since)
    lost = (t_ns - since) / 1e9 >= cfg.lost_after_s
    return new, Verdict(False, k, resid, lost)


# ------------------------------------------------------------------ the approach

def _basis(u: float) -> tuple[float, float, float, float, float, float, float, float]:
    """Quintic blends at ``u`` in [0, 1]: h0 (1 -> 0, flat ends) and h1 (unit slope
    at 0 -> 0), with their first, second and third derivatives in u."""
    u2 = u * u
    u3 = u2 * u
    h0 = 1.0 - 10.0 * u3 + 15.0 * u3 * u - 6.0 * u3 * u2
    d0 = -30.0 * u2 + 60.0 * u3 - 30.0 * u3 * u
    dd0 = -60.0 * u + 180.0 * u2 - 120.0 * u3
    ddd0 = -60.0 + 360.0 * u - 360.0 * u2
    h1 = u - 6.0 * u3 + 8.0 * u3 * u - 3.0 * u3 * u2
    d1 = 1.0 - 18.0 * u2 + 32.0 * u3 - 15.0 * u3 * u
    dd1 = -36.0 * u + 96.0 * u2 - 60.0 * u3
    ddd1 = -36.0 + 192.0 * u - 180.0 * u2
    return h0, d0, dd0, ddd0, h1, d1, dd1, ddd1


_U = tuple(i / (APPROACH_SAMPLES - 1) for i in range(APPROACH_SAMPLES))
_B = tuple(_basis(u) for u in _U)


@dataclass(frozen=True)
class Approach:
    """A planned approach: offset ``e(s)`` from ``e0_m`` with slope ``m0``
    (tan of the heading) to 0 over ``length_m`` of travel along the rows."""

    e0_m: float
    m0: float
    length_m: float

    def at(self, s_m: float) -> tuple[float, float, float]:
        """(offset, slope, second derivative) of the plan ``s_m`` along (m, -, 1/m)."""
        S = self.length_m
        if s_m >= S:
            return 0.0, 0.0, 0.0
        if s_m < 0:  # before its start (an older frame): along the start's heading
            return self.e0_m + self.m0 * s_m, self.m0, 0.0
        u = s_m / S
        h0, d0, dd0, _, h1, d1, dd1, _ = _basis(u)
        return (self.e0_m * h0 + S * self.m0 * h1, self.e0_m * d0 / S + self.m0 * d1,
                self.e0_m * dd0 / (S * S) + self.m0 * dd1 / S)


@dataclass(frozen=True)
class Tyre:
    name: str
    x_m: float  # axle, vehicle frame
    y_m: float  # tyre centre, vehicle frame
    lo_m: float  # the band its centre must stay in, against the inter-row centre
    hi_m: float


def tyres(v: VehicleConfig, cfg: RowLockConfig, spacing_m: float) -> tuple[Tyre, ...]:
    """The four tyres, each with the lateral band its centre may occupy: between
    the row lines either side of it (lines at ``(j + 1/2) w``), less half the tyre
    and the clearance. An empty band: the machine does not fit these rows."""
    w = spacing_m
    half = v.tyre_width_m / 2 + cfg.tyre_clearance_m
    out = []
    for axle, x in (("front", v.front_axle_x_m), ("rear", v.rear_axle_x_m)):
        for side, y in (("left", v.track_width_m / 2), ("right", -v.track_width_m / 2)):
            lo_line = (math.floor(y / w - 0.5) + 0.5) * w
            out.append(Tyre(f"{axle} {side}", x, y, lo_line + half, lo_line + w - half))
    return tuple(out)


def fit_problem(v: VehicleConfig, cfg: RowLockConfig, spacing_m: float) -> str | None:
    """Why this machine cannot drive these rows at all (tyres on the lines), or None."""
    for t in tyres(v, cfg, spacing_m):
        if not t.lo_m <= t.y_m <= t.hi_m:
            return (f"the {t.name} tyre ({v.tyre_width_m:g} m at {t.y_m:+.3f} m) does not fit "
                    f"between {spacing_m:g} m rows with {cfg.tyre_clearance_m:g} m clearance")
    return None


def tyre_violation(e_m: float, psi_rad: float, tys: tuple[Tyre, ...]
                   ) -> tuple[str, float] | None:
    """The worst tyre over its band (name, m over) with the vehicle at (e, psi), or None."""
    c, s = math.cos(psi_rad), math.sin(psi_rad)
    worst: tuple[str, float] | None = None
    for t in tys:
        y = e_m + t.x_m * s + t.y_m * c
        over = max(t.lo_m - y, y - t.hi_m)
        if over > 0 and (worst is None or over > worst[1]):
            worst = (t.name, over)
    return worst


@dataclass(frozen=True)
class Plan:
    """An approach, or why there is none (``refusal``: code, message)."""

    approach: Approach | None
    refusal: tuple[str, str] | None


def plan_approach(e_m: float, psi_rad: float, speed_mps: float, wheel_deg: float,
                  machine: MachineConfig, spacing_m: float) -> Plan:
    """The shortest approach within the machine's limits whose closed-loop
    following (:func:`closed_loop`) keeps every tyre clear, or the refusal
    (``engage_tyre_on_row``, ``engage_approach_touches``,
    ``engage_approach_too_long``, ``engage_rows_do_not_fit``)."""
    v = machine.vehicle
    cfg = machine.guidance.row_lock
    if not (math.isfinite(e_m) and math.isfinite(psi_rad) and math.isfinite(speed_mps)
            and math.isfinite(wheel_deg)) or abs(psi_rad) > math.radians(MAX_PLAN_HEADING_DEG):
        return Plan(None, ("engage_pose_unknown",
                           "the vehicle's offset, heading, speed or wheel angle against the "
                           "rows is not known well enough to plan an approach"))
    why = fit_problem(v, cfg, spacing_m)
    if why is not None:
        return Plan(None, ("engage_rows_do_not_fit", why))
    tys = tyres(v, cfg, spacing_m)
    now = tyre_violation(e_m, psi_rad, tys)
    if now is not None:
        return Plan(None, ("engage_tyre_on_row",
                           f"the {now[0]} tyre's edge is {_clearance(now[1], cfg)} from the row "
                           f"({cfg.tyre_clearance_m * 1000:.0f} mm needed): line up between "
                           "the rows"))
    L = v.wheelbase_m
    k_max = math.tan(math.radians(min(cfg.acquire_max_wheel_angle_deg,
                                      v.max_wheel_angle_deg))) / L
    rate = cfg.acquire_rate_fraction * math.radians(v.max_wheel_rate_deg_s) / L  # 1/(m s)
    vv = max(abs(speed_mps), 0.1)
    m0 = math.tan(psi_rad)
    ratio = (cfg.acquire_max_m / cfg.acquire_min_m) ** (1.0 / (APPROACH_CANDIDATES - 1))
    touched: tuple[str, float, float] | None = None
    tried = 0
    for i in range(APPROACH_CANDIDATES):
        S = cfg.acquire_min_m * ratio ** i
        worst_k = worst_j = 0.0
        for b in _B:
            worst_k = max(worst_k, abs(e_m * b[2] / (S * S) + m0 * b[6] / S))
            worst_j = max(worst_j, abs(e_m * b[3] / (S * S * S) + m0 * b[7] / (S * S)))
        if worst_k > k_max or vv * worst_j > rate:
            continue
        tried += 1
        hit = closed_loop(Approach(e_m, m0, S), speed_mps, wheel_deg, machine, tys)
        if hit is None:
            return Plan(Approach(e_m, m0, S), None)
        if touched is None:
            touched = (hit[0], hit[1], S)
        if tried >= SIM_CANDIDATES:
            break
    if tried == 0:  # no length within the curvature and rate limits
        return Plan(None, ("engage_approach_too_long",
                           f"from {e_m * 100:+.0f} cm and {math.degrees(psi_rad):+.1f} deg the "
                           f"approach at {vv:.1f} m/s needs more than {cfg.acquire_max_m:g} m"))
    assert touched is not None
    return Plan(None, ("engage_approach_touches",
                       f"from {e_m * 100:+.0f} cm and {math.degrees(psi_rad):+.1f} deg at "
                       f"{vv:.1f} m/s the approach ({touched[2]:.0f} m) brings the "
                       f"{touched[0]} tyre's edge {_clearance(touched[1], cfg)} from the row "
                       f"({cfg.tyre_clearance_m * 1000:.0f} mm needed)"))


def _clearance(over_m: float, cfg: RowLockConfig) -> str:
    """A tyre's edge against the row line, for a message: whole millimetres,
    rounded toward the row, so a refusal never reads as enough."""
    d = math.floor((cfg.tyre_clearance_m - over_m) * 1000 + MM_ROUNDING)
    return f"{d} mm" if d >= 0 else f"{-d} mm over the row line"


def engage_limits(speed_mps: float, machine: MachineConfig, spacing_m: float
                  ) -> tuple[float, float]:
    """The largest heading (deg, at zero offset) and offset (m, at zero heading)
    that :func:`plan_approach` accepts at this speed with the wheel straight, on
    both sides (the smaller of the two)."""
    def largest(ok: Callable[[float], bool], hi: float) -> float:
        lo_v, hi_v = 0.0, hi
        for _ in range(LIMIT_BISECTIONS):
            mid = 0.5 * (lo_v + hi_v)
            if ok(mid) and ok(-mid):
                lo_v = mid
            else:
                hi_v = mid
        return lo_v

    if fit_problem(machine.vehicle, machine.guidance.row_lock, spacing_m) is not None:
        return 0.0, 0.0
    h = largest(lambda d: plan_approach(0.0, math.radians(d), speed_mps, 0.0, machine,
                                        spacing_m).approach is not None, MAX_LIMIT_DEG)
    o = largest(lambda x: plan_approach(x, 0.0, speed_mps, 0.0, machine,
                                        spacing_m).approach is not None, spacing_m / 2)
    return h, o


def reference(a: Approach, s_m: float, lookahead_m: float
              ) -> tuple[float, float, float]:
    """What the law follows ``s_m`` into the approach: the plan's offset and
    heading there, and the curvature that puts a parabola through the plan's
    point ``lookahead_m`` on (pure pursuit aims there)."""
    e, slope, _ = a.at(s_m)
    e2, _, _ = a.at(s_m + lookahead_m)
    d = max(lookahead_m, 0.1)
    k = 2.0 * (e2 - e - slope * d) / (d * d)
    return e, math.atan(slope), k


def closed_loop(a: Approach, speed_mps: float, wheel_deg: float, machine: MachineConfig,
                tys: tuple[Tyre, ...]) -> tuple[str, float] | None:
    """The worst tyre over its band while the control law, at the service rate,
    follows approach ``a`` from its start (the vehicle's kinematics, the wheel a
    first-order lag of ``row_lock.wheel_lag_s`` behind the command, rate-limited,
    after ``control.command_latency_s``), until ``APPROACH_SETTLE_S`` past its
    end; None: every tyre stays in its band."""
    v = machine.vehicle
    c = machine.control
    cfg = machine.guidance.row_lock
    vv = abs(speed_mps)
    dt = 1.0 / machine.service.rate_hz
    h = dt / SIM_SUBSTEPS
    max_deg = min(machine.vcu.limits.max_angle_deg, v.max_wheel_angle_deg)
    rate = v.max_wheel_rate_deg_s
    ld = control.lookahead_m(c, vv)
    e, psi, s = a.e0_m, math.atan(a.m0), 0.0
    wheel, cmd = wheel_deg, wheel_deg
    pending: list[tuple[float, float]] = []  # (time it acts, command)
    t, t_end = 0.0, a.length_m / max(vv, 0.1) + APPROACH_SETTLE_S
    while t < t_end:
        er, hr, k = reference(a, s, ld)
        track = control.predict(control.Track(e - er, psi - hr, k), v, vv, wheel,
                                c.command_latency_s)
        cmd = control.limit(control.steer_deg(c, v, track, vv), cmd, max_deg, rate, dt)
        pending.append((t + c.command_latency_s, cmd))
        for _ in range(SIM_SUBSTEPS):
            while len(pending) > 1 and pending[1][0] <= t:
                pending.pop(0)
            goal = pending[0][1] if pending[0][0] <= t else wheel
            step = (goal - wheel) * min(1.0, h / cfg.wheel_lag_s)
            wheel += max(-rate * h, min(rate * h, step))
            psi += control.yaw_rate(v, vv, wheel) * h
            e += vv * math.sin(psi) * h
            s += vv * math.cos(psi) * h
            t += h
            hit = tyre_violation(e, psi, tys)
            if hit is not None:
                return hit
    return None
