"""CI's guard on the mutation score (issue: mutation testing of the safety-critical
code): a fixed sample of mutants of the safety-critical modules, each killed by the
full run (``make mutation``), must all be killed again. A behaviour test weakened or
deleted lets one survive and this test fails, naming it.

The sample lives in ``bench/mutation-sample.toml`` (written by
``python bench/mutation.py --write-sample N`` after a full run); mutmut runs it in a
scratch copy under ``.cache/mutation/sample``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: a hard stop against a hang, not a speed test (timed figures are bench/'s): the run takes
#: 140 s here with a second job on the cores, and three times that on cores shared wider
SAMPLE_BUDGET_S = 900


def test_every_mutant_of_the_fixed_sample_is_killed() -> None:
    r = subprocess.run([sys.executable, str(ROOT / "bench" / "mutation.py"), "--sample",
                        "--jobs", "2"], cwd=ROOT, capture_output=True, text=True,
                       timeout=SAMPLE_BUDGET_S)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-2000:]
    assert "0 survived, 0 no longer in the code" in r.stdout, r.stdout
