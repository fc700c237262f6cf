"""Triangulation: decoded projector coordinates + rig calibration -> points in mm in the camera frame.

Conventions are those of `calibration.model.RigCalibration` (OpenCV):
``X_projector = R @ X_camera + T`` in mm, pixel centres at integers, OpenCV
distortion models on both sides. Two methods:

'column' (default)
    The camera ray of each pixel meets the surface of its projector column.
    With projector lens distortion a column is not a plane, so the depth along
    the ray is found by Newton's method on "the point's distorted projector
    column equals the decoded column", started from the undistorted column's
    plane at the decoded row (or the principal row). With a horizontal
    baseline the row carries almost no depth and only adds its noise, so it is
    used as a starting point and nothing else.
'ray-ray'
    Least squares between the camera ray and the projector ray through the
    decoded (column, row): the midpoint of their closest approach. Needs rows.

Both are vectorized: per-pixel kernels compiled with numba (parallel, cached).
Lens undistortion inverts OpenCV's model (k1 k2 p1 p2 k3 k4 k5 k6 s1..s4) by
Newton's method to ~1e-15 in normalized coordinates, where cv2.undistortPoints
by default stops after 5 fixed-point steps; so the known-answer tests recover
points to 1e-6 mm even with distortion.
"""

from __future__ import annotations

import numba
import numpy as np

from acquisition.decoding import Decoded
from acquisition.surface import RangeGrid
from calibration.model import RigCalibration
from facescan.errors import FacescanError



def _padded_dist(dist: np.ndarray) -> np.ndarray:
    """OpenCV coefficients as a (12,) vector (k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4), zeros for absent terms."""
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    if dist.size == 14 and np.any(dist[12:]):
        raise FacescanError("the calibration uses OpenCV's tilted-sensor distortion terms (tau_x, tau_y), which "
                            "facescan's triangulation does not model: recalibrate without CALIB_TILTED_MODEL")
    out = np.zeros(12)
    out[:min(dist.size, 12)] = dist[:12]
    return out


@numba.njit(cache=True, inline="always")
def _distort(x, y, d):
    """OpenCV's distortion of normalized coordinates (x, y) -> (xd, yd), d = `_padded_dist`."""
    r2 = x * x + y * y
    r4 = r2 * r2
    radial = (1.0 + d[0] * r2 + d[1] * r4 + d[4] * r4 * r2) / (1.0 + d[5] * r2 + d[6] * r4 + d[7] * r4 * r2)
    xd = x * radial + 2.0 * d[2] * x * y + d[3] * (r2 + 2.0 * x * x) + d[8] * r2 + d[9] * r4
    yd = y * radial + d[2] * (r2 + 2.0 * y * y) + 2.0 * d[3] * x * y + d[10] * r2 + d[11] * r4
    return xd, yd


@numba.njit(cache=True, inline="always")
def _undistort_one(xd, yd, d):
    """Invert `_distort` by Newton's method with a finite-difference Jacobian (converges to ~1e-15)."""
    x, y = xd, yd
    h = 1e-7
    for _ in range(30):
        fx, fy = _distort(x, y, d)
        ex, ey = fx - xd, fy - yd
        if abs(ex) < 1e-15 and abs(ey) < 1e-15:
            break
        ax, ay = _distort(x + h, y, d)
        bx, by = _distort(x, y + h, d)
        j11, j21 = (ax - fx) / h, (ay - fy) / h
        j12, j22 = (bx - fx) / h, (by - fy) / h
        det = j11 * j22 - j12 * j21
        if det == 0.0:
            break
        x -= (j22 * ex - j12 * ey) / det
        y -= (j11 * ey - j21 * ex) / det
    return x, y


@numba.njit(cache=True, parallel=True)
def _normalize_kernel(pixels, Kinv, d, out):
    for i in numba.prange(pixels.shape[0]):
        u, v = pixels[i, 0], pixels[i, 1]
        w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
        xd = (Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w
        yd = (Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]) / w
        out[i, 0], out[i, 1] = _undistort_one(xd, yd, d)


