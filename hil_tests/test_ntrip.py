"""The NTRIP client (drivers/ntrip.py) against pygnssutils' NTRIP caster on 127.0.0.1.

The caster is pygnssutils' own (``socket_server.SocketServer`` with
``ntripmode=1``, the server that ``gnssserver`` / ``GNSSSocketServer`` runs,
without its receiver-reading input thread: the test puts RTCM3 on its queue).
It does NTRIP 1 and 2 (one version per server), Basic auth against one user,
one mountpoint (``pygnssutils``; any other gets the source table), and a
silent stream when its queue is empty. It reads a client's request once and
never again, so the periodic GGA upload is checked on a small recording
caster here (:class:`RecordingCaster`), the only thing it is used for.
"""

from __future__ import annotations

import contextlib
import io
import logging
import math
import os
import queue
import random
import select
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest

from drivers import ntrip
from drivers.clock import MonotonicClock
from drivers.gnss_serial import NmeaSerialGnss
from drivers.nmea import format_sentence
from drivers.samples import CorrectionState
from drivers.settings import Antenna, NmeaSerialGnssSettings, NtripSettings

from .conftest import ROOT, shared

pytest.importorskip("pygnssutils.socket_server", reason="pygnssutils (the caster) not installed")
pyrtcm = pytest.importorskip("pyrtcm", reason="pyrtcm (the framing reference) not installed")

USER = "farmer"
PASSWORD = "Zq7-north-field-pw"  # the test caster's
MOUNT = "pygnssutils"  # the one mountpoint pygnssutils' caster serves
GGA_BODY = ("GNGGA,123519.00,4134.49795459,N,09345.03431408,W,4,12,0.6,278.161,M,"
            "-31.442,M,1.0,0133")


def wait_for(pred: Callable[[], bool], timeout_s: float, step_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step_s)
    return pred()


def pyrtcm_frames(data: bytes) -> list[bytes]:
    """The whole, CRC-valid RTCM3 frames pyrtcm finds in ``data`` (the reference)."""
    from pyrtcm import RTCMReader

    return [raw for raw, _ in RTCMReader(io.BytesIO(data), quitonerror=0)]


def capture(name: str) -> bytes:
    return shared("nmea", "gpsd", name).read_bytes()


# --------------------------------------------------------------------------- casters


class Caster:
    """pygnssutils' NTRIP caster in this process, on 127.0.0.1."""

    def __init__(self, version: str = "2.0", password: str = PASSWORD, port: int = 0,
                 maxclients: int = 8) -> None:
        from pygnssutils.socket_server import ClientHandler, SocketServer

        self.requests: list[bytes] = []
        outer = self

        class Recording(ClientHandler):  # type: ignore[misc]
            def _process_ntrip_request(self, data: bytes) -> object:
                outer.requests.append(bytes(data))
                return super()._process_ntrip_request(data)

        self.mq: queue.Queue[bytes | None] = queue.Queue()
        self.server = SocketServer(None, 1, maxclients, self.mq, ("127.0.0.1", port), Recording,
                                   ntripversion=version, ntripuser=USER, ntrippassword=password)
        self.port = int(self.server.server_address[1])
        self.thread = threading.Thread(target=self.server.serve_forever,
                                       kwargs={"poll_interval": 0.02}, daemon=True)
        self.thread.start()

    def streams(self) -> int:
        return sum(1 for r in self.requests if f"GET /{MOUNT} ".encode() in r)

    def send(self, data: bytes) -> None:
        self.mq.put(data)

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()
        self.mq.put(None)

    def __enter__(self) -> Caster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


CASTER_SCRIPT = """
import queue, sys, threading, time
from pygnssutils.socket_server import ClientHandler, SocketServer
frames = open(sys.argv[2], 'rb').read()
mq = queue.Queue()
srv = SocketServer(None, 1, 8, mq, ('127.0.0.1', int(sys.argv[1])), ClientHandler,
                   ntripversion='2.0', ntripuser=sys.argv[3], ntrippassword=sys.argv[4])
threading.Thread(target=srv.serve_forever, kwargs={'poll_interval': 0.02}, daemon=True).start()
print('ready', flush=True)
while True:
    mq.put(frames)
    time.sleep(0.05)
"""


def _connections(sock: socket.socket, stopped: threading.Event) -> Iterator[socket.socket]:
    """Each connection accepted on ``sock`` (polled every 50 ms), until ``stopped`` is
    set or the socket is closed."""
    sock.settimeout(0.05)
    while not stopped.is_set():
        try:
            conn, _ = sock.accept()
        except TimeoutError:
            continue
        except OSError:
            return
        yield conn


class RecordingCaster:
    """A minimal NTRIP 1 caster that records every byte a client sends (GGA uploads)."""

    def __init__(self, answer: bytes = b"ICY 200 OK\r\n\r\n", data: bytes = b"") -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.received = bytearray()
        self.connections = 0
        self._answer, self._data = answer, data
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        for conn in _connections(self.sock, self._stop):
            self.connections += 1
            with conn:
                conn.settimeout(0.05)
                answered = False
                while not self._stop.is_set():
                    try:
                        chunk = conn.recv(4096)
                    except TimeoutError:
                        continue
                    if not chunk:
                        break
                    self.received += chunk
                    if not answered and b"\r\n\r\n" in self.received:
                        conn.sendall(self._answer + self._data)
                        answered = True

    def close(self) -> None:
        self._stop.set()
        self.thread.join(2)
        self.sock.close()

    def __enter__(self) -> RecordingCaster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class ScriptedCaster:
    """A hostile or odd caster on 127.0.0.1: ``handler(conn, request)`` answers each
    connection (on its own thread) as the test scripts it."""

    def __init__(self, handler: Callable[[socket.socket, bytes], object]) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.sock.getsockname()[1])
        self.handler = handler
        self.requests: list[bytes] = []
        self.accepts = 0
        self.stopped = threading.Event()
        threading.Thread(target=self._run, daemon=True).start()

    def _run(self) -> None:
        for conn in _connections(self.sock, self.stopped):
            self.accepts += 1
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with conn, contextlib.suppress(OSError):
            conn.settimeout(2.0)
            req = b""
            while b"\r\n\r\n" not in req:
                got = conn.recv(4096)
                if not got:
                    return
                req += got
            self.requests.append(req)
            self.handler(conn, req)

    def until_stopped(self, conn: socket.socket, every_s: float, data: bytes) -> None:
        """Send ``data`` every ``every_s`` until the test ends (a live stream)."""
        while not self.stopped.wait(every_s):
            conn.sendall(data)

    def close(self) -> None:
        self.stopped.set()
        self.sock.close()

    def __enter__(self) -> ScriptedCaster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def rtcm_frame(msg_type: int, n_payload: int = 20) -> bytes:
    """A CRC-valid RTCM3 frame of message ``msg_type`` (its payload zero-padded)."""
    payload = bytes([msg_type >> 4, (msg_type & 0xF) << 4]) + bytes(max(0, n_payload - 2))
    body = bytes([0xD3, len(payload) >> 8, len(payload) & 0xFF]) + payload
    return body + ntrip.crc24q(body).to_bytes(3, "big")


@pytest.fixture
def caster() -> Iterator[Caster]:
    with Caster() as c:
        yield c


# --------------------------------------------------------------------------- the driver


class Pty:
    """The receiver's side: the driver opens the slave, the test reads the master."""

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        self.path = os.ttyname(self.slave)

    def read(self, n: int, timeout_s: float) -> bytes:
        out = bytearray()
        end = time.monotonic() + timeout_s
        while len(out) < n and time.monotonic() < end:
            r, _, _ = select.select([self.master], [], [], 0.02)
            if r:
                out += os.read(self.master, 65536)
        return bytes(out)

    def drain(self, quiet_s: float = 0.1) -> bytes:
        out = bytearray()
        while True:
            r, _, _ = select.select([self.master], [], [], quiet_s)
            if not r:
                return bytes(out)
            out += os.read(self.master, 65536)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


@pytest.fixture
def stack() -> Iterator[contextlib.ExitStack]:
    """What a test opens (casters, the driver), closed at its end in reverse order."""
    with contextlib.ExitStack() as s:
        yield s


