"""RTK fixed with hysteresis, the rate-limited RTK alarm, the correction stream's
age, and an NTRIP outage on the simulated field (issue 17).

The pure rules go through :func:`pipeline.guidance.rtk.read_fix` at the loop's
5 Hz with fixes at 10 Hz; the outage runs the closed loop.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import pytest

from drivers.samples import CorrectionState, CorrectionStatus, GnssFix
from pipeline.guidance import guides
from pipeline.guidance.lines import build_line
from pipeline.guidance.rtk import RtkMemory, RtkReading, read_fix
from pipeline.recording.recorder import corrections_from_plain, plain

from .conftest import CONFIG
from .test_nonfinite_guidance import NS, fix, machine

TICK_NS = NS // 5
M = machine("rtk")
CFG = M.guidance.rtk
HOLD_S = CFG.fixed_hold_s
ALARM_S = CFG.alarm_min_interval_s


def drive(qualities: Iterable[int], mem: RtkMemory | None = None, t0: int = 1,
          corrections: CorrectionStatus | None = None
          ) -> tuple[RtkMemory, list[tuple[float, RtkReading]]]:
    """One tick per quality (the newest fix has that quality), moving 0.4 m a tick."""
    frame, line = build_line(CFG.line, "tangent")  # type: ignore[arg-type]
    mem = mem if mem is not None else RtkMemory()
    out = []
    for k, q in enumerate(qualities, start=t0):
        f: GnssFix = fix(k, 0.4 * k, 0.0, quality=q)
        mem, r = read_fix(CFG, frame, line, M.gnss.antenna, mem, f, True, f.t_rx_ns,
                          corrections)
        out.append((f.t_rx_ns / NS, r))
    return mem, out


def ticks(s: float) -> int:
    return round(s * 5)


def test_a_receiver_fixed_from_the_start_is_trusted_at_once() -> None:
    _, rs = drive([4] * 3)
    assert all(r.usable for _, r in rs)


def test_after_a_float_rtk_fixed_must_hold_before_it_is_used_again() -> None:
    mem, rs = drive([4] * 5 + [5] * 2)
    assert [r.reason for _, r in rs[-2:]] == ["rtk_float", "rtk_float"]
    mem, rs = drive([4] * ticks(HOLD_S + 1), mem, t0=8)
    first_ok = next(t for t, r in rs if r.usable)
    t_back = rs[0][0]
    assert first_ok - t_back == pytest.approx(HOLD_S, abs=1e-9)
    assert all(r.reason == "rtk_settling" for t, r in rs if t < first_ok)
    # a float in the hold starts it again
    n = ticks(HOLD_S / 2)
    mem, rs = drive([4] * n + [5] + [4] * ticks(HOLD_S), mem, t0=30)
    assert all(r.usable for _, r in rs[:n])
    assert not any(r.usable for _, r in rs[n:])


@pytest.mark.parametrize("why", ["no_fix", "dgps", "old_corrections", "bad_fix"])
def test_every_loss_of_rtk_fixed_starts_the_hold(why: str) -> None:
    frame, line = build_line(CFG.line, "tangent")  # type: ignore[arg-type]
    mem, _ = drive([4] * 5)
    over = {"no_fix": {"quality": 0}, "dgps": {"quality": 2},
            "old_corrections": {"age_s": CFG.max_correction_age_s + 1},
            "bad_fix": {"lat_deg": math.nan}}[why]
    bad = fix(6, 2.4, 0.0, **over)
    mem, r = read_fix(CFG, frame, line, M.gnss.antenna, mem, bad, True, bad.t_rx_ns)
    assert not r.usable
    _, rs = drive([4] * 3, mem, t0=7)
    assert [r.reason for _, r in rs] == ["rtk_settling"] * 3


def test_a_single_dropped_jump_does_not_start_the_hold() -> None:
    frame, line = build_line(CFG.line, "tangent")  # type: ignore[arg-type]
    mem, _ = drive([4] * 5)
    jump = fix(6, 2.4, 3.0)  # 3 m sideways in 0.2 s
    mem, r = read_fix(CFG, frame, line, M.gnss.antenna, mem, jump, True, jump.t_rx_ns)
    assert r.reason == "rtk_jump_dropped"
    _, rs = drive([4], mem, t0=7)
    assert rs[0][1].usable


def test_a_flapping_fix_neither_flaps_the_mode_nor_floods_the_alarm() -> None:
    """Beside trees: fixed and float alternating every tick for a minute, then fixed."""
    flap_s, after_s = 60.0, HOLD_S + 2.0
    mem, _ = drive([4] * 5)
    mem, rs = drive([5, 4] * ticks(flap_s / 2) + [4] * ticks(after_s), mem, t0=6)
    usable = [r.usable for _, r in rs]
    flips = sum(1 for a, b in itertools.pairwise(usable) if a != b)
    assert flips == 1, "usable once, after the flapping stopped and the hold passed"
    alarms = [(t, r.alarm) for t, r in rs if r.alarm is not None]
    assert [a[0] for _, a in alarms] == ["rtk_degraded", "rtk_restored"]
    last_float = max(t for t, r in rs if r.reason == "rtk_float")
    assert alarms[-1][0] == pytest.approx(last_float + 0.2 + HOLD_S)


def test_the_alarm_comes_at_most_once_per_interval_and_sums_the_changes() -> None:
    """Fixed for longer than the hold, float for a tick, again and again: each change
    of the usable state is real, but the operator hears of it at most every
    ``alarm_min_interval_s``, with the changes in between counted."""
    period = [4] * ticks(HOLD_S + 0.4) + [5]
    mem, _ = drive([4] * 5)
    _, rs = drive(period * 12, mem, t0=6)
    alarms = [(t, r.alarm) for t, r in rs if r.alarm is not None]
    assert len(alarms) >= 2
    gaps = [b[0] - a[0] for a, b in itertools.pairwise(alarms)]
    assert min(gaps) >= ALARM_S - 1e-9
    usable = [r.usable for _, r in rs]
    changes = sum(1 for a, b in itertools.pairwise(usable) if a != b)
    assert changes > len(alarms)  # some were summed
    assert any("changes in" in a[1] for _, a in alarms)


def test_the_correction_streams_own_age_limits_rtk() -> None:
    ok = CorrectionStatus(0, CorrectionState.STREAMING, 0.5, 600.0)
    old = dataclasses.replace(ok, state=CorrectionState.STALLED,
                              age_s=CFG.max_correction_age_s + 0.1)
    _, rs = drive([4] * 2, corrections=ok)
    assert all(r.usable for _, r in rs)
    _, rs = drive([4] * 2, corrections=old)
    assert [r.reason for _, r in rs] == ["rtk_no_corrections"] * 2
    for age in (math.nan, math.inf):
        _, rs = drive([4], corrections=dataclasses.replace(ok, age_s=age))
        assert not rs[0][1].usable
    # no stream configured (corrections over a radio the host does not see): the
    # receiver's own age decides
    off = CorrectionStatus(0, CorrectionState.OFF, math.inf, 0.0)
    _, rs = drive([4] * 2, corrections=off)
    assert all(r.usable for _, r in rs)


def test_the_correction_status_records_and_reads_back_exactly() -> None:
    for s in (CorrectionStatus(123, CorrectionState.BACKOFF, math.inf, 0.0, 7, 2, "refused"),
              CorrectionStatus(5, CorrectionState.STREAMING, 0.30000000000000004, 612.5)):
        assert corrections_from_plain(plain(s)) == s
    assert corrections_from_plain(None) is None


SCENARIO = CONFIG / "scenarios" / "ntrip-outage.yaml"


def test_an_ntrip_outage_hands_over_to_vision_and_back_after_the_hysteresis(
        tmp_path: Path) -> None:
    from pipeline.config.scenario import load_scenario
    from pipeline.recording.replay import replay
    from pipeline.simulation.run import SimRun

    rec = tmp_path / "outage.mcap"
    res = SimRun(load_scenario(SCENARIO), record=rec).run()
    (r,) = res["reaction_times_s"]
    timeout = 5.0  # sim.gnss_correction_timeout_s
    # float one receiver timeout after the last correction before the outage (they
    # come once a second)
    assert timeout - 1.0 <= r["float_at_s"] - r["at_s"] <= timeout
    assert r["reaction"] == "mode_vision" and r["reaction_s"] <= 1.0
    assert HOLD_S <= r["fused_again_s"] <= HOLD_S + 1.2
    assert res["disengagements"] == 0 and res["plants_run_over"] == 0
    assert res["mode_share"]["vision"] > 0.2
    rep = replay([rec])  # the corrections' state is an input: replayed bit for bit
    assert rep.mismatch is None and rep.ticks > 0
    states = {o["inputs"]["corrections"]["state"] for o in _ticks(rec)}
    assert {"streaming", "stalled", "backoff"} <= states


def _ticks(rec: Path) -> list[dict[str, Any]]:
    from pipeline.recording import recorder as rc

    r = rc.read([rec])
    return [m for t, _, m in r.messages if t == rc.TICK_TOPIC]


# ------------------------------------------------------- from the adversarial review

FRAME_LINE = build_line(CFG.line, "tangent")  # type: ignore[arg-type]


def step(mem: RtkMemory, f: GnssFix, now: int | None = None,
         corr: CorrectionStatus | None = None) -> tuple[RtkMemory, RtkReading]:
    return read_fix(CFG, *FRAME_LINE, M.gnss.antenna, mem, f, True,
                    f.t_rx_ns if now is None else now, corr)


def fixed(n: int = 5) -> RtkMemory:
    mem = RtkMemory()
    for k in range(1, n + 1):
        mem, r = step(mem, fix(k, 0.4 * k, 0.0))
        assert r.usable
    return mem


def test_a_float_fix_that_also_jumps_starts_the_hold() -> None:
    mem = fixed()
    mem, r = step(mem, fix(6, 2.4, 1.0, quality=5))  # float, and 1 m sideways
    assert not r.usable
    _, r = step(mem, fix(7, 2.8, 0.0))
    assert r.reason == "rtk_settling"


def test_a_dropped_jump_in_the_hold_does_not_bridge_to_the_last_good_fix() -> None:
    from .test_nonfinite_guidance import health, inputs

    for source in ("rtk", "fused"):
        g = guides.RtkGuide(M) if source == "rtk" else guides.FusedGuide(
            machine("fused"), detector=None)
        mem = g.initial()
        for k in range(1, 20):
            mem, e = g.update(mem, inputs(k, fix(k, 0.4 * k, 0.0)), health(), 2.0, k * NS // 5)
        assert e.ok
        mem, e = g.update(mem, inputs(20, fix(20, 8.0, 0.0, quality=5)), health(), 2.0,
                          20 * NS // 5)
        mem, e = g.update(mem, inputs(21, fix(21, 8.4, 0.0)), health(), 2.0, 21 * NS // 5)
        mem, e = g.update(mem, inputs(22, fix(22, 8.8, 2.0)), health(), 2.0, 22 * NS // 5)
        assert not e.ok and e.mode == "none", (source, e.mode, e.reason)


def test_a_fix_revised_under_the_same_seq_is_checked_for_a_jump() -> None:
    mem = fixed()
    f6 = fix(6, 2.4, 0.0)
    mem, r = step(mem, f6)
    assert r.usable
    moved = fix(6, 2.4, 3.0)
    f6b = dataclasses.replace(f6, lat_deg=moved.lat_deg, lon_deg=moved.lon_deg)
    _, r = step(mem, f6b, now=f6.t_rx_ns + NS // 5)
    assert not r.usable and r.jump


def test_epochs_not_fixed_between_two_ticks_start_the_hold() -> None:
    """The tick reads only the newest fix: a float epoch between two fixed ones is
    seen through the reader's count."""
    mem = fixed()
    mem, r = step(mem, fix(6, 2.4, 0.0, not_fixed_epochs=1))
    assert r.reason == "rtk_settling"
    # a receiver flapping at 10 Hz, read at 5 Hz always just after a fixed epoch
    usable = []
    for k in range(7, 7 + 300):
        mem, r = step(mem, fix(k, 0.4 * k, 0.0, not_fixed_epochs=k - 5))
        usable.append(r.usable)
    assert not any(usable)


