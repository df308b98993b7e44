"""The matched stereo camera (``sim.camera.model: matched``, drivers/sim/matched.py):
its matcher against the real Middlebury 2014 motorcycle pair and its ground truth
(scikit-image 0.26 wheel, BSD-3; data: Scharstein et al., GCPR 2014; see
shared/data/PROVENANCE.md), and its frames of rendered fields in every light and
soil case against the geometric camera's and the rows' truth."""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import numpy.typing as npt
import pytest

from drivers.samples import DepthFrame, DepthUnit
from drivers.sim.matched import (
    OAKD_DISPARITIES,
    SCENES,
    MatchedCamera,
    MatcherSettings,
    disparity_errors,
    fill_holes,
    match,
    sgbm_parameters,
    uniqueness_ratio_pct,
    zncc_threshold,
)
from drivers.sim.render import Pose, StereoRenderer
from pipeline.perception.observation import ROWS_REASONS
from pipeline.perception.rows import RowDetector

from .conftest import shared
from .scenes import TRACTOR, calibration, field, line_in_vehicle, machine

PAIR = "stereo", "middlebury_motorcycle"
NAV_TOL_M = 0.02
#: where the vehicle stands: x along the field, offset from the rows (m), heading (deg)
POSES = ((10.0, 0.1, 1.0), (22.0, -0.3, 6.0))
U16 = npt.NDArray[np.uint16]


@pytest.fixture(scope="module")
def middlebury() -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
    left = cv2.imread(str(shared(*PAIR, "motorcycle_left.png")), cv2.IMREAD_GRAYSCALE)
    right = cv2.imread(str(shared(*PAIR, "motorcycle_right.png")), cv2.IMREAD_GRAYSCALE)
    gt = np.load(shared(*PAIR, "motorcycle_disp.npz"))["arr_0"]
    return left, right, gt


def test_the_matcher_on_the_middlebury_pair(middlebury, record_property) -> None:  # type: ignore[no-untyped-def]
    """The machine file's StereoDepth settings (subpixel, left-right check,
    confidence 200, 7x7 median) on a real pair: the errors of an SGBM-class
    matcher, and a confidence threshold that trades coverage for outliers."""
    left, right, gt = middlebury
    s = MatcherSettings.of(machine(str(TRACTOR)).camera)
    assert s == MatcherSettings(True, True, False, 200, "7x7")
    e = disparity_errors(match(left, right, s, 0.5) / 8.0, gt)
    for k, v in vars(e).items():
        record_property(k, v)
    print(f"matched camera's matcher on Middlebury motorcycle: {e}")
    # the band at the left border without a partner (96 px of 741) is part of the holes
    assert 0.7 < e.coverage < 0.9
    assert e.bad_1px < 0.12 and e.bad_2px < 0.09
    assert e.bad_2px <= e.bad_1px <= e.bad_1px_all
    assert e.bad_2px < e.bad_2px_filled < e.bad_2px_all
    keep_all = disparity_errors(match(left, right, MatcherSettings(confidence_threshold=255),
                                      0.5) / 8.0, gt)
    strict = disparity_errors(match(left, right, MatcherSettings(confidence_threshold=100),
                                    0.5) / 8.0, gt)
    assert keep_all.coverage > e.coverage > strict.coverage + 0.05
    assert keep_all.bad_2px > e.bad_2px > strict.bad_2px + 0.005


def test_the_matcher_is_configured_from_the_camera_section() -> None:
    p = sgbm_parameters(MatcherSettings())
    assert p["numDisparities"] == OAKD_DISPARITIES and p["disp12MaxDiff"] == 1
    assert p["uniquenessRatio"] == uniqueness_ratio_pct(200) == 1
    q = sgbm_parameters(MatcherSettings(lr_check=False, extended_disparity=True,
                                        confidence_threshold=255))
    assert q["numDisparities"] == 2 * OAKD_DISPARITIES and q["disp12MaxDiff"] < 0
    assert q["uniquenessRatio"] == 0
    assert uniqueness_ratio_pct(0) > uniqueness_ratio_pct(100) > uniqueness_ratio_pct(200)
    assert zncc_threshold(255) == -1.0 and zncc_threshold(0) > zncc_threshold(200) > 0


