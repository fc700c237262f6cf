"""Triangulation: decoded projector coordinates + rig calibration -> points in mm in the camera frame.

Conventions are those of `facescan.calibration.model.RigCalibration` (OpenCV):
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

Both are vectorized: per-pixel kernels compiled with numba (cached), run on row bands in threads.
`triangulate` then drops "flying pixels" that straddle depth jumps (`reject_depth_edges`) and border
points the surface beside them does not support (`reject_unsupported`).
Lens undistortion inverts OpenCV's model (k1 k2 p1 p2 k3 k4 k5 k6 s1..s4) by
Newton's method to ~1e-15 in normalized coordinates, where cv2.undistortPoints
by default stops after 5 fixed-point steps; so the known-answer tests recover
points to 1e-6 mm even with distortion.
"""

from __future__ import annotations

import functools

import cv2
import numba
import numpy as np

from facescan.acquisition.decoding import Decoded, run_in_row_bands
from facescan.geometry.surface import RangeGrid
from facescan.calibration.model import RigCalibration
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
    radial = 1.0 + d[0] * r2 + d[1] * r4 + d[4] * r4 * r2
    if d[5] != 0.0 or d[6] != 0.0 or d[7] != 0.0:     # the rational model's denominator, rarely used
        radial /= 1.0 + d[5] * r2 + d[6] * r4 + d[7] * r4 * r2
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


@numba.njit(cache=True)
def _normalize_kernel(pixels, Kinv, d, out):
    for i in range(pixels.shape[0]):
        u, v = pixels[i, 0], pixels[i, 1]
        w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
        xd = (Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w
        yd = (Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]) / w
        out[i, 0], out[i, 1] = _undistort_one(xd, yd, d)


@numba.njit(cache=True, inline="always")
def _column_t(r0, r1, r2, u, v, R, T, K, Kinv, d):
    """Distance factor t along camera ray r such that t*r projects (with distortion) onto projector column u.

    Starts from the plane of the undistorted column at row v, then Newton's
    method on the distorted projected column (chord method: finite-difference slope of the first step).
    """
    a0 = R[0, 0] * r0 + R[0, 1] * r1 + R[0, 2] * r2
    a1 = R[1, 0] * r0 + R[1, 1] * r1 + R[1, 2] * r2
    a2 = R[2, 0] * r0 + R[2, 1] * r1 + R[2, 2] * r2
    w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
    xn = (Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w
    denom = a0 - xn * a2
    if abs(denom) < 1e-12:
        return np.nan
    t = -(T[0] - xn * T[2]) / denom
    slope = 0.0
    for _ in range(30):
        z = t * a2 + T[2]
        if not z > 0.0:
            return np.nan
        xd, yd = _distort((t * a0 + T[0]) / z, (t * a1 + T[1]) / z, d)
        g = K[0, 0] * xd + K[0, 1] * yd + K[0, 2] - u
        if abs(g) < 1e-7:      # px; ~1e-7 mm of depth, far below any decoder's noise
            return t
        if slope == 0.0:
            # Chord method: the slope from the first step serves all later ones (it barely changes
            # over the sub-pixel steps that follow), one distortion evaluation per step.
            dt = 1e-7 * abs(t) + 1e-9
            z2 = (t + dt) * a2 + T[2]
            xd2, yd2 = _distort(((t + dt) * a0 + T[0]) / z2, ((t + dt) * a1 + T[1]) / z2, d)
            slope = (K[0, 0] * (xd2 - xd) + K[0, 1] * (yd2 - yd)) / dt
            if slope == 0.0:
                return np.nan
        step = g / slope
        t -= step
        if abs(step) < 1e-13 * abs(t):
            return t
    return t


@numba.njit(cache=True, inline="always")
def _ray_ray_s(r0, r1, r2, u, v, R, T, Kinv, d):
    """Closest-approach midpoint of camera ray r and the projector ray through pixel (u, v); returns (x, y, z)."""
    w = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
    xn, yn = _undistort_one((Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]) / w,
                            (Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]) / w, d)
    # Projector ray in the camera frame: origin o = -R^T T, direction q = R^T (xn, yn, 1).
    q0 = R[0, 0] * xn + R[1, 0] * yn + R[2, 0]
    q1 = R[0, 1] * xn + R[1, 1] * yn + R[2, 1]
    q2 = R[0, 2] * xn + R[1, 2] * yn + R[2, 2]
    o0 = -(R[0, 0] * T[0] + R[1, 0] * T[1] + R[2, 0] * T[2])
    o1 = -(R[0, 1] * T[0] + R[1, 1] * T[1] + R[2, 1] * T[2])
    o2 = -(R[0, 2] * T[0] + R[1, 2] * T[1] + R[2, 2] * T[2])
    a = r0 * r0 + r1 * r1 + r2 * r2
    b = r0 * q0 + r1 * q1 + r2 * q2
    c = q0 * q0 + q1 * q1 + q2 * q2
    dd = -(r0 * o0 + r1 * o1 + r2 * o2)
    e = -(q0 * o0 + q1 * o1 + q2 * o2)
    den = a * c - b * b
    if abs(den) < 1e-12 * a * c:
        return np.nan, np.nan, np.nan
    s = (b * e - c * dd) / den
    t = (a * e - b * dd) / den
    if not s > 0.0:
        return np.nan, np.nan, np.nan
    return 0.5 * (s * r0 + o0 + t * q0), 0.5 * (s * r1 + o1 + t * q1), 0.5 * (s * r2 + o2 + t * q2)


