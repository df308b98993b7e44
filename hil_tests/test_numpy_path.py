"""The plain-numpy perception path passes the same tests as the compiled one."""

from __future__ import annotations

import os
import subprocess
import sys

from .conftest import ROOT


def test_perception_suite_on_the_numpy_kernels() -> None:
    env = {**os.environ, "ROWPILOT_KERNELS": "numpy"}
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
                        "hil_tests/test_rows.py", "hil_tests/test_edge.py",
                        "hil_tests/test_geometry.py"],
                       cwd=ROOT, env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
