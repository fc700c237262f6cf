"""Calibrate a rig from captures of a board: decode each view, locate its corners, solve, check the geometry.

The solver (`facescan.calibration.calibrate.calibrate_rig`) works on corner
correspondences alone; this module is where captures become those
correspondences, because only the acquisition floor can decode a capture:

1. `observe_capture`: read a capture directory, decode it, find the board in
   the white frame and each corner's projector position by local homographies.
   A view that cannot be used raises `ViewRejected` with the reason.
2. `calibrate_rig` (calibration floor): intrinsics, distortion, stereo pose.
3. `board_geometry`: the board corners triangulated with the result, their
   spacing and planarity: the check that the calibration measures the world
   right, not only that it fits its own data.

`run_calibration` strings them together for the command line and writes the
`RigCalibration` YAML atomically (nothing is overwritten when anything fails).
"""

from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

import numpy as np

from facescan.acquisition.capture import read_capture
from facescan.acquisition.decoding import REASON_CONTRAST, REASON_RANGE, REASON_SHADOW, decode
from facescan.acquisition.triangulation import camera_rays, intersect_rays
from facescan.calibration.boards import BoardNotFoundError, BoardSpec, detect_board, neighbour_pairs
from facescan.calibration.calibrate import (AUTO_MODEL, MAX_OUT_OF_RANGE, MIN_CORNER_FRACTION, MIN_CORNERS,
                                            MIN_VIEWS, CalibrationResult, ViewObservation, ViewRejected, ViewReport,
                                            _model_flags, _too_few, calibrate_rig, plot_residuals)
from facescan.calibration.model import RigCalibration, save_calibration
from facescan.calibration.projector import HALF_WINDOW_PX, projector_corners
from facescan.errors import FacescanError


def observe_capture(capture_dir: str | Path, board: BoardSpec, *, patterns=None,
                    projector_size: tuple[int, int] | None = None, half_window: int = HALF_WINDOW_PX,
                    decode_options: dict | None = None) -> ViewObservation:
    """Decode one capture of the board and locate its corners in camera and projector.

    Parameters
    ----------
    capture_dir : path
        A facescan capture directory, or an OpenCV Gray-code folder (with `patterns`).
    board : BoardSpec
    patterns : str, PatternSpec or None
        The pattern set for folders without capture.json, e.g. 'opencv-graycode:1024x768'.
    projector_size : (int, int) or None
        Expected (width, height); must match the pattern set and the decoded codes.
    half_window : int
        Homography window half-size around each corner, camera px.
    decode_options : dict or None
        Keyword options for `facescan.acquisition.decoding.decode`.

    Raises
    ------
    ViewRejected
        The board is not found or too few corners decode (a per-view problem).
    FacescanError
        The capture is unreadable or does not match the projector (a problem with the input as a whole).
    """
    capture_dir = Path(capture_dir)
    name = capture_dir.name
    capture = read_capture(capture_dir, patterns=patterns)
    spec = capture.spec
    if projector_size is not None and tuple(projector_size) != spec.projector_size:
        raise FacescanError(f"{capture_dir}: --projector is {projector_size[0]}x{projector_size[1]} but the capture's "
                            f"pattern set is for a {spec.projector_width}x{spec.projector_height} projector: give the "
                            "projector's real size (and the matching --patterns)")
    if not spec.rows:
        raise FacescanError(f"{capture_dir}: the pattern set codes projector columns only; projector calibration "
                            "needs rows too: capture the board with a pattern set that codes rows")
    decoded = decode(capture.frames, spec, **(decode_options or {}))
    camera_size = capture.camera_size
    # The white frame, or for codes without one (phase only) the phase mean: the board under even light either way.
    frames_white = decoded.texture
    del capture  # the frame stack is large (the texture and the decoded maps are all that is kept)
    # Among pixels whose code was read cleanly (lit, every Gray bit distinct), those outside the projector.
    reason = decoded.diagnostics["reason"]
    clean = (reason & (REASON_SHADOW | REASON_CONTRAST)) == 0
    n_clean = int(np.count_nonzero(clean))
    out_of_range = int(np.count_nonzero(clean & ((reason & REASON_RANGE) != 0)))
    if n_clean and out_of_range > MAX_OUT_OF_RANGE * n_clean:
        raise FacescanError(
            f"{capture_dir}: {out_of_range / n_clean:.0%} of the cleanly decoded pixels have projector codes outside "
            f"{spec.projector_width}x{spec.projector_height}: the projector (and its pattern set) is larger than "
            "--projector / --patterns say; give its real size")
    try:
        detection = detect_board(frames_white, board)
    except BoardNotFoundError as error:
        raise ViewRejected(f"{name}: board not found ({error})") from None
    corners = projector_corners(decoded.proj_x, decoded.proj_y, decoded.valid, detection.image_points,
                                half_window=half_window)
    n_ok = int(corners.ok.sum())
    if n_ok < max(MIN_CORNERS, int(np.ceil(MIN_CORNER_FRACTION * detection.n))):
        examples = sorted({r for r in corners.reason if r})[:2]
        raise ViewRejected(f"{name}: too few decoded corners ({n_ok} of {detection.n} have projector coordinates; "
                           f"e.g. {'; '.join(examples) or 'none decoded'}): the board was not lit by the patterns "
                           "or was out of the projector's view")
    return ViewObservation(name, detection, corners, camera_size, spec.projector_size)


