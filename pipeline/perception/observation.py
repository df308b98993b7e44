"""What perception reports for one frame (both modes)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Observation:
    """One frame's answer.

    :ivar mode: ``rows`` or ``edge``.
    :ivar found: a navigation point was found (its absence is normal, not an error).
    :ivar nav_point_m: (x, y) in the vehicle frame, m.
    :ivar bearing_rad: ``atan(y_n / x_n)``, left positive (001 eq. 9).
    :ivar heading_rad: direction of the rows or edge against the vehicle x
        axis, left positive; None when it cannot be estimated.
    :ivar line_offset_m: lateral position, at x = 0, of the line the vehicle
        reference should follow (inter-row centre, or the edge moved to the
        header's target), left positive; None when not found.
    :ivar quality: best correlation (rows) or confidence index CI (edge), 0..1.
    :ivar counts: points used, cells filled, sections tried and accepted ...
    :ivar t_capture_ns: capture time of the frame (host monotonic clock).
    """

    mode: str
    found: bool
    nav_point_m: tuple[float, float] | None
    bearing_rad: float | None
    heading_rad: float | None
    line_offset_m: float | None
    quality: float
    counts: dict[str, int] = field(default_factory=dict)
    t_capture_ns: int | None = None
    frame_seq: int | None = None
    detail: Any = field(default=None, compare=False, repr=False)


class PerceptionInputError(ValueError):
    """A frame or calibration that perception cannot use (raised before any work)."""
