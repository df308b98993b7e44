"""The recording side of the daemon's shell never hangs and never dies silently.

A writer thread that raises (a bug encoding a tick) stops the recording, counted
and logged once, keeps what it wrote readable, and the loop's ``write_tick``
neither raises nor blocks; a writer stuck in a hung disk write never holds
``close`` past its timeout, nor the PathRecorder's stuck fsync its ``close``; so
the daemon's shutdown keeps to SHUTDOWN_BUDGET_S.

Every wait here is bounded (``_within``): a regression fails the test instead of
hanging the suite.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from drivers.samples import GnssFix
from pipeline.config.machine import RecordingConfig
from pipeline.guidance import record as pr
from pipeline.guidance.lines import read_path_csv
from pipeline.recording import recorder as rc
from pipeline.service import SHUTDOWN_BUDGET_S

from .helpers import mock_machine, mock_service

MARGIN_S = 0.2  # a loaded 2-core box: scheduling, not waiting
FAIL_AT = 6  # the writer fails on this tick (1-based): 5 ticks written before


def _within(limit_s: float, fn: Callable[[], Any]) -> float:
    """Run ``fn`` in a helper thread; fail (not hang) if it takes over ``limit_s``.
    Returns how long it took."""
    box: dict[str, Any] = {}

    def run() -> None:
        try:
            fn()
        except BaseException as exc:  # shown by the assert below
            box["exc"] = exc

    t0 = time.monotonic()
    th = threading.Thread(target=run, name="test-bounded", daemon=True)
    th.start()
    th.join(limit_s)
    took = time.monotonic() - t0
    assert not th.is_alive(), f"still blocked after {limit_s:.2f} s"
    if "exc" in box:
        raise box["exc"]
    return took


def _wait_for(cond: Callable[[], bool], limit_s: float = 3.0) -> None:
    deadline = time.monotonic() + limit_s
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


@pytest.fixture(scope="module")
def ticks() -> list[tuple[Any, Any]]:
    """(inputs, outputs) of real ticks of the service on mock devices."""
    svc, _ = mock_service()
    got: list[tuple[Any, Any]] = []

    def keep(service, inputs, outputs):  # type: ignore[no-untyped-def]
        got.append((inputs, outputs))
        if len(got) >= 12:
            service.request_stop("test")

    svc.hooks.append(keep)
    assert svc.run(install_signals=False) == 0
    return got


@pytest.fixture
def release() -> Iterator[threading.Event]:
    """An event stuck writers wait on; set at the end so their threads end."""
    ev = threading.Event()
    yield ev
    ev.set()


def _recorder(path: Path, block_when_full: bool = False) -> rc.Recorder:
    cfg = RecordingConfig(enabled=True, chunk_kb=16, flush_every_s=0.2)
    return rc.Recorder(cfg, mock_machine(), None, file=path, block_when_full=block_when_full)


def _stick_writer(monkeypatch: pytest.MonkeyPatch, release: threading.Event, after: int = 0
                  ) -> threading.Event:
    """The writer writes ``after`` ticks, then hangs in the next (a hung disk write)
    until ``release``, which it then leaves unwritten."""
    entered = threading.Event()
    real = rc.Recorder._write_tick
    calls = [0]

    def hung(self: rc.Recorder, inputs: Any, outputs: Any) -> None:
        calls[0] += 1
        if calls[0] <= after:
            real(self, inputs, outputs)
            return
        entered.set()
        release.wait(10)

    monkeypatch.setattr(rc.Recorder, "_write_tick", hung)
    return entered


# --------------------------------------------------------------------------- a failing writer


@pytest.mark.parametrize("error", [RuntimeError("encoder bug"), KeyError("guidance")])
def test_a_writer_error_stops_the_recording_counted_and_keeps_the_file(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture,
        ticks: list[tuple[Any, Any]], error: Exception) -> None:
    real = rc.outputs_plain
    calls = [0]

    def failing(out: Any) -> dict[str, Any]:
        calls[0] += 1
        if calls[0] == FAIL_AT:
            raise error
        return real(out)

    monkeypatch.setattr(rc, "outputs_plain", failing)
    out = tmp_path / "fails.mcap"
    r = _recorder(out)
    caplog.set_level(logging.ERROR, logger="rowpilot.recording")
    worst = 0.0
    for inputs, outputs in ticks[:FAIL_AT]:
        t0 = time.monotonic()
        r.write_tick(inputs, outputs)  # never raises
        worst = max(worst, time.monotonic() - t0)
    _wait_for(lambda: r.failed)
    assert not r.healthy
    assert r.failed_reason is not None and type(error).__name__ in r.failed_reason
    assert r.stats.writer_errors == 1 and r.stats.error == r.failed_reason
    for inputs, outputs in ticks[FAIL_AT:] * 10:  # the loop goes on: dropped and counted
        t0 = time.monotonic()
        r.write_tick(inputs, outputs)
        worst = max(worst, time.monotonic() - t0)
    assert worst < MARGIN_S  # the loop only queues (0.1 ms), never waits for the writer
    assert r.stats.stopped_ticks == len(ticks[FAIL_AT:]) * 10
    assert r._queue.qsize() == 0  # nothing piles up for a writer that is gone
    took = _within(2.0, r.close)
    assert took < rc.RECORDER_CLOSE_TIMEOUT_S
    assert r.stats.close_timeouts == 0
    logged = [x for x in caplog.records if x.name == "rowpilot.recording"
              and x.levelno >= logging.ERROR]
    assert len(logged) == 1 and logged[0].exc_info is not None  # once, with the traceback
    rec = rc.read([out])  # what was written before the failure: finished and readable
    assert rec.truncated is None
    written = [m["tick"] for t, _, m in rec.messages if t == rc.TICK_TOPIC]
    assert written == [o.tick for _, o in ticks[:FAIL_AT - 1]]
    assert len(list(rc.iter_ticks(rec))) == FAIL_AT - 1


def test_an_error_opening_the_file_is_counted_too(tmp_path: Path,
                                                  ticks: list[tuple[Any, Any]]) -> None:
    r = _recorder(tmp_path / "a-folder.mcap")
    (tmp_path / "a-folder.mcap").mkdir()  # open() fails: IsADirectoryError
    for inputs, outputs in ticks[:3]:
        r.write_tick(inputs, outputs)
    _wait_for(lambda: r.failed)
    _within(2.0, r.close)
    assert r.stats.writer_errors == 1 and "IsADirectoryError" in (r.failed_reason or "")
    assert r.stats.ticks == 0


# --------------------------------------------------------------------------- a stuck writer


@pytest.mark.parametrize("timeout_s", [0.2, None])
def test_close_gives_up_on_a_stuck_writer_within_its_timeout(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, release: threading.Event,
        ticks: list[tuple[Any, Any]], timeout_s: float | None) -> None:
    entered = _stick_writer(monkeypatch, release, after=2)
    out = tmp_path / "stuck.mcap"
    r = _recorder(out)
    for inputs, outputs in ticks[:3]:
        r.write_tick(inputs, outputs)
    assert entered.wait(3)  # two ticks written, hung in the third
    t0 = time.monotonic()
    for _ in range(rc.QUEUE_TICKS + 10):  # the queue fills: the loop drops, never waits
        r.write_tick(*ticks[1])
    assert time.monotonic() - t0 < MARGIN_S
    assert r.stats.dropped_ticks == 10
    monkeypatch.setattr(rc, "RECORDER_STALL_S", 0.0)
    assert not r.healthy and r.failed_reason is None  # stuck, not (yet) stopped
    limit = rc.RECORDER_CLOSE_TIMEOUT_S if timeout_s is None else timeout_s
    took = _within(limit + 2.0, lambda: r.close(timeout_s))
    assert limit - 0.01 <= took < limit + MARGIN_S
    assert r.stats.close_timeouts == 1
    assert r.failed and (r.failed_reason or "").startswith("writer stuck")
    t0 = time.monotonic()
    r.write_tick(*ticks[3])  # after close: counted, not queued
    assert time.monotonic() - t0 < MARGIN_S and r.stats.stopped_ticks == 1
    release.set()  # the disk comes back: the writer finishes the file on its own
    thread = r._thread
    assert thread is not None
    thread.join(3)
    assert not thread.is_alive()
    assert r.stats.stopped_ticks == 1 + rc.QUEUE_TICKS  # what was queued, counted
    rec = rc.read([out])  # the two ticks written before: finished and readable
    assert rec.truncated is None
    assert [m["tick"] for t, _, m in rec.messages if t == rc.TICK_TOPIC] == \
        [o.tick for _, o in ticks[:2]]


def test_a_blocking_recorder_waits_for_a_stuck_writer_only_so_long(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, release: threading.Event,
        ticks: list[tuple[Any, Any]]) -> None:
    entered = _stick_writer(monkeypatch, release)
    monkeypatch.setattr(rc, "RECORDER_BLOCKING_TIMEOUT_S", 0.3)
    r = _recorder(tmp_path / "sim.mcap", block_when_full=True)
    r.write_tick(*ticks[0])
    assert entered.wait(3)
    for _ in range(rc.QUEUE_TICKS):
        r.write_tick(*ticks[1])
    took = _within(3.0, lambda: r.write_tick(*ticks[2]))  # no room: waits, then gives up
    assert 0.29 <= took < 0.3 + MARGIN_S
    assert r.failed and (r.failed_reason or "").startswith("writer stuck")
    assert _within(1.0, lambda: r.write_tick(*ticks[3])) < MARGIN_S
    took = _within(3.0, r.close)  # the blocking default: RECORDER_BLOCKING_TIMEOUT_S
    assert took < 0.3 + MARGIN_S and r.stats.close_timeouts == 1


# --------------------------------------------------------------------------- the path recorder


def _fix(seq: int, lat: float) -> GnssFix:
    return GnssFix(t_rx_ns=seq, seq=seq, time_utc=None, lat_deg=lat, lon_deg=-88.2,
                   alt_m=200.0, quality=4, satellites=12, hdop=0.8, age_s=1.0,
                   speed_mps=2.0, course_deg=0.0, heading_deg=0.0, sigma_lat_m=0.01,
                   sigma_lon_m=0.01, sigma_alt_m=0.02, roll_deg=0.0)


def _path_tick(p: pr.PathRecorder, seq: int, lat: float, t_s: float) -> None:
    inputs = SimpleNamespace(fix=_fix(seq, lat), t_ns=int(t_s * 1e9))
    out = SimpleNamespace(inputs_alive=(True, True, True, True))
    p(None, inputs, out)  # type: ignore[arg-type]


def _stick_fsync(monkeypatch: pytest.MonkeyPatch, release: threading.Event
                 ) -> threading.Event:
    entered = threading.Event()

    def hung(fd: int) -> None:
        entered.set()
        release.wait(10)

    monkeypatch.setattr(os, "fsync", hung)  # the disk hangs: every fsync, in any thread
    return entered


@pytest.mark.parametrize("timeout_s", [0.2, None])
def test_path_recorder_close_gives_up_on_a_stuck_fsync(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, release: threading.Event,
        timeout_s: float | None) -> None:
    entered = _stick_fsync(monkeypatch, release)
    path = tmp_path / "pass.csv"
    p = pr.PathRecorder(path, mock_machine())
    _path_tick(p, 1, 40.1, 3.0)  # the first point, and the first sync: it hangs
    assert entered.wait(3)
    t0 = time.monotonic()
    _path_tick(p, 2, 40.1001, 6.0)  # the loop goes on: no second sync over a stuck one
    assert time.monotonic() - t0 < MARGIN_S and p.rows == 2
    limit = pr.PATH_CLOSE_TIMEOUT_S if timeout_s is None else timeout_s
    took = _within(limit + 2.0, lambda: p.close(timeout_s))
    assert limit - 0.01 <= took < limit + MARGIN_S
    assert p.close_timeouts == 1 and not p.healthy
    assert len(read_path_csv(path)) == 2  # each row was flushed from the loop
    release.set()


def test_path_recorder_close_syncs_and_closes(tmp_path: Path) -> None:
    path = tmp_path / "pass.csv"
    p = pr.PathRecorder(path, mock_machine())
    _path_tick(p, 1, 40.1, 3.0)
    _path_tick(p, 2, 40.1001, 6.0)
    _within(1.0, p.close)
    assert p.close_timeouts == 0 and p.healthy and p._f is None
    assert len(read_path_csv(path)) == 2


# --------------------------------------------------------------------------- the daemon's budget


def test_shutdown_keeps_its_budget_with_a_stuck_disk(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, release: threading.Event) -> None:
    """SIGTERM to exit in SHUTDOWN_BUDGET_S though the MCAP writer and the path's
    fsync both hang on the disk."""
    _stick_writer(monkeypatch, release)
    fsync_entered = _stick_fsync(monkeypatch, release)
    svc, _ = mock_service()
    recorder = svc.recorder = _recorder(tmp_path / "daemon.mcap")
    p = pr.PathRecorder(tmp_path / "pass.csv", mock_machine())
    _path_tick(p, 1, 40.1, 3.0)
    assert fsync_entered.wait(3)
    stopped: list[float] = []

    def stop(service, inputs, outputs):  # type: ignore[no-untyped-def]
        if outputs.tick >= 5 and not stopped:
            stopped.append(time.monotonic())
            service.request_stop("SIGTERM")

    svc.hooks += [p, stop]
    _within(10.0, lambda: svc.run(install_signals=False))
    took = time.monotonic() - stopped[0]
    assert took < SHUTDOWN_BUDGET_S + MARGIN_S  # from the stop request in a tick's hook
    # both closes gave up on their stuck thread (the service may have stopped waiting first)
    _wait_for(lambda: recorder.stats.close_timeouts == 1 and p.close_timeouts == 1)
