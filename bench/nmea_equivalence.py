"""The NMEA receive path and the simulated receiver against a reference version of
themselves (a commit of this repository): the same outputs for every input of a
fuzzed corpus, and each one's CPU time in the same run.

The parser (:mod:`drivers.nmea`) is the production driver's: a faster version must be
exactly as strict. The corpus: the simulated receiver's epochs (:func:`nmea_epoch`,
all qualities, both hemispheres, midnight, time going back), the other decoded kinds
(GNS, GSA, HDT, THS, PTNL,AVR) and ignored ones, the sentences of the NMEA tests,
then the same streams mutated (bytes flipped, inserted, deleted, ``$``/CR/LF inserted,
lines truncated or made too long, binary noise, non-ASCII), fields replaced by odd
values with the checksum made right again, cut into random chunks. Compared after
every chunk: the completed fixes, ``latest``, the counters, the accepted lines and
the splitter's and assembler's whole state; and for every line :func:`split` and
:func:`decode` (result, or error reason and message). The simulator's receiver
(:class:`SimGnss`, through faults) must write the same bytes.

    NUMBA_NUM_THREADS=1 taskset -c 0 python bench/nmea_equivalence.py [--ref COMMIT]
        [--streams N] [--seed S]

Exits 1 at the first difference.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import re
import statistics
import subprocess
import sys
import time
import types
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import drivers.nmea as new_nmea  # noqa: E402
import drivers.sim.gnss as new_gnss  # noqa: E402
from drivers.geodesy import TangentPlane  # noqa: E402
from drivers.settings import Antenna  # noqa: E402
from drivers.sim.clock import SimClock  # noqa: E402
from drivers.sim.render import Pose  # noqa: E402

#: the parser before its speed-up (the default reference)
REFERENCE_COMMIT = "650a50c"


def load_reference(commit: str, path: str, name: str,
                   replace: dict[str, str] | None = None) -> types.ModuleType:
    """``path`` as it was at ``commit``, imported as module ``name``."""
    src = subprocess.run(["git", "-C", str(ROOT), "show", f"{commit}:{path}"], check=True,
                         capture_output=True, text=True).stdout
    for old, new in (replace or {}).items():
        src = src.replace(old, new)
    mod = types.ModuleType(name)
    mod.__file__ = f"{commit}:{path}"
    sys.modules[name] = mod  # (dataclasses look their module up)
    exec(compile(src, mod.__file__, "exec"), mod.__dict__)
    return mod


# --------------------------------------------------------------------------- corpus


def fmt(body: str) -> bytes:
    return new_nmea.format_sentence(body).encode("latin-1")


def epoch_args(rng: np.random.Generator, utc: datetime.datetime) -> tuple[Any, ...]:
    pos = None if rng.random() < 0.05 else (
        float(rng.uniform(-89.99, 89.99)), float(rng.uniform(-179.99, 179.99)),
        float(rng.uniform(-150, 3000)))
    q = int(rng.choice([0, 1, 2, 4, 4, 4, 5, 6]))
    return (utc, pos, q, float(rng.uniform(-5, 5)), float(rng.uniform(0, 360)),
            float(rng.uniform(0, 30)), float(rng.choice([0.012, 0.15, 0.5, 1.5, 0.0])),
            bool(rng.random() < 0.3))


def extra_sentences(rng: np.random.Generator, t: str, date: str) -> list[bytes]:
    """Sentences the simulator does not write, valid or nearly so."""
    lat = f"{rng.integers(0, 90):02d}{rng.uniform(0, 60):010.7f}"
    lon = f"{rng.integers(0, 180):03d}{rng.uniform(0, 60):010.7f}"
    ns, ew = rng.choice(["N", "S"]), rng.choice(["E", "W"])
    mode = "".join(rng.choice(list("NADPRFEMS"), size=int(rng.integers(0, 4))))
    talker = str(rng.choice(["GP", "GN", "GL", "GA", "GB", "BD", "GQ", "GI"]))
    sats = int(rng.integers(0, 30))
    hdg = f"{rng.uniform(0, 360):.3f}"
    roll = f"{rng.uniform(-20, 20):+.4f}"
    bodies = [
        f"{talker}GNS,{t},{lat},{ns},{lon},{ew},{mode},{sats:02d},0.8,{rng.uniform(0, 900):.3f},"
        f"-31.4,{rng.uniform(0, 9):.1f},0133" + str(rng.choice(["", ",S", ",C", ",U", ",V", ",X"])),
        f"{talker}GSA,{rng.choice(['A', 'M'])},{rng.integers(1, 4)},01,02,03,,,,,,,,,,1.2,0.8,0.9"
        + str(rng.choice(["", ",1"])),
        f"{talker}HDT,{hdg},T",
        f"{talker}THS,{hdg},{rng.choice(['A', 'E', 'M', 'S', 'V'])}",
        f"PTNL,AVR,{t},{hdg},Yaw,,,{roll},Roll,1.500,{rng.integers(0, 10)},1.2,18",
        f"PTNL,AVR,{t},{hdg},Yaw,{roll},Tilt,,,1.500,3,1.2,18",
        f"{talker}GSV,3,1,11,01,45,120,40,02,30,200,35",
        f"{talker}TXT,01,01,02,ANTSTATUS=OK",
        "GYOACC,1.0,2.0",
        "PUBX,00,120000.00",
        f"{talker}RMC,{t},{rng.choice(['A', 'V', ''])},{lat},{ns},{lon},{ew},0.5,12.3,{date},,,"
        + str(rng.choice(["", "A", "D", "N", "E", "R", "F"])),
        f"{talker}RMC,{t},A,{lat},{ns},{lon},{ew},0.5,12.3,{date},,",
        f"{talker}GGA,{t},{lat},{ns},{lon},{ew},{rng.integers(0, 9)},{sats},0.9,12.0,M,0,M,,",
        f"{talker}VTG,12.3,T,,M,0.5,N,0.9,K" + str(rng.choice(["", ",A", ",N", ",D"])),
        f"{talker}GST,{t},1.0,0.1,0.1,0.0,0.02,0.03,0.05",
    ]
    return [fmt(b) for b in rng.choice(bodies, size=int(rng.integers(1, 4)))]


def test_sentences() -> list[bytes]:
    """The sentence bodies written in the NMEA tests, checksummed."""
    out: list[bytes] = []
    for p in sorted((ROOT / "hil_tests").glob("*.py")):
        text = p.read_text()
        if "nmea" not in text.lower():
            continue
        for m in re.finditer(r'"\$?((?:G[PNLABQI]|BD|P)[A-Z]{3,5},[^"\n]*)"', text):
            body = m.group(1).split("*")[0]
            out.append(fmt(body))
            out.append(("$" + m.group(1) + "\r\n").encode("latin-1"))
    return out


ODD = ["", " ", " 1", "1 ", "1e3", "inf", "nan", "-inf", "1_0", "+1", "-1", "-0", "+0.5",
       ".5", "5.", ".", "-.", "0x1F", "\u0663", "12.3.4", "--1", "99999999999", "1" * 40,
       "N", "S", "E", "W", "A", "V", "R", "F", "U", "T", "M", "K", "0", "00", "000000",
       "235959.999", "240000", "236000", "235960", "000000.9996", "120000.", "12000",
       "311299", "290226", "290224", "310426", "000000", "9000.0000", "9000.0001",
       "18000.0000", "18000.1", "4807.038", "01131.000", "1131.000", "5960.0", "0000.0000",
       "-12.5", "360", "360.1", "100", "100.1", "-2000", "-2000.1", "1000001", "Yaw", "Tilt",
       "Roll", "AVR", "9", "8", "7", "6", "4", "5", "255", "256", "AN", "NN", "RA", "NX"]


def mutate_fields(rng: np.random.Generator, line: bytes) -> bytes:
    """One field of a sentence replaced, a field dropped or added; checksum right."""
    text = line.decode("latin-1").strip("\r\n")
    star = text.rfind("*")
    body = text[1:star] if star > 0 else text[1:]
    parts = body.split(",")
    r = rng.random()
    i = int(rng.integers(0, len(parts)))
    if r < 0.7:
        parts[i] = str(rng.choice(ODD)) if rng.random() < 0.8 else "".join(
            rng.choice(list("0123456789.-+,NSEW *$!\x7f\x01"), size=int(rng.integers(0, 8))))
    elif r < 0.85 and len(parts) > 1:
        del parts[i]
    else:
        parts.insert(i, str(rng.choice(ODD)))
    try:
        return fmt(",".join(parts))
    except UnicodeEncodeError:
        return ("$" + ",".join(parts) + "*00\r\n").encode("utf-8")


_HEX = frozenset(b"0123456789abcdefABCDEF")


def _is_hex(ck: bytes) -> bool:
    """Two hex digits (a checksum int() can read)."""
    return len(ck) == 2 and all(c in _HEX for c in ck)


def mutate_checksum(rng: np.random.Generator, line: bytes) -> bytes:
    """The checksum in lower case, wrong, or both."""
    star = line.rfind(b"*")
    if star < 0:
        return line
    ck = line[star + 1:star + 3]
    if rng.random() < 0.5:
        ck = b"%02X" % (int(ck, 16) ^ int(rng.integers(1, 256))) if _is_hex(ck) else ck
    if rng.random() < 0.7:
        ck = ck.lower()
    return line[:star + 1] + ck + line[star + 3:]


def mutate_bytes(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 4))):
        if not b:
            break
        i = int(rng.integers(0, len(b)))
        r = rng.random()
        if r < 0.2:
            b[i] ^= 1 << int(rng.integers(0, 8))
        elif r < 0.35:
            b.insert(i, int(rng.integers(0, 256)))
        elif r < 0.5:
            del b[i]
        elif r < 0.6:
            b.insert(i, ord(rng.choice(list("$\r\n*,!"))))
        elif r < 0.7:
            del b[i:i + int(rng.integers(1, 40))]
        elif r < 0.8:
            b[i:i] = bytes(rng.integers(0, 256, int(rng.integers(1, 60)), dtype=np.uint8))
        elif r < 0.85:
            b[i:i] = b"\xb5b\x01\x07" + bytes(20) + b"\xd3\x00\x13" + bytes(19)
        elif r < 0.9:
            b[i:i] = b"$GPGGA," + b"1" * int(rng.integers(240, 300))
        elif r < 0.95:
            b[i:i] = "\u00e9\u0663".encode()
        else:
            b[i] = ord(chr(b[i]).lower()) if b[i] < 128 else b[i]
    return bytes(b)


def stream(rng: np.random.Generator, n_epochs: int) -> list[bytes]:
    """One receiver's output: a list of per-epoch byte strings (some mutated)."""
    utc = (new_gnss.UTC_BASE + datetime.timedelta(seconds=float(rng.choice(
        [0.0, 86390.0 - 14 * 3600, float(rng.uniform(0, 86400))]))))
    mut = float(rng.choice([0.0, 0.0, 0.02, 0.1, 0.3]))
    fieldmut = float(rng.choice([0.0, 0.05, 0.2]))
    extra = float(rng.choice([0.0, 0.2, 0.6]))
    tests = TEST_SENTENCES
    out: list[bytes] = []
    for _ in range(n_epochs):
        r = rng.random()
        step = 0.1 if r < 0.9 else float(rng.choice([0.0, -0.1, -5.0, 0.05, 1.0, -3600.0,
                                                     86400.0, 0.0004]))
        utc = utc + datetime.timedelta(seconds=step)
        args = epoch_args(rng, utc)
        data = new_gnss.nmea_epoch(*args)
        lines = [ln + b"\n" for ln in data.split(b"\n") if ln]
        if rng.random() < extra:
            u = args[0]
            lines += extra_sentences(rng, f"{u:%H%M%S}.{u.microsecond // 10000:02d}",
                                     f"{u:%d%m%y}")
        if rng.random() < 0.05:
            lines.append(tests[int(rng.integers(0, len(tests)))])
        if rng.random() < 0.1:
            rng.shuffle(lines)  # type: ignore[arg-type]
        lines = [mutate_fields(rng, ln) if rng.random() < fieldmut else ln for ln in lines]
        lines = [mutate_checksum(rng, ln) if rng.random() < fieldmut else ln for ln in lines]
        chunk = b"".join(lines)
        if rng.random() < mut:
            chunk = mutate_bytes(rng, chunk)
        if rng.random() < 0.01:
            chunk = bytes(rng.integers(0, 256, 120, dtype=np.uint8)) + b"$GNGGA,bad*00\r\n"
        out.append(chunk)
    return out