@numba.njit(cache=True, parallel=True)
def _column_kernel(rays, px, py, R, T, K, Kinv, d, out):
    """t along each ray such that the point projects (with distortion) onto projector column px."""
    for i in numba.prange(rays.shape[0]):
        r0, r1, r2 = rays[i, 0], rays[i, 1], rays[i, 2]
        a0 = R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2
        a1 = R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2
        a2 = R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2
        # Start: the plane of the undistorted column at the hinted row.
        u, v = px[i], py[i]
        w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
        xn, _ = _undistort_one((Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w,
                               (Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]) / w, d)
        denom = a0 - xn * a2
        if abs(denom) < 1e-12:
            out[i] = np.nan
            continue
        t = -(T[0] - xn * T[2]) / denom
        # Newton on t: the distorted projected column must equal px exactly.
        for _ in range(20):
            z = t * a2 + T[2]
            if z <= 0.0:
                t = np.nan
                break
            xd, yd = _distort((t * a0 + T[0]) / z, (t * a1 + T[1]) / z, d)
            g = K[0, 0] * xd + K[0, 1] * yd + K[0, 2] - u
            if abs(g) < 1e-10:
                break
            dt = 1e-6 * abs(t) + 1e-9
            z2 = (t + dt) * a2 + T[2]
            xd2, yd2 = _distort(((t + dt) * a0 + T[0]) / z2, ((t + dt) * a1 + T[1]) / z2, d)
            slope = (K[0, 0] * (xd2 - xd) + K[0, 1] * (yd2 - yd)) / dt
            if slope == 0.0:
                t = np.nan
                break
            t -= g / slope
        out[i] = t


