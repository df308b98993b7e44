"""NMEA 0183 for RTK receivers: a strict line parser, a resynchronising
stream splitter and a per-epoch fix assembler.

Pure code (no I/O): the serial driver, the replay command and the simulator's
tests all go through it. Policy:

* a checksum is required and must match; a sentence without one is rejected;
* only printable ASCII between ``$`` and ``*``; fields are checked for
  syntax and range (a latitude of 95 degrees is rejected, not clamped);
* numbers follow the NMEA grammar, not Python's: ASCII digits with one optional
  decimal point, a sign only in fields that can be negative (``float()`` would
  take ``1_0``, `` 1``, ``1e3``, ``inf``, ``nan``; ``int()`` Unicode digits);
* any talker (GP, GN, GL, GA, GB, GQ, GI, BD ...); GGA, RMC, GNS, GSA, VTG,
  GST, HDT and THS are decoded, and Trimble's ``PTNL,AVR`` (a dual antenna's
  roll); other valid sentences are counted and ignored;
* a fix only when the receiver says it has one: GGA quality 1-5 (not 0 none,
  6 dead reckoning, 7 manual, 8 simulator) with satellites in use not 0 (an
  empty field is fine); RMC status A, mode not N/E/M/S, NMEA 4.1 navigational
  status not U; GNS with at least one constellation in a fix mode; a GSA of
  the epoch not fix type 1. One sentence of an epoch saying no fix withdraws
  the epoch's fix (counted: ``nofix:<reason>``, ``disagree:fix``), and the
  reader's ``latest`` is a quality-0 sample without a position from then on
  (the receiver talks but has no fix: not the same as a silent one);
* the epoch must advance: a GGA/RMC/GNS older than the last epoch with a fix
  (by RMC date where known, else by time of day with the midnight rollover) is
  rejected (``rejected:stale_epoch``); the same time refines the epoch;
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

import datetime
import functools
import math
import operator
import re
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

from drivers.frozen import build, evolve
from drivers.samples import GnssFix

KNOT_MPS = 1852.0 / 3600.0
KMH_MPS = 1000.0 / 3600.0
MAX_LINE_BYTES = 256  # longer than any NMEA sentence, even high-precision ones
DECODED = frozenset({"GGA", "RMC", "GNS", "GSA", "VTG", "GST", "HDT", "THS"})
POSITION_KINDS = frozenset({"GGA", "RMC", "GNS"})  # each opens or refines an epoch
#: RMC/GNS mode indicator to GGA quality
MODE_QUALITY = {"N": 0, "A": 1, "D": 2, "P": 3, "R": 4, "F": 5, "E": 6, "M": 7, "S": 8}
#: the GGA qualities that are a position fix: 1 autonomous, 2 differential, 3 PPS/precise,
#: 4 RTK fixed, 5 RTK float. Not 0 (none), 6 (dead reckoning: estimated, not measured),
#: 7 (manual input) or 8 (simulator).
FIX_QUALITIES = frozenset({1, 2, 3, 4, 5})
#: how precise a fix quality is, for "the less precise of two wins" (higher = better)
QUALITY_RANK = {1: 1, 2: 2, 3: 3, 5: 4, 4: 5}
NAV_STATUS = frozenset({"S", "C", "U", "V", ""})  # NMEA 4.1 RMC/GNS navigational status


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
    return _xor_bytes(body.encode("ascii"))


_FOLD_MAX_BYTES = 256  # what the 8 folds below cover (2**8 bytes); longer: byte by byte


def _xor_bytes(data: bytes) -> int:
    """XOR of the bytes: read as one integer, folded in halves down to a byte (the XOR
    of the two halves' bytes is the XOR of all; the bits above each fold's lower half
    are left as they are and cut off at the end)."""
    if len(data) > _FOLD_MAX_BYTES:
        return functools.reduce(operator.xor, data, 0)
    x = int.from_bytes(data, "little")
    # the folds from 256 bytes written out (every sentence goes through here, twice in
    # the simulator: a loop's own work was most of it); folding bytes that are not
    # there (zeros) changes nothing
    x ^= x >> 1024
    x ^= x >> 512
    x ^= x >> 256
    x ^= x >> 128
    x ^= x >> 64
    x ^= x >> 32
    x ^= x >> 16
    x ^= x >> 8
    return x & 0xFF


#: a character a sentence's body must not hold: a control or non-ASCII character, or
#: one of the delimiters
_BAD_CHAR = re.compile(r"[^\x20-\x7e]|[$*!]")
#: the bytes that end a line's run of ordinary bytes (LineSplitter)
_LINE_SPECIAL = re.compile(rb"[$\r\n]")
#: one or more lines, each ``$``, at most MAX_LINE_BYTES in all without '$', CR or LF
#: after it, and CR LF (LineSplitter.feed's fast path)
_WHOLE_LINES = re.compile(rb"(?:\$[^$\r\n]{0,%d}\r\n)+" % (MAX_LINE_BYTES - 1))
#: a line that passes every check of :func:`split` up to the checksum's value: ``$``,
#: a body of printable ASCII without ``$``, ``*`` or ``!``, ``*``, two hex digits
_WELL_FORMED = re.compile(rb"\$([ \x22\x23\x25-\x29\x2b-\x7e]*)\*([0-9A-Fa-f]{2})")


def split(line: str | bytes) -> Sentence:
    """Check and split one sentence.

    :raises NmeaError: reasons ``format``, ``checksum``, ``no_checksum``, ``charset``.
    """
    return Sentence(*_split(line))


def _split(line: str | bytes) -> tuple[str, str, tuple[str, ...]]:
    """:func:`split`'s talker, kind and fields."""
    if type(line) is bytes:
        m = _WELL_FORMED.fullmatch(line)
        if m is not None:  # every check up to the checksum's value passed
            raw, ck = m.groups()
            got = _xor_bytes(raw)
            if got == int(ck, 16):
                return _fields(raw.decode("ascii"))
            raise NmeaError("checksum", f"checksum {ck.decode()} does not match {got:02X}")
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
    if _BAD_CHAR.search(body) is not None:
        raise NmeaError("charset", "control or reserved character in the sentence")
    if checksum(body) != int(ck, 16):
        raise NmeaError("checksum", f"checksum {ck} does not match {checksum(body):02X}")
    return _fields(body)


