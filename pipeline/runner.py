"""``rowpilot run``: a machine file on its devices, or a scenario in the simulator."""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from drivers.clock import MonotonicClock
from pipeline.app import build_devices, build_guide
from pipeline.config.files import is_scenario
from pipeline.config.machine import load_machine
from pipeline.notify import Notifier
from pipeline.service import Service
from pipeline.step import Pipeline

log = logging.getLogger("rowpilot.run")


def _status(line: str) -> None:
    print(line, flush=True)


def run_config(path: Path, duration_s: float | None = None,
               overrides: list[str] | None = None) -> int:
    """Run the service as a daemon would; returns the exit code.

    :raises ConfigError: the file is broken (nothing has been opened).
    """
    if is_scenario(path):
        from pipeline.simrun import run_scenario_realtime

        return run_scenario_realtime(path, overrides or [], duration_s)
    machine = load_machine(path)
    clock = MonotonicClock()
    devices = build_devices(machine, clock)
    service = Service(Pipeline(machine, build_guide(machine)), devices, clock, Notifier(),
                      status_sink=_status)
    code = service.run(duration_s)
    print(service.status_line(), file=sys.stderr)
    return code
