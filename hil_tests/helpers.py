"""Builders shared by the tests: a mock machine and a service on a manual clock."""

from __future__ import annotations

from pathlib import Path

from drivers.clock import ManualClock
from pipeline.app import build_devices
from pipeline.config.machine import MachineConfig, load_machine
from pipeline.guidance.core import Guide, NoGuide
from pipeline.notify import Notifier
from pipeline.service import Service
from pipeline.step import Pipeline

from .conftest import CONFIG


def mock_machine() -> MachineConfig:
    return load_machine(CONFIG / "mock.yaml")


def mock_service(machine: MachineConfig | None = None, guide: Guide | None = None,
                 clock: ManualClock | None = None, notifier: Notifier | None = None
                 ) -> tuple[Service, ManualClock]:
    m = machine or mock_machine()
    clk = clock or ManualClock()
    devices = build_devices(m, clk)
    svc = Service(Pipeline(m, guide or NoGuide()), devices, clk, notifier or Notifier(""))
    return svc, clk


def write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path
