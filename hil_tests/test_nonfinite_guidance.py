"""Non-finite values in guidance, closed as a class: a NaN or an infinity from
any input (a fix, perception, the wheel angle, the filter's own state) is
rejected and counted where it enters, a filter state that is not finite is
reset to the prior with an event, and no guide returns an estimate with
``ok=True`` and a non-finite offset, heading error or target."""

from __future__ import annotations

import dataclasses
import inspect
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pytest

from drivers.samples import GnssFix, WheelAngle
from pipeline.config.machine import FusionConfig, GeoPoint, LineConfig, MachineConfig, load_machine
from pipeline.guidance import fusion, guides
from pipeline.guidance.core import GuidanceEstimate
from pipeline.guidance.guides import (
    CheckedGuide,
    FusedGuide,
    FusedMemory,
    RtkGuide,
    RtkGuideMemory,
    VisionGuide,
    finite_estimate,
)
from pipeline.guidance.lines import LocalFrame, build_line
from pipeline.guidance.rtk import RtkMemory, read_fix
from pipeline.guidance.vision import VisionMemory, read_camera
from pipeline.health import InputHealth
from pipeline.inputs import Health, Inputs
from pipeline.perception.observation import Observation

from .conftest import CONFIG

TRACTOR = CONFIG / "machines" / "jd7700-soybean.yaml"
A = GeoPoint(lat_deg=40.1, lon_deg=-88.2)
FRAME = LocalFrame(A.lat_deg, A.lon_deg)
NS = 1_000_000_000
NAN = math.nan


def machine(source: Literal["rows", "rtk", "fused"], bias_file: Path | None = None
            ) -> MachineConfig:
    m = load_machine(TRACTOR)
    lat, lon = FRAME.to_geodetic(1000.0, 0.0)
    line = LineConfig(kind="ab", a=A, b=GeoPoint(lat_deg=lat, lon_deg=lon))
    rtk = dataclasses.replace(m.guidance.rtk, line=line, bias_file=bias_file)
    return dataclasses.replace(m, guidance=dataclasses.replace(m.guidance, source=source,
                                                               rtk=rtk))


def fix(seq: int, x: float, y: float, **over: Any) -> GnssFix:
    lat, lon = FRAME.to_geodetic(x, y)
    f = GnssFix(t_rx_ns=seq * NS // 5, seq=seq, time_utc=None, lat_deg=lat, lon_deg=lon,
                alt_m=200.0, quality=4, satellites=18, hdop=0.7, age_s=1.0, speed_mps=2.0,
                course_deg=90.0, heading_deg=None, sigma_lat_m=0.01, sigma_lon_m=0.01,
                sigma_alt_m=0.02)
    return dataclasses.replace(f, **over)


def health() -> Health:
    h = InputHealth(alive=True, new_sample=True, rate_ok=True, age_s=0.0)
    return Health(camera=h, gnss=h, vcu=h, was=h)


def inputs(seq: int, gnss: GnssFix | None, frame: Any = None, wheel_deg: float = 0.0
           ) -> Inputs:
    t = seq * NS // 5
    return Inputs(t_ns=t, frame=frame, fix=gnss, vcu=None,
                  was=WheelAngle(t_rx_ns=t, seq=seq, angle_deg=wheel_deg, raw_counts=0,
                                 valid=True))


