"""The simulated RTK receiver: NMEA at 10 Hz into a pty that the production
serial driver opens through pyserial.

Sentences are written as pynmeagps (high-precision mode) writes them, an
implementation independent of the parser that reads them (:func:`nmea_epoch`, for
speed; a test holds it to pynmeagps byte for byte). Position: the true antenna phase
centre (the lever arm turned by yaw, roll and pitch), with noise of the fix
quality: white plus a slow random walk for RTK fixed (1-2 cm), decimetres
for float, metres for DGPS and autonomous. Fix quality, correction age,
silence, garbage and position jumps follow the scenario's fault timeline.

Corrections come over a simulated link (:class:`SimCorrectionLink`, an NTRIP
stream at 1 Hz): the receiver holds RTK fixed only while they arrive, and goes
float once their age passes its own timeout (``correction_timeout_s``), as a
receiver does. An ``ntrip_outage`` stops the link; the link reports the state
the production NTRIP client would (:class:`drivers.samples.CorrectionStatus`).
"""

from __future__ import annotations

import contextlib
import datetime
import math
import os
import tty
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from pynmeagps import GET, NMEAMessage

from drivers.geodesy import TangentPlane
from drivers.nmea import checksum, sentence_bytes
from drivers.samples import CorrectionState, CorrectionStatus
from drivers.settings import Antenna
from drivers.sim.clock import SimClock
from drivers.sim.render import Pose

RATE_HZ = 10.0
KNOT_MPS = 1852.0 / 3600.0
UTC_BASE = datetime.datetime(2026, 6, 15, 14, 0, 0, tzinfo=datetime.UTC)
#: horizontal noise sigma (m) and random-walk sigma per quality
NOISE_M = {4: 0.012, 5: 0.15, 2: 0.5, 1: 1.5}
WALK_TAU_S = 20.0


CORRECTION_AGE_BASE_S = 1.0  # the correction age just after a correction arrived
CORRECTION_PERIOD_S = 1.0  # the simulated caster sends one RTCM3 epoch per second
SIM_RTCM_BYTES_PER_S = 620.0  # MSM4 for GPS+GLONASS+Galileo, about 600 B per epoch
LINK_STALL_S = 3.0  # the simulated client calls a silent stream stalled after this
LINK_BACKOFF_S = 6.0  # and is reconnecting (back-off) after this


@dataclass
class SimCorrectionLink:
    """The simulated NTRIP stream to the receiver. ``lost_since_ns``: the stream
    stopped then (an outage); None: corrections arrive every CORRECTION_PERIOD_S."""

    t0_ns: int
    lost_since_ns: int | None = None
    outages: int = 0

    def set_outage(self, on: bool, now_ns: int) -> None:
        if on and self.lost_since_ns is None:
            self.lost_since_ns = now_ns
            self.outages += 1
        elif not on:
            self.lost_since_ns = None

    def last_frame_ns(self, now_ns: int) -> int:
        """When the last correction epoch reached the receiver."""
        period = int(CORRECTION_PERIOD_S * 1e9)
        t = min(now_ns, self.lost_since_ns) if self.lost_since_ns is not None else now_ns
        return self.t0_ns + (t - self.t0_ns) // period * period

    def status(self, now_ns: int) -> CorrectionStatus:
        """What the production client would report at ``now_ns``."""
        last = self.last_frame_ns(now_ns)
        frames = (last - self.t0_ns) // int(CORRECTION_PERIOD_S * 1e9)
        age = (now_ns - last) / 1e9
        if self.lost_since_ns is None:
            return CorrectionStatus(now_ns, CorrectionState.STREAMING, age,
                                    SIM_RTCM_BYTES_PER_S, frames, self.outages)
        silent = (now_ns - self.lost_since_ns) / 1e9
        state = (CorrectionState.STREAMING if silent < LINK_STALL_S else
                 CorrectionState.STALLED if silent < LINK_BACKOFF_S else
                 CorrectionState.BACKOFF)
        return CorrectionStatus(now_ns, state, age, 0.0, frames, self.outages,
                                "simulated outage" if state is not CorrectionState.STREAMING
                                else "")


