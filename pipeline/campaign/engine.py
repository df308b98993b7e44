"""Where closed-loop runs execute: this process, local processes, or a Ray cluster.

A :class:`RunTask` carries everything a run needs: the loaded scenario (its
machine included) and the bytes of every file it names (a camera calibration,
a recorded line). A worker writes those into a folder of its own and points
the scenario there, so a worker needs only the installed package, not this
machine's files. :func:`execute` is the one function every engine runs.

Engines yield each :class:`RunResult` as it finishes. A run whose worker died
(a process killed, a node lost) is submitted again, at most
:data:`RUN_RETRIES` times, and counted; a run that raises is a result with its
error, never the end of the campaign.
"""

from __future__ import annotations

import dataclasses
import os
import tempfile
import traceback
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config.scenario import Scenario

#: a file the scenario names that is larger than this is not shipped (the run fails)
MAX_SHIPPED_FILE_BYTES = 64 << 20
#: times a run lost with its worker is submitted again before it counts as lost
RUN_RETRIES = 3
#: a run's result fields that depend on the machine it ran on, not on the run
TIMING_KEYS = ("wall_s", "realtime_factor")
#: a cluster's address must accept a connection within this, else the campaign refuses
RAY_CONNECT_TIMEOUT_S = 5.0
#: how long the Ray engine waits for a result before it looks at its tasks again
RAY_WAIT_S = 1.0


@dataclass(frozen=True)
class RunTask:
    """One closed-loop run, self-contained."""

    index: int
    scenario: Scenario
    files: dict[str, bytes] = field(default_factory=dict)
    record: bool = False
    kernels: str = "auto"


@dataclass
class RunResult:
    """What a run measured (``metrics``), its recording's bytes when asked for, or
    the error that stopped it; ``attempts`` counts the submissions it took."""

    index: int
    metrics: dict[str, Any] | None
    error: str | None = None
    recording: bytes | None = None
    attempts: int = 1
    worker: str = ""

    def deterministic(self) -> dict[str, Any] | None:
        """The metrics without the timing (what must agree wherever the run ran)."""
        if self.metrics is None:
            return None
        return {k: v for k, v in self.metrics.items() if k not in TIMING_KEYS}


def _paths(obj: Any) -> Iterator[Path]:
    if isinstance(obj, Path):
        yield obj
    elif dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        for f in dataclasses.fields(obj):
            yield from _paths(getattr(obj, f.name))
    elif isinstance(obj, tuple):
        for v in obj:
            yield from _paths(v)