def test_error_statistics_count_holes_and_outliers() -> None:
    gt = np.array([[10.0, 10.0, 10.0, np.inf]])
    e = disparity_errors(np.array([[10.5, 11.5, 0.0, 12.0]]), gt)
    assert e.coverage == pytest.approx(2 / 3)
    assert e.bad_1px == pytest.approx(0.5) and e.bad_2px == 0.0
    assert e.bad_1px_all == pytest.approx(2 / 3) and e.bad_2px_all == pytest.approx(1 / 3)
    # the hole takes the smaller neighbour, 11.5: 1.5 px off
    assert e.bad_1px_filled == pytest.approx(2 / 3) and e.bad_2px_filled == 0.0
    assert np.array_equal(fill_holes(np.array([[0.0, 4.0, 0.0, 3.0, 0.0], [0.0] * 5])),
                          [[4.0, 4.0, 3.0, 3.0, 3.0], [0.0] * 5])
    with pytest.raises(ValueError):
        disparity_errors(np.zeros((1, 3)), gt)


@functools.cache
def geometric() -> StereoRenderer:
    m = machine(str(TRACTOR))
    return StereoRenderer(calibration(m), m.camera.mount, noise_px=0.0, render_scale=1)


def pose(fld, k: int = 0) -> Pose:  # type: ignore[no-untyped-def]
    x, y, yaw_deg = POSES[k]
    return Pose(x, y, fld.ground_at(x, y), math.radians(yaw_deg))


@functools.cache
def matched_frame(scene: str, rows: bool = True, frame_index: int = 0, k: int = 0,
                  matcher: MatcherSettings | None = None) -> U16:
    fld = field(plant_height_m=0.4) if rows else field(rows_each_side=0)
    s = matcher or MatcherSettings.of(machine(str(TRACTOR)).camera)
    cam = MatchedCamera(geometric(), s, SCENES[scene], seed=1)
    return cam.render(fld, pose(fld, k), frame_index)


def detector() -> RowDetector:
    m = machine(str(TRACTOR))
    assert m.perception.rows is not None
    return RowDetector(calibration(m), m.camera.mount, m.perception.rows,
                       m.camera.min_disparity_px)


def frame(data: U16) -> DepthFrame:
    return DepthFrame(data=data, unit=DepthUnit.DISPARITY_SUBPX8, t_rx_ns=0, seq=0)


@pytest.mark.parametrize("k", range(len(POSES)))
@pytest.mark.parametrize("scene", sorted(SCENES))
def test_matched_frames_hold_the_matchers_faults_and_the_rows(scene: str, k: int) -> None:
    """Against the geometric camera's noise-free frame of the same field and pose:
    holes (the left band with no partner, and more), a median error of the order
    of the 1/8 px step, few outliers; the rows found within 2 cm of the truth."""
    d = matched_frame(scene, k=k)
    fld = field(plant_height_m=0.4)
    g = geometric().render(fld, pose(fld, k), 0)
    assert d.shape == g.shape and d.dtype == np.uint16
    assert not d[:, :OAKD_DISPARITIES - 1].any()  # no partner in the right image
    both = (d > 0) & (g > 0)
    cov = both.sum() / (g > 0).sum()
    err = np.abs(d[both].astype(np.float64) - g[both]) / 8.0
    print(f"{scene}: coverage {cov:.3f} of the geometric camera's, median error "
          f"{np.median(err):.3f} px, > 1 px {np.mean(err > 1):.3f}, > 2 px {np.mean(err > 2):.3f}")
    assert 0.35 < cov < 0.95
    assert np.median(err) <= 0.25 and np.mean(err > 2) < 0.03
    obs = detector().detect(frame(d))
    assert obs.found, obs.reason
    xn, yn = obs.nav_point_m
    _, y, yaw_deg = POSES[k]
    assert yn == pytest.approx(line_in_vehicle(y, math.radians(yaw_deg), xn), abs=NAV_TOL_M)
    assert obs.quality > 0.85


def test_too_little_from_the_matcher_is_not_rows_and_says_so() -> None:
    """Low sun and a strict confidence threshold: the matcher leaves too few cells,
    and perception says so rather than guess."""
    s = MatcherSettings(confidence_threshold=60)
    d = matched_frame("low_sun", matcher=s)
    assert np.mean(d > 0) < 0.3
    obs = detector().detect(frame(d))
    assert not obs.found and obs.reason == "too_few_cells"


def test_the_light_and_soil_cases_hurt_the_matcher() -> None:
    cover = {s: float(np.mean(matched_frame(s) > 0)) for s in SCENES}
    assert cover["low_sun"] < cover["noon"] - 0.1  # shadows and saturated leaves
    assert cover["dust"] < cover["noon"] - 0.05
    assert cover["wet_soil"] < cover["noon"]


@pytest.mark.parametrize("scene", sorted(SCENES))
def test_bare_ground_is_never_rows(scene: str) -> None:
    obs = detector().detect(frame(matched_frame(scene, rows=False)))
    assert not obs.found and obs.reason in ROWS_REASONS