def chunked(rng: np.random.Generator, epochs: list[bytes]) -> list[bytes]:
    """The stream as a serial port hands it over: per epoch, or in random pieces."""
    how = rng.random()
    if how < 0.5:
        return epochs
    data = b"".join(epochs)
    out, i = [], 0
    while i < len(data):
        n = int(rng.integers(1, 2 if how < 0.6 else 300))
        out.append(data[i:i + n])
        i += n
    return out


TEST_SENTENCES: list[bytes] = []


def boundary_streams() -> list[list[bytes]]:
    """Lines about MAX_LINE_BYTES long (valid, and with a ``$`` or a CR/LF cut at the
    boundary), whole and cut at each byte."""
    out = []
    for n in range(new_nmea.MAX_LINE_BYTES - 12, new_nmea.MAX_LINE_BYTES + 4):
        head = "GPTXT,01,01,02,"
        body = head + "x" * (n - len(head) - 4)  # "$" body "*HH": n bytes
        line = fmt(body)
        for tail in (b"", b"$", b"\r", b"\n"):
            data = line[:n] + tail + line[n:] + fmt("GPHDT,12.5,T")
            out.append([data])
            out += [[data[:i], data[i:]] for i in range(n - 3, min(n + 4, len(data)))]
    return out


# --------------------------------------------------------------------------- compare


