"""``rowpilot replay REC.mcap [MORE.mcap ...] [--check]``: the recorded inputs
through the step at the recorded times; ``--check`` compares every output with
the recorded one and exits 1 at the first difference, naming tick and field."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

NAME = "replay"
HELP = "replay a recording through the pipeline (--check: bit-exact against the recording)"


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("recording", nargs="+", help="MCAP files of one session, in order")
    p.add_argument("--check", action="store_true",
                   help="exit 1 at the first output that differs from the recorded one")
    p.add_argument("--kernels", choices=("auto", "numba", "numpy"), default=None,
                   help="perception kernels (default: the recording's)")


def run(args: argparse.Namespace) -> int:
    from pipeline.config.loader import ConfigError
    from pipeline.recording.replay import ReplayError, replay

    paths = [Path(p) for p in args.recording]
    for p in paths:
        if not p.is_file():
            print(f"{p}: no such file", file=sys.stderr)
            return 1
    t0 = time.monotonic()
    try:
        res = replay(paths, check=args.check, kernels=args.kernels)
    except (ReplayError, ConfigError) as exc:
        print(f"cannot replay: {exc}", file=sys.stderr)
        return 1
    wall = time.monotonic() - t0
    if res.truncated:
        print(f"note: read up to the last complete chunk ({res.truncated})", file=sys.stderr)
    if res.mismatch is not None:
        print(f"DIFFERENT at {res.mismatch}")
        return 1
    what = "identical to the recording" if args.check else "replayed"
    print(f"{res.ticks} ticks {what} ({wall:.1f} s)")
    return 0
