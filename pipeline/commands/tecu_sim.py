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

NAME = "tecu-sim"
HELP = "run a simulated ISOBUS steering controller (steer-ready tractor) on a CAN bus"
KINDS = ("override", "release", "disarm", "arm", "switch", "unswitch", "reverse", "forward",
         "exit", "clear", "silent")


def add_parser(sub: Any) -> None:
    from pipeline.commands import add_bus_arguments, add_run_arguments

    p = sub.add_parser(NAME, help=HELP)
    add_bus_arguments(p)
    p.add_argument("--address", type=lambda s: int(s, 0), default=0x13)
    p.add_argument("--tractor-address", type=lambda s: int(s, 0), default=0xF0,
                   help="the source of the simulated speed messages")
    p.add_argument("--config", help="machine YAML: geometry, end stops and steering speed")
    p.add_argument("--speed", type=float, default=2.0, help="the tractor's speed, m/s")
    p.add_argument("--unarmed", action="store_true",
                   help="start with the operator's auto-steer switch off (arm with 'arm')")
    add_run_arguments(p, "override/release (the operator steers), disarm/arm, "
                         "switch/unswitch (remote engage switch), reverse/forward, exit:N "
                         "(exit reason N), clear, silent (power off), at a time after start",
                      "KIND[:N]@SECONDS")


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
    if args.config:
        from drivers.sim.tecu import tecu_params
        from pipeline.commands import load_machine_or_report

        m = load_machine_or_report(args.config)
        if m is None:
            return 1
        params = tecu_params(m.vehicle)
    faults: list[tuple[float, str]] = []
    for spec in args.fault:
        kind, _, at = spec.rpartition("@")
        if not kind or not at or kind.partition(":")[0] not in KINDS:
            print(f"rowpilot tecu-sim: bad --fault {spec!r}", file=sys.stderr)
            return 2
        bisect.insort(faults, (float(at), kind))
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
    tecu = SimTecu(port.send_frame, params, args.address)
    tecu.tractor_address = args.tractor_address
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
    event("started", address=args.address)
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
                if _apply(tecu, spec, args.speed):
                    event("fault_injected", kind=spec)
            while faults and faults[0][0] <= el:
                spec = faults.pop(0)[1]
                _apply(tecu, spec, args.speed)
                event("fault_injected", kind=spec)
            tecu.step(clock.monotonic_ns())
        rk.keep_time()
    event("stopped")
    port.close()
    return 0
