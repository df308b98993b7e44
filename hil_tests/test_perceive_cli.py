"""``rowpilot perceive`` as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from .conftest import ROOT
from .scenes import TRACTOR, field, machine, render


def perceive(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "perceive", *args], cwd=ROOT,
                          capture_output=True, text=True, env={"DEPTHAI_LEVEL": "error",
                                                               "PATH": "/usr/bin:/bin"})


def test_json_and_png(tmp_path: Path) -> None:
    frame = render(machine(str(TRACTOR)), field(), 0.1, 0.0)
    npy = tmp_path / "frame.npy"
    np.save(npy, frame.data)
    png = tmp_path / "out.png"
    r = perceive("--config", str(TRACTOR), "--disparity", str(npy), "--json", "--repeat", "3",
                 "--png", str(png))
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert set(out) == {"mode", "found", "reason", "nav_point_m", "bearing_rad", "heading_rad",
                        "quality", "ms_per_frame"}
    assert out["mode"] == "rows" and out["found"] is True and out["reason"] == "ok"
    assert abs(out["nav_point_m"][1] + 0.1) < 0.02
    assert png.stat().st_size > 10_000


def test_float_pixels_frame(tmp_path: Path) -> None:
    frame = render(machine(str(TRACTOR)), field(), -0.05, 1.0)
    npy = tmp_path / "f.npy"
    np.save(npy, frame.data.astype(np.float32) / 8)
    r = perceive("--config", str(TRACTOR), "--disparity", str(npy), "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["found"] is True


def test_a_frame_without_rows_says_why(tmp_path: Path) -> None:
    frame = render(machine(str(TRACTOR)), field(rows_each_side=0))
    npy = tmp_path / "bare.npy"
    np.save(npy, frame.data)
    r = perceive("--config", str(TRACTOR), "--disparity", str(npy), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["found"] is False and out["reason"] == "flat_map"
    r = perceive("--config", str(TRACTOR), "--disparity", str(npy))
    assert r.returncode == 0 and "reason: flat_map" in r.stdout


def test_bad_frames_exit_1_with_a_message(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npy"
    np.save(bad, np.zeros((400, 640), np.uint16))
    r = perceive("--config", str(TRACTOR), "--disparity", str(bad), "--json")
    assert r.returncode == 1 and "all pixels are invalid" in r.stderr
    np.save(bad, np.zeros((4, 4, 4), np.float32))
    r = perceive("--config", str(TRACTOR), "--disparity", str(bad))
    assert r.returncode == 1 and "not a 2-D array" in r.stderr
    np.save(bad, np.zeros((400, 640), np.int32))
    r = perceive("--config", str(TRACTOR), "--disparity", str(bad))
    assert r.returncode == 1 and "dtype" in r.stderr
    r = perceive("--config", str(TRACTOR), "--disparity", str(tmp_path / "missing.npy"))
    assert r.returncode == 1 and "cannot read" in r.stderr
    r = perceive("--config", str(TRACTOR), "--disparity", str(bad), "--mode", "edge")
    assert r.returncode == 1


def test_edge_mode_on_the_tractor_config_is_refused(tmp_path: Path) -> None:
    frame = render(machine(str(TRACTOR)), field())
    npy = tmp_path / "f.npy"
    np.save(npy, frame.data)
    r = perceive("--config", str(TRACTOR), "--disparity", str(npy), "--mode", "edge")
    assert r.returncode == 1 and "no perception.edge section" in r.stderr