@pytest.fixture
def pty() -> Iterator[Pty]:
    p = Pty()
    yield p
    p.close()


@pytest.fixture
def pwfile(tmp_path: Path) -> Path:
    p = tmp_path / "ntrip.password"
    p.write_text(PASSWORD + "\n")
    p.chmod(0o600)
    return p


def ntrip_settings(port: int, pwfile: Path, **kw: object) -> NtripSettings:
    base: dict[str, object] = dict(host="127.0.0.1", port=port, mountpoint=MOUNT, user=USER,
                                   password_file=pwfile, version=2, tls="off",
                                   gga_interval_s=0.0, connect_timeout_s=1.0,
                                   stall_timeout_s=0.4, backoff_min_s=0.05, backoff_max_s=0.3)
    base.update(kw)
    return NtripSettings(**base)  # type: ignore[arg-type]


def driver(pty: Pty, ns: NtripSettings) -> NmeaSerialGnss:
    s = NmeaSerialGnssSettings(driver="nmea_serial", port=pty.path, baud=115200, rate_hz=10,
                               max_age_s=0.35, antenna=Antenna(x_m=0, y_m=0, z_m=2.2),
                               reopen_min_s=0.05, reopen_max_s=0.2, ntrip=ns)
    return NmeaSerialGnss(s, MonotonicClock())


@contextlib.contextmanager
def running(pty: Pty, ns: NtripSettings) -> Iterator[NmeaSerialGnss]:
    """The real driver, open on the pty, with its NTRIP client running."""
    drv = driver(pty, ns)
    drv.open()
    try:
        yield drv
    finally:
        drv.close()


def state(drv: NmeaSerialGnss) -> CorrectionState:
    st = drv.corrections()
    assert st is not None
    return st.state


def client(drv: NmeaSerialGnss) -> ntrip.NtripClient:
    assert drv.ntrip is not None
    return drv.ntrip


def states_seen(drv: NmeaSerialGnss) -> list[CorrectionState]:
    return [s for _, s, _ in client(drv).transitions()]


# --------------------------------------------------------------------------- pure parts


@pytest.mark.parametrize("name", ["rtcm3.log", "ublox-f9p-rtcm.log", "ublox-zed-f9t-rtcm3.log"])
def test_framer_finds_exactly_pyrtcms_frames_in_real_captures(name: str) -> None:
    data = capture(name)  # RTCM3 mixed with NMEA and UBX, as receivers log it
    want = pyrtcm_frames(data)
    assert want
    fr = ntrip.Rtcm3Framer()
    got: list[bytes] = []
    for i in range(0, len(data), 7):  # fed in awkward pieces
        got += fr.feed(data[i:i + 7])
    assert got == want
    assert fr.dropped_bytes + sum(map(len, got)) + fr.pending == len(data)
    from pyrtcm.rtcmhelpers import calc_crc24q

    for f in want:
        assert ntrip.crc24q(f[:-3]) == calc_crc24q(f[:-3]) == int.from_bytes(f[-3:], "big")


def test_framer_drops_a_corrupted_frame_and_keeps_the_next() -> None:
    frames = pyrtcm_frames(capture("ublox-f9p-rtcm.log"))
    bad = bytearray(frames[0])
    bad[10] ^= 0x40
    fr = ntrip.Rtcm3Framer()
    assert fr.feed(bytes(bad) + frames[1]) == [frames[1]]
    assert fr.dropped_bytes == len(bad)
    assert fr.feed(frames[2][:9]) == [] and fr.reset() == 9  # a connection lost mid-frame
    assert fr.feed(frames[2][9:] + frames[3]) == [frames[3]]  # never spliced together


def test_the_framer_costs_linear_work_on_false_candidates() -> None:
    rng = random.Random(3)
    for _ in range(200):  # the CRC of any span from the running CRCs at its ends
        data = rng.randbytes(rng.randrange(0, 1100))
        i = rng.randrange(0, len(data) + 1)
        j = rng.randrange(i, len(data) + 1)
        assert ntrip.crc24q_span(ntrip.crc24q(data[:i]), ntrip.crc24q(data[:j]),
                                 j - i) == ntrip.crc24q(data[i:j])
    valid = b"".join(rtcm_frame(1077, 200) for _ in range(150))  # 31 kB
    evil = b"\xd3\x03\xff" * (len(valid) // 3)  # a candidate of 1023 bytes every 3 bytes

    def cost(data: bytes) -> float:
        best = math.inf
        for _ in range(3):
            fr = ntrip.Rtcm3Framer()
            t0 = time.perf_counter()
            for i in range(0, len(data), 4096):
                fr.feed(data[i:i + 4096])
            best = min(best, time.perf_counter() - t0)
        return best / len(data)

    v, e = cost(valid), cost(evil)
    print(f"framer: valid {1e-6 / v:.2f} MB/s, D3 03 FF {1e-6 / e:.2f} MB/s ({e / v:.1f} x)")
    assert e < 20 * v  # ~6 x here; checking each candidate's 1026 bytes was ~150 x
    # a stray candidate holds a valid frame back until it is complete (1029 bytes)
    fr = ntrip.Rtcm3Framer()
    good = rtcm_frame(1005, 19)
    assert fr.feed(b"\xd3\x03\xff" + good) == [] and fr.pending == 3 + len(good)
    assert fr.feed(bytes(1029 - 3 - len(good))) == [good]


def test_chunked_decoding_in_any_split() -> None:
    body = b"".join(f"{len(p):x}\r\n".encode() + p + b"\r\n"
                    for p in (b"\xd3\x00\x13abc", b"x" * 300, b"z")) + b"0\r\n\r\n"
    rng = random.Random(4)
    for _ in range(50):
        dec = ntrip.ChunkDecoder()
        out = b""
        i = 0
        while i < len(body):
            j = i + rng.randint(1, 40)
            out += dec.feed(body[i:j])
            i = j
        assert out == b"\xd3\x00\x13abc" + b"x" * 300 + b"z" and dec.done
    with pytest.raises(ntrip.ProtocolError):
        ntrip.ChunkDecoder().feed(b"zz\r\n")


@pytest.mark.parametrize("size", [b"-1", b"-0", b"+5", b"0x5", b"1_0", b" 5", b"5 ", b"\xd9\xa5",
                                  b"", b";x", b"123456789", b"FFFFFFFF", b"10001"])
def test_a_chunk_size_is_strict_hex_and_bounded(size: bytes) -> None:
    dec = ntrip.ChunkDecoder()
    with pytest.raises(ntrip.ProtocolError, match="chunk"):
        dec.feed(size + b"\r\nHELLO\r\n3\r\nXYZ\r\n0\r\n\r\n")


def test_a_chunk_size_may_have_an_extension_and_leading_zeros() -> None:
    assert ntrip.ChunkDecoder().feed(b"05;name=v\r\nHELLO\r\n0\r\n\r\n") == b"HELLO"
    assert ntrip.ChunkDecoder().feed(b"a\r\n0123456789\r\n") == b"0123456789"


def test_a_bad_chunk_drops_the_connection_and_is_counted(pwfile: Path,
                                                        stack: contextlib.ExitStack) -> None:
    c = stack.enter_context(ScriptedCaster(lambda conn, req: (conn.sendall(
        b"HTTP/1.1 200 OK\r\nContent-Type: gnss/data\r\nTransfer-Encoding: chunked\r\n\r\n"
        + b"-1\r\n" + rtcm_frame(1077)), c.stopped.wait(2))))
    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile), MonotonicClock(), lambda f: None)
    cl.start()
    stack.callback(cl.stop)
    assert wait_for(lambda: cl.counters()["protocol_errors"] >= 1, 2.0)
    assert "bad chunk size" in cl.status().message and cl.counters()["frames"] == 0