@numba.njit(cache=True)
def _column_kernel(rays, px, py, R, T, K, Kinv, d, out):
    for i in range(rays.shape[0]):
        out[i] = _column_t(rays[i, 0], rays[i, 1], rays[i, 2], px[i], py[i], R, T, K, Kinv, d)


@numba.njit(cache=True)
def _ray_ray_kernel(rays, pxy, R, T, Kinv, d, out):
    for i in range(rays.shape[0]):
        out[i, 0], out[i, 1], out[i, 2] = _ray_ray_s(rays[i, 0], rays[i, 1], rays[i, 2], pxy[i, 0], pxy[i, 1],
                                                     R, T, Kinv, d)


@numba.njit(cache=True, nogil=True)
def _grid_kernel(r_start, r_stop, use_rays, rays, Kc_inv, dc, px, py, mask, ray_ray, R, T, Kp, Kp_inv, dp, cy_p,
                 min_depth, max_depth, points):
    """Triangulate every masked pixel of an (H, W) grid in place into points (H, W, 3); NaN elsewhere."""
    H, W = mask.shape
    for r in range(r_start, r_stop):
        for c in range(W):
            points[r, c, 0] = np.nan
            points[r, c, 1] = np.nan
            points[r, c, 2] = np.nan
            if not mask[r, c]:
                continue
            if use_rays:
                r0, r1, r2 = rays[r, c, 0], rays[r, c, 1], rays[r, c, 2]
            else:
                w = Kc_inv[2, 0] * c + Kc_inv[2, 1] * r + Kc_inv[2, 2]
                r0, r1 = _undistort_one((Kc_inv[0, 0] * c + Kc_inv[0, 1] * r + Kc_inv[0, 2]) / w,
                                        (Kc_inv[1, 0] * c + Kc_inv[1, 1] * r + Kc_inv[1, 2]) / w, dc)
                r2 = 1.0
            v = py[r, c]
            if ray_ray:
                x, y, z = _ray_ray_s(r0, r1, r2, px[r, c], v, R, T, Kp_inv, dp)
            else:
                if not np.isfinite(v):
                    v = cy_p
                t = _column_t(r0, r1, r2, px[r, c], v, R, T, Kp, Kp_inv, dp)
                x, y, z = t * r0, t * r1, t * r2
            if z >= min_depth and z <= max_depth:
                points[r, c, 0] = x
                points[r, c, 1] = y
                points[r, c, 2] = z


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
    """Camera ray directions (x, y, 1) for `pixels` (n, 2) px, or for the whole image as (H, W, 3) float64.

    The whole-image table depends only on the camera intrinsics, so it is computed
    once per calibration and reused (read-only) by every later scan of the rig.
    """
    if pixels is None:
        W, H = calib.camera_size
        return _image_rays(W, H, calib.camera_matrix.tobytes(), calib.camera_dist.tobytes())
    n = normalize_pixels(pixels, calib.camera_matrix, calib.camera_dist)
    return np.concatenate([n, np.ones((len(n), 1))], 1)


