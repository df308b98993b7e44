"""Recording to MCAP and replaying bit for bit: the committed recording, fresh
recordings of the simulator, a writer killed mid-run, rotation and the disk
cap, and a full disk that must stop the recording and not the steering.

The committed recording ``hil_tests/data/replay-fused.mcap`` comes from
``make replay-fixture`` (config/scenarios/replay-fixture.yaml); regenerate it
when a change is meant to alter the step's outputs.
"""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from drivers.mcap_frames import TOPIC as FRAME_TOPIC
from pipeline.config.machine import RecordingConfig
from pipeline.config.scenario import load_scenario
from pipeline.recording import recorder as rc
from pipeline.recording.replay import first_difference, replay
from pipeline.simulation.run import SimRun

from .conftest import CONFIG, ROOT
from .helpers import mock_service

FIXTURE = ROOT / "hil_tests" / "data" / "replay-fused.mcap"
SCEN = CONFIG / "scenarios"


def cli(*args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DEPTHAI_LEVEL": "error"}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT)


def test_committed_recording_replays_bit_for_bit() -> None:
    r = cli("replay", str(FIXTURE), "--check")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "ticks identical to the recording" in r.stdout
    rec = rc.read([FIXTURE])
    ticks = [m for t, _, m in rec.messages if t == rc.TICK_TOPIC]
    modes = {m["outputs"]["guidance"]["mode"] for m in ticks}
    assert {"fused", "vision"} <= modes  # the recording spans the RTK float
    assert rec.truncated is None


def test_a_changed_step_is_caught_with_its_tick_and_field(monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    from pipeline.step import Pipeline

    real = Pipeline.step

    def nudged(self, state, inp, now):  # type: ignore[no-untyped-def]
        s, out = real(self, state, inp, now)
        if out.tick == 7:
            cmd = dataclasses.replace(out.command,
                                      target_angle_deg=out.command.target_angle_deg + 1e-12)
            out = dataclasses.replace(out, command=cmd)
        return s, out

    monkeypatch.setattr(Pipeline, "step", nudged)
    res = replay([FIXTURE])
    assert res.mismatch is not None
    assert res.mismatch.tick == 7 and res.mismatch.field == "outputs.command.target_angle_deg"
    assert "tick 7" in str(res.mismatch)


def test_first_difference_names_the_path() -> None:
    a = {"x": 1, "g": {"events": [{"code": "a"}, {"code": "b"}]}}
    assert first_difference(a, json.loads(json.dumps(a))) is None
    b = {"x": 1, "g": {"events": [{"code": "a"}, {"code": "c"}]}}
    assert first_difference(a, b)[0] == "outputs.g.events[1].code"  # type: ignore[index]
    assert first_difference({"v": 1.0}, {"v": 1})[0] == "outputs.v"  # type: ignore[index]


def test_fresh_sim_recording_is_foxglove_readable_and_replays(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    scen = load_scenario(SCEN / "fused-rtk-outage.yaml",
                         ["drive.distance_m=12", "faults=[{at_s: 3, kind: camera_loss, "
                          "duration_s: 1}]"])
    SimRun(scen, record=out).run()
    from mcap.reader import make_reader

    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas["foxglove.RawImage"] == "jsonschema"
        assert schemas["foxglove.LocationFix"] == "jsonschema"
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert summary.chunk_indexes and all(ci.compression == "zstd"
                                             for ci in summary.chunk_indexes)
        fix = next(json.loads(m.data) for _, ch, m in reader.iter_messages(topics=["/gnss/fix"]))
    assert 41 < fix["latitude"] < 42 and len(fix["position_covariance"]) == 9
    res = replay([out])
    assert res.mismatch is None and res.ticks > 20


def test_killed_writer_leaves_a_readable_file(tmp_path: Path) -> None:
    out = tmp_path / "killed.mcap"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "DEPTHAI_LEVEL": "error"}
    p = subprocess.Popen([sys.executable, "-m", "pipeline.cli", "sim", "--scenario",
                          str(SCEN / "path-c.yaml"), "--set", "drive.distance_m=400",
                          "--record", str(out), "--json"], env=env, cwd=ROOT,
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 3e6):
        time.sleep(0.1)
    p.send_signal(signal.SIGKILL)
    p.wait(10)
    rec = rc.read([out])
    ticks = [m for t, _, m in rec.messages if t == rc.TICK_TOPIC]
    assert len(ticks) > 5
    assert rec.truncated is not None  # no footer: read up to the last complete chunk
    res = replay([out])  # what was kept replays too
    assert res.mismatch is None and res.ticks == len(ticks)


def _mock_run(recorder: rc.Recorder, ticks: int) -> list[bool]:
    svc, _clk = mock_service()
    svc.recorder = recorder
    sent: list[bool] = []

    def count(service, inputs, outputs):  # type: ignore[no-untyped-def]
        sent.append(True)
        if outputs.tick >= ticks:
            service.request_stop("test")

    svc.hooks.append(count)
    assert svc.run(install_signals=False) == 0
    return sent


def test_rotation_and_cap_delete_the_oldest(tmp_path: Path) -> None:
    svc, _ = mock_service()
    m = svc.pipeline.machine
    # old sessions in the folder, the oldest first to go
    for i in range(3):
        f = tmp_path / f"rowpilot-20250101-00000{i}-000.mcap"
        f.write_bytes(b"x" * 40_000)
        os.utime(f, (1_000_000 + i, 1_000_000 + i))
    cfg = RecordingConfig(enabled=True, dir=tmp_path, max_file_mb=0.05, max_total_mb=0.12,
                          chunk_kb=16, flush_every_s=0.5)
    r = rc.Recorder(cfg, m, None)
    _mock_run(r, 300)
    assert len(r.stats.files) >= 3  # rotated by size
    left = sorted(tmp_path.glob("rowpilot-*.mcap"))
    assert sum(p.stat().st_size for p in left) <= 0.12 * rc.MB + 0.05 * rc.MB * 1.5
    assert tmp_path / "rowpilot-20250101-000000-000.mcap" in r.stats.deleted
    assert r.stats.error is None


def test_rotated_files_of_a_session_replay_in_order(tmp_path: Path) -> None:
    out = tmp_path / "rot.mcap"
    scen = load_scenario(SCEN / "rtk-ab.yaml", ["drive.distance_m=30"])
    run = SimRun(scen, record=out)
    assert run.recorder is not None
    run.recorder.cfg = dataclasses.replace(run.recorder.cfg, max_file_mb=0.6)
    run.run()
    files = run.recorder.stats.files
    assert len(files) >= 2
    res = replay(files)
    assert res.mismatch is None
    with pytest.raises(Exception, match="first file"):
        replay(files[1:])


def test_full_disk_stops_the_recording_not_the_steering() -> None:
    svc, _ = mock_service()
    r = rc.Recorder(RecordingConfig(enabled=True, chunk_kb=16, flush_every_s=0.2),
                    svc.pipeline.machine, None, file=Path("/dev/full"))
    if not Path("/dev/full").exists():
        pytest.skip("no /dev/full here")
    sent = _mock_run(r, 40)
    assert len(sent) == 40  # every tick ran and sent its command
    assert r.failed and r.stats.error is not None and "No space" in r.stats.error


def test_frames_are_recorded_once_each(tmp_path: Path) -> None:
    rec = rc.read([FIXTURE])
    seqs = [m["rowpilot_seq"] for t, _, m in rec.messages if t == FRAME_TOPIC]
    assert len(seqs) == len(set(seqs)) > 10


def test_the_daemon_records_where_its_machine_file_says(tmp_path: Path) -> None:
    """``rowpilot run`` on mock devices with recording on: the file is written, closed
    on exit, and replays bit for bit (the vision built from the camera's calibration)."""
    m = tmp_path / "machine.yaml"
    m.write_text(f"extends: {CONFIG / 'mock.yaml'}\n"
                 f"recording: {{enabled: true, dir: {tmp_path / 'rec'}}}\n")
    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "run", "--config", str(m),
                        "--duration", "2"], capture_output=True, text=True, timeout=120,
                       env={**os.environ, "PYTHONPATH": str(ROOT), "DEPTHAI_LEVEL": "error"},
                       cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    files = sorted((tmp_path / "rec").glob("rowpilot-*.mcap"))
    assert len(files) == 1
    rec = rc.read(files)
    assert rec.truncated is None  # closed properly on exit
    ticks = [msg for t, _, msg in rec.messages if t == rc.TICK_TOPIC]
    assert 6 <= len(ticks) <= 12
    assert json.loads(rec.meta["calibration"])["fx_px"] > 0
    res = replay(files)
    assert res.mismatch is None and res.ticks == len(ticks)
