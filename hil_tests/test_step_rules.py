"""The pure step's rules, one test each: the command it sends (limits, holds, the
counter), how it reads the engage switch, the direction of travel and the speed,
and what it hands the supervisor about the VCU (docs/safety.md).

The step runs on hand-made samples, one tick at a time; the VCU of the rig answers
as the contract says (it echoes the host's counter and follows the engage bit).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import pytest

from drivers.samples import Direction, GnssFix, SteeringCommand, VcuState, VcuStatus, WheelAngle
from pipeline.config.machine import MachineConfig, load_machine
from pipeline.guidance.core import GuidanceEstimate, GuidanceMemory
from pipeline.inputs import Inputs
from pipeline.safety import SupervisorState
from pipeline.step import COURSE_FLIP_DEG, DUAL_ANTENNA_FORWARD_DEG, Pipeline, State

ROOT = Path(__file__).resolve().parents[1]
S = SupervisorState
TICK_NS = 200_000_000


class Guide:
    """A healthy line asking for ``target`` deg (the test changes its fields)."""

    def __init__(self) -> None:
        self.ok = True
        self.target: float | None = 2.0
        self.offset: float | None = 0.02
        self.heading: float | None = 0.0

    def initial(self) -> GuidanceMemory:
        return GuidanceMemory()

    def update(self, mem: GuidanceMemory, inp: Any, health: Any, speed: float | None,
               now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        return mem, GuidanceEstimate(ok=self.ok, mode="rtk" if self.ok else "none",
                                     reason="rtk_fixed" if self.ok else "rtk_lost",
                                     lateral_offset_m=self.offset,
                                     heading_error_rad=self.heading,
                                     target_angle_deg=self.target)


def machine(**vehicle: Any) -> MachineConfig:
    m = load_machine(ROOT / "config" / "mock.yaml")
    if vehicle:
        m = dataclasses.replace(m, vehicle=dataclasses.replace(m.vehicle, **vehicle))
    return m


def with_safety(**safety: Any) -> MachineConfig:
    m = machine()
    return dataclasses.replace(m, safety=dataclasses.replace(m.safety, **safety))


class Rig:
    """The step on hand-made samples: 2 m/s forward (selector FORWARD), a live VCU
    that follows the contract, the switch released."""

    def __init__(self, m: MachineConfig | None = None) -> None:
        self.m = m or machine()
        self.guide = Guide()
        self.p = Pipeline(self.m, self.guide)
        self.state: State = self.p.initial_state()
        self.t = 1_000_000_000
        self.n = 0
        self.speed: float | None = 2.0
        self.course: float | None = 90.0
        self.heading: float | None = None  # dual antenna
        self.gnss_on = True
        self.switch: bool | None = False
        self.selector = Direction.FORWARD
        self.vcu_state = VcuState.READY
        self.vcu_follows = True
        self.echo_override: int | None = None
        self.host_alive = True
        self.heartbeat_age_s = 0.01
        self.override = False
        self.foreign = 0
        self.was_angle = 0.0
        self.was_valid = True
        self.vcu_on = True
        self.outs: list[Any] = []

    def inputs(self, **kw: Any) -> Inputs:
        self.n += 1
        cmd = self.state.last_command
        if self.vcu_follows and self.vcu_state in (VcuState.READY, VcuState.ENGAGED):
            self.vcu_state = VcuState.ENGAGED if cmd.engage else VcuState.READY
        echo = self.echo_override if self.echo_override is not None else (
            cmd.seq if self.n > 1 else None)
        vcu = VcuStatus(self.t - 5_000_000, self.n, self.vcu_state, self.was_angle, 0, 0.0, 0,
                        self.heartbeat_age_s, override=self.override,
                        engage_switch=self.switch, echo_seq=echo, host_alive=self.host_alive,
                        direction=self.selector, foreign_commands=self.foreign)
        fix = GnssFix(self.t - 10_000_000, self.n, None, 50.0, 8.0, 100.0, 4, 12, 0.8, 1.0,
                      self.speed, self.course, self.heading, 0.01, 0.01, 0.02)
        was = WheelAngle(self.t - 2_000_000, self.n, self.was_angle, 0, self.was_valid)
        return Inputs(self.t, None, fix if self.gnss_on else None,
                      vcu if self.vcu_on else None, was, **kw)

    def tick_edited(self, edit: Any, dt_ns: int = TICK_NS) -> Any:
        """One tick whose inputs ``edit(inputs)`` changes first."""
        self.t += dt_ns
        self.state, out = self.p.step(self.state, edit(self.inputs()), self.t)
        self.outs.append(out)
        return out

    def tick_fix(self, dt_ns: int = TICK_NS, **fix: Any) -> Any:
        """One tick with the fix's fields changed (seq, t_rx_ns ...)."""
        def edit(inp: Inputs) -> Inputs:
            assert inp.fix is not None
            return dataclasses.replace(inp, fix=dataclasses.replace(inp.fix, **fix))
        return self.tick_edited(edit, dt_ns)

    def frozen_speeds(self, ticks: int) -> list[float | None]:
        """The speed over ``ticks`` ticks of a receiver repeating its last fix."""
        frozen = self.n
        return [self.tick_fix(seq=frozen).speed_mps for _ in range(ticks)]

    def tick(self, n: int = 1, **kw: Any) -> Any:
        out = None
        for _ in range(n):
            self.t += TICK_NS
            self.state, out = self.p.step(self.state, self.inputs(**kw), self.t)
            self.outs.append(out)
        return out

    @property
    def sup(self) -> SupervisorState:
        return self.state.supervisor.state

    def press(self) -> Any:
        self.switch = False
        self.tick()
        self.switch = True
        out = self.tick()
        self.switch = False
        return out

    def engage(self) -> Any:
        self.tick(2)
        out = self.press()
        assert self.sup is S.ENGAGED, self.state.supervisor.last_blockers
        self.tick()
        return out

    def codes(self) -> list[str]:
        return [e.code for o in self.outs for e in o.events]


