"""Multidimensional scaling into R^m by SMACOF: the Euclidean canonical form of a face (R^3) and R^2.

`embed_euclidean` minimizes the raw stress (paper eq. 3)

    sigma_raw(X) = sum_{i<j} w_ij (d_ij(X) - delta_ij)^2,      d_ij = |x_i - x_j|

by the Guttman transform (de Leeuw's majorization; Borg & Groenen, "Modern
Multidimensional Scaling", ch. 8), which never increases the stress. Unweighted,
one iteration is X <- (1/n) B(X) X with B_ij = -delta_ij / d_ij, computed in one
fused numba pass per iteration that also returns the stress of the current X
(no (n, n) temporaries) and visits each pair once (B is symmetric). Weighted,
X <- V^+ B(X) X with V^+ computed once (an O(n^3) pseudo-inverse: a few seconds
at n = 2500).

Unweighted in R^1..R^3 (canonical forms), the transform runs by default in single
precision on a float32 copy of D's lower triangle (``precision='single'``: rsqrt, 8 lanes
per AVX2 register, half the memory traffic); the final stress is recomputed in float64.
Measured on db30 crops (n ~ 2450, 40 iterations): raw stress equal to the float64 path to
2e-9 relative, points to 1e-4 mm; 4.8 CPU-ms per iteration against 10 for the float64
one-row kernel of before (rows are also taken in pairs, see `_guttman3`).

Initialization is classical (Torgerson) MDS unless `init` is given (Lanczos on the
double-centred squared distances, matrix-free: ~18 products at n = 2500).

`Embedding` is the result type of every embedding here and in
`facescan.recognition.spherical`. Its stresses, so that spaces can be compared:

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

from facescan.errors import FacescanError

# Relative tolerance for calling an input distance matrix symmetric (geodesic solvers
# give one-sided errors of ~1 %; callers symmetrise, so only real asymmetry is flagged).
SYMMETRY_RTOL = 1e-6
# Reassociation and contraction only (no 'nnan'/'ninf': the kernels rely on exact guards).
_FAST = {"reassoc", "contract", "arcp", "nsz"}
# For float32 lanes (8 per AVX2 register): 1 / sqrt by rsqrt and a Newton step ('afn'); float64 keeps sqrt.
_FAST_SINGLE = _FAST | {"afn"}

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
                    weights=None, precision: str = "single", check: bool = True) -> Embedding:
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
    precision : {'single', 'double'}
        Arithmetic of the unweighted transform in R^1..R^3 (the canonical-form path):
        'single' iterates on float32 distances and coordinates (rsqrt, 8 lanes; 2x faster,
        half the memory traffic) with float64 results, 'double' in float64 throughout (the
        reference). Either way the final ``raw_stress`` is computed in float64 from `D`;
        the history's earlier entries carry float32 rounding (~1e-7 relative). Weighted or
        higher-dimensional embeddings always run in float64.
    check : bool
        Validate `D` (`check_distance_matrix`). Pass False only for a matrix that holds the
        checks by construction (``facescan.recognition.geodesics.all_pairs``): it saves a pass over D.

    Returns
    -------
    Embedding
        ``points`` (n, dim) float64 mm centred at the origin.
    """
    if precision not in ("single", "double"):
        raise FacescanError(f"precision must be 'single' or 'double', got {precision!r}")
    D = check_distance_matrix(D) if check else np.ascontiguousarray(D, dtype=np.float64)
    n = len(D)
    if not isinstance(dim, (int, np.integer)) or dim < 1 or dim >= n:
        raise FacescanError(f"dim must be an integer in 1..{n - 1}, got {dim!r}")
    iterations = _check_iterations(iterations)
    tol = _check_tol(tol)
    # The float32 lower triangle the single-precision transform and the MDS start read (upper unset).
    single, denom = lower_single(D) if precision == "single" and weights is None and dim <= 3 else (None, None)
    if init is None:
        X = classical_mds_lanczos(D if single is None else single, dim)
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
    return _smacof(D, X, iterations, tol, W, single, denom)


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
    # One tiled pass over D gathers every statistic the checks need (the numpy way took
    # five passes and two (n, n) boolean temporaries).
    n_nan, n_inf, n_negative, diagonal, scale, asym = _matrix_checks(D)
    if n_nan or n_inf:
        if n_nan:
            raise FacescanError(f"the distance matrix has {n_nan + n_inf} NaN or infinite entries; "
                                "recompute the geodesics")
        raise FacescanError(f"the distance matrix has {n_inf} infinite entries: the surface (mask) is disconnected; "
                            "keep only its connected component before embedding")
    if n_negative:
        raise FacescanError(f"the distance matrix has {n_negative} negative entries; distances are >= 0")
    if diagonal > 0:
        raise FacescanError(f"the distance matrix has a non-zero diagonal (max {diagonal:.3g}); "
                            "a point's distance to itself must be 0")
    scale = max(float(scale), 1e-300)
    if asym > SYMMETRY_RTOL * scale:
        raise FacescanError(f"the distance matrix is not symmetric (max |D - D.T| = {asym:.3g}, "
                            f"largest distance {scale:.3g}); symmetrise it, e.g. (D + D.T) / 2")
    if scale <= 1e-300:
        raise FacescanError("all distances are zero: nothing to embed")
    return D


