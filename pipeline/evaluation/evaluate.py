"""Guidance accuracy (spec section 6; 002 and 001): the signed cross-track
error of a track against an AB line (or against the rows the camera saw),
summarised per pass and per speed, with 001's error budget (eq. 16).

Tracks come from a recording (the GNSS fixes' control point, lever arm and
roll removed as the service does), a CSV (``t_s,lat_deg,lon_deg[,speed_mps]``
or ``t_s,x_m,y_m[,speed_mps]``) or an NMEA log. Everything here is pure; the
command (:mod:`pipeline.commands.evaluate`) reads files and draws.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from pipeline.guidance.lines import LocalFrame

F64 = npt.NDArray[np.float64]
MIN_PASS_M = 10.0  # a shorter run along the line is not a pass (a turn, a stop)
MAX_OFFSET_M = 2.0  # farther from the line: headland, not guidance
MIN_SPEED_MPS = 0.3  # slower: standing, turning on the spot
GAP_S = 2.0  # a longer gap in time ends a pass
MAX_PASS_ANGLE_DEG = 25.0  # travel more across the line than this: a turn, not a pass
SPEED_SMOOTH_S = 1.0  # speed from positions: over this window


class EvaluateError(ValueError):
    """An input that cannot be evaluated (named, with the reason)."""


@dataclass
class Track:
    """Samples in a local metric frame (east, north, m), times in s."""

    t_s: F64
    x_m: F64
    y_m: F64
    speed_mps: F64 | None = None
    frame: LocalFrame | None = None
    rejected: int = 0  # rows of the input that were not numbers
    source: str = ""
    offset_m: F64 | None = None  # the error itself, when the input carries it (rows, a path)
    along_m: F64 | None = None  # with offset_m: distance along the reference
    reference: str = ""  # with offset_m: what it is measured against


@dataclass(frozen=True)
class Line:
    """An AB line in the track's frame: A, and the unit direction A -> B."""

    ax: float
    ay: float
    ux: float
    uy: float

    @staticmethod
    def through(ax: float, ay: float, bx: float, by: float) -> Line:
        d = math.hypot(bx - ax, by - ay)
        if d < 0.5:
            raise EvaluateError("A and B are less than 0.5 m apart: no direction")
        return Line(ax, ay, (bx - ax) / d, (by - ay) / d)

    def offset(self, x: F64, y: F64) -> F64:
        """Spec section 4: signed distance, left of A -> B positive."""
        return np.asarray(self.ux * (y - self.ay) - self.uy * (x - self.ax))

    def along(self, x: F64, y: F64) -> F64:
        return np.asarray(self.ux * (x - self.ax) + self.uy * (y - self.ay))


@dataclass
class Stats:
    n: int
    mean_abs_m: float
    std_m: float
    rms_m: float
    p95_abs_m: float
    max_abs_m: float
    mean_m: float

    @staticmethod
    def of(e: F64) -> Stats:
        if e.size == 0:
            nan = float("nan")
            return Stats(0, nan, nan, nan, nan, nan, nan)
        a = np.abs(e)
        return Stats(int(e.size), float(a.mean()), float(e.std()), float(np.sqrt((e * e).mean())),
                     float(np.percentile(a, 95)), float(a.max()), float(e.mean()))

    def as_dict(self) -> dict[str, Any]:
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in self.__dict__.items()}


@dataclass
class Evaluation:
    reference: str
    overall: Stats
    passes: list[tuple[int, str, float, Stats]]  # index, direction, speed, stats
    by_speed: list[tuple[float, float, Stats]]  # bin low, high, stats
    budget: dict[str, float] | None
    distance_m: F64 = field(repr=False, default_factory=lambda: np.zeros(0))
    error_m: F64 = field(repr=False, default_factory=lambda: np.zeros(0))
    pass_id: npt.NDArray[np.int64] = field(repr=False, default_factory=lambda: np.zeros(0, int))
    samples_used: int = 0
    samples_total: int = 0

    def as_dict(self) -> dict[str, Any]:
        return {
            "reference": self.reference,
            "overall": self.overall.as_dict(),
            "by_speed": [{"speed_min_mps": lo, "speed_max_mps": hi, **s.as_dict()}
                         for lo, hi, s in self.by_speed],
            "passes": [{"pass": i, "direction": d, "speed_mps": round(v, 3), **s.as_dict()}
                       for i, d, v, s in self.passes],
            "budget": self.budget, "samples_used": self.samples_used,
            "samples_total": self.samples_total,
        }


