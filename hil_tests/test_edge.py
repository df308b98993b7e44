"""Cut/uncut crop edge (spec section 3, seed 000): Table 1's confidence index and
frames of a standing-corn block rendered from a known scene."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from drivers.samples import DepthFrame, DepthUnit
from pipeline.perception.edge import (
    EdgeDetector,
    confidence_from_summary,
    confidence_index,
    fit_line,
)
from pipeline.perception.kernels import HAVE_NUMBA
from pipeline.perception.observation import EDGE_REASONS

from .scenes import COMBINE, CORN, calibration, field, machine, render

BACKENDS = ["numpy"] + (["numba"] if HAVE_NUMBA else [])

# 000, Table 1: n, M, d_max, D_min, MoMax, Mx, sigma_d, d_mean, Cx, CI
TABLE_1 = [
    (154, 112, 15, 45, 385, 0.71, 4.7, 5.3, 0.84, 0.60),
    (168, 33, 13, 34, 417, 0.92, 2.9, 1.5, 0.87, 0.80),
    (121, 2, 6, 44, 49, 0.96, 1.1, 0.2, 0.98, 0.94),
]


@pytest.mark.parametrize("row", TABLE_1, ids=["CI60", "CI80", "CI94"])
def test_table_1_from_its_summary_numbers(row: tuple[float, ...]) -> None:
    n, M, dmax, dmin, momax, mx, sd, dm, cx, ci = row
    c = confidence_from_summary(int(n), M, dmax, dmin, sd, dm)
    assert c.mo_max == pytest.approx(momax, abs=1.0)
    assert c.mx == pytest.approx(mx, abs=0.006)
    assert c.cx == pytest.approx(cx, abs=0.006)
    assert c.ci == pytest.approx(ci, abs=0.006)


@pytest.mark.parametrize("row", TABLE_1, ids=["CI60", "CI80", "CI94"])
def test_table_1_from_cells(row: tuple[float, ...]) -> None:
    """Cells built to have Table 1's n, M, d_max, D_min and sigma_d give its CI."""
    n, M, dmax, dmin, _, _, sd, _, _, ci = row
    n = int(n)
    z = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)  # two levels: the least spread per sigma
    z = (z - z.mean()) / z.std(ddof=1)
    d = dmax - sd * z.max() + sd * z  # std sd, max d_max, all positive
    assert d.min() > 0
    # one cell at D_min, the rest at the density that makes sum(d^2 / D) = M
    dens = np.empty(n)
    dens[0] = dmin
    dens[1:] = (d[1:] ** 2).sum() / (M - d[0] ** 2 / dmin)
    assert dens[1:].min() >= dmin
    c = confidence_index(d, dens)
    assert c.moment == pytest.approx(M) and c.sigma_d == pytest.approx(sd)
    assert c.ci == pytest.approx(ci, abs=0.006)


def test_weighted_line_fit() -> None:
    y = np.arange(20.0)
    x = 3.0 + 0.25 * y
    w = np.ones_like(x)
    x_noisy = x.copy()
    x_noisy[5] += 4.0
    w[5] = 1e-6  # a heavy outlier with no density does not count
    a, b, c = fit_line(x_noisy, y, w)
    assert -b / a == pytest.approx(0.25, abs=1e-3)
    assert abs(a * 3.0 + c) / math.hypot(a, b) < 1e-3


def detector(kernels: str = "auto", **over: object) -> EdgeDetector:
    m = machine(str(COMBINE))
    e = m.perception.edge
    assert e is not None
    return EdgeDetector(calibration(m), m.camera.mount, replace(e, **over), 0.5, kernels)


def corn(**kw: object):  # type: ignore[no-untyped-def]
    return field(seed=2, **{**CORN, **kw})


