"""Mutation testing of the safety-critical modules (``make mutation``).

Each module of ``bench/mutation.toml`` is mutated by mutmut in a scratch copy of the
working tree (``.cache/mutation/<module>/``, the tracked files as they are on disk),
and every mutant runs against the fast tests mapped to that module. The committed
recording's bit-exact replay is in no list (it kills everything and explains
nothing). Prints, per module: mutants, killed, survived (a mutant no mapped test
even reaches counts as survived), timeouts, equivalent (declared in the TOML with
the reason) and the score = (killed + timeouts) / (mutants - equivalent); then every
survivor with file, line and the changed line.

    python bench/mutation.py                      # all modules, all cores
    python bench/mutation.py --module pipeline/safety.py --jobs 2
    python bench/mutation.py --write-sample 4     # after a full run: CI's sample
    python bench/mutation.py --sample             # CI: the sample must all die

``--sample`` runs the fixed sample of ``bench/mutation-sample.toml`` (mutants that
the full run saw killed, matched by their changed line rather than mutmut's number,
so edits elsewhere do not move them) in one scratch copy, and exits 1 if any of
them survives or no longer exists in the code.
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import shutil
import subprocess
import sys
import time
import tomllib
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "bench" / "mutation.toml"
SAMPLE = ROOT / "bench" / "mutation-sample.toml"
SCRATCH = ROOT / ".cache" / "mutation"
REPORT = ROOT / "out" / "mutation"
SOURCE_PATHS = ("pipeline", "drivers", "firmware_bridge")
KILLED = {"killed", "caught by type check", "segfault"}  # a crashed test process fails the suite
TYPED = "caught by type check"
TIMEOUT = {"timeout"}
SURVIVED = {"survived", "no tests"}


@dataclass(frozen=True)
class Mutant:
    """One mutant as the report shows it."""

    name: str
    module: str
    function: str
    status: str
    line: int
    old: str
    new: str
    duration_s: float

    def key(self) -> tuple[str, str, str, str]:
        """What identifies the mutation across renumbering: module, function, change."""
        return (self.module, self.function, self.old, self.new)


def load_config(path: Path = CONFIG) -> dict[str, Any]:
    with path.open("rb") as f:
        cfg = tomllib.load(f)
    for m in cfg.get("module", []):
        if not (ROOT / m["path"]).is_file():
            raise SystemExit(f"{path}: module {m['path']} does not exist")
    return cfg


def tracked_files() -> list[str]:
    """The project's files as they are on disk: tracked, and new ones not ignored."""
    cmd = ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"]
    out = subprocess.run(cmd, cwd=ROOT, check=True, capture_output=True).stdout.decode()
    return [p for p in out.split("\0") if p and (ROOT / p).is_file()]


def mutmut_section(modules: list[str], tests: list[str], skip: list[str] | None = None,
                   type_check: bool = True) -> str:
    def arr(xs: list[str]) -> str:
        return "[" + ", ".join(json.dumps(x) for x in xs) + "]"

    # (mutmut's own trampolines carry type: ignore comments strict mode calls unused)
    mypy = [sys.executable, "-m", "mypy", *modules, "--no-warn-unused-ignores",
            "--no-warn-unused-configs", "--output", "json"]
    return (
        "\n[tool.mutmut]\n"
        f"source_paths = {arr(list(SOURCE_PATHS))}\n"
        f"only_mutate = {arr(modules)}\n"
        f"pytest_add_cli_args_test_selection = {arr(tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]\n'
        'also_copy = ["hil_tests", "config", "bench", "docs", "systemd"]\n'
        "use_git_change_detection = false\n"
        # mypy --strict is part of `make test`: a mutant it rejects cannot reach main
        f"type_check_command = {arr(mypy if type_check else [])}\n"
        f"do_not_mutate_patterns = {arr(skip or [])}\n"
    )


def prepare(work: Path, modules: list[str], tests: list[str], skip: list[str] | None = None,
            type_check: bool = True) -> None:
    """A fresh scratch copy of the tracked tree, with mutmut's section appended."""
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for rel in tracked_files():
        dst = work / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(ROOT / rel, dst)
    py = work / "pyproject.toml"
    py.write_text(py.read_text() + mutmut_section(modules, tests, skip, type_check))


def mutmut_bin() -> str:
    exe = Path(sys.executable).with_name("mutmut")
    if not exe.exists():
        raise SystemExit("mutmut is not installed: pip install -e '.[test]'")
    return str(exe)


