"""The simulator's crop conditions (weeds within the rows, missing rows, camera
mount errors) change the render the way their keys say, and the crops
scenarios (config/scenarios/crops/) describe a machine that fits the field."""

from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np
import pytest

from drivers.samples import DepthFrame, DepthUnit
from drivers.sim.field import Field, Plants
from drivers.sim.render import Pose, StereoRenderer
from drivers.sim.world import true_mount
from pipeline.config.loader import ConfigError
from pipeline.config.scenario import load_scenario
from pipeline.perception.projection import frame_to_vehicle_points
from pipeline.perception.rows import RowDetector
from pipeline.simulation.run import STEM_RADIUS_M, world_spec

from .conftest import CONFIG
from .scenes import TRACTOR, calibration, field, machine

CROPS = CONFIG / "scenarios" / "crops"
SPACING = 0.75


def lateral(fld: Field, p: Plants) -> np.ndarray:
    """Plants' offsets from the (straight) centre path, left positive, m."""
    assert fld.spec.path.kind == "straight" and fld.spec.path.heading_deg == 0
    return p.y - fld.path.y[0]


def to_nearest_row(y: np.ndarray, spacing: float = SPACING) -> np.ndarray:
    """Distance to the nearest row line (rows at (j + 0.5) * spacing), m."""
    return np.abs(y / spacing - 0.5 - np.round(y / spacing - 0.5)) * spacing


def test_a_missing_row_has_no_plants_and_leaves_the_others_as_they_were() -> None:
    full, gone = field(), field(missing_rows=(0, -2))
    crop_full = full.plants.row != Plants.WEED_ROW
    for j in (0, -2):
        assert not (gone.plants.row == j).any() and (full.plants.row == j).sum() > 500
    keep = crop_full & ~np.isin(full.plants.row, (0, -2))
    assert np.array_equal(full.plants.x[keep], gone.plants.x)
    assert np.array_equal(full.plants.height[keep], gone.plants.height)
    # the surface along row 0 (0.375 m left of the path) is bare ground
    xs = np.arange(5.0, 50.0, 0.05)
    along = [gone.height_at(x, 0.5 * SPACING) - gone.ground_at(x, 0.5 * SPACING) for x in xs]
    assert max(along) < 1e-6
    assert np.median([full.height_at(x, 0.5 * SPACING) for x in xs]) > 0.3
    # row 1 (1.125 m) is still there
    assert np.median([gone.height_at(x, 1.5 * SPACING) for x in xs]) > 0.3


def test_weeds_in_rows_lie_within_the_row_band_and_between_row_weeds_outside() -> None:
    half = 0.35 / 2  # the default canopy width's half: the row band
    inside = field(weeds_in_rows_per_m2=10.0)
    w = inside.plants.row == Plants.WEED_ROW
    area = 2 * 5 * SPACING * inside.spec.length_m
    assert w.sum() == pytest.approx(10.0 * area, rel=0.05)
    assert to_nearest_row(lateral(inside, inside.plants)[w]).max() <= half + 1e-9
    assert np.abs(lateral(inside, inside.plants)[w]).max() < 5 * SPACING
    between = field(weeds_per_m2=10.0)
    wb = between.plants.row == Plants.WEED_ROW
    assert to_nearest_row(lateral(between, between.plants)[wb]).min() > half
    # a stream of their own: the crop and the ground (drawn after the plants) are
    # what they were without them
    bumpy, bumpy_weeds = field(bump_height_m=0.05), field(bump_height_m=0.05,
                                                         weeds_in_rows_per_m2=10.0)
    crop = bumpy_weeds.plants.row != Plants.WEED_ROW
    assert np.array_equal(bumpy_weeds.plants.x[crop], bumpy.plants.x)
    assert np.array_equal(bumpy_weeds.ground, bumpy.ground)


def test_plants_lower_than_the_old_floor_keep_their_height() -> None:
    low = field(plant_height_m=0.02, plant_height_sd_m=0.005)
    h = low.plants.height
    assert 0.018 < float(np.median(h)) < 0.022 and h.min() >= 0.01