def _fields(body: str) -> tuple[str, str, tuple[str, ...]]:
    """A checksummed body's talker, kind and fields.

    :raises NmeaError: ``format``, a bad address field.
    """
    address, *parts = body.split(",")
    if not address or not address.isalnum() or not address.isupper():
        raise NmeaError("format", f"bad address field {address!r}")
    if address[0] == "P":
        return "P", address[1:], tuple(parts)
    if len(address) != 5:  # a vendor's own sentence (e.g. Unicore's GYOACC): valid, unused
        return "", address, tuple(parts)
    return address[:2], address[2:], tuple(parts)


# --------------------------------------------------------------------------- fields


def _need(fields: tuple[str, ...], n: int, kind: str) -> None:
    if len(fields) < n:
        raise NmeaError("truncated", f"{kind} has {len(fields)} fields, needs {n}")


def _digits(s: str) -> bool:
    """One or more ASCII digits (``str.isdigit`` also takes Unicode digits)."""
    return s.isascii() and s.isdigit()  # isdigit: at least one, and "" is not


#: the NMEA number grammar: an optional sign (only where the field allows a negative
#: value), ASCII digits (``\d`` would take others) with at most one decimal point and a
#: digit on at least one side of it. Nothing else: no blanks, ``_``, exponent, ``inf``,
#: ``nan`` or hex, all of which Python's ``float()`` takes.
_DECIMAL = re.compile(r"[0-9]+(?:\.[0-9]*)?|\.[0-9]+")
_SIGNED_DECIMAL = re.compile(r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)")


#: hhmmss[.sss]: six ASCII digits, then nothing, or a point and any number of digits
_HHMMSS = re.compile(r"([0-9]{2})([0-9]{2})([0-9]{2})(?:\.([0-9]*))?")
#: (d)ddmm[.mmm] by the degrees' digits (2 latitude, 3 longitude): the degrees, the minutes
_DEGREES_MINUTES = {n: re.compile(rf"([0-9]{{{n}}})([0-9]{{2}}(?:\.[0-9]*)?)") for n in (2, 3)}


def _float(s: str, what: str, lo: float = -math.inf, hi: float = math.inf) -> float | None:
    """A decimal field; a sign is allowed only when the range has negative values."""
    if s == "":
        return None
    if (_SIGNED_DECIMAL if lo < 0 else _DECIMAL).fullmatch(s) is None:
        raise NmeaError("field", f"{what}: {s!r} is not a number")
    v = float(s)  # safe: the grammar above is a subset of what float() reads exactly
    if not math.isfinite(v) or not lo <= v <= hi:
        raise NmeaError("field", f"{what}: {s!r} out of range")
    return v


def _int(s: str, what: str, lo: int, hi: int) -> int | None:
    if s == "":
        return None
    if not _digits(s):
        raise NmeaError("field", f"{what}: {s!r} is not an integer")
    v = int(s)
    if not lo <= v <= hi:
        raise NmeaError("field", f"{what}: {v} out of range")
    return v


def _time(s: str) -> str | None:
    """hhmmss[.sss] checked and normalised to ``hh:mm:ss.sss``."""
    if s == "":
        return None
    m = _HHMMSS.fullmatch(s)
    if m is None:
        raise NmeaError("field", f"time {s!r} is not hhmmss.ss")
    # (two ASCII digits each: as strings they compare as their numbers do, and are
    # already written as the result wants them)
    hh, mm, ss, frac = m.groups("")
    if hh > "23" or mm > "59" or ss > "60":
        raise NmeaError("field", f"time {s!r} out of range")
    if len(frac) <= 3:  # whole milliseconds: the digits are the rounding's result
        return f"{hh}:{mm}:{ss}.{frac:0<3}"
    ms = int(round(float("0." + frac) * 1000))
    if ms >= 1000:  # .9995 and up
        ms = 999
    return f"{hh}:{mm}:{ss}.{ms:03d}"