def run_mutmut(work: Path, jobs: int, examples: int, names: list[str], log: Path) -> int:
    env = dict(os.environ)
    env["ROWPILOT_PROPS_EXAMPLES"] = str(examples)
    env["ROWPILOT_MUTATION"] = "1"  # hil_tests/conftest.py: Hypothesis derandomised
    env["ROWPILOT_SHARED_DATA"] = str(ROOT.parent / "shared" / "data")
    env.pop("PYTEST_ADDOPTS", None)
    cmd = [mutmut_bin(), "run", "--max-children", str(jobs), *names]
    with log.open("w") as f:
        return subprocess.run(cmd, cwd=work, env=env, stdout=f, stderr=subprocess.STDOUT).returncode


_COLLECT = r"""
import json, os, sys
from pathlib import Path
from mutmut.stats import status_by_exit_code
from mutmut.mutation.diff_apply import get_diff_for_mutant
only = set(json.loads(os.environ.get("ROWPILOT_MUTATION_FUNCTIONS", "null")) or ())
out = []
for module in sys.argv[1:]:
    meta = json.loads(Path("mutants", module + ".meta").read_text())
    durations = meta.get("durations_by_key", {})
    for name, code in meta["exit_code_by_key"].items():
        if only and name.rsplit("__mutmut_", 1)[0] not in only:
            continue
        try:
            diff = get_diff_for_mutant(name, path=module)
        except Exception as e:  # a mutant mutmut cannot show is reported, not fatal
            diff = f"-?\n+? ({type(e).__name__})"
        out.append({"name": name, "module": module, "status": status_by_exit_code[code],
                    "diff": diff, "duration_s": durations.get(name, 0.0)})
print(json.dumps(out))
"""


def function_spans(path: Path) -> dict[str, tuple[int, int]]:
    """mutmut's mangled function key (without the module) -> (first, last) line."""
    tree = ast.parse(path.read_text())
    spans: dict[str, tuple[int, int]] = {}
    for node in tree.body:
        if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
            spans[f"x_{node.name}"] = (node.lineno, node.end_lineno or node.lineno)
        elif isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, ast.FunctionDef | ast.AsyncFunctionDef):
                    spans[f"x\u01c1{node.name}\u01c1{sub.name}"] = (
                        sub.lineno, sub.end_lineno or sub.lineno)
    return spans


def changed_lines(diff: str) -> tuple[str, str]:
    old = [ln[1:].strip() for ln in diff.splitlines()
           if ln.startswith("-") and not ln.startswith("---")]
    new = [ln[1:].strip() for ln in diff.splitlines()
           if ln.startswith("+") and not ln.startswith("+++")]
    return " / ".join(old), " / ".join(new)


def collect(work: Path, modules: list[str], functions: list[str] | None = None
            ) -> list[Mutant]:
    """Every mutant of ``modules`` (or only those of the mangled ``functions``)."""
    env = dict(os.environ)
    if functions:
        env["ROWPILOT_MUTATION_FUNCTIONS"] = json.dumps(functions)
    r = subprocess.run([sys.executable, "-c", _COLLECT, *modules], cwd=work,
                       capture_output=True, text=True, env=env)
    if r.returncode != 0:
        raise SystemExit(f"reading mutmut's results failed:\n{r.stderr[-2000:]}")
    rows = json.loads(r.stdout.strip().splitlines()[-1])
    spans = {m: function_spans(ROOT / m) for m in modules}
    lines = {m: (ROOT / m).read_text().splitlines() for m in modules}
    out: list[Mutant] = []
    for row in rows:
        module = row["module"]
        prefix = module.removesuffix(".py").replace("/", ".") + "."
        function = row["name"].removeprefix(prefix).rsplit("__mutmut_", 1)[0]
        old, new = changed_lines(row["diff"])
        first, last = spans[module].get(function, (1, len(lines[module])))
        line = first
        want = old.split(" / ")[0]
        for i in range(first, last + 1):
            if lines[module][i - 1].strip() == want:
                line = i
                break
        out.append(Mutant(row["name"], module, function, row["status"], line, old, new,
                          float(row["duration_s"] or 0.0)))
    return out


def equivalents(cfg: dict[str, Any]) -> set[tuple[str, str, str, str]]:
    return {(e["module"], e["function"], e["old"], e["new"]) for e in cfg.get("equivalent", [])}


