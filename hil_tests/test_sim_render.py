"""The simulated camera's two renderers: the wavefront renderer (the default) gives
the previous (column) renderer's frames within the camera's own 1/8 px, its
disparity pass is the previous pass bit for bit, and neither depends on the
number of numba threads."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import textwrap
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from drivers.sim.field import Field, FieldSpec
from drivers.sim.render import NOISE_BANK_SIZE, SLOPE_MAX_PX, SLOPE_MIN_FACING, Pose, StereoRenderer
from pipeline.config.loader import ConfigError
from pipeline.config.scenario import load_scenario
from pipeline.simulation.run import run_scenario

from .conftest import CONFIG, ROOT
from .scenes import COMBINE, CORN, TRACTOR, calibration, field, machine

SUBPX_TOL_RAW = 1  # 1/8 px in raw subpixel units
MIN_WITHIN = 0.999  # of the pixels valid in both, at least this share within 1/8 px
MAX_VALID_IN_ONE = 1e-4  # at most this share of the pixels valid in only one frame
#: sloped blocks on a plane against every pixel's own ray: within 1/8 px, valid in one
PLANE_WITHIN, PLANE_VALID_IN_ONE = 0.998, 3e-3
SLOPED_VS_FLAT2 = 1.15  # 4 x 4 sloped blocks' mean difference at most this x 2 x 2 flat


def renderers(noise_px: float = 0.05, scale: int = 2, machine_file: Path = TRACTOR,
              blocks: str = "flat") -> dict[str, StereoRenderer]:
    m = machine(str(machine_file))
    return {r: StereoRenderer(calibration(m), m.camera.mount, noise_px=noise_px, seed=3,
                              render_scale=scale, renderer=r, blocks=blocks)
            for r in ("column", "wavefront") if blocks == "flat" or r == "wavefront"}


#: the ray grids a frame can be rendered with: (render_scale, blocks)
GRIDS = ((1, "flat"), (2, "flat"), (4, "sloped"))


def poses(fld: Field, n: int = 4) -> list[Pose]:
    out = []
    for k, s in enumerate(np.linspace(8.0, 40.0, n)):
        x, y, yaw = fld.path.point(float(s))
        y += 0.1 * k  # off the path a little, turned a little
        out.append(Pose(x, y, fld.ground_at(x, y), yaw + math.radians(2.0 * k - 3.0)))
    return out


@pytest.mark.parametrize("scale", [1, 2])
def test_the_wavefront_disparity_pass_is_the_previous_one_bit_for_bit(scale: int) -> None:
    fld = field()
    rs = renderers(scale=scale)
    W, H = rs["column"].cal.width_px, rs["column"].cal.height_px
    # the last index wraps the noise bank inside a row
    last = next(i for i in range(1000, 100000)
                if (i * 104729) % NOISE_BANK_SIZE > NOISE_BANK_SIZE - W * H)
    for i, pose in zip((0, 7, last), poses(fld, 3), strict=True):
        z = rs["column"].depth(fld, pose)
        a = rs["column"].disparity(z, i)
        b = rs["wavefront"].disparity(z, i)
        assert np.count_nonzero(a) > 0.5 * a.size
        assert np.array_equal(a, b)


@pytest.mark.parametrize("crop", ["soybean", "corn"])
def test_wavefront_frames_match_the_column_renderer_within_an_eighth_pixel(crop: str) -> None:
    # the corn seen by the combine's camera, above it
    fld = field() if crop == "soybean" else field(**CORN)  # type: ignore[arg-type]
    rs = renderers(machine_file=TRACTOR if crop == "soybean" else COMBINE)
    for i, pose in enumerate(poses(fld)):
        a = rs["column"].render(fld, pose, i).astype(np.int64)
        b = rs["wavefront"].render(fld, pose, i).astype(np.int64)
        both = (a > 0) & (b > 0)
        assert both.mean() > 0.5
        within = float((np.abs(a - b)[both] <= SUBPX_TOL_RAW).mean())
        assert within >= MIN_WITHIN, (i, within)
        assert float(((a > 0) != (b > 0)).mean()) <= MAX_VALID_IN_ONE


def test_wavefront_finds_what_the_column_renderer_finds_on_a_bumpy_slope() -> None:
    fld = Field(FieldSpec(length_m=40.0, bump_height_m=0.15, ground_roll_deg=4.0,
                          ground_pitch_deg=-3.0, weeds_per_m2=2.0), 5)
    rs = renderers(noise_px=0.0)
    for pose in poses(fld, 3):
        a = rs["column"].depth(fld, pose)
        b = rs["wavefront"].depth(fld, pose)
        both = (a > 0) & (b > 0)
        rel = np.abs(a - b)[both] / a[both]
        assert float((rel < 1e-3).mean()) >= MIN_WITHIN
        assert float(((a > 0) != (b > 0)).mean()) <= MAX_VALID_IN_ONE


def test_an_unknown_renderer_is_refused(tmp_path: Path) -> None:
    m = machine()
    with pytest.raises(ValueError, match="renderer"):
        StereoRenderer(calibration(m), m.camera.mount, renderer="splat")
    p = tmp_path / "s.yaml"
    p.write_text((CONFIG / "scenarios" / "path-a.yaml").read_text().replace(
        "machine: config/", f"machine: {CONFIG}/") + "sim: {renderer: splat}\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    msgs = [str(q) for q in e.value.problems]
    assert any(f"{p}:" in q and "sim.renderer: 'splat' is not one of" in q for q in msgs), msgs


def test_a_short_run_gives_the_same_result_with_either_renderer() -> None:
    path = CONFIG / "scenarios" / "path-c.yaml"
    a = run_scenario(path, ["drive.distance_m=20", "sim.renderer=column"])
    b = run_scenario(path, ["drive.distance_m=20", "sim.renderer=wavefront"])
    assert abs(a["rms_m"] - b["rms_m"]) < 0.002
    assert a["plants_run_over"] == b["plants_run_over"]
    assert a["disengagements"] == b["disengagements"] == 0


RENDER_DIGEST = textwrap.dedent("""\
    import hashlib, json, math
    from drivers.sim.render import Pose, StereoRenderer
    from hil_tests.scenes import calibration, field, machine
    m, fld = machine(), field()
    out = {}
    for r, scale, blocks in (("column", 2, "flat"), ("wavefront", 2, "flat"),
                             ("wavefront", 4, "sloped")):
        rr = StereoRenderer(calibration(m), m.camera.mount, seed=1, render_scale=scale,
                            renderer=r, blocks=blocks)
        x, y, yaw = fld.path.point(12.0)
        d = rr.render(fld, Pose(x, y + 0.05, fld.ground_at(x, y), yaw + math.radians(1)), 3)
        out[f"{r} {scale} {blocks}"] = hashlib.sha256(d.tobytes()).hexdigest()
    print(json.dumps(out))
