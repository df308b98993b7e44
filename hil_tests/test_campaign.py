"""Campaigns: strict specs, reproducible draws, the engines agree run for run, a
failure is kept as a recording that replays bit for bit, and the report."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from hil_tests.conftest import CONFIG, ROOT
from pipeline.campaign import spec as cs
from pipeline.campaign.campaign import judge, resolved_scenario_text, run_campaign
from pipeline.campaign.engine import (
    InlineEngine,
    LocalEngine,
    RunResult,
    execute,
    make_task,
    run_all,
)
from pipeline.campaign.report import wilson
from pipeline.config.loader import ConfigError
from pipeline.config.scenario import load_scenario

BASE = CONFIG / "scenarios" / "engage" / "path-a-8cm.yaml"
#: short runs: the engage, the approach and a few metres on the row
SHORT = ["drive.distance_m=12"]


def _spec(tmp: Path, body: str, name: str = "spec.yaml") -> Path:
    p = tmp / name
    p.write_text(body)
    return p


SMALL = f"""\
description: small
scenarios: [{BASE}]
runs: 4
seed: 7
set: [drive.distance_m=12]
vary:
  - {{key: drive.speed_mps, kind: uniform, low: 1.5, high: 3.0}}
  - {{key: drive.start_offset_m, kind: normal, mean: 0, std: 0.04, low: -0.08, high: 0.08}}
  - {{key: machine.vehicle.tyre_width_m, kind: choice, values: [0.30, 0.45]}}
faults:
  - {{kind: rtk_float, probability: 0.5, set: [duration_s=1.0],
     vary: [{{key: at_s, kind: uniform, low: 2, high: 4}}]}}
pass:
  - plants_run_over_engaged == 0
  - rms_m <= 0.004
  - reactions_failed == 0