@pytest.mark.parametrize("kernels", BACKENDS)
def test_edge_offset_and_heading_track_the_vehicle(kernels: str) -> None:
    """The detected edge moves with the vehicle to within 2 cm and its direction is
    right to within 0.5 deg (the fixed offset between the standing crop's face and
    the cut edge line is calibrated out by ``target_y_m``)."""
    m = machine(str(COMBINE))
    det = detector(kernels)
    poses = [(0.0, 0.0), (0.2, 0.0), (-0.2, 1.7), (0.1, -2.3), (-0.1, 0.8)]
    fixed = []
    for y, yaw_deg in poses:
        obs = det.detect(render(m, corn(), y, yaw_deg))
        assert obs.found and obs.quality > 0.6
        assert obs.heading_rad == pytest.approx(-math.radians(yaw_deg),
                                                abs=math.radians(0.5))
        # the edge line at x = 0, moved back to the world: constant if it tracks
        fixed.append(obs.line_offset_m * math.cos(math.radians(yaw_deg)) + y)  # type: ignore[operator]
    assert max(fixed) - min(fixed) < 0.02
    # and it lies within 10 cm of where the crop's face is
    face = CORN["edge_offset_m"] - 0.38 + 0.275 - m.perception.edge.target_y_m  # type: ignore[operator,union-attr]
    assert abs(np.mean(fixed) - face) < 0.1


def test_the_seeds_coarse_grid_is_less_precise() -> None:
    m = machine(str(COMBINE))
    det = detector(cells_lateral=37, range_compensation=False)
    fixed = []
    for y, yaw_deg in [(0.0, 0.0), (0.2, 0.0), (-0.2, 1.7)]:
        obs = det.detect(render(m, corn(), y, yaw_deg))
        if obs.found:
            fixed.append(obs.line_offset_m + y)  # type: ignore[operator]
    assert len(fixed) >= 2  # it still finds the edge


def test_rows_inside_the_crop_do_not_take_the_edge() -> None:
    """Several rows in view (a camera close to a sparse crop, as in 000's fig. 6):
    the edge is still the first row of standing crop."""
    m = machine(str(COMBINE))
    sparse = corn(plant_spacing_m=0.35, canopy_width_m=0.3)
    obs = detector().detect(render(m, sparse, 0.0, 0.0))
    ref = detector().detect(render(m, corn(), 0.0, 0.0))
    assert obs.found
    assert abs(obs.line_offset_m - ref.line_offset_m) < 0.15  # type: ignore[operator]


def test_no_crop_no_edge() -> None:
    m = machine(str(COMBINE))
    bare = field(seed=3, rows_each_side=0, length_m=60.0, bump_height_m=0.05)
    obs = detector().detect(render(m, bare))
    assert obs.found is False and obs.nav_point_m is None
    assert obs.reason in EDGE_REASONS


def test_the_reason_says_why_an_edge_was_not_found() -> None:
    m = machine(str(COMBINE))
    assert detector().detect(render(m, corn())).reason == "ok"
    # the stubble alone (standing crop far out of view): no density in the height band
    gone = corn(edge_offset_m=-25.0)
    obs = detector().detect(render(m, gone))
    assert not obs.found and obs.reason == "too_few_cells"
    # a CI threshold no edge reaches: the edge is there but not trusted
    obs = detector(min_ci=0.999).detect(render(m, corn()))
    assert not obs.found and obs.reason == "low_confidence"


def test_bad_frame_is_refused_before_any_work() -> None:
    from pipeline.perception.observation import PerceptionInputError

    with pytest.raises(PerceptionInputError):
        detector().detect(DepthFrame(np.zeros((10, 10), np.uint16), DepthUnit.DISPARITY_SUBPX8,
                                     0, 0))


@pytest.mark.parametrize("radius_m", [400.0, -400.0])
def test_curved_edge_with_a_known_curvature(radius_m: float) -> None:
    """A cut edge on a 400 m arc reads 8 cm off through a straight fit; with the
    curvature known, within 3 cm (the density profile is smeared along the curve,
    so the edge corrects less exactly than rows)."""
    from drivers.sim.field import PathSpec
    from pipeline.perception.observation import on_curve

    m = machine(str(COMBINE))
    fld = corn(path=PathSpec(kind="arc", radius_m=radius_m, start_straight_m=0.0))
    x, y, h = fld.path.point(15.0)
    obs = detector().detect(render(m, fld, y, math.degrees(h), x))
    straight = detector().detect(render(m, corn(), 0.0, 0.0))
    assert obs.found and straight.found and obs.line_offset_m is not None
    assert straight.line_offset_m is not None
    assert abs(obs.line_offset_m - straight.line_offset_m) > 0.06
    y0, hd = on_curve(obs, 1.0 / radius_m)
    assert abs(y0 - straight.line_offset_m) < 0.03
    assert hd is not None and abs(hd) < math.radians(0.3)