# ------------------------------------------------------------------ the command


def test_disengaged_the_step_sends_disengage_at_zero_with_a_counter_per_tick() -> None:
    rig = Rig()
    outs = [rig.tick() for _ in range(3)]
    assert [o.command for o in outs] == [SteeringCommand(False, 0.0, s) for s in (1, 2, 3)]
    assert [o.tick for o in outs] == [1, 2, 3]


def test_the_command_counter_wraps_at_256() -> None:
    rig = Rig()
    rig.state = dataclasses.replace(rig.state, seq=255)
    assert rig.tick().command.seq == 0


def test_engaged_the_step_sends_the_law_s_angle() -> None:
    rig = Rig()
    out = rig.engage()
    assert out.command.engage and out.command.target_angle_deg == 2.0


def test_the_angle_is_clamped_to_the_smaller_of_the_vcu_and_vehicle_limits() -> None:
    m = machine(max_wheel_angle_deg=20.0, max_wheel_rate_deg_s=1000.0)
    m = dataclasses.replace(m, vcu=dataclasses.replace(
        m.vcu, limits=dataclasses.replace(m.vcu.limits, max_angle_deg=25.0)))
    rig = Rig(m)
    rig.guide.target = 30.0
    rig.engage()
    assert rig.tick().command.target_angle_deg == 20.0
    rig.guide.target = -30.0
    assert rig.tick().command.target_angle_deg == -20.0
    m2 = dataclasses.replace(m, vehicle=dataclasses.replace(m.vehicle,
                                                            max_wheel_angle_deg=30.0))
    rig2 = Rig(m2)
    rig2.guide.target = 30.0
    rig2.engage()
    assert rig2.tick().command.target_angle_deg == 25.0


def test_the_angle_moves_at_most_max_wheel_rate_per_tick_from_the_last_command() -> None:
    rig = Rig(machine(max_wheel_rate_deg_s=10.0))  # 2 deg per 0.2 s tick
    rig.guide.target = 0.0
    rig.engage()
    rig.guide.target = 15.0
    angles = [rig.tick().command.target_angle_deg for _ in range(4)]
    assert angles == pytest.approx([2.0, 4.0, 6.0, 8.0])
    rig.guide.target = -15.0
    assert rig.tick().command.target_angle_deg == pytest.approx(6.0)