worst: {{metric: rms_m, count: 1}}
"""


# ----------------------------------------------------------------------------- specs


@pytest.mark.parametrize("body, line, words", [
    ("scenarios: [{b}]\nrunz: 3\n", 2, "unknown key (did you mean 'runs'?)"),
    ("scenarios: [{b}]\nvary:\n  - {{key: drive.speed_mps, kind: gaussian, mean: 1}}\n", 3,
     "is not one of"),
    ("scenarios: [{b}]\nvary:\n  - {{key: drive.speed_mps, kind: uniform, low: 3, high: 1}}\n",
     3, "must be above low"),
    ("scenarios: [{b}]\npass:\n  - rms_cm <= 3\n", 3, "'rms_cm' is not a metric"),
    ("scenarios: [{b}]\npass:\n  - rms_m about 3\n", 3, "expected 'METRIC OP VALUE'"),
    ("scenarios: [{b}]\npass:\n  - rms_m <= .nan\n", 3, "not a number"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: meteor, set: [at_s=3]}}\n", 3, "'meteor' is not"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: camera_loss}}\n", 3, "at_s is neither set"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: bad_command, set: [at_s=3]}}\n", 3,
     "does not replay"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: camera_loss, set: [at_s=3, speed=2]}}\n", 3,
     "'speed' is not a fault key"),
    ("scenarios: [{b}]\nvary:\n  - {{key: x, kind: choice, values: [1, 2], weights: [1]}}\n",
     3, "1 weights for 2 values"),
    ("scenarios: [{b}]\nset: [drive.speed_mps=2]\nvary:\n"
     "  - {{key: drive.speed_mps, kind: uniform, low: 1, high: 2}}\n", 2, "both set and varied"),
    ("scenarios: [{b}]\nvary:\n  - {{key: drive.speed_mps, kind: uniform, low: 1, high: 99}}\n",
     3, "99.0 is above the maximum"),  # the scenario's range refuses it, before any run
    ("scenarios: [{b}]\nvary:\n  - {{key: drive.sped_mps, kind: uniform, low: 1, high: 2}}\n",
     3, "unknown key (did you mean 'speed_mps'?)"),
    ("scenarios: [nowhere.yaml]\n", 1, "no such file"),
    ("scenarios: [{b}]\nworst: {{metric: fun}}\n", 2, "'fun' is not a metric"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: camera_shift, set: [at_s=1, \"value=0.0}}, "
     "{{kind: vcu_loss, at_s: 1.5\"]}}\n", 3, "one plain number or word"),
    ("scenarios: [{b}]\nfaults:\n  - {{kind: camera_loss, set: [at_s=1], vary: [{{key: value, "
     "kind: choice, values: ['1}}, {{kind: vcu_loss']}}]}}\n", 3, "one plain number or word"),
    ("scenarios: [{b}]\nvary:\n  - {{key: x, kind: choice, values: [a, b], "
     "weights: [1.0e+308, 1.0e+308]}}\n", 3, "sum to a finite number"),
    ("scenarios: [{b}]\nset: [seed=1, seed=2]\n", 2, "seed is set twice"),
    ("scenarios: [{b}]\nvary:\n  - {{key: drive.speed_mps, kind: normal, mean: 0, std: 0.1, "
     "low: 5, high: 6}}\n", 3, "more than 4 std from the mean"),
    ("scenarios: [{b}]\npass: [rms_m <= 1]\npass_: []\n", 3, "unknown key"),
])
def test_a_broken_spec_names_file_and_line(tmp_path: Path, body: str, line: int,
                                           words: str) -> None:
    p = _spec(tmp_path, body.format(b=BASE))
    with pytest.raises(ConfigError) as ei:
        cs.load_campaign(p)
    text = str(ei.value)
    assert f"{p}:{line}:" in text and words in text, text


def test_the_shipped_spec_loads() -> None:
    camp = cs.load_campaign(CONFIG / "campaigns" / "engage.yaml")
    assert camp.config.runs == 500 and len(camp.config.scenarios) == 4
    assert {c.metric for c in camp.criteria} >= {"row_changes", "plants_run_over_engaged"}


def test_criteria_compare_and_skip_what_was_not_measured() -> None:
    c = cs.parse_criterion("rms_m <= 0.03")
    assert isinstance(c, cs.Criterion)
    assert c.holds({"rms_m": 0.02}) is True
    assert c.holds({"rms_m": 0.031}) is False
    assert c.holds({"rms_m": None}) is None and c.holds({}) is None
    assert c.holds({"rms_m": math.nan}) is False  # never passes on a NaN
    b = cs.parse_criterion("commands_finite == true")
    assert isinstance(b, cs.Criterion) and b.holds({"commands_finite": False}) is False
    assert isinstance(cs.parse_criterion("steered <= true"), str)


# ----------------------------------------------------------------------------- draws


def test_run_i_of_seed_s_is_the_same_draw_whatever_else_is_drawn(tmp_path: Path) -> None:
    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    a = [cs.draw(camp, 7, i) for i in range(50)]
    b = [cs.draw(camp, 7, i) for i in reversed(range(50))][::-1]
    assert [d.overrides() for d in a] == [d.overrides() for d in b]
    assert cs.draw(camp, 8, 3).overrides() != a[3].overrides()
    speeds = [float(d.values["drive.speed_mps"]) for d in a]
    offs = [float(d.values["drive.start_offset_m"]) for d in a]
    assert all(1.5 <= v < 3.0 for v in speeds) and all(-0.08 <= v <= 0.08 for v in offs)
    assert {d.values["machine.vehicle.tyre_width_m"] for d in a} == {"0.30", "0.45"}
    assert len({d.values["seed"] for d in a}) == 50  # each run its own noise


def test_the_stream_is_pcg64s_raw_numbers() -> None:
    """The draws come from PCG64's raw outputs (kept the same by numpy on every
    platform), pinned here: a change of numbers is a change of every campaign."""
    s = cs.Stream(1, 0)
    assert [s.integer(0, 999) for _ in range(5)] == [
        int(v) % 1000 for v in _raw(1, 0, 5)]
    u = cs.Stream(3, 4).uniform()
    assert u == (_raw(3, 4, 1)[0] >> 11) / 2.0**53


def _raw(seed: int, index: int, n: int) -> list[int]:
    import numpy as np

    g = np.random.PCG64(np.random.SeedSequence([seed, index]))
    return [int(g.random_raw()) for _ in range(n)]


def test_distributions_keep_their_shape() -> None:
    s = cs.Stream(5, 5)
    n = cs.Normal(key="k", kind="normal", mean=1.0, std=0.5)
    xs = [float(n.draw(s)) for _ in range(4000)]
    mean = sum(xs) / len(xs)
    sd = math.sqrt(sum((x - mean) ** 2 for x in xs) / len(xs))
    assert abs(mean - 1.0) < 0.03 and abs(sd - 0.5) < 0.03
    lu = cs.LogUniform(key="k", kind="log_uniform", low=0.01, high=100.0)
    logs = [math.log10(float(lu.draw(s))) for _ in range(4000)]
    assert abs(sum(v < 0 for v in logs) / len(logs) - 0.5) < 0.05  # half below 1
    ch = cs.Choice(key="k", kind="choice", values=("a", "b"), weights=(3.0, 1.0))
    picks = [ch.draw(s) for _ in range(4000)]
    assert abs(picks.count("a") / len(picks) - 0.75) < 0.03
    it = cs.Integer(key="k", kind="integer", low=-2, high=2)
    assert {int(it.draw(s)) for _ in range(200)} == {-2, -1, 0, 1, 2}


def test_faults_draw_their_onsets_and_keep_the_scenarios_own(tmp_path: Path) -> None:
    head, _, rest = SMALL.partition("faults:\n")
    body = head + ("faults:\n  - kind: camera_loss\n    probability: 0.5\n"
                   "    set: [duration_s=0.5]\n"
                   "    vary: [{key: at_s, kind: uniform, low: 3, high: 6}]\n"
                   + rest[rest.index("pass:"):])
    camp = cs.load_campaign(_spec(tmp_path, body))
    own = [{"kind": "rtk_float", "at_s": "2.0"}]
    ds = [cs.draw(camp, 1, i, lambda p: list(own)) for i in range(40)]
    with_fault = [d for d in ds if len(d.faults) == 2]
    assert 8 <= len(with_fault) <= 32 and all(d.faults[0] == own[0] for d in ds)
    assert all(3 <= float(d.faults[1]["at_s"]) < 6 for d in with_fault)
    scen = load_scenario(BASE, with_fault[0].overrides())
    assert [f.kind for f in scen.config.faults] == ["rtk_float", "camera_loss"]


def test_wilson_interval() -> None:
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and 0.27 < hi < 0.28
    lo, hi = wilson(50, 100)
    assert 0.40 < lo < 0.41 and 0.59 < hi < 0.60


# ----------------------------------------------------------------------------- runs


def test_a_task_carries_its_files_and_runs_without_them(tmp_path: Path) -> None:
    """A worker gets the calibration's bytes with the task: the run does not read
    this machine's copy (it is moved away before the run)."""
    import shutil

    mach = tmp_path / "machines"
    shutil.copytree(CONFIG / "machines", mach)
    cal_src = ROOT.parent / "shared" / "data" / "oakd"
    if not cal_src.is_dir():
        pytest.skip("the OAK-D calibration in ../shared/data is not here (fresh clone)")
    cal = tmp_path / "cal"
    shutil.copytree(cal_src, cal)
    text = (mach / "jd7700-soybean.yaml").read_text().replace(
        "../../../shared/data/oakd/", f"{cal}/")
    (mach / "jd7700-soybean.yaml").write_text(text)
    sc = tmp_path / "s.yaml"
    sc.write_text(BASE.read_text().replace("config/machines/jd7700-soybean.yaml",
                                           str(mach / "jd7700-soybean.yaml")))
    task = make_task(0, load_scenario(sc, SHORT))
    assert any(k.startswith(str(cal)) for k in task.files)
    shutil.rmtree(cal)
    r = execute(task)
    assert r.error is None and r.metrics is not None and r.metrics["steered"]