@dataclass
class GnssFaultState:
    quality: int | None = None  # forced fix quality
    corrections_lost_ns: int | None = None  # corrections stopped then: the age grows
    silent: bool = False
    garbage: bool = False
    jump_m: float = 0.0


class SimGnss:
    """Writes the receiver's output to the master side of a pty.

    ``port``: the slave device the production driver opens.
    ``sync``: called after each write with the total bytes written; the
    simulator uses it to wait until the driver has parsed them (determinism).
    ``sink``: when set, the bytes go to it instead of the pty (the simulator's direct
    link to the driver's parser, faster than real time).
    """

    def __init__(self, clock: SimClock, plane: TangentPlane, antenna: Antenna,
                 pose_at: Callable[[int], tuple[Pose, float]], seed: int,
                 rtk_sigma_m: float = 0.012, dual_antenna: bool = False,
                 speed_at: Callable[[int], float] | None = None,
                 correction_timeout_s: float = 5.0) -> None:
        self.clock = clock
        self.plane = plane
        self.antenna = antenna
        self.pose_at = pose_at
        self.rtk_sigma_m = rtk_sigma_m
        self.dual = dual_antenna
        self.rng = np.random.default_rng(seed + 7919)
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)  # no echo, no CR translation: a serial line
        self.port = os.ttyname(self.slave)
        self.bytes_written = 0
        self.sync: Callable[[int], None] | None = None
        self.sink: Callable[[bytes], None] | None = None
        self.fault = GnssFaultState()
        # the slow error (east, north m), one per fix quality: a receiver that regains
        # its fix is back to centimetres at once, it does not carry the float's decimetres
        self.walk: dict[int, list[float]] = {}
        self.epochs = 0
        self.t0_ns = clock.now_ns
        self.correction_timeout_s = correction_timeout_s
        # the caster's epochs at a phase of their own against the receiver's (a stream
        # of its own: the position noise stays as it was)
        phase_s = float(np.random.default_rng(seed + 104729).uniform(0.0, CORRECTION_PERIOD_S))
        self.link = SimCorrectionLink(clock.now_ns + int(phase_s * 1e9) - int(
            CORRECTION_PERIOD_S * 1e9))
        self.task = clock.every(1.0 / RATE_HZ, self._emit, "gnss", phase_s=0.004)
        self.last_truth: tuple[float, float] | None = None

    def close(self) -> None:
        self.task.active = False
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def antenna_world(self, pose: Pose) -> tuple[float, float, float]:
        """The antenna's phase centre in the world (m): ``pose.rotation() @ lever + pose``."""
        a = self.antenna
        r0, r1, r2 = (pose.rotation() @ np.array([a.x_m, a.y_m, a.z_m])).tolist()
        # (the sum element by element as numpy's would be: each an IEEE addition)
        return float(pose.x + r0), float(pose.y + r1), float(pose.z + r2)

    def _emit(self, now_ns: int) -> None:
        f = self.fault
        if f.silent:
            return
        if f.garbage:
            self._write(bytes(self.rng.integers(0, 256, 120, dtype=np.uint8))
                        + b"$GNGGA,bad*00\r\n")
            return
        pose, speed = self.pose_at(now_ns)
        x, y, z = self.antenna_world(pose)
        self.last_truth = (x, y)
        age = CORRECTION_AGE_BASE_S + 0.1 * (self.epochs % 10)  # a correction every second
        if f.corrections_lost_ns is not None:  # the receiver keeps its fix on old ones
            age = CORRECTION_AGE_BASE_S + (now_ns - f.corrections_lost_ns) / 1e9
        lost = self.link.lost_since_ns
        if lost is not None:  # no corrections arrive: the age grows, and past the
            age = (now_ns - self.link.last_frame_ns(now_ns)) / 1e9  # timeout: float
        q = f.quality if f.quality is not None else (
            5 if lost is not None and age > self.correction_timeout_s else 4)
        if q == 0:
            self._write(self._sentences(now_ns, None, 0, 0.0, 0.0, 99.0))
            return
        sigma = self.rtk_sigma_m if q == 4 else NOISE_M.get(q, 1.5)
        dt = 1.0 / RATE_HZ
        # the noise's draws in one call (a Generator's array of n is its n draws one by
        # one), worked on as Python floats: each operation the one numpy's element-wise
        # ufuncs would do on float64, in the same order, so the same bits
        g0, g1, g2, g3, g4 = self.rng.standard_normal(5).tolist()
        walk = self.walk.setdefault(q, [0.0, 0.0])
        step = math.sqrt(2 * dt / WALK_TAU_S)
        w0, w1 = walk
        w0 += -w0 * dt / WALK_TAU_S + g0 * sigma * step
        w1 += -w1 * dt / WALK_TAU_S + g1 * sigma * step
        walk[0], walk[1] = w0, w1
        e = x + (g2 * sigma * 0.7 + w0 * 0.7) + f.jump_m
        nn = y + (g3 * sigma * 0.7 + w1 * 0.7)
        up = z + g4 * sigma * 2
        lat, lon, h = self.plane.to_geodetic(e, nn, up)
        self._write(self._sentences(now_ns, (lat, lon, h), q, speed, pose.yaw, age, sigma,
                                    pose.roll))

    def _sentences(self, now_ns: int, pos: tuple[float, float, float] | None, q: int,
                   speed: float, yaw: float, age: float, sigma: float = 1.0,
                   roll: float = 0.0) -> bytes:
        self.epochs += 1
        utc = UTC_BASE + datetime.timedelta(seconds=(now_ns - self.t0_ns) / 1e9)
        heading = (90.0 - math.degrees(yaw)) % 360.0
        out = nmea_epoch(utc, pos, q, speed, heading, age, sigma, self.dual)
        if self.dual and pos is not None:
            # an antenna pair across the cab: Trimble's AVR with the roll (right side
            # down positive, as the machine files read it), 0.05 deg of noise
            r = math.degrees(roll) + 0.05 * float(self.rng.standard_normal())
            body = (f"PTNL,AVR,{utc:%H%M%S}.{utc.microsecond // 10000:02d},"
                    f"{heading:+.4f},Yaw,,,{r:+.4f},Roll,1.500,{3 if q == 4 else 2},1.2,18")
            out += f"${body}*{checksum(body):02X}\r\n".encode("ascii")
        return out

    def _write(self, data: bytes) -> None:
        if self.sink is not None:
            self.bytes_written += len(data)
            self.sink(data)
            return
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]
        self.bytes_written += len(data)
        if self.sync is not None:
            self.sync(self.bytes_written)