""")


def test_frames_do_not_depend_on_the_number_of_numba_threads() -> None:
    digests = []
    for threads in ("1", "2"):
        env = {**os.environ, "NUMBA_NUM_THREADS": threads, "PYTHONPATH": str(ROOT)}
        p = subprocess.run([sys.executable, "-c", RENDER_DIGEST], capture_output=True,
                           text=True, env=env, cwd=ROOT, timeout=300, check=True)
        digests.append(json.loads(p.stdout.strip().splitlines()[-1]))
    assert digests[0] == digests[1]


def test_rows_perception_does_not_read_are_left_out_and_the_rest_are_unchanged() -> None:
    from pipeline.simulation.run import perception_first_row

    m = machine()
    first = perception_first_row(m, calibration(m))
    assert 0 < first < calibration(m).height_px // 2
    fld = field()
    for scale, blocks in GRIDS:
        r = renderers(scale=scale, blocks=blocks)["wavefront"]
        pose = poses(fld, 1)[0]
        full = r.render(fld, pose, 5)
        r.first_row_px = first
        part = r.render(fld, pose, 5)
        top = first // scale * scale
        assert np.array_equal(part[top:], full[top:])
        assert not part[:top].any() and full[:top].any()


def test_a_run_on_the_rows_perception_reads_steers_the_same() -> None:
    path = CONFIG / "scenarios" / "path-b.yaml"
    wall = {"wall_s", "realtime_factor"}
    a = run_scenario(path, ["drive.distance_m=20"])
    b = run_scenario(path, ["drive.distance_m=20", "sim.camera_rows=perception"])
    assert {k: v for k, v in a.items() if k not in wall} == \
        {k: v for k, v in b.items() if k not in wall}


def _read_mask(det: Any, frame: np.ndarray) -> np.ndarray:
    """The pixels of a raw subpixel frame that the detector reads (in their window)."""
    from drivers.samples import DepthUnit

    _, _, win = det.proj.windows(DepthUnit.DISPARITY_SUBPX8)
    cand = np.zeros(frame.size, bool)
    cand[det.proj.candidates] = True
    cand = cand.reshape(frame.shape)
    return cand & (frame >= win[..., 0]) & (frame <= win[..., 1])


@pytest.mark.parametrize(("machine_file", "crop"), [(TRACTOR, "soybean"), (COMBINE, "corn")])
def test_a_view_keeps_every_pixel_perception_reads_bit_for_bit(machine_file: Path,
                                                                crop: str) -> None:
    from pipeline.perception.detector import build_detector

    m = machine(str(machine_file))
    det = build_detector(m, calibration(m), warm=False)
    fld = field() if crop == "soybean" else field(**CORN)  # type: ignore[arg-type]
    for scale, blocks in GRIDS:
        full = renderers(scale=scale, machine_file=machine_file, blocks=blocks)["wavefront"]
        part = renderers(scale=scale, machine_file=machine_file, blocks=blocks)["wavefront"]
        part.set_view(*det.proj.row_reach())
        for i, pose in enumerate(poses(fld, 3)):
            a, b = full.render(fld, pose, i), part.render(fld, pose, i)
            ra, rb = _read_mask(det, a), _read_mask(det, b)
            assert ra.sum() > 0.2 * a.size
            assert np.array_equal(ra, rb)
            assert np.array_equal(a[ra], b[ra])
            # and the view left out what perception cannot use: the far field
            assert np.count_nonzero(b) < 0.9 * np.count_nonzero(a)


def test_a_view_needs_the_wavefront_renderer_and_a_value_per_row() -> None:
    rs = renderers()
    h = rs["column"].cal.height_px
    with pytest.raises(ValueError, match="wavefront"):
        rs["column"].set_view(np.zeros(h, np.int64), np.ones(h))
    for first, far in ((np.zeros(h - 1, np.int64), np.ones(h - 1)),
                       (np.zeros(h, np.int64), np.full(h, np.nan))):
        with pytest.raises(ValueError, match="per pixel row"):
            rs["wavefront"].set_view(first, far)


def test_a_run_on_the_pixels_perception_reads_steers_the_same() -> None:
    path = CONFIG / "scenarios" / "path-d.yaml"
    wall = {"wall_s", "realtime_factor"}
    a = run_scenario(path, ["drive.distance_m=20", "sim.camera_view=all"])
    b = run_scenario(path, ["drive.distance_m=20", "sim.camera_view=perception"])
    assert {k: v for k, v in a.items() if k not in wall} == \
        {k: v for k, v in b.items() if k not in wall}


def test_auto_view_is_every_pixel_at_wall_clock_speed_and_perception_s_faster() -> None:
    """``sim.camera_view: auto`` (the default): a run faster than real time casts only
    what perception reads; ``rowpilot run`` on a scenario (wall-clock speed, a screen
    and Foxglove watching) casts every pixel."""
    from pipeline.config.scenario import load_scenario
    from pipeline.simulation.run import SimRun

    scen = load_scenario(CONFIG / "scenarios" / "path-d.yaml", [])
    assert scen.config.sim.camera_view == "auto"
    fast, watched = SimRun(scen).world.renderer, SimRun(scen, realtime=True).world.renderer
    full = fast.max_range_m
    assert np.all(watched._zlim == full) and np.all(watched._col0 == 0)
    assert np.any(fast._zlim < full) or np.any(fast._col0 > 0)


def _against_every_pixel(fld: Field, scale: int, blocks: str, n: int = 3
                         ) -> tuple[float, float, float]:
    """A grid's frames (no noise) against every pixel's own ray: of the pixels valid in
    both, the share within 1/8 px and the mean difference (px); the share valid in
    only one."""
    truth = renderers(noise_px=0.0, scale=1)["wavefront"]
    r = renderers(noise_px=0.0, scale=scale, blocks=blocks)["wavefront"]
    within, mean, one = [], [], []
    for i, pose in enumerate(poses(fld, n)):
        a = truth.render(fld, pose, i).astype(np.int64)
        b = r.render(fld, pose, i).astype(np.int64)
        both = (a > 0) & (b > 0)
        diff = np.abs(a - b)[both]
        within.append(float((diff <= SUBPX_TOL_RAW).mean()))
        mean.append(float(diff.mean()) / 8.0)
        one.append(float(((a > 0) != (b > 0)).mean()))
    return min(within), float(np.mean(mean)), max(one)


def test_sloped_blocks_are_every_pixel_s_own_ray_on_a_plane() -> None:
    """On bare sloping ground each 4 x 4 block's pixels on the tangent plane at its ray's
    hit are what each pixel's own ray sees (the disparity of a plane is affine in the
    pixel); flat blocks are not."""
    fld = Field(FieldSpec(length_m=40.0, plant_height_m=0.0, canopy_width_m=0.0,
                          ground_roll_deg=3.0, ground_pitch_deg=-2.0), 5)
    within, mean, one = _against_every_pixel(fld, 4, "sloped")
    # the rest: quantisation ties, and blocks across the far field's 20 m and the horizon
    assert within >= PLANE_WITHIN and mean < 0.01 and one <= PLANE_VALID_IN_ONE, \
        (within, mean, one)
    _, flat_mean, _ = _against_every_pixel(fld, 4, "flat")
    assert flat_mean > 10 * mean, (flat_mean, mean)


#: share of the rays whose slopes must match the tangent plane's worked out here (the
#: rest: hits within float32 rounding of a height cell's edge or of a limit)
SLOPES_MATCH = 0.999
#: relative, and absolute in px/px: float32 depths against the renderer's float64 hits
SLOPE_REL_TOL, SLOPE_ABS_TOL_PX = 1e-4, 1e-7


def test_a_sloped_block_s_slopes_are_the_tangent_plane_at_its_ray_s_hit() -> None:
    """Each ray's slopes, worked out again in numpy from its depth, its direction and
    the field's bilinear heights (an oracle of its own: the formula of
    drivers/sim/render.py's docstring, not its code)."""
    fld = Field(FieldSpec(length_m=40.0, bump_height_m=0.1, ground_roll_deg=3.0,
                          ground_pitch_deg=-2.0), 5)
    r = renderers(scale=4, blocks="sloped")["wavefront"]
    kx, ky = r.k_px_m / r.cal.fx_px, r.k_px_m / r.cal.fy_px
    for pose in poses(fld, 3):
        z = r.depth(fld, pose).astype(np.float64)
        R, o = r.camera_pose(pose)
        D = r.rays @ R.T  # world directions of z_c = 1 rays
        hit = z > 0
        P = o + z[..., None] * D
        inv = 1.0 / fld.cell
        fi, fj = (P[..., 0] - fld.x0) * inv, (P[..., 1] - fld.y0) * inv
        i = np.clip(np.floor(fi).astype(np.int64), 0, fld.height.shape[1] - 2)
        j = np.clip(np.floor(fj).astype(np.int64), 0, fld.height.shape[0] - 2)
        a, b = fi - i, fj - j
        g = fld.height.astype(np.float64)
        g00, g01, g10, g11 = g[j, i], g[j, i + 1], g[j + 1, i], g[j + 1, i + 1]
        gx = ((1 - b) * (g01 - g00) + b * (g11 - g10)) * inv
        gy = ((1 - a) * (g10 - g00) + a * (g11 - g01)) * inv
        nd = D[..., 2] - gx * D[..., 0] - gy * D[..., 1]
        with np.errstate(divide="ignore", invalid="ignore"):
            su = kx * (R[2, 0] - gx * R[0, 0] - gy * R[1, 0]) / (z * nd)
            sv = ky * (R[2, 1] - gx * R[0, 1] - gy * R[1, 1]) / (z * nd)
        keep = hit & (nd < -SLOPE_MIN_FACING) & (np.abs(su) <= SLOPE_MAX_PX) \
            & (np.abs(sv) <= SLOPE_MAX_PX)
        su, sv = np.where(keep, su, 0.0), np.where(keep, sv, 0.0)
        got = r._slope.astype(np.float64)
        ok = np.ones(hit.shape, bool)
        for c, ref in ((0, su), (1, sv)):
            ok &= np.abs(got[..., c] - ref) <= SLOPE_REL_TOL * np.abs(ref) + SLOPE_ABS_TOL_PX
        assert hit.sum() > 0.5 * hit.size and np.count_nonzero(keep) > 0.5 * hit.sum()
        assert float(ok[hit].mean()) >= SLOPES_MATCH, float(ok[hit].mean())


