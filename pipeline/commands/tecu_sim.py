"""``rowpilot tecu-sim``: a simulated steer-ready tractor's steering controller
(ISOBUS TECU class 3) as its own process, like ``vcu-sim``.

It claims its address, sends Guidance Machine Info and the tractor's speeds every
100 ms, and follows this host's curvature with its own dead time and rate limit,
in real time (100 Hz, absolute deadlines) on any python-can bus:

    socat pty,raw,echo=0,link=/tmp/canA pty,raw,echo=0,link=/tmp/canB &
    rowpilot tecu-sim --interface slcan --channel /tmp/canB --config MACHINE.yaml &
    rowpilot run --config MACHINE.yaml   # vcu.driver: isobus, vcu.bus slcan on /tmp/canA

With ``--events`` it prints one JSON line per event (started, steering on or off
with the exit reason, fault injected) with the monotonic time.
"""

from __future__ import annotations

import argparse
import bisect
import json
import sys
import threading
import time
from typing import Any

from firmware_bridge import isobus as J

NAME = "tecu-sim"
HELP = "run a simulated ISOBUS steering controller (steer-ready tractor) on a CAN bus"
KINDS = ("override", "release", "disarm", "arm", "switch", "unswitch", "reverse", "forward",
         "exit", "clear", "silent")


def add_parser(sub: Any) -> None:
    from pipeline.commands import add_bus_arguments, add_run_arguments

    p = sub.add_parser(NAME, help=HELP)
    add_bus_arguments(p)
    p.add_argument("--address", type=_address, default=None,
                   help="the controller's address (default: --config's vcu.tecu_address, "
                        "else 0x13)")
    p.add_argument("--tractor-address", type=_address, default=None,
                   help="the source of the simulated speed messages (default: --config's "
                        "vcu.tractor_address, else 0xF0)")
    p.add_argument("--config", help="machine YAML: geometry, end stops and steering speed")
    p.add_argument("--speed", type=float, default=2.0, help="the tractor's speed, m/s")
    p.add_argument("--unarmed", action="store_true",
                   help="start with the operator's auto-steer switch off (arm with 'arm')")
    add_run_arguments(p, "override/release (the operator steers), disarm/arm, "
                         "switch/unswitch (remote engage switch), reverse/forward, exit:N "
                         "(exit reason N), clear, silent (power off), at a time after start",
                      "KIND[:N]@SECONDS")


def _address(text: str) -> int:
    """A J1939 source address a controller may claim: 0..0xFD."""
    try:
        v = int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an address: {text!r}") from None
    if not 0 <= v <= 0xFD:
        raise argparse.ArgumentTypeError(f"address 0x{v:X} outside 0x00..0xFD")
    return v


def parse_fault(spec: str) -> tuple[float, str] | str:
    """``KIND[:N]@SECONDS`` to (seconds, ``KIND[:N]``), or why not (a message)."""
    what, sep, at = spec.rpartition("@")
    if not sep or not what:
        return f"bad --fault {spec!r}: KIND[:N]@SECONDS"
    err = check_kind(what)
    if err:
        return f"bad --fault {spec!r}: {err}"
    try:
        t = float(at)
    except ValueError:
        return f"bad --fault {spec!r}: {at!r} is not a time in seconds"
    if not (t >= 0 and t < float("inf")):
        return f"bad --fault {spec!r}: the time must be >= 0 s"
    return t, what


def check_kind(what: str) -> str:
    """'' when ``KIND[:N]`` is one this simulator applies, else why not."""
    kind, colon, arg = what.partition(":")
    if kind not in KINDS:
        return f"unknown kind {kind!r} (one of {', '.join(KINDS)})"
    if kind == "exit":
        if not arg.isdigit() or not 0 <= int(arg) <= 63:
            return "exit needs a reason code 0..63 (exit:N)"
    elif colon:
        return f"{kind} takes no value"
    return ""