def _dmm(deg: float, width: int) -> str:
    """|deg| as NMEA (d)ddmm.mmmmmmm, zero-padded to ``width`` (pynmeagps' high
    precision mode: 7 decimals of minutes)."""
    d, minutes = divmod(abs(deg) * 60, 60)
    return f"{int(d * 100) + minutes:.7f}".zfill(width)


def _hhmmss(t: datetime.time | datetime.datetime) -> str:
    """hhmmss.ss, the hundredths truncated (as pynmeagps writes them)."""
    return f"{t.hour:02d}{t.minute:02d}{t.second:02d}.{t.microsecond // 10000:02d}"


_nmea = sentence_bytes
#: GGA quality to the RMC/VTG mode indicator
MODE_OF_QUALITY = {4: "R", 5: "F", 2: "D", 1: "A"}


def nmea_epoch(utc: datetime.datetime, pos: tuple[float, float, float] | None, q: int,
               speed_mps: float, heading_deg: float, age_s: float, sigma_m: float,
               dual: bool) -> bytes:
    """The receiver's sentences of one epoch (talker GN): GGA, RMC, VTG, GST and, with
    ``dual``, HDT; only a GGA with quality 0 when ``pos`` (lat, lon deg, height m) is
    None. Course and speed over ground follow the motion (reversing: the heading's
    opposite, the speed positive). Written here, not by pynmeagps, for speed: the
    same bytes (``hil_tests/test_sim_gnss.py`` holds it to :func:`nmea_epoch_pynmeagps`).
    """
    t = _hhmmss(utc)
    if pos is None:
        return _nmea(f"GNGGA,{t},,N,,E,0,0,0.0,0.0,,0.0,,0.0,0")
    course = heading_deg if speed_mps >= 0 else (heading_deg + 180.0) % 360.0
    speed = abs(speed_mps)
    lat, lon, h = pos
    la = f"{_dmm(lat, 12)},{'S' if lat < 0 else 'N'}"
    lo = f"{_dmm(lon, 13)},{'W' if lon < 0 else 'E'}"
    mode = MODE_OF_QUALITY.get(q, "A")
    # a value written more than once is written to a string once (str() of a float is
    # what an f-string field without a format spec gives)
    kn = str(round(speed / KNOT_MPS, 3))
    cog = str(round(course, 2))
    sg = str(round(sigma_m, 4))
    out = (_nmea(f"GNGGA,{t},{la},{lo},{q},18,0.6,{round(h, 3)},M,-31.4,M,{round(age_s, 1)},133")
           + _nmea(f"GNRMC,{t},A,{la},{lo},{kn},{cog},"
                   f"{utc.day:02d}{utc.month:02d}{utc.year % 100:02d},0.0,,{mode},V")
           + _nmea(f"GNVTG,{cog},T,0.0,,{kn},N,{round(speed * 3.6, 3)},K,{mode}")
           + _nmea(f"GNGST,{t},{round(sigma_m * 1.4, 4)},{sg},{sg},0.0,{sg},{sg},"
                   f"{round(2 * sigma_m, 4)}"))
    if dual:
        out += _nmea(f"GNHDT,{round(heading_deg, 2)},T")
    return out


