"""``rowpilot gnss``: a capture or a live receiver through the daemon's NMEA reader."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

NAME = "gnss"
HELP = "decode NMEA from a capture (--replay) or a live receiver (--port)"
REPLAY_CHUNK_BYTES = 200  # a capture is fed in serial-sized chunks


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--replay", metavar="FILE.log", help="a capture (NMEA, binary allowed)")
    src.add_argument("--port", metavar="DEV", help="a serial receiver, e.g. /dev/ttyACM0")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--duration", type=float, help="with --port: stop after this many seconds")
    p.add_argument("--json", action="store_true", help="one JSON line per fix, then a summary")


def fix_record(f: Any) -> dict[str, Any]:
    t = f.time_utc
    return {"time_utc": t, "lat_deg": f.lat_deg, "lon_deg": f.lon_deg, "alt_m": f.alt_m,
            "quality": f.quality, "speed_mps": f.speed_mps, "course_deg": f.course_deg,
            "heading_deg": f.heading_deg, "age_s": f.age_s}


def summary(counters: Any) -> dict[str, Any]:
    rejected = {k.split(":", 1)[1]: v for k, v in sorted(counters.items())
                if k.startswith("rejected:")}
    return {"sentences": counters.get("sentences", 0), "fixes": counters.get("fixes", 0),
            "ignored": counters.get("ignored", 0),
            "skipped_bytes": counters.get("skipped_bytes", 0), "rejected": rejected}


def _emit(fixes: list[Any], as_json: bool) -> None:
    for f in fixes:
        rec = fix_record(f)
        if as_json:
            print(json.dumps(rec))
        else:
            print(" ".join(f"{k}={v}" for k, v in rec.items()))


def run(args: argparse.Namespace) -> int:
    from drivers.clock import MonotonicClock
    from drivers.errors import DriverConnectError
    from drivers.gnss_serial import NmeaSerialGnss
    from drivers.settings import Antenna, NmeaSerialGnssSettings

    settings = NmeaSerialGnssSettings(driver="nmea_serial", port=args.port or "replay",
                                      baud=args.baud, rate_hz=10, max_age_s=1.0,
                                      antenna=Antenna(x_m=0, y_m=0, z_m=0))
    drv = NmeaSerialGnss(settings, MonotonicClock())
    if args.replay:
        try:
            data = Path(args.replay).read_bytes()
        except OSError as exc:
            print(f"rowpilot gnss: {exc}", file=sys.stderr)
            return 1
        for i in range(0, len(data), REPLAY_CHUNK_BYTES):
            drv.feed(data[i:i + REPLAY_CHUNK_BYTES], drv.clock.monotonic_ns())
            _emit(drv.completed, args.json)
            drv.completed.clear()
        _emit(drv.reader.finish(), args.json)
    else:
        try:
            drv.open()
        except DriverConnectError as exc:
            print(f"rowpilot gnss: {exc}", file=sys.stderr)
            return 1
        stop = {"now": False}
        signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
        signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
        end = None if args.duration is None else time.monotonic() + args.duration
        try:
            while not stop["now"] and (end is None or time.monotonic() < end):
                time.sleep(0.05)
                with drv._lock:
                    done, drv.completed = drv.completed, []
                _emit(done, args.json)
        finally:
            drv.close()
    s = summary(drv.reader.counters)
    print(json.dumps(s) if args.json else f"summary: {s}")
    return 0
