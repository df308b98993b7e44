"""``rowpilot measure-track``: 002's camera method, the track of a camera on the
vehicle measured against a checkerboard standing in the field.

    rowpilot measure-track --images DIR --board 10x7 --square-m 0.25 \\
        --line A_LAT,A_LON,B_LAT,B_LON --board-heading-deg 90 [--board-at LAT,LON]

calibrates the camera from ``--calib-images`` (default: the track images
themselves) or reads ``--intrinsics``, finds the board's pose in every frame,
discards the frames without a board and the blurriest ``--discard-blurred``
share (5 %), maps the camera into UTM at point A (002 eq. 28) and reports
the cross-track table of ``rowpilot evaluate``. ``--range-test`` runs 002's
efficiency test on rendered views at 5 to 25 m instead.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

NAME = "measure-track"
HELP = "measure a track with a camera against a fixed checkerboard (002's method)"


def add_parser(sub: Any) -> None:
    p = sub.add_parser(NAME, help=HELP)
    p.add_argument("--images", help="the frames of the drive, in name order")
    p.add_argument("--board", default="10x7", help="COLSxROWS squares (default 10x7)")
    p.add_argument("--square-m", type=float, default=None, help="a square's side, m")
    p.add_argument("--calib-images", help="calibration views (default: --images)")
    p.add_argument("--intrinsics", help="read the camera's calibration (JSON) instead")
    p.add_argument("--save-intrinsics", help="write the calibration (JSON)")
    p.add_argument("--fps", type=float, default=30.0, help="frame rate: frame k at k / fps s")
    p.add_argument("--discard-blurred", type=float, default=0.05,
                   help="share of the frames with the board to drop as blurred (002: 0.05)")
    p.add_argument("--line", metavar="A_LAT,A_LON,B_LAT,B_LON", help="the AB line")
    p.add_argument("--board-at", metavar="LAT,LON", help="where the board stands (default: A)")
    p.add_argument("--board-heading-deg", type=float, default=None,
                   help="direction of the board's x axis, clockwise from north (default: A->B)")
    p.add_argument("--json", action="store_true")
    p.add_argument("--png", metavar="PREFIX", help="the plots of rowpilot evaluate")
    p.add_argument("--range-test", action="store_true",
                   help="002's efficiency test on rendered views at 5-25 m (no images)")


def _range_test(args: argparse.Namespace) -> int:
    from pipeline.evaluation.measure_track import range_test

    intr, rows = range_test()
    if args.json:
        print(json.dumps({"intrinsics": intr.as_dict(), "rows": [r.__dict__ for r in rows]}))
        return 0
    d = intr.as_dict()
    print(f"calibrated on {d['views']} rendered views: fx {d['fx_px']:.1f} px (true 1400.0), "
          f"reprojection RMS {d['reprojection_rms_px']:.3f} px")
    print("| distance m | position error m | e_x % | e_y % | e_z % | planar eff. % | "
          "stereo eff. % | found |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r.distance_m:.0f} | {r.position_error_m:.4f} | {r.e_x_pct:.2f} | "
              f"{r.e_y_pct:.2f} | {r.e_z_pct:.3f} | {r.planar_pct:.2f} | {r.stereo_pct:.2f} | "
              f"{r.found}/{r.views} |")
    return 0


def run(args: argparse.Namespace) -> int:
    from pipeline.evaluation import evaluate as ev
    from pipeline.evaluation import measure_track as mt
    from pipeline.guidance.lines import LocalFrame

    if args.range_test:
        return _range_test(args)
    try:
        if not args.images or args.square_m is None:
            raise mt.MeasureError("give --images and --square-m (or --range-test)")
        board = mt.Board.parse(args.board, args.square_m)
        files = mt.list_images(Path(args.images))
        if args.intrinsics:
            intr = mt.Intrinsics.from_dict(json.loads(Path(args.intrinsics).read_text()))
        else:
            cal_files = mt.list_images(Path(args.calib_images)) if args.calib_images else files
            intr = mt.calibrate((mt.load(f) for f in cal_files), board)
        if args.save_intrinsics:
            Path(args.save_intrinsics).write_text(json.dumps(intr.as_dict(), indent=1))
        if not args.fps > 0:
            raise mt.MeasureError("--fps must be positive")
        m = mt.measure([(f.name, mt.load(f)) for f in files], board, intr, args.discard_blurred)
        used = m.used
        if len(used) < 2:
            raise mt.MeasureError(f"the board was usable in {len(used)} of {len(files)} frames")
        frame = None
        line = None
        board_e = board_n = 0.0
        heading = args.board_heading_deg
        if args.line:
            alat, alon, blat, blon = ev.parse_line(args.line, "--line")
            frame = LocalFrame(alat, alon, "utm")  # 002 works in UTM, at point A
            bx, by = frame.to_local(blat, blon)
            line = ev.Line.through(0.0, 0.0, bx, by)
            if heading is None:
                heading = math.degrees(math.atan2(bx, by)) % 360
            if args.board_at:
                la, lo = (float(v) for v in args.board_at.split(","))
                board_e, board_n = frame.to_local(la, lo)
        if heading is None:
            heading = 90.0  # no line: the board's x axis east
        pts = [mt.to_ground(f.camera_in_board, heading, board_e, board_n)  # type: ignore[arg-type]
               for f in used]
        rows = [(f.index / args.fps, x, y) for f, (x, y) in zip(used, pts, strict=True)]
        track = ev.track_from_rows("xy", rows, frame, source=str(args.images))
    except (mt.MeasureError, ev.EvaluateError, OSError, ValueError) as exc:
        print(f"measure-track: {exc}", file=sys.stderr)
        return 1
    dropped: dict[str, int] = {}
    for f in m.frames:
        if f.discarded:
            dropped[f.discarded] = dropped.get(f.discarded, 0) + 1
    summary = {"frames": len(files), "used": len(used), "discarded": dropped,
               "intrinsics": intr.as_dict()}
    result: dict[str, Any] = {"measurement": summary,
                              "track": [{"t_s": t, "x_m": x, "y_m": y} for t, x, y in rows]}
    if line is not None:
        e = ev.evaluate(track, line, min_pass_m=2.0)
        result["evaluation"] = e.as_dict()
    if args.json:
        print(json.dumps(result))
    else:
        d = intr.as_dict()
        print(f"camera: fx {d['fx_px']:.1f} fy {d['fy_px']:.1f} px, k1 {d['k1']:.4f} "
              f"k2 {d['k2']:.4f}, reprojection RMS {d['reprojection_rms_px']:.3f} px over "
              f"{d['views']} views")
        print(f"frames: {len(used)} of {len(files)} used; discarded: "
              + (", ".join(f"{k} {v}" for k, v in dropped.items()) or "none"))
        if line is not None:
            print(ev.table(e, str(args.images)))
        else:
            print("track (board frame on the ground, m): "
                  f"{rows[0][1]:.3f},{rows[0][2]:.3f} -> {rows[-1][1]:.3f},{rows[-1][2]:.3f}; "
                  "give --line for the cross-track table")
    if args.png and line is not None:
        for p in ev.plot(e, track, line, Path(args.png)):
            print(f"wrote {p}", file=sys.stderr)
    return 0
