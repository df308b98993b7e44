"""Shared fixtures: project paths, the shared real-data folder, mock machines.

Tests that read real captures from ``../shared/data`` skip (saying why) when
it is absent, as on a user's fresh clone.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import Phase, settings

if os.environ.get("ROWPILOT_MUTATION"):
    # bench/mutation.py: every mutant sees the same examples (derandomised, no database)
    # and a failing one is a kill at once (no shrinking), so that a run is repeatable
    # and a mutant that breaks a property costs seconds, not minutes.
    settings.register_profile("mutation", derandomize=True, database=None,
                              phases=[Phase.explicit, Phase.generate])
    settings.load_profile("mutation")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "config"
SHARED_DATA = Path(os.environ.get("ROWPILOT_SHARED_DATA", ROOT.parent / "shared" / "data"))

os.environ.setdefault("DEPTHAI_LEVEL", "error")


def shared(*parts: str) -> Path:
    """A file of the shared real-data folder, or skip the test saying why."""
    p = SHARED_DATA.joinpath(*parts)
    if not p.exists():
        pytest.skip(f"real capture {p} is not here (fresh clone without ../shared/data)")
    return p


@pytest.fixture
def mock_machine_path() -> Path:
    return CONFIG / "mock.yaml"