def norm(v: Any) -> Any:
    """A value with the dataclasses of either module made comparable."""
    if dataclasses.is_dataclass(v) and not isinstance(v, type):
        return (type(v).__name__, tuple((k, norm(x)) for k, x in vars(v).items()))
    if isinstance(v, (list, tuple)):
        return type(v)(norm(x) for x in v)
    if isinstance(v, dict):
        return {k: norm(x) for k, x in v.items()}
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    return v


def outcome(fn: Callable[..., Any], *a: Any) -> Any:
    try:
        return ("ok", norm(fn(*a)))
    except Exception as exc:  # (compared, whatever it is)
        return ("raise", type(exc).__name__, getattr(exc, "reason", None), str(exc))


def state(r: Any) -> Any:
    a = {k: norm(v) for k, v in vars(r.assembler).items() if k != "counters"}
    s = {k: norm(v) for k, v in vars(r.splitter).items() if k != "counters"}
    return (norm(r.latest), dict(r.counters), a, s, r.accepted)


class Differ(Exception):
    pass


def check(what: str, old: Any, new: Any) -> None:
    if old != new:
        raise Differ(f"{what}:\n  reference {old!r}\n  new       {new!r}")


def compare_stream(old: types.ModuleType, chunks: list[bytes], keep: bool) -> tuple[int, int]:
    """Feed both readers; returns (lines, bytes)."""
    ro, rn = old.NmeaReader(), new_nmea.NmeaReader()
    if keep:
        ro.accepted, rn.accepted = [], []
    lines = 0
    for k, c in enumerate(chunks):
        t = 1_000_000_000 + k * 100_000_000
        # every third chunk as a bytearray (a reader's own buffer), to each its own
        co, cn = (bytearray(c), bytearray(c)) if k % 3 == 2 else (c, c)
        check(f"feed of chunk {k} {c!r}", norm(ro.feed(co, t)), norm(rn.feed(cn, t)))
        check(f"state after chunk {k} {c!r}", state(ro), state(rn))
    check("finish", norm(ro.finish()), norm(rn.finish()))
    check("state after finish", state(ro), state(rn))
    for ln in new_nmea.LineSplitter().feed(b"".join(chunks)):
        lines += 1
        so, sn = outcome(old.split, ln), outcome(new_nmea.split, ln)
        check(f"split {ln!r}", so, sn)
        for v in (ln, ln.decode("latin-1"), ln + b"\r\n", b" " + ln):
            check(f"split {v!r}", outcome(old.split, v), outcome(new_nmea.split, v))
        if so[0] == "ok":
            check(f"decode {ln!r}", outcome(lambda x: old.decode(old.split(x)), ln),
                  outcome(lambda x: new_nmea.decode(new_nmea.split(x)), ln))
    return lines, sum(len(c) for c in chunks)