@pytest.mark.parametrize(("answer", "mount", "verdict", "words"), [
    (b"ICY 200 OK", MOUNT, ntrip.Verdict.STREAM, "streaming"),
    (b"HTTP/1.1 200 OKNtrip-Version: Ntrip/2.0\r\nContent-Type: gnss/data", MOUNT,
     ntrip.Verdict.STREAM, "streaming"),
    (b"ERROR - Bad Password", MOUNT, ntrip.Verdict.REFUSED, "Bad Password"),
    (b"HTTP/1.1 401 Unauthorized\r\nNtrip-Version: Ntrip/2.0", MOUNT, ntrip.Verdict.REFUSED,
     "refused the login"),
    (b"HTTP/1.0 403 Forbidden", MOUNT, ntrip.Verdict.REFUSED, "refused the login"),
    (b"HTTP/1.1 404 Not Found", MOUNT, ntrip.Verdict.NO_MOUNTPOINT, "no mountpoint"),
    (b"SOURCETABLE 200 OK\r\nContent-Type: text/plain", "NOPE", ntrip.Verdict.NO_MOUNTPOINT,
     "no mountpoint 'NOPE'"),
    (b"HTTP/1.1 200 OK\r\nContent-Type: gnss/sourcetable", "NOPE",
     ntrip.Verdict.NO_MOUNTPOINT, "source table instead"),
    (b"SOURCETABLE 200 OK", "", ntrip.Verdict.SOURCETABLE, "source table"),
    (b"HTTP/1.1 503 Service Unavailable", MOUNT, ntrip.Verdict.FAILED, "503"),
])
def test_what_an_answer_means(answer: bytes, mount: str, verdict: ntrip.Verdict,
                              words: str) -> None:
    head, rest = ntrip.split_header(answer + b"\r\n\r\n") or (b"", b"")
    got, message = ntrip.classify(ntrip.parse_response(head), rest, mount)
    assert got is verdict
    assert words in message


def test_a_v1_icy_answer_with_one_crlf_then_data() -> None:
    assert ntrip.split_header(b"ICY 200 OK\r\n\xd3\x00") == (b"ICY 200 OK", b"\xd3\x00")
    assert ntrip.split_header(b"ICY 200 OK\r\n") is None  # more may follow


@pytest.mark.parametrize("header", [b"HTTP/1.1 \xb200 OK", b"ICY \xb9\xb2\xb3", b"HTTP/1.1 2 OK",
                                    b"HTTP/1.1", b"\xff\xfe"])
def test_a_status_line_is_ascii_or_a_protocol_error(header: bytes) -> None:
    with pytest.raises(ntrip.ProtocolError, match="not an NTRIP answer"):
        ntrip.parse_response(header)


def test_the_header_ends_at_the_first_blank_line_and_a_frame_keeps_its_own() -> None:
    frame = rtcm_frame(1077, 4)[:5] + b"\r\n\r\n" + bytes(10)
    body = bytes([0xD3, 0, len(frame) - 3]) + frame[3:]
    first = body + ntrip.crc24q(body).to_bytes(3, "big")  # holds a \r\n\r\n of its own
    second = rtcm_frame(1005)
    assert ntrip.split_header(b"ICY 200 OK\r\n" + first + second) == (b"ICY 200 OK",
                                                                         first + second)
    assert ntrip.Rtcm3Framer().feed(first + second) == [first, second]
    head = b"HTTP/1.1 200 OK\r\nContent-Type: gnss/data"
    assert ntrip.split_header(head + b"\r\n\r\n" + first) == (head, first)


def test_host_port_and_gga_are_checked(tmp_path: Path, capsys: pytest.CaptureFixture[str]
                                       ) -> None:
    from pipeline.cli import main

    def problems(**kw: object) -> list[str]:
        base: dict[str, object] = dict(host="caster.example.net", mountpoint="M", user="u",
                                       password_file=Path("/x"))
        return [k for k, _ in NtripSettings(**{**base, **kw}).check()]  # type: ignore[arg-type]

    assert problems(host="caster.example.net:2101") == ["host"]
    assert problems(host="[caster]") == ["host"] and problems(host="1.2.3.4:80") == ["host"]
    assert problems(host="2001:db8::1") == [] and problems(host="[2001:db8::1]") == []
    assert problems(port=0) == ["port"] and problems(port=65536) == ["port"]
    assert problems(port=1) == problems(port=65535) == []
    for v in (1, 2):
        req = ntrip.build_request("[2001:db8::1]", 2101, v, "M", "u", None, None)
        assert (b"Host: [2001:db8::1]:2101\r\n" if v == 2 else b"Host: [2001:db8::1]\r\n") in req
    assert b"Host: [::1]:2101\r\n" in ntrip.build_request("::1", 2101, 2, "M", "u", None, None)
    pw = tmp_path / "pw"
    pw.write_text("x")
    pw.chmod(0o600)
    flags = ["gnss", "--ntrip", "--caster", "127.0.0.1", "--user", "u", "--password-file",
             str(pw)]
    for port in ("0", "65536", "x"):
        with pytest.raises(SystemExit) as info:
            main([*flags, "--caster-port", port, "--sourcetable"])
        assert info.value.code == 2
        assert "TCP port" in capsys.readouterr().err or port == "x"
    assert main([*flags, "--caster", "h:2101", "--sourcetable"]) == 2
    assert "without ':port'" in capsys.readouterr().err
    rc = main([*flags, "--caster-port", "1", "--mountpoint", "M", "--out",
               str(tmp_path / "o"), "--gga", "$GPGGA,12\u00b03*00"])
    assert rc == 2 and "--gga must be" in capsys.readouterr().err


def test_requests_v1_and_v2() -> None:
    secret = ntrip.Secret("pw")
    gga = format_sentence(GGA_BODY).encode()
    v2 = ntrip.build_request("h", 2101, 2, "M", "u", secret, gga)
    assert v2.startswith(b"GET /M HTTP/1.1\r\nHost: h:2101\r\n")
    assert b"Ntrip-Version: Ntrip/2.0\r\n" in v2 and b"Authorization: Basic dTpwdw==\r\n" in v2
    assert b"Ntrip-GGA: " + gga.strip() + b"\r\n" in v2 and v2.endswith(b"\r\n\r\n")
    v1 = ntrip.build_request("h", 2101, 1, "M", "u", secret, gga)
    assert v1.startswith(b"GET /M HTTP/1.0\r\n") and b"Ntrip-Version" not in v1
    assert v1.endswith(b"\r\n\r\n" + gga.strip() + b"\r\n")


def test_sourcetable_str_lines() -> None:
    table = ("CAS;rtk2go.com;2101;x;y;0;USA;0;0;0.0.0.0;0;none\r\n"
             "STR;FARM1;Ames;RTCM 3.2;1005(10),1077(1);2;GPS+GLO;SNIP;USA;41.57;-93.75;0;0;"
             "sNTRIP;none;B;N;9600;\r\n"
             "STR;VRS3;VRS;RTCM 3.1;1004(1);2;GPS;NET;DEU;52.1;9.3;1;1;Trimble;none;B;Y;5000\r\n"
             "ENDSOURCETABLE\r\n")
    a, b = ntrip.parse_sourcetable(table)
    assert (a.mountpoint, a.format, a.nav_system, a.lat_deg, a.lon_deg, a.nmea,
            a.authentication, a.bitrate) == ("FARM1", "RTCM 3.2", "GPS+GLO", 41.57, -93.75,
                                             False, "B", 9600)
    assert b.nmea and b.network_solution and b.fee


def test_backoff_is_exponential_jittered_and_bounded() -> None:
    t = ntrip.Timing(connect_timeout_s=1, stall_timeout_s=1, backoff_min_s=1, backoff_max_s=60)
    runs = [[ntrip.backoff_delay_s(n, t, random.Random(seed)) for n in range(1, 13)]
            for seed in range(200)]
    assert all(1.0 <= d <= 60.0 for run in runs for d in run)
    means = [sum(run[i] for run in runs) / len(runs) for i in range(12)]
    for i in range(4):  # 1.5, 3, 6, 12, 24 s on average: doubling until the cap
        assert means[i + 1] == pytest.approx(2 * means[i], rel=0.15)
    assert means[-1] == pytest.approx(45, rel=0.1)  # uniform in [30, 60] at the cap
    capped = [run[-1] for run in runs]
    assert max(capped) - min(capped) > 20  # the cap is jittered too: no herd
    # the same seed: the same waits (the machine takes the rng)
    m1 = ntrip.NtripMachine(t, 0, random.Random(7))
    m2 = ntrip.NtripMachine(t, 0, random.Random(7))
    assert [m1.lost(0, "x") for _ in range(5)] == [m2.lost(0, "x") for _ in range(5)]


