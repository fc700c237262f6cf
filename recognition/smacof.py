"""Multidimensional scaling into R^m by SMACOF: the Euclidean canonical form of a face (R^3) and R^2.

`embed_euclidean` minimizes the raw stress (paper eq. 3)

    sigma_raw(X) = sum_{i<j} w_ij (d_ij(X) - delta_ij)^2,      d_ij = |x_i - x_j|

by the Guttman transform (de Leeuw's majorization; Borg & Groenen, "Modern
Multidimensional Scaling", ch. 8), which never increases the stress. Unweighted,
one iteration is X <- (1/n) B(X) X with B_ij = -delta_ij / d_ij, computed in one
fused numba pass per iteration that also returns the stress of the current X
(no (n, n) temporaries). Weighted, X <- V^+ B(X) X with V^+ computed once
(an O(n^3) pseudo-inverse: a few seconds at n = 2500).

Initialization is classical (Torgerson) MDS unless `init` is given.

`Embedding` is the result type of every embedding here and in
`recognition.spherical`. Its stresses, so that spaces can be compared:

- ``raw_stress``: sum_{i<j} (d_ij - delta_ij)^2, mm^2 (weighted if weights given);
- ``stress``: raw / sum_{i<j} delta_ij^2 (normalized by the *input* distances:
  a fixed denominator, so values compare across spaces and radii);
- ``stress_d``: raw / sum_{i<j} d_ij^2, the paper's eq. 4 and eq. 12
  (normalized by the *embedded* distances).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numba as nb
import numpy as np
import scipy.sparse.linalg as sla

from facescan.errors import FacescanError

# Relative tolerance for calling an input distance matrix symmetric (geodesic solvers
# give one-sided errors of ~1 %; callers symmetrise, so only real asymmetry is flagged).
SYMMETRY_RTOL = 1e-6
# Reassociation and contraction only (no 'nnan'/'ninf': the kernels rely on exact guards).
_FAST = {"reassoc", "contract", "arcp", "nsz"}

# numba's OpenMP worker threads spin between parallel regions by default; on a machine shared
# with other jobs (as here: 2 cores, many processes) the spinning steals this process's own time
# slices. Measured at N = 2500 under load: 40 SMACOF iterations 1.66 CPU-s spinning vs 0.91
# passive. Set before the OpenMP runtime starts (first parallel kernel); a user's choice wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")


@dataclass
class Embedding:
    """Points embedded in a model space and how well they fit the input distances.

    Attributes
    ----------
    points : (n, k) float64, mm
        Coordinates: k = dim in R^dim; on spheres, ambient coordinates with |x| = radius.
    stress : float
        Normalized stress sum (d - delta)^2 / sum delta^2 (dimensionless).
    raw_stress : float
        sum_{i<j} (d_ij - delta_ij)^2, mm^2.
    stress_d : float
        sum (d - delta)^2 / sum d^2 (paper eqs. 4, 12).
    iterations : int
        Optimizer iterations run.
    converged : bool
        Whether the stopping tolerance was met (False when the iteration budget ran out,
        or when no tolerance was asked for).
    history : (iterations + 1, 2) float64
        Columns raw stress (mm^2) and normalized stress ``stress``, for the start point
        and after each iteration.
    space : str
        'r2', 'r3', ..., 's3' or 's2'.
    radius : float
        Sphere radius in mm; ``math.inf`` for Euclidean spaces.
    meta : dict
        Optimizer details (objective, method, tolerance, timings).
    stress_kind : str
        Says which normalization `stress` uses.
    """

    points: np.ndarray
    stress: float
    raw_stress: float
    stress_d: float
    iterations: int
    converged: bool
    history: np.ndarray
    space: str
    radius: float = math.inf
    meta: dict = field(default_factory=dict)
    stress_kind: str = "normalized: sum (d - delta)^2 / sum delta^2"


def embed_euclidean(D, *, dim: int = 3, iterations: int = 40, tol: float | None = None, init=None,
                    weights=None) -> Embedding:
    """SMACOF embedding of a distance matrix into R^dim.

    Parameters
    ----------
    D : (n, n) float, mm
        Symmetric, finite, non-negative distances with a zero diagonal (geodesic distances).
    dim : int
        Embedding dimension (3 for canonical forms, 2 for canonical images in the plane).
    iterations : int
        Maximum number of Guttman transforms (the paper used 40).
    tol : float or None
        Stop when the relative stress decrease of one iteration, (s_prev - s) / s_prev,
        falls below `tol`; None runs all `iterations`.
    init : (n, dim) float or None, mm
        Starting points; default classical MDS.
    weights : (n, n) float or None
        Non-negative symmetric pair weights; None for all ones.

    Returns
    -------
    Embedding
        ``points`` (n, dim) float64 mm centred at the origin.
    """
    D = check_distance_matrix(D)
    n = len(D)
    if not isinstance(dim, (int, np.integer)) or dim < 1 or dim >= n:
        raise FacescanError(f"dim must be an integer in 1..{n - 1}, got {dim!r}")
    iterations = _check_iterations(iterations)
    tol = _check_tol(tol)
    if init is None:
        X = classical_mds(D, dim=dim)
    else:
        X = np.array(init, dtype=np.float64, copy=True)
        if X.shape != (n, dim) or not np.isfinite(X).all():
            raise FacescanError(f"init must be a finite ({n}, {dim}) array of points, got shape {X.shape}")
    X -= X.mean(axis=0)
    W = None
    if weights is not None:
        W = np.asarray(weights, dtype=np.float64)
        if W.shape != D.shape or not np.isfinite(W).all() or (W < 0).any():
            raise FacescanError(f"weights must be a finite, non-negative ({n}, {n}) array")
        if not np.allclose(W, W.T):
            raise FacescanError("weights must be symmetric (w_ij = w_ji)")
        W = W.copy()
        np.fill_diagonal(W, 0.0)
    return _smacof(D, X, iterations, tol, W)


def check_distance_matrix(D) -> np.ndarray:
    """The distance matrix as C-contiguous float64, or a FacescanError saying what is wrong.

    Checks: square 2-D, at least 3 points, finite (an infinity means a disconnected
    mask), non-negative, zero diagonal, symmetric.
    """
    D = np.ascontiguousarray(D, dtype=np.float64)
    if D.ndim != 2 or D.shape[0] != D.shape[1]:
        raise FacescanError(f"the distance matrix must be square (n, n), got shape {D.shape}")
    n = len(D)
    if n < 3:
        raise FacescanError(f"an embedding needs at least 3 points, got {n}")
    finite = np.isfinite(D)
    if not finite.all():
        bad = int((~finite).sum())
        if np.isnan(D).any():
            raise FacescanError(f"the distance matrix has {bad} NaN or infinite entries; recompute the geodesics")
        raise FacescanError(f"the distance matrix has {bad} infinite entries: the surface (mask) is disconnected; "
                            "keep only its connected component before embedding")
    if (D < 0).any():
        raise FacescanError(f"the distance matrix has {int((D < 0).sum())} negative entries; distances are >= 0")
    diagonal = np.abs(np.diagonal(D)).max()
    if diagonal > 0:
        raise FacescanError(f"the distance matrix has a non-zero diagonal (max {diagonal:.3g}); "
                            "a point's distance to itself must be 0")
    scale = max(float(D.max()), 1e-300)
    asym = float(_max_asymmetry(D))
    if asym > SYMMETRY_RTOL * scale:
        raise FacescanError(f"the distance matrix is not symmetric (max |D - D.T| = {asym:.3g}, "
                            f"largest distance {scale:.3g}); symmetrise it, e.g. (D + D.T) / 2")
    if scale <= 1e-300:
        raise FacescanError("all distances are zero: nothing to embed")
    return D


def classical_mds(D, *, dim: int) -> np.ndarray:
    """Classical (Torgerson) MDS: the top `dim` eigenvectors of -J D^2 J / 2, (n, dim) float64 mm.

    Uses a Lanczos solver on the double-centred matrix (only `dim` eigenpairs are needed),
    with a compiled matrix-vector product (OpenBLAS's threaded gemv spent more CPU waiting
    than working on a busy 2-core machine).
    """
    n = len(D)
    B = _double_centre_squared(D)
    k = dim
    operator = sla.LinearOperator(
        (n, n), matvec=lambda v: _matvec(B, np.ascontiguousarray(v, dtype=np.float64).ravel()), dtype=np.float64)
    values, vectors = sla.eigsh(operator, k=k, which="LA", tol=1e-8, v0=np.ones(n) / math.sqrt(n) + 1e-3 *
                                np.cos(np.arange(n)))
    order = np.argsort(values)[::-1]
    values = np.maximum(values[order], 0.0)
    return np.ascontiguousarray(vectors[:, order] * np.sqrt(values))


def stress_of(D, points) -> tuple[float, float, float]:
    """(raw, stress, stress_d) of Euclidean points for distances D (see `Embedding`)."""
    D = np.ascontiguousarray(D, dtype=np.float64)
    X = np.ascontiguousarray(points, dtype=np.float64)
    raw, d2 = _stress_kernel(D, X)
    return raw, raw / _half_sum_sq(D), raw / d2 if d2 > 0 else math.inf


# ----------------------------------------------------------------------------- internals

def _check_iterations(iterations):
    if not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise FacescanError(f"iterations must be a non-negative integer, got {iterations!r}")
    return int(iterations)


def _check_tol(tol):
    if tol is None:
        return None
    if not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise FacescanError(f"tol must be a positive number or None, got {tol!r}")
    return float(tol)


def _smacof(D, X, iterations, tol, W):
    n, dim = X.shape
    denom = _half_sum_sq(D)
    Vplus = None
    if W is not None:
        V = -W.copy()
        np.fill_diagonal(V, W.sum(axis=1))
        Vplus = np.linalg.pinv(V, hermitian=True)
        Wc = np.ascontiguousarray(W)
    history = np.empty((iterations + 1, 2))
    columnar = W is None and dim <= 3
    if columnar:
        # Points as three contiguous columns (zero-padded below 3 dimensions: a zero
        # coordinate stays zero under the Guttman transform).
        Xc = np.zeros((3, n))
        Xc[:dim] = X.T
        Yc = np.zeros((3, n))
    Y = np.empty_like(X)
    converged = False
    it = 0
    raw = math.nan
    for it in range(iterations + 1):
        if columnar:
            if it == iterations:
                raw, _ = _stress_kernel(D, np.ascontiguousarray(Xc[:dim].T))
            else:
                raw = _guttman3(D, Xc[0], Xc[1], Xc[2], Yc[0], Yc[1], Yc[2])
        elif it == iterations:
            raw, _ = _stress_kernel(D, X) if W is None else _weighted_stress(D, X, Wc)
        elif W is None:
            raw = _guttman_kernel(D, X, Y)
        else:
            raw = _weighted_guttman(D, X, Wc, Y)
            Y = Vplus @ Y
        history[it] = raw, raw / denom
        if it > 0 and tol is not None:
            previous = history[it - 1, 0]
            if previous <= 0 or (previous - raw) / previous < tol:
                converged = True
                break
        if it < iterations:
            if columnar:
                Xc, Yc = Yc, Xc
            else:
                X, Y = Y, X
    done = it
    history = history[: done + 1]
    if columnar:
        X = np.ascontiguousarray(Xc[:dim].T)
    # X holds the points whose stress is history[done] (the stress kernel ran on X before
    # any swap at the last step).
    points = X - X.mean(axis=0)
    raw = float(history[-1, 0])
    _, d2 = _stress_kernel(D, points)
    return Embedding(points=points, stress=raw / denom, raw_stress=raw, stress_d=raw / d2 if d2 > 0 else math.inf,
                     iterations=done, converged=converged, history=history, space=f"r{dim}", radius=math.inf,
                     meta={"objective": "raw stress (eq. 3)", "method": "SMACOF (Guttman transform)",
                           "tol": tol, "weighted": W is not None})


def _half_sum_sq(D):
    return 0.5 * float(_sum_sq(D))


@nb.njit(cache=True, parallel=True, nogil=True)
def _sum_sq(D):
    n = D.shape[0]
    total = 0.0
    for i in nb.prange(n):
        s = 0.0
        for j in range(n):
            s += D[i, j] * D[i, j]
        total += s
    return total


@nb.njit(cache=True, parallel=True, nogil=True)
def _max_asymmetry(D):
    n = D.shape[0]
    worst = np.zeros(n)
    for i in nb.prange(n):
        m = 0.0
        for j in range(i + 1, n):
            a = abs(D[i, j] - D[j, i])
            if a > m:
                m = a
        worst[i] = m
    return worst.max()


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def _matvec(B, v):
    """B @ v for a square float64 matrix, rows in parallel."""
    n = B.shape[0]
    out = np.empty(n)
    for i in nb.prange(n):
        s = 0.0
        row = B[i]
        for j in range(n):
            s += row[j] * v[j]
        out[i] = s
    return out


@nb.njit(cache=True, parallel=True, nogil=True)
def _double_centre_squared(D):
    n = D.shape[0]
    row = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        for j in range(n):
            s += D[i, j] * D[i, j]
        row[i] = s / n
    total = row.mean()
    B = np.empty((n, n))
    for i in nb.prange(n):
        for j in range(n):
            B[i, j] = -0.5 * (D[i, j] * D[i, j] - row[i] - row[j] + total)
    return B


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def _guttman3(D, X0, X1, X2, Y0, Y1, Y2):
    """Y = (1/n) B(X) X for points in (at most) 3 coordinates held as columns; returns the raw stress of X.

    Columns as separate contiguous arrays and a branch-free inner loop let the j-loop vectorize.
    """
    n = X0.shape[0]
    partial = np.zeros(n)
    for i in nb.prange(n):
        xi = X0[i]
        yi = X1[i]
        zi = X2[i]
        rsum = 0.0
        ax = 0.0
        ay = 0.0
        az = 0.0
        s = 0.0
        row = D[i]
        for j in range(n):
            dx = xi - X0[j]
            dy = yi - X1[j]
            dz = zi - X2[j]
            d = math.sqrt(dx * dx + dy * dy + dz * dz)
            delta = row[j]
            e = d - delta
            s += e * e
            # delta / d, and 0 for coincident points (i == j among them: delta = 0 there).
            r = delta / d if d > 0.0 else 0.0
            rsum += r
            ax += r * X0[j]
            ay += r * X1[j]
            az += r * X2[j]
        Y0[i] = (rsum * xi - ax) / n
        Y1[i] = (rsum * yi - ay) / n
        Y2[i] = (rsum * zi - az) / n
        partial[i] = s
    return 0.5 * partial.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def _guttman_kernel(D, X, Y):
    """Y = (1/n) B(X) X for any dimension (the general, slower path); returns the raw stress of X."""
    n, m = X.shape
    partial = np.zeros(n)
    for i in nb.prange(n):
        acc = np.zeros(m)
        rsum = 0.0
        s = 0.0
        for j in range(n):
            if j == i:
                continue
            d2 = 0.0
            for k in range(m):
                t = X[i, k] - X[j, k]
                d2 += t * t
            d = math.sqrt(d2)
            delta = D[i, j]
            e = d - delta
            s += e * e
            if d > 0.0:
                r = delta / d
                rsum += r
                for k in range(m):
                    acc[k] += r * X[j, k]
        for k in range(m):
            Y[i, k] = (rsum * X[i, k] - acc[k]) / n
        partial[i] = s
    return 0.5 * partial.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def _weighted_guttman(D, X, W, Y):
    """Y = B(X) X with B_ij = -w_ij delta_ij / d_ij (the caller multiplies by V^+); returns raw stress."""
    n, m = X.shape
    partial = np.zeros(n)
    for i in nb.prange(n):
        acc = np.zeros(m)
        rsum = 0.0
        s = 0.0
        for j in range(n):
            if j == i:
                continue
            d2 = 0.0
            for k in range(m):
                t = X[i, k] - X[j, k]
                d2 += t * t
            d = math.sqrt(d2)
            delta = D[i, j]
            e = d - delta
            s += W[i, j] * e * e
            if d > 0.0:
                r = W[i, j] * delta / d
                rsum += r
                for k in range(m):
                    acc[k] += r * X[j, k]
        for k in range(m):
            Y[i, k] = rsum * X[i, k] - acc[k]
        partial[i] = s
    return 0.5 * partial.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def _weighted_stress(D, X, W):
    n, m = X.shape
    partial = np.zeros(n)
    pd2 = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        q = 0.0
        for j in range(i + 1, n):
            d2 = 0.0
            for k in range(m):
                t = X[i, k] - X[j, k]
                d2 += t * t
            e = math.sqrt(d2) - D[i, j]
            s += W[i, j] * e * e
            q += W[i, j] * d2
        partial[i] = s
        pd2[i] = q
    return partial.sum(), pd2.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def _stress_kernel(D, X):
    """(raw stress, sum d^2) over i < j for Euclidean points X."""
    n, m = X.shape
    partial = np.zeros(n)
    pd2 = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        q = 0.0
        for j in range(i + 1, n):
            d2 = 0.0
            for k in range(m):
                t = X[i, k] - X[j, k]
                d2 += t * t
            e = math.sqrt(d2) - D[i, j]
            s += e * e
            q += d2
        partial[i] = s
        pd2[i] = q
    return partial.sum(), pd2.sum()