def table(mutants: list[Mutant], equiv: set[tuple[str, str, str, str]]) -> str:
    """killed: by a test or (``by mypy``, of them) by the type check ``make test`` runs."""
    head = f"{'module':30} {'mutants':>7} {'killed':>6} {'by mypy':>7} {'survived':>8} " \
           f"{'timeouts':>8} {'equiv.':>6} {'score':>6}"
    rows = [head, "-" * len(head)]
    tot = [0, 0, 0, 0, 0, 0]
    for module in sorted({m.module for m in mutants}, key=lambda s: s):
        ms = [m for m in mutants if m.module == module]
        eq = sum(1 for m in ms if m.key() in equiv and m.status in SURVIVED)
        k = sum(1 for m in ms if m.status in KILLED)
        ty = sum(1 for m in ms if m.status == TYPED)
        t = sum(1 for m in ms if m.status in TIMEOUT)
        s = sum(1 for m in ms if m.status in SURVIVED and m.key() not in equiv)
        n = len(ms)
        for i, v in enumerate((n, k, ty, s, t, eq)):
            tot[i] += v
        rows.append(f"{module:30} {n:7d} {k:6d} {ty:7d} {s:8d} {t:8d} {eq:6d} "
                    f"{score(k, t, n, eq):>6}")
    rows.append("-" * len(head))
    n, k, ty, s, t, eq = tot
    rows.append(f"{'all':30} {n:7d} {k:6d} {ty:7d} {s:8d} {t:8d} {eq:6d} "
                f"{score(k, t, n, eq):>6}")
    return "\n".join(rows)


def score(killed: int, timeouts: int, n: int, equivalent: int) -> str:
    d = n - equivalent
    return f"{100.0 * (killed + timeouts) / d:.1f}%" if d else "-"


def survivors(mutants: list[Mutant], equiv: set[tuple[str, str, str, str]]) -> list[Mutant]:
    return sorted((m for m in mutants if m.status in SURVIVED and m.key() not in equiv),
                  key=lambda m: (m.module, m.line, m.name))


def report(mutants: list[Mutant], cfg: dict[str, Any]) -> None:
    """The table, then every survivor with file, line and the change, and the declared
    equivalents that a test killed (not equivalent) or that are gone from the code."""
    equiv = equivalents(cfg)
    print(table(mutants, equiv))
    seen = {m.key(): m for m in mutants}
    run = {m.module for m in mutants}
    for k in sorted(equiv):
        if k[0] in run and k not in seen:
            print(f"declared equivalent, no longer in the code: {k[0]} {k[1]}: {k[3]}")
        elif k in seen and seen[k].status not in SURVIVED:
            print(f"declared equivalent, but {seen[k].status}: {k[0]}:{seen[k].line}: {k[3]}")
    alive = survivors(mutants, equiv)
    if alive:
        print(f"\nsurvivors ({len(alive)}):")
        for s in alive:
            print(f"  {s.module}:{s.line}  {s.function.split(chr(0x1c1))[-1]}  [{s.status}]")
            print(f"      - {s.old}\n      + {s.new}")


def full_run(cfg: dict[str, Any], only: list[str], jobs: int) -> int:
    mods = [m for m in cfg["module"] if not only or m["path"] in only]
    REPORT.mkdir(parents=True, exist_ok=True)
    everything: list[Mutant] = []
    failed: list[str] = []
    for m in mods:
        tests = [t for t in m["tests"] if (ROOT / t).is_file()]
        slug = m["path"].replace("/", "_").removesuffix(".py")
        work = SCRATCH / REPORT.name / slug  # runs with different --out never share one
        t0 = time.monotonic()
        print(f"{m['path']}: mutating, tests {', '.join(Path(t).name for t in tests)}",
              flush=True)
        prepare(work, [m["path"]], tests, cfg.get("do_not_mutate_patterns"))
        rc = run_mutmut(work, jobs, int(cfg.get("props_examples", 30)), [],
                        REPORT / f"{slug}.log")
        if rc != 0:
            print(f"  mutmut exited {rc}: see {REPORT / (slug + '.log')}", flush=True)
            failed.append(m["path"])
        got = collect(work, [m["path"]])
        everything += got
        print(f"  {len(got)} mutants in {time.monotonic() - t0:.0f} s", flush=True)
    print()
    report(everything, cfg)
    (REPORT / "mutants.json").write_text(json.dumps([asdict(x) for x in everything], indent=1))
    print(f"\nall mutants: {REPORT / 'mutants.json'}")
    unchecked = sum(1 for m in everything if m.status == "not checked")
    if failed or unchecked:
        print(f"INCOMPLETE: mutmut failed on {', '.join(failed) or 'no module'}; "
              f"{unchecked} mutants not checked")
        return 1
    return 0


