"""Shared fixtures: project paths, the shared real-data folder, mock machines.

Tests that read real captures from ``../shared/data`` skip (saying why) when
it is absent, as on a user's fresh clone.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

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
