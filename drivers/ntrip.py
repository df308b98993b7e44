"""RTK corrections over NTRIP: a caster's RTCM3 stream written to the receiver.

Pieces, from the pure to the thin shell:

* :func:`read_password_file`: the password, from a file of mode 0600 or stricter
  owned by this process's user, held in a :class:`Secret` (its ``repr`` and
  ``str`` never show it);
* :class:`Rtcm3Framer` (CRC-24Q, checked against pyrtcm in the tests): only
  whole, CRC-valid RTCM3 frames come out; everything else is dropped and counted;
* :class:`ChunkDecoder` (NTRIP 2's chunked transfer encoding),
  :func:`parse_response` and :func:`classify` (what a caster's answer means:
  a stream, a refusal, or a failure worth a retry), :func:`parse_sourcetable`;
* :class:`NtripMachine`: the connection's state, fed with events and times
  (no I/O, no clock of its own): back-off, stall, refusal, counters, the
  :class:`~drivers.samples.CorrectionStatus`;
* :class:`NtripClient`: the thread (socket, TLS, request, GGA upload) around
  the machine, writing frames through a ``sink`` callable (the serial driver's
  locked port write) and asking ``gga`` for the receiver's latest GGA sentence.

Why not pygnssutils' ``GNSSNTRIPClient`` (1.3.1, read for this module)? Its
retry is ``retryinterval * 2**n`` with no jitter and no upper bound, and it
gives up for good after ``retries`` (5) transient failures, so a tractor out
of mobile coverage for a few minutes would never get corrections again; a
caster that answers a mountpoint request with its source table (the usual
"mountpoint not found") is reported as "Sourcetable retrieved", not as an
error, and the table is handed to the output (the receiver's port); a v1
``ERROR - Bad Password`` line ends in a ``ValueError`` from parsing it as an
HTTP status; one timeout serves as connect and inactivity timeout; it logs the
request headers (the Basic credentials) at debug level and keeps the password
in its public ``settings``; its GGA is rebuilt from the app's coordinates, not
the receiver's own sentence; and its timing reads ``datetime.now()``, so its
state cannot be driven by a test clock. The protocol needs little code on the
standard library, so this client is our own; pyrtcm serves the tests as the
reference for the framing.
"""

from __future__ import annotations

import base64
import collections
import contextlib
import dataclasses
import enum
import errno
import ipaddress
import logging
import math
import os
import random
import re
import select
import socket
import ssl
import stat
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from drivers.clock import Clock
from drivers.samples import CorrectionState, CorrectionStatus
from drivers.settings import NtripSettings, bare_host

log = logging.getLogger("rowpilot.ntrip")

# --------------------------------------------------------------------------- constants

#: bytes_per_s: the RTCM3 forwarded in the last this many 1-s buckets (the current,
#: partial second one of them), divided by as many seconds
RATE_WINDOW_S = 5
STALL_DROP_FACTOR = 2.0  # silent for this many stall_timeout_s: drop and reconnect
TLS_PORTS = frozenset({443})  # tls: auto uses TLS on these caster ports
BODY_PEEK_S = 0.5  # a 200 the header does not explain: wait this long for the body's start
BODY_PEEK_BYTES = 16  # ... or this many bytes of it (the longest table prefix is 14)
MAX_HEADER_BYTES = 16384  # a response header longer than this is not a caster's
MAX_SOURCETABLE_BYTES = 4 << 20  # a national network's table is a few hundred kB
MAX_PASSWORD_FILE_BYTES = 1024
RECV_BYTES = 4096
MAX_CHUNK_BYTES = 64 << 10  # a chunk of a caster's stream is a few frames
#: a chunk-size line: 1-8 hex digits, an optional ``;extension`` (ignored), nothing else
_CHUNK_SIZE = re.compile(rb"([0-9A-Fa-f]{1,8})(?:;[\x20-\x7e\t]*)?")
IO_TICK_S = 0.05  # socket waits are cut into ticks this long, so stop() is prompt
JOIN_TIMEOUT_S = 0.5  # stop() waits this long for the thread at most
TRANSITIONS_KEPT = 64  # the last state changes, for tests and the CLI
USER_AGENT = "NTRIP rowpilot/0.1"
RTCM3_PREAMBLE = 0xD3
RTCM3_MAX_PAYLOAD = 1023
SOURCETABLE_PREFIXES = (b"SOURCETABLE", b"STR;", b"CAS;", b"NET;", b"ENDSOURCETABLE")
#: The RTCM3 messages a receiver computes RTK from: the observations of the
#: reference station(s), legacy GPS (1001-1004) and GLONASS (1009-1012), and the
#: MSM1-7 of GPS, GLONASS, Galileo, SBAS, QZSS, BeiDou and NavIC (1071-1077 ...
#: 1131-1137). Only these make ``age_s`` young: a stream of station positions
#: (1005/1006), antenna (1033), GLONASS biases (1230), text (1029) or ephemerides
#: alone gives no fix, so those are forwarded (the receiver needs them too) but
#: are not "corrections" for the step's freshness.
OBSERVATION_TYPES = frozenset([*range(1001, 1005), *range(1009, 1013),
                               *(base + k for base in range(1071, 1132, 10) for k in range(7))])

# --------------------------------------------------------------------------- the password


class PasswordFileError(ValueError):
    """The password file cannot be used (the message names the file, never its content)."""


class Secret:
    """A password that does not show itself in ``repr``, ``str`` or a traceback's locals."""

    __slots__ = ("_value",)

    def __init__(self, value: str) -> None:
        self._value = value

    def reveal(self) -> str:
        return self._value

    def __repr__(self) -> str:
        return "Secret('***')"

    __str__ = __repr__

    def __reduce__(self) -> tuple[object, ...]:
        raise TypeError("a Secret is not pickled")


_AUTH_HEADER = re.compile(r"(authorization\s*:\s*)[^\r\n]*", re.IGNORECASE)


#: this many frames forwarded and no observation message for NO_OBSERVATIONS_AGE_S:
#: the status says the stream carries nothing RTK is computed from
NO_OBSERVATIONS_AFTER = 10
NO_OBSERVATIONS_AGE_S = 5.0
#: a cut-off tail of a secret's form this long or longer is scrubbed too (a caster's
#: text is cut at a limit, which may fall inside an echoed password)
SCRUB_PARTIAL_MIN_CHARS = 4


def _secret_forms(user: str, pw: str) -> set[str]:
    """Every way the password may come back in a caster's text, after our own
    escaping too: plain, percent-encoded, the base64 of ``user:password`` and of the
    password alone, Python-escaped (``repr``), and with non-ASCII characters as the
    ``?`` that :func:`_printable` makes of them."""
    import urllib.parse

    forms = {pw, urllib.parse.quote(pw), urllib.parse.quote(pw, safe=""),
             urllib.parse.quote_plus(pw),
             base64.b64encode(f"{user}:{pw}".encode()).decode("ascii"),
             base64.b64encode(pw.encode()).decode("ascii")}
    for f in list(forms):
        forms.add(repr(f)[1:-1])  # a backslash doubled, a quote escaped
        esc = f.replace("\\", "\\\\")
        forms.add(esc.replace("'", "\\'"))  # repr of a text holding both quotes
        forms.add(esc.replace('"', '\\"'))
        forms.add(f.encode("unicode_escape").decode("ascii"))
        printable = _ascii(f)
        forms.add(printable)
        forms.add(repr(printable)[1:-1])
        # a UTF-8 password decoded as Latin-1 on the way back, and that made printable
        latin = f.encode("utf-8").decode("latin-1")
        forms.add(latin)
        forms.add(_ascii(latin))
    return {f for f in forms if f}


