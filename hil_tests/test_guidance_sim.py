"""Issue 6 in closed loop on the simulated field: RTK alone on an AB line,
vision and RTK fused through an RTK outage and through a gap in the rows,
the learned row-to-line bias saved and used on the next RTK-only pass, the
dual-antenna roll correction on a slope, and pure pursuit against 001's
``a*phi`` on paths A-D. The full tables: ``rowpilot sim-table`` (README)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.simulation.run import run_scenario

from .conftest import CONFIG

SCEN = CONFIG / "scenarios"


def test_rtk_ab_line_at_3_mps_within_2_cm() -> None:
    r = run_scenario(SCEN / "rtk-ab.yaml")
    assert r["rms_m"] <= 0.02, r
    assert r["disengagements"] == 0 and r["plants_run_over"] == 0
    assert r["mode_share"] == {"rtk": 1.0}


def test_fused_through_a_20_s_rtk_outage() -> None:
    r = run_scenario(SCEN / "fused-rtk-outage.yaml")
    assert r["rms_m"] <= 0.04, r
    assert r["disengagements"] == 0
    share = r["mode_share"]
    assert share["vision"] > 0.3 and share["fused"] > 0.3  # vision carried the outage
    (react,) = r["reaction_times_s"]
    assert react["reaction"] == "mode_vision" and react["reaction_s"] <= 1.0
    # the rows are 4 cm right of the planter's recorded line: the filter learns it
    assert r["learned_bias_m"] == pytest.approx(-0.04, abs=0.01)  # the curve taken out of vision


def test_fused_through_a_15_m_gap_in_the_rows() -> None:
    r = run_scenario(SCEN / "fused-gap.yaml")
    assert r["rms_m"] <= 0.04, r
    assert r["disengagements"] == 0
    assert r["mode_share"].get("rtk", 0) > 0.05  # RTK carried the gap


def test_learned_bias_is_saved_and_the_next_rtk_pass_follows_the_rows(tmp_path: Path) -> None:
    bias_file = tmp_path / "field-7-bias.json"
    learn = run_scenario(SCEN / "fused-rtk-outage.yaml", [
        "faults=[]", "drive.distance_m=60", f"machine.guidance.rtk.bias_file={bias_file}"])
    saved = json.loads(bias_file.read_text())
    assert saved["bias_m"] == pytest.approx(learn["learned_bias_m"], abs=1e-4)
    assert saved["bias_sigma_m"] < 0.02
    rtk_only = ["faults=[]", "drive.distance_m=60", "guidance.mode=rtk"]
    without = run_scenario(SCEN / "fused-rtk-outage.yaml", rtk_only)
    with_bias = run_scenario(SCEN / "fused-rtk-outage.yaml", [
        *rtk_only, f"machine.guidance.rtk.bias_file={bias_file}"])
    # RTK alone follows the planter's line, 4 cm off the rows; with the saved bias
    # it follows the rows
    assert without["rms_vs_rows_m"] > 0.025
    assert with_bias["rms_vs_rows_m"] < without["rms_vs_rows_m"] - 0.01
    assert with_bias["rms_vs_rows_m"] < 0.02


def test_dual_antenna_roll_keeps_rtk_on_the_line_on_a_slope() -> None:
    short = ["drive.distance_m=60"]
    with_roll = run_scenario(SCEN / "rtk-slope.yaml", short)
    no_roll = run_scenario(SCEN / "rtk-slope.yaml",
                           [*short, "machine_set=[guidance.rtk.roll_source=none]"])
    assert with_roll["rms_m"] <= 0.03
    assert no_roll["rms_m"] > 0.15  # 2.2 m antenna on 6 deg: 23 cm downhill


@pytest.mark.parametrize("path", ["a", "b", "c", "d"])
def test_pure_pursuit_no_worse_than_a_phi(path: str) -> None:
    """001's paths at 2 m/s (the table at 1, 2 and 3 m/s: README)."""
    f = SCEN / f"path-{path}.yaml"
    pp = run_scenario(f, ["guidance.law=pure_pursuit"])
    seed = run_scenario(f, ["guidance.law=proportional"])
    assert pp["rms_m"] <= seed["rms_m"] * 1.05, (pp["rms_m"], seed["rms_m"])
    assert pp["plants_run_over"] <= seed["plants_run_over"]
    assert pp["disengagements"] == 0