def test_at_engagement_the_rate_limit_starts_from_the_measured_wheel_angle() -> None:
    rig = Rig(machine(max_wheel_rate_deg_s=10.0))
    rig.was_angle = -5.0
    rig.guide.target = 10.0
    rig.tick(2)
    out = rig.press()
    assert out.decision.engage and out.command.target_angle_deg == pytest.approx(-3.0)


def test_one_overrun_repeats_the_last_angle() -> None:
    rig = Rig()
    rig.engage()
    rig.guide.target = 5.0
    assert rig.tick(overruns=1).command.target_angle_deg == 2.0
    assert rig.tick().command.target_angle_deg == 5.0  # the law again


def test_below_the_engage_speed_the_wheels_are_held_straight() -> None:
    rig = Rig()
    rig.engage()
    rig.speed = 0.3
    rig.tick()
    out = rig.tick()
    assert out.decision.engage and out.command.engage and out.command.target_angle_deg == 0.0


def test_an_angle_the_limiter_cannot_make_finite_refuses_with_bad_command() -> None:
    """At engagement the rate limit starts from the measured wheel angle: a NaN there
    (a sensor driver that let one through) gives no valid command."""
    rig = Rig()
    rig.was_angle = float("nan")
    rig.tick(2)
    out = rig.press()
    assert not out.command.engage and out.decision.blockers == ("bad_command",)


def test_a_non_finite_angle_from_the_guide_is_no_guidance() -> None:
    rig = Rig()
    rig.guide.target = float("nan")
    out = rig.tick(2)
    assert out.decision.blockers == ("no_guidance",) and not out.guidance.ok


def test_without_guidance_a_missing_angle_is_no_guidance_not_bad_command() -> None:
    rig = Rig()
    rig.guide.ok = False
    rig.guide.target = None
    b = rig.tick().decision.blockers
    assert "no_guidance" in b and "bad_command" not in b


def test_a_nan_law_output_while_engaged_disengages_to_fault() -> None:
    rig = Rig()
    rig.engage()
    rig.guide.target = float("nan")
    out = rig.tick()
    assert not out.command.engage and out.command.target_angle_deg == 0.0
    assert rig.sup is S.FAULT


@pytest.mark.parametrize(("offset", "heading_deg", "msg"), [
    (1.2, 0.0, "+1.20 m off the line (safety.max_offset_m 1)"),
    (-1.01, 0.0, "-1.01 m off the line (safety.max_offset_m 1)"),
    (0.0, 31.0, "+31.0 deg across the line (safety.max_heading_error_deg 30)"),
    (0.0, -45.0, "-45.0 deg across the line (safety.max_heading_error_deg 30)"),
])
def test_far_off_the_line_the_step_refuses_to_steer_with_off_line(
        offset: float, heading_deg: float, msg: str) -> None:
    rig = Rig()
    rig.guide.offset = offset
    rig.guide.heading = math.radians(heading_deg)
    rig.tick(2)
    out = rig.press()
    assert not out.command.engage
    assert [e.message for e in out.events if e.code == "off_line"] == [msg]


def test_just_inside_the_offset_and_heading_limits_the_step_engages() -> None:
    rig = Rig()
    rig.guide.offset = 0.99
    rig.guide.heading = math.radians(29.0)
    rig.engage()


# ------------------------------------------------------------------ the switch


def test_a_press_is_a_release_then_a_press_of_the_switch() -> None:
    rig = Rig()
    rig.switch = True  # held at start
    rig.tick(4)
    assert rig.sup is S.READY
    rig.switch = False
    rig.tick()
    rig.switch = True
    rig.tick()
    assert rig.sup is S.ENGAGED


def test_a_switch_held_after_a_press_is_not_a_second_press() -> None:
    rig = Rig()
    rig.engage()
    rig.switch = True
    rig.tick()
    rig.tick(operator_disengage=True)
    assert rig.sup is S.DISENGAGED
    rig.tick(3)  # still held: nothing
    assert rig.sup is S.READY


def test_a_switch_read_from_a_dead_vcu_arms_nothing() -> None:
    rig = Rig()
    rig.switch = True
    rig.tick()
    rig.heartbeat_age_s = 5.0  # a stale status: not believed
    rig.switch = False
    rig.tick()
    rig.heartbeat_age_s = 0.01
    rig.switch = True
    rig.tick(2)
    assert rig.sup is S.READY