# --------------------------------------------------------------------------- inputs


def parse_line(text: str, what: str) -> tuple[float, float, float, float]:
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError as exc:
        raise EvaluateError(f"{what}: {text!r} is not four numbers") from exc
    if len(vals) != 4 or not all(math.isfinite(v) for v in vals):
        raise EvaluateError(f"{what}: {text!r} is not four finite numbers")
    return vals[0], vals[1], vals[2], vals[3]


def read_csv(path: Path) -> tuple[str, list[tuple[float, ...]], int]:
    """(kind 'latlon' or 'xy', rows, rejected rows) of a track CSV."""
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise EvaluateError(f"{path}: empty")
    head = [h.strip() for h in rows[0]]
    if head[:3] == ["t_s", "lat_deg", "lon_deg"]:
        kind = "latlon"
    elif head[:3] == ["t_s", "x_m", "y_m"]:
        kind = "xy"
    else:
        raise EvaluateError(f"{path}:1: header {','.join(head)!r}: expected t_s,lat_deg,lon_deg"
                            "[,speed_mps] or t_s,x_m,y_m[,speed_mps]")
    has_speed = len(head) > 3 and head[3] == "speed_mps"
    out: list[tuple[float, ...]] = []
    bad = 0
    width = 4 if has_speed else 3
    for r in rows[1:]:
        if not r or r[0].strip().startswith("#"):
            continue
        try:
            vals = tuple(float(v) for v in r[:width])
        except ValueError:
            bad += 1
            continue
        if len(vals) < width or not all(math.isfinite(v) for v in vals):
            bad += 1
            continue
        if kind == "latlon" and not (-90 <= vals[1] <= 90 and -180 <= vals[2] <= 180):
            bad += 1
            continue
        out.append(vals)
    return kind + ("+speed" if has_speed else ""), out, bad


def track_from_rows(kind: str, rows: Sequence[tuple[float, ...]], frame: LocalFrame | None,
                    rejected: int = 0, source: str = "") -> Track:
    if len(rows) < 2:
        raise EvaluateError(f"{source}: fewer than two usable samples")
    a = np.array(rows, dtype=float)
    order = np.argsort(a[:, 0], kind="stable")
    a = a[order]
    if kind.startswith("latlon"):
        if frame is None:
            frame = LocalFrame(float(a[0, 1]), float(a[0, 2]))
        xy = np.array([frame.to_local(la, lo) for la, lo in a[:, 1:3]])
        x, y = xy[:, 0], xy[:, 1]
    else:
        x, y = a[:, 1], a[:, 2]
    speed = a[:, 3] if kind.endswith("+speed") else None
    return Track(a[:, 0], x, y, speed, frame, rejected, source)


def speeds(t: F64, x: F64, y: F64) -> F64:
    """Speed from positions, by central differences over SPEED_SMOOTH_S."""
    n = len(t)
    out = np.zeros(n)
    j0 = 0
    j1 = 0
    for i in range(n):
        while t[i] - t[j0] > SPEED_SMOOTH_S / 2 and j0 < i:
            j0 += 1
        while j1 + 1 < n and t[j1 + 1] - t[i] <= SPEED_SMOOTH_S / 2:
            j1 += 1
        dt = t[j1] - t[j0]
        out[i] = math.hypot(x[j1] - x[j0], y[j1] - y[j0]) / dt if dt > 0 else 0.0
    return out


# --------------------------------------------------------------------------- evaluation