def test_record_a_pass_then_follow_it_on_rtk(tmp_path: Path) -> None:
    """Pass 1 steers on the rows and records the path driven; pass 2 follows the
    recording on RTK alone (no camera), as a user drives the next season's pass."""
    rec = tmp_path / "pass1.csv"
    first = run_scenario(SCEN / "path-c.yaml", [
        "drive.distance_m=80", f"machine.guidance.rtk.record_path={rec}"])
    rows = rec.read_text().splitlines()
    assert rows[0] == "lat_deg,lon_deg" and len(rows) > 60  # 0.5 m apart at least
    follow = run_scenario(SCEN / "path-c.yaml", [
        "drive.distance_m=70", "guidance.mode=rtk", "guidance.rtk_line=machine",
        f"machine.guidance.rtk.line={{kind: path, file: {rec}}}"])
    assert follow["mode_share"] == {"rtk": 1.0} and follow["disengagements"] == 0
    # the recorded track is pass 1's (within its error) plus RTK noise on both passes
    assert follow["rms_vs_rows_m"] <= first["rms_m"] + 0.02


def test_a_line_that_goes_back_on_itself_is_refused(tmp_path: Path) -> None:
    """Two passes recorded into one file join with a U-turn in one point; following
    it would turn the machine round over the crop. It is refused by name, exit 1."""
    import subprocess
    import sys

    from pipeline.config.machine import LineConfig
    from pipeline.guidance.lines import LineError, build_line, write_path_csv

    one = [(41.5749, -93.7506 + 6e-6 * k) for k in range(100)]
    f = tmp_path / "two-passes.csv"
    write_path_csv(f, one + one)
    with pytest.raises(LineError, match="goes back on itself"):
        build_line(LineConfig(kind="path", file=f), "tangent")
    write_path_csv(tmp_path / "one.csv", one)
    build_line(LineConfig(kind="path", file=tmp_path / "one.csv"), "tangent")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "sim", "--scenario",
                        str(SCEN / "rtk-ab.yaml"), "--set", "guidance.rtk_line=machine",
                        "--set", f"machine.guidance.rtk.line={{kind: path, file: {f}}}"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 1 and "goes back on itself" in r.stderr, r.stderr[-500:]


def test_far_off_the_line_it_neither_engages_nor_stays_engaged() -> None:
    """1.5 m off the line (more than safety.max_offset_m): engaging is refused, with
    the reason (the disengaging half: test_guidance.py)."""
    from pipeline.simulation.run import SimRun, load_scenario

    run = SimRun(load_scenario(SCEN / "rtk-ab.yaml",
                               ["drive.distance_m=20", "drive.start_offset_m=1.5"]))
    run.run()
    assert "ENGAGED" not in run.ticks.state
    assert any(code == "off_line" and sev == "no_entry" for _, code, sev in run.ticks.events)


def test_a_second_pass_is_recorded_beside_the_first_not_into_it(tmp_path: Path) -> None:
    rec = tmp_path / "pass.csv"
    over = ["drive.distance_m=30", f"machine.guidance.rtk.record_path={rec}"]
    run_scenario(SCEN / "path-c.yaml", over)
    first = rec.read_text()
    run_scenario(SCEN / "path-c.yaml", over)  # from the same start: 30 m from the end
    assert rec.read_text() == first
    second = tmp_path / "pass.1.csv"
    assert second.read_text().splitlines()[0] == "lat_deg,lon_deg"
    assert len(second.read_text().splitlines()) > 40