def classical_mds(D, *, dim: int) -> np.ndarray:
    """Classical (Torgerson) MDS: the top `dim` eigenvectors of -J D^2 J / 2, (n, dim) float64 mm.

    Uses a Lanczos solver on the double-centred matrix (only `dim` eigenpairs are needed).
    Its matrix-vector product is compiled and never forms the (n, n) matrix:
    -J (D * D) J v / 2 is one pass over the lower triangle of D (D is symmetric), half the
    memory traffic of a dense product (OpenBLAS's threaded gemv also spent more CPU waiting
    than working when the cores are busy).
    """
    return classical_mds_lanczos(np.ascontiguousarray(D, dtype=np.float64), dim)


def classical_mds_lanczos(D, dim, *, tol=1e-8, max_steps=None):
    """`classical_mds` of a checked D, float64 or float32 (only its lower triangle is read).

    Lanczos with full reorthogonalization on B = -J (D * D) J / 2, stopped when the top `dim`
    Ritz pairs have residual |B y - theta y| <= tol * theta (ARPACK's test; its implicit restarts
    are not needed: ~20 steps at n = 2500, since lambda_4 / lambda_3 ~ 0.5 on faces). Written out
    instead of calling ``scipy.sparse.linalg.eigsh``: its Ritz-vector step (``dseupd``) cost as
    much CPU as the 21 products it needed, and far more wall time on a shared machine.
    """
    n = len(D)
    bounds = pair_balanced_bounds(n, 4 * nb.get_num_threads())
    sums = np.empty((len(bounds) - 1, n))
    max_steps = min(n, max(4 * dim + 20, 60)) if max_steps is None else min(n, max_steps)
    basis = np.zeros((max_steps + 1, n))
    start = np.ones(n) / math.sqrt(n) + 1e-3 * np.cos(np.arange(n))
    start -= start.mean()  # B annihilates constants: start in its range
    basis[0] = start / np.linalg.norm(start)
    alpha = np.zeros(max_steps)
    beta = np.zeros(max_steps)
    for k in range(max_steps):
        w = _squared_matvec(D, basis[k] - basis[k].mean(), bounds, sums)
        w = -0.5 * (w - w.mean())
        alpha[k] = w @ basis[k]
        _orthogonalize(w, basis, k + 1)
        beta[k] = math.sqrt(w @ w)
        steps = k + 1
        if steps >= dim:
            T = np.diag(alpha[:steps]) + np.diag(beta[:steps - 1], 1) + np.diag(beta[:steps - 1], -1)
            theta, S = np.linalg.eigh(T)
            top = np.argsort(theta)[::-1][:dim]
            residual = beta[k] * np.abs(S[-1, top])
            if steps == n or beta[k] <= 1e-300 or np.all(residual <= tol * np.abs(theta[top])):
                break
        basis[k + 1] = w / beta[k]
    values = np.maximum(theta[top], 0.0)
    vectors = basis[:steps].T @ S[:, top]
    return np.ascontiguousarray(vectors * np.sqrt(values))


