"""002's camera method: calibration, board pose and the track, on rendered
views with known poses (002's efficiency test at 5-25 m; a drive toward the
board with blurred frames among the others) and on real photographs.

The photographs are OpenCV's sample chessboard views ``left01.jpg`` ...
``left14.jpg`` (640x480, 9x6 inner corners; OpenCV, Apache-2.0 / BSD-3-Clause),
taken from Debian's ``opencv-doc`` package, which ``make test`` unpacks into
``.cache/opencv-samples`` (``make opencv-samples``); without them that test
skips, saying why.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.evaluation import measure_track as mt
from pipeline.guidance.lines import LocalFrame

from .conftest import ROOT

SAMPLES = Path(os.environ.get(
    "ROWPILOT_OPENCV_SAMPLES",
    ROOT / ".cache" / "opencv-samples" / "usr" / "share" / "doc" / "opencv-doc" / "examples"
    / "data"))


def cli(*args: str) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    return subprocess.run([sys.executable, "-m", "pipeline.cli", "measure-track", *args],
                          capture_output=True, text=True, timeout=300, env=env, cwd=ROOT)


def test_pose_error_from_5_to_25_m() -> None:
    """002's efficiency test (eq. 20-24) on a 2.5 x 1.75 m board, 1920x1080 camera."""
    intr, rows = mt.range_test()
    assert intr.K[0, 0] == pytest.approx(1400.0, rel=0.005)
    assert intr.rms_px < 0.1
    by = {r.distance_m: r for r in rows}
    print("\n| distance m | position error m | e_z % | planar % |")
    for r in rows:
        print(f"| {r.distance_m:.0f} | {r.position_error_m:.4f} | {r.e_z_pct:.3f} | "
              f"{r.planar_pct:.2f} |")
        assert r.found == r.views
        assert r.e_z_pct < 0.5  # range along the board's normal
    assert by[5].position_error_m < 0.01 and by[10].position_error_m < 0.02
    assert by[15].position_error_m < 0.08 and by[20].position_error_m < 0.12
    assert by[25].position_error_m < 0.30
    assert by[5].planar_pct > 99 and by[10].planar_pct > 98.5


def test_eq28_ground_mapping() -> None:
    # board x axis east, z (into the board) north: a camera 10 m in front (z = -10)
    e, n = mt.to_ground(np.array([0.5, -1.0, -10.0]), 90.0, 100.0, 200.0)
    assert (e, n) == pytest.approx((100.5, 190.0))
    e, n = mt.to_ground(np.array([0.5, -1.0, -10.0]), 0.0)  # x north, z west
    assert (e, n) == pytest.approx((10.0, 0.5))
    ex, ey, ez, planar, stereo = mt.axis_errors_pct(np.array([1.01, 2.0, 4.04]),
                                                    np.array([1.0, 2.0, 4.0]))
    assert (ex, ey, ez) == pytest.approx((1.0, 0.0, 1.0))
    assert planar == pytest.approx(0.99 * 0.99 * 100) and stereo == pytest.approx(planar)