def _angle(value: str, hemi: str, deg_digits: int, what: str) -> float | None:
    """(d)ddmm.mmmm plus hemisphere to signed degrees."""
    if value == "" and hemi == "":
        return None
    if value == "" or hemi == "":
        raise NmeaError("field", f"{what}: value and hemisphere must both be present")
    m = _DEGREES_MINUTES[deg_digits].fullmatch(value)
    if m is None:
        raise NmeaError("field", f"{what}: {value!r} is not {'d' * deg_digits}mm.mmm")
    deg = int(m[1])
    minutes = float(m[2])  # ("mm." reads as "mm")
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
    if len(s) != 6 or not _digits(s):
        raise NmeaError("field", f"date {s!r} is not ddmmyy")
    dd, mm, yy = int(s[:2]), int(s[2:4]), int(s[4:])
    if not (1 <= dd <= 31 and 1 <= mm <= 12):
        raise NmeaError("field", f"date {s!r} out of range")
    year = 2000 + yy if yy < 80 else 1900 + yy
    try:
        day = datetime.date(year, mm, dd)
    except ValueError as exc:  # 31 April, 29 February of 2026
        raise NmeaError("field", f"date {s!r} does not exist") from exc
    return day.isoformat()  # yyyy-mm-dd


# --------------------------------------------------------------------------- decoded


@dataclass(frozen=True)
class Decoded:
    """The values of one sentence that matter for guidance (None = absent).

    ``no_fix``: for GGA, RMC, GNS and GSA, why the receiver says it has no
    position fix (a counter key, e.g. ``gga_quality_0``); None when it says
    it has one. ``quality`` of an RMC or GNS is its mode indicator's GGA
    equivalent (None: no mode field, an NMEA < 2.3 receiver).
    """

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
    no_fix: str | None = None


def _gga_no_fix(q: int, sats: int | None, lat: float | None, lon: float | None) -> str | None:
    if q not in FIX_QUALITIES:
        return f"gga_quality_{q}"
    if sats == 0:  # "1,00,": a position the receiver computed from no satellite
        return "gga_no_satellites"
    if lat is None or lon is None:
        return "gga_no_position"
    return None


def _nav_status(f: tuple[str, ...], i: int, kind: str) -> str:
    """NMEA 4.1's navigational status (RMC, GNS): S safe, C caution, U unsafe,
    V not valid = the receiver gives no status (u-blox always sends V)."""
    nav = f[i] if len(f) > i else ""
    if nav not in NAV_STATUS:
        raise NmeaError("field", f"{kind} navigational status {nav!r}")
    return nav


def decode(s: Sentence) -> Decoded | None:
    """Decode a split sentence; None for kinds we do not use.

    :raises NmeaError: reasons ``truncated`` and ``field``.
    """
    return _decode(s.talker, s.kind, s.fields)


def _decode(talker: str, k: str, f: tuple[str, ...]) -> Decoded | None:
    """:func:`decode` of a sentence's talker, kind and fields."""
    if talker == "P" and k == "TNL" and f and f[0] == "AVR":
        return _avr(f)
    if talker in ("P", ""):
        return None
    decoder = _DECODERS.get(k)
    return None if decoder is None else decoder(talker, f)


def _gga(talker: str, f: tuple[str, ...]) -> Decoded:
    """``GGA,time,lat,N,lon,E,quality,sats,hdop,alt,M,sep,M,age,station``."""
    _need(f, 14, "GGA")
    q = _int(f[5], "quality", 0, 8)
    q = 0 if q is None else q
    lat, lon = _angle(f[1], f[2], 2, "latitude"), _angle(f[3], f[4], 3, "longitude")
    sats = _int(f[6], "satellites", 0, 255)
    return build(
        Decoded, talker=talker, kind="GGA", time_utc=_time(f[0]), lat_deg=lat, lon_deg=lon,
        quality=q, satellites=sats, hdop=_float(f[7], "hdop", 0, 100),
        alt_m=_float(f[8], "altitude", -2000, 100000), age_s=_float(f[12], "age", 0, 1e6),
        no_fix=_gga_no_fix(q, sats, lat, lon),
    )


def _rmc(talker: str, f: tuple[str, ...]) -> Decoded:
    """``RMC,time,status,lat,N,lon,E,knots,course,date,magvar,E[,mode[,navstatus]]``."""
    _need(f, 11, "RMC")
    status = f[1]
    if status not in ("A", "V", ""):
        raise NmeaError("field", f"RMC status {status!r}")
    mode = f[11] if len(f) > 11 else ""
    if mode[:1] not in MODE_QUALITY and mode != "":
        raise NmeaError("field", f"RMC mode {mode!r}")
    nav = _nav_status(f, 12, "RMC")
    knots = _float(f[6], "speed", 0, 1000)
    lat, lon = _angle(f[2], f[3], 2, "latitude"), _angle(f[4], f[5], 3, "longitude")
    mq = MODE_QUALITY.get(mode[:1]) if mode else None
    no_fix: str | None = None
    if status != "A":
        no_fix = f"rmc_status_{status or 'empty'}"
    elif mq is not None and mq not in FIX_QUALITIES:
        no_fix = f"rmc_mode_{mode[:1]}"
    elif nav == "U":
        no_fix = "rmc_unsafe"
    elif lat is None or lon is None:
        no_fix = "rmc_no_position"
    return build(
        Decoded, talker=talker, kind="RMC", time_utc=_time(f[0]), lat_deg=lat, lon_deg=lon,
        speed_mps=None if knots is None else knots * KNOT_MPS,
        course_deg=_float(f[7], "course", 0, 360), date=_date(f[8]),
        quality=mq if status == "A" else 0, valid=status == "A", no_fix=no_fix,
    )


