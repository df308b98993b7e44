"""NMEA 0183 for RTK receivers: a strict line parser, a resynchronising
stream splitter and a per-epoch fix assembler.

Pure code (no I/O): the serial driver, the replay command and the simulator's
tests all go through it. Policy:

* a checksum is required and must match; a sentence without one is rejected;
* only printable ASCII between ``$`` and ``*``; fields are checked for
  syntax and range (a latitude of 95 degrees is rejected, not clamped);
* any talker (GP, GN, GL, GA, GB, GQ, GI, BD ...); GGA, RMC, VTG, GST, HDT
  and THS are decoded, and Trimble's ``PTNL,AVR`` (a dual antenna's roll);
  other valid sentences are counted and ignored;
* binary data between sentences (UBX, RTCM3, SiRF) is skipped; a ``$`` inside
  a partial line restarts the line, so a truncated sentence never merges with
  the next one.

We wrote our own instead of wrapping pynmea2 (which, unless told to check,
accepts sentences with no checksum, and decodes fields lazily so that a bad
number surfaces far from the parser) or pynmeagps (whose reader raises or
skips per policy, but whose decoded fields are not range-checked). The
simulator uses pynmeagps to *generate* sentences, which gives the parser an
independent cross-check.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field, replace

from drivers.samples import GnssFix

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1000.0 / 3600.0
MAX_LINE_BYTES = 256  # longer than any NMEA sentence, even high-precision ones
DECODED = frozenset({"GGA", "RMC", "VTG", "GST", "HDT", "THS"})
#: RMC/GNS mode indicator to GGA quality
MODE_QUALITY = {"N": 0, "A": 1, "D": 2, "P": 3, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8}


class NmeaError(ValueError):
    """A sentence that is not accepted; ``reason`` is a short counter key."""

    def __init__(self, reason: str, message: str) -> None:
        super().__init__(message)
        self.reason = reason


@dataclass(frozen=True)
class Sentence:
    """A checksummed sentence split into fields (without ``$``, ``*HH``)."""

    talker: str
    kind: str
    fields: tuple[str, ...]


def checksum(body: str) -> int:
    """XOR of the characters between ``$`` and ``*``."""
    c = 0
    for ch in body.encode("ascii"):
        c ^= ch
    return c


def split(line: str | bytes) -> Sentence:
    """Check and split one sentence.

    :raises NmeaError: reasons ``format``, ``checksum``, ``no_checksum``, ``charset``.
    """
    if isinstance(line, bytes):
        try:
            text = line.decode("ascii")
        except UnicodeDecodeError as exc:
            raise NmeaError("charset", "non-ASCII bytes in the sentence") from exc
    else:
        text = line
    text = text.strip("\r\n")
    if not text.startswith("$"):
        raise NmeaError("format", "does not start with '$'")
    star = text.rfind("*")
    if star < 0:
        raise NmeaError("no_checksum", "no '*hh' checksum")
    body, ck = text[1:star], text[star + 1 :]
    if len(ck) != 2 or any(c not in "0123456789abcdefABCDEF" for c in ck):
        raise NmeaError("checksum", f"malformed checksum field {ck!r}")
    if any(not (32 <= ord(ch) <= 126) or ch in "$*!" for ch in body):
        raise NmeaError("charset", "control or reserved character in the sentence")
    if checksum(body) != int(ck, 16):
        raise NmeaError("checksum", f"checksum {ck} does not match {checksum(body):02X}")
    parts = body.split(",")
    address = parts[0]
    if not address or not address.isalnum() or not address.isupper():
        raise NmeaError("format", f"bad address field {address!r}")
    if address.startswith("P"):
        return Sentence("P", address[1:], tuple(parts[1:]))
    if len(address) != 5:  # a vendor's own sentence (e.g. Unicore's GYOACC): valid, unused
        return Sentence("", address, tuple(parts[1:]))
    return Sentence(address[:2], address[2:], tuple(parts[1:]))


# --------------------------------------------------------------------------- fields


def _need(fields: tuple[str, ...], n: int, kind: str) -> None:
    if len(fields) < n:
        raise NmeaError("truncated", f"{kind} has {len(fields)} fields, needs {n}")


def _float(s: str, what: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    if s == "":
        return None
    try:
        v = float(s)
    except ValueError as exc:
        raise NmeaError("field", f"{what}: {s!r} is not a number") from exc
    if not math.isfinite(v) or not lo <= v <= hi:
        raise NmeaError("field", f"{what}: {s!r} out of range")
    return v


def _int(s: str, what: str, lo: int, hi: int) -> int | None:
    if s == "":
        return None
    if not s.isdigit():
        raise NmeaError("field", f"{what}: {s!r} is not an integer")
    v = int(s)
    if not lo <= v <= hi:
        raise NmeaError("field", f"{what}: {v} out of range")
    return v


def _time(s: str) -> str | None:
    """hhmmss[.sss] checked and normalised to ``hh:mm:ss.sss``."""
    if s == "":
        return None
    head, _, frac = s.partition(".")
    if len(head) != 6 or not head.isdigit() or (frac and not frac.isdigit()):
        raise NmeaError("field", f"time {s!r} is not hhmmss.ss")
    hh, mm, ss = int(head[:2]), int(head[2:4]), int(head[4:])
    if hh > 23 or mm > 59 or ss > 60:
        raise NmeaError("field", f"time {s!r} out of range")
    ms = int(round(float("0." + frac) * 1000)) if frac else 0
    if ms >= 1000:  # .9995 and up
        ms = 999
    return f"{hh:02d}:{mm:02d}:{ss:02d}.{ms:03d}"


def _angle(value: str, hemi: str, deg_digits: int, what: str) -> float | None:
    """(d)ddmm.mmmm plus hemisphere to signed degrees."""
    if value == "" and hemi == "":
        return None
    if value == "" or hemi == "":
        raise NmeaError("field", f"{what}: value and hemisphere must both be present")
    head, _, frac = value.partition(".")
    if len(head) != deg_digits + 2 or not head.isdigit() or (frac and not frac.isdigit()):
        raise NmeaError("field", f"{what}: {value!r} is not {'d' * deg_digits}mm.mmm")
    deg = int(head[:deg_digits])
    minutes = float(head[deg_digits:] + ("." + frac if frac else ""))
    if minutes >= 60.0:
        raise NmeaError("field", f"{what}: {minutes} minutes")
    v = deg + minutes / 60.0
    limit = 90.0 if deg_digits == 2 else 180.0
    if v > limit:
        raise NmeaError("field", f"{what}: {v} out of range")
    pos, neg = ("N", "S") if deg_digits == 2 else ("E", "W")
    if hemi == neg:
        return -v
    if hemi != pos:
        raise NmeaError("field", f"{what}: hemisphere {hemi!r}")
    return v


def _date(s: str) -> str | None:
    """ddmmyy to ``20yy-mm-dd`` (RMC)."""
    if s == "":
        return None
    if len(s) != 6 or not s.isdigit():
        raise NmeaError("field", f"date {s!r} is not ddmmyy")
    dd, mm, yy = int(s[:2]), int(s[2:4]), int(s[4:])
    if not (1 <= dd <= 31 and 1 <= mm <= 12):
        raise NmeaError("field", f"date {s!r} out of range")
    year = 2000 + yy if yy < 80 else 1900 + yy
    return f"{year:04d}-{mm:02d}-{dd:02d}"


# --------------------------------------------------------------------------- decoded


@dataclass(frozen=True)
class Decoded:
    """The values of one sentence that matter for guidance (None = absent)."""

    talker: str
    kind: str
    time_utc: str | None = None
    date: str | None = None
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    quality: int | None = None
    satellites: int | None = None
    hdop: float | None = None
    age_s: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None
    heading_deg: float | None = None
    sigma_lat_m: float | None = None
    sigma_lon_m: float | None = None
    sigma_alt_m: float | None = None
    roll_deg: float | None = None
    valid: bool = True


def decode(s: Sentence) -> Decoded | None:
    """Decode a split sentence; None for kinds we do not use.

    :raises NmeaError: reasons ``truncated`` and ``field``.
    """
    k, f = s.kind, s.fields
    if s.talker == "P" and k == "TNL" and f and f[0] == "AVR":
        return _avr(f)
    if s.talker in ("P", "") or k not in DECODED:
        return None
    if k == "GGA":
        _need(f, 14, k)
        q = _int(f[5], "quality", 0, 8)
        return Decoded(
            s.talker, k, time_utc=_time(f[0]), lat_deg=_angle(f[1], f[2], 2, "latitude"),
            lon_deg=_angle(f[3], f[4], 3, "longitude"), quality=0 if q is None else q,
            satellites=_int(f[6], "satellites", 0, 255), hdop=_float(f[7], "hdop", 0, 100),
            alt_m=_float(f[8], "altitude", -2000, 100000), age_s=_float(f[12], "age", 0, 1e6),
        )
    if k == "RMC":
        _need(f, 11, k)
        status = f[1]
        if status not in ("A", "V", ""):
            raise NmeaError("field", f"RMC status {status!r}")
        mode = f[11] if len(f) > 11 else ""
        knots = _float(f[6], "speed", 0, 1000)
        return Decoded(
            s.talker, k, time_utc=_time(f[0]), lat_deg=_angle(f[2], f[3], 2, "latitude"),
            lon_deg=_angle(f[4], f[5], 3, "longitude"),
            speed_mps=None if knots is None else knots * KNOT_MPS,
            course_deg=_float(f[7], "course", 0, 360), date=_date(f[8]),
            quality=MODE_QUALITY.get(mode[:1]) if status == "A" else 0,
            valid=status == "A",
        )
    if k == "VTG":
        _need(f, 8, k)
        knots = _float(f[4], "speed", 0, 1000)
        kmh = _float(f[6], "speed", 0, 2000)
        spd = knots * KNOT_MPS if knots is not None else None
        if spd is None and kmh is not None:
            spd = kmh * KMH_MPS
        mode = f[8] if len(f) > 8 else ""
        return Decoded(s.talker, k, speed_mps=spd, course_deg=_float(f[0], "course", 0, 360),
                       valid=mode[:1] not in ("N",))
    if k == "GST":
        _need(f, 8, k)
        return Decoded(
            s.talker, k, time_utc=_time(f[0]), sigma_lat_m=_float(f[5], "sigma lat", 0, 1e6),
            sigma_lon_m=_float(f[6], "sigma lon", 0, 1e6),
            sigma_alt_m=_float(f[7], "sigma alt", 0, 1e6),
        )
    if k == "HDT":
        _need(f, 2, k)
        return Decoded(s.talker, k, heading_deg=_float(f[0], "heading", 0, 360))
    # THS: heading, mode (A autonomous, E estimated, M manual, S simulator, V invalid)
    _need(f, 2, k)
    ok = f[1] in ("A", "E")
    return Decoded(s.talker, k, heading_deg=_float(f[0], "heading", 0, 360) if ok else None,
                   valid=ok)


AVR_QUALITY_OK = (2, 3)  # RTK float, RTK fixed: the antennas' baseline is resolved


def _avr(f: tuple[str, ...]) -> Decoded:
    """``PTNL,AVR,time,yaw,Yaw,tilt,Tilt,roll,Roll,range,quality,pdop,sats``: an
    antenna pair along the vehicle fills tilt, one across it fills roll (the other
    pair of fields is empty). Trimble does not document the roll's sign: we pass it
    on as sent and the machine file says how to read it (``rtk.roll_invert``)."""
    _need(f, 10, "PTNL,AVR")
    if f[3] != "Yaw" or f[5] not in ("Tilt", "") or f[7] not in ("Roll", ""):
        raise NmeaError("field", "PTNL,AVR: the Yaw/Tilt/Roll labels are wrong")
    _float(f[2], "yaw", -360, 360)
    _float(f[4], "tilt", -90, 90)
    roll = _float(f[6], "roll", -90, 90) if f[7] == "Roll" else None
    q = _int(f[9], "AVR quality", 0, 9)
    ok = q in AVR_QUALITY_OK and roll is not None
    return Decoded("P", "AVR", time_utc=_time(f[1]), roll_deg=roll if ok else None, valid=ok)


# --------------------------------------------------------------------------- streams


@dataclass
class LineSplitter:
    """Cuts a byte stream into candidate sentences, skipping binary noise.

    ``bytes_in`` counts every byte fed; ``counters`` counts discarded bytes
    and truncated lines.
    """

    counters: Counter[str] = field(default_factory=Counter)
    bytes_in: int = 0
    _buf: bytearray = field(default_factory=bytearray)
    _in_line: bool = False

    def feed(self, data: bytes) -> Iterator[bytes]:
        """Yield each complete ``$...`` line found in ``data`` (and before)."""
        self.bytes_in += len(data)
        buf = self._buf
        for b in data:
            if not self._in_line:
                if b == 0x24:  # '$'
                    self._in_line = True
                    buf.clear()
                    buf.append(b)
                else:
                    self.counters["skipped_bytes"] += 1
                continue
            if b == 0x24:  # a new sentence starts inside this one: drop the partial line
                self.counters["rejected:truncated"] += 1
                buf.clear()
                buf.append(b)
            elif b in (0x0A, 0x0D):
                self._in_line = False
                yield bytes(buf)
                buf.clear()
            elif len(buf) >= MAX_LINE_BYTES:
                self.counters["rejected:too_long"] += 1
                self._in_line = False
                buf.clear()
            else:
                buf.append(b)

    def flush(self) -> bytes | None:
        """At end of input: a partial line left over is truncated (counted)."""
        if self._in_line and self._buf:
            self.counters["rejected:truncated"] += 1
        self._in_line = False
        self._buf.clear()
        return None


@dataclass
class FixAssembler:
    """Merges decoded sentences into one :class:`GnssFix` per epoch.

    The first position-bearing sentence of an epoch (GGA or RMC; the epoch
    is the UTC time tag) creates the fix; later sentences of the same epoch
    refine it (GGA's quality and altitude win over RMC's mode). VTG, HDT and
    THS carry no time and join the current epoch. GST joins the epoch of its
    time tag. :meth:`add` returns the current epoch's fix whenever it changed,
    so a consumer always has the newest, most complete fix; ``completed``
    returns each epoch's final fix once the next epoch starts.
    """

    seq: int = 0
    date: str | None = None
    _fix: GnssFix | None = None
    _epoch: str | None = None
    _gst: Decoded | None = None
    _heading: float | None = None
    _roll: float | None = None
    _heading_epoch: str | None = None
    _roll_epoch: str | None = None

    def _new_fix(self, d: Decoded, t_rx_ns: int) -> GnssFix:
        self.seq += 1
        gst = self._gst if self._gst is not None and self._gst.time_utc == d.time_utc else None
        # (a VTG joins the epoch it comes in: one from before this epoch is not used)
        return GnssFix(
            t_rx_ns=t_rx_ns, seq=self.seq, time_utc=d.time_utc, lat_deg=d.lat_deg,
            lon_deg=d.lon_deg, alt_m=d.alt_m, quality=d.quality or 0, satellites=d.satellites,
            hdop=d.hdop, age_s=d.age_s,
            speed_mps=d.speed_mps, course_deg=d.course_deg,
            heading_deg=self._heading,
            sigma_lat_m=gst.sigma_lat_m if gst else None,
            sigma_lon_m=gst.sigma_lon_m if gst else None,
            sigma_alt_m=gst.sigma_alt_m if gst else None, talker=d.talker,
            roll_deg=self._roll,
        )

    def add(self, d: Decoded, t_rx_ns: int) -> tuple[GnssFix | None, GnssFix | None]:
        """Feed one sentence. Returns (updated current fix or None, completed fix or None)."""
        completed: GnssFix | None = None
        if d.date is not None:
            self.date = d.date
        if d.kind in ("GGA", "RMC"):
            if d.time_utc != self._epoch or self._fix is None:
                completed = self._fix
                # a heading or roll joins the epoch it came in and the next one (it
                # usually follows the GGA); one the last epoch did not renew is gone
                if self._heading_epoch != self._epoch:
                    self._heading = None
                if self._roll_epoch != self._epoch:
                    self._roll = None
                self._epoch = d.time_utc
                if d.kind == "RMC" and not d.valid:
                    self._fix = None
                    return None, completed
                self._fix = self._new_fix(d, t_rx_ns)
                return self._fix, completed
            f = self._fix
            if d.kind == "GGA":
                f = replace(f, lat_deg=d.lat_deg, lon_deg=d.lon_deg, alt_m=d.alt_m,
                            quality=d.quality or 0, satellites=d.satellites, hdop=d.hdop,
                            age_s=d.age_s, talker=d.talker)
            elif d.valid:
                f = replace(f, speed_mps=d.speed_mps, course_deg=d.course_deg)
            self._fix = f
            return f, None
        if d.kind == "VTG":
            if not d.valid:
                return None, None
            if self._fix is not None:
                self._fix = replace(self._fix, speed_mps=d.speed_mps, course_deg=d.course_deg)
                return self._fix, None
            return None, None
        if d.kind == "GST":
            self._gst = d
            if self._fix is not None and d.time_utc == self._epoch:
                self._fix = replace(self._fix, sigma_lat_m=d.sigma_lat_m,
                                    sigma_lon_m=d.sigma_lon_m, sigma_alt_m=d.sigma_alt_m)
                return self._fix, None
            return None, None
        if d.kind == "AVR":
            self._roll_epoch = self._epoch
            self._roll = d.roll_deg if d.valid else None
            if self._fix is not None:
                self._fix = replace(self._fix, roll_deg=self._roll)
                return self._fix, None
            return None, None
        # HDT / THS
        self._heading_epoch = self._epoch
        self._heading = d.heading_deg if d.valid else None
        if self._fix is not None:
            self._fix = replace(self._fix, heading_deg=self._heading)
            return self._fix, None
        return None, None

    def finish(self) -> GnssFix | None:
        """At end of input: the last epoch's fix."""
        f, self._fix = self._fix, None
        return f