def test_sloped_4x4_blocks_are_about_as_near_every_pixel_s_ray_as_flat_2x2_in_the_crop(
        ) -> None:
    """The default ray grid at 640x400 (4 x 4 sloped blocks, a quarter of the rays of
    2 x 2) renders the crop about as close to every pixel's own ray as 2 x 2 flat blocks
    (the previous default) do, on the mean over every pixel; 4 x 4 flat blocks are twice
    as far. (On the pixels perception reads, along the 001 paths, sloped 4 x 4 is the
    nearer: bench/sim_speed.py.)"""
    fld = field()
    _, sloped, _ = _against_every_pixel(fld, 4, "sloped")
    _, flat2, _ = _against_every_pixel(fld, 2, "flat")
    _, flat4, _ = _against_every_pixel(fld, 4, "flat")
    assert sloped <= SLOPED_VS_FLAT2 * flat2 and flat4 > 1.5 * flat2, (sloped, flat2, flat4)


def test_a_block_grid_the_renderer_cannot_make_is_refused(tmp_path: Path) -> None:
    m = machine()
    with pytest.raises(ValueError, match="render_scale"):
        StereoRenderer(calibration(m), m.camera.mount, render_scale=3)
    with pytest.raises(ValueError, match="blocks"):
        StereoRenderer(calibration(m), m.camera.mount, blocks="smooth")
    for key, bad in (("render_scale", "3"), ("render_blocks", "yes")):
        p = tmp_path / f"{key}.yaml"
        p.write_text((CONFIG / "scenarios" / "path-a.yaml").read_text().replace(
            "machine: config/", f"machine: {CONFIG}/") + f"sim: {{{key}: {bad}}}\n")
        with pytest.raises(ConfigError) as e:
            load_scenario(p)
        msgs = [str(q) for q in e.value.problems]
        assert any(f"{p}:" in q and f"sim.{key}: {bad} is not one of" in q for q in msgs), msgs


