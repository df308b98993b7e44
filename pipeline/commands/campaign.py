"""``rowpilot campaign SPEC.yaml``: thousands of randomised closed-loop runs.

Draws every run from the spec (run ``i`` of ``--seed S`` is the same draw
anywhere), runs them on local processes (``--jobs``) or a Ray cluster
(``--ray ADDRESS`` or ``auto``), judges each against the spec's criteria,
records every failure and the worst again, and writes the report to
``--out DIR`` (``report.html`` opens in a browser). Exit 0 when every run
passed, 1 when some failed, 2 on a usage or spec error, 3 when a kept run did
not measure the same when recorded (a reproducibility defect).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path
from typing import Any

NAME = "campaign"
HELP = "randomised closed-loop runs from a spec, failures kept as recordings, a report"
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_IRREPRODUCIBLE = 3


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("spec", help="campaign YAML (config/campaigns/)")
    p.add_argument("--runs", type=int, default=None, help="runs (default: the spec's)")
    p.add_argument("--seed", type=int, default=None, help="campaign seed (default: the spec's)")
    p.add_argument("--jobs", type=int, default=None, help="local processes (default: all cores)")
    p.add_argument("--ray", metavar="ADDRESS", default=None,
                   help="run on a Ray cluster (HOST:PORT, or auto); needs rowpilot[cluster]")
    p.add_argument("--out", required=True, help="folder for the report and kept runs")
    p.add_argument("--only", type=int, action="append", default=None, metavar="I",
                   help="run only run I (repeatable): a failure again, by its index")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")


def run(args: argparse.Namespace) -> int:
    from pipeline.campaign.campaign import run_campaign
    from pipeline.campaign.engine import make_engine
    from pipeline.campaign.progress import Progress
    from pipeline.campaign.report import summary
    from pipeline.campaign.spec import MAX_RUNS, load_campaign
    from pipeline.config.loader import ConfigError

    try:
        camp = load_campaign(Path(args.spec))
    except ConfigError as exc:
        for p in exc.problems:
            print(p, file=sys.stderr)
        return EXIT_USAGE
    runs = args.runs if args.runs is not None else camp.config.runs
    if not 1 <= runs <= MAX_RUNS:
        print(f"--runs must be 1..{MAX_RUNS}", file=sys.stderr)
        return EXIT_USAGE
    if args.seed is not None and not 0 <= args.seed <= 2**62:
        print("--seed must be 0..2**62", file=sys.stderr)
        return EXIT_USAGE
    if args.jobs is not None and args.jobs < 1:
        print("--jobs must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    if args.only and not all(0 <= i < runs for i in args.only):
        print(f"--only: a run index is 0..{runs - 1}", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out)
    if out.exists() and (not out.is_dir() or (any(out.iterdir())
                                              and not (out / "report.json").is_file())):
        print(f"--out {out}: not an empty folder nor a campaign's (no report.json): "
              "refused, so that nothing else is overwritten", file=sys.stderr)
        return EXIT_USAGE
    for old in ("runs", "plots"):  # a previous campaign's kept runs would be mixed in
        if (out / old).is_dir():
            shutil.rmtree(out / old)
    total = len(set(args.only)) if args.only else runs
    prog = Progress(total)
    try:
        engine = make_engine(args.jobs, args.ray, prog.note)
    except (RuntimeError, ConnectionError) as exc:
        print(f"rowpilot campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        res = run_campaign(camp, engine, out, runs, args.seed, prog, prog.note,
                           sorted(set(args.only)) if args.only else None)
    finally:
        engine.close()
    s = summary(res)
    if args.json:
        print(json.dumps(s))
    else:
        lo, hi = s["pass_rate_ci95"]
        print(f"{s['runs']} runs: {s['passed']} passed, {s['failed']} failed; pass rate "
              f"{100 * (s['pass_rate'] or 0):.1f} % (95 % interval {100 * lo:.1f}-"
              f"{100 * hi:.1f} %); {s['kept']} kept; report {out / 'report.html'}")
    if s["irreproducible"]:
        print(f"runs {s['irreproducible']} measured differently when recorded",
              file=sys.stderr)
        return EXIT_IRREPRODUCIBLE
    return EXIT_FAILED if s["failed"] else 0