def test_machine_on_an_injected_clock() -> None:
    s = 1_000_000_000
    t = ntrip.Timing(connect_timeout_s=1, stall_timeout_s=2, backoff_min_s=1, backoff_max_s=8)
    m = ntrip.NtripMachine(t, 0, random.Random(1))
    assert m.status(0).state is CorrectionState.CONNECTING  # from the start: no BACKOFF blip
    assert m.tick(0) is ntrip.Action.CONNECT
    m.connecting(0)
    assert m.status(0).state is CorrectionState.CONNECTING
    m.accepted(1 * s, "ok")
    frame = rtcm_frame(1077, 40)  # an observation frame: it makes age_s young
    m.received(1 * s)
    m.frame(1 * s, frame)
    st = m.status(2 * s)
    assert (st.state, st.age_s, st.frames, st.bytes_per_s) == (
        CorrectionState.STREAMING, 1.0, 1, len(frame) / ntrip.RATE_WINDOW_S)
    assert m.status(int(2.9 * s)).state is CorrectionState.STREAMING
    assert m.status(int(3.1 * s)).state is CorrectionState.STALLED
    assert m.tick(int(4.9 * s)) is ntrip.Action.WAIT
    assert m.tick(int(5.1 * s)) is ntrip.Action.DROP  # silent for 2 x stall_timeout_s
    delay = m.lost(int(5.1 * s), "stalled")
    assert 1 <= delay <= 2  # the first failure: 1-2 x backoff_min_s
    assert m.status(int(5.2 * s)).state is CorrectionState.BACKOFF
    assert m.status(10 * s).bytes_per_s == 0.0  # the window has moved past the frame
    assert m.tick(int(5.1 * s) + int(delay * s) - 1) is ntrip.Action.WAIT
    assert m.tick(int(5.1 * s) + int(delay * s)) is ntrip.Action.CONNECT
    m.refused(20 * s, "login refused")
    assert m.tick(10_000 * s) is ntrip.Action.IDLE and m.lost(21 * s, "x") == 0.0


