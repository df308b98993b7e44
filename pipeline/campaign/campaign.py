"""A campaign from draw to report: draw every run, run them on an engine, judge each
against the spec's criteria, run the failures and the worst again with a
recording (checking that they measure the same), and write the report.

The output folder::

    DIR/report.html         one self-contained page (plots inline)
    DIR/report.md           the same tables in Markdown
    DIR/report.json         every run: its draw, metrics, verdict
    DIR/plots/*.png         failure rate against each varied key, metric histograms
    DIR/runs/NNNNN/run.mcap       a kept run's recording (``rowpilot replay --check``)
    DIR/runs/NNNNN/scenario.yaml  its resolved scenario (``rowpilot sim --scenario``)
    DIR/runs/NNNNN/result.json    what it measured and why it was kept
"""

from __future__ import annotations

import contextlib
import io
import json
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from yaml.nodes import MappingNode, ScalarNode, SequenceNode

from pipeline.campaign.engine import (
    Engine,
    RunResult,
    RunTask,
    deterministic,
    make_task,
    run_all,
)
from pipeline.campaign.progress import Progress
from pipeline.campaign.report import rank_worst, write_file, write_report
from pipeline.campaign.spec import Campaign, Draw, draw
from pipeline.config.loader import (
    ConfigError,
    ConfigProblem,
    compose_file,
    mapping_get,
    set_path,
)
from pipeline.config.scenario import FaultConfig, load_scenario

#: a spec whose draws do not load: this many problems are reported, then it stops looking
MAX_PROBLEMS_SHOWN = 20


@dataclass
class RunRecord:
    """One run of the campaign, judged."""

    draw: Draw
    metrics: dict[str, Any] | None
    error: str | None
    failed: list[str]
    not_applicable: list[str]
    attempts: int = 1
    kept: str | None = None  # why its recording was kept: "failed", "worst"
    reproduced: bool | None = None

    @property
    def passed(self) -> bool:
        return self.error is None and not self.failed


@dataclass
class CampaignResult:
    campaign: Campaign
    seed: int
    engine: str
    records: list[RunRecord]
    retried: int = 0
    wall_s: float = 0.0
    out: Path | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def irreproducible(self) -> list[RunRecord]:
        return [r for r in self.records if r.reproduced is False]


