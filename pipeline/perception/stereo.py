"""Host stereo matching for cameras without on-device depth (OpenCV SGBM).

Rectified left/right images in, disparity (float32 px, left reference) out,
0 where the matcher found no match. Checked against the Middlebury 2014
motorcycle pair and its ground truth in ``hil_tests/test_stereo.py``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from pipeline.perception.observation import PerceptionInputError

SGBM_FIXED_POINT = 16.0  # StereoSGBM returns disparity * 16 as int16


@dataclass(frozen=True)
class SgbmParams:
    """OpenCV semi-global block matching; disparities in pixels."""

    min_disparity_px: int = 0
    num_disparities_px: int = 64  # a multiple of 16
    block_size_px: int = 5
    p1_per_channel: int = 8
    p2_per_channel: int = 32
    uniqueness_pct: int = 10
    speckle_window_px: int = 100
    speckle_range_px: int = 2
    disp12_max_diff_px: int = 1
    mode: str = "sgbm_3way"  # sgbm | hh | sgbm_3way


_MODES = {"sgbm": cv2.STEREO_SGBM_MODE_SGBM, "hh": cv2.STEREO_SGBM_MODE_HH,
          "sgbm_3way": cv2.STEREO_SGBM_MODE_SGBM_3WAY}


class SgbmMatcher:
    """A configured StereoSGBM."""

    def __init__(self, p: SgbmParams = SgbmParams()) -> None:
        if p.num_disparities_px <= 0 or p.num_disparities_px % 16:
            raise ValueError("num_disparities_px must be a positive multiple of 16")
        if p.block_size_px < 1 or p.block_size_px % 2 == 0:
            raise ValueError("block_size_px must be odd")
        self.p = p
        channels = 1
        area = p.block_size_px * p.block_size_px * channels
        self._sgbm = cv2.StereoSGBM_create(  # type: ignore[attr-defined]
            minDisparity=p.min_disparity_px, numDisparities=p.num_disparities_px,
            blockSize=p.block_size_px, P1=p.p1_per_channel * area, P2=p.p2_per_channel * area,
            disp12MaxDiff=p.disp12_max_diff_px, uniquenessRatio=p.uniqueness_pct,
            speckleWindowSize=p.speckle_window_px, speckleRange=p.speckle_range_px,
            mode=_MODES[p.mode])

    def compute(self, left: npt.NDArray[np.uint8], right: npt.NDArray[np.uint8]
                ) -> npt.NDArray[np.float32]:
        """Disparity of the left image in pixels; 0 where invalid.

        :raises PerceptionInputError: images of different shapes or not 8-bit.
        """
        for name, im in (("left", left), ("right", right)):
            if not isinstance(im, np.ndarray) or im.dtype != np.uint8 or im.ndim not in (2, 3):
                raise PerceptionInputError(f"{name} image must be an 8-bit grey or BGR array")
        if left.shape != right.shape:
            raise PerceptionInputError(f"left is {left.shape}, right is {right.shape}")
        gl = left if left.ndim == 2 else cv2.cvtColor(left, cv2.COLOR_BGR2GRAY)
        gr = right if right.ndim == 2 else cv2.cvtColor(right, cv2.COLOR_BGR2GRAY)
        raw = self._sgbm.compute(gl, gr).astype(np.float32) / SGBM_FIXED_POINT
        invalid = raw < self.p.min_disparity_px
        raw[invalid] = 0.0
        return np.asarray(raw, dtype=np.float32)


def disparity_to_depth_m(disparity_px: npt.NDArray[np.floating], focal_px: float,
                         baseline_m: float, doffs_px: float = 0.0) -> npt.NDArray[np.float64]:
    """``Z = f * b / (d + doffs)`` (doffs: the principal points' horizontal offset
    between the rectified cameras, 0 for the OAK-D); NaN where d is not positive."""
    d = np.asarray(disparity_px, dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = focal_px * baseline_m / (d + doffs_px)
    return np.where(np.isfinite(d) & (d > 0), z, np.nan)