@functools.lru_cache(maxsize=4)
def _image_rays(W: int, H: int, K_bytes: bytes, dist_bytes: bytes) -> np.ndarray:
    K = np.frombuffer(K_bytes, np.float64).reshape(3, 3)
    dist = np.frombuffer(dist_bytes, np.float64)
    yy, xx = np.mgrid[0:H, 0:W]
    n = normalize_pixels(np.stack([xx.ravel(), yy.ravel()], 1), K, dist)
    rays = np.concatenate([n, np.ones((len(n), 1))], 1).reshape(H, W, 3)
    rays.setflags(write=False)
    return rays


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
    rays = np.ascontiguousarray(rays, dtype=np.float64).reshape(-1, 3)
    pxy = np.ascontiguousarray(proj_xy, dtype=np.float64).reshape(-1, 2)
    points = np.empty((len(rays), 3))
    if len(rays):
        _ray_ray_kernel(rays, pxy, calib.R, calib.T, np.linalg.inv(calib.projector_matrix),
                        _padded_dist(calib.projector_dist), points)
    return points


def reject_depth_edges(points: np.ndarray, valid: np.ndarray, *, pixel_angle: float,
                       max_slope: float = 10.0, min_jump_mm: np.ndarray | float = 0.0) -> np.ndarray:
    """Valid mask without pixels next to a depth jump.

    A camera pixel straddling a silhouette sees two surfaces at once and
    decodes to a blend of their projector coordinates: a "flying pixel" between
    foreground and background. Such pixels differ in range from a neighbour by
    far more than a surface does, so every pixel with one of its 8 valid
    neighbours farther than `max_slope` pixel footprints (range x
    `pixel_angle`) is dropped, on both sides of the jump. The default 10 keeps
    surfaces up to ~84 deg from facing the camera. Jumps up to `min_jump_mm`
    (per pixel) are always allowed: with Gray code alone the range is
    quantized by whole stripes, and neighbours a stripe apart are no blend.

    Parameters
    ----------
    points : (H, W, 3) float64 mm; valid : (H, W) bool
    pixel_angle : float
        Angle one pixel subtends, rad (1 / fx).
    min_jump_mm : float or (H, W) float64
        Jumps always tolerated, mm.

    Returns
    -------
    (H, W) bool
    """
    out = np.empty_like(valid)
    floor = np.ascontiguousarray(np.broadcast_to(np.asarray(min_jump_mm, np.float64), valid.shape))
    _edges_kernel(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(valid), max_slope * pixel_angle,
                  floor, out)
    return out


@numba.njit(cache=True, nogil=True)
def _edges_kernel(points, valid, limit_per_mm, floor, out):
    H, W = valid.shape
    rng = np.empty((H, W))
    for r in range(H):
        for c in range(W):
            rng[r, c] = np.sqrt(points[r, c, 0] ** 2 + points[r, c, 1] ** 2 + points[r, c, 2] ** 2) \
                if valid[r, c] else np.nan
    for r in range(H):
        for c in range(W):
            keep = valid[r, c]
            if keep:
                limit = max(limit_per_mm * rng[r, c], floor[r, c])
                for dr in range(-1, 2):
                    for dc in range(-1, 2):
                        rr, cc = r + dr, c + dc
                        if 0 <= rr < H and 0 <= cc < W and valid[rr, cc] and abs(rng[rr, cc] - rng[r, c]) > limit:
                            keep = False
            out[r, c] = keep


# Flying pixels: a jump of this many pixel footprints is no surface (~89 deg from facing the camera).
MAX_SLOPE = 40.0
# Gross-outlier limits (`reject_unsupported`), lengths in pixel footprints (range / fx: 0.7 mm at 680 mm for a
# 640x480 camera of 28 deg), chosen on eight Mitsuba faces with strong expressions and checked on others by
# `nice python benchmarks/bench_codecs.py --skip accuracy,speed,slstudio --subjects 2` (no point > 2 mm there).
STEP_FOOTPRINTS = 4.0        # a range step to a neighbour this large ...
STEP_SLOPE_FACTOR = 4.0      # ... and this many times the surface's step on either side is a discontinuity
DIM_BORDER_RATIO = 0.5       # a border pixel below this share of its inner neighbour's white - black is mixed
LINE_FOOTPRINTS = 2.0        # a border pixel must continue the line through its two inner neighbours this well
NOISE_FACTOR = 5.0           # every limit above is at least this many standard deviations of its noise
MIN_ISLAND = 16              # fewer pixels than this, cut off from the rest, are dropped