def test_a_run_that_raises_is_a_result_not_a_crash() -> None:
    import dataclasses

    scen = load_scenario(BASE, SHORT)
    broken = dataclasses.replace(scen, config=dataclasses.replace(scen.config, field=None))
    r = execute(make_task(3, broken))  # type: ignore[arg-type]
    assert r.metrics is None and r.error and r.index == 3


def _small_campaign(tmp_path: Path, engine: object, out: str) -> object:
    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    return run_campaign(camp, engine, tmp_path / out)  # type: ignore[arg-type]


def _table(res: object) -> list[tuple[int, bool, dict[str, object] | None]]:
    out = []
    for r in res.records:  # type: ignore[attr-defined]
        m = None if r.metrics is None else {k: v for k, v in r.metrics.items()
                                           if k not in ("wall_s", "realtime_factor")}
        out.append((r.draw.index, r.passed, m))
    return out


@pytest.mark.slow
def test_a_campaign_keeps_its_failures_as_recordings_that_replay(tmp_path: Path) -> None:
    """Inline and local processes give the same runs; a failing run is kept (its
    recording replays bit for bit, its resolved scenario runs again to the same
    numbers); the report is one self-contained page."""
    from pipeline.recording.replay import replay
    from pipeline.simulation.run import run_scenario

    inline = _small_campaign(tmp_path, InlineEngine(), "inline")
    local = _small_campaign(tmp_path, LocalEngine(2), "local")
    assert _table(inline) == _table(local)
    recs = inline.records  # type: ignore[attr-defined]
    failed = [r for r in recs if not r.passed]
    assert failed, "rms_m <= 4 mm fails some of these runs"
    for r in failed + [r for r in recs if r.kept == "worst"]:
        folder = tmp_path / "inline" / "runs" / f"{r.draw.index:05d}"
        assert r.reproduced is True
        res = replay([folder / "run.mcap"], check=True)
        assert res.ticks > 10
        again = run_scenario(folder / "scenario.yaml")
        assert again["rms_m"] == r.metrics["rms_m"]
        info = json.loads((folder / "result.json").read_text())
        assert info["kept"] in ("failed", "worst") and info["overrides"] == r.draw.overrides()
    kept = {p.name for p in (tmp_path / "inline" / "runs").iterdir()}
    assert kept == {f"{r.draw.index:05d}" for r in recs if r.kept}
    page = (tmp_path / "inline" / "report.html").read_text()
    assert "data:image/png;base64," in page and "http" not in page.replace(
        "http-equiv", "")
    assert "runs/" in page and "pass rate" in page.lower()
    doc = json.loads((tmp_path / "inline" / "report.json").read_text())
    assert doc["summary"]["runs"] == 4 and len(doc["runs"]) == 4
    assert (tmp_path / "inline" / "plots" / "failure-drive-speed-mps.png").stat().st_size > 1000