def learned_state() -> fusion.FilterState:
    cfg = FusionConfig()
    s = fusion.initial(cfg)
    rng = np.random.default_rng(1)
    for k in range(1, 60):
        s = fusion.predict(s, cfg, k * NS // 5, 2.0, 0.0, 0.0)
        s, _ = fusion.measure_rtk(s, cfg, 0.02 + 0.01 * rng.standard_normal(), 0.0, 0.01)
        s, _ = fusion.measure_vision(s, cfg, 0.06 + 0.015 * rng.standard_normal(), 0.0, 0.95)
    assert s.initialised and fusion.is_finite(s)
    return s


# --------------------------------------------------------------------- the filter


def test_a_nan_measurement_never_passes_the_gate() -> None:
    cfg = FusionConfig()
    s = learned_state()
    H, R = np.array([[1.0, 0.0, 0.0]]), np.array([[1e-4]])
    s2, ok, _ = fusion.update(s, np.array([NAN]), H, R, cfg.gate_chi2)
    assert not ok and s2 == s
    # a NaN innovation from the state's side (an infinite covariance) is no accept either
    bad_p = dataclasses.replace(s, p=(math.inf,) * 9)
    _, ok, d2 = fusion.update(bad_p, np.array([0.02]), H, R, cfg.gate_chi2)
    assert not ok and not math.isfinite(d2)
    measures: tuple[Callable[[], tuple[fusion.FilterState, bool]], ...] = (
        lambda: fusion.measure_rtk(s, cfg, NAN, 0.0, 0.01),
        lambda: fusion.measure_rtk(s, cfg, 0.02, NAN, 0.01),
        lambda: fusion.measure_rtk(s, cfg, 0.02, 0.0, NAN),
        lambda: fusion.measure_vision(s, cfg, NAN, 0.0, 0.95),
        lambda: fusion.measure_vision(s, cfg, 0.06, math.inf, 0.95),
        lambda: fusion.measure_vision(s, cfg, 0.06, 0.0, NAN),
        lambda: fusion.measure_vision(s, cfg, 0.06, 0.0, 0.95, x_anchor_m=NAN),
    )
    for measure in measures:
        s3, ok = measure()
        assert not ok
        assert s3.x == s.x and s3.p == s.p
        assert s3.rejected_nonfinite == s.rejected_nonfinite + 1
        assert s3.gated_rtk + s3.gated_vision == s.gated_rtk + s.gated_vision + 1  # counted


def test_non_finite_motion_is_taken_as_no_motion_and_counted() -> None:
    cfg = FusionConfig()
    s = learned_state()
    assert s.t_ns is not None
    for v, w, k in ((NAN, 0.0, 0.0), (2.0, math.inf, 0.0), (2.0, 0.0, NAN)):
        s2 = fusion.predict(s, cfg, s.t_ns + NS // 5, v, w, k)
        assert fusion.is_finite(s2) and s2.x == s.x
        assert s2.rejected_nonfinite == s.rejected_nonfinite + 1


def test_a_nonfinite_filter_state_is_reset_to_the_prior_with_an_event() -> None:
    guide = FusedGuide(machine("fused"), detector=None)  # type: ignore[arg-type]
    prior = guide.prior()
    good = learned_state()
    for broken in (dataclasses.replace(good, x=(NAN, 0.0, 0.0)),
                   dataclasses.replace(good, x=(0.0, 0.0, math.inf)),
                   dataclasses.replace(good, p=(NAN,) * 9)):
        mem, est = guide.update(FusedMemory(filt=broken), inputs(61, None), health(), 2.0,
                                61 * NS // 5)
        assert isinstance(mem, FusedMemory)
        f = mem.filt
        assert fusion.is_finite(f) and f.x == prior.x and f.p == prior.p
        assert not f.initialised and f.resets == broken.resets + 1
        assert any(e.code == "fusion_reset" for e in est.events)
        assert not est.ok
        assert guide.learned_bias(mem) is None  # nothing to save until it learns again


def test_a_nan_fix_never_reaches_the_filter_nor_the_saved_bias(tmp_path: Path) -> None:
    bias_file = tmp_path / "bias.json"
    guide = FusedGuide(machine("fused", bias_file), detector=None)  # type: ignore[arg-type]
    mem = guide.initial()
    for seq in range(1, 20):
        mem, est = guide.update(mem, inputs(seq, fix(seq, 0.4 * seq, 0.03)), health(), 2.0,
                                seq * NS // 5)
    assert est.ok and est.mode == "rtk"
    for seq, over in enumerate(({"lat_deg": NAN}, {"lon_deg": math.inf}, {"course_deg": NAN},
                                {"speed_mps": NAN}, {"heading_deg": NAN}), start=20):
        mem, est = guide.update(mem, inputs(seq, fix(seq, 0.4 * seq, 0.03, **over)), health(),
                                2.0, seq * NS // 5)
        assert isinstance(mem, FusedMemory)
        assert fusion.is_finite(mem.filt)
        assert any(e.code == "rtk_bad_fix" for e in est.events)
        assert all(v is None or math.isfinite(v) for v in
                   (est.lateral_offset_m, est.heading_error_rad, est.target_angle_deg))
    assert isinstance(mem, FusedMemory) and mem.rtk.bad_fixes == 5
    guide.on_shutdown(mem)
    saved = json.loads(bias_file.read_text())
    assert math.isfinite(saved["bias_m"]) and math.isfinite(saved["bias_sigma_m"])


# --------------------------------------------------------------------- RTK


@pytest.mark.parametrize("field", ["lat_deg", "lon_deg", "course_deg", "heading_deg",
                                   "speed_mps", "roll_deg", "sigma_lat_m", "age_s"])
def test_a_fix_with_a_nan_is_rejected_whole_and_counted(field: str) -> None:
    m = machine("rtk")
    frame, line = build_line(m.guidance.rtk.line, "tangent")  # type: ignore[arg-type]
    ant = m.gnss.antenna
    mem, r = read_fix(m.guidance.rtk, frame, line, ant, RtkMemory(), fix(1, 0.0, 0.0), True,
                      NS)
    assert r.usable
    bad = fix(2, 0.4, 0.0, **{field: NAN})
    mem2, r2 = read_fix(m.guidance.rtk, frame, line, ant, mem, bad, True, 2 * NS)
    assert not r2.usable and r2.reason == "rtk_bad_fix" and r2.offset_m is None
    assert mem2.bad_fixes == 1
    # nothing of it reaches the position memory (the hysteresis and the alarm do see a
    # bad fix: RTK fixed must hold again before it is used)
    kept = {k: getattr(mem, k) for k in ("degraded_seen", "fixed_since_ns", "alarm_cur",
                                         "alarm_changes", "alarm_state", "alarm_ns")}
    assert dataclasses.replace(mem2, bad_fixes=0, last_seq=mem.last_seq, **kept) == mem
    assert mem2.degraded_seen and mem2.fixed_since_ns is None
    mem3, _ = read_fix(m.guidance.rtk, frame, line, ant, mem2, bad, True, 3 * NS)
    assert mem3.bad_fixes == 1  # the same fix read again is not counted again


def test_the_rtk_guide_says_why_on_a_nan_fix() -> None:
    guide = RtkGuide(machine("rtk"))
    mem = guide.initial()
    mem, est = guide.update(mem, inputs(1, fix(1, 0.0, 0.02)), health(), 2.0, NS // 5)
    assert est.ok
    mem, est = guide.update(mem, inputs(2, fix(2, 0.4, 0.02, lat_deg=NAN)), health(), 2.0,
                            2 * NS // 5)
    assert isinstance(mem, RtkGuideMemory)
    assert not est.ok and est.reason == "rtk_bad_fix" and mem.rtk.bad_fixes == 1
    assert [e.code for e in est.events] == ["rtk_bad_fix"]


# --------------------------------------------------------------------- vision


class Stub:
    """A detector that answers what it is told."""

    def __init__(self, obs: Observation) -> None:
        self.obs = obs

    def detect(self, frame: Any) -> Observation:
        return self.obs


def rows(**over: Any) -> Observation:
    o = Observation(mode="rows", found=True, nav_point_m=(4.5, 0.01), bearing_rad=0.002,
                    heading_rad=0.001, line_offset_m=0.01, quality=0.95, t_capture_ns=0,
                    fit_geometry=(4.5, 4.5))
    return dataclasses.replace(o, **over)


@pytest.mark.parametrize("over", [
    {"line_offset_m": NAN}, {"heading_rad": math.inf}, {"bearing_rad": NAN},
    {"quality": NAN}, {"nav_point_m": (4.5, NAN)}, {"fit_geometry": (NAN, 4.5)}])
def test_a_nan_observation_is_not_used(over: dict[str, Any]) -> None:
    mem, r = read_camera(Stub(rows(**over)), VisionMemory(),  # type: ignore[arg-type]
                         inputs(1, None, frame=object()), health(), NS, 0.45)
    assert r.observation is not None and not r.observation.found
    assert r.observation.line_offset_m is None and r.held is None
    assert mem.bad_observations == 1 and mem.accepted == 0
    assert [e.code for e in r.events] == ["vision_nonfinite"]
    guide = VisionGuide(machine("rows"), Stub(rows(**over)))  # type: ignore[arg-type]
    _, est = guide.update(guide.initial(), inputs(1, None, frame=object()), health(), 2.0, NS)
    assert not est.ok


# --------------------------------------------------------------------- every guide


def test_no_guide_returns_ok_with_a_nonfinite_number() -> None:
    est = GuidanceEstimate(ok=True, mode="vision", reason="ok", lateral_offset_m=0.01,
                           heading_error_rad=0.0, target_angle_deg=NAN, quality=0.9)
    out = finite_estimate(est, 7)
    assert not out.ok and out.reason == "guidance_nonfinite" and out.target_angle_deg is None
    assert out.lateral_offset_m == 0.01
    assert [(e.t_ns, e.code) for e in out.events] == [(7, "guidance_nonfinite")]
    missing = finite_estimate(dataclasses.replace(est, target_angle_deg=None), 7)
    assert not missing.ok
    assert finite_estimate(dataclasses.replace(est, target_angle_deg=1.0), 7) == \
        dataclasses.replace(est, target_angle_deg=1.0)


def test_every_guide_goes_through_the_final_check() -> None:
    """Structure: every guide class derives from CheckedGuide and leaves its update alone.
    Behaviour: a NaN wheel angle makes each guide's target NaN, and none steers on it."""
    found = [c for _, c in inspect.getmembers(guides, inspect.isclass)
             if c.__module__ == guides.__name__ and hasattr(c, "estimate")]
    assert {VisionGuide, RtkGuide, FusedGuide} <= set(found)
    for c in found:
        assert issubclass(c, CheckedGuide) and c.update is CheckedGuide.update, c
    vision = VisionGuide(machine("rows"), Stub(rows()))  # type: ignore[arg-type]
    _, est = vision.update(vision.initial(), inputs(1, None, frame=object()), health(), 2.0,
                           NS)
    assert est.ok  # the same tick, with a finite wheel angle, steers
    for guide in (vision, RtkGuide(machine("rtk")),
                  FusedGuide(machine("fused"), Stub(rows()))):  # type: ignore[arg-type]
        mem = guide.initial()
        for seq in range(1, 6):
            inp = inputs(seq, fix(seq, 0.4 * seq, 0.02), frame=object(),
                         wheel_deg=NAN if seq == 5 else 0.0)
            mem, est = guide.update(mem, inp, health(), 2.0, seq * NS // 5)
        assert not est.ok and est.reason == "guidance_nonfinite", (guide, est)
        assert est.target_angle_deg is None


# ------------------------------------------------------------------ finite_estimate's rules


def test_a_not_ok_estimate_without_numbers_passes_unchanged() -> None:
    from pipeline.guidance.core import finite_estimate
    est = GuidanceEstimate(ok=False, mode="rtk", reason="rtk_lost")
    assert finite_estimate(est, 5) is est


def test_a_nan_quality_on_a_not_ok_estimate_is_dropped_quietly() -> None:
    from pipeline.guidance.core import finite_estimate
    est = GuidanceEstimate(ok=False, mode="vision", reason="vision_low_quality",
                           quality=float("nan"))
    got = finite_estimate(est, 5)
    assert got.quality is None and got.events == () and got.mode == "vision"
    assert got.reason == "vision_low_quality"


def test_a_nan_steering_number_on_a_not_ok_estimate_is_cleared_and_reported() -> None:
    from pipeline.guidance.core import finite_estimate
    est = GuidanceEstimate(ok=False, mode="vision", reason="x",
                           lateral_offset_m=float("nan"))
    got = finite_estimate(est, 5)
    assert got.lateral_offset_m is None and got.mode == "none"
    assert [e.code for e in got.events] == ["guidance_nonfinite"]


def test_a_broken_ok_estimate_says_what_is_wrong_and_is_not_steered_on() -> None:
    from pipeline.guidance.core import finite_estimate
    from pipeline.safety import Event, Severity
    est = GuidanceEstimate(ok=True, mode="rtk", reason="rtk_fixed", lateral_offset_m=0.1,
                           heading_error_rad=None, target_angle_deg=float("inf"))
    got = finite_estimate(est, 5)
    assert (got.ok, got.mode, got.reason) == (False, "none", "guidance_nonfinite")
    assert got.target_angle_deg is None and got.lateral_offset_m == 0.1
    assert got.events == (Event(5, "guidance_nonfinite", Severity.WARNING,
                                "rtk guidance: target_angle_deg not finite, "
                                "no heading_error_rad; not steered on"),)


def test_no_guide_never_steers_and_says_why() -> None:
    from pipeline.guidance.core import GuidanceMemory, NoGuide
    mem = GuidanceMemory()
    got_mem, est = NoGuide().update(mem, None, None, 2.0, 0)  # type: ignore[arg-type]
    assert got_mem is mem
    assert est == GuidanceEstimate(ok=False, mode="none", reason="no_guidance_source")
    assert NoGuide().initial() == GuidanceMemory()


def test_integer_numbers_from_a_guide_are_numbers() -> None:
    from pipeline.guidance.core import finite_estimate
    est = GuidanceEstimate(ok=True, mode="rtk", reason="rtk_fixed", lateral_offset_m=0,
                           heading_error_rad=0, target_angle_deg=2, quality=1)
    assert finite_estimate(est, 5) is est