@pytest.mark.parametrize(("sets", "grid"), [
    ([], (4, "sloped")),  # 640x400: 160 x 100 rays of 4 x 4 pixels
    (["machine.camera.width_px=320", "machine.camera.height_px=200"], (2, "flat")),
    (["machine.camera.width_px=1280", "machine.camera.height_px=800"], (4, "sloped")),
    (["machine.camera.width_px=642", "machine.camera.height_px=400"], (2, "flat")),
    (["machine.camera.width_px=321", "machine.camera.height_px=200"], (1, "flat")),
    (["sim.render_scale=2"], (2, "flat")),
    (["sim.render_scale=2", "sim.render_blocks=sloped"], (2, "sloped")),
    (["sim.render_blocks=flat"], (4, "flat")),
])
def test_the_ray_grid_follows_the_frame_size(sets: list[str], grid: tuple[int, str]) -> None:
    """``sim.render_scale: auto`` and ``sim.render_blocks: auto`` (the defaults): the
    coarsest blocks that divide the frame and leave at least 160 x 100 rays, sloped at
    4 x 4; the replay fixture (320x200) keeps its 2 x 2 flat blocks."""
    from pipeline.simulation.run import world_spec

    ws = world_spec(load_scenario(CONFIG / "scenarios" / "path-c.yaml", sets))
    assert (ws.render_scale, ws.render_blocks) == grid
    fixture = world_spec(load_scenario(CONFIG / "scenarios" / "replay-fixture.yaml"))
    assert (fixture.render_scale, fixture.render_blocks) == (2, "flat")


