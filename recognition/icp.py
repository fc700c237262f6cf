"""Trimmed point-to-plane ICP in R^3 with multi-start, for rigid surface matching and canonical-form alignment.

`icp` refines one initial transform: each iteration pairs every source point with its nearest
target point (a `scipy.spatial.cKDTree` built once per target), drops the worst ``1 - trim``
fraction of pairs (robust to partial overlap: crops differ at the mask border and the mouth),
and solves the linearized point-to-plane problem (6x6 normal equations, Chen & Medioni) or the
point-to-point one (Kabsch). Initial transforms may be improper (det -1): each step multiplies
by a proper rotation, so a reflected start stays reflected; that is how canonical forms, which
are defined up to reflection too, are matched.

The distance reported is the trimmed RMS of point-to-plane residuals (mm): unlike point-to-point
nearest-neighbour distances it does not grow with the target's sampling spacing.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from facescan.errors import FacescanError

METHODS = ("point-to-plane", "point-to-point")


@dataclass(frozen=True)
class IcpResult:
    """Outcome of one ICP run.

    Attributes
    ----------
    rotation : (3, 3) float64, orthogonal (det +-1 as the initial transform)
    translation : (3,) float64, mm; source point p maps to ``rotation @ p + translation``
    rms : float, mm, trimmed RMS point-to-plane (or point-to-point) residual at the end
    iterations : int
    """

    rotation: np.ndarray
    translation: np.ndarray
    rms: float
    iterations: int


@dataclass
class IcpTarget:
    """A target point set prepared once (KD-tree, unit normals) for many ICP queries.

    Attributes
    ----------
    points : (n, 3) float64, mm
    normals : (n, 3) float64, unit, or None (point-to-point only)
    tree : scipy.spatial.cKDTree
    """

    points: np.ndarray
    normals: np.ndarray | None
    tree: cKDTree

    @classmethod
    def build(cls, points: np.ndarray, normals: np.ndarray | None = None) -> "IcpTarget":
        points = _check_points(points, "target")
        if normals is not None:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != points.shape:
                raise FacescanError(f"target normals must be {points.shape}, got {normals.shape}")
        return cls(points=points, normals=normals, tree=cKDTree(points))


def _check_points(points, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3 or len(points) < 6:
        raise FacescanError(f"ICP {name} must be (n >= 6, 3) points in mm, got {np.shape(points)}")
    if not np.isfinite(points).all():
        raise FacescanError(f"ICP {name} has non-finite coordinates")
    return points


def rotation_from_vector(w: np.ndarray) -> np.ndarray:
    """Rodrigues: the rotation (3, 3) by angle |w| (rad) about axis w / |w|."""
    angle = float(np.linalg.norm(w))
    if angle < 1e-15:
        return np.eye(3)
    k = w / angle
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(angle) * kx + (1 - np.cos(angle)) * (kx @ kx)


def _kabsch(p: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Proper rotation and translation minimizing sum |R p + t - q|^2."""
    pc, qc = p.mean(0), q.mean(0)
    u, _, vt = np.linalg.svd((p - pc).T @ (q - qc))
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return r, qc - r @ pc


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (np.cross has a large per-call overhead)."""
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1], a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def _rotations_from_vectors(w: np.ndarray) -> np.ndarray:
    """Batched Rodrigues: (s, 3) rotation vectors (rad) -> (s, 3, 3) rotations."""
    angle = np.linalg.norm(w, axis=1)
    k = w / np.where(angle > 1e-15, angle, 1.0)[:, None]
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    return np.eye(3) + np.sin(angle)[:, None, None] * kx + (1 - np.cos(angle))[:, None, None] * (kx @ kx)


def _trimmed_pairs(moved: np.ndarray, target: IcpTarget, keep: int):
    """Nearest target index and the kept (closest `keep`) pairs per start; moved is (s, n, 3)."""
    s, n, _ = moved.shape
    dist, idx = target.tree.query(moved.reshape(-1, 3))
    dist, idx = dist.reshape(s, n), idx.reshape(s, n)
    if keep < n:
        sel = np.argpartition(dist, keep - 1, axis=1)[:, :keep]
    else:
        sel = np.broadcast_to(np.arange(n), (s, n))
    rows = np.arange(s)[:, None]
    return dist[rows, sel], idx[rows, sel], sel


def _solve_steps(ata: np.ndarray, atb: np.ndarray) -> np.ndarray:
    """(s, 6) solutions of the (s, 6, 6) point-to-plane normal equations.

    A start whose equations are exactly singular in floating point (pairs on one plane leave a motion along it
    free, and the small ridge term is lost beside entries of 1e7) takes its least-squares step instead of
    stopping the whole batch; every other start's step is the plain solve's.
    """
    try:
        return np.linalg.solve(ata, atb[..., None])[..., 0]
    except np.linalg.LinAlgError:
        return np.stack([_solve_or_least_squares(m, v) for m, v in zip(ata, atb)])


def _solve_or_least_squares(m: np.ndarray, v: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.solve(m, v)
    except np.linalg.LinAlgError:
        return np.linalg.lstsq(m, v, rcond=None)[0]


def icp_batch(source: np.ndarray, target: IcpTarget, rotations: np.ndarray, translations: np.ndarray, *,
              iterations: int = 30, trim: float = 0.9, tolerance: float = 1e-4) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Trimmed point-to-plane ICP from several starts at once (one KD-tree query per iteration for all).

    Parameters
    ----------
    source : (n, 3) float64, mm
    target : IcpTarget with normals
    rotations : (s, 3, 3) float64, initial orthogonal matrices (det may be -1)
    translations : (s, 3) float64, mm
    iterations, trim, tolerance : see `icp`

    Returns
    -------
    rotations : (s, 3, 3), translations : (s, 3), rms : (s,) mm (trimmed point-to-plane, final transforms),
    iterations : int, iterations run (the batch stops when no start improves by `tolerance`)
    """
    source = _check_points(source, "source")
    if target.normals is None:
        raise FacescanError("point-to-plane ICP needs target normals: IcpTarget.build(points, normals)")
    if not 0 < trim <= 1:
        raise FacescanError(f"ICP trim fraction must be in (0, 1], got {trim}")
    r = np.array(rotations, dtype=np.float64).reshape(-1, 3, 3)
    t = np.array(translations, dtype=np.float64).reshape(-1, 3)
    keep = max(6, int(round(trim * len(source))))
    previous = np.full(len(r), np.inf)
    active = np.ones(len(r), dtype=bool)
    rows = np.arange(len(r))[:, None]
    done = 0
    for done in range(1, iterations + 1):
        moved = np.einsum("sij,nj->sni", r, source) + t[:, None, :]
        _, idx, sel = _trimmed_pairs(moved, target, keep)
        p = moved[rows, sel]                    # (s, k, 3)
        q = target.points[idx]
        n = target.normals[idx]
        residual = ((q - p) * n).sum(-1)       # (s, k)
        rms = np.sqrt((residual ** 2).mean(1))
        a = np.concatenate([_cross(p, n), n], axis=-1)  # d(residual)/d(w, t) for p -> p + w x p + t
        ata = np.einsum("ski,skj->sij", a, a) + 1e-9 * np.eye(6)
        atb = np.einsum("ski,sk->si", a, residual)
        x = _solve_steps(ata, atb)
        x[~active] = 0.0
        step = _rotations_from_vectors(x[:, :3])
        r = step @ r
        t = np.einsum("sij,sj->si", step, t) + x[:, 3:]
        active &= previous - rms >= tolerance
        previous = rms
        if not active.any():
            break
    moved = np.einsum("sij,nj->sni", r, source) + t[:, None, :]
    _, idx, sel = _trimmed_pairs(moved, target, keep)
    residual = ((target.points[idx] - moved[rows, sel]) * target.normals[idx]).sum(-1)
    return r, t, np.sqrt((residual ** 2).mean(1)), done


