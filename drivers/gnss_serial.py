"""RTK-GPS over a serial port (pyserial), NMEA 0183.

A reader thread takes whatever bytes the port has (chunked reads, never
line-by-line), stamps them on arrival with the injected clock and feeds them
to :class:`drivers.nmea.NmeaReader`, which skips binary noise, requires
checksums and merges each epoch's sentences into one fix. A port that
vanishes (USB receiver unplugged) is reopened with exponential back-off; the
loop sees the fix go stale meanwhile and reacts, the driver never raises at
it for that.

With ``settings.ntrip`` the driver also runs an :class:`drivers.ntrip.NtripClient`
(started on open, stopped on close): it writes the caster's RTCM3 frames to
the same port, through :meth:`NmeaSerialGnss.write_rtcm` (serialised by a lock,
to whichever port is open now), and uploads the receiver's latest GGA sentence.

With ``context.extras[FED_EXTRA]`` true the driver opens no port and runs no reader
thread: the bytes reach the same parser only through :meth:`NmeaSerialGnss.feed`. The
simulator links its receiver that way when it runs faster than real time (the serial
line and its thread cost more than the rest of the simulated receiver); at wall-clock
speed it writes to a pty the driver opens, as on the vehicle.
"""

from __future__ import annotations

import contextlib
import logging
import math
import threading
import time
from typing import Any

import serial

from drivers.base import GnssReceiver
from drivers.clock import Clock
from drivers.errors import DriverConnectError
from drivers.nmea import NmeaReader
from drivers.ntrip import NtripClient
from drivers.samples import CorrectionState, CorrectionStatus, GnssFix
from drivers.settings import NmeaSerialGnssSettings

log = logging.getLogger("rowpilot.gnss")

READ_CHUNK_BYTES = 4096
READ_TIMEOUT_S = 0.02  # how long one read waits for the first byte
COMPLETED_KEEP = 64  # completed epochs kept for replay tools and tests
WRITE_TIMEOUT_S = 0.5  # a write to the receiver blocked this long fails (counted)
NTRIP_STOP_S = 0.2  # close() waits this long for the NTRIP thread (its ticks are 50 ms)
FED_EXTRA = "gnss_fed"  # DriverContext.extras key: no port, bytes only through feed()