@pytest.mark.parametrize(("sets", "grid"), [
    # the column renderer makes flat blocks only: auto keeps the 2 x 2 that are within
    # the simulator's tolerance (4 x 4 flat are not, bench/render_tolerance.py)
    (["sim.renderer=column"], (2, "flat")),
    (["sim.renderer=column", "sim.render_scale=4"], (4, "flat")),
    (["sim.renderer=column", "machine.camera.width_px=320",
      "machine.camera.height_px=200"], (2, "flat")),
])
def test_auto_gives_the_column_renderer_blocks_it_can_make(sets: list[str],
                                                           grid: tuple[int, str]) -> None:
    from pipeline.simulation.run import world_spec

    ws = world_spec(load_scenario(CONFIG / "scenarios" / "path-c.yaml", sets))
    assert (ws.render_scale, ws.render_blocks) == grid


def test_sloped_blocks_with_the_column_renderer_are_refused(tmp_path: Path) -> None:
    """The column renderer has no sloped blocks: asked for them, it says so (the file
    and line of the key), instead of rendering flat ones."""
    m = machine()
    with pytest.raises(ValueError, match="sloped"):
        StereoRenderer(calibration(m), m.camera.mount, render_scale=4, renderer="column",
                       blocks="sloped")
    p = tmp_path / "column-sloped.yaml"
    p.write_text((CONFIG / "scenarios" / "path-a.yaml").read_text().replace(
        "machine: config/", f"machine: {CONFIG}/")
        + "sim: {renderer: column,\n      render_blocks: sloped}\n")
    with pytest.raises(ConfigError) as e:
        load_scenario(p)
    line = len(p.read_text().splitlines())
    msgs = [str(q) for q in e.value.problems]
    assert any(f"{p}:{line}:" in q and "sim.render_blocks" in q and "wavefront" in q
               for q in msgs), msgs