def _yaml_scalar(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    return str(v)


def _base_faults(path: Path) -> list[dict[str, str]]:
    """A scenario's own faults, as override text (the drawn ones are appended)."""
    scen = load_scenario(path)
    out = []
    for f in scen.config.faults:
        out.append({k: _yaml_scalar(getattr(f, k)) for k in FaultConfig.__dataclass_fields__})
    return out


def _derived(metrics: dict[str, Any], draw_: Draw) -> dict[str, Any]:
    """The campaign's own metrics: the drawn faults that started before the run
    ended, and the reactions (to any fault that started) no row of the fault table
    accepts."""
    from pipeline.simulation.faulttable import judge_reaction

    reactions = metrics.get("reaction_times_s") or []
    end_s = metrics.get("sim_s")
    started = [r for r in reactions
               if end_s is None or float(r.get("at_s") or 0.0) < float(end_s)]
    failed = sum(1 for r in started if judge_reaction(r) is not None)
    drawn = reactions[draw_.base_faults:]
    injected = sum(1 for r in drawn if end_s is None or float(r.get("at_s") or 0.0)
                   < float(end_s))
    return {"faults_injected": injected, "reactions_failed": failed}


def judge(camp: Campaign, d: Draw, r: RunResult) -> RunRecord:
    """The run against every criterion of the spec."""
    if r.metrics is None:
        return RunRecord(d, None, r.error or "no result", [], [], r.attempts)
    m = dict(r.metrics)
    m.update(_derived(m, d))
    failed, na = [], []
    for c in camp.criteria:
        ok = c.holds(m)
        if ok is None:
            na.append(c.text)
        elif not ok:
            failed.append(c.text)
    return RunRecord(d, m, None, failed, na, r.attempts)


def resolved_scenario_text(d: Draw, header: str = "") -> str:
    """The run's scenario as one YAML file: the base with every override written in
    (machine keys in ``machine_set``, the machine file by its absolute path), so
    ``rowpilot sim --scenario`` runs it as the campaign did."""
    node = compose_file(d.scenario)
    mach: list[str] = []
    for item in d.overrides():
        key, _, value = item.partition("=")
        if key.startswith("machine."):
            mach.append(f"{key[len('machine.'):]}={value}")
        else:
            set_path(node, key, value, f"campaign run {d.index}")
    m_node = mapping_get(node, "machine")
    if isinstance(m_node, ScalarNode):
        base = d.scenario.resolve().parent
        for cand in [base, *base.parents]:
            if (cand / str(m_node.value)).is_file():
                m_node.value = str((cand / str(m_node.value)).resolve())
                break
    if mach:
        assert isinstance(node, MappingNode)
        ms = mapping_get(node, "machine_set")
        items = [ScalarNode("tag:yaml.org,2002:str", v) for v in mach]
        if isinstance(ms, SequenceNode):
            ms.value.extend(items)
        else:
            set_path(node, "machine_set", "[]", "campaign")
            ms2 = mapping_get(node, "machine_set")
            assert isinstance(ms2, SequenceNode)
            ms2.value.extend(items)
    body = yaml.serialize(node)
    return header + body


def _store(out: Path, rec: RunRecord, r: RunResult, camp: Campaign, seed: int) -> None:
    folder = out / "runs" / f"{rec.draw.index:05d}"
    folder.mkdir(parents=True, exist_ok=True)
    header = (f"# run {rec.draw.index} of campaign {camp.path} (seed {seed}); kept: "
              f"{rec.kept}\n# rowpilot sim --scenario {folder / 'scenario.yaml'}\n")
    write_file(folder / "scenario.yaml", resolved_scenario_text(rec.draw, header))
    if r.recording is not None:
        write_file(folder / "run.mcap", r.recording)
    info = {"index": rec.draw.index, "kept": rec.kept, "scenario": str(rec.draw.scenario),
            "overrides": rec.draw.overrides(), "failed": rec.failed, "error": rec.error,
            "reproduced": rec.reproduced, "metrics": rec.metrics,
            "recording_error": r.error}
    write_file(folder / "result.json", json.dumps(info, indent=1, default=str))


def _worst(camp: Campaign, records: list[RunRecord]) -> list[RunRecord]:
    w = camp.config.worst
    return rank_worst(records, w.metric, w.largest, w.count)


def run_campaign(camp: Campaign, engine: Engine, out: Path, runs: int | None = None,
                 seed: int | None = None, progress: Progress | None = None,
                 log: Callable[[str], None] | None = None,
                 only: list[int] | None = None) -> CampaignResult:
    """Draw, run, judge, keep and report; returns every run's record.

    ``only`` runs just those indices (a failure re-run by hand, a test)."""
    say = log or (lambda s: None)
    n = runs if runs is not None else camp.config.runs
    s = seed if seed is not None else camp.config.seed
    t0 = time.monotonic()
    base: dict[Path, list[dict[str, str]]] = {}

    def faults_of(p: Path) -> list[dict[str, str]]:
        if p not in base:
            base[p] = _base_faults(p)
        return base[p]

    indices = list(range(n)) if only is None else only
    draws = {i: draw(camp, s, i, faults_of) for i in indices}
    tasks: list[RunTask] = []
    problems: list[ConfigProblem] = []
    for i, d in draws.items():
        try:
            tasks.append(make_task(i, load_scenario(d.scenario, d.overrides())))
        except ConfigError as exc:  # a combination of drawn values the scenario refuses
            k = camp.config.scenarios.index(d.scenario)
            problems += [camp.locate(k, p, f"run {i} ({d.label})") for p in exc.problems]
        except OSError as exc:
            problems.append(ConfigProblem(str(d.scenario), 1, "", f"run {i}: {exc}"))
        if len(problems) >= MAX_PROBLEMS_SHOWN:
            break
    if problems:  # the spec is wrong, not the guidance: nothing runs
        raise ConfigError(problems)
    prog = progress or Progress(len(indices), stream=io.StringIO())  # nobody watching
    records: dict[int, RunRecord] = {}

    def on_result(r: RunResult) -> None:
        rec = judge(camp, draws[r.index], r)
        records[r.index] = rec
        prog.update(not rec.passed)

    try:
        run_all(engine, tasks, on_result)
    except KeyboardInterrupt:  # what finished is reported; then the interrupt goes on
        done = [records[i] for i in indices if i in records]
        part = CampaignResult(camp, s, engine.name, done, engine.retried,
                              time.monotonic() - t0, out,
                              [f"interrupted after {len(done)} of {len(indices)} runs"])
        with contextlib.suppress(Exception):
            write_report(part, out)
        raise
    ordered = [records[i] for i in indices]
    keep: dict[int, str] = {r.draw.index: "failed" for r in ordered if not r.passed}
    for r in _worst(camp, ordered):
        keep.setdefault(r.draw.index, "worst")
    out.mkdir(parents=True, exist_ok=True)
    if keep:
        say(f"recording {len(keep)} kept runs again ({sum(v == 'failed' for v in keep.values())} "
            f"failed, {sum(v == 'worst' for v in keep.values())} of the worst)")
        rec_tasks = [RunTask(t.index, t.scenario, t.files, True, t.kernels)
                     for t in tasks if t.index in keep]
        kprog = Progress(len(rec_tasks), "recordings", stream=prog.stream, tty=prog.tty) \
            if progress is not None else None

        def on_kept(r: RunResult) -> None:
            rec = records[r.index]
            rec.kept = keep[r.index]
            again = judge(camp, rec.draw, r)
            first = deterministic(rec.metrics or {})
            second = deterministic(again.metrics or {})
            # a run that did not finish the first time (lost with its worker) has
            # nothing to compare with
            rec.reproduced = (None if rec.error is not None
                              else again.error is None and first == second)
            if rec.reproduced is False:
                say(f"run {r.index}: its recorded run measured differently from its first")
            _store(out, rec, r, camp, s)
            if kprog is not None:
                kprog.update(rec.reproduced is False)

        run_all(engine, rec_tasks, on_kept)
    res = CampaignResult(camp, s, engine.name, ordered, engine.retried,
                         time.monotonic() - t0, out)
    write_report(res, out)
    return res