def test_only_observation_frames_make_the_corrections_fresh() -> None:
    s = 1_000_000_000
    assert {1001, 1004, 1009, 1012, 1071, 1077, 1087, 1097, 1127, 1131, 1137
            } <= ntrip.OBSERVATION_TYPES
    assert not {1005, 1006, 1008, 1013, 1019, 1029, 1033, 1070, 1078, 1080, 1138, 1230,
                4072} & ntrip.OBSERVATION_TYPES
    t = ntrip.Timing(connect_timeout_s=1, stall_timeout_s=2, backoff_min_s=1, backoff_max_s=8)
    m = ntrip.NtripMachine(t, 0, random.Random(1))
    m.connecting(0)
    m.accepted(0, "ok")
    for i, kind in enumerate((1005, 1006, 1033, 1230, 1029, 1019)):  # forwarded, not fresh
        m.received(i * s // 10)
        m.frame(i * s // 10, rtcm_frame(kind))
    st = m.status(s)
    assert st.age_s == float("inf") and st.frames == 6 and st.state is CorrectionState.STREAMING
    m.frame(s, rtcm_frame(1077))
    m.frame(2 * s, rtcm_frame(1005))
    assert m.status(3 * s).age_s == 2.0  # since the 1077, not the 1005
    # an empty frame (CRC-valid, no message number) is dropped and counted, never forwarded
    empty = b"\xd3\x00\x00" + ntrip.crc24q(b"\xd3\x00\x00").to_bytes(3, "big")
    fr = ntrip.Rtcm3Framer()
    assert fr.feed(empty * 3 + rtcm_frame(1074)) == [rtcm_frame(1074)]
    assert fr.dropped_bytes == 18


def test_the_rate_window_is_bounded_however_many_frames() -> None:
    s = 1_000_000_000
    t = ntrip.Timing(connect_timeout_s=1, stall_timeout_s=2, backoff_min_s=1, backoff_max_s=8)
    m = ntrip.NtripMachine(t, 0, random.Random(1))
    m.accepted(0, "ok")
    empty6 = rtcm_frame(1005, 2)  # 8 bytes: a flood of tiny frames
    n = 60_000
    for i in range(n):  # 60 000 frames over 6 s
        m.frame(i * (6 * s // n), empty6)
    assert len(m._window) == ntrip.RATE_WINDOW_S  # one bucket a second, not one a frame
    t0 = time.perf_counter()
    for _ in range(100):
        st = m.status(6 * s)
    per_call = (time.perf_counter() - t0) / 100
    assert per_call < 0.0005, per_call
    # the buckets of seconds 2..6 are the window at 6.0 s: 2..5 full (10 000 frames of
    # 8 bytes each), the current one (6) still empty
    assert st.bytes_per_s == pytest.approx(n // 6 * 4 * len(empty6) / ntrip.RATE_WINDOW_S)
    assert m.status(12 * s).bytes_per_s == 0.0


def test_an_unplugged_receiver_is_not_blamed_on_the_caster(pwfile: Path,
                                                          stack: contextlib.ExitStack) -> None:
    obs = rtcm_frame(1077, 60)
    c = stack.enter_context(ScriptedCaster(
        lambda conn, req: (conn.sendall(b"ICY 200 OK\r\n\r\n"),
                           c.until_stopped(conn, 0.05, obs))))
    plugged = threading.Event()
    plugged.set()
    written: list[bytes] = []

    def sink(frame: bytes) -> None:
        if not plugged.is_set():
            raise OSError("gnss: /dev/ttyACM0 is not open")
        written.append(frame)

    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile, version=1, stall_timeout_s=0.2),
                           MonotonicClock(), sink)
    cl.start()
    stack.callback(cl.stop)
    assert wait_for(lambda: len(written) >= 2, 2.0)
    plugged.clear()
    time.sleep(0.9)  # more than 2 x stall_timeout_s without a frame written
    st = cl.status()
    assert st.state is CorrectionState.STREAMING, st.message  # the caster is healthy
    assert st.age_s > 0.6  # but the receiver has had no corrections
    assert c.accepts == 1 and cl.machine.failures == 0
    assert cl.counters()["write_errors"] >= 10
    plugged.set()
    assert wait_for(lambda: cl.status().age_s < 0.2, 1.0)
    assert c.accepts == 1


# --------------------------------------------------------------------------- the real caster


@pytest.mark.parametrize("version", [1, 2])
def test_rtcm3_reaches_the_receiver_byte_for_byte(version: int, pty: Pty, pwfile: Path,
                                                  stack: contextlib.ExitStack) -> None:
    c = stack.enter_context(Caster(version=f"{version}.0"))
    data = capture("ublox-zed-f9t-rtcm3.log")  # RTCM3 between NMEA and UBX
    want = b"".join(pyrtcm_frames(data))
    ns = ntrip_settings(c.port, pwfile, version=version, stall_timeout_s=5.0)  # none here
    drv = stack.enter_context(running(pty, ns))
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    for i in range(0, len(data), 1500):
        c.send(data[i:i + 1500])
    got = pty.read(len(want), 3.0)
    assert got == want
    n = len(pyrtcm_frames(data))
    assert wait_for(lambda: (drv.corrections() or pytest.fail()).frames == n, 1.0)
    st = drv.corrections()
    assert st is not None and st.state is CorrectionState.STREAMING
    assert st.age_s < 1.0 and st.bytes_per_s > 0
    assert st.reconnects == 0
    held = client(drv).framer.pending  # a 0xD3 in the tail that may still start a frame
    assert client(drv).machine.dropped_bytes + held == len(data) - len(want)  # NMEA, UBX
    req = c.requests[0]
    assert req.startswith(f"GET /{MOUNT} HTTP/1.{version - 1}".encode())
    assert (b"Ntrip-Version: Ntrip/2.0" in req) is (version == 2)
    assert pty.drain() == b""


def test_garbage_from_the_caster_is_dropped_and_counted(pty: Pty, pwfile: Path, caster: Caster,
                                                        stack: contextlib.ExitStack) -> None:
    frames = pyrtcm_frames(capture("ublox-f9p-rtcm.log"))
    garbage = [b"HELLO\r\n", bytes(range(256)).replace(b"\xd3", b""), b"\xd3\x00\x05abcde\x00\x00",
               b"$GPGGA,nonsense*00\r\n"]
    n = min(16, len(frames))
    stream = b"".join(g + f for g, f in zip(garbage * 4, frames[:n], strict=False))
    drv = stack.enter_context(running(pty, ntrip_settings(caster.port, pwfile)))
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    caster.send(stream)
    want = b"".join(frames[:n])
    assert pty.read(len(want), 2.0) == want
    m = client(drv).machine
    assert wait_for(lambda: m.frames == n, 1.0)
    assert m.dropped_bytes == len(stream) - len(want) == drv.stats()["ntrip:dropped_bytes"]


def test_a_wrong_password_is_one_clear_error_and_no_retry(pty: Pty, tmp_path: Path, caster: Caster,
                                                          caplog: pytest.LogCaptureFixture,
                                                          stack: contextlib.ExitStack) -> None:
    wrong = "not-the-" + PASSWORD
    pw = tmp_path / "wrong.pw"
    pw.write_text(wrong)
    pw.chmod(0o400)
    caplog.set_level(logging.DEBUG)
    ns = ntrip_settings(caster.port, pw, backoff_min_s=0.02, backoff_max_s=0.05)
    drv = stack.enter_context(running(pty, ns))
    assert wait_for(lambda: state(drv) is CorrectionState.REFUSED, 2.0)
    time.sleep(1.0)  # 20+ retries' worth of back-off
    st = drv.corrections()
    assert st is not None and st.state is CorrectionState.REFUSED
    assert "refused the login" in st.message and "HTTP 401" in st.message
    assert client(drv).machine.attempts == 1 and len(caster.requests) == 1
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert len(errors) == 1 and "refused the login" in errors[0].getMessage()
    seen = caplog.text + st.message + repr(st) + repr(drv.ntrip) + repr(drv.settings)
    assert wrong not in seen and PASSWORD not in seen


def test_an_unknown_mountpoint_is_refused_once(pty: Pty, pwfile: Path, caster: Caster,
                                               stack: contextlib.ExitStack) -> None:
    drv = stack.enter_context(running(pty, ntrip_settings(caster.port, pwfile,
                                                          mountpoint="NOPE")))
    assert wait_for(lambda: state(drv) is CorrectionState.REFUSED, 2.0)
    time.sleep(0.3)
    assert client(drv).refusal is ntrip.Verdict.NO_MOUNTPOINT
    assert "no mountpoint 'NOPE'" in client(drv).status().message
    assert len(caster.requests) == 1
    assert pty.drain() == b""  # the source table never reaches the receiver


@pytest.mark.parametrize("version", [1, 2])
def test_the_receivers_gga_reaches_the_caster(version: int, pty: Pty, pwfile: Path,
                                              stack: contextlib.ExitStack) -> None:
    c = stack.enter_context(Caster(version=f"{version}.0"))
    gga = format_sentence(GGA_BODY).encode()
    ns = ntrip_settings(c.port, pwfile, version=version, gga_interval_s=5.0)
    drv = stack.enter_context(running(pty, ns))
    time.sleep(0.15)
    assert state(drv) is CorrectionState.CONNECTING and not c.requests  # a VRS: wait
    assert "GGA" in client(drv).status().message
    pty.write(gga)
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    assert drv.last_gga == gga.strip()
    assert gga.strip() in c.requests[0]  # v2: Ntrip-GGA header; v1: after the request


def test_gga_is_uploaded_every_interval_and_is_the_latest(pty: Pty, pwfile: Path,
                                                          stack: contextlib.ExitStack) -> None:
    c = stack.enter_context(RecordingCaster())
    ns = ntrip_settings(c.port, pwfile, version=1, gga_interval_s=0.2, stall_timeout_s=5.0)
    drv = stack.enter_context(running(pty, ns))
    pty.write(format_sentence(GGA_BODY).encode())
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    later = GGA_BODY.replace("123519.00", "123520.00")
    pty.write(format_sentence(later).encode())
    assert wait_for(lambda: format_sentence(later).encode() in c.received, 1.5)
    time.sleep(0.5)
    n = bytes(c.received).count(b"GGA,")
    assert 3 <= n <= 6  # the request's, then one every 0.2 s
    assert c.connections == 1


def test_a_silent_caster_is_stalled_then_reconnected(pty: Pty, pwfile: Path,
                                                     stack: contextlib.ExitStack) -> None:
    c = stack.enter_context(Caster(version="1.0"))  # "ICY 200 OK", then nothing
    ns = ntrip_settings(c.port, pwfile, version=1, stall_timeout_s=0.3)
    drv = stack.enter_context(running(pty, ns))
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    t0 = time.monotonic()
    assert wait_for(lambda: state(drv) is CorrectionState.STALLED, 1.0, 0.005)
    seen_after = time.monotonic() - t0
    print(f"stalled seen {seen_after:.3f} s after the header (stall_timeout_s "
          f"{ns.stall_timeout_s})")
    assert seen_after <= ns.stall_timeout_s + 0.1
    assert wait_for(lambda: c.streams() >= 2, 2.0)  # dropped after 2 x 0.3 s, back-off
    assert wait_for(lambda: (drv.corrections() or pytest.fail()).reconnects >= 1, 1.0)
    assert CorrectionState.BACKOFF in states_seen(drv)
    assert (drv.corrections() or pytest.fail()).age_s == float("inf")


def test_a_killed_caster_is_reconnected_within_the_backoff_bound(
        pty: Pty, pwfile: Path, tmp_path: Path, stack: contextlib.ExitStack) -> None:
    frames = pyrtcm_frames(capture("ublox-f9p-rtcm.log"))
    (tmp_path / "frames.bin").write_bytes(frames[0] + frames[1])
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]

    def start() -> subprocess.Popen[str]:
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        p = subprocess.Popen([sys.executable, "-c", CASTER_SCRIPT, str(port),
                              str(tmp_path / "frames.bin"), USER, PASSWORD],
                             stdout=subprocess.PIPE, text=True, env=env)
        stack.callback(p.wait)
        stack.callback(p.kill)
        assert p.stdout is not None and p.stdout.readline().strip() == "ready"
        return p

    ns = ntrip_settings(port, pwfile, backoff_min_s=0.05, backoff_max_s=0.3, stall_timeout_s=1)
    proc = start()
    drv = stack.enter_context(running(pty, ns))
    assert wait_for(lambda: (drv.corrections() or pytest.fail()).frames >= 4, 3.0)
    proc.kill()
    proc.wait()
    assert wait_for(lambda: state(drv) is CorrectionState.BACKOFF, 1.0)
    time.sleep(1.0)  # refused connections meanwhile: 4-5 failures, uncapped 0.8-1.6 s next
    proc = start()
    t_up = time.monotonic()
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    took = time.monotonic() - t_up
    delays = list(client(drv).machine.delays_s)
    print(f"reconnected {took:.3f} s after the caster came back, "
          f"{client(drv).machine.attempts} attempts, waits {[round(d, 3) for d in delays]}")
    assert len(delays) >= 4 and max(delays) <= ns.backoff_max_s
    assert took <= ns.backoff_max_s + 0.15, took
    st = drv.corrections()
    assert st is not None and st.reconnects == 1
    assert wait_for(lambda: (drv.corrections() or pytest.fail()).age_s < 0.2, 1.0)


def test_password_file_readable_by_others_is_refused(pty: Pty, tmp_path: Path, caster: Caster,
                                                     caplog: pytest.LogCaptureFixture,
                                                     stack: contextlib.ExitStack) -> None:
    pw = tmp_path / "open.pw"
    pw.write_text(PASSWORD)
    pw.chmod(0o644)
    with pytest.raises(ntrip.PasswordFileError, match=r"mode 0644.*chmod 600") as err:
        ntrip.read_password_file(pw)
    assert PASSWORD not in str(err.value)
    drv = stack.enter_context(running(pty, ntrip_settings(caster.port, pw)))
    # the receiver still works; its corrections are refused
    st = drv.corrections()
    assert st is not None and st.state is CorrectionState.REFUSED
    assert "mode 0644" in st.message and PASSWORD not in st.message
    time.sleep(0.1)
    assert caster.requests == []
    assert PASSWORD not in caplog.text
    for bad in ("", "two\nlines"):
        pw.write_text(bad)
        pw.chmod(0o600)
        with pytest.raises(ntrip.PasswordFileError):
            ntrip.read_password_file(pw)


def test_the_password_shows_nowhere(pty: Pty, pwfile: Path, caster: Caster,
                                    caplog: pytest.LogCaptureFixture,
                                    stack: contextlib.ExitStack) -> None:
    caplog.set_level(logging.DEBUG)
    secret = ntrip.read_password_file(pwfile)
    assert secret.reveal() == PASSWORD and PASSWORD not in repr(secret) + str(secret)
    drv = stack.enter_context(running(pty, ntrip_settings(caster.port, pwfile)))
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    caster.close()  # stalled, dropped, then refused connections: every message path
    assert wait_for(lambda: client(drv).machine.attempts >= 3, 3.0)
    msgs = [m for _, _, m in client(drv).transitions()]
    text = caplog.text + repr(drv.corrections()) + repr(drv.ntrip) + " ".join(msgs)
    assert "reconnecting" in text and "refused" in text and PASSWORD not in text
    assert repr(drv.settings).count("password_file=") == 1


def test_an_echoed_password_is_scrubbed_in_every_form(tmp_path: Path, pwfile: Path,
                                                      caplog: pytest.LogCaptureFixture,
                                                      capsys: pytest.CaptureFixture[str],
                                                      stack: contextlib.ExitStack) -> None:
    import base64
    import urllib.parse

    from pipeline.cli import main

    odd = "p@ss w/rd%+x"  # its percent-encoding differs from it
    secret = ntrip.Secret(odd)
    forms = [odd, base64.b64encode(f"{USER}:{odd}".encode()).decode(), urllib.parse.quote(odd),
             urllib.parse.quote(odd, safe=""), urllib.parse.quote_plus(odd),
             base64.b64encode(odd.encode()).decode()]
    text = " | ".join(forms) + "\r\nAuthorization: Digest whatever=1\r\nX: y"
    clean = ntrip.scrub(text, USER, secret)
    assert not any(f in clean for f in forms) and "whatever" not in clean and "X: y" in clean
    assert ntrip.scrub("authorization:Basic abc", USER, None) == "authorization:***"

    caplog.set_level(logging.DEBUG)

    def echo(conn: socket.socket, req: bytes) -> None:  # a caster echoing the request
        auth = next(x for x in req.split(b"\r\n") if x.startswith(b"Authorization"))
        conn.sendall(b"HTTP/1.1 400 Bad Request; got " + auth + b"\r\n\r\n")

    def bad_password(conn: socket.socket, req: bytes) -> None:
        conn.sendall(f"ERROR - Bad Password {PASSWORD}\r\n".encode())

    token = base64.b64encode(f"{USER}:{PASSWORD}".encode()).decode()
    for handler in (echo, bad_password):
        c = stack.enter_context(ScriptedCaster(handler))
        cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile), MonotonicClock(), lambda f: None)
        cl.start()
        assert wait_for(lambda cl=cl: cl.machine.attempts >= 1
                        and cl.status().state is not CorrectionState.CONNECTING, 2.0)
        cl.stop()
        seen = (caplog.text + repr(cl.status()) + " ".join(m for _, _, m in cl.transitions()))
        assert PASSWORD not in seen and token not in seen
        assert "***" in seen
        rc = main(["gnss", "--ntrip", "--caster", "127.0.0.1", "--caster-port", str(c.port),
                   "--user", USER, "--password-file", str(pwfile), "--sourcetable"])
        err = capsys.readouterr().err
        assert rc in (3, 5) and "***" in err
        assert PASSWORD not in err and token not in err