def icp(source: np.ndarray, target: IcpTarget, *, rotation: np.ndarray | None = None,
        translation: np.ndarray | None = None, iterations: int = 30, trim: float = 0.9,
        method: str = "point-to-plane", tolerance: float = 1e-4) -> IcpResult:
    """Refine a rigid transform of `source` onto `target` by trimmed ICP.

    Parameters
    ----------
    source : (n, 3) float64, mm
    target : IcpTarget (built once per target with `IcpTarget.build`)
    rotation : (3, 3) float64, optional; initial orthogonal matrix (identity)
    translation : (3,) float64, mm, optional; initial translation (zero)
    iterations : int, maximum number of iterations
    trim : float in (0, 1]; fraction of closest pairs kept each iteration
    method : {'point-to-plane', 'point-to-point'}
    tolerance : float, mm; stop when the trimmed RMS improves by less than this

    Returns
    -------
    IcpResult
    """
    source = _check_points(source, "source")
    if method not in METHODS:
        raise FacescanError(f"unknown ICP method {method!r}; expected one of {METHODS}")
    if not 0 < trim <= 1:
        raise FacescanError(f"ICP trim fraction must be in (0, 1], got {trim}")
    r = np.eye(3) if rotation is None else np.asarray(rotation, dtype=np.float64)
    t = np.zeros(3) if translation is None else np.asarray(translation, dtype=np.float64)
    if method == "point-to-plane":
        rr, tt, rms, done = icp_batch(source, target, r[None], t[None], iterations=iterations, trim=trim,
                                      tolerance=tolerance)
        return IcpResult(rotation=rr[0], translation=tt[0], rms=float(rms[0]), iterations=done)
    keep = max(6, int(round(trim * len(source))))
    previous = np.inf
    it = 0
    for it in range(1, iterations + 1):
        moved = source @ r.T + t
        dist, idx, sel = _trimmed_pairs(moved[None], target, keep)
        rms = float(np.sqrt(np.mean(dist ** 2)))
        step_r, step_t = _kabsch(moved[sel[0]], target.points[idx[0]])
        r, t = step_r @ r, step_r @ t + step_t
        if previous - rms < tolerance:
            break
        previous = rms
    dist, _, _ = _trimmed_pairs((source @ r.T + t)[None], target, keep)
    return IcpResult(rotation=r, translation=t, rms=float(np.sqrt(np.mean(dist ** 2))), iterations=it)