def test_frames_are_a_function_of_the_frame_index() -> None:
    a, b = matched_frame("noon", frame_index=3), matched_frame("noon", frame_index=4)
    fld = field(plant_height_m=0.4)
    m = machine(str(TRACTOR))
    again = MatchedCamera(geometric(), MatcherSettings.of(m.camera), SCENES["noon"],
                          seed=1).render(fld, pose(fld), 3)
    assert np.array_equal(a, again) and not np.array_equal(a, b)


def test_without_subpixel_the_disparity_is_whole_pixels() -> None:
    fld = field(plant_height_m=0.4)
    cam = MatchedCamera(geometric(), MatcherSettings(subpixel=False), SCENES["noon"], seed=1)
    d = cam.render(fld, pose(fld), 0)
    assert d.any() and not (d % 8).any()
    assert np.count_nonzero(matched_frame("noon") % 8) > 0.5 * np.count_nonzero(d)


def test_the_scenario_picks_the_camera_model_and_scene() -> None:
    from pipeline.config.loader import ConfigError
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import world_spec

    from .conftest import CONFIG

    path = CONFIG / "scenarios" / "path-c.yaml"
    plain = world_spec(load_scenario(path))
    assert plain.camera_model == "geometric"
    w = world_spec(load_scenario(path, ["sim.camera.model=matched", "sim.camera.scene=dust",
                                        "machine.camera.confidence_threshold=150"]))
    assert (w.camera_model, w.camera_scene) == ("matched", "dust")
    assert w.matcher == MatcherSettings(confidence_threshold=150)
    with pytest.raises(ConfigError):
        load_scenario(path, ["sim.camera.scene=fog"])


def test_a_short_run_with_the_matched_camera_steers_on_the_rows() -> None:
    from pipeline.simulation.run import run_scenario

    from .conftest import CONFIG

    path = CONFIG / "scenarios" / "path-c.yaml"
    r = run_scenario(path, ["drive.distance_m=20", "sim.camera.model=matched"])
    g = run_scenario(path, ["drive.distance_m=20"])
    print(f"path C, 20 m: matched RMS {r['rms_m']:.4f} m, vision {r['vision_availability']}; "
          f"geometric RMS {g['rms_m']:.4f} m")
    assert r["vision_availability"] > 0.9 and r["disengagements"] == 0
    assert r["plants_run_over_engaged"] == 0 and r["rms_m"] < 0.03