def test_a_drive_toward_the_board(tmp_path: Path) -> None:
    """The camera drives north along the AB line toward a board standing at B,
    weaving by a known offset; three frames are shaken to blur. The 5 % discard
    drops exactly those, and the measured cross-track error matches the truth."""
    import cv2

    intr = mt.Intrinsics(np.array([[930.0, 0, 639.5], [0, 930.0, 359.5], [0, 0, 1]]),
                         np.array([-0.1, 0.03, 0.0, 0.0, 0.0]), (1280, 720))
    board = mt.Board(10, 7, 0.25)
    cx = (board.cols - 2) * board.square_m / 2  # the board's middle, from its origin
    board_h, cam_h = 1.6, 2.2  # heights of the board's first inner corner, the camera
    cal = tmp_path / "cal"
    drive = tmp_path / "drive"
    cal.mkdir()
    drive.mkdir()
    rng = np.random.default_rng(5)
    centre = np.array([cx, (board.rows - 2) * board.square_m / 2, 0.0])
    for k in range(10):
        d = 2.5 + 0.5 * k
        cam = centre + np.array([rng.uniform(-0.7, 0.7) * d, rng.uniform(-0.3, 0.3) * d, -d])
        rv, tv = mt.look_at(cam, centre + np.array([rng.uniform(-0.3, 0.3) * d, 0, 0]))
        cv2.imwrite(str(cal / f"c{k:02d}.png"), mt.render_view(board, intr, rv, tv, 0.6, 2, k))
    # ground frame: A at the origin, B 40 m north; the board's origin so its middle is
    # on the line at B, its x axis east
    fps, speed = 10.0, 2.0
    blurred = {12, 27, 41}
    truth = []
    for k in range(56):
        n = 40.0 - 17.0 + speed * k / fps  # from 17 m to 6 m before the board
        e = 0.06 * math.sin(k / 6.0)  # east of the line: right of A->B, negative
        truth.append(-e)
        cam = np.array([e + cx, -(cam_h - board_h), n - 40.0])
        rv, tv = mt.look_at(cam, cam + np.array([0.0, 0.0, 10.0]))  # level, facing north
        img = mt.render_view(board, intr, rv, tv, 3.0 if k in blurred else 0.6, 2.0, 100 + k)
        cv2.imwrite(str(drive / f"f{k:03d}.png"), img)
    utm = LocalFrame(52.0, 5.0, "utm")
    a = utm.to_geodetic(0.0, 0.0)
    b = utm.to_geodetic(0.0, 40.0)
    origin = utm.to_geodetic(-cx, 40.0)
    r = cli("--images", str(drive), "--calib-images", str(cal), "--board", "10x7",
            "--square-m", "0.25", "--fps", "10", "--line", f"{a[0]},{a[1]},{b[0]},{b[1]}",
            "--board-at", f"{origin[0]},{origin[1]}", "--board-heading-deg", "90", "--json",
            "--save-intrinsics", str(tmp_path / "intr.json"), "--png", str(tmp_path / "mt"))
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    meas = d["measurement"]
    assert meas["used"] == 53 and meas["discarded"] == {"blurred": 3}
    track = d["track"]
    used_k = [round(p["t_s"] * fps) for p in track]
    assert not blurred & set(used_k)
    ev = d["evaluation"]["overall"]
    want = np.array([truth[k] for k in used_k])
    got = np.array([-p["x_m"] for p in track])  # left of a northward line: west
    err = got - want
    dist = np.array([17.0 - speed * k / fps for k in used_k])
    near = dist <= 10
    print(f"\nmeasured - true offset: RMS {np.sqrt((err ** 2).mean()) * 100:.2f} cm "
          f"(within 10 m {np.sqrt((err[near] ** 2).mean()) * 100:.2f} cm, beyond "
          f"{np.sqrt((err[~near] ** 2).mean()) * 100:.2f} cm)")
    # a 1280 px camera and a 2.5 m board: under a centimetre near it, a few at 17 m
    assert np.sqrt((err[near] ** 2).mean()) < 0.01
    assert np.sqrt((err ** 2).mean()) < 0.05
    assert ev["rms_m"] == pytest.approx(float(np.sqrt((got ** 2).mean())), rel=1e-6)
    along = np.array([p["y_m"] for p in track])
    assert np.abs(along - (40.0 - dist)).max() < 0.1  # the range, along the line
    assert (tmp_path / "mt-error.png").exists()
    # the saved calibration is read back
    r2 = cli("--images", str(drive), "--intrinsics", str(tmp_path / "intr.json"),
             "--board", "10x7", "--square-m", "0.25", "--json")
    assert r2.returncode == 0 and json.loads(r2.stdout)["measurement"]["used"] == 53


def test_bad_input_is_named(tmp_path: Path) -> None:
    r = cli("--images", str(tmp_path), "--square-m", "0.1")
    assert r.returncode == 1 and "no images" in r.stderr
    r = cli("--images", str(tmp_path), "--square-m", "0.1", "--board", "ten-by-seven")
    assert r.returncode == 1 and "COLSxROWS" in r.stderr
    (tmp_path / "x.png").write_bytes(b"not a png")
    r = cli("--images", str(tmp_path), "--square-m", "0.1")
    assert r.returncode == 1 and "not an image" in r.stderr


def test_real_photographs() -> None:
    files = sorted(SAMPLES.glob("left[0-9][0-9].jpg"))
    if len(files) < 10:
        pytest.skip(f"OpenCV's sample photographs are not in {SAMPLES} (make opencv-samples)")
    board = mt.Board(10, 7, 0.025)  # 9 x 6 inner corners; the square's size is nominal
    imgs = [mt.load(f) for f in files]
    intr = mt.calibrate(imgs, board)
    assert intr.views == len(files)
    assert intr.rms_px < 0.5  # OpenCV's own sample reports ~0.4 px on these
    assert 500 < intr.K[0, 0] < 560 and abs(intr.K[0, 0] - intr.K[1, 1]) < 10
    m = mt.measure([(f.name, i) for f, i in zip(files, imgs, strict=True)], board, intr)
    assert len(m.used) == len(files) - 1  # 5 % of 13: the blurriest one goes
    blurriest = min((f for f in m.frames if f.found), key=lambda f: f.sharpness)
    assert blurriest.discarded == "blurred"
    for f in m.used:
        assert f.camera_in_board is not None
        assert 0.1 < float(np.linalg.norm(f.camera_in_board)) < 2.0  # a desk, not a field