def test_a_flood_of_jumps_starts_the_hold_and_its_events_are_rate_limited() -> None:
    from .test_nonfinite_guidance import health, inputs

    g = guides.RtkGuide(M)
    mem = g.initial()
    codes: list[tuple[float, str]] = []
    ok = 0
    for k in range(1, 301):  # a minute of a fix alternating 1 m every tick
        y = 1.0 if k % 2 == 0 and k > 5 else 0.0
        mem, e = g.update(mem, inputs(k, fix(k, 0.4 * k, y)), health(), 2.0, k * NS // 5)
        codes += [(k / 5, ev.code) for ev in e.events]
        ok += e.ok
    from pipeline.guidance.rtk import JUMPS_DEGRADED

    # steered only until the flood is one: 5 good ticks, then a good tick and a
    # bridged dropped jump each, until the JUMPS_DEGRADED-th jump starts the hold
    assert ok <= 5 + 2 * (JUMPS_DEGRADED - 1)
    jumps = [t for t, c in codes if c == "rtk_jump_dropped"]
    assert len(jumps) <= 60 / ALARM_S + 1
    assert min(b - a for a, b in itertools.pairwise(jumps)) >= ALARM_S - 1e-9


@pytest.mark.parametrize("status", [
    CorrectionStatus(0, CorrectionState.STREAMING, -1e9, 600.0),
    CorrectionStatus(0, CorrectionState.UNKNOWN, math.inf, 0.0),
])
def test_an_unknown_or_impossible_correction_status_is_not_trusted(
        status: CorrectionStatus) -> None:
    _, r = step(RtkMemory(), fix(1, 0.4, 0.0), corr=status)
    assert not r.usable and r.reason == "rtk_no_corrections"


def test_a_status_read_that_fails_is_unknown_not_absent() -> None:
    """A failing ``corrections()`` is not "no stream configured" (which would skip
    the stream's age check): the step gets UNKNOWN, never trusted."""
    from drivers.errors import DriverProtocolError

    from .helpers import mock_service

    svc, _clk = mock_service()
    svc.open_devices()
    try:
        assert svc.collect(5).corrections is None  # the mock: no source at all

        def boom() -> CorrectionStatus:
            raise DriverProtocolError("status read failed")

        svc.devices.gnss.corrections = boom  # type: ignore[method-assign]
        got = svc.collect(6).corrections
        assert got is not None and got.state is CorrectionState.UNKNOWN
        assert svc.counters["input_error:gnss_corrections"] == 1
    finally:
        svc._shutdown()


def test_a_dropped_jump_read_again_stays_dropped() -> None:
    """A 1 Hz receiver read at 5 Hz: the fix that jumped is read five times; none of
    them steers on it (through either guide)."""
    from .test_nonfinite_guidance import health, inputs

    mem = fixed()
    jumped = fix(6, 2.4, 1.5)
    for k in range(5):
        mem, r = step(mem, jumped, now=jumped.t_rx_ns + k * NS // 5)
        assert not r.usable and r.reason == "rtk_jump_dropped", k
    g = guides.RtkGuide(M)
    gm = g.initial()
    for k in range(1, 20):
        gm, e = g.update(gm, inputs(k, fix(k, 0.4 * k, 0.0)), health(), 2.0, k * NS // 5)
    bad = fix(20, 8.0, 3.0)
    offsets = []
    for k in range(5):
        gm, e = g.update(gm, inputs(20 + k, bad), health(), 2.0, (20 + k) * NS // 5)
        offsets.append(e.lateral_offset_m)
    assert all(o is None or abs(o) < 0.5 for o in offsets), offsets


def test_a_reader_whose_count_goes_down_is_not_trusted_at_once() -> None:
    mem = fixed()
    mem, _ = step(mem, fix(6, 2.4, 0.0, not_fixed_epochs=4))
    for k in range(7, 7 + ticks(HOLD_S) + 1):
        mem, r = step(mem, fix(k, 0.4 * k, 0.0, not_fixed_epochs=4))
    assert r.usable
    _, r = step(mem, fix(30, 12.0, 0.0, not_fixed_epochs=0))  # a new reader
    assert r.reason == "rtk_settling"


def test_every_start_of_the_hold_reaches_the_operator() -> None:
    """The alarm follows the hold's own decision: a loss seen only through the
    reader's count of epochs not fixed (the tick never read a float fix) still
    raises rtk_degraded."""
    mem = fixed()
    alarms = []
    for k in range(6, 6 + ticks(ALARM_S + 1)):
        mem, r = step(mem, fix(k, 0.4 * k, 0.0, not_fixed_epochs=k - 5))
        alarms += [r.alarm[0]] if r.alarm else []
        assert not r.usable
    assert alarms == ["rtk_degraded"]
