"""Vision guidance: the row or edge detector on each new frame, and the seed's
steering law ``delta = a * phi`` (001, eq. 10), mirrored for rear steer.

An accepted observation is held for ``hold_s`` (a frame or two of rows with
a gap, a weedy cross-section); beyond that vision is not healthy and says
why. Perception runs here, inside the pure step, so a recording replays it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from pipeline.config.machine import MachineConfig
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.perception.detector import Detector
from pipeline.perception.observation import Observation, PerceptionInputError
from pipeline.safety import Event, Severity

if TYPE_CHECKING:
    from pipeline.step import Health, Inputs


@dataclass(frozen=True)
class VisionMemory(GuidanceMemory):
    last: Observation | None = None  # the newest accepted observation
    last_ns: int | None = None
    frames: int = 0
    accepted: int = 0
    bad_frames: int = 0


@dataclass(frozen=True)
class VisionReading:
    """What the camera said on this tick (for fusion and the status)."""

    observation: Observation | None  # this tick's, if a new frame was processed
    held: Observation | None  # the newest accepted one, if within the hold time
    age_s: float | None
    reason: str
    events: tuple[Event, ...] = ()


def read_camera(detector: Detector, mem: VisionMemory, inp: Inputs, health: Health,
                now_ns: int, hold_s: float) -> tuple[VisionMemory, VisionReading]:
    """Run perception on a new, fresh frame; keep the newest accepted observation."""
    obs: Observation | None = None
    events: tuple[Event, ...] = ()
    m = mem
    if inp.frame is not None and health.camera.new_sample and health.camera.alive:
        try:
            obs = detector.detect(inp.frame)
            m = replace(m, frames=m.frames + 1)
            if obs.found:
                m = replace(m, last=obs, last_ns=now_ns, accepted=m.accepted + 1)
        except PerceptionInputError as exc:
            m = replace(m, bad_frames=m.bad_frames + 1)
            events = (Event(now_ns, "camera_bad_frame", Severity.WARNING, str(exc)),)
    age = None if m.last_ns is None else (now_ns - m.last_ns) / 1e9
    if not health.camera.alive:
        return m, VisionReading(obs, None, age, "camera_stale", events)
    if m.last is None or age is None or age > hold_s:
        return m, VisionReading(obs, None, age, "vision_no_rows" if obs is not None
                                else "vision_waiting", events)
    return m, VisionReading(obs, m.last, age, "ok", events)


def seed_law_deg(obs: Observation, gain: float, front_steer: bool) -> float:
    """``delta = a * phi``: phi the bearing of the navigation point (001, eq. 9-10)."""
    assert obs.bearing_rad is not None
    d = gain * math.degrees(obs.bearing_rad)
    return d if front_steer else -d


class VisionGuide:
    """Vision only, steering with the seed's law or the configured one."""

    def __init__(self, machine: MachineConfig, detector: Detector) -> None:
        self.machine = machine
        self.detector = detector
        self.hold_s = machine.guidance.vision_hold_s
        self.front = machine.vehicle.steered_axle == "front"

    def initial(self) -> GuidanceMemory:
        return VisionMemory()

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health, speed_mps: float | None,
               now_ns: int) -> tuple[GuidanceMemory, GuidanceEstimate]:
        assert isinstance(mem, VisionMemory)
        m, r = read_camera(self.detector, mem, inp, health, now_ns, self.hold_s)
        if r.held is None:
            return m, GuidanceEstimate(ok=False, mode="none", reason=r.reason,
                                       observation=r.observation, events=r.events)
        o = r.held
        angle = seed_law_deg(o, self.machine.control.proportional_gain, self.front)
        return m, GuidanceEstimate(
            ok=True, mode="vision", reason="ok",
            lateral_offset_m=None if o.line_offset_m is None else -o.line_offset_m,
            heading_error_rad=None if o.heading_rad is None else -o.heading_rad,
            target_angle_deg=angle, quality=o.quality, observation=r.observation,
            events=r.events)