def triangulate_corners(calib: RigCalibration, camera_points: np.ndarray, projector_points: np.ndarray) -> np.ndarray:
    """3-D corners from their camera and projector pixels: midpoint of the camera and projector rays.

    Parameters
    ----------
    calib : RigCalibration
    camera_points : (n, 2) float64, camera px
    projector_points : (n, 2) float64, projector px

    Returns
    -------
    (n, 3) float64, mm, camera frame
    """
    rays = camera_rays(calib, np.asarray(camera_points, np.float64).reshape(-1, 2))
    return intersect_rays(rays, np.asarray(projector_points, np.float64).reshape(-1, 2), calib)


def plane_rms(points: np.ndarray) -> float:
    """RMS distance of points (n, 3) mm from their least-squares plane, mm."""
    centred = points - points.mean(axis=0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][2]
    return float(np.sqrt(np.mean((centred @ normal) ** 2)))


def board_geometry(calib: RigCalibration, observation: ViewObservation, square_mm: float, *,
                   keep: np.ndarray | None = None) -> dict:
    """Triangulated board corners of one view: neighbour spacing, planarity and distance.

    Parameters
    ----------
    calib : RigCalibration
    observation : ViewObservation
    square_mm : float
        The board's true square size.
    keep : (n,) bool or None
        Corners to use (default: every decoded corner).

    Returns
    -------
    dict with spacing_mean_mm, spacing_min_mm, spacing_max_mm, spacing_error_pct (mean vs true),
    planarity_rms_mm, distance_mm (mean camera distance), n_corners, n_pairs.
    """
    ok = observation.projector.ok if keep is None else (np.asarray(keep, bool) & observation.projector.ok)
    det = observation.detection.subset(ok)
    points = triangulate_corners(calib, det.image_points, observation.projector.points[ok])
    pairs = neighbour_pairs(det, square_mm)
    spacing = np.linalg.norm(points[pairs[:, 0]] - points[pairs[:, 1]], axis=1)
    return {"n_corners": int(ok.sum()), "n_pairs": int(len(pairs)),
            "spacing_mean_mm": float(spacing.mean()), "spacing_min_mm": float(spacing.min()),
            "spacing_max_mm": float(spacing.max()),
            "spacing_error_pct": float(100.0 * (spacing.mean() - square_mm) / square_mm),
            "planarity_rms_mm": plane_rms(points), "distance_mm": float(np.linalg.norm(points, axis=1).mean())}


def geometry_report(result: CalibrationResult, square_mm: float) -> list:
    """`board_geometry` of every used view, over its kept corners and over all decoded corners."""
    out = []
    reports = {r.name: r for r in result.views if r.used}
    for obs in result.observations:
        kept = board_geometry(result.calibration, obs, square_mm, keep=reports[obs.name].kept)
        every = board_geometry(result.calibration, obs, square_mm)
        kept["name"] = obs.name
        kept["planarity_rms_all_corners_mm"] = every["planarity_rms_mm"]
        kept["spacing_error_all_corners_pct"] = every["spacing_error_pct"]
        out.append(kept)
    return out


def run_calibration(capture_dirs: list, board: BoardSpec, *, projector_size: tuple[int, int] | None = None,
                    patterns=None, out: str | Path | None = None, plots: str | Path | None = None,
                    camera_model: str = AUTO_MODEL, projector_model: str = AUTO_MODEL, refine: bool = True,
                    min_views: int = MIN_VIEWS, half_window: int = HALF_WINDOW_PX, progress: bool = False
                    ) -> CalibrationResult:
    """Observe every capture, calibrate, check the board geometry, then write the file and plots.

    Nothing is written unless calibration succeeds; the YAML is written to a
    temporary file and renamed over `out`.

    Returns
    -------
    CalibrationResult with summary['board_geometry'] (per view) added.
    """
    for model in (camera_model, projector_model):
        if model != AUTO_MODEL:
            _model_flags(model)   # refuse a bad name before the slow decoding
    if not capture_dirs:
        raise _too_few(0, min_views, [])
    observations, rejected = [], []
    iterator = capture_dirs
    if progress:
        from tqdm import tqdm
        iterator = tqdm(capture_dirs, desc="decoding views", unit="view")
    for d in iterator:
        try:
            observations.append(observe_capture(d, board, patterns=patterns, projector_size=projector_size,
                                                half_window=half_window))
        except ViewRejected as error:
            rejected.append(ViewReport(Path(d).name, False, str(error)))
    result = calibrate_rig(observations, camera_model=camera_model, projector_model=projector_model,
                           refine=refine, min_views=min_views, rejected=rejected)
    result.summary["board"] = board.to_text()
    result.summary["board_geometry"] = geometry_report(result, board.square_mm)
    result.calibration.meta["board"] = board.to_text()
    if out is not None:
        save_calibration(result.calibration, out)
        result.summary["out"] = str(out)
    if plots is not None:
        result.summary["residuals_png"] = str(plot_residuals(result, Path(plots) / "residuals.png"))
        summary_path = Path(plots) / "calibration_summary.json"
        fd, tmp = tempfile.mkstemp(dir=summary_path.parent, prefix=".summary-", suffix=".json")
        with os.fdopen(fd, "w") as f:
            json.dump(result.summary, f, indent=1)
        os.replace(tmp, summary_path)
    return result
