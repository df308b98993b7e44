"""``rowpilot gnss``: a capture or a live receiver through the daemon's NMEA reader,
or an NTRIP caster (``--ntrip``: its source table, or a mountpoint's RTCM3 to a
file or a serial port) through the daemon's NTRIP client."""

from __future__ import annotations

import argparse
import json
import signal
import sys
import time
from pathlib import Path
from typing import Any

NAME = "gnss"
HELP = ("decode NMEA from a capture (--replay) or a live receiver (--port); "
        "list or stream an NTRIP caster (--ntrip)")
REPLAY_CHUNK_BYTES = 200  # a capture is fed in serial-sized chunks
PROGRESS_EVERY_S = 1.0  # --ntrip streaming prints a progress line this often
CLI_GGA_INTERVAL_S = 10.0  # --gga is uploaded this often unless gnss.ntrip says
#: exit codes of --ntrip beyond 0 (done) and 2 (usage, bad settings)
EXIT_REFUSED, EXIT_NO_MOUNTPOINT, EXIT_UNREACHABLE = 3, 4, 5


def _tcp_port(text: str) -> int:
    try:
        port = int(text, 10)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a TCP port (1-65535)")
    return port


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--replay", metavar="FILE.log", help="a capture (NMEA, binary allowed)")
    src.add_argument("--port", metavar="DEV", help="a serial receiver, e.g. /dev/ttyACM0")
    src.add_argument("--ntrip", action="store_true",
                     help="an NTRIP caster: --sourcetable, or --mountpoint with --out/--out-port")
    n = p.add_argument_group("--ntrip", "caster settings: flags, else --config's gnss.ntrip")
    n.add_argument("--config", metavar="MACHINE.yaml", help="take gnss.ntrip from this file")
    n.add_argument("--caster", metavar="HOST", help="caster host")
    n.add_argument("--caster-port", type=_tcp_port, metavar="N", help="caster port (2101)")
    n.add_argument("--user", help="NTRIP user")
    n.add_argument("--password-file", metavar="FILE", help="the password (mode 0600)")
    n.add_argument("--ntrip-version", type=int, choices=(1, 2), help="NTRIP version (2)")
    n.add_argument("--tls", choices=("auto", "on", "off"), help="TLS (auto: on port 443)")
    n.add_argument("--sourcetable", action="store_true", help="list the caster's streams")
    n.add_argument("--mountpoint", metavar="M", help="stream this mountpoint")
    n.add_argument("--gga", metavar="SENTENCE", help="a GGA sentence to upload (VRS)")
    out = n.add_mutually_exclusive_group()
    out.add_argument("--out", metavar="FILE", help="write the RTCM3 frames to this file")
    out.add_argument("--out-port", metavar="DEV", help="write the RTCM3 frames to a serial port")
    p.add_argument("--baud", type=int, default=115200)
    p.add_argument("--duration", type=float,
                   help="with --port or --ntrip: stop after this many seconds")
    p.add_argument("--json", action="store_true", help="one JSON line per fix, then a summary")


def fix_record(f: Any) -> dict[str, Any]:
    t = f.time_utc
    return {"time_utc": t, "lat_deg": f.lat_deg, "lon_deg": f.lon_deg, "alt_m": f.alt_m,
            "quality": f.quality, "speed_mps": f.speed_mps, "course_deg": f.course_deg,
            "heading_deg": f.heading_deg, "age_s": f.age_s}


def summary(counters: Any) -> dict[str, Any]:
    rejected = {k.split(":", 1)[1]: v for k, v in sorted(counters.items())
                if k.startswith("rejected:")}
    def group(prefix: str) -> dict[str, int]:
        return {k.split(":", 1)[1]: v for k, v in sorted(counters.items())
                if k.startswith(prefix + ":")}

    return {"sentences": counters.get("sentences", 0), "fixes": counters.get("fixes", 0),
            "ignored": counters.get("ignored", 0),
            "skipped_bytes": counters.get("skipped_bytes", 0), "rejected": rejected,
            # why epochs had no fix: the receiver said so, or its sentences disagreed
            "no_fix": group("nofix"), "disagree": group("disagree"),
            "epoch_resync": counters.get("epoch_resync", 0)}