@nb.njit(cache=True, nogil=True, fastmath=_FAST)
def _orthogonalize(w, basis, k):
    """w <- w minus its projections on basis[:k] (orthonormal rows), twice (classical Gram-Schmidt, repeated)."""
    n = w.shape[0]
    for _ in range(2):
        for r in range(k):
            row = basis[r]
            c = 0.0
            for j in range(n):
                c += w[j] * row[j]
            for j in range(n):
                w[j] -= c * row[j]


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


def _smacof(D, X, iterations, tol, W, single=None, denom=None):
    """The SMACOF loop from X; `single` is D's float32 lower triangle for the single-precision path, or None.

    `denom` is sum_{i<j} D_ij^2 when the caller has it (`lower_single`).
    """
    n, dim = X.shape
    denom = _half_sum_sq(D) if denom is None else float(denom)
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
        bounds = pair_balanced_bounds(n, 4 * nb.get_num_threads())
        sums = np.empty((len(bounds) - 1, 4, n), dtype=np.float64 if single is None else np.float32)
        partial = np.empty(len(bounds) - 1)
        # The kernel's input and next input: float32 copies, or (double) the float64 arrays themselves.
        Xs, Ys = (Xc, Yc) if single is None else (Xc.astype(np.float32), np.empty((3, n), dtype=np.float32))
    Y = np.empty_like(X)
    converged = False
    it = 0
    raw = math.nan
    d2 = None  # sum of squared embedded distances of the final points, when a stress pass gave it
    for it in range(iterations + 1):
        if columnar:
            if it == iterations:
                raw, d2 = _stress_kernel(D, np.ascontiguousarray(Xc[:dim].T))
            else:
                raw = _guttman3(D if single is None else single, Xs, Yc, Ys, bounds, sums, partial)
        elif it == iterations:
            if W is None:
                raw, d2 = _stress_kernel(D, X)
            else:
                raw, _ = _weighted_stress(D, X, Wc)
        elif W is None:
            raw = guttman_kernel(D, X, Y)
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
                Xs, Ys = (Xc, Yc) if single is None else (Ys, Xs)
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
    if d2 is None:
        _, d2 = _stress_kernel(D, points)  # (translation-invariant: same as for X)
    return Embedding(points=points, stress=raw / denom, raw_stress=raw, stress_d=raw / d2 if d2 > 0 else math.inf,
                     iterations=done, converged=converged, history=history, space=f"r{dim}", radius=math.inf,
                     meta={"objective": "raw stress (eq. 3)", "method": "SMACOF (Guttman transform)",
                           "tol": tol, "weighted": W is not None,
                           "precision": "single" if columnar and single is not None else "double"})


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
def _matrix_checks(D):
    """(NaN count, inf count, negative count, max |diagonal|, max finite entry, max |D - D.T|) in one pass.

    Row blocks of 64 in parallel; each reads its tiles D[I, J] and D[J, I] (J >= I)
    together, so the transposed reads stay in cache and every entry is visited once.
    """
    n = D.shape[0]
    tile = 64
    n_tiles = (n + tile - 1) // tile
    stats = np.zeros((n_tiles, 6))
    for bi in nb.prange(n_tiles):
        _block_checks(D, bi, tile, stats[bi])
    return (int(stats[:, 0].sum()), int(stats[:, 1].sum()), int(stats[:, 2].sum()), stats[:, 3].max(),
            stats[:, 4].max(), stats[:, 5].max())


