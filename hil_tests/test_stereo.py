"""The host stereo matcher (OpenCV SGBM) against the real Middlebury 2014
motorcycle pair and its ground truth (scikit-image 0.26 wheel, BSD-3; data:
Scharstein et al., GCPR 2014; see shared/data/PROVENANCE.md)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from pipeline.perception.observation import PerceptionInputError
from pipeline.perception.stereo import SgbmMatcher, SgbmParams, disparity_to_depth_m

from .conftest import shared

PAIR = "stereo", "middlebury_motorcycle"


@pytest.fixture(scope="module")
def pair() -> dict[str, object]:
    left = cv2.imread(str(shared(*PAIR, "motorcycle_left.png")))
    right = cv2.imread(str(shared(*PAIR, "motorcycle_right.png")))
    gt = np.load(shared(*PAIR, "motorcycle_disp.npz"))["arr_0"]
    cal = json.loads(shared(*PAIR, "calib_from_skimage_docstring.json").read_text())
    return {"left": left, "right": right, "gt": gt, "cal": cal}


def test_sgbm_against_ground_truth(pair: dict[str, object], record_property) -> None:  # type: ignore[no-untyped-def]
    gt = pair["gt"]
    assert isinstance(gt, np.ndarray)
    d = SgbmMatcher(SgbmParams(num_disparities_px=64, block_size_px=5)).compute(
        pair["left"], pair["right"])  # type: ignore[arg-type]
    known = np.isfinite(gt)
    matched = known & (d > 0)
    err = np.abs(d - gt)
    within_1 = float((err[matched] <= 1).sum() / known.sum())
    within_2 = float((err[matched] <= 2).sum() / known.sum())
    coverage = float(matched.sum() / known.sum())
    cal = pair["cal"]
    assert isinstance(cal, dict)
    f, b, doffs = cal["focal_px"], cal["baseline_mm"] / 1000.0, cal["doffs_px"]
    z_gt = disparity_to_depth_m(gt, f, b, doffs)
    z = disparity_to_depth_m(d, f, b, doffs)
    dz = np.abs(z - z_gt)[matched]
    record_property("within_1px", within_1)
    record_property("within_2px", within_2)
    record_property("depth_err_median_mm", float(np.median(dz) * 1000))
    print(f"SGBM on Middlebury motorcycle: coverage {coverage:.3f}, within 1 px {within_1:.3f},"
          f" within 2 px {within_2:.3f} (of ground-truth pixels); depth error median "
          f"{np.median(dz) * 1000:.1f} mm, p90 {np.percentile(dz, 90) * 1000:.1f} mm")
    assert coverage > 0.8
    assert within_1 > 0.75 and within_2 > 0.78
    assert np.median(dz) < 0.015  # the scene is 2.1-5.0 m away
    assert np.median(dz / z_gt[matched]) < 0.006


def test_ground_truth_depth_range(pair: dict[str, object]) -> None:
    cal = pair["cal"]
    assert isinstance(cal, dict)
    z = disparity_to_depth_m(pair["gt"], cal["focal_px"], cal["baseline_mm"] / 1000.0,  # type: ignore[arg-type]
                             cal["doffs_px"])
    assert 2.0 < np.nanmin(z) < 2.3 and 4.5 < np.nanmax(z) < 5.1
    assert 2.6 < np.nanmedian(z) < 2.9


def test_matcher_refuses_bad_images() -> None:
    m = SgbmMatcher()
    a = np.zeros((100, 120), np.uint8)
    with pytest.raises(PerceptionInputError):
        m.compute(a, np.zeros((100, 121), np.uint8))
    with pytest.raises(PerceptionInputError):
        m.compute(a.astype(np.float32), a)  # type: ignore[arg-type]
    with pytest.raises(ValueError):
        SgbmMatcher(SgbmParams(num_disparities_px=50))