def nmea_epoch_pynmeagps(utc: datetime.datetime, pos: tuple[float, float, float] | None,
                         q: int, speed_mps: float, heading_deg: float, age_s: float,
                         sigma_m: float, dual: bool) -> bytes:
    """:func:`nmea_epoch` by pynmeagps (high-precision mode): the reference, an
    implementation independent of the parser that reads the sentences."""
    t = utc.time()
    talker = "GN"
    if pos is None:
        gga = NMEAMessage(talker, "GGA", GET, time=t, quality=0, numSV=0)
        return bytes(gga.serialize())
    course = heading_deg if speed_mps >= 0 else (heading_deg + 180.0) % 360.0
    speed = abs(speed_mps)
    lat, lon, h = pos
    kw = {"hpnmeamode": True}
    mode = MODE_OF_QUALITY.get(q, "A")
    msgs = [
        NMEAMessage(talker, "GGA", GET, time=t, lat=lat, NS="N" if lat >= 0 else "S",
                    lon=lon, EW="E" if lon >= 0 else "W", quality=q, numSV=18,
                    HDOP=0.6, alt=round(h, 3), altUnit="M", sep=-31.4, sepUnit="M",
                    diffAge=round(age_s, 1), diffStation=133, **kw),
        NMEAMessage(talker, "RMC", GET, time=t, status="A", lat=lat,
                    NS="N" if lat >= 0 else "S", lon=lon, EW="E" if lon >= 0 else "W",
                    spd=round(speed / KNOT_MPS, 3), cog=round(course, 2),
                    date=utc.date(), posMode=mode, navStatus="V", **kw),
        NMEAMessage(talker, "VTG", GET, cogt=round(course, 2), cogtUnit="T",
                    sogn=round(speed / KNOT_MPS, 3), sognUnit="N",
                    sogk=round(speed * 3.6, 3), sogkUnit="K", posMode=mode),
        NMEAMessage(talker, "GST", GET, time=t, rangeRms=round(sigma_m * 1.4, 4),
                    stdMajor=round(sigma_m, 4), stdMinor=round(sigma_m, 4), orient=0.0,
                    stdLat=round(sigma_m, 4), stdLong=round(sigma_m, 4),
                    stdAlt=round(2 * sigma_m, 4)),
    ]
    if dual:
        msgs.append(NMEAMessage(talker, "HDT", GET, headingT=round(heading_deg, 2),
                                headingTu="T"))
    return b"".join(bytes(m.serialize()) for m in msgs)