def scrub(text: str, user: str, secret: Secret | None) -> str:
    """``text`` without the password in any form a caster may echo (see
    :func:`_secret_forms`), whole or cut off (a tail of at least
    SCRUB_PARTIAL_MIN_CHARS characters of a form, where the text or a quoted part
    of it ends), and without any ``Authorization:`` header's value. Every message
    for a log, an exception, the status or the CLI goes through it."""
    text = _AUTH_HEADER.sub(r"\1***", text)
    if secret is None or not secret.reveal():
        return text
    forms = sorted(_secret_forms(user, secret.reveal()), key=len, reverse=True)
    for form in forms:  # any case: %2b is %2B too
        text = re.sub(re.escape(form), "***", text, flags=re.IGNORECASE)
    for form in forms:  # a form cut short, before the end, a quote or a space
        for k in range(len(form) - 1, SCRUB_PARTIAL_MIN_CHARS - 1, -1):
            pat = re.escape(form[:k]) + r"(?=$|['\"\s)\]}>,;])"
            text = re.sub(pat, "***", text, flags=re.IGNORECASE)
    return text


def _systemd_credential(path: Path) -> bool:
    """``path`` is in the service's ``$CREDENTIALS_DIRECTORY`` (``LoadCredential=``):
    systemd makes such a file readable by the service's user alone, but owned by
    root with an ACL (so its mode shows group bits), which the checks would refuse."""
    creds = os.environ.get("CREDENTIALS_DIRECTORY")
    if not creds:
        return False
    try:
        return path.resolve().parent == Path(creds).resolve()
    except OSError:
        return False