def ground_points(err_deg: tuple[float, float, float]) -> np.ndarray:
    """Vehicle-frame points of a flat bare field seen by a camera mounted at the
    machine file's mount plus ``err_deg``, projected with the file's mount."""
    m = machine(str(TRACTOR))
    cal = calibration(m)
    bare = field(rows_each_side=0)
    r = StereoRenderer(cal, true_mount(m.camera.mount, err_deg), noise_px=0.0, render_scale=1)
    data = r.render(bare, Pose(10.0, 0.0, bare.ground_at(10.0, 0.0), 0.0), 0)
    p = frame_to_vehicle_points(DepthFrame(data, DepthUnit.DISPARITY_SUBPX8, 0, 0), cal,
                                m.camera.mount, m.camera.min_disparity_px)
    return p[(p[:, 0] > 3.0) & (p[:, 0] < 8.0) & (np.abs(p[:, 1]) < 2.0)]


def plane(p: np.ndarray) -> tuple[float, float, float]:
    """z = a + b (x - x_lens) + c y, least squares: (a, dz/dx, dz/dy)."""
    x_lens = machine(str(TRACTOR)).camera.mount.x_m
    A = np.column_stack([np.ones(len(p)), p[:, 0] - x_lens, p[:, 1]])
    a, b, c = np.linalg.lstsq(A, p[:, 2], rcond=None)[0]
    return float(a), float(b), float(c)


def test_a_mount_error_moves_the_projected_ground_as_expected() -> None:
    """A camera tilted 1 deg further down than the file says sees the ground rise
    ahead of the lens by tan(1 deg) per metre; 1 deg up, fall; a roll of +1 deg
    (the image clockwise) tilts it across by tan(1 deg) cos(tilt), right side up."""
    t1 = math.tan(math.radians(1.0))
    a, b, c = plane(ground_points((0.0, 0.0, 0.0)))
    assert abs(a) < 0.005 and abs(b) < 0.001 and abs(c) < 0.001
    _, b, c = plane(ground_points((0.0, 1.0, 0.0)))
    assert b == pytest.approx(t1, abs=0.001) and abs(c) < 0.001
    _, b, _ = plane(ground_points((0.0, -1.0, 0.0)))
    assert b == pytest.approx(-t1, abs=0.001)
    tilt = math.radians(machine(str(TRACTOR)).camera.mount.tilt_deg)
    _, b, c = plane(ground_points((1.0, 0.0, 0.0)))
    assert c == pytest.approx(-t1 * math.cos(tilt), abs=0.001) and abs(b) < 0.001
    a, b, c = plane(ground_points((0.0, 0.0, 1.0)))  # a pan error leaves the ground flat
    assert abs(a) < 0.005 and abs(b) < 0.001 and abs(c) < 0.001


def test_a_pan_error_turns_the_rows_the_other_way() -> None:
    m = machine(str(TRACTOR))
    cal = calibration(m)
    assert m.perception.rows is not None
    det = RowDetector(cal, m.camera.mount, m.perception.rows, m.camera.min_disparity_px)
    fld = field()
    heading = []
    for pan in (0.0, 1.0):
        r = StereoRenderer(cal, true_mount(m.camera.mount, (0.0, 0.0, pan)), render_scale=1)
        data = r.render(fld, Pose(10.0, 0.0, fld.ground_at(10.0, 0.0), 0.0), 0)
        obs = det.detect(DepthFrame(data, DepthUnit.DISPARITY_SUBPX8, 0, 0))
        assert obs.found and obs.heading_rad is not None
        heading.append(obs.heading_rad)
    assert math.degrees(heading[1] - heading[0]) == pytest.approx(-1.0, abs=0.15)