def _gsa(talker: str, f: tuple[str, ...]) -> Decoded:
    """``GSA``: selection (M/A), fix type (1 none, 2 2-D, 3 3-D), 12 PRNs, PDOP, HDOP,
    VDOP [, system id]: one per constellation on multi-GNSS receivers."""
    _need(f, 2, "GSA")
    fix_type = _int(f[1], "GSA fix type", 1, 3)
    return build(Decoded, talker=talker, kind="GSA",
                 no_fix="gsa_no_fix" if fix_type == 1 else None)


def _vtg(talker: str, f: tuple[str, ...]) -> Decoded:
    """``VTG,course,T,magnetic,M,knots,N,km/h,K[,mode]``."""
    _need(f, 8, "VTG")
    knots = _float(f[4], "speed", 0, 1000)
    kmh = _float(f[6], "speed", 0, 2000)
    spd = knots * KNOT_MPS if knots is not None else None
    if spd is None and kmh is not None:
        spd = kmh * KMH_MPS
    mode = f[8] if len(f) > 8 else ""
    return build(Decoded, talker=talker, kind="VTG", speed_mps=spd,
                 course_deg=_float(f[0], "course", 0, 360), valid=mode[:1] not in ("N",))


def _gst(talker: str, f: tuple[str, ...]) -> Decoded:
    """``GST,time,rms,major,minor,orientation,sigma lat,sigma lon,sigma alt``."""
    _need(f, 8, "GST")
    return build(
        Decoded, talker=talker, kind="GST", time_utc=_time(f[0]),
        sigma_lat_m=_float(f[5], "sigma lat", 0, 1e6),
        sigma_lon_m=_float(f[6], "sigma lon", 0, 1e6),
        sigma_alt_m=_float(f[7], "sigma alt", 0, 1e6),
    )


def _hdt(talker: str, f: tuple[str, ...]) -> Decoded:
    """``HDT,heading,T``."""
    _need(f, 2, "HDT")
    return build(Decoded, talker=talker, kind="HDT",
                 heading_deg=_float(f[0], "heading", 0, 360))


def _ths(talker: str, f: tuple[str, ...]) -> Decoded:
    """``THS,heading,mode``: mode A autonomous, E estimated, M manual, S simulator,
    V invalid."""
    _need(f, 2, "THS")
    ok = f[1] in ("A", "E")
    return build(Decoded, talker=talker, kind="THS",
                 heading_deg=_float(f[0], "heading", 0, 360) if ok else None, valid=ok)


def _gns(talker: str, f: tuple[str, ...]) -> Decoded:
    """``GNS,time,lat,N,lon,E,mode,sats,hdop,alt,sep,age,station[,navstatus]``: one
    mode character per constellation (GPS, GLONASS, Galileo, BeiDou, ...), e.g.
    ``AN`` = GPS autonomous, GLONASS none. The epoch's quality is the best
    constellation's; all of them N/E/M/S is no fix."""
    _need(f, 12, "GNS")
    mode = f[5]
    if any(c not in MODE_QUALITY for c in mode):
        raise NmeaError("field", f"GNS mode {mode!r}")
    nav = _nav_status(f, 12, "GNS")
    lat, lon = _angle(f[1], f[2], 2, "latitude"), _angle(f[3], f[4], 3, "longitude")
    sats = _int(f[6], "satellites", 0, 255)
    fixes = [MODE_QUALITY[c] for c in mode if MODE_QUALITY[c] in FIX_QUALITIES]
    q = max(fixes, key=QUALITY_RANK.__getitem__) if fixes else (
        MODE_QUALITY[mode[0]] if mode else 0)
    no_fix: str | None = None
    if not fixes:
        no_fix = "gns_mode_" + (mode or "empty")[:1]  # N, E, M, S: every constellation's
    elif nav == "U":
        no_fix = "gns_unsafe"
    elif sats == 0:
        no_fix = "gns_no_satellites"
    elif lat is None or lon is None:
        no_fix = "gns_no_position"
    return build(Decoded, talker=talker, kind="GNS", time_utc=_time(f[0]), lat_deg=lat,
                 lon_deg=lon, alt_m=_float(f[8], "altitude", -2000, 100000), quality=q,
                 satellites=sats, hdop=_float(f[7], "hdop", 0, 100),
                 age_s=_float(f[10], "age", 0, 1e6), no_fix=no_fix)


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
    return build(Decoded, talker="P", kind="AVR", time_utc=_time(f[1]),
                 roll_deg=roll if ok else None, valid=ok)


#: the decoder of each kind in DECODED
_DECODERS = {"GGA": _gga, "RMC": _rmc, "GNS": _gns, "GSA": _gsa, "VTG": _vtg, "GST": _gst,
             "HDT": _hdt, "THS": _ths}