def range_noise(points: np.ndarray, valid: np.ndarray) -> float:
    """Robust standard deviation of one pixel's range noise, mm, from second differences along rows.

    r(c - 1) - 2 r(c) + r(c + 1) cancels any locally linear surface and has
    6 times one pixel's noise variance; the median ignores the few pixels
    where the surface curves sharply.
    """
    return _noise_of(_padded_ranges(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(valid)))


_PAD = 2    # the outlier tests look two pixels out
# The noise estimate's median is taken over at most about this many second differences (a fair subsample).
_NOISE_SAMPLES = 20_000


@numba.njit(cache=True, nogil=True)
def _padded_ranges(points, valid):
    H, W = valid.shape
    rng = np.full((H + 2 * _PAD, W + 2 * _PAD), np.nan)
    for r in range(H):
        for c in range(W):
            if valid[r, c]:
                rng[r + _PAD, c + _PAD] = np.sqrt(points[r, c, 0] ** 2 + points[r, c, 1] ** 2 + points[r, c, 2] ** 2)
    return rng


@numba.njit(cache=True, nogil=True)
def _noise_of(rng):
    H, W = rng.shape
    stride = max(1, int(np.sqrt((H * W) / _NOISE_SAMPLES)))
    d2 = np.empty(((H // stride + 1) * (W // stride + 1)))
    n = 0
    for r in range(0, H, stride):
        for c in range(1, W - 1, stride):
            v = rng[r, c - 1] - 2.0 * rng[r, c] + rng[r, c + 1]
            if not np.isnan(v):
                d2[n] = abs(v)
                n += 1
    if n < 100:
        return 0.0
    return 1.4826 * np.median(d2[:n]) / np.sqrt(6.0)


def reject_unsupported(points: np.ndarray, valid: np.ndarray, *, pixel_angle: float, shadow: np.ndarray | None = None,
                       noise_mm: float | None = 0.0, line_test: bool = True, step_footprints: float = STEP_FOOTPRINTS,
                       step_slope_factor: float = STEP_SLOPE_FACTOR, line_footprints: float = LINE_FOOTPRINTS,
                       dim_border_ratio: float = DIM_BORDER_RATIO, min_island: int = MIN_ISLAND,
                       min_step_mm: float = 0.0) -> np.ndarray:
    """Valid mask without the points that the surface next to them does not support (gross outliers).

    A pixel straddling a depth discontinuity (a lip over the chin, an eyelid, a
    silhouette at grazing incidence) sees two surfaces, or a whole slope, at
    once; its range lands on one side or between, several mm from the ray's
    true point, yet close enough to its neighbours for `reject_depth_edges`.
    In this order:

    - discontinuity: a step to a neighbour larger than `step_footprints` pixel
      footprints and larger than `step_slope_factor` times the surface's step
      on either side of it along the same line (a smooth surface, however
      steep, changes its slope gradually), noise allowed for; both pixels
      beside the step go;
    - mixed pixel at a border: facing a missing neighbour, its white - black
      (`shadow`) is below `dim_border_ratio` of the neighbour on the other side,
      so part of its footprint is off the surface or in the projector's shadow;
    - a strip one pixel thin (both left and right, or both upper and lower,
      neighbours invalid) has no surface on either side to agree with;
    - a border pixel must continue the line of the range through its two
      neighbours on the other side within `line_footprints` pixel footprints
      (or the noise; `line_test` False skips this and the thin-strip test, for
      Gray code alone, whose range steps by whole stripes);
    - an island of fewer than `min_island` pixels (8-connected) left over
      beside a silhouette has no surface around it to agree with.

    Parameters
    ----------
    points : (H, W, 3) float64 mm; valid : (H, W) bool
    pixel_angle : float
        Angle one pixel subtends, rad (1 / fx): a footprint is range x pixel_angle.
    shadow : (H, W) float or None
        White - black (`Decoded.diagnostics['shadow']`); None skips the mixed-pixel test.
    noise_mm : float or None
        One pixel's range noise; None estimates it from the data (`range_noise`).
    min_step_mm : float
        Steps up to this are never a discontinuity (Gray code alone: its range steps by whole stripes).

    Returns
    -------
    (H, W) bool
    """
    out = np.empty_like(valid)
    sh = np.zeros((1, 1), np.float32) if shadow is None else np.ascontiguousarray(shadow, np.float32)
    rng = _padded_ranges(np.ascontiguousarray(points, np.float64), np.ascontiguousarray(valid))
    noise = NOISE_FACTOR * float(_noise_of(rng) if noise_mm is None else noise_mm)
    _support_kernel(rng, sh, shadow is not None,
                    float(step_footprints * pixel_angle), float(step_slope_factor),
                    max(noise * np.sqrt(2.0), float(min_step_mm)),
                    float(dim_border_ratio), bool(line_test), float(line_footprints * pixel_angle),
                    noise * np.sqrt(6.0), out)
    if min_island > 1 and out.any():
        _, labels, stats, _ = cv2.connectedComponentsWithStats(out.view(np.uint8), connectivity=8)
        small = stats[:, cv2.CC_STAT_AREA] < min_island
        small[0] = False        # the background
        if small[1:].any():
            out &= ~small[labels]
    return out


@numba.njit(cache=True, nogil=True)
def _support_kernel(rng, shadow, use_shadow, step_per_mm, step_factor, step_noise, dim_ratio, use_line, line_per_mm,
                    line_noise, out):
    H, W = out.shape
    P = _PAD
    # Discontinuities and mixed border pixels, judged on the same mask.
    first = np.full((H + 2 * P, W + 2 * P), np.nan)
    for r in range(P, H + P):
        for c in range(P, W + P):
            v = rng[r, c]
            if np.isnan(v):
                continue
            keep = True
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    if dr == 0 and dc == 0:
                        continue
                    a, a2, b = rng[r + dr, c + dc], rng[r + 2 * dr, c + 2 * dc], rng[r - dr, c - dc]
                    # The surface's slope on either side of the step (the flatter one): a step far steeper
                    # than either side is a discontinuity, whichever side the pixel is on.
                    slope = np.inf
                    if not np.isnan(a2):
                        slope = abs(a - a2)
                    if not np.isnan(b):
                        slope = min(slope, abs(v - b))
                    if not np.isnan(a) and slope < np.inf:
                        step = abs(v - a)
                        if step > max(step_per_mm * v, step_noise) and step > step_factor * slope + step_noise:
                            keep = False
                    if use_shadow and np.isnan(a):
                        ri, ci = r - dr - P, c - dc - P
                        if 0 <= ri < H and 0 <= ci < W and shadow[r - P, c - P] < dim_ratio * shadow[ri, ci]:
                            keep = False
            if keep:
                first[r, c] = v
    # Thin strips next, so the line test sees the region without them.
    kept = np.full((H + 2 * P, W + 2 * P), np.nan)
    for r in range(P, H + P):
        for c in range(P, W + P):
            v = first[r, c]
            if np.isnan(v):
                continue
            if use_line and ((np.isnan(first[r, c - 1]) and np.isnan(first[r, c + 1])) or
                             (np.isnan(first[r - 1, c]) and np.isnan(first[r + 1, c]))):
                continue
            kept[r, c] = v
    for r in range(P, H + P):
        for c in range(P, W + P):
            v = kept[r, c]
            keep = not np.isnan(v)
            if keep and use_line:
                for dr in range(-1, 2):
                    for dc in range(-1, 2):
                        if (dr == 0 and dc == 0) or not np.isnan(kept[r + dr, c + dc]):
                            continue
                        near, far = kept[r - dr, c - dc], kept[r - 2 * dr, c - 2 * dc]
                        if not np.isnan(near) and not np.isnan(far) and \
                                abs(v - (2.0 * near - far)) > max(line_per_mm * v, line_noise):
                            keep = False
            out[r - P, c - P] = keep


def triangulate(decoded: Decoded, calib: RigCalibration, *, method: str = "column",
                rays: np.ndarray | None = None, min_depth_mm: float = 1.0,
                max_depth_mm: float | None = None, max_slope: float | None = MAX_SLOPE,
                gross_outliers: bool = True) -> RangeGrid:
    """Range grid from decoded projector coordinates.

    Parameters
    ----------
    decoded : Decoded
        From `facescan.acquisition.decoding.decode`, camera-sized.
    calib : RigCalibration
        Must be for this camera size and the spec's projector size.
    method : {'column', 'ray-ray'}
    rays : (H, W, 3) float64 or None
        Precomputed `camera_rays(calib)` (saves the undistortion when scanning many captures).
    min_depth_mm, max_depth_mm : float
        Points outside this depth range (camera z) are invalid.
    max_slope : float or None
        Drop pixels at depth jumps larger than this many pixel footprints (a guard against
        flying pixels; `reject_unsupported` judges smaller jumps against the local slope)
        (`reject_depth_edges`); None keeps them.
    gross_outliers : bool
        Drop points the surface next to them does not support (`reject_unsupported`).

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
    if rays is not None and rays.shape != (H, W, 3):
        raise FacescanError(f"precomputed rays have shape {rays.shape}, the capture needs {(H, W, 3)}")
    Kp = calib.projector_matrix
    ray_table = np.empty((1, 1, 3)) if rays is None else np.ascontiguousarray(rays, np.float64)

    def run(proj_x, proj_y, valid_mask):
        out = np.empty((H, W, 3))
        run_in_row_bands(_grid_kernel, H, rays is not None, ray_table,
                         np.linalg.inv(calib.camera_matrix), _padded_dist(calib.camera_dist),
                         np.ascontiguousarray(proj_x, np.float32), np.ascontiguousarray(proj_y, np.float32),
                         np.ascontiguousarray(valid_mask), method == "ray-ray", calib.R, calib.T, Kp, np.linalg.inv(Kp),
                         _padded_dist(calib.projector_dist), float(Kp[1, 2]), float(min_depth_mm),
                         float(np.inf if max_depth_mm is None else max_depth_mm), out)
        return out

    if rays is None:
        rays = camera_rays(calib)  # memoized per calibration: free after the first scan
        ray_table = rays
    points = run(decoded.proj_x, decoded.proj_y, mask)
    valid = ~np.isnan(points[..., 2])
    phase = bool(decoded.spec.phase_steps)
    floor = 0.0
    if not phase and (max_slope is not None or gross_outliers):
        # Gray code alone quantizes the column by whole stripes: measure the range step of 1.5 stripes
        # per pixel so the outlier tests do not take quantization steps for depth jumps.
        shifted = run(decoded.proj_x + np.float32(1.5 * decoded.spec.stripe), decoded.proj_y, valid)
        floor = np.nan_to_num(np.abs(np.linalg.norm(shifted, axis=2) - np.linalg.norm(points, axis=2)), nan=0.0)
    if max_slope is not None:
        valid = reject_depth_edges(points, valid, pixel_angle=1.0 / calib.camera_matrix[0, 0], max_slope=max_slope,
                                   min_jump_mm=floor)
    if gross_outliers:
        # Limits grow with the range noise, so a noisy code (a long phase period, few steps) keeps its surface.
        # Gray code alone steps the range by whole stripes on any surface: no line test for it, and no step
        # up to the quantization allowance is a discontinuity.
        quantum = float(np.median(floor[valid])) if not phase and valid.any() else 0.0
        valid = reject_unsupported(points, valid, pixel_angle=1.0 / calib.camera_matrix[0, 0],
                                   shadow=decoded.diagnostics.get("shadow"), noise_mm=None, line_test=phase,
                                   min_step_mm=quantum)
    if max_slope is not None or gross_outliers:
        points[~valid] = np.nan
    return RangeGrid(points, valid, decoded.texture,
                     meta={"source": "coded-light", "triangulation": method, "patterns": decoded.spec.name,
                           "frame": "camera", "units": "mm"})