def test_a_campaign_mixes_the_camera_models(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from pipeline.campaign import spec as cs
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import world_spec

    from .conftest import CONFIG

    base = CONFIG / "scenarios" / "path-c.yaml"
    p = tmp_path / "mixed.yaml"
    p.write_text(f"""\
description: both camera models
scenarios: [{base}]
runs: 12
seed: 3
vary:
  - {{key: sim.camera.model, kind: choice, values: [geometric, matched]}}
  - {{key: sim.camera.scene, kind: choice, values: [noon, low_sun, dust]}}
""")
    camp = cs.load_campaign(p)
    seen = set()
    for i in range(camp.config.runs):
        d = cs.draw(camp, 3, i)
        w = world_spec(load_scenario(d.scenario, d.overrides()))
        assert (w.camera_model, w.camera_scene) == (d.values["sim.camera.model"],
                                                    d.values["sim.camera.scene"])
        seen.add(w.camera_model)
    assert seen == {"geometric", "matched"}


@pytest.mark.parametrize("scene", ["low_sun", "dust"])
def test_rowpilot_perceive_on_matched_frames(tmp_path, scene: str) -> None:  # type: ignore[no-untyped-def]
    import json

    from .test_perceive_cli import perceive

    rows, bare = tmp_path / "rows.npy", tmp_path / "bare.npy"
    np.save(rows, matched_frame(scene))
    np.save(bare, matched_frame(scene, rows=False))
    r = perceive("--config", str(TRACTOR), "--disparity", str(rows), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["found"] is True and out["reason"] == "ok"
    xn, yn = out["nav_point_m"]
    _, y, yaw_deg = POSES[0]
    assert yn == pytest.approx(line_in_vehicle(y, math.radians(yaw_deg), xn), abs=NAV_TOL_M)
    r = perceive("--config", str(TRACTOR), "--disparity", str(bare), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["found"] is False and out["reason"] in ROWS_REASONS


def test_the_scenarios_scenes_and_models_are_the_cameras() -> None:
    import typing

    from drivers.sim.matched import CAMERA_MODELS
    from pipeline.config.scenario import SimCameraConfig

    hints = typing.get_type_hints(SimCameraConfig)
    assert set(typing.get_args(hints["scene"])) == set(SCENES)
    assert set(typing.get_args(hints["model"])) == set(CAMERA_MODELS)


@pytest.mark.parametrize(("sets", "key", "words"), [
    # SGBM asserts deep inside OpenCV when the row is no wider than the search range
    (["machine.camera.width_px=96", "machine.camera.height_px=60"], "camera.width_px",
     "wider than the disparities"),
    (["machine.camera.width_px=160", "machine.camera.height_px=100",
      "machine.camera.extended_disparity=true", "machine.camera.median_filter=off"],
     "camera.width_px", "192 px, with extended"),
    (["machine.camera.width_px=2560", "machine.camera.height_px=1600"], "camera.height_px",
     "OAK-D's stereo frame"),
    # the geometric renderer's half-resolution rays need an even frame
    (["sim.camera.model=geometric", "sim.render_scale=2", "machine.camera.width_px=641"],
     "camera.width_px",
     "sim.render_scale"),
])
def test_a_frame_the_simulated_camera_cannot_make_is_a_config_error(
        sets: list[str], key: str, words: str) -> None:
    """Refused when the scenario is loaded, at the machine key's file and line, instead of
    an OpenCV assertion (caught by the camera driver: a camera stale for the whole run)
    or a traceback from the renderer."""
    from pipeline.config.loader import ConfigError
    from pipeline.config.scenario import load_scenario

    from .conftest import CONFIG

    path = CONFIG / "scenarios" / "path-c.yaml"
    with pytest.raises(ConfigError) as e:
        load_scenario(path, ["sim.camera.model=matched", *sets])
    p = next(p for p in e.value.problems if p.key == key)
    assert words in p.message and p.file.startswith("--set machine.camera.") and p.line >= 1
    ok = {"machine.camera.width_px=160", "machine.camera.height_px=100"}
    load_scenario(path, ["sim.camera.model=matched", *ok])  # 160 px > 96: fine
    load_scenario(path, ["sim.render_scale=1", "machine.camera.width_px=641"])


def test_the_matcher_refuses_images_it_cannot_match() -> None:
    """A clear error for images no wider than the search range; no rows, no disparity."""
    img = np.zeros((40, OAKD_DISPARITIES), np.uint8)
    with pytest.raises(ValueError, match="search range"):
        match(img, img, MatcherSettings(), 0.5)
    wide = np.zeros((0, 640), np.uint8)
    assert match(wide, wide, MatcherSettings(), 0.5).shape == (0, 640)


def test_the_error_names_the_machine_files_line(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from pipeline.config.loader import ConfigError
    from pipeline.config.scenario import load_scenario

    from .conftest import CONFIG

    text = TRACTOR.read_text()
    lines = text.splitlines()
    at = next(i for i, t in enumerate(lines) if t.strip() == "width_px: 640")
    lines[at] = lines[at].replace("640", "90")
    (tmp_path / "narrow.yaml").write_text("\n".join(lines).replace(
        "file: ../../../", f"file: {CONFIG.parent.parent}/") + "\n")
    scen = (CONFIG / "scenarios" / "path-c.yaml").read_text().replace(
        "machine: config/machines/jd7700-soybean.yaml", "machine: narrow.yaml")
    assert "narrow.yaml" in scen
    (tmp_path / "s.yaml").write_text(scen + "sim: {camera: {model: matched}}\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(tmp_path / "s.yaml")
    assert str(e.value).startswith(f"{tmp_path / 'narrow.yaml'}:{at + 1}: camera.width_px: 90 px")


def test_rowpilot_perceive_on_a_frame_of_a_matched_run(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """The way a user looks at one matched frame: record a short run, give perception
    one of its frames (``--from``, ``--seq``) with the recording's calibration."""
    import json

    from pipeline.recording.recorder import frames, read
    from pipeline.simulation.run import run_scenario

    from .conftest import CONFIG
    from .test_perceive_cli import perceive

    rec = tmp_path / "m.mcap"
    run_scenario(CONFIG / "scenarios" / "path-c.yaml",
                 ["drive.distance_m=3", "sim.camera.model=matched"], record=rec)
    seqs = [f.seq for f in frames(read([rec]))]
    assert len(seqs) > 3
    r = perceive("--config", str(TRACTOR), "--from", str(rec), "--seq", str(seqs[2]), "--json")
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["found"] is True and out["reason"] == "ok"
    r = perceive("--config", str(TRACTOR), "--from", str(rec), "--seq", str(seqs[-1] + 1))
    assert r.returncode == 1 and f"has no frame {seqs[-1] + 1}" in r.stderr
    r = perceive("--config", str(TRACTOR), "--from", str(tmp_path / "nope.mcap"))
    assert r.returncode == 1 and "recording not found" in r.stderr