def multi_start_icp(source: np.ndarray, target: IcpTarget, starts: np.ndarray, *, centre_source: np.ndarray | None = None,
                    centre_target: np.ndarray | None = None, **options) -> IcpResult:
    """Best (least RMS) ICP result over several initial orthogonal matrices.

    Each start (s, 3, 3) rotates `source` about `centre_source` (default its centroid) and places it
    on `centre_target` (default the target centroid); `options` go to `icp`.
    """
    source = _check_points(source, "source")
    starts = np.asarray(starts, dtype=np.float64).reshape(-1, 3, 3)
    cs = source.mean(0) if centre_source is None else np.asarray(centre_source, dtype=np.float64)
    ct = target.points.mean(0) if centre_target is None else np.asarray(centre_target, dtype=np.float64)
    rr, tt, rms, done = icp_batch(source, target, starts, ct[None, :] - starts @ cs, **options)
    best = int(np.argmin(rms))
    return IcpResult(rotation=rr[best], translation=tt[best], rms=float(rms[best]), iterations=done)


def rotations_about_axes(angles_deg: tuple[float, ...] = (-15.0, 0.0, 15.0), axes: tuple[int, ...] = (0, 1, 2)) -> np.ndarray:
    """Small rotations (s, 3, 3) about coordinate axes, identity first: multi-start seeds around a known frame."""
    out = [np.eye(3)]
    for axis in axes:
        for angle in angles_deg:
            if angle == 0:
                continue
            w = np.zeros(3)
            w[axis] = np.deg2rad(angle)
            out.append(rotation_from_vector(w))
    return np.array(out)


def subsample_indices(n: int, count: int, *, seed: int = 0) -> np.ndarray:
    """`count` distinct indices out of n (all if count >= n), sorted; a fixed seed keeps signatures reproducible."""
    if count >= n:
        return np.arange(n)
    return np.sort(np.random.default_rng(seed).choice(n, size=count, replace=False))