assert _DECODERS.keys() == DECODED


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
        if type(data) is not bytes:  # a bytearray or memoryview (a reader's own buffer)
            data = bytes(memoryview(data))
        self.bytes_in += len(data)
        counters = self.counters
        if not self._in_line and _WHOLE_LINES.fullmatch(data) is not None:
            # whole lines only (a receiver's epoch written at once): what the loop below
            # does with them, each line's LF skipped before the next line or at the end
            lines = data.split(b"\r\n")
            lines.pop()  # (the empty piece after the last CR LF)
            for k, line in enumerate(lines):
                if k:
                    counters["skipped_bytes"] += 1
                yield line
            counters["skipped_bytes"] += 1
            return
        buf = self._buf
        n = len(data)
        i = 0
        # a run of ordinary bytes at a time: outside a line, up to the next '$' (the
        # bytes before it skipped); in one, up to the next '$', CR or LF
        while i < n:
            if not self._in_line:
                j = data.find(b"$", i)
                if j < 0:
                    counters["skipped_bytes"] += n - i
                    return
                if j > i:
                    counters["skipped_bytes"] += j - i
                # the whole line in ``data`` (the usual case): straight out of it
                m = _LINE_SPECIAL.search(data, j + 1)
                if m is not None:
                    k = m.start()
                    if k - j <= MAX_LINE_BYTES and data[k] != 0x24:  # not too long, CR/LF
                        yield bytes(data[j:k])
                        i = k + 1
                        continue
                self._in_line = True
                buf.clear()
                buf.append(0x24)
                i = j + 1
                continue
            m = _LINE_SPECIAL.search(data, i)
            k = n if m is None else m.start()
            room = MAX_LINE_BYTES - len(buf)
            if k - i > room:  # the byte after the room makes the line too long: dropped
                counters["rejected:too_long"] += 1
                self._in_line = False
                buf.clear()
                i += room + 1
                continue
            buf += data[i:k]
            if k == n:
                return
            if data[k] == 0x24:  # a new sentence starts inside this one: drop the partial line
                counters["rejected:truncated"] += 1
                buf.clear()
                buf.append(0x24)
            else:  # CR or LF
                self._in_line = False
                yield bytes(buf)
                buf.clear()
            i = k + 1

    def flush(self) -> bytes | None:
        """At end of input: a partial line left over is truncated (counted)."""
        if self._in_line and self._buf:
            self.counters["rejected:truncated"] += 1
        self._in_line = False
        self._buf.clear()
        return None


DAY_MS = 86_400_000
#: without a date, a time earlier than the epoch's is the next day's only when the
#: epoch is this close before midnight and the new time this close after it
ROLLOVER_WINDOW_MS = 3_600_000
#: this many consecutive epochs, each newer than the last but all older than the
#: current one, and the receiver's clock has evidently been reset: follow it (a
#: single bad time tag must not lock the reader out until the clock catches up)
RESYNC_EPOCHS = 10
RTK_FIXED_QUALITY = 4  # GGA quality: RTK fixed
#: two position sentences of one epoch farther apart than this disagree: no fix for
#: the epoch (an RMC's 1e-4 minute is 0.19 m: a GGA refining it stays within)
EPOCH_POSITION_TOLERANCE_M = 0.5
#: two GGA/GNS of one epoch (full-precision positions of the same solution) farther
#: apart than this disagree: a GP and a GN solution, both RTK fixed, 5 cm apart, are
#: two answers
EPOCH_POSITION_TOLERANCE_PRECISE_M = 0.05
M_PER_DEG = 111_320.0  # a degree of latitude, near enough for a tolerance


def _ms_of_day(t: str) -> int:
    """``hh:mm:ss.sss`` (as :func:`_time` writes it) to milliseconds."""
    return (int(t[0:2]) * 3600 + int(t[3:5]) * 60 + int(t[6:8])) * 1000 + int(t[9:12])


def _day(date: str) -> int:
    """``yyyy-mm-dd`` (as :func:`_date` writes it, a real date) to a day number."""
    return datetime.date.fromisoformat(date).toordinal()


def _apart_m(f: GnssFix, d: Decoded) -> float:
    """How far a sentence's position is from the epoch's fix, m (0 when either has
    none)."""
    if None in (f.lat_deg, f.lon_deg, d.lat_deg, d.lon_deg):
        return 0.0
    assert f.lat_deg is not None and f.lon_deg is not None
    assert d.lat_deg is not None and d.lon_deg is not None
    dn = (d.lat_deg - f.lat_deg) * M_PER_DEG
    de = ((d.lon_deg - f.lon_deg + 180.0) % 360.0 - 180.0) * M_PER_DEG * math.cos(
        math.radians(f.lat_deg))
    return math.hypot(dn, de)


