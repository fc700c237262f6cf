"""Board corners in projector pixels, from the decoded structured light around each camera corner.

The projector cannot see the board, but every camera pixel on it carries the
projector coordinate it was lit by (the decoded Gray code, refined by phase
when captured). Near a corner the board is a plane, so camera pixels map to
projector pixels by a homography; fitting one homography per corner to the
decoded pixels in a small window, robustly, and applying it to the camera
corner gives the corner's projector position to a fraction of a projector
pixel even from a Gray code that resolves whole pixels only (Moreno & Taubin,
"Simple, accurate, and robust projector-camera calibration", 3DIMPVT 2012).

Conventions: camera and projector pixel centres at integer coordinates (OpenCV).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from facescan.errors import FacescanError

# Defaults, in one place. The window half-size suits boards whose squares span
# 40-150 camera px: large enough to average many decoded pixels, small enough
# that the board is locally flat and lens distortion locally negligible.
HALF_WINDOW_PX = 30
RANSAC_PX = 1.5          # projector px; Gray-code quantization alone is +-0.5 px
MIN_PIXELS = 60          # decoded camera pixels a corner's homography needs


@dataclass
class ProjectorCorners:
    """Corner positions in the projector image, one per camera corner.

    Attributes
    ----------
    points : (n, 2) float64, projector px
        NaN where `ok` is False.
    ok : (n,) bool
        The corner's homography was fitted and trusted.
    n_pixels : (n,) int64
        Decoded camera pixels used (homography inliers).
    fit_rms : (n,) float64, projector px
        RMS of the inliers about the homography (about 0.4 px for a pure
        pixel-step Gray code: its quantization).
    reason : list[str]
        Why a corner was dropped ('' when ok).
    """

    points: np.ndarray
    ok: np.ndarray
    n_pixels: np.ndarray
    fit_rms: np.ndarray
    reason: list


def window_samples(proj_x: np.ndarray, proj_y: np.ndarray, valid: np.ndarray, centres: np.ndarray,
                   half: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Decoded pixels in a square window around each centre, gathered without a per-pixel loop.

    Parameters
    ----------
    proj_x, proj_y : (H, W) float, projector px
    valid : (H, W) bool
    centres : (n, 2) float, camera px
    half : int
        Window half-size, px (the window is (2 half + 1)^2 pixels).

    Returns
    -------
    camera : (n, m, 2) float64, camera px of each window pixel
    projector : (n, m, 2) float64, its decoded projector px
    usable : (n, m) bool, inside the image, valid and finite
    """
    H, W = valid.shape
    offsets = np.arange(-half, half + 1)
    oy, ox = np.meshgrid(offsets, offsets, indexing="ij")
    base = np.rint(np.asarray(centres, np.float64)).astype(np.int64)
    xs = base[:, 0, None] + ox.reshape(1, -1)
    ys = base[:, 1, None] + oy.reshape(1, -1)
    inside = (xs >= 0) & (xs < W) & (ys >= 0) & (ys < H)
    xc, yc = np.clip(xs, 0, W - 1), np.clip(ys, 0, H - 1)
    px = proj_x[yc, xc].astype(np.float64)
    py = proj_y[yc, xc].astype(np.float64)
    usable = inside & valid[yc, xc] & np.isfinite(px) & np.isfinite(py)
    camera = np.stack([xs, ys], axis=2).astype(np.float64)
    return camera, np.stack([px, py], axis=2), usable


def _surrounds(offsets: np.ndarray, minimum: int) -> bool:
    """Whether samples (offsets from the corner, (m, 2)) lie on both sides of it along some diagonal.

    A chessboard decodes well on its white squares only, which touch a corner in
    two opposite quadrants; samples there bracket the corner so the homography
    interpolates rather than extrapolates.
    """
    right, left = offsets[:, 0] > 0, offsets[:, 0] < 0
    down, up = offsets[:, 1] > 0, offsets[:, 1] < 0
    q = [np.count_nonzero(right & down), np.count_nonzero(left & up),
         np.count_nonzero(left & down), np.count_nonzero(right & up)]
    return (min(q[0], q[1]) >= minimum) or (min(q[2], q[3]) >= minimum)


def projector_corners(proj_x: np.ndarray, proj_y: np.ndarray, valid: np.ndarray, camera_points: np.ndarray, *,
                      half_window: int = HALF_WINDOW_PX, ransac_px: float = RANSAC_PX,
                      min_pixels: int = MIN_PIXELS) -> ProjectorCorners:
    """Each camera corner's projector position by a robust local homography (Moreno & Taubin 2012).

    Parameters
    ----------
    proj_x, proj_y : (H, W) float32, projector px
        Decoded projector coordinates at every camera pixel.
    valid : (H, W) bool
        Pixels whose code was decoded reliably.
    camera_points : (n, 2) float64, camera px
        Sub-pixel board corners in the camera image.
    half_window : int
        Window half-size around each corner, camera px.
    ransac_px : float
        RANSAC inlier threshold, projector px.
    min_pixels : int
        Fewest inlier pixels for a corner to count.

    Returns
    -------
    ProjectorCorners
    """
    proj_x, proj_y, valid = np.asarray(proj_x), np.asarray(proj_y), np.asarray(valid, bool)
    if proj_x.shape != valid.shape or proj_y.shape != valid.shape or valid.ndim != 2:
        raise FacescanError(f"decoded maps must share one (H, W) shape, got {proj_x.shape}, {proj_y.shape}, "
                            f"{valid.shape}")
    camera_points = np.asarray(camera_points, np.float64).reshape(-1, 2)
    n = len(camera_points)
    points = np.full((n, 2), np.nan)
    ok = np.zeros(n, bool)
    n_pixels = np.zeros(n, np.int64)
    fit_rms = np.full(n, np.nan)
    reason = [""] * n
    camera, projector, usable = window_samples(proj_x, proj_y, valid, camera_points, int(half_window))
    # One small robust fit per corner (tens per view): the loop is over corners, never over pixels.
    for i in range(n):
        src, dst = camera[i][usable[i]], projector[i][usable[i]]
        if len(src) < min_pixels:
            reason[i] = f"{len(src)} decoded pixels around the corner (need {min_pixels})"
            continue
        # Work relative to the corner so the homography is well conditioned and H(0) is the answer.
        local = src - camera_points[i]
        H, inliers = cv2.findHomography(local, dst, cv2.RANSAC, ransac_px, maxIters=500, confidence=0.999)
        if H is None:
            reason[i] = "no homography fits the decoded pixels"
            continue
        keep = inliers.ravel().astype(bool)
        if np.count_nonzero(keep) < min_pixels or not _surrounds(local[keep], min_pixels // 8):
            reason[i] = (f"{np.count_nonzero(keep)} of {len(src)} decoded pixels agree on a homography and do not "
                         "surround the corner")
            continue
        H, _ = cv2.findHomography(local[keep], dst[keep], 0)
        if H is None or abs(H[2, 2]) < 1e-12:
            reason[i] = "degenerate homography"
            continue
        mapped = cv2.perspectiveTransform(local[keep].reshape(-1, 1, 2), H).reshape(-1, 2)
        points[i] = H[:2, 2] / H[2, 2]
        ok[i] = True
        n_pixels[i] = np.count_nonzero(keep)
        fit_rms[i] = float(np.sqrt(np.mean(np.sum((mapped - dst[keep]) ** 2, axis=1))))
    return ProjectorCorners(points, ok, n_pixels, fit_rms, reason)