def test_an_engage_request_from_the_screen_engages() -> None:
    rig = Rig()
    rig.tick(2)
    rig.tick(operator_engage=True)
    assert rig.sup is S.ENGAGED
    rig.tick(operator_disengage=True)
    assert rig.sup is S.DISENGAGED


# ------------------------------------------------------------------ the VCU


def test_a_vcu_whose_heartbeat_is_older_than_its_timeout_is_not_alive() -> None:
    rig = Rig()
    rig.heartbeat_age_s = rig.m.vcu.heartbeat_timeout_s + 0.001
    assert "vcu_not_alive" in rig.tick().decision.blockers
    rig.heartbeat_age_s = rig.m.vcu.heartbeat_timeout_s
    assert "vcu_not_alive" not in rig.tick().decision.blockers


def test_an_offline_or_missing_vcu_is_not_alive() -> None:
    rig = Rig()
    rig.vcu_state = VcuState.OFFLINE
    rig.vcu_follows = False
    assert "vcu_not_alive" in rig.tick().decision.blockers
    rig.vcu_on = False
    assert "vcu_not_alive" in rig.tick().decision.blockers


def test_a_vcu_that_echoes_a_counter_this_host_did_not_send_blocks_and_faults() -> None:
    rig = Rig()
    rig.tick(2)
    rig.echo_override = (rig.state.seq + 7) % 256
    assert "vcu_foreign_command" in rig.tick().decision.blockers


def test_an_echo_one_tick_late_is_this_host_s_own() -> None:
    rig = Rig()
    rig.tick(2)
    rig.echo_override = (rig.state.seq - 1) % 256
    assert "vcu_foreign_command" not in rig.tick().decision.blockers


def test_the_echo_is_not_judged_before_the_first_tick_or_without_a_counter() -> None:
    rig = Rig()
    rig.echo_override = 77
    assert "vcu_foreign_command" not in rig.tick().decision.blockers  # tick 0
    rig2 = Rig()
    rig2.vcu_follows = True
    rig2.tick()
    assert "vcu_foreign_command" not in rig2.tick().decision.blockers


def test_the_vcu_confirms_only_with_this_tick_s_counter_and_the_host_alive() -> None:
    rig = Rig()
    rig.engage()
    rig.echo_override = (rig.state.seq - 1) % 256  # one tick late, every tick
    rig.tick(2)
    assert rig.sup is S.FAULT and rig.state.supervisor.fault_code == "vcu_not_engaged"
    rig2 = Rig()
    rig2.engage()
    rig2.host_alive = False
    rig2.tick(2)
    assert rig2.sup is S.FAULT


def test_a_foreign_command_on_the_bus_is_a_fault() -> None:
    rig = Rig()
    rig.tick(2)
    rig.foreign = 1
    rig.tick()
    assert rig.sup is S.FAULT and rig.state.supervisor.fault_code == "vcu_foreign_command"


def test_the_vcu_s_override_bit_blocks_engaging() -> None:
    rig = Rig()
    rig.override = True
    rig.tick(2)
    out = rig.press()
    assert not out.command.engage and "operator_override" in out.decision.blockers


def test_an_invalid_wheel_angle_blocks_engaging() -> None:
    rig = Rig()
    rig.was_valid = False
    assert "was_invalid" in rig.tick().decision.blockers


# ------------------------------------------------------------------ direction


def test_the_selector_in_reverse_is_reverse_and_a_negative_speed() -> None:
    rig = Rig()
    rig.selector = Direction.REVERSE
    out = rig.tick(2)
    assert "reverse" in out.decision.blockers and out.speed_mps == pytest.approx(-2.0, abs=0.3)


def test_an_unknown_selector_and_no_dual_antenna_is_direction_unknown() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    assert "direction_unknown" in rig.tick(2).decision.blockers


