"""``rowpilot fault-table``: issue 6's fault table measured on the simulated field.

Every case of :mod:`pipeline.simulation.faulttable` at every seed, spread over
processes; prints one Markdown table (reaction, reaction time min / median /
max from the fault's onset, deadline, seeds passed) and exits 1 if any run
failed its row.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

NAME = "fault-table"
HELP = "inject every fault of the safety table into closed-loop runs and time the reactions"


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("--seeds", type=int, default=20, help="seeds 1..N (default 20)")
    p.add_argument("--jobs", type=int, default=None, help="processes (default: all cores)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on a Ray cluster (HOST:PORT, or auto); needs rowpilot[cluster]")
    p.add_argument("--case", action="append", default=[], metavar="NAME",
                   help="only the cases whose name or row contains NAME")
    p.add_argument("--json", action="store_true", help="one JSON object per run, no table")


def run(args: argparse.Namespace) -> int:
    from pipeline.simulation import faulttable as ft

    if args.seeds < 1:
        print("--seeds must be at least 1", file=sys.stderr)
        return 2
    idx = [i for i, c in enumerate(ft.CASES)
           if not args.case or any(n in c.name or n in c.row for n in args.case)]
    if not idx:
        print("no case matches", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    try:
        outs = ft.sweep(range(1, args.seeds + 1), idx, args.jobs, args.ray)
    except (RuntimeError, ConnectionError) as exc:  # --ray: no cluster, or none usable
        print(f"rowpilot fault-table: {exc}", file=sys.stderr)
        return 2
    bad = [o for o in outs if o.problem is not None]
    if args.json:
        for o in outs:
            print(json.dumps({"row": o.case.row, "case": o.case.name, "seed": o.seed,
                              "reaction": o.reaction, "reaction_s": o.reaction_s,
                              "problem": o.problem, "detail": o.detail}))
    else:
        print(ft.table(outs))
        print(f"\n{len(outs)} runs, {len(bad)} failed, {time.monotonic() - t0:.0f} s")
        for o in bad:
            print(f"  FAIL {o.case.name} seed {o.seed}: {o.problem}")
    return 1 if bad else 0
