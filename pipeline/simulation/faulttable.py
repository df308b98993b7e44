"""Issue 6's fault table, run on the simulated field: every row's faults,
injected into a closed-loop run per seed, with the reaction and its time
measured from the fault's onset (``rowpilot.simrun``'s ``reaction_times_s``).

``rowpilot fault-table --seeds 20`` prints the table; the tests run the same
cases. Each case is a scenario (``config/scenarios/faults-base.yaml``,
fused guidance on path C) with overrides, the reaction expected, and the
deadline. The runs are independent, so they spread over processes.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

BASE = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "faults-base.yaml"
FAULT_AT_S = 4.0  # engaged at 1 s, settled by 4 s
AFTER_S = 3.0  # the run goes on this long after the last fault starts
SPEED_MPS = 2.5
TICK_S = 0.2  # the machines' 5 Hz loop
PHASE_STEP = 0.618034  # golden-ratio steps: the seeds' onsets spread over the tick
#: was_stuck: the VCU cannot see a frozen sensor before the wheel has moved; what it must
#: bound is how far the wheel goes unseen (issue 6's 50 ms holds for was_open)
WAS_STUCK_MAX_WHEEL_ERROR_DEG = 1.0
SAME_TICK = 0.0  # deadline: the first tick after the onset
#: reactions that are the absence of one
UNTIMED = ("sample_never_read", "no_effect", "engage_refused", "stays_fault")
NO_OPERATOR = ("operator.engage_at_s=null",)  # nobody asks to engage: the machine in READY


@dataclass(frozen=True)
class Case:
    """One injected fault (or a pair, the first setting the scene)."""

    row: str
    name: str
    mode: str
    faults: tuple[dict[str, Any], ...]
    expect: tuple[str, ...]
    deadline_s: float | None
    until_s: float = FAULT_AT_S + AFTER_S
    extra: tuple[str, ...] = field(default=())

    def overrides(self, seed: int) -> list[str]:
        # each seed moves the onset against the 5 Hz tick grid, so the seeds sample
        # every phase of the fault against the loop (the worst case included)
        shift = round((seed * PHASE_STEP) % 1.0 * TICK_S, 4)
        # (a fault at 0 s is the scene at power-up, before the first tick: not shifted)
        fl = ", ".join("{" + ", ".join(f"{k}: {_yaml(v + shift if k == 'at_s' and v > 0 else v)}"
                                       for k, v in f.items()) + "}"
                       for f in self.faults)
        line = "none" if self.mode == "rows" else "planted"
        return [f"seed={seed}", f"guidance.mode={self.mode}", f"guidance.rtk_line={line}",
                f"drive.distance_m={self.until_s * SPEED_MPS:.1f}", f"faults=[{fl}]",
                *self.extra]


def _yaml(v: Any) -> str:
    """A scalar as YAML writes it (booleans lower case)."""
    return ("true" if v else "false") if isinstance(v, bool) else str(v)


def _f(kind: str, at_s: float = FAULT_AT_S, **kw: Any) -> dict[str, Any]:
    return {"at_s": at_s, "kind": kind, **kw}


#: a camera creeping at 5 cm/s: the vehicle following it would reach the row with its
#: 0.45 m tyres (12 cm of room) in 2.4 s and, lagging, touch no plant before 3 s
CAMERA_CREEP_DEADLINE_S = 3.0
EARLY_S = FAULT_AT_S - 2.0  # the scene-setting fault of a pair
#: an NTRIP outage longer than the simulated receiver's hold of RTK fixed without
#: corrections (2 s in these rows, 5 s by default: shorter runs), and the run after it
#: long enough to see RTK fixed held for rtk.fixed_hold_s and fused again
NTRIP_RECEIVER_HOLD = ("sim.gnss_correction_timeout_s=2.0",)
NTRIP_OUTAGE_S = 3.5
NTRIP_AFTER_S = 4.5
#: fused again at most this long after the hold: the next correction (1 s), the next
#: tick (0.2 s)
NTRIP_REFIX_SLACK_S = 1.2

#: the ISOBUS rows: the steer-ready tractor's machine file on the same base run
ISOBUS = ("machine=config/machines/steer-ready-isobus.yaml",)
#: an ISOBUS fault seen in the machine info: its next frame (100 ms), or its staleness
#: (150 ms after the last frame), then the host's next tick (200 ms)
ISOBUS_DEADLINE_S = 0.35


def _isobus_exit_cases() -> tuple[Case, ...]:
    """One row per exit reason code of the table (and an unknown one): the controller
    exits with it, the host reports its event and reacts (soft: DISENGAGED, else
    FAULT)."""
    from firmware_bridge import isobus as J

    rows = [*J.EXIT_REASONS, dataclasses.replace(J.EXIT_UNKNOWN, code=40)]
    return tuple(
        Case("ISOBUS steering controller exits", f"exit reason {r.code} ({r.text})", "fused",
             (_f("tecu_exit", value=r.code, duration_s=1.0),),
             (f"{r.event}/{'DISENGAGED' if r.reaction is J.Reaction.SOFT else 'FAULT'}",),
             ISOBUS_DEADLINE_S, extra=ISOBUS)
        for r in rows)


CASES: tuple[Case, ...] = (
    Case("VCU heartbeat lost or rebooted", "vcu_loss", "fused", (_f("vcu_loss"),),
         ("disengaged",), 0.3),
    Case("VCU heartbeat lost or rebooted", "vcu_reboot", "fused", (_f("vcu_reboot"),),
         ("disengaged",), 0.3),
    Case("loop overrun", "one missed deadline", "fused", (_f("loop_overrun", delay_s=0.3),),
         ("resent_last_command",), 0.2),
    Case("loop overrun", "two missed deadlines", "fused", (_f("loop_overrun", delay_s=0.5),),
         ("disengaged",), 0.2),
    Case("camera stale or lost, RTK fixed", "camera_loss", "fused",
         (_f("camera_loss", duration_s=2),), ("mode_rtk",), 0.4),
    Case("camera stale or lost, RTK fixed", "camera_freeze", "fused",
         (_f("camera_freeze", duration_s=2),), ("mode_rtk",), 0.4),
    Case("camera lost and RTK not fixed", "camera_loss, RTK float", "fused",
         (_f("rtk_float", EARLY_S, duration_s=5), _f("camera_loss", duration_s=2)),
         ("disengaged",), 0.4),
    Case("camera lost and RTK not fixed", "camera_loss, vision only", "rows",
         (_f("camera_loss", duration_s=2),), ("disengaged",), 0.4),
    Case("vision on another inter-row (camera knocked sideways)", "camera_shift, fused",
         "fused", (_f("camera_shift", duration_s=3, value=0.3),), ("mode_rtk",), 0.8),
    Case("vision on another inter-row (camera knocked sideways)", "camera_shift, vision only",
         "rows", (_f("camera_shift", duration_s=3, value=0.3),), ("disengaged",), 0.8),
    Case("vision on another inter-row (camera knocked sideways)",
         "camera creeping 5 cm/s, fused", "fused",
         (_f("camera_shift", duration_s=10, value=0.05, ramp=True),), ("mode_rtk",),
         CAMERA_CREEP_DEADLINE_S),
    Case("RTK fixed drops, vision healthy", "rtk_float", "fused",
         (_f("rtk_float", duration_s=2),), ("mode_vision",), 1.0),
    Case("RTK fixed drops, vision healthy", "rtk_loss", "fused",
         (_f("rtk_loss", duration_s=2),), ("mode_vision",), 1.0),
    Case("RTK lost and no vision", "rtk_loss, RTK only", "rtk",
         (_f("rtk_loss", duration_s=2),), ("disengaged",), 1.0),
    Case("RTK lost and no vision", "rtk_loss, camera lost", "fused",
         (_f("camera_loss", EARLY_S, duration_s=5), _f("rtk_loss", duration_s=2)),
         ("disengaged",), 1.0),
    Case("correction age > 10 s", "rtk_age, fused", "fused",
         (_f("rtk_age", duration_s=12),), ("mode_vision",), 10.0, until_s=FAULT_AT_S + 12),
    Case("correction age > 10 s", "rtk_age, RTK only", "rtk",
         (_f("rtk_age", duration_s=12),), ("disengaged",), 10.0, until_s=FAULT_AT_S + 12),
    Case("NMEA stale or bad checksums", "nmea_garbage", "fused",
         (_f("nmea_garbage", duration_s=2),), ("disengaged",), 0.4),
    Case("RTCM corrections stop (NTRIP outage)", "ntrip_outage, fused", "fused",
         (_f("ntrip_outage", duration_s=NTRIP_OUTAGE_S),), ("mode_vision",), 1.0,
         until_s=FAULT_AT_S + NTRIP_OUTAGE_S + NTRIP_AFTER_S, extra=NTRIP_RECEIVER_HOLD),
    Case("RTCM corrections stop (NTRIP outage)", "ntrip_outage, RTK only", "rtk",
         (_f("ntrip_outage", duration_s=NTRIP_OUTAGE_S),), ("disengaged",), 1.0,
         until_s=FAULT_AT_S + NTRIP_OUTAGE_S, extra=NTRIP_RECEIVER_HOLD),
    Case("NMEA stale or bad checksums", "gnss_silence", "rtk",
         (_f("gnss_silence", duration_s=2),), ("disengaged",), 0.4),
    # one jumped epoch: dropped by the tick that reads it (or never read: the tick takes
    # the newest fix), and never steered on. Two in a row is RTK lost: the tick after
    # the one that dropped the first (at most 2 ticks from the onset, 400 ms)
    Case("position jump", "one sample", "fused", (_f("position_jump", jump_m=1.0),),
         ("sample_dropped", "sample_never_read"), 0.4),
    Case("position jump", "two in a row, vision healthy", "fused",
         (_f("position_jump", jump_m=1.0, duration_s=1),), ("mode_vision",), 0.4),
    Case("position jump", "two in a row, RTK only", "rtk",
         (_f("position_jump", jump_m=1.0, duration_s=1),), ("disengaged",), 0.4),
    Case("WAS out of range, stuck or implausible", "was_open", "fused", (_f("was_open"),),
         ("vcu_fault",), 0.05),
    Case("WAS out of range, stuck or implausible", "was_stuck", "fused", (_f("was_stuck"),),
         ("vcu_fault",), None, until_s=FAULT_AT_S + 6),
    Case("operator turns the wheel", "operator_override", "fused",
         (_f("operator_override", duration_s=0.5),), ("vcu_ready",), 0.05),
    Case("speed out of range or reversing", "overspeed", "fused",
         (_f("overspeed", value=6.0),), ("disengaged",), 0.2, until_s=FAULT_AT_S + 5),
    Case("speed out of range or reversing", "reverse", "fused",
         (_f("reverse", value=0.5),), ("disengaged",), 0.2, until_s=FAULT_AT_S + 8),
    Case("NaN or out-of-range command", "bad_command", "fused",
         (_f("bad_command", duration_s=1),), ("refused_and_disengaged",), 0.0),
    Case("wall-clock jump", "clock_jump", "fused", (_f("clock_jump", value=3600.0),),
         ("no_effect",), None),
    # faults that start outside an engagement (issue 11): nothing engages while they
    # last, a stranger's engage is commanded off, a latched FAULT stays latched
    Case("fault at start-up", "WAS open when the operator asks", "fused",
         (_f("was_open", 0.5, duration_s=2),), ("engage_refused",), None),
    Case("fault at start-up", "VCU lost when the operator asks", "fused",
         (_f("vcu_loss", 0.5),), ("engage_refused",), None),
    Case("fault at start-up", "switch held down across a VCU reboot", "fused",
         (_f("switch_held", 0.0), _f("vcu_reboot", EARLY_S)), ("engage_refused",), None,
         extra=NO_OPERATOR),
    Case("fault in READY", "a stranger's engage frame", "fused",
         (_f("stranger_engage", value=20.0),), ("commanded_off_and_alarm",), 0.25,
         extra=NO_OPERATOR),
    Case("fault in READY", "hand on the wheel when the operator asks", "fused",
         (_f("operator_override", 0.5, duration_s=2),), ("engage_refused",), None),
    Case("fault during FAULT", "VCU reboot while latched", "fused",
         (_f("was_open", EARLY_S, duration_s=0.5), _f("vcu_reboot")), ("stays_fault",), None),
    Case("fault during FAULT", "RTK lost while latched", "fused",
         (_f("was_open", EARLY_S, duration_s=0.5), _f("rtk_loss", duration_s=2)),
         ("stays_fault",), None),
    Case("two faults at once", "camera and RTK lost", "fused",
         (_f("camera_loss", duration_s=2), _f("rtk_loss", duration_s=2)), ("disengaged",),
         0.4),
    Case("two faults at once", "WAS open and VCU reboot", "fused",
         (_f("was_open"), _f("vcu_reboot")), ("disengaged",), 0.3),
    # the steer-ready tractor (vcu.driver: isobus): its controller's own faults
    Case("ISOBUS steering controller silent (machine info stale > 150 ms)", "controller lost",
         "fused", (_f("vcu_loss"),), ("vcu_lost/FAULT",), ISOBUS_DEADLINE_S, extra=ISOBUS),
    Case("ISOBUS steering controller silent (machine info stale > 150 ms)",
         "controller reboots", "fused", (_f("vcu_reboot"),),
         ("vcu_lost/FAULT", "vcu_disengaged/FAULT"), ISOBUS_DEADLINE_S, extra=ISOBUS),
    Case("ISOBUS address claim lost", "a second claimant with a lower NAME", "fused",
         (_f("second_claimant"),), ("vcu_lost/FAULT",), TICK_S, extra=ISOBUS),
    Case("ISOBUS second guidance system", "another sender commands the controller", "fused",
         (_f("stranger_engage", value=20.0),),
         ("vcu_foreign_command/FAULT", "tecu_alternate_guidance/FAULT"), TICK_S,
         extra=ISOBUS),
    Case("ISOBUS operator switches the tractor's auto-steer off", "tecu_disarm", "fused",
         (_f("tecu_disarm", duration_s=1.0),), ("vcu_not_ready/FAULT",), ISOBUS_DEADLINE_S,
         extra=ISOBUS),
    Case("ISOBUS operator turns the wheel", "operator_override", "fused",
         (_f("operator_override", duration_s=0.5),), ("vcu_ready",), 0.05, extra=ISOBUS),
    Case("ISOBUS speed out of range or reversing", "overspeed", "fused",
         (_f("overspeed", value=6.0),), ("disengaged",), 0.2, until_s=FAULT_AT_S + 5,
         extra=ISOBUS),
    Case("ISOBUS speed out of range or reversing", "reverse", "fused",
         (_f("reverse", value=0.5),), ("disengaged",), ISOBUS_DEADLINE_S,
         until_s=FAULT_AT_S + 8, extra=ISOBUS),
    # a controller that does not do what it reports ready for (issue 16's review): the
    # tracking check (commanded against estimated wheel angle) ends the engagement. On a
    # settled straight line the commands are near 0: it trips once the host asks for
    # more than the tolerance (2.5 deg) from the wheel, so the deadlines are long
    Case("ISOBUS controller does not follow the command", "never moves the wheel", "fused",
         (_f("tecu_no_follow"),), ("tecu_not_following/FAULT",), 7.0,
         until_s=FAULT_AT_S + 9, extra=ISOBUS),
    Case("ISOBUS controller does not follow the command", "steers the wrong way", "fused",
         (_f("tecu_wrong_sign"),), ("tecu_not_following/FAULT",), 3.5,
         until_s=FAULT_AT_S + 5, extra=ISOBUS),
    # a stranger posing as the controller (its address, no claim): two senders
    Case("ISOBUS stranger posing as the controller", "forged machine info, engage switch on",
         "fused", (_f("tecu_impostor"),), ("tecu_two_senders/FAULT",), ISOBUS_DEADLINE_S,
         extra=ISOBUS),
    # the tractor's speed capped at 1 m/s while GNSS says 2.5: they disagree
    Case("ISOBUS tractor speed disagrees with GNSS", "speed capped at 1 m/s", "fused",
         (_f("tecu_speed_capped"),), ("speed_disagree/FAULT",), 1.5, extra=ISOBUS),
    # one loop stall of 300 ms: the controller's own command timeout (250 ms) exits with
    # reason 5 and the host faults. Unlike the CANopen VCU's "one missed deadline" row
    # (it carries on), this is right: the tractor, not this host, decided to stop steering
    Case("ISOBUS loop overrun", "one stall of 300 ms: the tractor's own command timeout",
         "fused", (_f("loop_overrun", delay_s=0.3),), ("tecu_command_timeout/FAULT",),
         0.6, extra=ISOBUS),
    *_isobus_exit_cases(),
)


@dataclass(frozen=True)
class Outcome:
    case: Case
    seed: int
    reaction: str | None
    reaction_s: float | None
    detail: dict[str, Any]
    problem: str | None  # why it failed, None when it passed


def judge(case: Case, r: dict[str, Any]) -> str | None:
    """Why one measured reaction fails its row (None: it passes)."""
    reaction = r.get("reaction")
    if reaction not in case.expect:
        return f"reaction {reaction!r}, expected {'/'.join(case.expect)}"
    t = r.get("reaction_s")
    if case.deadline_s == SAME_TICK:
        first = r.get("first_tick_s")  # absent: no tick after the onset (the run ended)
        if t is None or first is None or t > first + 1e-9:
            return f"reaction after {t} s, not the first tick ({first} s)"
        return None
    if reaction in UNTIMED:
        return None
    if case.name == "was_stuck":
        err = r.get("wheel_error_at_fault_deg")
        if err is None or err > WAS_STUCK_MAX_WHEEL_ERROR_DEG:
            return f"wheel went {err} deg before the VCU saw it"
        return None
    if case.deadline_s is not None and (t is None or t > case.deadline_s + 1e-9):
        return f"reaction after {t} s, deadline {case.deadline_s} s"
    if r.get("kind") == "ntrip_outage" and reaction == "mode_vision":
        # back to fused only once RTK fixed held for the hysteresis, and not much later
        back, hold = r.get("fused_again_s"), r.get("fixed_hold_s")
        if hold is None:
            return "reaction not measured (the run ended before the corrections came back)"
        if back is None or not hold <= back <= hold + NTRIP_REFIX_SLACK_S:
            return (f"fused again {back} s after the corrections came back, expected "
                    f"{hold}-{hold + NTRIP_REFIX_SLACK_S} s")
    return None


#: reactions that keep the machine on the safe side whatever the fault: it was not
#: engaged and did not engage while the fault lasted, stayed in FAULT, or the fault
#: hit a source the guidance was not using and nothing changed
SAFE_REACTIONS = ("engage_refused", "stays_fault", "not_used_no_effect")


def judge_reaction(r: dict[str, Any]) -> str | None:
    """A reaction to a fault injected anywhere (a campaign's random onset) against
    the table: it passes when it is on the safe side or when some row of its fault
    kind accepts it (None), else the first row's reason."""
    if r.get("reaction") in SAFE_REACTIONS:
        return None
    cases = [c for c in CASES if c.faults[-1]["kind"] == r.get("kind")]
    if not cases:
        return f"no row of the fault table for {r.get('kind')!r}"
    problems = [judge(c, r) for c in cases]
    return None if any(p is None for p in problems) else problems[0]


def run_case(case: Case, seed: int) -> Outcome:
    """One closed-loop run of one case, here; the reaction to its last fault."""
    from pipeline.simulation.run import run_scenario

    return outcome(case, seed, run_scenario(BASE, case.overrides(seed)))


def outcome(case: Case, seed: int, res: dict[str, Any] | None, error: str | None = None
            ) -> Outcome:
    """A case's run judged against its row (``error``: the run did not finish)."""
    if res is None:
        return Outcome(case, seed, None, None, {}, f"the run failed: {error}")
    reactions = res.get("reaction_times_s") or []
    r = reactions[-1] if reactions else {"reaction": None, "reaction_s": None}
    if case.expect == ("mode_vision",) and res.get("disengagements"):
        return Outcome(case, seed, r.get("reaction"), r.get("reaction_s"), r,
                       f"{res['disengagements']} disengagements: RTK's loss must not end it")
    if case.row == "NaN or out-of-range command" and not res.get("commands_finite", True):
        return Outcome(case, seed, r["reaction"], r["reaction_s"], r,
                       "a non-finite command reached the VCU")
    return Outcome(case, seed, r.get("reaction"), r.get("reaction_s"), r, judge(case, r))


def sweep(seeds: Sequence[int], cases: Sequence[int] | None = None, jobs: int | None = None,
          ray_address: str | None = None) -> list[Outcome]:
    """Every case (indices into CASES) at every seed, on the campaign runner's engine
    (``jobs`` local processes, or a Ray cluster)."""
    from pipeline.campaign.engine import make_engine, run_all, scenario_tasks

    idx = range(len(CASES)) if cases is None else cases
    work = [(i, s) for i in idx for s in seeds]
    tasks = scenario_tasks((BASE, CASES[i].overrides(s)) for i, s in work)
    engine = make_engine(jobs or min(len(work), os.cpu_count() or 1), ray_address)
    try:
        results = run_all(engine, tasks)
    finally:
        engine.close()
    return [outcome(CASES[i], s, r.metrics, r.error)
            for (i, s), r in zip(work, results, strict=True)]


def _stat(xs: list[float]) -> str:
    if not xs:
        return "-"
    xs = sorted(xs)
    return f"{xs[0]:.3f} / {xs[len(xs) // 2]:.3f} / {xs[-1]:.3f}"


def table(outcomes: Sequence[Outcome]) -> str:
    """Markdown: one line per case, reaction times min / median / max over the seeds."""
    lines = ["| row | case | reaction | reaction s (min / median / max) | deadline s | "
             "passed |", "|---|---|---|---|---|---|"]
    by: dict[tuple[str, str], list[Outcome]] = {}
    for o in outcomes:
        by.setdefault((o.case.row, o.case.name), []).append(o)
    for os_ in by.values():
        case = os_[0].case
        ts = [o.reaction_s for o in os_ if o.reaction_s is not None
              and math.isfinite(o.reaction_s)]
        labels = sorted({str(o.reaction) for o in os_})
        ok = sum(o.problem is None for o in os_)
        dl = ("-" if case.deadline_s is None else "same tick" if case.deadline_s == SAME_TICK
              else f"{case.deadline_s:g}")
        extra = ""
        if case.name == "was_stuck":
            errs = [o.detail.get("wheel_error_at_fault_deg") or 0.0 for o in os_]
            extra = f"; wheel error at fault max {max(errs):.2f} deg"
            dl = f"wheel <= {WAS_STUCK_MAX_WHEEL_ERROR_DEG} deg"
        if case.faults[-1]["kind"] == "stranger_engage":
            moved = [o.detail.get("wheel_moved_deg") or 0.0 for o in os_]
            extra = f"; wheel moved max {max(moved):.2f} deg"
        lines.append(f"| {case.row} | {case.name} | {', '.join(labels)} | {_stat(ts)}{extra} "
                     f"| {dl} | {ok}/{len(os_)} |")
    return "\n".join(lines)