def normalize_pixels(pixels: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Undistorted normalized image coordinates of pixels.

    Parameters
    ----------
    pixels : (n, 2) float64, px (x, y), pixel centres at integers
    K : (3, 3) float64 intrinsics; dist : (k,) OpenCV distortion (4, 5, 8, 12 or 14 without tilt)

    Returns
    -------
    (n, 2) float64: (X/Z, Y/Z) of the rays, inverting OpenCV's model to ~1e-15.
    """
    pixels = np.ascontiguousarray(pixels, dtype=np.float64).reshape(-1, 2)
    out = np.empty_like(pixels)
    if pixels.size:
        _normalize_kernel(pixels, np.linalg.inv(K), _padded_dist(dist), out)
    return out


def camera_rays(calib: RigCalibration, pixels: np.ndarray | None = None) -> np.ndarray:
    """Camera ray directions (x, y, 1) for `pixels` (n, 2) px, or for the whole image as (H, W, 3) float64."""
    if pixels is None:
        W, H = calib.camera_size
        yy, xx = np.mgrid[0:H, 0:W]
        n = normalize_pixels(np.stack([xx.ravel(), yy.ravel()], 1), calib.camera_matrix, calib.camera_dist)
        return np.concatenate([n, np.ones((len(n), 1))], 1).reshape(H, W, 3)
    n = normalize_pixels(pixels, calib.camera_matrix, calib.camera_dist)
    return np.concatenate([n, np.ones((len(n), 1))], 1)


def intersect_column(rays: np.ndarray, proj_x: np.ndarray, calib: RigCalibration,
                     proj_y_hint: np.ndarray | None = None) -> np.ndarray:
    """Points where camera rays meet the surfaces of projector columns.

    Parameters
    ----------
    rays : (n, 3) float64, camera-frame directions (through the camera centre)
    proj_x : (n,) float, projector column, px
    calib : RigCalibration
    proj_y_hint : (n,) float or None
        Starting guess of the projector row (the decoded row, if any); only the
        starting point of the iteration, the result does not depend on it.

    Returns
    -------
    (n, 3) float64 points, mm, camera frame (NaN where the ray is parallel to
    the column surface or meets it behind the camera or projector).
    """
    rays = np.ascontiguousarray(rays, dtype=np.float64).reshape(-1, 3)
    proj_x = np.ascontiguousarray(proj_x, dtype=np.float64).reshape(-1)
    Kp = calib.projector_matrix
    if proj_y_hint is None:
        py = np.full_like(proj_x, Kp[1, 2])
    else:
        py = np.asarray(proj_y_hint, dtype=np.float64).reshape(-1)
        py = np.ascontiguousarray(np.where(np.isfinite(py), py, Kp[1, 2]))
    t = np.empty(len(rays))
    if len(rays):
        _column_kernel(rays, proj_x, py, calib.R, calib.T, Kp, np.linalg.inv(Kp),
                       _padded_dist(calib.projector_dist), t)
    with np.errstate(invalid="ignore"):
        t[~(t > 0)] = np.nan
    return t[:, None] * rays


def intersect_rays(rays: np.ndarray, proj_xy: np.ndarray, calib: RigCalibration) -> np.ndarray:
    """Midpoints of closest approach between camera rays and projector rays through `proj_xy`.

    Parameters
    ----------
    rays : (n, 3) float64 camera-frame directions; proj_xy : (n, 2) projector pixels (column, row)

    Returns
    -------
    (n, 3) float64 points, mm, camera frame (NaN for parallel rays or points behind the camera).
    """
    rays = np.asarray(rays, dtype=np.float64).reshape(-1, 3)
    n = normalize_pixels(proj_xy, calib.projector_matrix, calib.projector_dist)
    d2 = np.concatenate([n, np.ones((len(n), 1))], 1) @ calib.R   # R^T applied to rows
    o2 = -calib.R.T @ calib.T                                      # projector centre in the camera frame
    d1 = rays
    w0 = -o2                                                       # o1 - o2 with o1 = 0
    a = np.einsum("ij,ij->i", d1, d1)
    b = np.einsum("ij,ij->i", d1, d2)
    c = np.einsum("ij,ij->i", d2, d2)
    d = d1 @ w0
    e = d2 @ w0
    denom = a * c - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (b * e - c * d) / denom
        t = (a * e - b * d) / denom
    points = 0.5 * (s[:, None] * d1 + o2 + t[:, None] * d2)
    with np.errstate(invalid="ignore"):
        bad = ~np.isfinite(s) | (s <= 0) | (np.abs(denom) < 1e-12 * a * c)
    points[bad] = np.nan
    return points


def triangulate(decoded: Decoded, calib: RigCalibration, *, method: str = "column",
                rays: np.ndarray | None = None, min_depth_mm: float = 1.0,
                max_depth_mm: float | None = None) -> RangeGrid:
    """Range grid from decoded projector coordinates.

    Parameters
    ----------
    decoded : Decoded
        From `acquisition.decoding.decode`, camera-sized.
    calib : RigCalibration
        Must be for this camera size and the spec's projector size.
    method : {'column', 'ray-ray'}
    rays : (H, W, 3) float64 or None
        Precomputed `camera_rays(calib)` (saves the undistortion when scanning many captures).
    min_depth_mm, max_depth_mm : float
        Points outside this depth range (camera z) are invalid.

    Returns
    -------
    RangeGrid with points (H, W, 3) mm in the camera frame, valid, texture = decoded.texture.
    """
    if method not in ("column", "ray-ray"):
        raise FacescanError(f"triangulation method must be 'column' or 'ray-ray', got {method!r}")
    H, W = decoded.valid.shape
    calib.check_camera_size(W, H)
    calib.check_projector_size(*decoded.spec.projector_size)
    if method == "ray-ray" and not decoded.spec.rows:
        raise FacescanError("ray-ray triangulation needs projector rows, but this pattern spec codes columns only: "
                            "use method='column'")
    mask = decoded.valid if method == "ray-ray" else decoded.valid_x
    rr, cc = np.nonzero(mask)
    if rays is not None:
        if rays.shape != (H, W, 3):
            raise FacescanError(f"precomputed rays have shape {rays.shape}, the capture needs {(H, W, 3)}")
        d = rays[rr, cc]
    else:
        d = camera_rays(calib, np.stack([cc, rr], 1).astype(np.float64))
    px = decoded.proj_x[rr, cc].astype(np.float64)
    if method == "column":
        hint = decoded.proj_y[rr, cc].astype(np.float64) if decoded.spec.rows else None
        pts = intersect_column(d, px, calib, hint)
    else:
        pts = intersect_rays(d, np.stack([px, decoded.proj_y[rr, cc].astype(np.float64)], 1), calib)
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(pts).all(1) & (pts[:, 2] >= min_depth_mm)
        if max_depth_mm is not None:
            ok &= pts[:, 2] <= max_depth_mm
    points = np.full((H, W, 3), np.nan)
    points[rr[ok], cc[ok]] = pts[ok]
    valid = np.zeros((H, W), bool)
    valid[rr[ok], cc[ok]] = True
    return RangeGrid(points, valid, decoded.texture,
                     meta={"source": "coded-light", "triangulation": method, "patterns": decoded.spec.name,
                           "frame": "camera", "units": "mm"})
