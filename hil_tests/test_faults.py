"""Issue 6's fault table: every row's faults injected into closed-loop runs on
the simulated field, 20 seeds each (each seed moves the onset against the
5 Hz tick), the reaction and its time from the onset measured and held to the
row's deadline. ``rowpilot fault-table`` prints the same runs as a table.

``ROWPILOT_FAULT_SEEDS=N`` runs fewer seeds while developing; CI runs 20. The
steer-ready tractor's rows (``ISOBUS ...``: its controller's exit codes and faults
on the same base run) run :data:`ISOBUS_SUITE_SEEDS` seeds in the suite, to keep it
within CI's budget; ``rowpilot fault-table --seeds 20 --case ISOBUS`` measures
them at 20.
"""

from __future__ import annotations

import os

import pytest

from pipeline.simulation import faulttable as ft

SEEDS = range(1, int(os.environ.get("ROWPILOT_FAULT_SEEDS", "20")) + 1)
ISOBUS_SUITE_SEEDS = 5


def _seeds(case: ft.Case) -> range:
    if case.extra == ft.ISOBUS:
        return range(1, min(len(SEEDS), ISOBUS_SUITE_SEEDS) + 1)
    return SEEDS


@pytest.fixture(scope="module")
def outcomes() -> dict[int, list[ft.Outcome]]:
    jobs = min(2, os.cpu_count() or 1)
    canopen = [i for i, c in enumerate(ft.CASES) if c.extra != ft.ISOBUS]
    isobus = [i for i, c in enumerate(ft.CASES) if c.extra == ft.ISOBUS]
    outs = ft.sweep(SEEDS, canopen, jobs=jobs)
    if isobus:
        outs += ft.sweep(_seeds(ft.CASES[isobus[0]]), isobus, jobs=jobs)
    by: dict[int, list[ft.Outcome]] = {}
    for o in outs:
        by.setdefault(ft.CASES.index(o.case), []).append(o)
    print("\n" + ft.table(outs))
    return by


@pytest.mark.parametrize("i", range(len(ft.CASES)),
                         ids=[f"{c.row} / {c.name}" for c in ft.CASES])
def test_fault_row(outcomes: dict[int, list[ft.Outcome]], i: int) -> None:
    runs = outcomes[i]
    assert len(runs) == len(_seeds(ft.CASES[i]))
    bad = [f"seed {o.seed}: {o.problem}" for o in runs if o.problem is not None]
    assert not bad, "\n".join(bad)
    case = ft.CASES[i]
    times = [o.reaction_s for o in runs if o.reaction_s is not None]
    if case.deadline_s is not None and case.deadline_s > 0 and "never_read" not in str(
            case.expect) and case.expect != ("no_effect",):
        assert len(times) == len(runs), "every run's reaction was timed"


def test_judge_catches_a_late_or_wrong_reaction() -> None:
    case = ft.CASES[0]  # vcu_loss, 0.3 s
    assert ft.judge(case, {"reaction": "disengaged", "reaction_s": 0.29}) is None
    assert "deadline" in str(ft.judge(case, {"reaction": "disengaged", "reaction_s": 0.31}))
    assert "expected" in str(ft.judge(case, {"reaction": "mode_rtk", "reaction_s": 0.1}))
    same = next(c for c in ft.CASES if c.deadline_s == ft.SAME_TICK)
    ok = {"reaction": "refused_and_disengaged", "reaction_s": 0.05, "first_tick_s": 0.05}
    assert ft.judge(same, ok) is None
    assert ft.judge(same, {**ok, "reaction_s": 0.25}) is not None
