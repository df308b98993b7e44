"""``rowpilot sim``: one closed-loop run on the simulated field.

On a terminal it shows a progress bar, then a table; ``--json`` prints
exactly one JSON object; ``--png`` draws the path and rows from above and the
lateral error against distance (like 001's Fig. 10 and 11).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

NAME = "sim"
HELP = "run a scenario on the simulated field (closed loop, faster than real time)"


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("--scenario", required=True, help="scenario YAML (config/scenarios/)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (dotted), machine.KEY for the machine file")
    p.add_argument("--json", action="store_true", help="print exactly one JSON object")
    p.add_argument("--png", metavar="OUT.png", help="draw the run")
    p.add_argument("--kernels", choices=("auto", "numba", "numpy"), default="auto")
    p.add_argument("--record", metavar="OUT.mcap",
                   help="record every tick (replay it: rowpilot replay OUT.mcap --check)")


def _bar(frac: float, width: int = 40) -> str:
    n = int(max(0.0, min(1.0, frac)) * width)
    return "[" + "#" * n + "." * (width - n) + f"] {frac * 100:5.1f} %"


def table(res: dict[str, Any]) -> str:
    rows = [("RMS lateral error", "rms_m", "m"), ("mean", "mean_m", "m"), ("std", "std_m", "m"),
            ("95th percentile |error|", "p95_abs_m", "m"), ("max |error|", "max_abs_m", "m"),
            ("plants run over", "plants_run_over", ""),
            ("min row clearance", "min_row_clearance_m", "m"),
            ("vision availability", "vision_availability", ""),
            ("disengagements", "disengagements", ""), ("simulated", "sim_s", "s"),
            ("wall clock", "wall_s", "s"), ("faster than real time", "realtime_factor", "x")]
    out = []
    for label, key, unit in rows:
        v = res.get(key)
        txt = "-" if v is None else (f"{v:.4f}" if isinstance(v, float) else str(v))
        out.append(f"  {label:26} {txt:>10} {unit}")
    if "mode_share" in res:
        share = ", ".join(f"{k} {v * 100:.1f} %" for k, v in res["mode_share"].items())
        out.append(f"  {'mode share':26} {share}")
    for r in res.get("reaction_times_s") or []:
        t = "-" if r["reaction_s"] is None else f"{r['reaction_s']:.3f}"
        out.append(f"  reaction {r['kind']:17} {t:>10} s ({r['reaction']})")
    return "\n".join(out)


def run(args: argparse.Namespace) -> int:
    from pipeline.config.loader import ConfigError
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import SimRun

    try:
        scen = load_scenario(Path(args.scenario), args.set)
    except ConfigError as exc:
        for p in exc.problems:
            print(p, file=sys.stderr)
        return 1
    run_ = SimRun(scen, kernels=args.kernels,
                  record=Path(args.record) if args.record else None)
    tty = sys.stderr.isatty() and not args.json
    if tty:
        run_.progress = lambda f: print("\r" + _bar(f), end="", file=sys.stderr, flush=True)
    res = run_.run()
    if tty:
        print("\r" + _bar(1.0), file=sys.stderr)
    if args.png:
        from pipeline.simulation.plot import draw_run

        draw_run(Path(args.png), run_, res)
    if args.json:
        print(json.dumps(res))
    else:
        print(f"{scen.config.description or args.scenario}")
        print(table(res))
        if args.png:
            print(f"  picture: {args.png}")
    return 0