def test_tls_on_never_falls_back_to_plain(pty: Pty, pwfile: Path, caster: Caster,
                                          stack: contextlib.ExitStack) -> None:
    drv = stack.enter_context(running(pty, ntrip_settings(caster.port, pwfile, tls="on")))
    assert wait_for(lambda: state(drv) is CorrectionState.BACKOFF
                    and "TLS" in client(drv).status().message, 2.0)
    time.sleep(0.3)
    assert not any(b"GET " in r for r in caster.requests)  # only TLS hellos came


def test_without_gnss_ntrip_the_corrections_are_off(pty: Pty) -> None:
    s = NmeaSerialGnssSettings(driver="nmea_serial", port=pty.path, baud=115200, rate_hz=10,
                               max_age_s=0.35, antenna=Antenna(x_m=0, y_m=0, z_m=2.2))
    drv = NmeaSerialGnss(s, MonotonicClock())
    with contextlib.closing(drv):
        drv.open()
        st = drv.corrections()
        assert st is not None and st.state is CorrectionState.OFF and drv.ntrip is None
        assert drv.reader.accepted is None  # no GGA kept without a client


@pytest.mark.parametrize(("answer", "later", "verdict", "words"), [
    (b"ICY 200 OK\r\n\r\n", b"SOURCETABLE 200 OK\r\nSTR;OTHER;;RTCM 3;;2;GPS;N;DEU;50;8;0;0;"
     b"s;none;B;N;9600;\r\nENDSOURCETABLE\r\n", ntrip.Verdict.NO_MOUNTPOINT, "source table"),
    (b"ICY 200 OK\r\n\r\n", b"STR;OTHER;;RTCM 3;\r\n", ntrip.Verdict.NO_MOUNTPOINT,
     "source table"),
    (b"HTTP/1.1 200 OK\r\nContent-Type: text/html\r\n\r\n", b"<html>login</html>",
     ntrip.Verdict.REFUSED, "web page"),
    (b"HTTP/1.1 200 OK\r\n\r\n", b"<!DOCTYPE html><html>", ntrip.Verdict.REFUSED, "web page"),
    (b"HTTP/1.1 302 Found\r\nLocation: http://ntrip.example.net:2102/MP\r\n\r\n", b"",
     ntrip.Verdict.REFUSED, "redirects mountpoint 'pygnssutils' to "
     "http://ntrip.example.net:2102/MP (HTTP 302): set host/port to it"),
    (b"HTTP/1.1 307 Temporary Redirect\r\nLocation: https://x/MP\r\n\r\n", b"",
     ntrip.Verdict.REFUSED, "set host/port"),
])
def test_the_verdict_does_not_depend_on_tcp_segmentation(
        answer: bytes, later: bytes, verdict: ntrip.Verdict, words: str, pwfile: Path,
        stack: contextlib.ExitStack) -> None:
    def handler(conn: socket.socket, req: bytes) -> None:
        conn.sendall(answer)  # the header alone, the body in a later segment
        time.sleep(0.15)
        conn.sendall(later)
        c.stopped.wait(2)

    c = stack.enter_context(ScriptedCaster(handler))
    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile), MonotonicClock(), lambda f: None)
    stack.callback(cl.stop)
    cl.start()
    assert wait_for(lambda: cl.status().state is CorrectionState.REFUSED, 2.0), cl.status()
    assert cl.refusal is verdict and words in cl.status().message
    time.sleep(0.2)
    assert c.accepts == 1  # not retried


def test_icy_then_a_late_frame_is_a_stream(pwfile: Path, stack: contextlib.ExitStack) -> None:
    obs = rtcm_frame(1077)
    c = stack.enter_context(ScriptedCaster(lambda conn, req: (
        conn.sendall(b"ICY 200 OK\r\n\r\n"), time.sleep(0.15), conn.sendall(b"\r\n" + obs),
        c.stopped.wait(2))))
    out: list[bytes] = []
    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile, version=1), MonotonicClock(),
                           out.append)
    stack.callback(cl.stop)
    cl.start()
    assert wait_for(lambda: out == [obs], 2.0)
    assert cl.status().state is CorrectionState.STREAMING