def read_password_file(path: Path) -> Secret:
    """The password in ``path``: a regular file of mode 0600 or stricter (no group
    or other bits), owned by this process's user; one line, the trailing newline
    dropped, and a UTF-8 byte order mark at its start. Not a symbolic link (the
    checks would be of the link's target, which may change). A systemd credential
    (a file in ``$CREDENTIALS_DIRECTORY``) is taken as systemd made it.

    :raises PasswordFileError: with the reason and the fix, never the content.
    """
    credential = _systemd_credential(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOFOLLOW", 0)
                     | getattr(os, "O_CLOEXEC", 0))
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise PasswordFileError(f"ntrip password file {path} is a symbolic link: point "
                                    "password_file at the file itself") from None
        raise PasswordFileError(f"ntrip password file {path}: cannot open: "
                                f"{exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise PasswordFileError(f"ntrip password file {path}: not a regular file")
        mode = stat.S_IMODE(st.st_mode)
        if mode & 0o077 and not credential:
            raise PasswordFileError(
                f"ntrip password file {path} has mode {mode:04o}: group and others must "
                f"have no access (0600 or stricter: chmod 600 {path})")
        if st.st_uid != os.geteuid() and not credential:
            raise PasswordFileError(
                f"ntrip password file {path} is owned by uid {st.st_uid}, not by this "
                f"user (uid {os.geteuid()})")
        data = os.read(fd, MAX_PASSWORD_FILE_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_PASSWORD_FILE_BYTES:
        raise PasswordFileError(f"ntrip password file {path}: larger than "
                                f"{MAX_PASSWORD_FILE_BYTES} bytes")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        raise PasswordFileError(f"ntrip password file {path}: not UTF-8 text") from None
    text = text.removeprefix("\ufeff")  # a UTF-8 BOM (an editor's) is not the password's
    text = text.removesuffix("\n").removesuffix("\r")
    if not text:
        raise PasswordFileError(f"ntrip password file {path} is empty")
    if any(ord(c) < 32 or ord(c) == 127 for c in text):
        raise PasswordFileError(f"ntrip password file {path}: the password must be one line "
                                "of printable characters")
    return Secret(text)


# --------------------------------------------------------------------------- RTCM3 framing


def _crc24q_table() -> tuple[int, ...]:
    out = []
    for i in range(256):
        c = i << 16
        for _ in range(8):
            c <<= 1
            if c & 0x1000000:
                c ^= 0x1864CFB
        out.append(c & 0xFFFFFF)
    return tuple(out)


_CRC24Q = _crc24q_table()


def crc24q(data: bytes | bytearray | memoryview) -> int:
    """CRC-24Q (Qualcomm) as RTCM 10403 uses it: polynomial 0x1864CFB, initial 0."""
    c = 0
    for b in data:
        c = ((c << 8) & 0xFFFFFF) ^ _CRC24Q[(c >> 16) ^ b]
    return c


def _shift_tables() -> tuple[tuple[tuple[int, ...], tuple[int, ...], tuple[int, ...]], ...]:
    """``[k]``: the CRC state after ``2**k`` zero bytes, as three byte tables of the
    state's bytes (the CRC is linear: ``crc(A + B) == shift(crc(A), len(B)) ^ crc(B)``)."""
    def one(c: int) -> int:  # one zero byte
        return ((c << 8) & 0xFFFFFF) ^ _CRC24Q[c >> 16]

    level = [tuple(one(b << sh) for b in range(256)) for sh in (16, 8, 0)]
    out = []
    for _ in range(11):  # 2**10 = 1024 bytes; a body is at most 3 + 1023
        hi, mid, lo = level
        out.append((hi, mid, lo))
        level = [tuple(_shift_by(_shift_by(b << sh, hi, mid, lo), hi, mid, lo)
                       for b in range(256)) for sh in (16, 8, 0)]
    return tuple(out)


def _shift_by(c: int, hi: tuple[int, ...], mid: tuple[int, ...], lo: tuple[int, ...]) -> int:
    return hi[c >> 16] ^ mid[(c >> 8) & 0xFF] ^ lo[c & 0xFF]


_SHIFT = _shift_tables()


def crc24q_span(before: int, after: int, n: int) -> int:
    """The CRC-24Q of ``n`` bytes, from the running CRC ``before`` them and ``after``
    them: ``after ^ shift(before, n)``, in at most 11 table steps whatever ``n``."""
    k = 0
    while n:
        if n & 1:
            before = _shift_by(before, *_SHIFT[k])
        n >>= 1
        k += 1
    return after ^ before


def rtcm3_type(frame: bytes) -> int:
    """The message number of a whole frame (the payload's first 12 bits)."""
    return (frame[3] << 4) | (frame[4] >> 4) if len(frame) >= 5 else 0


RTCM3_TYPES = range(1001, 4096)  # a plausible message number (4001-4095: proprietary)


class Rtcm3Framer:
    """Bytes in, whole CRC-valid RTCM3 frames out (header, payload, CRC).

    A byte that cannot start a valid frame is dropped and counted in
    ``dropped_bytes``; the search resumes at the next byte, so a frame right
    after garbage is found. The cheap tests come first: the preamble, the 6
    reserved bits (zero), a payload of 2 bytes at least (an empty frame is
    dropped) and a message number in 1001..4095; only then the CRC.

    The work is linear in the input, whatever it is: a running CRC-24Q is kept
    for every byte held (one table step a byte, once), and the CRC of any
    candidate comes from the running CRCs at its two ends (:func:`crc24q_span`,
    at most 11 table steps), so a stream of false candidates (``D3 03 FF ...``,
    each claiming 1023 bytes) costs a few times a valid stream per byte, not
    the ~340 CRC bytes per byte of checking each candidate in full.

    A candidate that still lacks bytes holds back what follows it: a valid frame
    right after a stray ``D3`` with a plausible length comes out only once that
    candidate is complete (at most 1029 bytes after its start) and failed.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self._crc = [0]  # _crc[k]: the running CRC-24Q before _buf[k] (of some base)
        self.dropped_bytes = 0
        self.frames = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        crc = self._crc
        c = crc[-1]
        table = _CRC24Q
        shifts = _SHIFT
        for b in data:
            c = ((c << 8) & 0xFFFFFF) ^ table[(c >> 16) ^ b]
            crc.append(c)
        buf += data
        out: list[bytes] = []
        i = 0
        n = len(buf)
        while i < n:
            if buf[i] != RTCM3_PREAMBLE:
                j = buf.find(RTCM3_PREAMBLE, i)
                j = n if j < 0 else j
                self.dropped_bytes += j - i
                i = j
                continue
            if n - i < 2:
                break
            if buf[i + 1] & 0xFC:  # 6 reserved bits must be zero
                self.dropped_bytes += 1
                i += 1
                continue
            if n - i < 5:
                break
            length = ((buf[i + 1] & 0x03) << 8) | buf[i + 2]
            kind = (buf[i + 3] << 4) | (buf[i + 4] >> 4)
            if length < 2 or kind not in RTCM3_TYPES:  # no message (an empty one is dropped)
                self.dropped_bytes += 1
                i += 1
                continue
            end = i + 3 + length + 3
            if n < end:
                break
            got = crc[i]  # crc24q_span(crc[i], crc[end - 3], length + 3), inlined
            k = 0
            span = length + 3
            while span:
                if span & 1:
                    hi, mid, lo = shifts[k]
                    got = hi[got >> 16] ^ mid[(got >> 8) & 0xFF] ^ lo[got & 0xFF]
                span >>= 1
                k += 1
            if got ^ crc[end - 3] != (buf[end - 3] << 16) | (buf[end - 2] << 8) | buf[end - 1]:
                self.dropped_bytes += 1
                i += 1
                continue
            out.append(bytes(buf[i:end]))
            i = end
        del buf[:i]
        del crc[:i]
        self.frames += len(out)
        return out

    def reset(self) -> int:
        """Forget a partial frame (a new connection); returns the bytes dropped."""
        n = len(self._buf)
        self.dropped_bytes += n
        self._buf.clear()
        del self._crc[:-1]
        return n

    @property
    def pending(self) -> int:
        """Bytes held while a frame may still complete."""
        return len(self._buf)


# --------------------------------------------------------------------------- HTTP / NTRIP


class ProtocolError(ValueError):
    """A caster's answer that is not NTRIP (a retry may fare better)."""


class ChunkDecoder:
    """HTTP/1.1 chunked transfer encoding (NTRIP 2's data stream), incremental."""

    def __init__(self) -> None:
        self._buf = bytearray()
        self._left = 0  # payload bytes still to come in this chunk
        self._need_crlf = False
        self.done = False

    def feed(self, data: bytes) -> bytes:
        """The payload in ``data`` (and what was held back before).

        :raises ProtocolError: on a malformed chunk size (anything but 1-8 ASCII hex
            digits and an optional ``;extension``; a sign, ``0x``, ``_`` or space is
            malformed), a chunk over ``MAX_CHUNK_BYTES``, or a missing separator.
        """
        self._buf += data
        out = bytearray()
        buf = self._buf
        while buf and not self.done:
            if self._left:
                take = min(self._left, len(buf))
                out += buf[:take]
                del buf[:take]
                self._left -= take
                if not self._left:
                    self._need_crlf = True
                continue
            if self._need_crlf:
                if len(buf) < 2:
                    break
                if buf[:2] != b"\r\n":
                    raise ProtocolError("chunked encoding: no CRLF after a chunk")
                del buf[:2]
                self._need_crlf = False
                continue
            eol = buf.find(b"\r\n")
            if eol < 0:
                if len(buf) > 64:
                    raise ProtocolError("chunked encoding: chunk size line too long")
                break
            m = _CHUNK_SIZE.fullmatch(bytes(buf[:eol]))
            if m is None:
                raise ProtocolError(f"chunked encoding: bad chunk size {bytes(buf[:eol])[:16]!r}")
            size = int(m.group(1), 16)
            if size > MAX_CHUNK_BYTES:
                raise ProtocolError(f"chunked encoding: a chunk of {size} bytes (more than "
                                    f"{MAX_CHUNK_BYTES})")
            del buf[:eol + 2]
            if size == 0:
                self.done = True
                break
            self._left = size
        return bytes(out)


@dataclass(frozen=True)
class Response:
    """A caster's status line and headers (names lower-cased)."""

    protocol: str  # "ICY", "SOURCETABLE", "HTTP/1.1", "ERROR" ...
    code: int  # 0 when the line has none (a v1 "ERROR - Bad Password")
    reason: str
    headers: dict[str, str]

    @property
    def status_line(self) -> str:
        return f"{self.protocol} {self.code or ''} {self.reason}".replace("  ", " ").strip()


def _ascii(text: str) -> str:
    """``text`` with every character but printable ASCII as ``?``."""
    return "".join(c if 32 <= ord(c) < 127 else "?" for c in text)


def _printable(text: str, limit: int = 200) -> str:
    """Printable ASCII, cut at ``limit``: long enough that a password or the Basic
    credentials echoed in a status line are whole, so :func:`scrub` finds them."""
    return _ascii(text)[:limit]


def split_header(data: bytes) -> tuple[bytes, bytes] | None:
    """``(header, rest)`` once the header's end is in ``data``, else None.

    NTRIP 1 casters end the header with an empty line, and some send only
    ``ICY 200 OK\\r\\n`` before the data; a v1 ``ERROR - ...`` may be one line.
    """
    first_end = data.find(b"\r\n")
    if first_end >= 0:  # first: a frame may hold a blank line (\r\n\r\n) of its own
        first = data[:first_end]
        rest = data[first_end + 2:]
        if first.startswith(b"ICY 200") and rest[:1] == b"\xd3":
            return first, rest
        if first.startswith(b"ERROR"):
            return first, rest
    end = data.find(b"\r\n\r\n")  # the first blank line ends the header, the rest is body
    if end >= 0:
        return data[:end], data[end + 4:]
    if len(data) > MAX_HEADER_BYTES:
        raise ProtocolError(f"no end of the response header in {MAX_HEADER_BYTES} bytes")
    return None


def parse_response(header: bytes) -> Response:
    """The status line and headers of a caster's answer.

    :raises ProtocolError: when the first line is not a status line.
    """
    lines = header.decode("latin-1").split("\r\n")
    first = lines[0].strip()
    if first.upper().startswith("ERROR"):
        return Response("ERROR", 0, _printable(first.split("-", 1)[-1].strip()), {})
    parts = first.split(None, 2)
    if len(parts) < 2 or not re.fullmatch(r"[0-9]{3}", parts[1][:3], re.ASCII):
        raise ProtocolError(f"not an NTRIP answer: {_printable(first)!r}")
    headers: dict[str, str] = {}
    for line in lines[1:]:
        name, sep, value = line.partition(":")
        if sep:
            headers[name.strip().lower()] = value.strip()
    # pygnssutils 1.3.1's v2 data answer lacks a CRLF: "HTTP/1.1 200 OKNtrip-Version: ..."
    reason = parts[2] if len(parts) > 2 else ""
    return Response(parts[0].upper(), int(parts[1][:3]), _printable(reason), headers)


class Verdict(enum.Enum):
    STREAM = "stream"  # the mountpoint's data follows
    SOURCETABLE = "sourcetable"  # the caster's table follows
    REFUSED = "refused"  # login refused: do not retry
    NO_MOUNTPOINT = "no_mountpoint"  # the caster has no such stream: do not retry
    FAILED = "failed"  # something a retry may fix (busy, server error)


def classify(resp: Response, body_start: bytes, mountpoint: str) -> tuple[Verdict, str]:
    """What the answer to a request for ``mountpoint`` ("" for the table) means,
    with a message for the operator; ``body_start`` is the body's first line at
    least (:func:`read_body_start`). A redirect or a web page is REFUSED (a retry
    would get the same), naming what to change."""
    where = f"mountpoint {mountpoint!r}" if mountpoint else "the source table"
    if resp.protocol == "ERROR":
        return Verdict.REFUSED, f"caster refused {where}: {resp.reason or 'ERROR'}"
    if resp.code in (401, 403):
        return Verdict.REFUSED, (f"caster refused the login for {where} "
                                 f"(HTTP {resp.code} {resp.reason.split('Ntrip')[0].strip()}): "
                                 "check ntrip.user and the password file")
    if resp.code == 404:
        return Verdict.NO_MOUNTPOINT, f"caster has no {where} (HTTP 404)"
    if resp.code in (301, 302, 303, 307, 308):
        location = _printable(resp.headers.get("location", "")) or "elsewhere"
        return Verdict.REFUSED, (f"the caster redirects {where} to {location} "
                                 f"(HTTP {resp.code}): set host/port to it")
    ctype = resp.headers.get("content-type", "").lower()
    if resp.code == 200 and (ctype.startswith("text/html") or body_start.lstrip()[:14].lower()
                             .startswith((b"<!doctype html", b"<html"))):
        return Verdict.REFUSED, (f"the caster answered {where} with a web page (HTTP 200, "
                                 "text/html), not NTRIP: check host, port and tls")
    is_table = (resp.protocol == "SOURCETABLE"
                or ctype.startswith("gnss/sourcetable")
                or body_start.lstrip().startswith(SOURCETABLE_PREFIXES))
    if resp.code == 200 and is_table:
        if mountpoint:
            return Verdict.NO_MOUNTPOINT, (f"caster has no mountpoint {mountpoint!r} (it sent its "
                                     "source table instead; rowpilot gnss --ntrip "
                                     "--sourcetable lists them)")
        return Verdict.SOURCETABLE, "source table"
    if resp.code == 200:
        if not mountpoint:
            return Verdict.FAILED, "caster sent a stream where its source table was asked"
        return Verdict.STREAM, f"streaming {mountpoint}"
    return Verdict.FAILED, f"caster answered {resp.status_line!r} for {where}"


def build_request(host: str, port: int, version: int, mountpoint: str, user: str,
                  secret: Secret | None, gga: bytes | None) -> bytes:
    """The GET for ``mountpoint`` ("" for the source table), with Basic auth and,
    when given, the GGA (v2: the ``Ntrip-GGA`` header; v1: the line after the
    request, as BKG's ntripclient sends it)."""
    name = f"[{bare_host(host)}]" if ":" in host else host  # an IPv6 literal in brackets
    lines = [f"GET /{mountpoint} HTTP/1.{1 if version == 2 else 0}",
             f"Host: {name}:{port}" if version == 2 else f"Host: {name}",
             f"User-Agent: {USER_AGENT}"]
    if version == 2:
        lines.append("Ntrip-Version: Ntrip/2.0")
    if secret is not None:
        token = base64.b64encode(f"{user}:{secret.reveal()}".encode()).decode("ascii")
        lines.append(f"Authorization: Basic {token}")
    gga_line = gga.strip() if gga else b""
    if version == 2 and gga_line:
        lines.append(f"Ntrip-GGA: {gga_line.decode('ascii')}")
    lines.append("Connection: close")
    req = ("\r\n".join(lines) + "\r\n\r\n").encode("ascii")
    if version == 1 and gga_line:
        req += gga_line + b"\r\n"
    return req


@dataclass(frozen=True)
class SourceEntry:
    """One ``STR`` line of a source table."""

    mountpoint: str
    identifier: str
    format: str
    format_details: str
    nav_system: str
    network: str
    country: str
    lat_deg: float | None
    lon_deg: float | None
    nmea: bool  # the stream wants the client's GGA (VRS, nearest base)
    network_solution: bool
    authentication: str  # N none, B Basic, D Digest
    fee: bool
    bitrate: int | None

    def record(self) -> dict[str, object]:
        return dataclasses.asdict(self)


def _opt_float(s: str) -> float | None:
    try:
        return float(s)
    except ValueError:
        return None


def parse_sourcetable(text: str) -> list[SourceEntry]:
    """The ``STR`` entries of a source table (other lines skipped; short lines padded)."""
    out: list[SourceEntry] = []
    for line in text.splitlines():
        if not line.startswith("STR;"):
            continue
        f = line.split(";")
        f += [""] * (19 - len(f))
        out.append(SourceEntry(
            mountpoint=f[1], identifier=f[2], format=f[3], format_details=f[4],
            nav_system=f[6], network=f[7], country=f[8],
            lat_deg=_opt_float(f[9]), lon_deg=_opt_float(f[10]), nmea=f[11].strip() == "1",
            network_solution=f[12].strip() == "1", authentication=f[15].strip() or "?",
            fee=f[16].strip() == "Y",
            bitrate=int(f[17]) if f[17].strip().isdigit() else None))
    return out


# --------------------------------------------------------------------------- the state


class Action(enum.Enum):
    CONNECT = "connect"  # open a connection now
    WAIT = "wait"  # nothing to do yet
    DROP = "drop"  # close the connection (stalled or too slow to answer); then lost()
    IDLE = "idle"  # refused: nothing more until the configuration changes


@dataclass(frozen=True)
class Timing:
    """The machine's times, s (an :class:`NtripSettings` has them all)."""

    connect_timeout_s: float
    stall_timeout_s: float
    backoff_min_s: float
    backoff_max_s: float

    @classmethod
    def of(cls, s: NtripSettings) -> Timing:
        return cls(s.connect_timeout_s, s.stall_timeout_s, s.backoff_min_s, s.backoff_max_s)


def backoff_delay_s(failures: int, t: Timing, rng: random.Random) -> float:
    """The wait after the ``failures``-th failed or lost connection in a row (>= 1).

    Exponential and jittered: uniform in ``[hi/2, hi]`` with
    ``hi = backoff_min_s * 2**failures`` capped at ``backoff_max_s``, and never
    below ``backoff_min_s``; so the first wait is 1-2 x the minimum, each next
    one about doubles, and at the cap tractors that lost the same caster spread
    over half the maximum instead of reconnecting together.
    """
    hi = min(t.backoff_max_s, t.backoff_min_s * 2.0 ** min(max(failures, 1), 60))
    lo = max(t.backoff_min_s, hi / 2)
    return rng.uniform(lo, max(lo, hi))


class NtripMachine:
    """The client's state, fed with events at times in ns; no I/O, no clock.

    The shell asks :meth:`tick` what to do, and reports what happened with
    :meth:`connecting`, :meth:`accepted`, :meth:`frame`, :meth:`refused` and
    :meth:`lost`. Two things are told apart: frames *received* from the caster
    (:meth:`received`: the caster is alive) and frames *written* to the receiver
    (:meth:`frame`: the port is alive). A connection that received no complete
    frame for ``stall_timeout_s`` is STALLED; for ``STALL_DROP_FACTOR`` times
    that, :meth:`tick` says DROP; a receiver that takes no writes (unplugged)
    never drops a healthy caster. ``age_s`` is since the last observation frame
    written. The back-off exponent resets only after a connection that received
    frames for at least ``backoff_max_s``, so a caster that accepts and drops at
    once still sees growing waits.
    """

    def __init__(self, timing: Timing, now_ns: int, rng: random.Random | None = None) -> None:
        self.t = timing
        self.rng = rng if rng is not None else random.Random()
        self.state = CorrectionState.CONNECTING
        self.message = "starting"
        self._connect_due = True  # at the start, and while held back for a GGA
        self.next_connect_ns = now_ns
        self.failures = 0  # failed or lost connections in a row (the back-off exponent)
        self.attempts = 0  # connections tried
        self.accepted_count = 0  # connections the caster accepted
        self.frames = 0
        self.rtcm_bytes = 0
        self.dropped_bytes = 0
        self.write_errors = 0
        self.protocol_errors = 0  # connections dropped for an answer that is not NTRIP
        self.frame_types: collections.Counter[int] = collections.Counter()
        self.last_frame_ns: int | None = None  # the last observation frame written
        self.delays_s: collections.deque[float] = collections.deque(maxlen=TRANSITIONS_KEPT)
        self._accepted_ns = now_ns
        self._conn_frames = 0  # frames received on this connection
        self._last_rx_ns = now_ns  # the last frame received from the caster
        # bytes forwarded per second, a ring of RATE_WINDOW_S buckets: O(1) a frame,
        # O(RATE_WINDOW_S) a status, however many frames a caster sends
        self._window = [0] * RATE_WINDOW_S
        self._window_s = [-1] * RATE_WINDOW_S  # the second (now_ns // 1e9) of each bucket
        self.transitions: collections.deque[tuple[int, CorrectionState, str]] = (
            collections.deque(maxlen=TRANSITIONS_KEPT))
        self._set(now_ns, CorrectionState.CONNECTING, "starting")

    def _set(self, now_ns: int, state: CorrectionState, message: str) -> None:
        if state is not self.state or message != self.message or not self.transitions:
            self.transitions.append((now_ns, state, message))
        self.state = state
        self.message = message

    # events -----------------------------------------------------------------

    def connecting(self, now_ns: int, message: str = "") -> None:
        self.attempts += 1
        self._connect_due = False
        self._set(now_ns, CorrectionState.CONNECTING, message or "connecting")

    def waiting(self, now_ns: int, message: str) -> None:
        """Due to connect but held back (no GGA yet): the next tick says CONNECT."""
        self._connect_due = True
        self._set(now_ns, CorrectionState.CONNECTING, message)

    def accepted(self, now_ns: int, message: str) -> None:
        self.accepted_count += 1
        self._accepted_ns = now_ns
        self._conn_frames = 0
        self._set(now_ns, CorrectionState.STREAMING, message)

    def received(self, now_ns: int) -> None:
        """A whole CRC-valid frame came from the caster (the caster is alive, whether
        or not the receiver's port takes it): what the stall logic and the back-off
        reset count."""
        self._conn_frames += 1
        self._last_rx_ns = now_ns
        if self.state is CorrectionState.STALLED:
            self._set(now_ns, CorrectionState.STREAMING, "streaming again")

    def frame(self, now_ns: int, frame: bytes) -> None:
        """A whole frame was written to the receiver; only an observation frame
        (:data:`OBSERVATION_TYPES`) makes ``age_s`` young."""
        self.frames += 1
        self.rtcm_bytes += len(frame)
        kind = rtcm3_type(frame)
        self.frame_types[kind] += 1
        if kind in OBSERVATION_TYPES:
            self.last_frame_ns = now_ns
        sec = now_ns // 1_000_000_000
        k = sec % RATE_WINDOW_S
        if self._window_s[k] != sec:
            self._window_s[k] = sec
            self._window[k] = 0
        self._window[k] += len(frame)

    def write_failed(self, now_ns: int) -> None:
        self.write_errors += 1

    def dropped_at(self, now_ns: int, n_bytes: int) -> None:
        self.dropped_bytes += n_bytes

    def stopped(self, now_ns: int) -> None:
        """The client was stopped: OFF until :meth:`restart`."""
        self._set(now_ns, CorrectionState.OFF, "stopped")

    def restart(self, now_ns: int) -> None:
        """A clean start (the client started again): connect now, no back-off, no
        refusal; the counters and the last frame's time (``age_s``) are kept."""
        self.failures = 0
        self._connect_due = True
        self.next_connect_ns = now_ns
        self._conn_frames = 0
        self._set(now_ns, CorrectionState.CONNECTING, "starting")

    def refused(self, now_ns: int, message: str) -> None:
        self._set(now_ns, CorrectionState.REFUSED, message)

    def lost(self, now_ns: int, message: str) -> float:
        """The connection failed or ended; returns the back-off wait, s."""
        if self.state is CorrectionState.REFUSED:
            return 0.0
        was_up = self.state in (CorrectionState.STREAMING, CorrectionState.STALLED)
        if (was_up and self._conn_frames
                and now_ns - self._accepted_ns >= self.t.backoff_max_s * 1e9):
            self.failures = 0
        self.failures += 1
        delay = backoff_delay_s(self.failures, self.t, self.rng)
        self.delays_s.append(delay)
        self.next_connect_ns = now_ns + int(delay * 1e9)
        self._set(now_ns, CorrectionState.BACKOFF, f"{message}; reconnecting in {delay:.1f} s")
        return delay

    # the clock --------------------------------------------------------------

    def tick(self, now_ns: int) -> Action:
        st = self.state
        if st in (CorrectionState.REFUSED, CorrectionState.OFF):
            return Action.IDLE
        if st is CorrectionState.BACKOFF:
            return Action.CONNECT if now_ns >= self.next_connect_ns else Action.WAIT
        if st is CorrectionState.CONNECTING:  # the shell times its own connect out
            return Action.CONNECT if self._connect_due else Action.WAIT
        if self._silent_s(now_ns) > STALL_DROP_FACTOR * self.t.stall_timeout_s:
            return Action.DROP
        return Action.WAIT

    def _silent_s(self, now_ns: int) -> float:
        """Connected: since the connection's last frame (or its start); marks a stall."""
        if self.state not in (CorrectionState.STREAMING, CorrectionState.STALLED):
            return 0.0
        since = self._accepted_ns
        if self._conn_frames:
            since = max(since, self._last_rx_ns)
        silent_s = (now_ns - since) / 1e9
        if silent_s > self.t.stall_timeout_s and self.state is CorrectionState.STREAMING:
            self._set(now_ns, CorrectionState.STALLED,
                      f"no RTCM3 frame for {self.t.stall_timeout_s:g} s")
        return silent_s

    def wait_s(self, now_ns: int) -> float:
        """How long the shell may sleep before the next :meth:`tick` matters."""
        if self.state is CorrectionState.BACKOFF:
            return max(0.0, (self.next_connect_ns - now_ns) / 1e9)
        return IO_TICK_S

    def status(self, now_ns: int) -> CorrectionStatus:
        self._silent_s(now_ns)
        age = (math.inf if self.last_frame_ns is None
               else max(0.0, (now_ns - self.last_frame_ns) / 1e9))
        sec = now_ns // 1_000_000_000
        rate = sum(n for n, at in zip(self._window, self._window_s, strict=True)
                   if sec - RATE_WINDOW_S < at <= sec) / RATE_WINDOW_S
        message = self.message
        if (self.state is CorrectionState.STREAMING and self.frames >= NO_OBSERVATIONS_AFTER
                and not age <= NO_OBSERVATIONS_AGE_S):
            # frames arrive but none a receiver computes RTK from (SSR, ephemerides,
            # station data only): say why RTK will not be used
            message = (f"{self.frames} frames but no observation message (RTCM 1001-1004, "
                       "1009-1012, MSM 1071-1137) for "
                       + ("ever" if not math.isfinite(age) else f"{age:.0f} s")
                       + ": is this an RTK mountpoint?")
        return CorrectionStatus(t_ns=now_ns, state=self.state, age_s=age, bytes_per_s=rate,
                                frames=self.frames,
                                reconnects=max(0, self.accepted_count - 1),
                                message=message)

    def counters(self) -> dict[str, int]:
        return {"attempts": self.attempts, "accepted": self.accepted_count,
                "frames": self.frames, "rtcm_bytes": self.rtcm_bytes,
                "dropped_bytes": self.dropped_bytes, "write_errors": self.write_errors,
                "protocol_errors": self.protocol_errors}


# --------------------------------------------------------------------------- sockets


class Unreachable(OSError):
    """The caster cannot be reached (DNS, TCP, TLS, or no answer in time)."""


class Refused(Exception):
    """The caster refused the login or the mountpoint (see :func:`classify`)."""

    def __init__(self, message: str, verdict: Verdict = Verdict.REFUSED) -> None:
        super().__init__(message)
        self.verdict = verdict


def use_tls(s: NtripSettings) -> bool:
    return s.tls == "on" or (s.tls == "auto" and s.port in TLS_PORTS)


def _wait_io(sock: socket.socket, write: bool, deadline: float, stop: threading.Event,
             clock: Callable[[], float]) -> None:
    while True:
        if stop.is_set():
            raise Unreachable("stopped")
        left = deadline - clock()
        if left <= 0:
            raise Unreachable("timed out")
        r, w, _ = select.select([] if write else [sock], [sock] if write else [], [],
                                min(left, IO_TICK_S))
        if r or w:
            return


def resolve(host: str, port: int, deadline: float, stop: threading.Event
            ) -> list[tuple[int, int, int, str, tuple[object, ...]]]:
    """``getaddrinfo`` for a TCP connection, given up when ``stop`` is set or at
    ``deadline``: a name is resolved on a short-lived daemon thread of its own (the
    C resolver cannot be interrupted; a dead DNS server blocks it for ~10 s), which
    is abandoned then and ends when the resolver gives up. An address is not looked up.

    :raises Unreachable: naming the host, port and the reason.
    """
    where = f"{host}:{port}"
    try:
        ipaddress.ip_address(host)
        numeric = True
    except ValueError:
        numeric = False
    box: dict[str, object] = {}
    done = threading.Event()

    def lookup() -> None:
        try:
            box["infos"] = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        except OSError as exc:
            box["error"] = exc
        except Exception as exc:  # a bad name (UnicodeError ...) as well
            box["error"] = OSError(str(exc))
        done.set()

    if numeric:
        lookup()
    else:
        threading.Thread(target=lookup, name="ntrip-resolve", daemon=True).start()
    while not done.wait(IO_TICK_S):
        if stop.is_set():
            raise Unreachable(f"caster {where}: stopped while resolving")
        if time.monotonic() > deadline:
            raise Unreachable(f"caster {where}: cannot resolve: no answer in time")
    err = box.get("error")
    if isinstance(err, OSError):
        raise Unreachable(f"caster {where}: cannot resolve: {err.strerror or err}")
    return box["infos"]  # type: ignore[return-value]


def open_socket(host: str, port: int, tls: bool, timeout_s: float,
                stop: threading.Event | None = None,
                ssl_context: ssl.SSLContext | None = None) -> socket.socket:
    """A connected socket (TLS-wrapped and verified when ``tls``), within ``timeout_s``,
    given up at once when ``stop`` is set. Never falls back from TLS to plain.

    :raises Unreachable: naming the host, port and the reason.
    """
    stop = stop or threading.Event()
    deadline = time.monotonic() + timeout_s
    where = f"{host}:{port}"
    infos = resolve(host, port, deadline, stop)
    last: str = "no address"
    for family, kind, proto, _name, addr in infos:
        sock = socket.socket(family, kind, proto)
        try:
            sock.setblocking(False)
            err = sock.connect_ex(addr)
            if err not in (0, errno.EINPROGRESS, errno.EWOULDBLOCK):
                raise OSError(err, os.strerror(err))
            _wait_io(sock, True, deadline, stop, time.monotonic)
            err = sock.getsockopt(socket.SOL_SOCKET, socket.SO_ERROR)
            if err:
                raise OSError(err, os.strerror(err))
            if tls:
                ctx = ssl_context or ssl.create_default_context()
                ssock = ctx.wrap_socket(sock, server_hostname=host,
                                        do_handshake_on_connect=False)
                sock = ssock
                while True:
                    try:
                        ssock.do_handshake()
                        break
                    except ssl.SSLWantReadError:
                        _wait_io(ssock, False, deadline, stop, time.monotonic)
                    except ssl.SSLWantWriteError:
                        _wait_io(ssock, True, deadline, stop, time.monotonic)
            sock.settimeout(IO_TICK_S)
            return sock
        except ssl.SSLError as exc:
            sock.close()
            raise Unreachable(f"caster {where}: TLS failed: {exc.reason or exc} "
                              "(no plain fallback with TLS on)") from None
        except Unreachable as exc:
            sock.close()
            last = str(exc)
            if stop.is_set():
                raise Unreachable(f"caster {where}: stopped") from None
        except OSError as exc:
            sock.close()
            last = exc.strerror or str(exc)
    raise Unreachable(f"caster {where}: {last}")


def read_response(sock: socket.socket, deadline: float, stop: threading.Event,
                  clock: Callable[[], float]) -> tuple[Response, bytes]:
    """The response header and the bytes after it.

    :raises Unreachable: no complete header before ``deadline`` or the connection closed.
    :raises ProtocolError: not an NTRIP answer.
    """
    data = b""
    while True:
        got = split_header(data)
        if got is not None:
            return parse_response(got[0]), got[1]
        if stop.is_set():
            raise Unreachable("stopped")
        if clock() > deadline:
            raise Unreachable("no answer from the caster in time")
        try:
            chunk = sock.recv(RECV_BYTES)
        except (TimeoutError, ssl.SSLWantReadError):
            continue
        if not chunk:
            if data.strip():
                got = split_header(data + b"\r\n\r\n")
                if got is not None:
                    return parse_response(got[0]), got[1]
            raise Unreachable("the caster closed the connection without an answer")
        data += chunk


def _classifiable(resp: Response, body: bytes) -> bool:
    """Enough of the body is here for :func:`classify`: a 200 that its header does
    not explain needs the body's first line (a source table or a web page after
    ``ICY 200 OK``?), its first 16 bytes, or an RTCM3 preamble."""
    ctype = resp.headers.get("content-type", "").lower()
    if (resp.code != 200 or resp.protocol in ("SOURCETABLE", "ERROR")
            or ctype.startswith(("gnss/sourcetable", "text/html"))):
        return True
    b = body.lstrip()
    return b[:1] == b"\xd3" or len(b) >= BODY_PEEK_BYTES or b"\n" in b


def read_body_start(sock: socket.socket, resp: Response, body: bytes,
                    decode: Callable[[bytes], bytes], deadline: float,
                    stop: threading.Event) -> bytes:
    """``body`` (decoded), with more read until :func:`_classifiable`, for at most
    ``BODY_PEEK_S`` (or ``deadline``): the verdict must not depend on how TCP cut the
    answer. A stream that says nothing yet is taken as a stream (the stall logic
    watches it)."""
    end = min(deadline, time.monotonic() + BODY_PEEK_S)
    while not _classifiable(resp, body) and time.monotonic() < end and not stop.is_set():
        try:
            chunk = sock.recv(RECV_BYTES)
        except (TimeoutError, ssl.SSLWantReadError):
            continue
        if not chunk:
            break
        body += decode(chunk)
    return body


def _body_reader(resp: Response) -> Callable[[bytes], bytes]:
    if "chunked" in resp.headers.get("transfer-encoding", "").lower():
        return ChunkDecoder().feed
    return lambda b: b


def _read_answer(sock: socket.socket, mountpoint: str, expected: Verdict, deadline: float,
                 stop: threading.Event) -> tuple[Callable[[bytes], bytes], bytes, str]:
    """The answer to the request for ``mountpoint`` just sent: the body's decoder, its
    start (decoded) and :func:`classify`'s message, when the verdict is ``expected``.

    :raises Refused: the login or the mountpoint was refused.
    :raises ProtocolError: any other verdict.
    """
    resp, rest = read_response(sock, deadline, stop, time.monotonic)
    decode = _body_reader(resp)
    body_start = read_body_start(sock, resp, decode(rest), decode, deadline, stop)
    verdict, message = classify(resp, body_start, mountpoint)
    if verdict in (Verdict.REFUSED, Verdict.NO_MOUNTPOINT):
        raise Refused(message, verdict)
    if verdict is not expected:
        raise ProtocolError(message)
    return decode, body_start, message


def fetch_sourcetable(s: NtripSettings, secret: Secret | None,
                      stop: threading.Event | None = None) -> list[SourceEntry]:
    """The caster's source table (GET /).

    :raises Unreachable: the caster cannot be reached or did not answer.
    :raises Refused: the login was refused.
    :raises ProtocolError: the answer was not a source table.
    """
    stop = stop or threading.Event()
    sock = open_socket(bare_host(s.host), s.port, use_tls(s), s.connect_timeout_s, stop)
    deadline = time.monotonic() + s.connect_timeout_s
    try:
        sock.sendall(build_request(s.host, s.port, s.version, "", s.user, secret, None))
        decode, body_start, _ = _read_answer(sock, "", Verdict.SOURCETABLE, deadline, stop)
        body = bytearray(body_start)
        while b"ENDSOURCETABLE" not in body and len(body) < MAX_SOURCETABLE_BYTES:
            if time.monotonic() > deadline + s.stall_timeout_s:
                raise Unreachable(f"caster {s.host}:{s.port}: the source table did not end")
            try:
                chunk = sock.recv(RECV_BYTES)
            except TimeoutError:
                continue
            if not chunk:
                break
            body += decode(chunk)
    finally:
        with contextlib.suppress(OSError):
            sock.close()
    return parse_sourcetable(body.decode("latin-1"))


# --------------------------------------------------------------------------- the client

#: writes one whole frame to the receiver; raises OSError (or a subclass) on failure
Sink = Callable[[bytes], None]
#: the receiver's latest GGA sentence (raw, checksummed), or None before one
GgaSource = Callable[[], bytes | None]


class NtripClient:
    """The NTRIP connection on its own thread, around an :class:`NtripMachine`.

    :param sink: writes a whole RTCM3 frame to the receiver (called on the
        client's thread; an ``OSError`` is counted in ``write_errors``).
    :param gga: the receiver's latest GGA sentence; with ``gga_interval_s > 0``
        the client connects only once there is one (a VRS caster needs the
        position to start) and uploads the latest every ``gga_interval_s``.
    :param password: the password, for callers that read the file themselves
        (the CLI); by default it is read from ``settings.password_file`` at
        :meth:`start`, and a bad file is REFUSED with the reason.
    """

    def __init__(self, settings: NtripSettings, clock: Clock, sink: Sink,
                 gga: GgaSource | None = None, *, password: Secret | None = None,
                 rng: random.Random | None = None,
                 ssl_context: ssl.SSLContext | None = None) -> None:
        self.settings = settings
        self.clock = clock
        self._sink = sink
        self._gga = gga or (lambda: None)
        self._secret = password
        self._ssl_context = ssl_context
        self._lock = threading.Lock()
        self.machine = NtripMachine(Timing.of(settings), clock.monotonic_ns(), rng)
        self.framer = Rtcm3Framer()
        self.gga_sent = 0
        self.refusal: Verdict | None = None  # why the caster refused, once it did
        self._stop = threading.Event()  # the running thread's (each start has its own)
        self._thread: threading.Thread | None = None
        self._gen = 0  # bumped by start() and stop(): an older thread's events are ignored
        self.stale_threads = 0  # starts that found the last thread still alive

    def __repr__(self) -> str:
        s = self.settings
        return (f"NtripClient({s.host}:{s.port}/{s.mountpoint}, user={s.user!r}, "
                f"state={self.machine.state.value})")

    def _now(self) -> int:
        return self.clock.monotonic_ns()

    def _scrub(self, text: str) -> str:
        """Never a password in a message, even one a caster echoed (:func:`scrub`)."""
        return scrub(text, self.settings.user, self._secret)

    # the loop's side ----------------------------------------------------------

    def status(self, now_ns: int | None = None) -> CorrectionStatus:
        with self._lock:
            return self.machine.status(self._now() if now_ns is None else now_ns)

    def counters(self) -> dict[str, int]:
        with self._lock:
            c = self.machine.counters()
        c["gga_sent"] = self.gga_sent
        return c

    def frame_types(self) -> dict[int, int]:
        with self._lock:
            return dict(self.machine.frame_types)

    def transitions(self) -> list[tuple[int, CorrectionState, str]]:
        with self._lock:
            return list(self.machine.transitions)

    def start(self) -> None:
        """Start the thread, from a clean state (after :meth:`stop` too: a new
        connection, the back-off and a refusal forgotten). A thread of an earlier
        start that has not ended yet (it did not stop in time) is left to end on its
        own: its events are of an old generation and ignored, and it is logged and
        counted (``stale_threads``)."""
        old = self._thread
        if old is not None and old.is_alive():
            if not self._stop.is_set():
                return  # running
            self.stale_threads += 1
            log.warning("ntrip: the client thread of the last start has not ended yet; "
                        "starting a new one (the old one's events are ignored)")
        with self._lock:
            self._gen += 1
            gen = self._gen
            self.refusal = None
            self.machine.restart(self._now())
        if self._secret is None:
            try:
                self._secret = read_password_file(self.settings.password_file)
            except PasswordFileError as exc:
                log.error("%s", exc)
                with self._lock:
                    self.machine.refused(self._now(), str(exc))
                return
        self._stop = stop = threading.Event()
        self._thread = threading.Thread(target=self._run, args=(stop, gen),
                                        name="ntrip-client", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = JOIN_TIMEOUT_S) -> bool:
        """Stop the thread; True when it ended within ``timeout_s``. The state is
        OFF ("stopped") at once, whether or not the thread has ended: what it does
        from now on is ignored."""
        self._stop.set()
        with self._lock:
            self._gen += 1
            self.machine.stopped(self._now())
        t = self._thread
        if t is None:
            return True
        t.join(timeout=timeout_s)
        return not t.is_alive()

    # the thread ---------------------------------------------------------------

    def _event(self, gen: int, fn: Callable[..., object], *args: object) -> None:
        """``fn(now, *args)`` on the machine, unless ``gen`` is an old thread's."""
        with self._lock:
            if gen == self._gen:
                fn(self._now(), *args)

    def _run(self, stop: threading.Event, gen: int) -> None:
        s = self.settings
        while not stop.is_set():
            with self._lock:
                if gen != self._gen:
                    return
                now = self._now()
                action = self.machine.tick(now)
                wait = self.machine.wait_s(now)
            if action is Action.IDLE:
                return
            if action is Action.WAIT:
                stop.wait(min(max(wait, 0.001), IO_TICK_S * 4))
                continue
            if action is Action.DROP:  # no connection is open here: count it as lost
                self._event(gen, self.machine.lost, "connection dropped")
                continue
            gga = self._gga() if s.gga_interval_s > 0 else None  # 0: never uploaded
            if s.gga_interval_s > 0 and gga is None:
                self._event(gen, self.machine.waiting, "waiting for the receiver's first GGA "
                            "(gga_interval_s > 0: the caster needs the position)")
                stop.wait(IO_TICK_S)
                continue
            if stop.is_set():  # stopped while the GGA source was asked
                break
            self._event(gen, self.machine.connecting, f"connecting to {s.host}:{s.port}")
            try:
                self._session(gga, stop, gen)
            except Refused as exc:
                msg = self._scrub(str(exc))
                log.error("ntrip: %s", msg)
                with self._lock:
                    if gen == self._gen:
                        self.refusal = exc.verdict
                        self.machine.refused(self._now(), msg)
                return
            except Exception as exc:  # OSError, ProtocolError, or a bug: nothing a
                # caster sends may end the corrections for good
                if stop.is_set():
                    break
                msg = self._scrub(str(exc) or type(exc).__name__)
                if not isinstance(exc, (OSError, ValueError)):
                    msg = f"{type(exc).__name__}: {msg}"
                    log.error("ntrip: unexpected %s", msg)
                with self._lock:
                    if gen != self._gen:
                        return
                    if not isinstance(exc, OSError):
                        self.machine.protocol_errors += 1
                    delay = self.machine.lost(self._now(), msg)
                log.warning("ntrip: %s; reconnecting in %.1f s", msg, delay)

    def _session(self, gga: bytes | None, stop: threading.Event, gen: int) -> None:
        s = self.settings
        sock = open_socket(bare_host(s.host), s.port, use_tls(s), s.connect_timeout_s, stop,
                           self._ssl_context)
        try:
            deadline = time.monotonic() + s.connect_timeout_s
            sock.sendall(build_request(s.host, s.port, s.version, s.mountpoint, s.user,
                                       self._secret, gga))
            last_gga_sent = gga
            if gga is not None:
                self.gga_sent += 1
            gga_at = time.monotonic()
            decode, body_start, message = _read_answer(sock, s.mountpoint, Verdict.STREAM,
                                                       deadline, stop)
            partial = self.framer.reset()  # the last connection's unfinished frame
            self._event(gen, self.machine.dropped_at, partial)
            message = self._scrub(message)
            self._event(gen, self.machine.accepted, f"{message} from {s.host}:{s.port}")
            log.info("ntrip: %s from %s:%d", message, s.host, s.port)
            self._forward(body_start, gen)
            while not stop.is_set():
                with self._lock:
                    if gen != self._gen:
                        return
                    action = self.machine.tick(self._now())
                if action is Action.DROP:
                    raise OSError(f"no RTCM3 frame for {STALL_DROP_FACTOR * s.stall_timeout_s:g}"
                                  " s: dropping the connection")
                if s.gga_interval_s > 0:
                    latest = self._gga()
                    due = time.monotonic() - gga_at >= s.gga_interval_s
                    if latest is not None and (due or last_gga_sent is None):
                        sock.sendall(latest.strip() + b"\r\n")
                        self.gga_sent += 1
                        last_gga_sent = latest
                        gga_at = time.monotonic()
                try:
                    chunk = sock.recv(RECV_BYTES)
                except (TimeoutError, ssl.SSLWantReadError):
                    continue
                if not chunk:
                    raise OSError("the caster closed the connection")
                self._forward(decode(chunk), gen)
        finally:
            with contextlib.suppress(OSError):
                sock.close()

    def _forward(self, data: bytes, gen: int) -> None:
        if not data or gen != self._gen:
            return
        before = self.framer.dropped_bytes
        frames = self.framer.feed(data)
        dropped = self.framer.dropped_bytes - before
        if dropped:
            self._event(gen, self.machine.dropped_at, dropped)
        for f in frames:
            self._event(gen, self.machine.received)
            try:
                self._sink(f)
            except OSError as exc:
                self._event(gen, self.machine.write_failed)
                log.debug("ntrip: writing a frame to the receiver failed: %s",
                          self._scrub(str(exc)))
                continue
            self._event(gen, self.machine.frame, f)