def test_the_scenario_keys_reach_the_world() -> None:
    s = load_scenario(CONFIG / "scenarios" / "path-c.yaml", [
        "sim.camera_mount_error.pan_deg=-1", "sim.camera_mount_error.tilt_deg=0.5",
        "field.missing_rows=[0, -3]", "field.weeds_in_rows_per_m2=4"])
    w = world_spec(s)
    assert w.camera_mount_error_deg == (0.0, 0.5, -1.0)
    assert w.field.missing_rows == (0, -3) and w.field.weeds_in_rows_per_m2 == 4.0
    mount = s.machine.camera.mount  # what perception uses: the file's
    real = true_mount(mount, w.camera_mount_error_deg)
    assert (real.tilt_deg, real.pan_deg, real.roll_deg) == (
        mount.tilt_deg + 0.5, mount.pan_deg - 1.0, mount.roll_deg)
    assert true_mount(mount, (0.0, 0.0, 0.0)) is mount
    plain = world_spec(load_scenario(CONFIG / "scenarios" / "path-c.yaml"))
    assert plain.camera_mount_error_deg == (0.0, 0.0, 0.0)
    assert plain.field.missing_rows == () and plain.field.weeds_in_rows_per_m2 == 0.0


def test_bad_crop_keys_get_clear_errors(tmp_path: Path) -> None:
    (tmp_path / "config").symlink_to(CONFIG)
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent("""\
        machine: config/machines/jd7700-soybean.yaml
        seed: 1
        field: {row_spacing_m: 0.75, plant_height_m: 0.4, path: {kind: straight},
                weeds_per_m2: 0, gap_fraction: 0,
                missing_rows: [0, 5, 0], weeds_in_rows_per_m2: -1}
        drive: {speed_mps: 2.5, distance_m: 100, start_offset_m: 0, start_heading_deg: 0}
        guidance: {mode: rows}
        sim:
          camera_mount_error: {roll_deg: 0.5, tilt_deg: 12, pann_deg: 1}
        """))
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    msgs = [str(x) for x in info.value.problems]
    assert f"{p}:9: sim.camera_mount_error.pann_deg: unknown key (did you mean " \
           "'pan_deg'?)" in msgs
    assert any(m.startswith(f"{p}:9: sim.camera_mount_error.tilt_deg") and "maximum" in m
               for m in msgs)
    assert any(m.startswith(f"{p}:5: field.weeds_in_rows_per_m2") for m in msgs)
    p.write_text(p.read_text().replace("weeds_in_rows_per_m2: -1", "weeds_in_rows_per_m2: 1")
                 .replace("pann_deg", "pan_deg").replace("tilt_deg: 12", "tilt_deg: 1"))
    with pytest.raises(ConfigError) as info:
        load_scenario(p)
    msgs = [str(x) for x in info.value.problems]
    assert f"{p}:5: field.missing_rows: row 5 is not in the field (rows -5 .. 4)" in msgs
    assert f"{p}:5: field.missing_rows: a row is named twice" in msgs


CROP_FILES = sorted(CROPS.glob("*.yaml"))
ROOM_M = 0.05  # lateral room a tyre has before it touches a row's stems


def test_there_are_crops_scenarios() -> None:
    assert len(CROP_FILES) >= 12


@pytest.mark.parametrize("path", CROP_FILES, ids=[p.stem for p in CROP_FILES])
def test_crops_scenarios_fit_their_machine(path: Path) -> None:
    """Perception expects the field's row spacing, and the tyres run in the
    inter-rows: centred on one, with at least ROOM_M each side before a tyre
    touches a stem (plants run over are counted by their stems)."""
    s = load_scenario(path)
    f, v = s.config.field, s.machine.vehicle
    assert s.config.description and path.read_text().startswith("#")
    rows = s.machine.perception.rows
    assert rows is not None and rows.row_spacing_m == f.row_spacing_m
    lanes = v.track_width_m / 2 / f.row_spacing_m  # inter-row lines at k * spacing
    assert lanes == pytest.approx(round(lanes), abs=1e-9)
    assert v.tyre_width_m / 2 + STEM_RADIUS_M + ROOM_M <= f.row_spacing_m / 2
