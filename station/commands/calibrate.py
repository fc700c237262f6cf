"""The `facescan calibrate` command: board captures in, a rig calibration file (and a JSON summary) out."""

from __future__ import annotations

import json

from facescan.station.commands.arguments import parse_size


def register(tree):
    """Add `facescan calibrate`."""
    from facescan.calibration.calibrate import (AUTO_CANDIDATES, AUTO_FEW_VIEWS_MODEL, AUTO_FEW_VIEWS_PROJECTOR_MODEL,
                                       AUTO_FULL_VIEWS, AUTO_MODEL, DISTORTION_MODELS, MIN_VIEWS)
    from facescan.calibration.projector import HALF_WINDOW_PX

    p = tree.add("calibrate", help="calibrate camera, projector and their pose from board captures under "
                                   "structured light (Moreno & Taubin local homographies)")
    p.add_argument("captures", nargs="+", metavar="CAPTURE_DIR",
                   help="capture directories, one per board pose (facescan captures or OpenCV Gray-code folders)")
    p.add_argument("--board", required=True,
                   help="board geometry: chessboard:ROWSxCOLS:SQUARE_MM (inner corners), "
                        "charuco:ROWSxCOLS:SQUARE_MM:MARKER_MM[:DICT] (squares), or a circle grid "
                        "circles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM] / acircles:ROWSxCOLS:SPACING_MM[:DIAMETER_MM] "
                        "(OpenCV's symmetric / asymmetric grids)")
    p.add_argument("--projector", required=True, metavar="WxH", help="projector resolution, e.g. 1024x768")
    p.add_argument("--patterns", default=None,
                   help="pattern set of folders without capture.json, any preset (phase-only included), e.g. "
                        "opencv-graycode:1024x768 or slstudio-calibration:1824x1140")
    p.add_argument("--out", required=True, help="calibration file to write (OpenCV FileStorage YAML)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.add_argument("--plots", default=None, metavar="DIR", help="write residuals.png and the summary JSON here")
    models = ", ".join(DISTORTION_MODELS)
    p.add_argument("--camera-model", default=AUTO_MODEL,
                   help=f"camera distortion terms: {models}, optionally ':centre' to fix the principal point at "
                        f"the image centre; default {AUTO_MODEL}: {AUTO_FEW_VIEWS_MODEL} with fewer than "
                        f"{AUTO_FULL_VIEWS} views, else {' or '.join(AUTO_CANDIDATES)} (k3 = 0), whichever the "
                        "corners support (Bayesian information criterion)")
    p.add_argument("--projector-model", default=AUTO_MODEL,
                   help=f"projector distortion terms, as --camera-model (default {AUTO_MODEL}: "
                        f"{AUTO_FEW_VIEWS_PROJECTOR_MODEL} with fewer than {AUTO_FULL_VIEWS} views, else chosen "
                        "as the camera's)")
    p.add_argument("--no-refine", action="store_true",
                   help="keep each device's own intrinsics (skip the joint refinement)")
    p.add_argument("--min-views", type=int, default=MIN_VIEWS, help=f"fewest usable views (default {MIN_VIEWS})")
    p.add_argument("--window", type=int, default=HALF_WINDOW_PX,
                   help=f"half-size of the homography window around each corner, camera px (default {HALF_WINDOW_PX})")
    p.set_defaults(func=_calibrate)


def _calibrate(args) -> int:
    from facescan.calibration.boards import parse_board
    from facescan.acquisition.rig_calibration import run_calibration

    board = parse_board(args.board)
    projector = parse_size(args.projector, "--projector")
    result = run_calibration(args.captures, board, projector_size=projector, patterns=args.patterns, out=args.out,
                             plots=args.plots, camera_model=args.camera_model, projector_model=args.projector_model,
                             refine=not args.no_refine, min_views=args.min_views, half_window=args.window,
                             progress=not args.json)
    s = result.summary
    if args.json:
        print(json.dumps(s, indent=1))
        return 0
    c = result.calibration
    print(f"wrote {args.out}: {s['views_used']} views used, {s['views_rejected']} rejected")
    print(f"  camera    RMS {s['camera_rms_px']:.3f} px  fx {c.camera_matrix[0, 0]:.1f} fy {c.camera_matrix[1, 1]:.1f} "
          f"cx {c.camera_matrix[0, 2]:.1f} cy {c.camera_matrix[1, 2]:.1f}")
    print(f"  projector RMS {s['projector_rms_px']:.3f} px  fx {c.projector_matrix[0, 0]:.1f} "
          f"fy {c.projector_matrix[1, 1]:.1f} cx {c.projector_matrix[0, 2]:.1f} cy {c.projector_matrix[1, 2]:.1f}")
    print(f"  stereo    RMS {s['stereo_rms_px']:.3f} px  baseline {c.baseline_mm:.1f} mm")
    for g in s["board_geometry"]:
        print(f"  {g['name']}: distance {g['distance_mm']:.0f} mm, spacing {g['spacing_mean_mm']:.3f} mm "
              f"({g['spacing_error_pct']:+.2f} %), planarity {g['planarity_rms_mm']:.3f} mm RMS")
    for v in s["views"]:
        if not v["used"]:
            print(f"  rejected: {v['reason']}")
    if "residuals_png" in s:
        print(f"  residuals: {s['residuals_png']}")
    return 0