@pytest.mark.parametrize(("course", "heading", "blocker"), [
    (90.0, 95.0, None),
    (90.0, 90.0 + DUAL_ANTENNA_FORWARD_DEG - 1.0, None),
    (90.0, 90.0 + DUAL_ANTENNA_FORWARD_DEG + 1.0, "reverse"),
    (10.0, 190.0, "reverse"),
    (350.0, 20.0, None),  # across north
])
def test_without_a_selector_the_dual_antenna_heading_gives_the_direction(
        course: float, heading: float, blocker: str | None) -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = course, heading
    b = rig.tick(2).decision.blockers
    assert ("reverse" in b) == (blocker == "reverse")
    assert "direction_unknown" not in b


def test_the_selector_and_the_antennas_disagreeing_is_direction_unknown() -> None:
    rig = Rig()
    rig.course, rig.heading = 90.0, 270.0  # the antennas say reverse
    assert "direction_unknown" in rig.tick(2).decision.blockers


def test_standing_the_antennas_say_nothing_about_the_next_motion() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = 90.0, 90.0
    rig.tick(2)
    rig.speed = 0.0
    rig.tick()
    assert rig.state.gnss_direction is Direction.UNKNOWN


def test_the_antennas_direction_is_forgotten_when_the_fix_is_lost() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = 90.0, 90.0
    rig.tick(2)
    assert rig.state.gnss_direction is Direction.FORWARD
    rig.gnss_on = False
    rig.tick(3)
    assert rig.state.gnss_direction is Direction.UNKNOWN


def test_a_course_that_turns_round_without_the_lever_is_direction_unknown() -> None:
    rig = Rig()
    rig.tick(2)
    rig.course = 90.0 + COURSE_FLIP_DEG + 5.0
    out = rig.tick()
    assert "direction_unknown" in out.decision.blockers and rig.state.motion_flipped
    rig.course = 90.0  # and back: the flip undone
    assert "direction_unknown" not in rig.tick().decision.blockers


def test_a_course_change_within_the_flip_limit_is_a_turn() -> None:
    rig = Rig()
    rig.tick(2)
    rig.course = 90.0 + COURSE_FLIP_DEG - 5.0
    rig.tick()
    assert not rig.state.motion_flipped


def test_moving_the_lever_resets_the_course_reference() -> None:
    rig = Rig()
    rig.tick(2)
    rig.selector = Direction.REVERSE
    rig.course = 270.0
    rig.tick()
    assert not rig.state.motion_flipped and rig.state.course_ref_deg == 270.0


def test_the_course_reference_survives_a_stop() -> None:
    rig = Rig()
    rig.tick(2)
    rig.speed = 0.0
    rig.course = 270.0
    rig.tick()
    assert rig.state.course_ref_deg == 90.0
    rig.speed = 1.0
    rig.tick()
    assert rig.state.motion_flipped


# ------------------------------------------------------------------ speed


def test_the_speed_is_extrapolated_from_the_fix_with_the_filtered_acceleration() -> None:
    rig = Rig()
    rig.speed = 2.0
    rig.tick(2)
    rig.speed = 2.2  # +1 m/s2 over the 0.2 s between fixes
    out = rig.tick()
    # a = 1.0 filtered by 0.5 -> 0.5; the fix is 10 ms old
    assert out.speed_mps == pytest.approx(2.2 + 0.5 * 0.01)
    assert rig.state.accel_mps2 == pytest.approx(0.5)


def test_the_acceleration_is_bounded_by_max_accel() -> None:
    rig = Rig()
    rig.tick(2)
    rig.speed = 4.0  # 10 m/s2: a glitch
    rig.tick()
    assert rig.state.accel_mps2 == pytest.approx(0.5 * rig.m.safety.max_accel_mps2)


def test_the_speed_is_held_for_speed_hold_s_after_the_fix_stops_then_unknown() -> None:
    rig = Rig()
    rig.tick(3)
    rig.gnss_on = False
    out = rig.tick()  # the last fix is 0.21 s old: beyond speed_hold_s 0.2
    assert out.speed_mps is None
    rig2 = Rig(with_safety(speed_hold_s=0.5))
    rig2.tick(3)
    rig2.gnss_on = False
    out = rig2.tick()
    assert out.speed_mps == pytest.approx(2.0)