@nb.njit(cache=True, nogil=True)
def _block_checks(D, bi, tile, out):
    """`_matrix_checks` for the rows of block `bi` against blocks >= bi; writes the six statistics to `out`."""
    n = D.shape[0]
    n_tiles = (n + tile - 1) // tile
    i0 = bi * tile
    i1 = min(n, i0 + tile)
    c_nan = 0
    c_inf = 0
    c_neg = 0
    m_diag = 0.0
    m_big = 0.0
    m_asym = 0.0
    for i in range(i0, i1):
        a = abs(D[i, i])
        if not a <= m_diag:  # also NaN
            m_diag = a if a == a else np.inf
    for bj in range(bi, n_tiles):
        j0 = bj * tile
        j1 = min(n, j0 + tile)
        for i in range(i0, i1):
            for j in range(max(j0, i), j1):
                a = D[i, j]
                b = D[j, i]
                if not (0.0 <= a < np.inf and 0.0 <= b < np.inf):  # rare: classify the bad entries
                    for k in range(1 if i == j else 2):
                        v = a if k == 0 else b
                        if v != v:
                            c_nan += 1
                        elif v == np.inf or v == -np.inf:
                            c_inf += 1
                        elif v < 0.0:
                            c_neg += 1
                        if v < np.inf:  # finite negatives still count for the scale
                            m_big = max(m_big, v)
                    continue
                m_big = max(m_big, max(a, b))
                m_asym = max(m_asym, abs(a - b))
    out[0] = c_nan
    out[1] = c_inf
    out[2] = c_neg
    out[3] = m_diag
    out[4] = m_big
    out[5] = m_asym


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def _squared_matvec(D, u, bounds, sums):
    """(D * D) @ u for a symmetric D, reading only its lower triangle (see `_guttman3` for the chunking)."""
    n = D.shape[0]
    n_chunks = bounds.shape[0] - 1
    for c in nb.prange(n_chunks):
        col = sums[c]
        for j in range(n):
            col[j] = 0.0
        for i in range(bounds[c], bounds[c + 1]):
            ui = u[i]
            acc = 0.0
            row = D[i]
            for j in range(i):
                sq = row[j] * row[j]
                acc += sq * u[j]
                col[j] += sq * ui
            col[i] += acc
    out = np.empty(n)
    for i in nb.prange(n):
        t = 0.0
        for c in range(n_chunks):
            t += sums[c, i]
        out[i] = t
    return out


def pair_balanced_bounds(n: int, chunks: int) -> np.ndarray:
    """(k + 1,) int64 row bounds splitting the lower-triangle pairs (row i has i of them) into k equal shares.

    Inner cuts have the parity of n, so every chunk holds whole row pairs (a, a + 1) ending at
    n - 1 (`_guttman3`).
    """
    chunks = max(1, min(int(chunks), n))
    pairs = np.cumsum(np.arange(n, dtype=np.float64))
    cuts = np.searchsorted(pairs, pairs[-1] * np.arange(1, chunks) / chunks)
    cuts = np.maximum(cuts - (cuts - n) % 2, 0)
    return np.unique(np.r_[0, cuts, n]).astype(np.int64)


@nb.njit(cache=True, parallel=True, nogil=True)
def lower_single(D):
    """((n, n) float32 with D's strict lower triangle (upper unset), sum_{i>j} D_ij^2 in float64).

    The single-precision transform and the MDS start read only that triangle; the sum (the
    stress normalization) comes with the same pass over D.
    """
    n = D.shape[0]
    out = np.empty((n, n), dtype=np.float32)
    sq = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        for j in range(i):
            v = D[i, j]
            out[i, j] = v
            s += v * v
        sq[i] = s
    return out, sq.sum()


@nb.njit(cache=True, inline="always", fastmath=_FAST_SINGLE)
def _pair_terms(dx, dy, dz, delta, zero, one):
    """(delta / d, d - delta) of one pair from its coordinate differences; the ratio is 0 for coincident points."""
    d2 = dx * dx + dy * dy + dz * dz
    inv = one / math.sqrt(d2) if d2 > zero else zero
    return delta * inv, d2 * inv - delta