def _emit(fixes: list[Any], as_json: bool) -> None:
    for f in fixes:
        rec = fix_record(f)
        if as_json:
            print(json.dumps(rec))
        else:
            print(" ".join(f"{k}={v}" for k, v in rec.items()))


def run(args: argparse.Namespace) -> int:
    if args.ntrip:
        return run_ntrip(args)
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


# --------------------------------------------------------------------------- --ntrip


def _ntrip_settings(args: argparse.Namespace) -> Any:
    """gnss.ntrip of --config with the flags over it, or the flags alone.

    :raises ValueError: with what is missing or wrong.
    """
    import dataclasses

    from drivers.settings import NtripSettings

    flags = {"host": args.caster, "port": args.caster_port, "user": args.user,
             "password_file": Path(args.password_file) if args.password_file else None,
             "version": args.ntrip_version, "tls": args.tls, "mountpoint": args.mountpoint}
    given = {k: v for k, v in flags.items() if v is not None}
    if args.config:
        from pipeline.config.machine import load_machine

        gnss = load_machine(Path(args.config)).gnss
        base = getattr(gnss, "ntrip", None)
        if base is None:
            raise ValueError(f"{args.config}: gnss.ntrip is not set")
        s = dataclasses.replace(base, **given)
    else:
        missing = [f"--{k.replace('_', '-')}" for k in ("caster", "user", "password_file")
                   if getattr(args, k) is None]
        if missing:
            raise ValueError(f"--ntrip needs {', '.join(missing)} (or --config MACHINE.yaml)")
        given.setdefault("mountpoint", "-")  # --sourcetable needs none
        s = NtripSettings(connect_timeout_s=5.0, **given)
    problems = [f"{k}: {m}" for k, m in s.check()]
    if problems:
        raise ValueError("; ".join(problems))
    return s


def _print_sourcetable(entries: list[Any], as_json: bool) -> None:
    if as_json:
        for e in entries:
            print(json.dumps(e.record()))
        return
    cols = ("mountpoint", "format", "nav_system", "lat_deg", "lon_deg", "nmea",
            "authentication", "network")
    rows = [[("-" if v is None else str(v)) for v in (getattr(e, c) for c in cols)]
            for e in entries]
    head = ["mountpoint", "format", "nav system", "lat", "lon", "nmea", "auth", "network"]
    widths = [max(len(r[i]) for r in [head, *rows]) for i in range(len(head))]
    for r in [head, *rows]:
        print("  ".join(v.ljust(w) for v, w in zip(r, widths, strict=True)).rstrip())


def run_ntrip(args: argparse.Namespace) -> int:
    from drivers import ntrip
    from pipeline.config.loader import ConfigError

    try:
        s = _ntrip_settings(args)
        secret = ntrip.read_password_file(s.password_file)
    except (ValueError, ConfigError, ntrip.PasswordFileError) as exc:
        print(f"rowpilot gnss --ntrip: {exc}", file=sys.stderr)
        return 2
    if args.sourcetable:
        try:
            entries = ntrip.fetch_sourcetable(s, secret)
        except (ntrip.Refused, OSError, ValueError) as exc:  # ProtocolError is a ValueError
            print(f"rowpilot gnss --ntrip: {ntrip.scrub(str(exc), s.user, secret)}",
                  file=sys.stderr)
            return EXIT_REFUSED if isinstance(exc, ntrip.Refused) else EXIT_UNREACHABLE
        _print_sourcetable(entries, args.json)
        return 0
    if not args.mountpoint and not args.config:
        print("rowpilot gnss --ntrip: give --sourcetable, or --mountpoint M with --out FILE "
              "or --out-port DEV", file=sys.stderr)
        return 2
    if not (args.out or args.out_port):
        print("rowpilot gnss --ntrip: --mountpoint needs --out FILE or --out-port DEV",
              file=sys.stderr)
        return 2
    if args.gga is not None and not (args.gga.isascii() and args.gga.isprintable()):
        print("rowpilot gnss --ntrip: --gga must be an NMEA sentence of printable ASCII "
              "characters", file=sys.stderr)
        return 2
    return _stream(args, s, secret)