class NmeaSerialGnss(GnssReceiver):
    """The production GNSS driver.

    :ivar bytes_consumed: bytes read and parsed so far (the simulator waits on
        it to know the driver has seen what it wrote).
    """

    settings: NmeaSerialGnssSettings

    def __init__(self, settings: NmeaSerialGnssSettings, clock: Clock | None = None,
                 context: Any = None) -> None:
        super().__init__(settings, clock, context)
        self.reader = NmeaReader()
        self.counters = self.reader.counters  # one set of counters: the reader's
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._waiting = 0  # threads in wait_consumed (under the lock): feed wakes them
        self._port: serial.Serial | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.bytes_consumed = 0
        self.reopens = 0
        self.completed: list[GnssFix] = []
        self._write_lock = threading.Lock()
        extras = getattr(context, "extras", None) or {}
        self.fed = bool(extras.get(FED_EXTRA, False))  # no port: feed() only
        self.last_gga: bytes | None = None  # the receiver's latest GGA sentence, raw
        self.ntrip: NtripClient | None = None
        if settings.ntrip is not None:
            self.reader.accepted = []  # the accepted lines, scanned for GGA in feed()
            self.ntrip = NtripClient(settings.ntrip, self.clock, self.write_rtcm,
                                     lambda: self.last_gga)
            self.correction_source = self.ntrip

    def _open_port(self) -> serial.Serial:
        s = self.settings
        try:
            return serial.Serial(s.port, s.baud, timeout=READ_TIMEOUT_S,
                                 write_timeout=WRITE_TIMEOUT_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise DriverConnectError(f"gnss: cannot open {s.port} at {s.baud} baud: {exc}"
                                     ) from exc

    def _open(self) -> None:
        self._stop.clear()
        if not self.fed:
            self._port = self._open_port()
            self._thread = threading.Thread(target=self._run, name="gnss-reader",
                                            daemon=True)
            self._thread.start()
        if self.ntrip is not None:
            self.ntrip.start()

    def _close(self) -> None:
        self._stop.set()
        if self.ntrip is not None and not self.ntrip.stop(NTRIP_STOP_S):
            log.warning("gnss: the NTRIP thread did not stop within %.1f s", NTRIP_STOP_S)
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._port is not None:
            with self._write_lock, contextlib.suppress(serial.SerialException, OSError):
                self._port.close()

    def _run(self) -> None:
        backoff = self.settings.reopen_min_s
        while not self._stop.is_set():
            port = self._port
            if port is None:
                if self._stop.wait(backoff):
                    return
                try:
                    self._port = self._open_port()
                    self.reopens += 1
                    self.counters["reopened"] += 1
                    log.warning("gnss: %s reopened", self.settings.port)
                    backoff = self.settings.reopen_min_s
                except DriverConnectError as exc:
                    log.debug("%s", exc)
                    backoff = min(self.settings.reopen_max_s, backoff * 2)
                continue
            try:
                n = port.in_waiting
                data = port.read(max(1, min(n, READ_CHUNK_BYTES)) if n else 1)
                if data and n > 1:
                    more = port.in_waiting
                    if more:
                        data += port.read(min(more, READ_CHUNK_BYTES))
            except (serial.SerialException, OSError, TypeError) as exc:
                log.warning("gnss: %s lost: %s", self.settings.port, exc)
                self.counters["port_lost"] += 1
                with self._write_lock, contextlib.suppress(serial.SerialException, OSError):
                    port.close()  # not under an NTRIP frame being written
                    self._port = None
                continue
            if data:
                self.feed(data, self.clock.monotonic_ns())

    def feed(self, data: bytes, t_rx_ns: int) -> None:
        """Parse bytes received at ``t_rx_ns`` (the reader thread, or a test)."""
        with self._lock:
            done = self.reader.feed(data, t_rx_ns)
            lines = self.reader.accepted
            if lines:
                for line in reversed(lines):
                    if line[3:7] == b"GGA,":
                        self.last_gga = line
                        break
                lines.clear()
            if done:
                self.completed.extend(done)
                del self.completed[:-COMPLETED_KEEP]
            self.bytes_consumed += len(data)
            if self._waiting:  # (a notify without waiters costs as much as the rest)
                self._cond.notify_all()

    def wait_consumed(self, n_bytes: int, timeout_s: float = 1.0) -> bool:
        """Block until ``n_bytes`` in total have been parsed (real time)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._waiting += 1
            try:
                while self.bytes_consumed < n_bytes:
                    left = deadline - time.monotonic()
                    if left <= 0:
                        return False
                    self._cond.wait(left)
            finally:
                self._waiting -= 1
        return True

    def write_rtcm(self, frame: bytes) -> None:
        """Write one RTCM3 frame to the receiver (the NTRIP thread).

        :raises OSError: no port open now, or the write failed (the client counts it).
        """
        with self._write_lock:
            port = self._port
            if port is None:
                raise OSError(f"gnss: {self.settings.port} is not open")
            try:
                port.write(frame)
            except (serial.SerialException, TypeError, ValueError) as exc:
                raise OSError(f"gnss: writing to {self.settings.port}: {exc}") from exc

    def _corrections(self) -> CorrectionStatus | None:
        """The correction source's status now (the NTRIP client, or the simulator's
        link attached in its place); without one, OFF."""
        got = super()._corrections()
        if got is not None:
            return got
        return CorrectionStatus(t_ns=self.clock.monotonic_ns(), state=CorrectionState.OFF,
                                age_s=math.inf, bytes_per_s=0.0, message="gnss.ntrip is not set")

    def stats(self) -> dict[str, int]:
        out = super().stats()
        if self.ntrip is not None:
            out.update({f"ntrip:{k}": v for k, v in self.ntrip.counters().items()})
        return out

    def _latest(self) -> GnssFix | None:
        with self._lock:
            return self.reader.latest
