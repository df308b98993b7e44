"""``rowpilot tecu-sim``'s arguments are checked strictly (issue 16's review)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import pytest

from pipeline.commands import tecu_sim


@pytest.mark.parametrize("spec", ["exit:abc@0.2", "override@x", "exit@1", "exit:64@1",
                                  "override:3@1", "nothing@1", "override", "@1",
                                  "override@-1", "override@nan"])
def test_bad_fault_specs_are_refused_with_a_message(spec: str) -> None:
    got = tecu_sim.parse_fault(spec)
    assert isinstance(got, str) and spec in got


def test_good_fault_specs() -> None:
    assert tecu_sim.parse_fault("exit:24@8") == (8.0, "exit:24")
    assert tecu_sim.parse_fault("override@0.5") == (0.5, "override")


@pytest.mark.parametrize("text", ["0x1FF", "0xFE", "-1", "abc"])
def test_bad_addresses_are_refused(text: str) -> None:
    with pytest.raises(argparse.ArgumentTypeError):
        tecu_sim._address(text)


def test_a_bad_fault_is_refused_before_the_bus_opens() -> None:
    from pipeline.cli import main

    assert main(["tecu-sim", "--interface", "virtual", "--channel", "x",
                 "--fault", "override@x"]) == 2


def test_the_machine_files_addresses_are_used(tmp_path: Path,
                                              capsys: pytest.CaptureFixture[str]) -> None:
    from pipeline.cli import main

    from .conftest import ROOT

    f = tmp_path / "m.yaml"
    f.write_text(f"extends: {ROOT / 'config/machines/steer-ready-isobus.yaml'}\n"
                 "vcu: {tecu_address: 0x21, tractor_address: 0xF1}\n")
    assert main(["tecu-sim", "--interface", "virtual", "--channel", "tsa", "--config",
                 str(f), "--duration", "0.1", "--events"]) == 0
    started = [json.loads(line) for line in capsys.readouterr().out.splitlines()
               if '"started"' in line]
    assert started and started[0]["address"] == 0x21