def _stream(args: argparse.Namespace, s: Any, secret: Any) -> int:
    from drivers import ntrip
    from drivers.clock import MonotonicClock
    from drivers.samples import CorrectionState

    try:
        if args.out:
            out: Any = open(args.out, "wb")  # noqa: SIM115 - closed in the finally below
        else:
            import serial

            out = serial.Serial(args.out_port, args.baud, write_timeout=0.5)
    except OSError as exc:
        print(f"rowpilot gnss --ntrip: {exc}", file=sys.stderr)
        return 1

    def sink(frame: bytes) -> None:
        out.write(frame)
        out.flush()

    import dataclasses

    gga = args.gga.encode("ascii") if args.gga else None
    if gga is None and s.gga_interval_s > 0:
        print("rowpilot gnss --ntrip: no --gga: the GGA upload is off (a VRS mountpoint "
              "may send nothing without one)", file=sys.stderr)
        s = dataclasses.replace(s, gga_interval_s=0.0)
    elif gga is not None and s.gga_interval_s == 0:
        s = dataclasses.replace(s, gga_interval_s=CLI_GGA_INTERVAL_S)
    client = ntrip.NtripClient(s, MonotonicClock(), sink, lambda: gga, password=secret)
    stop = {"now": False}
    signal.signal(signal.SIGINT, lambda *_: stop.update(now=True))
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    end = None if args.duration is None else time.monotonic() + args.duration
    rc = 0
    next_print = time.monotonic() + PROGRESS_EVERY_S
    client.start()
    try:
        while not stop["now"] and (end is None or time.monotonic() < end):
            time.sleep(0.05)
            st = client.status()
            if st.state is CorrectionState.REFUSED:  # the client's messages are scrubbed
                print(f"rowpilot gnss --ntrip: {st.message}", file=sys.stderr)
                rc = (EXIT_NO_MOUNTPOINT if client.refusal is ntrip.Verdict.NO_MOUNTPOINT
                      else EXIT_REFUSED)
                break
            if st.state is CorrectionState.BACKOFF and client.counters()["accepted"] == 0:
                print(f"rowpilot gnss --ntrip: {st.message.split('; reconnecting')[0]}",
                      file=sys.stderr)
                rc = EXIT_UNREACHABLE
                break
            if time.monotonic() >= next_print:
                next_print += PROGRESS_EVERY_S
                _progress(st, client, args.json)
    finally:
        client.stop()
        out.close()
    if rc == 0:
        _progress(client.status(), client, args.json)
    return rc


def _progress(st: Any, client: Any, as_json: bool) -> None:
    types = dict(sorted(client.frame_types().items()))
    c = client.counters()
    if as_json:
        print(json.dumps({"state": st.state.value, "bytes_per_s": round(st.bytes_per_s, 1),
                          "frames": st.frames, "age_s": st.age_s, "reconnects": st.reconnects,
                          "dropped_bytes": c["dropped_bytes"],
                          "frames_by_type": {str(k): v for k, v in types.items()}}))
    else:
        by_type = " ".join(f"{k}:{v}" for k, v in types.items()) or "-"
        print(f"{st.state.value} {st.bytes_per_s:.0f} B/s, {st.frames} frames ({by_type}), "
              f"{c['dropped_bytes']} bytes dropped, {st.reconnects} reconnects", flush=True)