def test_the_resolved_scenario_is_the_run(tmp_path: Path) -> None:
    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    d = cs.draw(camp, 7, 2)
    p = tmp_path / "resolved.yaml"
    p.write_text(resolved_scenario_text(d, "# a header\n"))
    a = load_scenario(BASE, d.overrides())
    b = load_scenario(p)
    assert a.config == b.config.__class__(**{**b.config.__dict__, "machine": a.config.machine,
                                             "machine_set": a.config.machine_set})
    assert a.machine == b.machine


def test_judge_counts_failed_and_not_applicable(tmp_path: Path) -> None:
    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    d = cs.draw(camp, 7, 0)
    rec = judge(camp, d, RunResult(0, {"plants_run_over_engaged": 0, "rms_m": None}))
    assert rec.passed and rec.not_applicable == ["rms_m <= 0.004"]
    rec = judge(camp, d, RunResult(0, {"plants_run_over_engaged": 2, "rms_m": 0.001}))
    assert not rec.passed and rec.failed == ["plants_run_over_engaged == 0"]
    rec = judge(camp, d, RunResult(0, None, "boom"))
    assert not rec.passed and rec.error == "boom"


def _processes() -> list[tuple[int, int, bytes]]:
    """(pid, parent pid, command line) of every process now."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                stat = (d / "stat").read_text()
                cmd = (d / "cmdline").read_bytes()
            except OSError:
                continue
            out.append((int(d.name), int(stat.rsplit(")", 1)[1].split()[1]), cmd))
    return out


def _alive(pid: int) -> bool:
    """Running, not a zombie left by a pool that has ended."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


