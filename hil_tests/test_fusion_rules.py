"""The fusion filter's rules (pipeline/guidance/fusion.py), each against what a
Kalman filter with this model must do, worked out independently in the test: the
motion model and its covariance, the scalar update in closed form, the innovation
gate, the noise of each source, and the counters the guide reads for health."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from pipeline.config.machine import FusionConfig
from pipeline.guidance import fusion
from pipeline.guidance.fusion import BIG, FilterState

CFG = FusionConfig()
T0 = 1_000_000_000


def state(x: tuple[float, float, float] = (0.1, 0.02, 0.05),
          p: tuple[float, ...] = (0.04, 0.001, 0.0, 0.001, 0.0009, 0.0, 0.0, 0.0, 0.01),
          initialised: bool = True) -> FilterState:
    return FilterState(x=x, p=p, t_ns=T0, initialised=initialised)


# ------------------------------------------------------------------ the prior


def test_the_prior_knows_nothing_of_offset_and_heading_and_the_bias_to_its_prior() -> None:
    s = fusion.initial(CFG, bias_m=0.07)
    assert s.x == (0.0, 0.0, 0.07) and not s.initialised and s.t_ns is None
    assert s.P[0, 0] == BIG and s.P[1, 1] == BIG
    assert s.bias_sigma_m == pytest.approx(CFG.bias_prior_m)
    assert fusion.initial(CFG, bias_sigma_m=0.3).bias_sigma_m == pytest.approx(0.3)
    assert s.bias_m == 0.07


# ------------------------------------------------------------------ motion


def test_the_first_prediction_only_sets_the_time() -> None:
    s = fusion.initial(CFG)
    s2 = fusion.predict(s, CFG, T0, 3.0, 0.1, 0.0)
    assert s2.t_ns == T0 and s2.x == s.x and s2.p == s.p


def test_prediction_moves_offset_and_heading_with_the_vehicle() -> None:
    s = state()
    dt = 0.2
    s2 = fusion.predict(s, CFG, T0 + int(dt * 1e9), 2.0, 0.05, 0.01)
    e, psi, b = s.x
    assert s2.x[0] == pytest.approx(e + 2.0 * math.sin(psi) * dt, rel=1e-12)
    assert s2.x[1] == pytest.approx(psi + (0.05 - 2.0 * 0.01) * dt, rel=1e-12)
    assert s2.x[2] == b and s2.t_ns == T0 + int(dt * 1e9)


def test_prediction_grows_the_covariance_by_the_jacobian_and_the_process_noise() -> None:
    s = state()
    dt = 0.2
    s2 = fusion.predict(s, CFG, T0 + int(dt * 1e9), 2.0, 0.0, 0.0)
    F = np.eye(3)
    F[0, 1] = 2.0 * math.cos(s.x[1]) * dt
    Q = np.diag([CFG.process_offset_mps ** 2 * dt,
                 math.radians(CFG.process_heading_deg_s) ** 2 * dt,
                 CFG.bias_walk_m_per_s ** 2 * dt])
    np.testing.assert_allclose(s2.P, F @ s.P @ F.T + Q, rtol=1e-12, atol=1e-18)


def test_time_never_runs_backwards_in_a_prediction() -> None:
    s = state()
    s2 = fusion.predict(s, CFG, T0 - 10**9, 2.0, 0.1, 0.0)
    assert s2.x == s.x and s2.p == pytest.approx(s.p)


def test_motion_that_is_not_finite_is_counted_and_taken_as_no_motion() -> None:
    s = state()
    s2 = fusion.predict(s, CFG, T0 + 200_000_000, float("nan"), 0.1, 0.0)
    assert s2.rejected_nonfinite == 1
    assert s2.x == s.x  # no motion
    assert s2.P[0, 0] > s.P[0, 0]  # but the uncertainty still grows
    s3 = fusion.predict(s, CFG, T0 + 200_000_000, 2.0, float("inf"), 0.0)
    assert s3.rejected_nonfinite == 1


# ------------------------------------------------------------------ the update


def test_a_scalar_offset_update_is_the_closed_form_kalman_update() -> None:
    s = state()
    z, r = 0.16, 0.0004
    s2, ok, d2 = fusion.update(s, np.array([z]), np.array([[1.0, 0.0, 0.0]]),
                               np.array([[r]]), 100.0)
    P = s.P
    S = P[0, 0] + r
    K = P[:, 0] / S
    nu = z - s.x[0]
    assert ok and d2 == pytest.approx(nu * nu / S, rel=1e-12)
    np.testing.assert_allclose(s2.x, np.array(s.x) + K * nu, rtol=1e-12)
    np.testing.assert_allclose(s2.P, P - np.outer(K, P[0, :]), rtol=1e-9, atol=1e-15)
    assert s2.initialised


def test_the_posterior_covariance_stays_symmetric() -> None:
    s = state()
    H = np.array([[1.0, 2.0, -1.0], [0.0, 1.0, 0.0]])
    s2, ok, _ = fusion.update(s, np.array([0.12, 0.03]), H, np.diag([1e-4, 1e-4]), 100.0)
    assert ok and np.array_equal(s2.P, s2.P.T)


def test_an_innovation_beyond_the_gate_is_refused_once_initialised() -> None:
    s = state()
    H, R = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0004]])
    far = s.x[0] + 5.0 * math.sqrt(s.P[0, 0] + 0.0004)  # d2 = 25
    s2, ok, d2 = fusion.update(s, np.array([far]), H, R, 11.8)
    assert not ok and s2 is s and d2 == pytest.approx(25.0)
    _, ok, _ = fusion.update(s, np.array([far]), H, R, 25.0 + 1e-6)
    assert ok  # at the gate: accepted
    fresh = state(initialised=False)
    _, ok, _ = fusion.update(fresh, np.array([far]), H, R, 11.8)
    assert ok  # the first measurement initialises, whatever it says


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_measurement_that_is_not_finite_is_refused_with_an_infinite_d2(bad: float) -> None:
    s = state()
    H = np.array([[1.0, 0.0, 0.0]])
    for z, r in (([bad], [[0.01]]), ([0.1], [[bad]])):
        s2, ok, d2 = fusion.update(s, np.array(z), H, np.array(r), 100.0)
        assert not ok and s2 is s and math.isinf(d2)
    _, ok, d2 = fusion.update(s, np.array([0.1]), np.array([[bad, 0.0, 0.0]]),
                              np.array([[0.01]]), 100.0)
    assert not ok and math.isinf(d2)
    broken = state(x=(bad, 0.0, 0.0))
    _, ok, d2 = fusion.update(broken, np.array([0.1]), H, np.array([[0.01]]), 100.0)
    assert not ok and math.isinf(d2)


def test_a_measurement_that_is_not_a_number_at_all_is_refused() -> None:
    s = state()
    _, ok, d2 = fusion.update(s, None, np.array([[1.0, 0.0, 0.0]]),  # type: ignore[arg-type]
                              np.array([[0.01]]), 100.0)
    assert not ok and math.isinf(d2)
    _, ok, d2 = fusion.update(s, np.array(["x"]), np.array([[1.0, 0.0, 0.0]]),
                              np.array([[0.01]]), 100.0)
    assert not ok and math.isinf(d2)


def test_a_singular_innovation_covariance_is_refused() -> None:
    s = state(p=(0.0,) * 9)
    _, ok, d2 = fusion.update(s, np.array([0.1]), np.array([[1.0, 0.0, 0.0]]),
                              np.array([[0.0]]), 100.0)
    assert not ok and math.isinf(d2)


def test_the_heading_innovation_is_wrapped_round_the_circle() -> None:
    s = state(x=(0.0, math.pi - 0.01, 0.0))
    H = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    _s2, ok, d2 = fusion.update(s, np.array([0.0, -math.pi + 0.01]), H,
                               np.diag([1e-4, 1e-4]), 100.0)
    P = s.P
    S = P[:2, :2] + np.diag([1e-4, 1e-4])
    nu = np.array([0.0, 0.02])
    assert ok and d2 == pytest.approx(float(nu @ np.linalg.inv(S) @ nu), rel=1e-9)


# ------------------------------------------------------------------ the sources


def test_vision_noise_is_sigma_at_quality_one_and_grows_to_infinity_at_the_floor() -> None:
    assert fusion.vision_sigma(CFG, 1.0) == CFG.vision_sigma_m
    q = 0.8
    frac = (q - CFG.vision_quality_floor) / (1.0 - CFG.vision_quality_floor)
    assert fusion.vision_sigma(CFG, q) == pytest.approx(CFG.vision_sigma_m / frac)
    assert math.isinf(fusion.vision_sigma(CFG, CFG.vision_quality_floor))
    assert math.isinf(fusion.vision_sigma(CFG, 0.1))


def test_vision_measures_the_offset_from_the_rows_at_its_anchor() -> None:
    """Vision reads e - b + psi * x_anchor: the same state gives the same reading."""
    s = state()
    e, psi, b = s.x
    xa = 4.0
    s2, ok = fusion.measure_vision(s, CFG, e - b + psi * xa, psi, 1.0, xa)
    assert ok
    np.testing.assert_allclose(s2.x, s.x, atol=1e-12)  # a reading of the truth moves nothing
    s3, ok = fusion.measure_vision(s, CFG, e - b + psi * xa + 0.01, psi, 1.0, xa)
    assert ok and s3.x[0] - s3.x[2] + s3.x[1] * xa > e - b + psi * xa


def test_vision_with_and_without_a_heading_uses_its_noise_and_gate() -> None:
    s = state()
    e, psi, b = s.x
    sig = fusion.vision_sigma(CFG, 0.9)
    sh = math.radians(CFG.vision_heading_sigma_deg) * sig / CFG.vision_sigma_m
    z = e - b + 0.05
    s_off, _ = fusion.measure_vision(s, CFG, z, None, 0.9)
    want, _, _ = fusion.update(s, np.array([z]), np.array([[1.0, 0.0, -1.0]]),
                               np.array([[sig * sig]]), CFG.gate_chi2 / 2)
    np.testing.assert_allclose(s_off.x, want.x, rtol=1e-12)
    s_both, _ = fusion.measure_vision(s, CFG, z, psi + 0.01, 0.9)
    want2, _, _ = fusion.update(s, np.array([z, psi + 0.01]),
                                np.array([[1.0, 0.0, -1.0], [0.0, 1.0, 0.0]]),
                                np.diag([sig * sig, sh * sh]), CFG.gate_chi2)
    np.testing.assert_allclose(s_both.x, want2.x, rtol=1e-12)


def test_an_offset_only_reading_is_gated_at_half_the_two_dof_gate() -> None:
    s = state()
    sig = CFG.vision_sigma_m
    S = s.P[0, 0] + s.P[2, 2] - 2 * s.P[0, 2] + sig * sig
    e, _, b = s.x
    inside = e - b + math.sqrt(0.95 * CFG.gate_chi2 / 2 * S)
    outside = e - b + math.sqrt(1.05 * CFG.gate_chi2 / 2 * S)
    assert fusion.measure_vision(s, CFG, inside, None, 1.0)[1]
    assert not fusion.measure_vision(s, CFG, outside, None, 1.0)[1]


def test_gated_readings_are_counted_in_a_row_and_an_accepted_one_resets_the_count() -> None:
    s = state()
    e, psi, b = s.x
    for n in (1, 2):
        s, ok = fusion.measure_vision(s, CFG, e - b + 3.0, psi, 1.0)
        assert not ok and s.gated_vision == n
    s, ok = fusion.measure_vision(s, CFG, e - b, psi, 1.0)
    assert ok and s.gated_vision == 0
    for n in (1, 2):
        s, ok = fusion.measure_rtk(s, CFG, s.x[0] + 3.0, s.x[1], 0.01)
        assert not ok and s.gated_rtk == n
    s, ok = fusion.measure_rtk(s, CFG, s.x[0], s.x[1], 0.01)
    assert ok and s.gated_rtk == 0


def test_vision_below_its_quality_floor_is_no_reading_and_no_disagreement() -> None:
    s = state()
    s2, ok = fusion.measure_vision(s, CFG, 9.0, 0.0, CFG.vision_quality_floor)
    assert not ok and s2 is s


@pytest.mark.parametrize("args", [(float("nan"), 0.0, 1.0, 0.0), (0.0, float("inf"), 1.0, 0.0),
                                  (0.0, 0.0, float("nan"), 0.0), (0.0, 0.0, 1.0, float("nan"))])
def test_a_vision_reading_that_is_not_finite_is_gated_and_counted(args: tuple) -> None:
    s = state()
    s2, ok = fusion.measure_vision(s, CFG, *args)
    assert not ok and s2.x == s.x and s2.gated_vision == 1 and s2.rejected_nonfinite == 1


def test_rtk_measures_the_offset_from_the_line_with_gst_noise_never_below_its_floor() -> None:
    s = state()
    z = s.x[0] + 0.02
    s_small, _ = fusion.measure_rtk(s, CFG, z, None, 0.001)
    want, _, _ = fusion.update(s, np.array([z]), np.array([[1.0, 0.0, 0.0]]),
                               np.array([[CFG.rtk_sigma_min_m ** 2]]), CFG.gate_chi2 / 2)
    np.testing.assert_allclose(s_small.x, want.x, rtol=1e-12)
    s_big, _ = fusion.measure_rtk(s, CFG, z, None, 0.05)
    want_big, _, _ = fusion.update(s, np.array([z]), np.array([[1.0, 0.0, 0.0]]),
                                   np.array([[0.05 ** 2]]), CFG.gate_chi2 / 2)
    np.testing.assert_allclose(s_big.x, want_big.x, rtol=1e-12)
    sh = math.radians(CFG.rtk_heading_sigma_deg)
    s_h, _ = fusion.measure_rtk(s, CFG, z, s.x[1] + 0.01, 0.02)
    want_h, _, _ = fusion.update(s, np.array([z, s.x[1] + 0.01]),
                                 np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
                                 np.diag([0.02 ** 2, sh * sh]), CFG.gate_chi2)
    np.testing.assert_allclose(s_h.x, want_h.x, rtol=1e-12)


def test_an_rtk_reading_that_is_not_finite_is_gated_and_counted() -> None:
    s = state()
    s2, ok = fusion.measure_rtk(s, CFG, 0.0, None, float("nan"))
    assert not ok and s2.gated_rtk == 1 and s2.rejected_nonfinite == 1 and s2.x == s.x


def test_a_state_with_a_nan_anywhere_is_not_finite() -> None:
    assert fusion.is_finite(state())
    assert not fusion.is_finite(state(x=(0.0, float("nan"), 0.0)))
    p = list(state().p)
    p[4] = float("inf")
    assert not fusion.is_finite(dataclasses.replace(state(), p=tuple(p)))


def test_the_prior_covariance_is_diagonal() -> None:
    s = fusion.initial(CFG, bias_sigma_m=0.2)
    np.testing.assert_array_equal(s.P, np.diag([BIG, BIG, 0.2 * 0.2]))


def test_the_state_holds_plain_floats() -> None:
    s = fusion.predict(state(), CFG, T0 + 200_000_000, 2.0, 0.0, 0.0)
    s, _, _ = fusion.update(s, np.array([0.1]), np.array([[1.0, 0.0, 0.0]]),
                            np.array([[1e-4]]), 100.0)
    assert all(type(v) is float for v in (*s.x, *s.p)) and len(s.p) == 9


def test_a_reading_exactly_at_the_gate_is_accepted() -> None:
    s = state()
    H, R = np.array([[1.0, 0.0, 0.0]]), np.array([[0.0004]])
    z = np.array([s.x[0] + 0.7])
    _, _, d2 = fusion.update(s, z, H, R, 1e9)
    assert fusion.update(s, z, H, R, d2)[1]
    assert not fusion.update(s, z, H, R, math.nextafter(d2, 0.0))[1]


def test_only_a_heading_row_is_wrapped() -> None:
    """A second row that measures the bias (metres) is not an angle."""
    s = state(x=(0.0, 0.0, 0.0))
    H = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    R = np.diag([1e-4, 1e-4])
    _, ok, d2 = fusion.update(s, np.array([0.0, 4.0]), H, R, 1e12)
    S = H @ s.P @ H.T + R
    nu = np.array([0.0, 4.0])
    assert ok and d2 == pytest.approx(float(nu @ np.linalg.inv(S) @ nu), rel=1e-9)


def test_an_rtk_offset_alone_is_gated_at_half_the_two_dof_gate() -> None:
    s = state()
    sig = 0.02
    S = s.P[0, 0] + sig * sig
    inside = s.x[0] + math.sqrt(0.95 * CFG.gate_chi2 / 2 * S)
    outside = s.x[0] + math.sqrt(1.05 * CFG.gate_chi2 / 2 * S)
    assert fusion.measure_rtk(s, CFG, inside, None, sig)[1]
    assert not fusion.measure_rtk(s, CFG, outside, None, sig)[1]


def test_a_first_reading_whose_innovation_overflows_is_refused() -> None:
    s = fusion.initial(CFG)
    s2, ok, d2 = fusion.update(s, np.array([1e200]), np.array([[1.0, 0.0, 0.0]]),
                               np.array([[1e-4]]), CFG.gate_chi2)
    assert not ok and s2 is s and math.isinf(d2)