def test_stop_then_start_reconnects(pwfile: Path, stack: contextlib.ExitStack) -> None:
    obs = rtcm_frame(1077, 60)
    c = stack.enter_context(ScriptedCaster(
        lambda conn, req: (conn.sendall(b"ICY 200 OK\r\n\r\n"),
                           c.until_stopped(conn, 0.05, obs))))
    out: list[bytes] = []
    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile, version=1), MonotonicClock(),
                           out.append)
    stack.callback(cl.stop)
    cl.start()
    assert wait_for(lambda: len(out) >= 3, 2.0)
    assert cl.stop()  # mid-stream
    st = cl.status()
    assert (st.state, st.message) == (CorrectionState.OFF, "stopped")
    assert cl.machine.tick(cl._now()) is ntrip.Action.IDLE
    n = len(out)
    cl.start()
    assert wait_for(lambda: c.accepts == 2 and len(out) >= n + 3, 2.0), cl.status()
    assert cl.status().state is CorrectionState.STREAMING and cl.machine.failures == 0
    cl.start()  # running: a no-op
    time.sleep(0.2)
    assert c.accepts == 2 and cl.stale_threads == 0


def test_stop_is_bounded_while_resolving_and_a_late_thread_is_ignored(
        pwfile: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        stack: contextlib.ExitStack) -> None:
    dns = threading.Event()
    real = socket.getaddrinfo

    def dead_dns(host: str, *a: object, **k: object) -> object:
        if host == "127.0.0.1":
            return real(host, *a, **k)  # type: ignore[arg-type]
        dns.wait(5)  # what glibc does with an unreachable DNS server
        raise socket.gaierror(socket.EAI_AGAIN, "Temporary failure in name resolution")

    monkeypatch.setattr(socket, "getaddrinfo", dead_dns)
    stack.callback(dns.set)
    cl = ntrip.NtripClient(ntrip_settings(2101, pwfile, host="caster.example.net",
                                          connect_timeout_s=30), MonotonicClock(),
                           lambda f: None)
    cl.start()
    assert wait_for(lambda: cl.machine.attempts == 1, 1.0)
    time.sleep(0.1)
    t0 = time.monotonic()
    assert cl.stop(0.3)  # the client thread abandons the resolver's
    assert time.monotonic() - t0 < 0.3
    # a thread that has not ended at start() (here: held in the GGA source) is stated,
    # and what it does later is ignored
    held, release = threading.Event(), threading.Event()
    stack.callback(release.set)

    def slow_gga() -> bytes:
        held.set()
        release.wait(5)
        return format_sentence(GGA_BODY).encode()

    c = stack.enter_context(RecordingCaster())
    cl = ntrip.NtripClient(ntrip_settings(c.port, pwfile, version=1, gga_interval_s=5.0),
                           MonotonicClock(), lambda f: None, slow_gga)
    stack.callback(cl.stop)
    cl.start()
    assert held.wait(1.0)
    assert not cl.stop(0.1)
    old = cl._thread
    cl.start()
    assert cl.stale_threads == 1 and "has not ended yet" in caplog.text
    release.set()
    assert wait_for(lambda: old is not None and not old.is_alive(), 1.0)
    assert wait_for(lambda: cl.status().state is CorrectionState.STREAMING, 2.0)
    assert c.connections == 1  # the new thread's only: the old one's connect was dropped


def test_close_stops_the_client_quickly_and_write_errors_are_counted(pwfile: Path,
                                                                     caster: Caster) -> None:
    def broken(frame: bytes) -> None:
        raise OSError("port gone")

    cl = ntrip.NtripClient(ntrip_settings(caster.port, pwfile), MonotonicClock(), broken)
    cl.start()
    try:
        assert wait_for(lambda: cl.status().state is CorrectionState.STREAMING, 2.0)
        caster.send(b"".join(pyrtcm_frames(capture("rtcm3.log"))))
        assert wait_for(lambda: cl.counters()["write_errors"] == 2, 1.0)
        assert cl.status().frames == 0 and cl.status().age_s == float("inf")
    finally:
        t0 = time.monotonic()
        assert cl.stop()
        assert time.monotonic() - t0 < ntrip.JOIN_TIMEOUT_S


# --------------------------------------------------------------------------- config, CLI


def machine_with_ntrip(tmp_path: Path, pwfile: Path, port: int, extra: str = "") -> Path:
    tractor = ROOT / "config" / "machines" / "jd7700-soybean.yaml"
    p = tmp_path / "m.yaml"
    p.write_text(f"extends: {tractor}\n"
                 "gnss:\n"
                 "  ntrip:\n"
                 "    host: 127.0.0.1\n"
                 f"    port: {port}\n"
                 f"    mountpoint: {MOUNT}\n"
                 f"    user: {USER}\n"
                 f"    password_file: {pwfile.name}\n"
                 "    tls: off\n"
                 "    gga_interval_s: 10\n" + extra)
    return p


def test_gnss_ntrip_in_the_machine_file(tmp_path: Path, pwfile: Path) -> None:
    from pipeline.config.loader import ConfigError
    from pipeline.config.machine import load_machine

    m = load_machine(machine_with_ntrip(tmp_path, pwfile, 2101))
    ns = getattr(m.gnss, "ntrip", None)
    assert ns is not None and ns.password_file == pwfile  # relative to the YAML file
    assert (ns.tls, ns.version, ns.gga_interval_s, ns.backoff_max_s) == ("off", 2, 10.0, 60.0)
    p = machine_with_ntrip(tmp_path, pwfile, 2101, "    password: hunter2\n    version: 3\n")
    with pytest.raises(ConfigError) as info:
        load_machine(p)
    assert [str(x) for x in info.value.problems] == [
        f"{p}:11: gnss.ntrip.password: unknown key (did you mean 'password_file'?)",
        f"{p}:12: gnss.ntrip.version: 3 is not one of 1, 2"]
    p = machine_with_ntrip(tmp_path, pwfile, 2101, "    backoff_min_s: 90\n"
                           "    backoff_max_s: 30\n")
    with pytest.raises(ConfigError) as info:
        load_machine(p)
    assert [str(x) for x in info.value.problems] == [
        f"{p}:12: gnss.ntrip.backoff_max_s: must not be below backoff_min_s"]


