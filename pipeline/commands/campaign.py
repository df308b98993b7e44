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
    only = sorted(set(args.only)) if args.only else None
    seed = args.seed if args.seed is not None else camp.config.seed
    why = claim_folder(out, {"spec": str(Path(args.spec).resolve()), "seed": seed,
                             "runs": runs, "only": only})
    if why:
        print(f"--out {out}: {why}", file=sys.stderr)
        return EXIT_USAGE
    total = len(only) if only else runs
    prog = Progress(total)
    try:
        engine = make_engine(args.jobs, args.ray, prog.note)
    except (RuntimeError, ConnectionError) as exc:
        print(f"rowpilot campaign: {exc}", file=sys.stderr)
        return EXIT_USAGE
    try:
        res = run_campaign(camp, engine, out, runs, args.seed, prog, prog.note, only)
    except ConfigError as exc:  # drawn values a scenario refuses: the spec is wrong
        for p in exc.problems:
            print(p, file=sys.stderr)
        return EXIT_USAGE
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
    for p in s["campaign_problems"]:
        print(f"the campaign fails: {p}", file=sys.stderr)
    if s["irreproducible"]:
        print(f"runs {s['irreproducible']} measured differently when recorded",
              file=sys.stderr)
        return EXIT_IRREPRODUCIBLE
    return EXIT_FAILED if s["failed"] or s["campaign_problems"] else 0


#: the file that marks a folder as a campaign's (and which campaign's)
MARKER = ".rowpilot-campaign"


def claim_folder(out: Path, ident: dict[str, Any]) -> str | None:
    """Make ``out`` this campaign's folder, or say why not: it is created when
    absent; an existing one must be empty or marked as the same campaign's (spec,
    seed, runs, --only), whose kept runs and plots are then cleared. Nothing in a
    folder the campaign did not make is deleted or written through a link."""
    if out.is_symlink():
        return "a symbolic link: refused (give the folder itself)"
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        return f"cannot be made: {exc}"
    if not out.is_dir():
        return "not a folder"
    marker = out / MARKER
    entries = [p for p in out.iterdir()]
    if entries:
        if not marker.is_file() or marker.is_symlink():
            return ("not empty, and not a campaign's folder: refused, so that nothing "
                    "else is overwritten")
        try:
            old = json.loads(marker.read_text())
        except (OSError, ValueError):
            return f"its {MARKER} is unreadable: refused"
        if old != ident:
            return (f"holds another campaign ({old.get('spec')}, seed {old.get('seed')}, "
                    f"runs {old.get('runs')}, only {old.get('only')}): give a new folder")
        for name in ("runs", "plots"):
            p = out / name
            if p.is_symlink():
                p.unlink()
            elif p.is_dir():
                shutil.rmtree(p)
    try:
        from pipeline.campaign.report import write_file

        write_file(marker, json.dumps(ident))
    except OSError as exc:
        return f"cannot be written: {exc}"
    return None