def split_passes(t: F64, along: F64, offset: F64, speed: F64, min_pass_m: float = MIN_PASS_M,
                 max_offset_m: float = MAX_OFFSET_M) -> npt.NDArray[np.int64]:
    """A pass index per sample (-1: not on a pass): runs along the line in one
    direction, within ``max_offset_m`` of it, moving, without gaps, at least
    ``min_pass_m`` long."""
    n = len(t)
    ids = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return ids
    d_along = np.gradient(along, t) if n > 2 else np.diff(along, append=along[-1])
    d_off = np.gradient(offset, t) if n > 2 else np.diff(offset, append=offset[-1])
    direction = np.sign(d_along)
    # driving along the line, not turning off it: travel within MAX_PASS_ANGLE_DEG of it
    along_line = np.abs(d_off) <= np.tan(np.radians(MAX_PASS_ANGLE_DEG)) * np.abs(d_along)
    ok = (np.abs(offset) <= max_offset_m) & (speed >= MIN_SPEED_MPS) & along_line
    start = None
    k = 0

    def close(i0: int, i1: int) -> None:
        nonlocal k
        if abs(along[i1 - 1] - along[i0]) >= min_pass_m:
            ids[i0:i1] = k
            k += 1

    for i in range(n):
        cont = (start is not None and ok[i] and direction[i] == direction[start]
                and t[i] - t[i - 1] <= GAP_S)
        if start is not None and not cont:
            close(start, i)
            start = None
        if start is None and ok[i] and direction[i] != 0:
            start = i
    if start is not None:
        close(start, n)
    return ids


def budget(rms_m: float, receiver_rms_m: float | None, tilt_rms_m: float | None
           ) -> dict[str, float] | None:
    """001 eq. 16: ``rho_x = sqrt(rho_y^2 - rho_w^2 - rho_v^2)``, the guidance's own
    error once the receiver's (rho_w) and the tilt's (rho_v) are taken out."""
    if receiver_rms_m is None and tilt_rms_m is None:
        return None
    w = receiver_rms_m or 0.0
    v = tilt_rms_m or 0.0
    rest = rms_m * rms_m - w * w - v * v
    return {"measured_rms_m": rms_m, "receiver_rms_m": w, "tilt_rms_m": v,
            "guidance_rms_m": math.sqrt(rest) if rest >= 0 else float("nan"),
            "exceeds_measured": float(rest < 0)}


def evaluate(track: Track, line: Line | None, speed_bin_mps: float = 0.5,
             receiver_rms_m: float | None = None, tilt_rms_m: float | None = None,
             min_pass_m: float = MIN_PASS_M, max_offset_m: float = MAX_OFFSET_M
             ) -> Evaluation:
    """Cross-track error statistics of ``track`` against ``line`` (or its own
    ``offset_m``: the rows), overall, per pass and per speed bin."""
    if line is None and track.offset_m is None:
        raise EvaluateError("no reference: give --line or --line-xy")
    sp = track.speed_mps if track.speed_mps is not None else speeds(track.t_s, track.x_m,
                                                                     track.y_m)
    if line is not None:
        off = line.offset(track.x_m, track.y_m)
        along = line.along(track.x_m, track.y_m)
        ref = "AB line"
    else:
        assert track.offset_m is not None
        off = track.offset_m
        along = track.along_m if track.along_m is not None else np.concatenate(
            [[0.0], np.cumsum(np.diff(track.t_s) * sp[1:])])
        ref = track.reference or "rows (the camera's offset)"
    ids = split_passes(track.t_s, along, off, sp, min_pass_m, max_offset_m)
    used = ids >= 0
    e = off[used]
    passes = []
    for k in range(int(ids.max()) + 1 if used.any() else 0):
        sel = ids == k
        d = "A->B" if along[sel][-1] > along[sel][0] else "B->A"
        passes.append((k, d, float(np.median(sp[sel])), Stats.of(off[sel])))
    by_speed = []
    if used.any():
        lo = math.floor(float(sp[used].min()) / speed_bin_mps) * speed_bin_mps
        hi = float(sp[used].max())
        b = lo
        while b <= hi:
            sel = used & (sp >= b) & (sp < b + speed_bin_mps)
            if sel.any():
                by_speed.append((round(b, 6), round(b + speed_bin_mps, 6), Stats.of(off[sel])))
            b += speed_bin_mps
    overall = Stats.of(e)
    dist = np.concatenate([[0.0], np.cumsum(np.hypot(np.diff(track.x_m), np.diff(track.y_m)))]) \
        if line is not None else along
    return Evaluation(ref, overall, passes, by_speed,
                      budget(overall.rms_m, receiver_rms_m, tilt_rms_m) if e.size else None,
                      dist, off, ids, int(used.sum()), len(off))


# --------------------------------------------------------------------------- report