@pytest.mark.slow
def test_a_local_worker_killed_mid_run_is_retried(tmp_path: Path) -> None:
    scen = load_scenario(BASE, ["drive.distance_m=150"])  # runs of seconds, not less
    tasks = [make_task(i, scen) for i in range(3)]
    eng = LocalEngine(2)
    killed: list[int] = []

    before = {pid for pid, _, _ in _processes()}  # earlier tests' exiting workers too

    def workers() -> list[int]:
        return [pid for pid, ppid, cmd in _processes() if ppid == os.getpid()
                and b"spawn_main" in cmd and pid not in before and _alive(pid)]

    def killer() -> None:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            if workers():
                time.sleep(2.0)  # into its first run
                live = workers()
                if live:
                    os.kill(live[0], signal.SIGKILL)
                    killed.append(live[0])
            time.sleep(0.2)

    th = threading.Thread(target=killer, daemon=True)
    th.start()
    res = run_all(eng, tasks)
    th.join(5)
    assert killed and eng.retried >= 1
    assert all(r.metrics is not None for r in res)
    ref = execute(tasks[0])
    assert all(r.deterministic() == ref.deterministic() for r in res)


def test_cli_refuses_bad_arguments(tmp_path: Path) -> None:
    spec = _spec(tmp_path, SMALL)
    cli = [sys.executable, "-m", "pipeline.cli", "campaign", str(spec), "--out",
           str(tmp_path / "o")]
    for extra, words in ((["--runs", "0"], "--runs"), (["--jobs", "0"], "--jobs"),
                         (["--only", "9"], "--only"), (["--seed", "-1"], "--seed")):
        p = subprocess.run(cli + extra, capture_output=True, text=True, cwd=ROOT, timeout=120)
        assert p.returncode == 2 and words in p.stderr, p.stderr
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "thesis.tex").write_text("years of work")
    p = subprocess.run([*cli[:5], "--out", str(busy)], capture_output=True, text=True,
                       cwd=ROOT, timeout=120)
    assert p.returncode == 2 and "not a campaign's folder" in p.stderr
    assert (busy / "thesis.tex").read_text() == "years of work"
    bad = _spec(tmp_path, "scenarios: [x.yaml]\n", "bad.yaml")
    p = subprocess.run([*cli[:4], str(bad), "--out", str(tmp_path / "o")], capture_output=True,
                       text=True, cwd=ROOT, timeout=120)
    assert p.returncode == 2 and f"{bad}:1:" in p.stderr


# ----------------------------------------------------------------------------- Ray

RAY_SCRIPT = """\
set -u
ip link set lo up
export RAY_USAGE_STATS_ENABLED=0
{ray} start --head --node-ip-address=127.0.0.1 --port={port} --num-cpus=1 \\
    --include-dashboard=false --disable-usage-stats >{log} 2>&1 || exit 90
{py} -m pipeline.cli campaign {spec} --ray 127.0.0.1:{port} --out {out} --json
rc=$?
{ray} stop --force >>{log} 2>&1
exit $rc
"""


def _ray_ready() -> str | None:
    try:
        import ray  # noqa: F401
    except ImportError:
        return "Ray is not installed (pip install 'rowpilot[cluster]')"
    p = subprocess.run(["unshare", "-n", "true"], capture_output=True)
    if p.returncode != 0:
        return "no network namespace here (unshare -n): Ray would bind every interface"
    return None


