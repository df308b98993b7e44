"""Record the path driven, to follow it later as an RTK line (``kind: path``).

A tick hook of the service (the I/O shell, not the pure step): every new RTK
fixed fix becomes the control point (antenna lever arm and roll removed, as
:func:`pipeline.guidance.rtk.read_fix` does), and a point is appended to the
CSV (``lat_deg,lon_deg``) each ``record_spacing_m``. Each row is flushed, and
synced to disk every FSYNC_EVERY_S, so a crash or a power cut loses at most
the last seconds. An existing file is continued where the new part starts
within CONTINUE_MAX_M of its last point, going on from it (a pass driven in
parts); otherwise the recording goes to the first free ``NAME.N.csv`` beside
it, so that two passes never share a file (followed, their join is a U-turn).

The syncs run in a helper thread (an fsync on a slow card can outlast a tick);
``close`` waits for them at most PATH_CLOSE_TIMEOUT_S (part of the daemon's
SHUTDOWN_BUDGET_S): a sync stuck on a hung disk is left behind, logged and
counted (``close_timeouts``), never waited for for ever.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import threading
import time
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from pipeline.config.machine import MachineConfig
from pipeline.guidance.lines import LocalFrame, read_path_csv
from pipeline.guidance.rtk import QUALITY_RTK_FIXED, control_point, roll_rad

if TYPE_CHECKING:
    from pipeline.step import Inputs, Outputs

log = logging.getLogger("rowpilot.record")
FSYNC_EVERY_S = 2.0
#: how long ``close`` waits in all for the helper thread's sync and the last flush and sync
PATH_CLOSE_TIMEOUT_S = 0.2
CONTINUE_MAX_M = 5.0  # a recording continues an existing file only from this near its end


class PathRecorder:
    """Service tick hook: ``hook(service, inputs, outputs)``."""

    def __init__(self, path: Path, machine: MachineConfig) -> None:
        self.path = path
        self.cfg = machine.guidance.rtk
        self.antenna = machine.gnss.antenna
        self.frame: LocalFrame | None = None
        self.last_xy: tuple[float, float] | None = None
        self.last_seq: int | None = None
        self.last_sync_ns = 0
        self.rows = 0
        self.errors = 0
        self.close_timeouts = 0  # close() gave up waiting for a stuck sync
        self._f: IO[str] | None = None
        self._sync: threading.Thread | None = None

    @property
    def healthy(self) -> bool:
        """No error writing the path, no sync left stuck at close."""
        return self.errors == 0 and self.close_timeouts == 0

    def _open(self, lat: float, lon: float, yaw: float) -> IO[str]:
        if self._f is None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            if not self._continues(self.path, lat, lon, yaw):
                n = 1
                while (alt := self.path.with_suffix(f".{n}{self.path.suffix}")).exists():
                    n += 1
                log.warning("%s holds another pass: recording this one to %s", self.path, alt)
                self.path = alt
            new = not self.path.exists() or self.path.stat().st_size == 0
            self._f = open(self.path, "a", encoding="ascii", newline="")  # noqa: SIM115
            if new:
                self._f.write("lat_deg,lon_deg\n")
        return self._f

    @staticmethod
    def _continues(path: Path, lat: float, lon: float, yaw: float) -> bool:
        """An empty or absent file, or one whose last point is within CONTINUE_MAX_M
        and not ahead of the machine going the other way (yaw: the travel's, rad)."""
        try:
            rows = read_path_csv(path) if path.exists() and path.stat().st_size else []
        except (OSError, ValueError, IndexError):
            return False  # unreadable: never append to it
        if not rows:
            return True
        frame = LocalFrame(lat, lon)
        x, y = frame.to_local(*rows[-1])  # the file's last point, from the machine
        if math.hypot(x, y) > CONTINUE_MAX_M:
            return False
        if len(rows) >= 2:  # the file's direction of travel against the machine's
            x0, y0 = frame.to_local(*rows[-2])
            along = math.cos(yaw) * (x - x0) + math.sin(yaw) * (y - y0)
            if along < 0:
                return False
        return True

    def __call__(self, service: Any, inputs: Inputs, out: Outputs) -> None:
        fix = inputs.fix
        if (fix is None or fix.seq == self.last_seq or fix.quality != QUALITY_RTK_FIXED
                or fix.lat_deg is None or fix.lon_deg is None or not out.inputs_alive[1]):
            return
        self.last_seq = fix.seq
        if fix.heading_deg is not None:
            yaw = math.radians(90.0 - fix.heading_deg)
        elif fix.course_deg is not None and (fix.speed_mps or 0.0) >= self.cfg.min_course_speed_mps:
            yaw = math.radians(90.0 - fix.course_deg)
        else:
            return  # standing still: no heading, no point
        roll = roll_rad(self.cfg, fix)
        if roll is None:
            return
        if self.frame is None:
            self.frame = LocalFrame(fix.lat_deg, fix.lon_deg)
        x, y = control_point(*self.frame.to_local(fix.lat_deg, fix.lon_deg), yaw,
                             self.antenna, roll)
        if self.last_xy is not None and math.hypot(x - self.last_xy[0], y - self.last_xy[1]) \
                < self.cfg.record_spacing_m:
            return
        self.last_xy = (x, y)
        lat, lon = self.frame.to_geodetic(x, y)
        try:
            f = self._open(lat, lon, yaw)
            f.write(f"{lat:.9f},{lon:.9f}\n")
            f.flush()
            self.rows += 1
            if (inputs.t_ns - self.last_sync_ns >= FSYNC_EVERY_S * 1e9
                    and (self._sync is None or not self._sync.is_alive())):
                # to disk from a helper thread: an fsync on a slow card can take longer
                # than a tick, and this runs in the loop
                fd = os.dup(f.fileno())
                sync = threading.Thread(target=_fsync_and_close, args=(fd,),
                                        name="rowpilot-path-sync", daemon=True)
                try:
                    sync.start()
                except BaseException:
                    os.close(fd)
                    raise
                self._sync = sync
                self.last_sync_ns = inputs.t_ns
        except Exception as exc:  # a full disk (or no thread to be had) must not stop the steering
            self.errors += 1
            if self.errors == 1:
                log.error("recording the path to %s failed: %s", self.path, exc,
                          exc_info=not isinstance(exc, OSError))

    def close(self, timeout_s: float | None = None) -> None:
        """Flush, sync and close the file, waiting at most ``timeout_s`` in all
        (default PATH_CLOSE_TIMEOUT_S) for the helper thread's sync and for the
        last flush and sync (done in a helper thread too). Past it, the file is
        left to the helper thread to close, logged and counted; never raises."""
        deadline = time.monotonic() + (PATH_CLOSE_TIMEOUT_S if timeout_s is None
                                       else max(0.0, timeout_s))
        sync, self._sync = self._sync, None
        if sync is not None:
            sync.join(max(0.0, deadline - time.monotonic()))
        f, self._f = self._f, None
        last: threading.Thread | None = None
        if f is not None:
            last = threading.Thread(target=_flush_sync_close, args=(f,),
                                    name="rowpilot-path-close", daemon=True)
            try:
                last.start()
            except RuntimeError as exc:  # no thread to be had (interpreter exiting)
                self.errors += 1
                log.error("recording the path to %s: not synced at close: %s", self.path, exc)
                return
            last.join(max(0.0, deadline - time.monotonic()))
        stuck = [t.name for t in (sync, last) if t is not None and t.is_alive()]
        if stuck:
            self.close_timeouts += 1
            log.error("recording the path to %s: %s not done %.2f s after close "
                      "(a hung disk?); left behind", self.path, " and ".join(stuck),
                      PATH_CLOSE_TIMEOUT_S if timeout_s is None else timeout_s)


def _fsync_and_close(fd: int) -> None:
    try:
        with contextlib.suppress(OSError):
            os.fsync(fd)
    finally:
        with contextlib.suppress(OSError):
            os.close(fd)


def _flush_sync_close(f: IO[str]) -> None:
    try:
        with contextlib.suppress(OSError, ValueError):
            f.flush()
            os.fsync(f.fileno())
    finally:
        with contextlib.suppress(OSError, ValueError):
            f.close()