def _map_paths(obj: Any, fn: Callable[[Path], Path]) -> Any:
    if isinstance(obj, Path):
        return fn(obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        changes = {f.name: _map_paths(getattr(obj, f.name), fn)
                   for f in dataclasses.fields(obj) if f.init}
        return dataclasses.replace(obj, **changes)
    if isinstance(obj, tuple):
        return tuple(_map_paths(v, fn) for v in obj)
    return obj


def make_task(index: int, scenario: Scenario, record: bool = False,
              kernels: str = "auto") -> RunTask:
    """A task with the bytes of every regular file the scenario's settings name.

    :raises OSError: a named file is larger than :data:`MAX_SHIPPED_FILE_BYTES`.
    """
    files: dict[str, bytes] = {}
    for p in _paths(scenario.machine):
        key = str(p)
        if key in files or not p.is_file():
            continue
        if p.stat().st_size > MAX_SHIPPED_FILE_BYTES:
            raise OSError(f"{p}: larger than {MAX_SHIPPED_FILE_BYTES} bytes, not shipped")
        files[key] = p.read_bytes()
    return RunTask(index, scenario, files, record, kernels)


def _localise(task: RunTask, folder: Path) -> Scenario:
    """The task's scenario with every file it names written under ``folder``; a path
    it names that was not shipped (an output, or absent where the task was made)
    goes under ``folder`` too, so a run never reads or writes this worker's files."""
    names: dict[str, Path] = {}

    def place(p: Path) -> Path:
        key = str(p)
        if key not in names:
            dest = folder / f"{len(names):03d}-{p.name or 'file'}"
            if key in task.files:
                dest.write_bytes(task.files[key])
            names[key] = dest
        return names[key]

    machine = _map_paths(task.scenario.machine, place)
    return dataclasses.replace(task.scenario, machine=machine)


def execute(task: RunTask) -> RunResult:
    """Run one task here; never raises for a failing run (its error is the result)."""
    from pipeline.simulation.run import SimRun

    worker = f"{os.uname().nodename}:{os.getpid()}"
    with tempfile.TemporaryDirectory(prefix="rowpilot-run-") as tmp:
        folder = Path(tmp)
        try:
            scen = _localise(task, folder)
            rec = folder / "run.mcap" if task.record else None
            metrics = SimRun(scen, kernels=task.kernels, record=rec).run()
            data = rec.read_bytes() if rec is not None else None
            return RunResult(task.index, metrics, None, data, worker=worker)
        except Exception as exc:  # a failing run is a result, never the campaign's end
            tb = traceback.format_exception_only(type(exc), exc)[-1].strip()
            return RunResult(task.index, None, tb, worker=worker)


class Engine:
    """Runs tasks; yields each result as it finishes (in no particular order)."""

    name = "engine"
    retried = 0

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        raise NotImplementedError

    def close(self) -> None:
        pass


class InlineEngine(Engine):
    """In this process, one after the other (``--jobs 1``)."""

    name = "inline"

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        for t in tasks:
            yield execute(t)


def _execute_local(task: RunTask) -> RunResult:
    return execute(task)


class LocalEngine(Engine):
    """Local processes (spawned, so every run starts from the same state)."""

    name = "local"

    def __init__(self, jobs: int | None = None) -> None:
        self.jobs = max(1, jobs or os.cpu_count() or 1)
        self.retried = 0

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        import multiprocessing as mp
        from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        todo = {t.index: t for t in tasks}
        attempts = dict.fromkeys(todo, 0)
        while todo:
            n = min(self.jobs, len(todo))
            with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn")) as ex:
                futs: dict[Future[RunResult], int] = {}
                for i, t in todo.items():
                    attempts[i] += 1
                    futs[ex.submit(_execute_local, t)] = i
                broken = False
                pending = set(futs)
                while pending:
                    done, pending = wait(pending, return_when=FIRST_COMPLETED)
                    for f in done:
                        i = futs[f]
                        try:
                            r = f.result()
                        except BrokenProcessPool:
                            broken = True  # a worker died: the pool is gone, retry what is left
                            continue
                        r.attempts = attempts[i]
                        del todo[i]
                        yield r
                    if broken:
                        break
            if broken:
                for i in list(todo):
                    if attempts[i] > RUN_RETRIES:
                        del todo[i]
                        yield RunResult(i, None, f"lost with its worker {attempts[i]} times",
                                        attempts=attempts[i])
                    else:
                        self.retried += 1


def _probe(address: str) -> None:
    """Refuse at once a cluster address nothing answers at (Ray itself would retry
    for minutes).

    :raises ConnectionError: not HOST:PORT, or no connection within
        :data:`RAY_CONNECT_TIMEOUT_S`.
    """
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise ConnectionError(f"--ray {address!r}: expected HOST:PORT or auto")
    try:
        with socket.create_connection((host.strip("[]"), int(port)),
                                      timeout=RAY_CONNECT_TIMEOUT_S):
            pass
    except OSError as exc:
        raise ConnectionError(f"--ray {address}: no Ray cluster answers there ({exc}); "
                              "start one with 'ray start --head'") from None


class RayEngine(Engine):
    """A Ray cluster through Ray's task API: one task a run, its inputs shipped with
    it; a task lost with its worker is submitted again (counted in ``retried``)."""

    name = "ray"

    def __init__(self, address: str, log: Callable[[str], None] | None = None) -> None:
        try:
            import ray
        except ImportError as exc:  # pragma: no cover - depends on the extra
            raise RuntimeError("--ray needs Ray: pip install 'rowpilot[cluster]'") from exc
        self._ray = ray
        self.log = log or (lambda s: None)
        self.retried = 0
        if address != "auto":
            _probe(address)
        if not ray.is_initialized():
            ray.init(address=address, log_to_driver=False, configure_logging=False,
                     include_dashboard=False)
        self._remote = ray.remote(max_retries=0, num_cpus=1)(execute)

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        ray = self._ray
        lost_errors = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                       ray.exceptions.ObjectLostError, ray.exceptions.OwnerDiedError,
                       ray.exceptions.ActorDiedError, ray.exceptions.LocalRayletDiedError)
        refs: dict[Any, RunTask] = {}
        attempts: dict[int, int] = {}
        for t in tasks:
            refs[self._remote.remote(t)] = t
            attempts[t.index] = 1
        while refs:
            done, _ = ray.wait(list(refs), num_returns=1, timeout=RAY_WAIT_S)
            for ref in done:
                t = refs.pop(ref)
                try:
                    r: RunResult = ray.get(ref)
                except lost_errors as exc:
                    if attempts[t.index] > RUN_RETRIES:
                        yield RunResult(t.index, None, f"lost with its worker: {exc}",
                                        attempts=attempts[t.index])
                        continue
                    attempts[t.index] += 1
                    self.retried += 1
                    self.log(f"run {t.index} lost with its worker "
                             f"({type(exc).__name__}); submitted again")
                    refs[self._remote.remote(t)] = t
                    continue
                except ray.exceptions.RayError as exc:
                    yield RunResult(t.index, None, f"{type(exc).__name__}: {exc}",
                                    attempts=attempts[t.index])
                    continue
                r.attempts = attempts[t.index]
                yield r

    def close(self) -> None:
        self._ray.shutdown()


def make_engine(jobs: int | None = None, ray_address: str | None = None,
                log: Callable[[str], None] | None = None) -> Engine:
    """``--ray ADDRESS`` (or ``auto``) picks Ray; else ``jobs`` local processes (one:
    in this process)."""
    if ray_address:
        return RayEngine(ray_address, log)
    n = jobs or os.cpu_count() or 1
    return InlineEngine() if n <= 1 else LocalEngine(n)


def run_all(engine: Engine, tasks: Sequence[RunTask],
            on_result: Callable[[RunResult], None] | None = None) -> list[RunResult]:
    """Every task's result, in the tasks' order; ``on_result`` sees each as it
    finishes."""
    by: dict[int, RunResult] = {}
    for r in engine.run(tasks):
        by[r.index] = r
        if on_result is not None:
            on_result(r)
    return [by[t.index] for t in tasks]


def scenario_tasks(items: Iterable[tuple[Path, list[str]]], record: bool = False
                   ) -> list[RunTask]:
    """Tasks from scenario files and their overrides (sim-table, fault-table).

    :raises ConfigError: a scenario with its overrides does not load.
    """
    from pipeline.config.scenario import load_scenario

    return [make_task(i, load_scenario(p, over), record)
            for i, (p, over) in enumerate(items)]