def test_extrapolation_never_turns_forward_motion_into_reverse() -> None:
    rig = Rig()
    rig.tick(2)
    rig.speed = 0.001
    rig.state = dataclasses.replace(rig.state, accel_mps2=-3.0)
    out = rig.tick()
    assert out.speed_mps is not None and out.speed_mps >= 0.0


def test_no_fix_ever_is_no_speed() -> None:
    rig = Rig()
    rig.gnss_on = False
    out = rig.tick(2)
    assert out.speed_mps is None and "no_speed" in out.decision.blockers


def test_a_fix_without_a_finite_speed_is_no_new_speed() -> None:
    rig = Rig()
    rig.speed = float("nan")
    assert rig.tick(2).speed_mps is None


# ------------------------------------------------------------------ after a failure


def test_after_a_failure_the_step_is_in_fault_disarmed_with_the_next_counter() -> None:
    rig = Rig()
    rig.engage()
    seq = rig.state.seq
    st = rig.p.after_failure(rig.state, "step_exception", "boom", rig.t)
    assert st.seq == (seq + 1) % 256 and not st.switch_armed
    assert st.last_command == SteeringCommand(False, 0.0, st.seq)
    assert st.supervisor.state is S.FAULT and st.supervisor.fault_code == "step_exception"


def test_outputs_report_which_inputs_are_alive() -> None:
    rig = Rig()
    rig.gnss_on = False
    out = rig.tick(3)
    assert out.inputs_alive == (False, False, True, True)


# ------------------------------------------------------------------ more rules


@pytest.mark.parametrize(("a", "want"), [(0.0, 0.0), (179.0, 179.0), (181.0, -179.0),
                                         (-179.0, -179.0), (190.0, -170.0), (-190.0, 170.0),
                                         (725.0, 5.0), (38.14 - 128.14, 38.14 - 128.14)])
def test_angle_differences_are_wrapped_into_minus_180_to_180(a: float, want: float) -> None:
    from pipeline.step import _wrap_deg
    assert _wrap_deg(a) == pytest.approx(want)


def test_an_input_that_raised_is_counted_against_that_input_only() -> None:
    rig = Rig()
    rig.tick(errors=("gnss:DriverTimeoutError: no data: port /dev/ttyACM0",))
    h = rig.state.health
    assert (h.camera.errors, h.gnss.errors, h.vcu.errors, h.was.errors) == (0, 1, 0, 0)
    rig.tick(errors=("camera:X", "vcu:Y", "was:Z"))
    h = rig.state.health
    assert (h.camera.errors, h.gnss.errors, h.vcu.errors, h.was.errors) == (1, 1, 1, 1)


def test_a_receiver_repeating_its_last_fix_with_fresh_stamps_loses_the_speed() -> None:
    """A frozen receiver (same sentence, new receive times) is no speed once its last
    new fix is older than speed_hold_s, whatever the stamps say."""
    rig = Rig()
    rig.tick(2)
    speeds = rig.frozen_speeds(4)
    assert speeds[0] == pytest.approx(2.0)  # 0.2 s since the last new fix: held
    assert speeds[1:] == [None, None, None]


