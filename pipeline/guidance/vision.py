"""Reading the camera: the row or edge detector on each new frame.

An accepted observation is held for ``hold_s`` (a frame or two of rows with
a gap, a weedy cross-section); beyond that vision is not healthy and says
why. Perception runs here, inside the pure step, so a recording replays it.
A found observation with a number that is not finite (offset, heading,
bearing, quality, navigation point, fit geometry) is not used: it becomes a
not-found observation, is counted in ``VisionMemory.bad_observations`` and raises an
event, so nothing downstream (the vision guide, the fusion filter) sees it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

from drivers.frozen import evolve
from pipeline.guidance.core import GuidanceMemory
from pipeline.guidance.rowlock import Approach, RowLock
from pipeline.perception.detector import Detector
from pipeline.perception.observation import Observation, PerceptionInputError
from pipeline.safety import Event, Severity

if TYPE_CHECKING:
    from pipeline.inputs import Health, Inputs


@dataclass(frozen=True)
class VisionMemory(GuidanceMemory):
    last: Observation | None = None  # the newest accepted observation
    last_ns: int | None = None
    frames: int = 0
    accepted: int = 0
    bad_frames: int = 0
    bad_observations: int = 0  # observations refused for a non-finite number
    follow: RowFollow | None = None  # rows mode: the row lock and the approach


@dataclass(frozen=True)
class RowFollow:
    """The row lock and the approach to it, carried between ticks.

    :ivar ok_ns: tick time of the lock's last accepted measurement.
    :ivar approach: the approach accepted at engage, until it is over.
    :ivar s_m: distance travelled into the approach (m), at tick ``s_t_ns``.
    :ivar plan: the approach the engage rules accepted on the last tick (not engaged).
    :ivar recent: the last frames the lock took, for the engage rules.
    """

    lock: RowLock = field(default_factory=RowLock)
    ok_ns: int | None = None
    engaged: bool = False
    approach: Approach | None = None
    s_m: float = 0.0
    s_t_ns: int | None = None
    plan: Approach | None = None
    #: (capture time, offset, heading) of the last frames the lock took
    recent: tuple[tuple[int, float, float], ...] = ()


@dataclass(frozen=True)
class VisionReading:
    """What the camera said on this tick (for fusion and the status)."""

    observation: Observation | None  # this tick's, if a new frame was processed
    held: Observation | None  # the newest accepted one, if within the hold time
    age_s: float | None
    reason: str
    events: tuple[Event, ...] = ()


def observation_problem(o: Observation) -> str | None:
    """The first number of ``o`` that is not finite (named), or None."""
    values: dict[str, float | None] = {
        "line_offset_m": o.line_offset_m, "heading_rad": o.heading_rad,
        "bearing_rad": o.bearing_rad, "quality": o.quality}
    for name, pair in (("nav_point_m", o.nav_point_m), ("fit_geometry", o.fit_geometry)):
        if pair is not None:
            values[f"{name}[0]"], values[f"{name}[1]"] = pair
    for name, v in values.items():
        if v is not None and not math.isfinite(v):
            return f"{name} is {v}"
    return None


def not_found(o: Observation) -> Observation:
    """``o`` with nothing to steer by in it."""
    return replace(o, found=False, nav_point_m=None, bearing_rad=None, heading_rad=None,
                   line_offset_m=None, quality=0.0, fit_geometry=None)


def read_camera(detector: Detector, mem: VisionMemory, inp: Inputs, health: Health,
                now_ns: int, hold_s: float) -> tuple[VisionMemory, VisionReading]:
    """Run perception on a new, fresh frame; keep the newest accepted observation."""
    obs: Observation | None = None
    events: tuple[Event, ...] = ()
    m = mem
    if inp.frame is not None and health.camera.new_sample and health.camera.alive:
        try:
            obs = detector.detect(inp.frame)
            m = evolve(m, frames=m.frames + 1)
            why = observation_problem(obs) if obs.found else None  # else nothing steers on it
            if why is not None:
                obs = not_found(obs)
                m = evolve(m, bad_observations=m.bad_observations + 1)
                events = (Event(now_ns, "vision_nonfinite", Severity.WARNING,
                                f"perception returned {why}: observation not used"),)
            if obs.found:
                m = evolve(m, last=obs, last_ns=now_ns, accepted=m.accepted + 1)
        except PerceptionInputError as exc:
            m = evolve(m, bad_frames=m.bad_frames + 1)
            events = (Event(now_ns, "camera_bad_frame", Severity.WARNING, str(exc)),)
    age = None if m.last_ns is None else (now_ns - m.last_ns) / 1e9
    if not health.camera.alive:
        return m, VisionReading(obs, None, age, "camera_stale", events)
    if m.last is None or age is None or age > hold_s:
        return m, VisionReading(obs, None, age, "vision_no_rows" if obs is not None
                                else "vision_waiting", events)
    return m, VisionReading(obs, m.last, age, "ok", events)