@pytest.mark.slow
def test_ray_gives_the_local_runs_and_retries_a_killed_worker(tmp_path: Path) -> None:
    """A Ray cluster started as a user would (``ray start --head`` on 127.0.0.1, one
    worker, in a network namespace of the test's own so nothing listens beyond
    loopback): the same runs as the local engine, run for run, after one worker
    is killed in the middle of a run."""
    why = _ray_ready()
    if why:
        pytest.skip(why)
    spec = _spec(tmp_path, SMALL)
    bindir = Path(sys.executable).parent
    script = tmp_path / "ray.sh"
    script.write_text(RAY_SCRIPT.format(ray=bindir / "ray", py=sys.executable, port=6391,
                                        spec=spec, out=tmp_path / "ray", log=tmp_path / "ray.log"))
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen(["unshare", "-n", "bash", str(script)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    killed: list[int] = []
    deadline = time.monotonic() + 300
    while proc.poll() is None and not killed and time.monotonic() < deadline:
        for pid, _, cmd in _processes():
            if cmd.startswith(b"ray::execute"):
                time.sleep(1.0)  # into the run
                try:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                except ProcessLookupError:
                    pass
                break
        time.sleep(0.1)
    out, err = proc.communicate(timeout=600)
    assert proc.returncode in (0, 1), f"{out}\n{err}\n{(tmp_path / 'ray.log').read_text()}"
    summary = json.loads(out.strip().splitlines()[-1])
    assert killed, "no Ray worker was seen running a run"
    assert summary["engine"] == "ray" and summary["retried"] >= 1, summary
    local = _small_campaign(tmp_path, LocalEngine(2), "local")
    ray_doc = json.loads((tmp_path / "ray" / "report.json").read_text())
    ray_table = [(r["index"], r["passed"], {k: v for k, v in (r["metrics"] or {}).items()
                                            if k not in ("wall_s", "realtime_factor")})
                 for r in ray_doc["runs"]]
    local_json = json.loads(json.dumps(_table(local)))
    assert [list(x) for x in ray_table] == local_json


# ----------------------------------------------------------------------------- report


def _fake_result(tmp_path: Path, n: int = 60) -> object:
    """A campaign's result without its runs: known metrics, known failures."""
    from pipeline.campaign.campaign import CampaignResult

    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    recs = []
    for i in range(n):
        d = cs.draw(camp, 7, i)
        speed = float(d.values["drive.speed_mps"])
        rms = 0.002 + 0.002 * (speed - 1.5)  # fails above 2.5 m/s
        m = {"rms_m": rms, "plants_run_over_engaged": 0, "steered": True, "row_changes": 0}
        rec = judge(camp, d, RunResult(i, m))
        if not rec.passed:
            rec.kept = "failed"
            (tmp_path / "out" / "runs" / f"{i:05d}").mkdir(parents=True, exist_ok=True)
        recs.append(rec)
    return CampaignResult(camp, 7, "inline", recs, out=tmp_path / "out")


def test_the_report_counts_and_plots_what_failed(tmp_path: Path) -> None:
    from pipeline.campaign.report import failure_by_key, summary, write_report

    res = _fake_result(tmp_path)
    recs = res.records  # type: ignore[attr-defined]
    s = summary(res)  # type: ignore[arg-type]
    bad = sum(float(r.draw.values["drive.speed_mps"]) > 2.5 for r in recs)
    assert s["failed"] == bad and s["passed"] == 60 - bad
    assert s["pass_rate_ci95"] == list(wilson(60 - bad, 60))
    rows = failure_by_key(recs)["drive.speed_mps"]
    assert sum(r["runs"] for r in rows) == 60
    assert rows[0]["failed"] == 0 and rows[-1]["failed"] == rows[-1]["runs"]
    tyres = failure_by_key(recs)["machine.vehicle.tyre_width_m"]
    assert [r["label"] for r in tyres] == ["0.30", "0.45"]
    write_report(res, tmp_path / "out")  # type: ignore[arg-type]
    md = (tmp_path / "out" / "report.md").read_text()
    assert f"{60 - bad} passed, {bad} failed" in md


def test_the_report_opens_in_a_browser_on_its_own(tmp_path: Path) -> None:
    """Headless Chromium loads report.html from disk with nothing else: every plot
    decodes, no request leaves the page, the failed runs link to their folders."""
    from hil_tests.browser import browser_page
    from pipeline.campaign.report import write_report

    res = _fake_result(tmp_path)
    write_report(res, tmp_path / "out")  # type: ignore[arg-type]
    page_file = tmp_path / "out" / "report.html"
    with browser_page() as page:
        requests: list[str] = []
        errors: list[str] = []
        page.on("request", lambda r: requests.append(r.url))
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(page_file.as_uri())
        assert page.title().startswith("Campaign")
        widths = page.eval_on_selector_all("img", "els => els.map(e => e.naturalWidth)")
        assert widths and all(w > 100 for w in widths), widths
        hrefs = page.eval_on_selector_all("a", "els => els.map(e => e.getAttribute('href'))")
        text = page.inner_text("body")
    assert not errors
    assert all(u.startswith(("file://", "data:")) for u in requests), requests
    failed = [r for r in res.records if not r.passed]  # type: ignore[attr-defined]
    assert f"{len(failed)} failed" in text
    assert {f"runs/{r.draw.index:05d}/run.mcap" for r in failed} <= set(hrefs)


def test_a_small_float_is_written_as_a_number(tmp_path: Path) -> None:
    assert cs.yaml_float(1e-05) == "1.0e-05" and cs.yaml_float(2.5) == "2.5"
    assert float(cs.yaml_float(1.234e-7)) == 1.234e-7
    body = SMALL.replace("  - {key: machine.vehicle.tyre_width_m",
                         "  - {key: sim.wheel_slip_per_roll, kind: log_uniform, low: 0.00001, "
                         "high: 0.001}\n  - {key: machine.vehicle.tyre_width_m")
    camp = cs.load_campaign(_spec(tmp_path, body))
    for i in range(5):
        load_scenario(BASE, cs.draw(camp, 1, i).overrides())


class _Recorder:
    """An engine that must not be called, or that stops after ``stop_after`` runs."""

    name = "fake"
    retried = 0

    def __init__(self, stop_after: int | None = None) -> None:
        self.calls = 0
        self.stop_after = stop_after

    def run(self, tasks: object) -> object:
        for t in tasks:  # type: ignore[attr-defined]
            if self.stop_after is not None and self.calls >= self.stop_after:
                raise KeyboardInterrupt
            self.calls += 1
            yield RunResult(t.index, {"rms_m": 0.001, "plants_run_over_engaged": 0,
                                      "steered": True, "sim_s": 5.0})

    def close(self) -> None:
        pass


def test_draws_that_do_not_load_stop_the_campaign_before_any_run(tmp_path: Path) -> None:
    """Each key's extremes load, but a combination does not (fused without a line):
    every draw is loaded before the first run, and the spec's entry is named."""
    body = SMALL.replace("  - {key: machine.vehicle.tyre_width_m",
                         "  - {key: guidance.mode, kind: choice, values: [rows, fused]}\n"
                         "  - {key: guidance.rtk_line, kind: choice, values: [none, planted]}\n"
                         "  - {key: machine.vehicle.tyre_width_m")
    p = _spec(tmp_path, body)
    camp = cs.load_campaign(p)  # the probes pair (rows, none) and (fused, planted)
    eng = _Recorder()
    with pytest.raises(ConfigError) as ei:
        run_campaign(camp, eng, tmp_path / "o", runs=16)  # type: ignore[arg-type]
    assert eng.calls == 0 and f"{p}:" in str(ei.value) and "needs an RTK line" in str(ei.value)


def test_an_interrupted_campaign_reports_what_finished(tmp_path: Path) -> None:
    camp = cs.load_campaign(_spec(tmp_path, SMALL))
    with pytest.raises(KeyboardInterrupt):
        run_campaign(camp, _Recorder(stop_after=2), tmp_path / "o")  # type: ignore[arg-type]
    doc = json.loads((tmp_path / "o" / "report.json").read_text())
    assert doc["summary"]["runs"] == 2 and "interrupted after 2 of 4" in doc["summary"]["notes"][0]


def test_a_campaign_where_nothing_steers_fails(tmp_path: Path) -> None:
    from pipeline.campaign.campaign import CampaignResult
    from pipeline.campaign.report import campaign_problems

    body = SMALL.replace("pass:\n", "min_steered_share: 0.5\npass:\n").replace(
        "  - rms_m <= 0.004\n", "  - rms_after_acquisition_m <= 0.03\n")
    camp = cs.load_campaign(_spec(tmp_path, body))
    recs = [judge(camp, cs.draw(camp, 1, i), RunResult(i, {
        "steered": False, "plants_run_over_engaged": 0, "rms_after_acquisition_m": None}))
        for i in range(4)]
    assert all(r.passed for r in recs)
    probs = campaign_problems(CampaignResult(camp, 1, "x", recs))
    assert any("0 of 4 runs steered" in p for p in probs)
    assert any("applied to no run" in p for p in probs)


def test_reactions_on_the_safe_side_and_faults_after_the_end() -> None:
    from pipeline.campaign.campaign import _derived

    d = cs.Draw(0, BASE, {}, ({"kind": "rtk_loss", "at_s": "3"},
                              {"kind": "vcu_loss", "at_s": "500"}))
    m = {"sim_s": 8.0, "reaction_times_s": [
        {"kind": "rtk_loss", "at_s": 3.0, "reaction": "not_used_no_effect", "reaction_s": None},
        {"kind": "vcu_loss", "at_s": 500.0, "reaction": "disengaged", "reaction_s": None}]}
    assert _derived(m, d) == {"faults_injected": 1, "reactions_failed": 0}
    m["reaction_times_s"][0]["reaction"] = "engaged_during_fault"
    assert _derived(m, d)["reactions_failed"] == 1


def test_an_address_nothing_answers_at_is_refused_at_once() -> None:
    from pipeline.campaign.engine import _probe

    t0 = time.monotonic()
    for bad in ("127.0.0.1:1", "nonsense", "127.0.0.1:99999"):
        with pytest.raises(ConnectionError):
            _probe(bad)
    assert time.monotonic() - t0 < 5


def _fake_worker(task: object) -> RunResult:
    """A worker for the engine test: run 5 kills its process, every time."""
    idx = task.index  # type: ignore[attr-defined]
    if idx == 5:
        time.sleep(0.3)  # the run beside it is under way
        os._exit(3)
    time.sleep(1.0)
    return RunResult(idx, {"ok": idx})


def test_a_run_that_kills_its_worker_is_lost_alone(tmp_path: Path) -> None:
    from pipeline.campaign import engine as ce

    scen = load_scenario(BASE, SHORT)
    tasks = [ce.RunTask(i, scen) for i in range(8)]
    notes: list[str] = []
    eng = LocalEngine(2, notes.append, worker=_fake_worker)
    res = {r.index: r for r in run_all(eng, tasks)}
    assert res[5].metrics is None and "lost with its worker" in (res[5].error or "")
    assert res[5].attempts == ce.RUN_RETRIES + 1
    assert all(res[i].metrics == {"ok": i} for i in range(8) if i != 5)
    assert all(res[i].attempts <= 2 for i in range(8) if i != 5)
    assert notes and all("run again alone" in n for n in notes)


def test_the_output_folder_is_the_campaigns_alone(tmp_path: Path) -> None:
    from pipeline.campaign.report import write_file
    from pipeline.commands.campaign import MARKER, claim_folder

    ident = {"spec": "/s.yaml", "seed": 1, "runs": 4, "only": None}
    other = tmp_path / "other"
    other.mkdir()
    (other / "report.json").write_text("{}")  # someone's coverage report
    (other / "plots").mkdir()
    (other / "plots" / "mine.png").write_bytes(b"x")
    assert "not a campaign's folder" in (claim_folder(other, ident) or "")
    assert (other / "plots" / "mine.png").exists()
    out = tmp_path / "out"
    assert claim_folder(out, ident) is None and (out / MARKER).is_file()
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    (out / "report.html").symlink_to(victim)
    write_file(out / "report.html", "<html>")
    assert victim.read_text() == "keep me" and not (out / "report.html").is_symlink()
    (out / "runs").symlink_to(other)
    assert claim_folder(out, ident) is None  # the same campaign again: its runs cleared
    assert not (out / "runs").exists() and (other / "plots" / "mine.png").exists()
    assert "another campaign" in (claim_folder(out, {**ident, "only": [3]}) or "")
    f = tmp_path / "afile"
    f.write_text("")
    assert "cannot be made" in (claim_folder(f / "sub", ident) or "")
    link = tmp_path / "link"
    link.symlink_to(out)
    assert "symbolic link" in (claim_folder(link, ident) or "")