def table(ev: Evaluation, source: str = "") -> str:
    def row(label: str, s: Stats) -> str:
        return (f"| {label} | {s.n} | {s.mean_abs_m * 100:.1f} | {s.std_m * 100:.1f} | "
                f"{s.rms_m * 100:.1f} | {s.p95_abs_m * 100:.1f} | {s.max_abs_m * 100:.1f} |")

    head = ("| | n | mean abs cm | std cm | RMS cm | p95 abs cm | max abs cm |\n"
            "|---|---|---|---|---|---|---|")
    lines = [f"cross-track error against the {ev.reference}" + (f" ({source})" if source else "")
             + f": {ev.samples_used} of {ev.samples_total} samples on passes", "", head,
             row("overall", ev.overall)]
    for i, d, v, s in ev.passes:
        lines.append(row(f"pass {i + 1} {d} at {v:.2f} m/s", s))
    lines += ["", head.replace("| |", "| speed m/s |", 1)]
    for lo, hi, s in ev.by_speed:
        lines.append(row(f"{lo:.1f}-{hi:.1f}", s))
    if ev.budget is not None:
        b = ev.budget
        g = b["guidance_rms_m"]
        lines += ["", "error budget (001 eq. 16): measured RMS "
                  f"{b['measured_rms_m'] * 100:.1f} cm, receiver {b['receiver_rms_m'] * 100:.1f} "
                  f"cm, tilt {b['tilt_rms_m'] * 100:.1f} cm -> guidance "
                  + ("exceeded by the given errors" if not math.isfinite(g)
                     else f"{g * 100:.1f} cm")]
    return "\n".join(lines)


def to_json(ev: Evaluation) -> str:
    return json.dumps(ev.as_dict())


def plot(ev: Evaluation, track: Track, line: Line | None, prefix: Path) -> list[Path]:
    """Trajectory with the line, error against distance, cumulative distribution
    of |error| (002 Fig. 56-59)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out: list[Path] = []

    def save(fig: Any, name: str) -> None:
        p = prefix.with_name(f"{prefix.name}-{name}.png")
        fig.tight_layout()
        fig.savefig(p, dpi=90)
        plt.close(fig)
        out.append(p)

    used = ev.pass_id >= 0
    fig, ax = plt.subplots(figsize=(9, 6))
    ax.plot(track.x_m, track.y_m, "-", color="0.7", lw=0.8, label="track")
    ax.plot(track.x_m[used], track.y_m[used], ".", ms=1.5, color="r", label="on passes")
    if line is not None:
        s = line.along(track.x_m, track.y_m)
        s0, s1 = float(s.min()) - 5, float(s.max()) + 5
        ax.plot([line.ax + line.ux * s0, line.ax + line.ux * s1],
                [line.ay + line.uy * s0, line.ay + line.uy * s1], "k--", lw=1, label="AB line")
    ax.set_xlabel("east (m)")
    ax.set_ylabel("north (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(fontsize=8)
    ax.set_title("trajectory")
    save(fig, "trajectory")

    fig, ax = plt.subplots(figsize=(10, 4))
    for k in range(int(ev.pass_id.max()) + 1 if used.any() else 0):
        sel = ev.pass_id == k
        ax.plot(ev.distance_m[sel], ev.error_m[sel] * 100, lw=0.9, label=f"pass {k + 1}")
    ax.axhline(0, color="k", lw=0.5)
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("cross-track error (cm, left +)")
    ax.set_title(f"RMS {ev.overall.rms_m * 100:.1f} cm, p95 {ev.overall.p95_abs_m * 100:.1f} cm")
    ax.grid(alpha=0.3)
    if used.any() and int(ev.pass_id.max()) < 12:
        ax.legend(fontsize=7)
    save(fig, "error")

    fig, ax = plt.subplots(figsize=(6, 4))
    a = np.sort(np.abs(ev.error_m[used])) * 100
    if a.size:
        ax.plot(a, np.arange(1, a.size + 1) / a.size * 100, "b-")
        ax.axvline(ev.overall.p95_abs_m * 100, color="r", ls=":", label="95 %")
        ax.legend(fontsize=8)
    ax.set_xlabel("|cross-track error| (cm)")
    ax.set_ylabel("samples (%)")
    ax.set_title("cumulative distribution")
    ax.grid(alpha=0.3)
    save(fig, "cdf")
    return out
