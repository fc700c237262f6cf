"""Reconstruction: capture directory (or loaded Capture) + calibration -> textured surface and a report.

`reconstruct` chains the plain stages, timing each: `read_capture` ->
`decode` -> `triangulate` -> `RangeGrid.to_surface`. Where the capture holds
ground truth (simulated rigs) the report also measures the error against it:

- ``median_error_mm``, ``rms_error_mm``, ``p95_error_mm``: distance between
  the measured and the true point of each pixel that is valid and sees the
  object (both lie on the pixel's ray, so this is the error along the ray);
- ``bias_mm``: mean signed error along the camera ray (measured range minus
  true range, positive = measured too far);
- ``object_valid_fraction``: valid pixels among those that see the object and
  are lit by the projector (white - black above the decoder's shadow threshold).

Every report has ``lit_valid_fraction``: valid pixels among the lit ones.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from facescan.acquisition.capture import Capture, check_calibration, read_capture
from facescan.acquisition.decoding import Decoded, decode
from facescan.geometry.surface import RangeGrid, Surface
from facescan.acquisition.triangulation import triangulate
from facescan.calibration.formats import load_any_calibration
from facescan.calibration.model import RigCalibration
from facescan.errors import FacescanError

# Fewer valid pixels than this fraction of the image: nothing worth meshing was scanned.
MIN_VALID_FRACTION = 1e-3


def ground_truth_errors(grid: RangeGrid, ground_truth: dict, *, lit: np.ndarray | None = None) -> dict:
    """Error statistics of `grid` against `ground_truth` ('points' (H, W, 3) mm, 'mask' (H, W) bool).

    Returns a dict with median_error_mm, rms_error_mm, p95_error_mm, bias_mm,
    max_error_mm, n_compared and object_valid_fraction (NaN statistics if no
    pixel can be compared).
    """
    truth = np.asarray(ground_truth["points"], dtype=np.float64)
    mask = np.asarray(ground_truth["mask"], dtype=bool) & np.isfinite(truth).all(axis=2)
    if truth.shape != grid.points.shape:
        raise FacescanError(f"ground truth points have shape {truth.shape}, the range grid {grid.points.shape}")
    both = mask & grid.valid
    measured, true = grid.points[both], truth[both]
    out = {"n_compared": int(both.sum())}
    seen = mask if lit is None else mask & lit
    out["object_valid_fraction"] = float((grid.valid & seen).sum() / max(int(seen.sum()), 1))
    if not both.any():
        out.update(median_error_mm=float("nan"), rms_error_mm=float("nan"), p95_error_mm=float("nan"),
                   bias_mm=float("nan"), max_error_mm=float("nan"))
        return out
    error = np.linalg.norm(measured - true, axis=1)
    signed = np.linalg.norm(measured, axis=1) - np.linalg.norm(true, axis=1)
    out.update(median_error_mm=float(np.median(error)), rms_error_mm=float(np.sqrt(np.mean(error ** 2))),
               p95_error_mm=float(np.percentile(error, 95)), bias_mm=float(np.mean(signed)),
               max_error_mm=float(error.max()))
    return out


def _resolve_calibration(calib, capture: Capture) -> RigCalibration:
    if calib is None:
        if capture.calibration is None:
            raise FacescanError(f"{capture.path or 'the capture'} holds no calibration.yaml: give one with --calib "
                                "(make it with `facescan calibrate`)")
        calib = capture.calibration
    elif not isinstance(calib, RigCalibration):
        # Any known layout (facescan, SLStudio, OpenCV stereo); sizes the file lacks come from the capture.
        calib = load_any_calibration(calib, camera_size=capture.camera_size,
                                     projector_size=capture.spec.projector_size)
    W, H = capture.camera_size
    check_calibration(calib, W, H, capture.spec)
    return calib


def reconstruct(capture: str | Path | Capture, calib: RigCalibration | str | Path | None = None, *,
                patterns=None, method: str = "column", decode_options: dict | None = None,
                max_edge_mm: float | None = None, rays: np.ndarray | None = None,
                frames=None) -> tuple[Surface, dict]:
    """Scan to surface.

    Parameters
    ----------
    capture : path or Capture
        A capture directory (see `facescan.acquisition.capture`) or one already loaded.
    calib : RigCalibration, path or None
        Rig calibration; default the capture's own calibration.yaml.
    patterns : str or PatternSpec, optional
        Pattern set of a folder without capture.json (e.g. 'opencv-graycode:1024x768').
    method : {'column', 'ray-ray'}
        Triangulation method.
    decode_options : dict, optional
        Keyword options for `decode` (thresholds).
    max_edge_mm : float, optional
        Longest mesh edge kept (default: RangeGrid.to_surface's depth-jump rule).
    rays : (H, W, 3) float64, optional
        Precomputed `camera_rays(calib)`.
    frames : list of str or glob, optional
        Frame files of a folder without capture.json (`read_capture`).

    Returns
    -------
    surface : Surface
        Camera-frame mesh in mm with per-vertex albedo from the decoded texture.
    report : dict
        valid_fraction, n_vertices, n_faces, seconds (decode + triangulate + mesh), timings per
        stage, decoder rejection counts, and the ground-truth errors when available.
    """
    timings = {}
    t0 = time.perf_counter()
    if not isinstance(capture, Capture):
        capture = read_capture(capture, patterns=patterns, frames=frames)
        timings["read"] = time.perf_counter() - t0
    calib = _resolve_calibration(calib, capture)
    t = time.perf_counter()
    decoded: Decoded = decode(capture.frames, capture.spec, **(decode_options or {}))
    timings["decode"] = time.perf_counter() - t
    t = time.perf_counter()
    grid = triangulate(decoded, calib, method=method, rays=rays)
    timings["triangulate"] = time.perf_counter() - t
    if grid.valid_fraction < MIN_VALID_FRACTION:
        counts = decoded.diagnostics["counts"]
        worst = max(counts, key=counts.get)
        raise FacescanError(
            f"{capture.path or 'capture'}: only {grid.valid.sum()} of {grid.valid.size} pixels decoded and "
            f"triangulated (most rejections: {worst}, {counts[worst]} pixels): is anything in front of the scanner, "
            "is it lit, and does the calibration belong to this rig?")
    t = time.perf_counter()
    surface = grid.to_surface(max_edge_mm=max_edge_mm)
    timings["mesh"] = time.perf_counter() - t
    seconds = timings["decode"] + timings["triangulate"] + timings["mesh"]
    lit_pixels = decoded.diagnostics["reason"] & 1 == 0
    report = {
        "capture": str(capture.path) if capture.path else None,
        "patterns": capture.spec.name or None,
        "camera": list(capture.camera_size),
        "method": method,
        "valid_fraction": grid.valid_fraction,
        "n_vertices": surface.n_vertices,
        "n_faces": surface.n_faces,
        "seconds": seconds,
        "timings": timings,
        "rejected": decoded.diagnostics["counts"],
        "noise_sigma": decoded.diagnostics["noise_sigma"],
        "lit_valid_fraction": float(grid.valid.sum() / max(int(lit_pixels.sum()), 1)),
    }
    if capture.ground_truth is not None:
        lit = decoded.diagnostics["reason"] & 1 == 0
        report.update(ground_truth_errors(grid, capture.ground_truth, lit=lit))
    surface.meta.update(source="coded-light", capture=report["capture"], patterns=report["patterns"],
                        triangulation=method)
    return surface, report
