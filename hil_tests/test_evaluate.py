"""``rowpilot evaluate``: cross-track statistics on tracks with known errors
(x/y and lat/lon CSVs, passes back and forth at two speeds), 001's error
budget, bad input, a simulator recording against its RTK line and the rows,
and a real RTK receiver log (gpsd's nmea-rtk.log, Trimble, BSD-2-Clause)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.evaluation.evaluate import Line, Stats, budget, evaluate, track_from_rows
from pipeline.guidance.lines import LocalFrame
from pipeline.simulation.run import run_scenario

from .conftest import CONFIG, ROOT, shared

A = (41.5749, -93.7506)


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DEPTHAI_LEVEL": "error"}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "evaluate", *args],
                          capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)


def back_and_forth(rng: np.random.Generator) -> tuple[list[tuple[float, ...]], np.ndarray]:
    """Two 100 m passes along y = 0 (east at 1.5 m/s, back west at 3.0 m/s) with a
    headland turn 6 m off the line between them; returns rows and the true errors."""
    rows: list[tuple[float, ...]] = []
    errs = []
    t = 0.0
    for x in np.arange(0, 100, 0.15):  # 1.5 m/s at 10 Hz
        e = 0.03 * math.sin(x / 7) + 0.01 * rng.standard_normal()
        rows.append((t, float(x), e, 1.5))
        errs.append(e)
        t += 0.1
    for k in range(30):  # the turn, far off the line
        a = math.pi * k / 30
        rows.append((t, 100 + 3 * math.sin(a), 3 - 3 * math.cos(a) + 0.5, 1.5))
        t += 0.1
    for x in np.arange(100, 0, -0.3):  # back at 3 m/s; left of travel is south (-y)
        e = 0.05 * math.sin(x / 5)
        rows.append((t, float(x), -e, 3.0))
        errs.append(e)
        t += 0.1
    return rows, np.array(errs)


def test_known_errors_per_pass_and_speed() -> None:
    rows, _ = back_and_forth(np.random.default_rng(2))
    tr = track_from_rows("xy+speed", rows, None)
    ev = evaluate(tr, Line.through(0, 0, 100, 0), speed_bin_mps=0.5)
    assert len(ev.passes) == 2
    (_, d1, v1, s1), (_, d2, v2, s2) = ev.passes
    assert (d1, d2) == ("A->B", "B->A") and (v1, v2) == (1.5, 3.0)
    # against A->B, pass 2's error is its own left offset negated: the same magnitude
    e1 = np.array([r[2] for r in rows[:len(np.arange(0, 100, 0.15))]])
    assert s1.n >= len(e1) - 2  # the samples at the turn's edge may go
    assert s1.rms_m == pytest.approx(float(np.sqrt((e1 ** 2).mean())), abs=5e-4)
    assert s1.p95_abs_m == pytest.approx(float(np.percentile(np.abs(e1), 95)), abs=1e-3)
    assert s2.max_abs_m == pytest.approx(0.05, abs=2e-3)
    assert {(lo, hi) for lo, hi, _ in ev.by_speed} == {(1.5, 2.0), (3.0, 3.5)}
    assert ev.samples_used == s1.n + s2.n < ev.samples_total  # the turn is left out


def test_lat_lon_track_matches_the_xy_one() -> None:
    rows, _ = back_and_forth(np.random.default_rng(3))
    frame = LocalFrame(*A)
    ll = [(t, *frame.to_geodetic(x, y), v) for t, x, y, v in rows]
    tr = track_from_rows("latlon+speed", ll, frame)
    ev_ll = evaluate(tr, Line.through(0, 0, *frame.to_local(*frame.to_geodetic(100.0, 0.0))))
    ev_xy = evaluate(track_from_rows("xy+speed", rows, None), Line.through(0, 0, 100, 0))
    assert ev_ll.overall.rms_m == pytest.approx(ev_xy.overall.rms_m, abs=1e-4)


def test_error_budget_eq16() -> None:
    b = budget(0.05, 0.03, 0.0)
    assert b is not None and b["guidance_rms_m"] == pytest.approx(0.04)
    b = budget(0.02, 0.03, 0.01)
    assert b is not None and math.isnan(b["guidance_rms_m"]) and b["exceeds_measured"] == 1.0
    assert budget(0.02, None, None) is None
    assert Stats.of(np.zeros(0)).n == 0


def test_cli_csv_json_png_and_bad_input(tmp_path: Path) -> None:
    rows, _ = back_and_forth(np.random.default_rng(4))
    frame = LocalFrame(*A)
    csv = tmp_path / "track.csv"
    lines = ["t_s,lat_deg,lon_deg,speed_mps"]
    lines += [f"{t:.2f},{la:.9f},{lo:.9f},{v}" for t, x, y, v in rows
              for la, lo in [frame.to_geodetic(x, y)]]
    lines.insert(50, "12.3,not-a-number,-93.75,1.5")
    lines.insert(60, "12.4,nan,-93.75,1.5")
    csv.write_text("\n".join(lines) + "\n")
    b = frame.to_geodetic(100.0, 0.0)
    r = cli(str(csv), "--line", f"{A[0]},{A[1]},{b[0]},{b[1]}", "--json",
            "--receiver-rms-m", "0.01", "--png", str(tmp_path / "ev"))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert set(d["overall"]) >= {"n", "mean_abs_m", "std_m", "rms_m", "p95_abs_m", "max_abs_m"}
    assert [x["speed_min_mps"] for x in d["by_speed"]] == [1.5, 3.0]
    assert d["rejected_rows"] == 2 and d["budget"]["receiver_rms_m"] == 0.01
    for name in ("trajectory", "error", "cdf"):
        assert (tmp_path / f"ev-{name}.png").stat().st_size > 5000
    table = cli(str(csv), "--line", f"{A[0]},{A[1]},{b[0]},{b[1]}")
    assert "| pass 1 A->B at 1.50 m/s |" in table.stdout
    # bad input: clear errors, exit 1
    bad = tmp_path / "bad.csv"
    bad.write_text("time,lat,lon\n1,2,3\n")
    r = cli(str(bad), "--line", "1,2,3,4")
    assert r.returncode == 1 and "expected t_s,lat_deg,lon_deg" in r.stderr
    r = cli(str(csv), "--line", "1,2,3")
    assert r.returncode == 1 and "not four" in r.stderr
    r = cli(str(csv), "--line-xy", "0,0,100,0")
    assert r.returncode == 1 and "needs --line" in r.stderr


def test_recording_against_its_rtk_line_and_the_rows(tmp_path: Path) -> None:
    rec = tmp_path / "rtk.mcap"
    truth = run_scenario(CONFIG / "scenarios" / "rtk-ab.yaml",
                         ["drive.distance_m=60"], record=rec)
    r = cli(str(rec), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["reference"].startswith("machine's RTK line")
    # the GNSS-measured error is the true one plus the receiver's 1.2 cm noise
    meas = d["overall"]["rms_m"]
    assert truth["rms_m"] <= meas <= math.hypot(truth["rms_m"], 0.012) + 0.006
    rows = tmp_path / "rows.mcap"
    run_scenario(CONFIG / "scenarios" / "path-c.yaml", ["drive.distance_m=40"], record=rows)
    r = cli(str(rows), "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert d["reference"].startswith("rows") and 0 < d["overall"]["rms_m"] < 0.06


def test_real_rtk_receiver_log() -> None:
    """The log walks a few metres on RTK float, then stands on RTK fixed: a pass of
    the walk against the line it starts along, and the standing part rejected."""
    log = shared("nmea", "gpsd", "nmea-rtk.log")
    from drivers.nmea import NmeaReader

    fixes = [f for f in NmeaReader().feed(log.read_bytes(), 0) if f.has_position]
    a, b = fixes[0], fixes[10]  # the first second of the walk, 1.2 m east
    r = cli(str(log), "--line", f"{a.lat_deg},{a.lon_deg},{b.lat_deg},{b.lon_deg}",
            "--min-pass-m", "1", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    o = d["overall"]
    assert 5 <= o["n"] < d["samples_total"] and o["max_abs_m"] < 1.0
    assert o["p95_abs_m"] <= o["max_abs_m"]
    # RTK fixed only: the receiver stands still, nothing to evaluate (exit 1, said why)
    r = cli(str(log), "--line", f"{a.lat_deg},{a.lon_deg},{b.lat_deg},{b.lon_deg}",
            "--min-quality", "4")
    assert r.returncode == 1 and "no sample is on a pass" in r.stderr