def _apply(tecu: Any, spec: str, speed: float) -> bool:
    """Apply one fault spec (``kind`` or ``kind:N``); False when unknown."""
    kind, _, arg = spec.partition(":")
    if kind not in KINDS:
        return False
    if kind in ("override", "release"):
        tecu.override = kind == "override"
    elif kind in ("disarm", "arm"):
        tecu.armed = kind == "arm"
    elif kind in ("switch", "unswitch"):
        tecu.switch_pressed = kind == "switch"
    elif kind in ("reverse", "forward"):
        tecu.speed_mps = -abs(speed) if kind == "reverse" else abs(speed)
    elif kind == "exit":
        if not arg.isdigit():
            return False
        tecu.forced_exit = int(arg)
    elif kind == "clear":
        tecu.forced_exit = None
    else:
        tecu.power_off()
    return True


def run(args: argparse.Namespace) -> int:
    from drivers.clock import MonotonicClock
    from firmware_bridge.tecu import INNER_LOOP_HZ, SimTecu, TecuParams
    from firmware_bridge.transport import BusPort, open_bus
    from pipeline.commands import read_stdin_into, stop_on_signals
    from pipeline.ratekeeper import RateKeeper

    params = TecuParams()
    address = args.address
    tractor = args.tractor_address
    if args.config:
        from drivers.sim.tecu import tecu_params
        from pipeline.commands import load_machine_or_report

        m = load_machine_or_report(args.config)
        if m is None:
            return 1
        params = tecu_params(m.vehicle)
        from drivers.settings import IsobusVcuSettings

        if isinstance(m.vcu, IsobusVcuSettings):
            address = m.vcu.tecu_address if address is None else address
            tractor = m.vcu.tractor_address if tractor is None else tractor
    address = J.DEFAULT_TECU_ADDRESS if address is None else address
    tractor = J.DEFAULT_TRACTOR_ADDRESS if tractor is None else tractor
    faults: list[tuple[float, str]] = []
    for spec in args.fault:
        got = parse_fault(spec)
        if isinstance(got, str):
            print(f"rowpilot tecu-sim: {got}", file=sys.stderr)
            return 2
        bisect.insort(faults, got)
    clock = MonotonicClock()
    lock = threading.Lock()
    box: dict[str, Any] = {}

    def on_frame(can_id: int, data: bytes, extended: bool) -> None:
        with lock:
            box["tecu"].on_frame(can_id, data, extended, clock.monotonic_ns())

    try:
        bus = open_bus(args.interface, args.channel, args.bitrate)
    except Exception as exc:
        print(f"rowpilot tecu-sim: cannot open {args.interface}:{args.channel}: {exc}",
              file=sys.stderr)
        return 1
    port = BusPort(bus, on_frame)
    tecu = SimTecu(port.send_frame, params, address)
    tecu.tractor_address = tractor
    tecu.armed = not args.unarmed
    tecu.speed_mps = args.speed
    box["tecu"] = tecu

    def event(what: str, **kw: Any) -> None:
        if args.events:
            print(json.dumps({"t_s": clock.monotonic_ns() / 1e9, "event": what, **kw}),
                  flush=True)

    tecu.on_change = lambda state, code: event("state", state=state, exit_code=code)
    stop = stop_on_signals()
    pending: list[str] = []
    if args.stdin:
        read_stdin_into(pending)
    with lock:
        tecu.boot(clock.monotonic_ns())
    event("started", address=address)
    rk = RateKeeper(INNER_LOOP_HZ, clock)
    t0 = time.monotonic()
    while not stop["now"]:
        rk.start_tick()
        el = time.monotonic() - t0
        if args.duration is not None and el > args.duration:
            break
        with lock:
            while pending:
                spec = pending.pop(0)
                err = check_kind(spec)
                if err:
                    event("fault_refused", kind=spec, reason=err)
                elif _apply(tecu, spec, args.speed):
                    event("fault_injected", kind=spec)
            while faults and faults[0][0] <= el:
                spec = faults.pop(0)[1]
                if _apply(tecu, spec, args.speed):  # (checked at the start)
                    event("fault_injected", kind=spec)
            tecu.step(clock.monotonic_ns())
        rk.keep_time()
    event("stopped")
    port.close()
    return 0