@dataclass
class NmeaReader:
    """Bytes in, fixes out, with counters: the whole receive path.

    ``counters``: ``sentences`` (accepted), ``ignored`` (valid but unused
    kinds), ``rejected:<reason>``, ``skipped_bytes``, ``fixes`` (epochs).
    """

    splitter: LineSplitter = field(default_factory=LineSplitter)
    assembler: FixAssembler = field(default_factory=FixAssembler)
    latest: GnssFix | None = None
    accepted: list[bytes] | None = None  # with a list here, every accepted line is kept

    @property
    def counters(self) -> Counter[str]:
        return self.splitter.counters

    def feed(self, data: bytes, t_rx_ns: int) -> list[GnssFix]:
        """Feed bytes; returns the fixes of the epochs completed by them."""
        done: list[GnssFix] = []
        for line in self.splitter.feed(data):
            _fix, completed = self.feed_line(line, t_rx_ns)
            if completed is not None:
                done.append(completed)
        return done

    def feed_line(self, line: bytes, t_rx_ns: int) -> tuple[GnssFix | None, GnssFix | None]:
        """One candidate line; rejected lines are counted, never raised."""
        c = self.counters
        try:
            s = split(line)
            d = decode(s)
        except NmeaError as exc:
            c[f"rejected:{exc.reason}"] += 1
            return None, None
        if d is None:
            c["ignored"] += 1
            return None, None
        c["sentences"] += 1
        if self.accepted is not None:
            self.accepted.append(line)
        fix, completed = self.assembler.add(d, t_rx_ns)
        if fix is not None:
            self.latest = fix
        if completed is not None:
            c["fixes"] += 1
        return fix, completed

    def finish(self) -> list[GnssFix]:
        self.splitter.flush()
        last = self.assembler.finish()
        if last is not None:
            self.counters["fixes"] += 1
            return [last]
        return []


def format_sentence(body: str) -> str:
    """``$body*HH\\r\\n`` with the checksum (for tests and mocks)."""
    return f"${body}*{checksum(body):02X}\r\n"
