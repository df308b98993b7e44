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
#: tasks the Ray engine keeps submitted: this many per CPU of the cluster, at least the minimum
RAY_IN_FLIGHT_PER_CPU = 2.0
RAY_MIN_IN_FLIGHT = 4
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
        return None if self.metrics is None else deterministic(self.metrics)


def deterministic(metrics: dict[str, Any]) -> dict[str, Any]:
    """A run's metrics without those of the machine it ran on (its timing)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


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


def _submit(ex: Any, fn: Callable[[RunTask], RunResult], inflight: dict[Any, RunTask],
            source: Any, n: int, attempts: dict[int, int]) -> None:
    """Submit from ``source`` until ``n`` runs are in flight, counting attempts."""
    while len(inflight) < n and source:
        t = source.popleft()
        attempts[t.index] = attempts.get(t.index, 0) + 1
        inflight[ex.submit(fn, t)] = t


class LocalEngine(Engine):
    """Local processes (spawned, so every run starts from the same state), at most
    ``jobs`` runs in flight. A worker that dies takes the pool with it: the runs
    that were in flight are run again each alone, so that a run which kills its
    worker again is found and counted lost (after :data:`RUN_RETRIES`) without
    the runs that happened to share the pool with it."""

    name = "local"

    def __init__(self, jobs: int | None = None, log: Callable[[str], None] | None = None,
                 worker: Callable[[RunTask], RunResult] | None = None) -> None:
        self.jobs = max(1, jobs or os.cpu_count() or 1)
        self.retried = 0
        self.log = log or (lambda s: None)
        #: what a worker process runs (a module-level function: it is pickled by name)
        self.worker = worker or _execute_local

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        import multiprocessing as mp
        from collections import deque
        from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
        from concurrent.futures.process import BrokenProcessPool

        queue = deque(tasks)
        suspects: deque[RunTask] = deque()  # in flight when a worker died: run alone
        attempts: dict[int, int] = {}
        while queue or suspects:
            alone = bool(suspects)
            source = suspects if alone else queue
            n = 1 if alone else min(self.jobs, len(queue))
            lost: list[RunTask] = []
            with ProcessPoolExecutor(n, mp_context=mp.get_context("spawn")) as ex:
                inflight: dict[Future[RunResult], RunTask] = {}
                _submit(ex, self.worker, inflight, source, n, attempts)
                while inflight:
                    done, _ = wait(inflight, return_when=FIRST_COMPLETED)
                    broken = False
                    for f in done:
                        t = inflight.pop(f)
                        try:
                            r = f.result()
                        except BrokenProcessPool:
                            broken = True
                            lost.append(t)
                            continue
                        r.attempts = attempts[t.index]
                        yield r
                    if broken:  # every run still in flight went down with the pool
                        lost.extend(inflight.values())
                        inflight.clear()
                        break
                    _submit(ex, self.worker, inflight, source, n, attempts)
            for t in lost:
                if attempts[t.index] > RUN_RETRIES:
                    yield RunResult(t.index, None, f"lost with its worker {attempts[t.index]} "
                                    "times", attempts=attempts[t.index])
                    continue
                self.retried += 1
                self.log(f"run {t.index} lost with its worker (a process died); run again "
                         "alone")
                suspects.append(t)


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
        resources: dict[str, float] = ray.cluster_resources()  # type: ignore[no-untyped-call]
        cpus = float(resources.get("CPU", 0.0))
        if cpus < 1:
            ray.shutdown()
            raise ConnectionError(f"--ray {address}: the cluster has {cpus:g} CPUs, and a "
                                  "run needs one: no run could ever start there")
        self.in_flight = max(RAY_MIN_IN_FLIGHT, int(RAY_IN_FLIGHT_PER_CPU * cpus))
        self._remote = ray.remote(max_retries=0, num_cpus=1)(execute)

    def run(self, tasks: Sequence[RunTask]) -> Iterator[RunResult]:
        ray = self._ray
        lost_errors = (ray.exceptions.WorkerCrashedError, ray.exceptions.NodeDiedError,
                       ray.exceptions.ObjectLostError, ray.exceptions.OwnerDiedError,
                       ray.exceptions.ActorDiedError, ray.exceptions.LocalRayletDiedError)
        refs: dict[Any, RunTask] = {}
        attempts: dict[int, int] = {}
        todo = iter(tasks)

        def fill() -> None:  # a window of tasks in flight, not every run at once
            while len(refs) < self.in_flight:
                t = next(todo, None)
                if t is None:
                    return
                refs[self._remote.remote(t)] = t
                attempts[t.index] = 1

        fill()
        while refs:
            fill()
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
    return InlineEngine() if n <= 1 else LocalEngine(n, log)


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
