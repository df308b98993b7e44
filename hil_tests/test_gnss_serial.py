"""The production serial GNSS driver through pyserial on a pty (a fake receiver)."""

from __future__ import annotations

import contextlib
import os
import time
from pathlib import Path

from drivers.clock import MonotonicClock
from drivers.gnss_serial import NmeaSerialGnss
from drivers.nmea import format_sentence
from drivers.settings import Antenna, NmeaSerialGnssSettings

from .conftest import shared


class FakeReceiver:
    """A pty pair; the driver opens ``path`` (a symlink, so the port can come back)."""

    def __init__(self, link: Path) -> None:
        self.link = link
        self.master, self.slave = os.openpty()
        self._point()

    def _point(self) -> None:
        tmp = self.link.with_suffix(".new")
        if tmp.exists() or tmp.is_symlink():
            tmp.unlink()
        tmp.symlink_to(os.ttyname(self.slave))
        tmp.replace(self.link)

    def write(self, data: bytes) -> None:
        os.write(self.master, data)

    def vanish(self) -> None:
        os.close(self.master)
        os.close(self.slave)
        self.link.unlink()

    def come_back(self) -> None:
        self.master, self.slave = os.openpty()
        self._point()

    def close(self) -> None:
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)


def settings(port: Path) -> NmeaSerialGnssSettings:
    return NmeaSerialGnssSettings(driver="nmea_serial", port=str(port), baud=115200, rate_hz=10,
                                  max_age_s=0.35, antenna=Antenna(x_m=0, y_m=0, z_m=2.2),
                                  reopen_min_s=0.05, reopen_max_s=0.2)


def gga(t: str, q: int = 4) -> bytes:
    return format_sentence(f"GNGGA,{t},4134.49795459,N,09345.03431408,W,{q},12,0.6,278.161,M,"
                           "-31.442,M,1.0,0133").encode()


def wait_for(pred, timeout: float = 2.0) -> bool:  # type: ignore[no-untyped-def]
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return False


def test_fixes_through_pyserial_with_binary_noise(tmp_path: Path) -> None:
    rx = FakeReceiver(tmp_path / "gps")
    drv = NmeaSerialGnss(settings(tmp_path / "gps"), MonotonicClock())
    drv.open()
    try:
        ubx = bytes([0xB5, 0x62, 0x01, 0x07, 0x5C, 0x00]) + bytes(range(92)) + b"\x24\x0d"
        rx.write(gga("132819.60", 2) + ubx + gga("132819.70", 4)[:20])
        rx.write(gga("132819.70", 4)[20:] + b"$GNGGA,garbage*00\r\n")
        assert wait_for(lambda: drv.latest() is not None and drv.latest().quality == 4)
        fix = drv.latest()
        assert fix is not None and fix.lat_deg is not None
        assert abs(fix.lat_deg - 41.574965910) < 1e-8
        assert drv.counters["rejected:checksum"] >= 1
    finally:
        drv.close()
        rx.close()


def test_a_capture_streamed_like_a_receiver(tmp_path: Path) -> None:
    data = shared("nmea", "gpsd", "ublox-zed-f9p_hpg1.11.log").read_bytes()
    rx = FakeReceiver(tmp_path / "gps")
    drv = NmeaSerialGnss(settings(tmp_path / "gps"), MonotonicClock())
    drv.open()
    try:
        for i in range(0, len(data), 997):
            rx.write(data[i:i + 997])
        assert drv.wait_consumed(len(data), timeout_s=5.0)
        assert drv.counters["fixes"] > 0 and drv.counters["skipped_bytes"] > 0
    finally:
        drv.close()
        rx.close()


def test_port_that_vanishes_is_reopened(tmp_path: Path) -> None:
    rx = FakeReceiver(tmp_path / "gps")
    drv = NmeaSerialGnss(settings(tmp_path / "gps"), MonotonicClock())
    drv.open()
    try:
        rx.write(gga("100000.00") + gga("100000.10"))
        assert wait_for(lambda: drv.latest() is not None)
        rx.vanish()
        assert wait_for(lambda: drv.counters["port_lost"] >= 1)
        time.sleep(0.3)  # a few failed attempts, backing off
        rx.come_back()
        assert wait_for(lambda: drv.reopens >= 1, 3.0)
        rx.write(gga("100005.00") + gga("100005.10"))
        assert wait_for(lambda: (f := drv.latest()) is not None
                        and str(f.time_utc).startswith("10:00:05"))
    finally:
        drv.close()
        rx.close()


def test_open_fails_cleanly(tmp_path: Path) -> None:
    import pytest

    from drivers.errors import DriverConnectError

    drv = NmeaSerialGnss(settings(tmp_path / "nope"), MonotonicClock())
    with pytest.raises(DriverConnectError, match="cannot open"):
        drv.open()