@nb.njit(cache=True, parallel=True, fastmath=_FAST_SINGLE, nogil=True)
def _guttman3(D, X, Y, Xnext, bounds, sums, partial):
    """Y = (1/n) B(X) X for points in (at most) 3 coordinates held as rows of X (3, n); returns the raw stress of X.

    B is symmetric, so each pair i > j is visited once (the lower triangle of D: half the
    square roots, half the reads of D) and its ratio delta / d goes to both rows: row i's
    sums in registers, row j's into the chunk's own column sums ``sums[chunk]`` (4, n),
    added up over chunks at the end (no write is shared between threads). `bounds` (k + 1,)
    splits the rows into k chunks of equal pair counts (`pair_balanced_bounds`); `partial`
    (k,) is scratch. The inner loop starts at j = 0 (aligned) and is branch-free, so it
    vectorizes.

    One kernel, two precisions, by the dtype of X, Xnext and `sums` (D float32 or float64):
    float32 runs 8 lanes with 1 / d by rsqrt and a Newton step ('afn'); float64 is the
    reference (Xnext may then be Y itself). The sums over chunks, Y and the stress over rows
    are float64; Xnext receives Y in X's dtype, the next iteration's input.
    """
    n = X.shape[1]
    n_chunks = bounds.shape[0] - 1
    X0 = X[0]
    X1 = X[1]
    X2 = X[2]
    zero = np.zeros(1, dtype=X.dtype)[0]
    one = np.ones(1, dtype=X.dtype)[0]
    for c in nb.prange(n_chunks):
        col_r = sums[c, 0]
        col_x = sums[c, 1]
        col_y = sums[c, 2]
        col_z = sums[c, 3]
        for j in range(n):
            col_r[j] = zero
            col_x[j] = zero
            col_y[j] = zero
            col_z[j] = zero
        s = 0.0
        # Rows in pairs (a, b = a + 1): the pair shares the loads of X[:, j] and halves the
        # column-sum loads and stores per pair (measured 6.3 -> 4.8 CPU-ms per float32 iteration
        # at n = 2411). Pairs end at row n - 1, so for odd n row 0 (which has no pair j < 0) is
        # left out; `pair_balanced_bounds` cuts only where a pair starts.
        for a in range(bounds[c] + (bounds[c] - n) % 2, bounds[c + 1], 2):
            b = a + 1
            xa = X0[a]
            ya = X1[a]
            za = X2[a]
            xb = X0[b]
            yb = X1[b]
            zb = X2[b]
            ra = zero
            axa = zero
            aya = zero
            aza = zero
            rb = zero
            axb = zero
            ayb = zero
            azb = zero
            sab = zero
            row_a = D[a]
            row_b = D[b]
            for j in range(a):
                xj = X0[j]
                yj = X1[j]
                zj = X2[j]
                r1, e = _pair_terms(xa - xj, ya - yj, za - zj, row_a[j], zero, one)
                r2, f = _pair_terms(xb - xj, yb - yj, zb - zj, row_b[j], zero, one)
                sab += e * e + f * f
                ra += r1
                axa += r1 * xj
                aya += r1 * yj
                aza += r1 * zj
                rb += r2
                axb += r2 * xj
                ayb += r2 * yj
                azb += r2 * zj
                col_r[j] += r1 + r2
                col_x[j] += r1 * xa + r2 * xb
                col_y[j] += r1 * ya + r2 * yb
                col_z[j] += r1 * za + r2 * zb
            # The pair (b, a) itself.
            r, e = _pair_terms(xb - xa, yb - ya, zb - za, row_b[a], zero, one)
            sab += e * e
            ra += r
            axa += r * xb
            aya += r * yb
            aza += r * zb
            rb += r
            axb += r * xa
            ayb += r * ya
            azb += r * za
            col_r[b] += rb
            col_x[b] += axb
            col_y[b] += ayb
            col_z[b] += azb
            col_r[a] += ra
            col_x[a] += axa
            col_y[a] += aya
            col_z[a] += aza
            s += sab
        partial[c] = s
    inv_n = 1.0 / n
    for i in nb.prange(n):
        rsum = 0.0
        ax = 0.0
        ay = 0.0
        az = 0.0
        for c in range(n_chunks):
            rsum += sums[c, 0, i]
            ax += sums[c, 1, i]
            ay += sums[c, 2, i]
            az += sums[c, 3, i]
        y0 = (rsum * X0[i] - ax) * inv_n
        y1 = (rsum * X1[i] - ay) * inv_n
        y2 = (rsum * X2[i] - az) * inv_n
        Y[0, i] = y0
        Y[1, i] = y1
        Y[2, i] = y2
        Xnext[0, i] = y0
        Xnext[1, i] = y1
        Xnext[2, i] = y2
    return partial.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def guttman_kernel(D, X, Y):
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
    """(raw stress, sum d^2) over the pairs j < i (the lower triangle) for Euclidean points X."""
    n, m = X.shape
    partial = np.zeros(n)
    pd2 = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        q = 0.0
        for j in range(i):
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
