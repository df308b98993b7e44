"""What a guidance source hands to the step, and the interface it implements.

A :class:`Guide` turns this tick's inputs into a :class:`GuidanceEstimate`:
which source steers (``mode``) and why (``reason``), the lateral offset and
heading error against the line to follow, and the wheel angle the control
law asks for. It is pure: its memory is passed in and returned.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol

from pipeline.inputs import Health, Inputs
from pipeline.safety import Event


@dataclass(frozen=True)
class GuidanceMemory:
    """Base of every guide's memory (each guide subclasses it)."""


@dataclass(frozen=True)
class GuidanceEstimate:
    """One tick's guidance.

    :ivar ok: a healthy source is steering.
    :ivar mode: ``vision``, ``rtk``, ``fused`` or ``none``.
    :ivar reason: short code for the mode (``rtk_lost``, ``vision_low_quality`` ...).
    :ivar lateral_offset_m: signed offset of the control point from the line
        to follow, left positive (the vehicle is left of the line).
    :ivar heading_error_rad: vehicle heading minus line heading, left positive.
    :ivar target_angle_deg: wheel angle asked for, left positive.
    :ivar observation: the perception result of this tick, if a frame was processed.
    """

    ok: bool
    mode: str
    reason: str
    lateral_offset_m: float | None = None
    heading_error_rad: float | None = None
    target_angle_deg: float | None = None
    quality: float | None = None
    observation: Any = None
    events: tuple[Event, ...] = ()
    detail: Any = None


class Guide(Protocol):
    """A guidance source (vision, RTK, their fusion)."""

    def initial(self) -> GuidanceMemory: ...

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health,
               speed_mps: float | None, now_ns: int
               ) -> tuple[GuidanceMemory, GuidanceEstimate]: ...


class NoGuide:
    """Nothing to steer by: the service runs, monitors and never engages."""

    def initial(self) -> GuidanceMemory:
        return GuidanceMemory()

    def update(self, mem: GuidanceMemory, inp: Inputs, health: Health,
               speed_mps: float | None, now_ns: int
               ) -> tuple[GuidanceMemory, GuidanceEstimate]:
        return mem, GuidanceEstimate(ok=False, mode="none", reason="no_guidance_source")