@dataclass
class FixAssembler:
    """Merges decoded sentences into one :class:`GnssFix` per epoch, and only
    when the receiver says it has a fix.

    The epoch is the UTC time tag of GGA, RMC and GNS. A sentence with a newer
    time opens the next epoch (completing the last one); the same time refines
    it; an older one is stale (a late, repeated or replayed sentence) and is
    rejected and counted (``rejected:stale_epoch``), as is a position sentence
    saying "fix" without a time tag (``rejected:no_time``). Newer means: later
    on the RMC date when both epochs have one; otherwise later in the day, or
    earlier but across midnight (23:59:59.9 then 00:00:00.0, both within
    :data:`ROLLOVER_WINDOW_MS` of it). After :data:`RESYNC_EPOCHS` stale epochs
    in a row that advance among themselves the reader follows the receiver's
    clock (``epoch_resync``).

    An epoch has a fix only while every position sentence of it (GGA, RMC, GNS,
    and a GSA in it) says so: one that says no fix (``nofix:<reason>``, e.g.
    ``nofix:gga_quality_0``) withdraws it for the whole epoch, and a conflict
    between sentences is counted (``disagree:fix``). Of the fix's quality, GGA's
    is the receiver's word: an RMC or GNS mode indicator gives it only until the
    epoch's GGA comes (Trimble receivers send RMC mode D with GGA quality 4 for
    an RTK fixed solution, so "the lower one" would lose every RTK fix); two mode
    indicators that differ give the less precise one. Differences are counted
    (``disagree:quality``). An RMC without a mode field (NMEA < 2.3) says fix but
    not which: quality 1 until a GGA or GNS of the epoch tells. VTG, HDT and THS
    carry no time and join the current epoch. GST joins the epoch of its time
    tag. :meth:`add` returns the current epoch's fix whenever it changed, so a
    consumer always has the newest, most complete fix; ``completed`` returns each
    epoch's final fix once the next epoch starts; :attr:`fix` is the current
    epoch's fix (None: no fix now).
    """

    seq: int = 0
    date: str | None = None
    counters: Counter[str] = field(default_factory=Counter)
    _fix: GnssFix | None = None
    _epoch: str | None = None
    _epoch_date: str | None = None
    # the last epoch that had a fix when it opened: what "newer" is measured from
    # (a receiver without a fix may send its clock's guess, e.g. 23:59:52 at cold boot)
    _ref_ms: int | None = None
    _ref_day: int | None = None
    _no_fix: str | None = None  # why the current epoch has no fix
    _quality_from: str = "none"  # the fix's quality is from: "gga", "mode" (RMC/GNS), "none"
    _stale_ms: int | None = None  # the last stale epoch, and how many in a row
    _stale_run: int = 0
    _gst: Decoded | None = None
    _heading: float | None = None
    _roll: float | None = None
    _heading_epoch: str | None = None
    _roll_epoch: str | None = None

    _no_fix_marker: GnssFix | None = None
    #: epochs so far whose final word was not RTK fixed (no fix, or another quality):
    #: every fix carries it, so a consumer reading only the newest fix still sees
    #: the epochs between its reads
    not_fixed_epochs: int = 0
    _pos_from: str = ""  # the kind of sentence the epoch's position is from

    def _revise(self, f: GnssFix, **changes: Any) -> GnssFix:
        """The current epoch's fix with ``changes``: a new ``seq`` when anything
        changed, so that every distinct fix has its own (a consumer that checks
        "new" by seq, or records a sample once per seq, sees each version)."""
        # unchanged as a dataclass compares its fields: the same object or equal
        for k, v in changes.items():
            w = getattr(f, k)
            if v is not w and v != w:
                break
        else:
            return f
        self.seq += 1
        return evolve(f, seq=self.seq, **changes)

    def _close_epoch(self) -> None:
        """The current epoch ends (a new one opens, or a no-fix without a time)."""
        if self._epoch is None and self._fix is None and self._no_fix is None:
            return  # nothing yet
        if self._fix is None or self._fix.quality != RTK_FIXED_QUALITY:
            self.not_fixed_epochs += 1

    @property
    def fix(self) -> GnssFix | None:
        """The current epoch's fix, None while the receiver says it has none."""
        return self._fix

    def no_fix_report(self, t_rx_ns: int) -> GnssFix | None:
        """While the current epoch has no fix because the receiver says so: a sample
        with quality 0 and no position (one per epoch, each with its own ``seq``),
        so that a receiver that talks but has no fix is told from a silent one.
        None when the epoch has a fix or nothing said it has none."""
        if self._fix is not None or self._no_fix is None:
            return None
        m = self._no_fix_marker
        if m is not None and m.time_utc == self._epoch:
            return m
        self.seq += 1
        m = build(GnssFix, t_rx_ns=t_rx_ns, seq=self.seq, time_utc=self._epoch, lat_deg=None,
                  lon_deg=None, alt_m=None, quality=0, satellites=None, hdop=None,
                  age_s=None, speed_mps=None, course_deg=None, heading_deg=None,
                  sigma_lat_m=None, sigma_lon_m=None, sigma_alt_m=None,
                  not_fixed_epochs=self.not_fixed_epochs)
        self._no_fix_marker = m
        return m

    def _new_fix(self, d: Decoded, t_rx_ns: int) -> GnssFix:
        self.seq += 1
        gst = self._gst if self._gst is not None and self._gst.time_utc == d.time_utc else None
        self._pos_from = d.kind
        self._quality_from = "gga" if d.kind == "GGA" else "none" if d.quality is None \
            else "mode"
        # (a VTG joins the epoch it comes in: one from before this epoch is not used)
        return build(
            GnssFix, t_rx_ns=t_rx_ns, seq=self.seq, time_utc=d.time_utc, lat_deg=d.lat_deg,
            lon_deg=d.lon_deg, alt_m=d.alt_m, quality=1 if d.quality is None else d.quality,
            satellites=d.satellites, hdop=d.hdop, age_s=d.age_s,
            speed_mps=d.speed_mps, course_deg=d.course_deg,
            heading_deg=self._heading,
            sigma_lat_m=gst.sigma_lat_m if gst else None,
            sigma_lon_m=gst.sigma_lon_m if gst else None,
            sigma_alt_m=gst.sigma_alt_m if gst else None, talker=d.talker,
            roll_deg=self._roll, not_fixed_epochs=self.not_fixed_epochs,
        )

    def _order(self, d: Decoded) -> str:
        """``same`` (the current epoch), ``new`` or ``stale``: where a time-tagged
        sentence stands against the last epoch that had a fix."""
        assert d.time_utc is not None
        if d.time_utc == self._epoch and (None in (d.date, self._epoch_date)
                                          or d.date == self._epoch_date):
            return "same"
        ref = self._ref_ms
        if ref is None:
            return "new"
        ms = _ms_of_day(d.time_utc)
        if d.date is not None and self._ref_day is not None:
            newer = _day(d.date) * DAY_MS + ms > self._ref_day * DAY_MS + ref
            return "new" if newer else "stale"
        ref_late, new_early = ref >= DAY_MS - ROLLOVER_WINDOW_MS, ms < ROLLOVER_WINDOW_MS
        if ms <= ref:
            return "new" if ref_late and new_early else "stale"
        # later in the day, unless it is yesterday's evening after midnight
        return "stale" if ref < ROLLOVER_WINDOW_MS and ms >= DAY_MS - ROLLOVER_WINDOW_MS \
            else "new"

    def rejects(self, d: Decoded) -> str | None:
        """The reason :meth:`add` would reject ``d`` (pure), None if it takes it."""
        return self._verdict(d)[0]

    def _verdict(self, d: Decoded) -> tuple[str | None, str | None]:
        """:meth:`rejects`, and the sentence's :meth:`_order` when it has one (pure)."""
        if d.kind not in POSITION_KINDS:
            return None, None
        if d.time_utc is None:
            return "no_time" if d.no_fix is None else None, None
        order = self._order(d)
        if order != "stale":
            return None, order
        ms = _ms_of_day(d.time_utc)
        newer = self._stale_ms is None or ms > self._stale_ms
        if newer and self._stale_run + 1 >= RESYNC_EPOCHS:
            return None, order
        return "stale_epoch", order

    def _open_epoch(self, d: Decoded, t_rx_ns: int, order: str
                    ) -> tuple[GnssFix | None, GnssFix | None]:
        self._close_epoch()
        completed = self._fix
        # a heading or roll joins the epoch it came in and the next one (it usually
        # follows the GGA); one the last epoch did not renew is gone
        if self._heading_epoch != self._epoch:
            self._heading = None
        if self._roll_epoch != self._epoch:
            self._roll = None
        self._epoch, self._epoch_date = d.time_utc, d.date
        self._stale_ms, self._stale_run = None, 0
        self._no_fix = d.no_fix
        if d.no_fix is not None:
            self._fix = None
            return None, completed
        if d.time_utc is not None:
            ms = _ms_of_day(d.time_utc)
            if d.date is not None:
                self._ref_day = _day(d.date)
            elif order == "resync":
                self._ref_day = None
            elif self._ref_day is not None and self._ref_ms is not None and ms < self._ref_ms:
                self._ref_day += 1  # across midnight
            self._ref_ms = ms
        self._fix = self._new_fix(d, t_rx_ns)
        return self._fix, completed

    def _refine(self, d: Decoded) -> GnssFix | None:
        """A position sentence of the current epoch."""
        f = self._fix
        if d.date is not None and self._epoch_date is None:
            self._epoch_date = d.date
            if f is not None:
                self._ref_day = _day(d.date)
        if d.no_fix is not None:
            if f is not None:
                self.counters["disagree:fix"] += 1
            self._fix, self._no_fix = None, self._no_fix or d.no_fix
            return None
        if f is None:
            if self._no_fix is not None:  # another sentence of this epoch said no fix
                self.counters["disagree:fix"] += 1
            return None
        q = f.quality
        if d.kind == "GGA":  # GGA's quality is the receiver's grade of the fix
            if self._quality_from == "mode" and d.quality != q:
                self.counters["disagree:quality"] += 1
            q, self._quality_from = d.quality or 0, "gga"
        elif d.quality is not None and self._quality_from != "gga":
            if self._quality_from == "mode" and d.quality != q:  # RMC and GNS differ
                self.counters["disagree:quality"] += 1
                q = min(q, d.quality, key=QUALITY_RANK.__getitem__)
            else:
                q = d.quality
            self._quality_from = "mode"
        tol = (EPOCH_POSITION_TOLERANCE_PRECISE_M if d.kind != "RMC" and self._pos_from != "RMC"
               else EPOCH_POSITION_TOLERANCE_M)
        if _apart_m(f, d) > tol:
            # two positions for one epoch (GP and GN talkers, a spliced sentence): which
            # is right is unknown, so the epoch has none
            self.counters["disagree:position"] += 1
            self._fix, self._no_fix = None, "position_disagrees"
            return None
        if d.kind == "RMC":
            f = self._revise(f, quality=q, speed_mps=d.speed_mps, course_deg=d.course_deg)
        else:  # GGA, GNS: the position, its height and quality, the satellites
            self._pos_from = d.kind
            f = self._revise(f, lat_deg=d.lat_deg, lon_deg=d.lon_deg, alt_m=d.alt_m,
                             quality=q, satellites=d.satellites, hdop=d.hdop, age_s=d.age_s,
                             talker=d.talker)
        self._fix = f
        return f

    def add(self, d: Decoded, t_rx_ns: int) -> tuple[GnssFix | None, GnssFix | None]:
        """Feed one sentence. Returns (updated current fix or None, completed fix or None)."""
        return self._add(d, t_rx_ns, *self._verdict(d))

    def _add(self, d: Decoded, t_rx_ns: int, why: str | None, order: str | None
             ) -> tuple[GnssFix | None, GnssFix | None]:
        """:meth:`add` with ``d``'s :meth:`_verdict` (``why``, ``order``)."""
        if why is not None:
            self.counters[f"rejected:{why}"] += 1
            if why == "stale_epoch" and d.time_utc is not None:
                ms = _ms_of_day(d.time_utc)
                if self._stale_ms is None or ms > self._stale_ms:
                    self._stale_ms, self._stale_run = ms, self._stale_run + 1
            return None, None
        if d.no_fix is not None:
            self.counters[f"nofix:{d.no_fix}"] += 1
        if d.date is not None:
            self.date = d.date
        if d.kind in POSITION_KINDS:
            if d.time_utc is None:  # "no fix", without saying when: no fix from now on
                self._close_epoch()
                completed, self._fix = self._fix, None
                self._no_fix = d.no_fix
                return None, completed
            assert order is not None  # (a position sentence with a time has one)
            if order == "stale":
                self.counters["epoch_resync"] += 1
                order = "resync"
            if order != "same" or (self._fix is None and self._no_fix is None):
                return self._open_epoch(d, t_rx_ns, order)
            return self._refine(d), None
        if d.kind == "GSA":
            if d.no_fix is not None and self._fix is not None:
                self.counters["disagree:fix"] += 1
                self._fix, self._no_fix = None, d.no_fix
            return None, None
        if d.kind == "VTG":
            if not d.valid:
                return None, None
            if self._fix is not None:
                self._fix = self._revise(self._fix, speed_mps=d.speed_mps,
                                         course_deg=d.course_deg)
                return self._fix, None
            return None, None
        if d.kind == "GST":
            self._gst = d
            if self._fix is not None and d.time_utc == self._epoch:
                self._fix = self._revise(self._fix, sigma_lat_m=d.sigma_lat_m,
                                         sigma_lon_m=d.sigma_lon_m, sigma_alt_m=d.sigma_alt_m)
                return self._fix, None
            return None, None
        if d.kind == "AVR":
            self._roll_epoch = self._epoch
            self._roll = d.roll_deg if d.valid else None
            if self._fix is not None:
                self._fix = self._revise(self._fix, roll_deg=self._roll)
                return self._fix, None
            return None, None
        # HDT / THS
        self._heading_epoch = self._epoch
        self._heading = d.heading_deg if d.valid else None
        if self._fix is not None:
            self._fix = self._revise(self._fix, heading_deg=self._heading)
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
    kinds), ``rejected:<reason>``, ``skipped_bytes``, ``fixes`` (epochs with
    a fix), ``nofix:<reason>``, ``disagree:fix``, ``disagree:quality``,
    ``epoch_resync``. Every line the splitter yields is counted exactly once as
    ``sentences``, ``ignored`` or one ``rejected:<reason>``. ``latest`` is the
    newest fix; from the moment the receiver says it has none, a quality-0
    sample without a position (:meth:`FixAssembler.no_fix_report`), never a fix.
    """

    splitter: LineSplitter = field(default_factory=LineSplitter)
    assembler: FixAssembler = field(default_factory=FixAssembler)
    latest: GnssFix | None = None
    accepted: list[bytes] | None = None  # with a list here, every accepted line is kept

    def __post_init__(self) -> None:
        # one set of counters (the driver hands this one object on)
        self.splitter.counters.update(self.assembler.counters)
        self.assembler.counters = self.splitter.counters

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
        c = self.splitter.counters  # (self.counters, without the property's call)
        a = self.assembler
        try:
            d = _decode(*_split(line))
            if d is None:
                c["ignored"] += 1
                return None, None
            why, order = a._verdict(d)
            if why is None:
                c["sentences"] += 1
                if self.accepted is not None:
                    self.accepted.append(line)
            fix, completed = a._add(d, t_rx_ns, why, order)
        except NmeaError as exc:
            c[f"rejected:{exc.reason}"] += 1
            return None, None
        if d.kind in POSITION_KINDS or d.kind == "GSA":
            self.latest = fix if fix is not None else a.fix if a.fix is not None \
                else a.no_fix_report(t_rx_ns)
        elif fix is not None:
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

_HEX2 = tuple(b"%02X" % k for k in range(256))  # a checksum's two hex digits, by value


def format_sentence(body: str) -> str:
    """``$body*HH\\r\\n`` with the checksum (for tests and mocks)."""
    return f"${body}*{checksum(body):02X}\r\n"


def sentence_bytes(body: str) -> bytes:
    """:func:`format_sentence` as ASCII bytes (a simulated receiver's output).

    :raises UnicodeEncodeError: ``body`` is not ASCII.
    """
    raw = body.encode("ascii")
    return b"".join((b"$", raw, b"*", _HEX2[_xor_bytes(raw)], b"\r\n"))