@dataclasses.dataclass(frozen=True)
class RecordingPlane(TangentPlane):
    """Keeps every point it converts and its result, as exact floats (hex)."""

    seen: list[tuple[str, ...]] = dataclasses.field(default_factory=list)

    def to_geodetic(self, e: float, n: float, u: float = 0.0) -> tuple[float, float, float]:
        got = super().to_geodetic(e, n, u)
        self.seen.append(tuple(float(v).hex() for v in (e, n, u, *got)))
        return got


def compare_sim(old_gnss: types.ModuleType, seed: int, n: int) -> int:
    """The simulated receiver through faults: the same bytes, epoch by epoch, from the
    same floats."""
    ant = Antenna(x_m=0.4, y_m=-0.2, z_m=2.9)
    rng = np.random.default_rng(seed)
    poses = [(Pose(float(rng.uniform(-50, 50)), float(rng.uniform(-50, 50)),
                   float(rng.uniform(0, 1)), float(rng.uniform(-4, 4)),
                   float(rng.uniform(-0.1, 0.1)), float(rng.uniform(-0.1, 0.1))),
              float(rng.uniform(-3, 3))) for _ in range(n)]
    sims = []
    planes = []
    for mod in (old_gnss, new_gnss):
        plane = RecordingPlane(52.1, 5.2, 10.0)
        planes.append(plane)
        clock = SimClock()
        got: list[bytes] = []
        i = iter(poses)
        s = mod.SimGnss(clock, plane, ant, lambda _t, _i=i: next(_i), seed,
                        dual_antenna=bool(seed % 2))
        s.sink = got.append
        sims.append((s, got, clock))
    for k in range(n - 1):
        for s, _got, clock in sims:
            f = s.fault
            f.quality = [None, None, None, 5, 2, 1, 0, 4][k // 40 % 8]
            f.garbage = k % 97 == 50
            f.silent = k % 89 == 60
            f.jump_m = 0.7 if k % 50 > 45 else 0.0
            f.corrections_lost_ns = clock.now_ns - 2_000_000_000 if k % 60 > 50 else None
            s.link.set_outage(k % 150 > 120, clock.now_ns)
            s._emit(clock.now_ns)
            clock.now_ns += 100_000_000
        (so, go, _), (sn, gn, _) = sims
        check(f"sim epoch {k}", go, gn)
        check(f"sim epoch {k}: the points converted", planes[0].seen, planes[1].seen)
        check(f"sim state {k}", (so.epochs, so.bytes_written, so.last_truth,
                                 {q: [float(v) for v in w] for q, w in so.walk.items()}),
              (sn.epochs, sn.bytes_written, sn.last_truth,
               {q: [float(v) for v in w] for q, w in sn.walk.items()}))
    for s, _got, _clock in sims:
        s.close()
    return n


# --------------------------------------------------------------------------- timing


def sim_epochs(n: int) -> list[tuple[Any, ...]]:
    rng = np.random.default_rng(1)
    return [(new_gnss.UTC_BASE + datetime.timedelta(seconds=i / 10),
             (52.1 + rng.normal() * 1e-4, 5.2 + rng.normal() * 1e-4, 40 + rng.normal()), 4,
             1.5 + rng.normal() * 0.1, float(rng.uniform(0, 360)), 1.0 + 0.1 * (i % 10),
             0.012, False) for i in range(n)]


def timed(fn: Callable[[], Any]) -> float:
    """CPU s of ``fn()``."""
    t = time.process_time()
    fn()
    return time.process_time() - t


def timing(old: types.ModuleType, old_gnss: types.ModuleType, repeat: int) -> None:
    """CPU ms for 500 epochs (50 s simulated at 10 Hz): formatting, parsing, and the
    simulated receiver's whole epoch into the driver's parser; interleaved, medians."""
    args = sim_epochs(500)
    data = [new_gnss.nmea_epoch(*a) for a in args]

    def form(gnss: types.ModuleType) -> Callable[[], float]:
        return lambda: timed(lambda: [gnss.nmea_epoch(*a) for a in args])

    def parse(nmea: types.ModuleType) -> Callable[[], float]:
        def run() -> None:
            r = nmea.NmeaReader()
            for k, d in enumerate(data):
                r.feed(d, k * 100_000_000)
        return lambda: timed(run)

    def emit(gnss: types.ModuleType, nmea: types.ModuleType) -> Callable[[], float]:
        def run() -> float:
            clock = SimClock()
            pose = Pose(3.0, -4.0, 0.1, 0.7, 0.02, -0.01)
            sim = gnss.SimGnss(clock, TangentPlane(52.1, 5.2, 10.0),
                               Antenna(x_m=0.4, y_m=-0.2, z_m=2.9),
                               lambda _t: (pose, 1.5), 3)
            reader = nmea.NmeaReader()
            sim.sink = lambda b: reader.feed(b, clock.now_ns)

            def epochs() -> None:
                for _ in range(500):
                    sim._emit(clock.now_ns)
                    clock.now_ns += 100_000_000
            try:
                return timed(epochs)  # (without the pty's set-up)
            finally:
                sim.close()
        return run

    rows = []
    for label, o, n in (("nmea_epoch x 500", form(old_gnss), form(new_gnss)),
                        ("NmeaReader.feed x 500", parse(old), parse(new_nmea)),
                        ("SimGnss._emit + parse x 500", emit(old_gnss, old),
                         emit(new_gnss, new_nmea))):
        to, tn = [], []
        for _ in range(repeat):  # interleaved: both see the same load
            to.append(o())
            tn.append(n())
        rows.append((label, statistics.median(to) * 1e3, statistics.median(tn) * 1e3))
    print(f"\n{'CPU ms per 50 s simulated':28s} {'reference':>10s} {'now':>8s}")
    for label, a, b in rows:
        print(f"{label:28s} {a:10.2f} {b:8.2f}  ({a / b:.2f}x)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ref", default=REFERENCE_COMMIT, help="the reference commit")
    ap.add_argument("--streams", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--repeat", type=int, default=15, help="timing repeats (0: none)")
    a = ap.parse_args()
    old = load_reference(a.ref, "drivers/nmea.py", "nmea_reference")
    old_gnss = load_reference(a.ref, "drivers/sim/gnss.py", "gnss_reference",
                              {"from drivers.nmea import": "from nmea_reference import"})
    TEST_SENTENCES.extend(test_sentences())
    rng = np.random.default_rng(a.seed)
    n_lines = n_bytes = n_sim = 0
    try:
        for chunks in boundary_streams():
            lines, nb = compare_stream(old, chunks, keep=True)
            n_lines, n_bytes = n_lines + lines, n_bytes + nb
        for k in range(a.streams):
            chunks = chunked(rng, stream(rng, int(rng.integers(1, 60))))
            lines, nb = compare_stream(old, chunks, keep=k % 3 == 0)
            n_lines, n_bytes = n_lines + lines, n_bytes + nb
        for s in range(max(1, a.streams // 100)):
            n_sim += compare_sim(old_gnss, a.seed + s, 400)
    except Differ as exc:
        print(f"DIFFERENT from {a.ref}: {exc}")
        raise SystemExit(1) from None
    print(f"identical to {a.ref}: {a.streams} streams, {n_lines} lines, {n_bytes} bytes "
          f"({len(TEST_SENTENCES)} from the tests), {n_sim} simulated receiver epochs")
    if a.repeat:
        timing(old, old_gnss, a.repeat)


if __name__ == "__main__":
    main()