def test_cli_sourcetable_and_stream(tmp_path: Path, pwfile: Path, caster: Caster,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    import json

    from pipeline.cli import main

    flags = ["gnss", "--ntrip", "--caster", "127.0.0.1", "--caster-port", str(caster.port),
             "--user", USER, "--password-file", str(pwfile)]
    assert main([*flags, "--sourcetable", "--json"]) == 0
    (entry,) = [json.loads(x) for x in capsys.readouterr().out.splitlines()]
    assert entry["mountpoint"] == MOUNT and entry["format"] == "RTCM 3.3"
    assert main([*flags, "--sourcetable"]) == 0
    assert capsys.readouterr().out.splitlines()[1].startswith(MOUNT)
    frames = pyrtcm_frames(capture("ublox-f9p-rtcm.log"))
    threading.Timer(0.4, lambda: caster.send(b"junk" + b"".join(frames))).start()
    out = tmp_path / "rtcm.bin"
    cfg = machine_with_ntrip(tmp_path, pwfile, caster.port)
    assert main(["gnss", "--ntrip", "--config", str(cfg), "--out", str(out),
                 "--duration", "1.2", "--json"]) == 0
    assert out.read_bytes() == b"".join(frames)
    printed = capsys.readouterr()
    assert format_sentence(GGA_BODY).encode().strip() not in caster.requests[-1]  # not --gga
    last = json.loads(printed.out.splitlines()[-1])
    assert last["frames"] == len(frames) and last["dropped_bytes"] == 4
    assert last["frames_by_type"]["1230"] == 3
    assert "no --gga: the GGA upload is off" in printed.err  # the file's gga_interval_s: 10
    gga = format_sentence(GGA_BODY).strip()
    assert main([*flags, "--mountpoint", MOUNT, "--out", str(out), "--gga", gga,
                 "--duration", "0.3"]) == 0
    assert gga.encode() in caster.requests[-1]  # the GGA given, in the request


def test_cli_exit_codes(tmp_path: Path, pwfile: Path, caster: Caster,
                        capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.cli import main

    out = str(tmp_path / "o.bin")

    def run(*extra: str, port: int = caster.port, pw: Path = pwfile) -> tuple[int, str]:
        rc = main(["gnss", "--ntrip", "--caster", "127.0.0.1", "--caster-port", str(port),
                   "--user", USER, "--password-file", str(pw), "--duration", "2", *extra])
        return rc, capsys.readouterr().err

    rc, err = run("--mountpoint", "NOPE", "--out", out)
    assert rc == 4 and "no mountpoint 'NOPE'" in err
    bad = tmp_path / "bad.pw"
    bad.write_text("wrong")
    bad.chmod(0o600)
    rc, err = run("--mountpoint", MOUNT, "--out", out, pw=bad)
    assert rc == 3 and "refused the login" in err and "wrong" not in err
    rc, err = run("--sourcetable", pw=bad)
    assert rc == 3 and "refused the login" in err
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        dead = s.getsockname()[1]
    rc, err = run("--mountpoint", MOUNT, "--out", out, port=dead)
    assert rc == 5 and f"127.0.0.1:{dead}" in err and "refused" in err.lower()
    rc, err = run("--sourcetable", port=dead)
    assert rc == 5
    bad.chmod(0o640)
    rc, err = run("--sourcetable", pw=bad)
    assert rc == 2 and "mode 0640" in err


def test_a_password_file_with_a_bom_or_behind_a_symlink(tmp_path: Path) -> None:
    pw = tmp_path / "bom.pw"
    pw.write_bytes(b"\xef\xbb\xbf" + PASSWORD.encode() + b"\r\n")  # an editor's UTF-8 BOM
    pw.chmod(0o600)
    assert ntrip.read_password_file(pw).reveal() == PASSWORD
    link = tmp_path / "link.pw"
    link.symlink_to(pw)
    with pytest.raises(ntrip.PasswordFileError,
                       match="is a symbolic link: point password_file at the file itself"):
        ntrip.read_password_file(link)


def test_the_reader_closes_a_lost_port_under_the_write_lock(tmp_path: Path) -> None:
    import serial

    s = NmeaSerialGnssSettings(driver="nmea_serial", port=str(tmp_path / "none"), baud=115200,
                               rate_hz=10, max_age_s=0.35, antenna=Antenna(x_m=0, y_m=0, z_m=2),
                               reopen_min_s=5.0, reopen_max_s=5.0)
    drv = NmeaSerialGnss(s, MonotonicClock())
    held: list[bool] = []

    class Lost:
        in_waiting = 0

        def read(self, n: int) -> bytes:
            raise serial.SerialException("device reports readiness to read but returned no data")

        def close(self) -> None:
            held.append(drv._write_lock.locked())

    drv._port = Lost()  # type: ignore[assignment]
    t = threading.Thread(target=drv._run, daemon=True)
    t.start()
    assert wait_for(lambda: drv._port is None, 1.0)
    drv._stop.set()
    t.join(1.0)
    assert held == [True]  # never closed under a frame the NTRIP thread is writing


def test_a_systemd_credential_is_taken_as_systemd_made_it(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    creds = tmp_path / "credentials"
    creds.mkdir()
    pw = creds / "ntrip-password"
    pw.write_text(PASSWORD)
    pw.chmod(0o440)  # what an ACL for the service's user shows as
    with pytest.raises(ntrip.PasswordFileError, match="mode 0440"):
        ntrip.read_password_file(pw)
    monkeypatch.setenv("CREDENTIALS_DIRECTORY", str(creds))
    assert ntrip.read_password_file(pw).reveal() == PASSWORD
    other = tmp_path / "elsewhere.pw"
    other.write_text(PASSWORD)
    other.chmod(0o440)
    with pytest.raises(ntrip.PasswordFileError, match="mode 0440"):
        ntrip.read_password_file(other)


def test_after_the_port_is_reopened_frames_go_to_the_new_one(tmp_path: Path, pwfile: Path,
                                                             caster: Caster,
                                                             stack: contextlib.ExitStack) -> None:
    from .test_gnss_serial import FakeReceiver

    frame = pyrtcm_frames(capture("rtcm3.log"))[0]
    rx = FakeReceiver(tmp_path / "gps")
    stack.callback(rx.close)
    s = NmeaSerialGnssSettings(driver="nmea_serial", port=str(tmp_path / "gps"), baud=115200,
                               rate_hz=10, max_age_s=0.35, antenna=Antenna(x_m=0, y_m=0, z_m=2),
                               reopen_min_s=0.05, reopen_max_s=0.2,
                               ntrip=ntrip_settings(caster.port, pwfile, stall_timeout_s=5.0))
    drv = stack.enter_context(contextlib.closing(NmeaSerialGnss(s, MonotonicClock())))
    drv.open()
    assert wait_for(lambda: state(drv) is CorrectionState.STREAMING, 2.0)
    stop = threading.Event()

    def feed() -> None:  # the caster streams a frame every 20 ms
        while not stop.wait(0.02):
            caster.send(frame)

    threading.Thread(target=feed, daemon=True).start()
    stack.callback(stop.set)

    def read_master(n: int) -> bytes:
        out = b""
        end = time.monotonic() + 2.0
        while len(out) < n and time.monotonic() < end:
            if select.select([rx.master], [], [], 0.02)[0]:
                out += os.read(rx.master, 4096)
        return out

    assert read_master(3 * len(frame)).startswith(frame * 3)
    rx.vanish()
    assert wait_for(lambda: client(drv).counters()["write_errors"] >= 2, 2.0)
    rx.come_back()
    assert wait_for(lambda: drv.reopens >= 1, 3.0)
    got = read_master(3 * len(frame))
    assert got[:3 * len(frame)] == frame * 3  # whole frames, on the new port
    assert state(drv) is CorrectionState.STREAMING  # the caster side never noticed


def test_a_stream_without_observations_says_why_rtk_is_not_used() -> None:
    """SSR, ephemerides or station data only: STREAMING, the age stays infinite (RTK
    refused), and the status says the stream carries nothing RTK is computed from."""
    s = 1_000_000_000
    t = ntrip.Timing(connect_timeout_s=1, stall_timeout_s=2, backoff_min_s=1, backoff_max_s=8)
    m = ntrip.NtripMachine(t, 0, random.Random(1))
    m.connecting(0)
    m.accepted(0, "ok")
    for i in range(ntrip.NO_OBSERVATIONS_AFTER + 2):
        m.received(i * s // 10)
        m.frame(i * s // 10, rtcm_frame((1057, 1060, 1019, 1230)[i % 4]))
    st = m.status(2 * s)
    assert st.state is CorrectionState.STREAMING and st.age_s == float("inf")
    assert "no observation message" in st.message
    m.frame(2 * s, rtcm_frame(1077))
    assert "no observation" not in m.status(2 * s + 1).message


@pytest.mark.parametrize(("pw", "echo"), [
    ("ab\\cd3fgh", lambda pw: repr(f"HTTP/1.1 400 bad login {pw}")),
    ("it's\"both", lambda pw: repr(f"login {pw} 'x' \"y\"")),
    ("pässwörd-geheim", lambda pw: "400 " + "".join(c if ord(c) < 127 else "?" for c in pw)),
    ("pässwörd-geheim", lambda pw: "400 " + pw.encode().decode("latin-1")),
    ("Tr4ctorPassw0rd", lambda pw: repr("x" * 20 + pw[:6])),  # cut off by a limit
    ("Tr4ctorPassw0rd", lambda pw: "Basic " + __import__("base64").b64encode(
        f"{USER}:{pw}".encode()).decode()[:16]),
])
def test_scrub_catches_escaped_replaced_and_cut_off_forms(pw: str, echo: Any) -> None:
    text = echo(pw)
    out = ntrip.scrub(text, USER, ntrip.Secret(pw))
    assert "***" in out
    for k in range(ntrip.SCRUB_PARTIAL_MIN_CHARS, len(pw) + 1):
        for piece in (pw[:k], repr(pw[:k])[1:-1]):
            if piece.isascii():
                assert piece not in out, (text, out)