def test_two_fixes_stamped_at_the_same_instant_are_one_speed_sample() -> None:
    rig = Rig()
    rig.tick(2)
    out = rig.tick_fix(TICK_NS // 2, t_rx_ns=rig.state.fix_t_ns)
    assert out.speed_mps == pytest.approx(2.0) and rig.state.accel_mps2 == 0.0


def test_the_acceleration_is_a_first_order_filter_of_the_fix_to_fix_acceleration() -> None:
    rig = Rig()
    rig.tick(2)
    rig.speed = 2.2  # +1 m/s2
    rig.tick()
    rig.speed = 2.2  # 0 m/s2: the filter halves what it had
    rig.tick()
    assert rig.state.accel_mps2 == pytest.approx(0.25)
    rig.speed = 2.1  # -0.5 m/s2
    rig.tick()
    assert rig.state.accel_mps2 == pytest.approx(0.5 * (0.25 - 0.5))


def test_from_a_standstill_an_accelerating_machine_is_extrapolated_forward() -> None:
    rig = Rig()
    rig.speed = 0.0
    rig.tick(2)
    rig.state = dataclasses.replace(rig.state, accel_mps2=1.0)
    out = rig.tick()
    # the new fix says 0 again: the filter halves the 1 m/s2, over the fix's 10 ms age
    assert out.speed_mps == pytest.approx(0.5 * 0.01)


def test_an_extrapolation_that_would_reverse_the_machine_stops_it_at_zero() -> None:
    rig = Rig(with_safety(speed_hold_s=0.5))
    rig.tick(2)
    rig.speed = 0.05
    rig.tick()  # -9.75 m/s2 between the fixes, bounded to -3 and filtered
    rig.gnss_on = False
    out = rig.tick()  # 0.05 m/s extrapolated over 0.21 s at about -3 m/s2
    assert out.speed_mps == 0.0


def test_the_guide_is_given_the_step_s_speed_and_its_memory_back() -> None:
    @dataclasses.dataclass(frozen=True)
    class Counted(GuidanceMemory):
        n: int = 0

    rig = Rig()
    seen: list[Any] = []
    update = rig.guide.update

    def spy(mem: Any, inp: Any, health: Any, speed: float | None,
            now_ns: int, engaged: bool = False) -> tuple[GuidanceMemory, GuidanceEstimate]:
        seen.append((getattr(mem, "n", None), speed))
        _, est = update(mem, inp, health, speed, now_ns)
        return Counted(len(seen)), est

    rig.guide.update = spy  # type: ignore[method-assign]
    rig.tick(3)
    assert [s for _, s in seen][1:] == [pytest.approx(2.0), pytest.approx(2.0)]
    assert [n for n, _ in seen] == [None, 1, 2]


def test_at_exactly_the_offset_and_heading_limits_the_step_still_steers() -> None:
    rig = Rig()
    rig.guide.offset = rig.m.safety.max_offset_m
    rig.engage()
    rig2 = Rig()
    rig2.guide.heading = math.radians(rig2.m.safety.max_heading_error_deg)
    rig2.engage()


def test_at_exactly_the_stop_speed_the_antennas_and_the_course_count() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.speed = rig.m.safety.stop_speed_mps
    rig.course, rig.heading = 90.0, 90.0
    rig.tick(2)
    assert rig.state.gnss_direction is Direction.FORWARD
    assert rig.state.course_ref_deg == 90.0


def test_at_exactly_the_dual_antenna_limit_the_antennas_say_reverse() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = 90.0, 90.0 + DUAL_ANTENNA_FORWARD_DEG
    rig.tick(2)
    assert rig.state.gnss_direction is Direction.REVERSE


def test_a_turn_of_exactly_the_flip_limit_is_still_a_turn() -> None:
    rig = Rig()
    rig.tick(2)
    rig.course = 90.0 + COURSE_FLIP_DEG
    rig.tick()
    assert not rig.state.motion_flipped


@pytest.mark.parametrize(("course", "heading"), [(float("nan"), 90.0), (90.0, float("nan"))])
def test_a_non_finite_course_or_heading_says_nothing_about_the_direction(
        course: float, heading: float) -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = 90.0, 90.0
    rig.tick(2)
    rig.course, rig.heading = course, heading
    rig.tick()
    assert rig.state.gnss_direction is Direction.FORWARD


def test_the_vcu_s_fault_code_reaches_the_operator() -> None:
    rig = Rig()
    rig.vcu_follows = False
    rig.vcu_state = VcuState.FAULT
    rig.tick(2)

    def faulted(inp: Inputs) -> Inputs:
        assert inp.vcu is not None
        return dataclasses.replace(inp, vcu=dataclasses.replace(
            inp.vcu, fault_code=0xFF03, engage_switch=True))

    out = rig.tick_edited(faulted)
    assert [e.message for e in out.events if e.code == "fault_acknowledged"] == [
        "VCU fault 0xFF03"]


def test_the_guide_s_events_reach_the_outputs() -> None:
    from pipeline.safety import Event, Severity
    rig = Rig()
    ev = Event(0, "rtk_float", Severity.WARNING, "RTK float")
    update = rig.guide.update

    def with_event(*a: Any, **kw: Any) -> tuple[GuidanceMemory, GuidanceEstimate]:
        m, est = update(*a, **kw)
        return m, dataclasses.replace(est, events=(ev,))

    rig.guide.update = with_event  # type: ignore[method-assign]
    assert ev in rig.tick().events


def test_a_vcu_that_does_not_see_this_host_blocks_engaging() -> None:
    rig = Rig()
    rig.host_alive = False
    assert "vcu_host_not_alive" in rig.tick(2).decision.blockers


def test_a_non_finite_angle_never_reaches_the_vcu_whatever_path_made_it() -> None:
    """The last-resort check: a corrupt held angle (one overrun repeats it) is not
    sent; the step disengages and latches bad_command."""
    rig = Rig()
    rig.engage()
    # a corrupt memory: the held angle NaN, the rate limit starting from the sensor
    bad = dataclasses.replace(rig.state.last_command, engage=False,
                              target_angle_deg=float("nan"))
    rig.state = dataclasses.replace(rig.state, last_command=bad)
    rig.vcu_follows = False  # the VCU still engaged from the last real command
    out = rig.tick(overruns=1)
    assert out.command.engage is False and out.command.target_angle_deg == 0.0
    sup = rig.state.supervisor
    assert sup.state is S.FAULT and sup.fault_code == "bad_command"
    nxt = rig.tick()
    assert [e.message for e in nxt.events if e.code == "bad_command"] == [
        "a non-finite angle reached the command"]


def test_the_speed_is_held_for_exactly_speed_hold_s() -> None:
    rig = Rig()
    rig.tick(2)
    rig.tick_fix(t_rx_ns=rig.t + TICK_NS)  # received at the tick itself
    rig.gnss_on = False
    out = rig.tick()  # exactly speed_hold_s (0.2 s) later, the receiver silent
    assert out.speed_mps == pytest.approx(2.0)


def test_a_frozen_receiver_is_no_speed_after_a_longer_hold_too() -> None:
    rig = Rig(with_safety(speed_hold_s=0.3))
    rig.tick(2)
    speeds = rig.frozen_speeds(3)
    assert speeds[0] == pytest.approx(2.0) and speeds[1:] == [None, None]


def test_at_exactly_the_stop_speed_a_fix_without_a_heading_keeps_the_direction() -> None:
    rig = Rig()
    rig.selector = Direction.UNKNOWN
    rig.course, rig.heading = 90.0, 90.0
    rig.tick(2)
    rig.heading = None
    rig.speed = rig.m.safety.stop_speed_mps
    rig.tick()
    assert rig.state.gnss_direction is Direction.FORWARD
    rig.speed = 0.0
    rig.tick()
    assert rig.state.gnss_direction is Direction.UNKNOWN


def test_at_exactly_the_heading_limit_the_step_still_steers() -> None:
    """(45 deg: a limit some double's degrees equal exactly.)"""
    rig = Rig(with_safety(max_heading_error_deg=45.0))
    h = math.radians(45.0)
    while math.degrees(h) < 45.0:
        h = math.nextafter(h, 1.0)
    assert math.degrees(h) == 45.0
    rig.guide.heading = h
    rig.engage()


def test_an_echo_one_tick_late_across_the_counter_wrap_is_this_host_s_own() -> None:
    rig = Rig()
    rig.engage()
    rig.state = dataclasses.replace(rig.state, seq=0)  # the host's counter just wrapped
    rig.echo_override = 255
    out = rig.tick()
    assert "vcu_foreign_command" not in [e.code for e in out.events]


def test_a_foreign_echo_counts_from_the_second_tick() -> None:
    rig = Rig()
    rig.tick()
    rig.echo_override = (rig.state.seq + 9) % 256
    assert "vcu_foreign_command" in rig.tick().decision.blockers


def test_the_speed_is_extrapolated_at_most_speed_hold_s_ahead() -> None:
    rig = Rig(with_safety(speed_hold_s=0.05))
    rig.tick(2)
    rig.state = dataclasses.replace(rig.state, accel_mps2=1.0)
    out = rig.tick_fix(TICK_NS // 2, t_rx_ns=rig.t + TICK_NS // 2 - 150_000_000)  # 150 ms old
    a = rig.state.accel_mps2
    assert out.speed_mps == pytest.approx(2.0 + a * 0.05)