def test_sloped_disparity_refuses_a_depth_other_than_the_last_one() -> None:
    """A sloped block's pixels need its ray's slope, which :meth:`StereoRenderer.depth`
    keeps for the frame it returns: the disparity of another frame's depth would mix
    that depth with the last frame's slopes, so it is refused."""
    fld = field()
    r = renderers(scale=4, blocks="sloped")["wavefront"]
    a, b = poses(fld, 2)
    ref = r.render(fld, a, 1)
    za = r.depth(fld, a)
    assert np.array_equal(r.disparity(za, 1), ref)
    r.depth(fld, b)
    with pytest.raises(ValueError, match="depth"):
        r.disparity(za, 1)
    flat = renderers(scale=4, blocks="flat")["wavefront"]  # flat: any depth will do
    zf = flat.depth(fld, a)
    flat.depth(fld, b)
    assert np.array_equal(flat.disparity(zf, 1), flat.render(fld, a, 1))


def test_a_warmed_up_renderer_renders_the_same_frames() -> None:
    fld = field()
    cold, warm = renderers(scale=4, blocks="sloped")["wavefront"], \
        renderers(scale=4, blocks="sloped")["wavefront"]
    warm.warm_up(fld)
    for i, pose in enumerate(poses(fld, 2)):
        assert np.array_equal(cold.render(fld, pose, i), warm.render(fld, pose, i))