def write_sample(cfg: dict[str, Any], per_module: int, mutants: list[Mutant]) -> int:
    """Pick CI's sample from a full run: killed mutants, fast, spread over functions."""
    lines = ["# CI's fixed sample of mutants (bench/mutation.py --sample): each was killed",
             "# by the full run; CI fails if one survives. Regenerate after a full run with",
             "# `python bench/mutation.py --write-sample N`.", ""]
    for module in [m["path"] for m in cfg["module"]]:
        killed = [m for m in mutants if m.module == module and m.status == "killed"
                  and 0 < m.duration_s < 3.0]
        by_fn: dict[str, list[Mutant]] = {}
        for m in sorted(killed, key=lambda m: (m.function, m.name)):
            by_fn.setdefault(m.function, []).append(m)
        picked: list[Mutant] = []
        while len(picked) < per_module and any(by_fn.values()):
            for fn in sorted(by_fn):
                if by_fn[fn] and len(picked) < per_module:
                    lst = by_fn[fn]
                    picked.append(lst.pop(len(lst) // 2))
        for m in picked:
            lines += ["[[mutant]]", f"name = {json.dumps(m.name)}",
                      f"module = {json.dumps(m.module)}",
                      f"function = {json.dumps(m.function)}", f"old = {json.dumps(m.old)}",
                      f"new = {json.dumps(m.new)}", ""]
    SAMPLE.write_text("\n".join(lines))
    print(f"wrote {SAMPLE}")
    return 0


def run_sample(cfg: dict[str, Any], jobs: int) -> int:
    with SAMPLE.open("rb") as f:
        want = tomllib.load(f).get("mutant", [])
    keys = [(w["module"], w["function"], w["old"], w["new"]) for w in want]
    modules = sorted({k[0] for k in keys})
    tests: list[str] = []
    for m in cfg["module"]:
        if m["path"] in modules:
            tests += [t for t in m["tests"] if (ROOT / t).is_file() and t not in tests]
    work = SCRATCH / "sample"
    REPORT.mkdir(parents=True, exist_ok=True)
    # (the sample holds mutants the tests killed: no type check needed, a minute saved)
    prepare(work, modules, tests, cfg.get("do_not_mutate_patterns"), type_check=False)
    examples = int(cfg.get("props_examples", 30))
    # mutmut's names as the sample was written; a name whose change is no longer the
    # same (the code moved) is found again by its change and run in a second pass
    names = [w["name"] for w in want]
    rc = run_mutmut(work, jobs, examples, names, REPORT / "sample.log")
    if rc != 0:
        print(f"mutmut exited {rc}: see {REPORT / 'sample.log'}")
        return 1
    # (diffs only for the sampled functions: reading all of them takes a minute)
    fns = sorted({k[0].removesuffix(".py").replace("/", ".") + "." + k[1] for k in keys})
    result = {m.key(): m for m in collect(work, modules, fns)}
    by_name = {m.name: m for m in result.values()}
    moved = [result[k].name for k, n in zip(keys, names, strict=True)
             if k in result and (n not in by_name or by_name[n].key() != k)]
    if moved:
        rc = run_mutmut(work, jobs, examples, moved, REPORT / "sample-moved.log")
        if rc != 0:
            print(f"mutmut exited {rc}: see {REPORT / 'sample-moved.log'}")
            return 1
        result = {m.key(): m for m in collect(work, modules, fns)}
    missing = [k for k in keys if k not in result]
    alive = [result[k] for k in keys if k in result and result[k].status not in KILLED | TIMEOUT]
    print(f"sample: {len(keys)} mutants, {len(keys) - len(missing) - len(alive)} killed, "
          f"{len(alive)} survived, {len(missing)} no longer in the code"
          + (f" ({len(moved)} renumbered)" if moved else ""))
    for m in alive:
        print(f"  SURVIVED {m.module}:{m.line} {m.function} [{m.status}]\n"
              f"      - {m.old}\n      + {m.new}")
    for k in missing:
        print(f"  GONE {k[0]} {k[1]}: - {k[2]}  + {k[3]} "
              "(the code changed: rerun `make mutation`, then --write-sample)")
    return 1 if alive or missing else 0


def main(argv: list[str] | None = None) -> int:
    global REPORT
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--module", action="append", default=[], help="only this module (repeatable)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--sample", action="store_true", help="run CI's fixed sample")
    ap.add_argument("--write-sample", type=int, metavar="N", help="pick N per module for CI")
    ap.add_argument("--out", type=Path, default=None, help="report folder (out/mutation)")
    ap.add_argument("--from-json", type=Path, action="append", default=[], metavar="FILE",
                    help="print the report of saved runs' mutants.json (latest module wins)")
    a = ap.parse_args(argv)
    if a.out is not None:
        REPORT = a.out
    cfg = load_config()
    merged: list[Mutant] = []
    for path in a.from_json or ([REPORT / "mutants.json"] if a.write_sample else []):
        got = [Mutant(**d) for d in json.loads(path.read_text())]
        mods = {m.module for m in got}  # a later file's module replaces an earlier one's
        merged = [m for m in merged if m.module not in mods] + got
    if a.write_sample:
        return write_sample(cfg, a.write_sample, merged)
    if a.from_json:
        report(merged, cfg)
        return 0
    if a.sample:
        return run_sample(cfg, a.jobs)
    return full_run(cfg, a.module, a.jobs)


if __name__ == "__main__":
    sys.exit(main())
