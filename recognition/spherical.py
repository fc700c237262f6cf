"""Spherical multidimensional scaling: canonical forms in S^3 and canonical-image domains on S^2.

Both work on the unit sphere with the input distances divided by the radius R
(paper Sec. IV-B, V); results are scaled back to |x| = R, mm.

Objectives (delta = input distance / R, d_ij = arc length between unit vectors x_i, x_j):

- S^3 (`embed_s3`): the normalized stress of the paper's eq. 12,
  sigma = A / B, A = sum_{i<j} (d_ij - delta_ij)^2, B = sum_{i<j} d_ij^2.
- S^2 (`embed_s2`): the raw stress (eq. 3 with the S^2 distance of eq. 16),
  A in mm^2 after scaling by R^2, one point (the nose tip) fixed at the north pole.

Distances and gradient, derived here (the printed eqs. 11, 14, 15 have typos).
For unit vectors with chord rho = |x_i - x_j| the arc is d_ij = 2 asin(rho / 2)
(no cancellation for close points, unlike arccos<x_i, x_j>, where the cosine rounds
to 1; evaluated by a branch-free polynomial so the pair loop vectorizes). With
c = <x_i, x_j> = 1 - rho^2 / 2 and u = x_j - c x_i (x_j's component tangent at
x_i), |u| = sin d_ij, and the derivative of d_ij along the sphere at x_i is the
unit tangent vector -u / |u| (moving x_i away from x_j): bounded as d -> 0 and
d -> pi. Hence the Riemannian gradients at x_k

    grad A = 2 sum_j (d_kj - delta_kj) (-u_kj / |u_kj|)
    grad B = 2 sum_j d_kj (-u_kj / |u_kj|)
    grad sigma = (grad A - sigma grad B) / B      (quotient rule on sigma = A / B).

Optimization:

1. Optional (off by default, `CHORD_ITERATIONS`): a chordal majorization warm start, the
   SMACOF majorizer of sum (|x_i - x_j| - 2 sin(delta_ij / 2))^2, minimized per point
   over the unit sphere by normalizing (sqrt only, no arc functions).
2. L-BFGS (in-house two-loop recursion, Armijo backtracking) on the true objective, over
   unconstrained y in R^(n x m) with x = y / |y|: the chain rule through the normalization
   is the tangent projection divided by |y|, so the Euclidean gradient in y is
   (I - x x^T) grad / |y|. The objective and gradient are one fused numba pass over all
   pairs (one square root, one reciprocal square root and an Estrin polynomial per pair), in
   float32, per-point sums in float32 and totals in float64 (8 lanes per AVX2 vector instead
   of 4; objective within 4e-8 relative and gradient within 1e-6 of the float64 kernel, far
   below the stopping tolerance). The full square of pairs, not the half triangle: the
   triangle needs the j-side sums written per pair, and numba's loops with several written
   arrays do not vectorize (LLVM gives up on the runtime alias checks), measured 12.7 vs
   3.4 ns per pair. The reported stresses are recomputed in float64. It stops
   when an iteration lowers the objective by less than `tol` relative to its start value
   (the objective is scaled to 1 at the start).

Initialization (`default_init`): S^3 from the classical-MDS R^3 form mapped by the exponential map at
the pole, x = (sin(|p|/R) p/|p|, cos(|p|/R)) with p centred; S^2 by the
azimuthal equidistant map around the anchor: colatitude = geodesic distance from
the anchor / R, azimuth from a 2D MDS of the face centred on the anchor.
"""

from __future__ import annotations

import math
import time

import numba as nb
import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.smacof import Embedding, check_distance_matrix, classical_mds, embed_euclidean

# Default stopping rule: relative decrease of the objective per L-BFGS iteration.
DEFAULT_TOL = 1e-5
DEFAULT_ITERATIONS = 300
# The chordal majorization that precedes L-BFGS: at most this many steps, stopping when a
# step lowers the chordal stress by less than CHORD_TOL (relative).
# Measured on N = 2500 face crops (R = 75 and 150 mm, S^2 at 90 mm): from the exponential-map
# start L-BFGS alone reached the same stress (within 0.02 %) with less work, so the stage is off
# by default (kept for starts far from the optimum: pass chord_budget to _optimize).
CHORD_ITERATIONS = 0
CHORD_TOL = 1e-4
# Iterations of the R^3 / R^2 SMACOF that refine the classical-MDS initialization when none is given.
# Measured on an N = 2500 db30 crop (R = 90 mm): 0 / 5 / 10 / 20 SMACOF iterations gave final S^3
# stresses within 0.03 % of each other after 34-38 L-BFGS iterations, and SMACOF's cost (0.36 CPU-s
# for 20) bought none of it back, so the start is classical MDS alone.
INIT_SMACOF_ITERATIONS = 0
# L-BFGS memory (pairs of steps and gradient changes kept).
LBFGS_MEMORY = 12
# Backtracking steps before the line search gives up, and the relative decrease per iteration
# below which the float32 objective (4e-8 relative rounding) cannot tell progress from noise:
# with tol=None the optimizer stops there instead of spending the budget on failed line searches
# (measured: 40-iteration S^2 runs cost 10x a converged one without this floor).
LINE_SEARCH_TRIES = 20
RESOLUTION = 1e-9
# Starts never put a point farther than this arc (rad) from the pole: at pi every point farther
# away (a face larger than pi R, e.g. an open mouth at R = 75 mm) would land on the one antipode,
# where arcs are not differentiable, and the first line search found no descent (db30 sweep: 4 of
# 240 S^2 embeddings at R = 75 mm, 54 at 50 mm).
ANTIPODE_CAP = 0.9 * math.pi
# Pairs closer to antipodal than cos^2(d/2) < ANTIPODE_EPS contribute no gradient (its direction is
# undefined there and 1/sin d explodes); their stress still counts.
ANTIPODE_EPS = 1e-6
# Reassociation and contraction only (no 'nnan'/'ninf': the kernels rely on exact guards).
_FAST = {"reassoc", "contract", "arcp", "nsz"}


def embed_s3(D, *, radius: float, iterations: int = DEFAULT_ITERATIONS, tol: float | None = DEFAULT_TOL,
             init=None) -> Embedding:
    """Embed distances into the 3-sphere of radius R by minimizing the normalized stress (eq. 12).

    Parameters
    ----------
    D : (n, n) float, mm
        Symmetric finite geodesic distances with zero diagonal.
    radius : float, mm
        Sphere radius R > 0 (finite; R -> inf is `facescan.recognition.smacof.embed_euclidean`).
    iterations : int
        Maximum L-BFGS iterations.
    tol : float or None
        Stop when the relative decrease of sigma over an iteration falls below `tol`
        (None: run until `iterations`, until L-BFGS finds no descent, or until the decrease
        falls below the float32 objective's resolution, `RESOLUTION`).
    init : (n, 3) float mm (an R^3 form, mapped onto the sphere) or (n, 4) float (points on
        or near the sphere, projected), or None (R^3 SMACOF, then mapped).

    Returns
    -------
    Embedding
        ``points`` (n, 4) float64 mm with |x| = R; ``space`` 's3'; ``stress_d`` is the
        minimized eq. 12; ``stress`` the same residual normalized by sum delta^2.
    """
    D = check_distance_matrix(D)
    radius = _check_radius(radius)
    n = len(D)
    if init is None:
        init = default_init(D, dim=3)
    init = np.asarray(init, dtype=np.float64)
    if init.shape == (n, 3) and np.isfinite(init).all():
        X0 = exp_map_at_pole(init, radius=radius)
    elif init.shape == (n, 4) and np.isfinite(init).all():
        X0 = _unit_rows(init)
    else:
        raise FacescanError(f"init must be a finite (n, 3) R^3 form or (n, 4) S^3 points for n = {n}, "
                            f"got shape {init.shape}")
    return _optimize(D, X0, radius=radius, normalized=True, anchor=None, iterations=iterations, tol=tol,
                     space="s3")


def embed_s2(D, *, radius: float, anchor: int, iterations: int = DEFAULT_ITERATIONS,
             tol: float | None = DEFAULT_TOL, init=None) -> Embedding:
    """Embed distances into the 2-sphere of radius R, raw stress, `anchor` fixed at the north pole.

    Parameters
    ----------
    D : (n, n) float, mm
        Symmetric finite geodesic distances with zero diagonal.
    radius : float, mm
        Sphere radius R > 0, finite.
    anchor : int
        Index of the point held at the north pole (0, 0, R) (the nose tip).
    iterations, tol : as in `embed_s3`.
    init : (n, 2) float mm (a planar map, centred on the anchor and mapped azimuthally
        equidistantly), (n, 3) float (points on or near the sphere, projected), or None.

    Returns
    -------
    Embedding
        ``points`` (n, 3) float64 mm with |x| = R, points[anchor] = (0, 0, R); ``space`` 's2';
        ``raw_stress`` (mm^2) is the minimized objective.
    """
    D = check_distance_matrix(D)
    radius = _check_radius(radius)
    n = len(D)
    if isinstance(anchor, bool) or not isinstance(anchor, (int, np.integer)) or not 0 <= anchor < n:
        raise FacescanError(f"anchor must be a point index in 0..{n - 1} (the nose tip of this surface), "
                            f"got {anchor!r}")
    anchor = int(anchor)
    if init is None:
        init = default_init(D, dim=2)
    init = np.asarray(init, dtype=np.float64)
    if init.shape == (n, 2) and np.isfinite(init).all():
        X0 = azimuthal_map(init, D[anchor], anchor=anchor, radius=radius)
    elif init.shape == (n, 3) and np.isfinite(init).all():
        X0 = _rotate_to_pole(_unit_rows(init), anchor)
    else:
        raise FacescanError(f"init must be a finite (n, 2) planar map or (n, 3) S^2 points for n = {n}, "
                            f"got shape {init.shape}")
    return _optimize(D, X0, radius=radius, normalized=False, anchor=anchor, iterations=iterations, tol=tol,
                     space="s2")


def default_init(D, *, dim: int) -> np.ndarray:
    """The embedders' default start: classical MDS into R^dim, refined by INIT_SMACOF_ITERATIONS of SMACOF.

    D : (n, n) float64 mm, checked. Returns (n, dim) float64 mm (dim 3 for S^3, 2 for S^2).
    """
    if INIT_SMACOF_ITERATIONS > 0:
        return embed_euclidean(D, dim=dim, iterations=INIT_SMACOF_ITERATIONS, tol=1e-5).points
    return classical_mds(D, dim=dim)


def exp_map_at_pole(points, *, radius: float) -> np.ndarray:
    """Map a centred R^m form onto the unit sphere S^m in R^(m+1) by the exponential map at the pole.

    Parameters
    ----------
    points : (n, m) float, mm (centred here by the mean)
    radius : float, mm

    Returns
    -------
    (n, m + 1) float64 unit vectors; distances from the centroid are preserved as arcs (x R).
    """
    p = np.asarray(points, dtype=np.float64)
    p = p - p.mean(axis=0)
    r = np.linalg.norm(p, axis=1)
    angle = np.minimum(r / radius, ANTIPODE_CAP)
    with np.errstate(invalid="ignore", divide="ignore"):
        direction = np.where(r[:, None] > 0, p / r[:, None], 0.0)
    return np.column_stack([np.sin(angle)[:, None] * direction, np.cos(angle)])


def azimuthal_map(plane, from_anchor, *, anchor: int, radius: float) -> np.ndarray:
    """Azimuthal equidistant map around the anchor: (n, 3) unit vectors, anchor at the north pole.

    Parameters
    ----------
    plane : (n, 2) float, mm
        A planar map of the face; only the azimuth of p - p[anchor] is used.
    from_anchor : (n,) float, mm
        Geodesic distance of each point from the anchor (colatitude x R).
    """
    p = np.asarray(plane, dtype=np.float64)
    p = p - p[anchor]
    azimuth = np.arctan2(p[:, 1], p[:, 0])
    colatitude = np.minimum(np.asarray(from_anchor, dtype=np.float64) / radius, ANTIPODE_CAP)
    X = np.column_stack([np.sin(colatitude) * np.cos(azimuth), np.sin(colatitude) * np.sin(azimuth),
                         np.cos(colatitude)])
    X[anchor] = (0.0, 0.0, 1.0)
    return X


def sphere_stress(D, points, *, radius: float) -> tuple[float, float, float]:
    """(raw mm^2, stress = raw / sum delta^2, stress_d = raw / sum d^2) of points on a sphere of radius R.

    points : (n, m) float, mm; projected onto the sphere |x| = radius first.
    """
    D = check_distance_matrix(D)
    radius = _check_radius(radius)
    X = np.ascontiguousarray(_unit_rows(points).T)
    A, B = sphere_value(X, D, 1.0 / radius)
    return A * radius ** 2, A / _half_sum_sq(D / radius), A / B if B > 0 else math.inf


# ----------------------------------------------------------------------------- internals

def _check_radius(radius):
    try:
        value = float(radius)
    except (TypeError, ValueError):
        raise FacescanError(f"radius must be a number in mm, got {radius!r}") from None
    if not value > 0:
        raise FacescanError(f"the sphere radius must be > 0 mm, got {radius!r}")
    if not math.isfinite(value):
        raise FacescanError("an infinite radius is the Euclidean embedding: use facescan.recognition.smacof.embed_euclidean "
                            "(dim=3 for S^3's limit R^3, dim=2 for S^2's limit R^2)")
    return value


def _unit_rows(X):
    X = np.asarray(X, dtype=np.float64)
    norms = np.linalg.norm(X, axis=1)
    if not (norms > 0).all():
        raise FacescanError("init points on the sphere must be non-zero vectors")
    return X / norms[:, None]


def _rotate_to_pole(X, anchor):
    """Rotate unit vectors (n, 3) so that X[anchor] is the north pole (Rodrigues)."""
    a = X[anchor]
    pole = np.array([0.0, 0.0, 1.0])
    v = np.cross(a, pole)
    s = np.linalg.norm(v)
    c = float(a @ pole)
    if s < 1e-12:
        return X if c > 0 else X * np.array([1.0, -1.0, -1.0])
    K = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    R = np.eye(3) + K + K @ K * ((1 - c) / s ** 2)
    Y = X @ R.T
    Y[anchor] = pole
    return Y


def _half_sum_sq(D):
    return 0.5 * float(np.einsum("ij,ij->", D, D))


def _chordal_stage(Dn, X0, anchor, budget, tol):
    """Cheap start: majorize the chordal stress on the sphere (sqrt only, no arc functions).

    Chords 2 sin(d/2) order pairs like arcs, so this lands near the arc-stress optimum in
    a few dozen cheap steps; L-BFGS on the true objective then needs few evaluations.
    Returns (points (n, m) unit vectors, steps taken).
    """
    n, m = X0.shape
    T = _chord_targets(Dn)
    X = np.zeros((4, n))
    X[:m] = X0.T
    Y = np.zeros((4, n))
    previous = math.inf
    steps = 0
    for steps in range(1, budget + 1):
        stress = _chordal_step(T, X[0], X[1], X[2], X[3], Y[0], Y[1], Y[2], Y[3], anchor)
        X, Y = Y, X
        if previous < math.inf and (previous - stress) <= tol * previous:
            break
        previous = stress
    return np.ascontiguousarray(X[:m].T), steps


def _optimize(D, X0, *, radius, normalized, anchor, iterations, tol, space,
              chord_budget=CHORD_ITERATIONS, chord_tol=CHORD_TOL):
    if not isinstance(iterations, (int, np.integer)) or iterations < 0:
        raise FacescanError(f"iterations must be a non-negative integer, got {iterations!r}")
    if tol is not None and not (isinstance(tol, (int, float)) and math.isfinite(tol) and tol > 0):
        raise FacescanError(f"tol must be a positive number or None, got {tol!r}")
    started = time.perf_counter()
    n, m = X0.shape
    # One pass over D: the float32 scaled copy the kernel reads, and the stress normalization
    # sum delta^2 / 2 in float64 (a float64 D / R, its float32 copy and the sum took three).
    Dn32, denom = scaled_single(D, 1.0 / radius)
    columns32 = np.empty((m, n), dtype=np.float32)
    columns = np.empty((m, n))
    grad_a = np.empty((m, n))
    grad_b = np.empty((m, n))
    anchor_value = -1 if anchor is None else anchor
    evaluations = [0]
    # The objective is scaled to 1 at the start point, so L-BFGS's absolute decrease test is
    # relative to the start value.
    scale = [1.0]
    last = {"y": None, "A": 0.0, "B": 0.0, "f": 0.0}

    def objective(y):
        Y = y.reshape(m, n)
        norms = np.sqrt(np.einsum("kn,kn->n", Y, Y))
        np.divide(Y, norms, out=columns)
        columns32[:] = columns
        A, B = _sphere_value_grad32(columns32, Dn32, grad_a, grad_b)
        evaluations[0] += 1
        if normalized:
            f = A / B
            g = (grad_a - f * grad_b) / B
        else:
            f = A
            g = grad_a.copy()
        last.update(y=y, A=A, B=B, f=f)
        # Chain rule through x = y / |y|: tangent projection, divided by |y|.
        g -= columns * np.einsum("kn,kn->n", g, columns)
        g /= norms
        if anchor_value >= 0:
            g[:, anchor_value] = 0.0
        return f, g.ravel()

    chord_iterations = 0
    if chord_budget > 0:
        X0, chord_iterations = _chordal_stage(D / radius, X0, anchor_value, chord_budget, chord_tol)
    y0 = np.ascontiguousarray(X0.T).ravel()
    f0, grad0 = objective(y0)
    scale[0] = 1.0 / f0 if f0 > 0 else 1.0
    history = [_history_row(f0, radius, denom, last["A"])]

    def record(A, f):
        history.append((A * radius ** 2, f, A / denom))

    if iterations > 0:
        y_final, nit, status, message = _lbfgs(objective, y0, f0 * scale[0], grad0 * scale[0], last, record,
                                               iterations=int(iterations), tol=tol, scale=scale[0])
    else:
        y_final, nit, status, message = y0, 0, 1, "no iterations asked for"
    Y = y_final.reshape(m, n)
    U = (Y / np.sqrt(np.einsum("kn,kn->n", Y, Y))).T.copy()
    if anchor is not None:
        U[anchor] = (0.0, 0.0, 1.0)
    A, B = sphere_value(np.ascontiguousarray(U.T), D, 1.0 / radius)  # the reported stresses in float64
    iterations_done = nit
    # The relative rule, checked on the history too.
    converged = False
    if tol is not None and len(history) >= 2:
        previous, last = history[-2][1 if normalized else 0], history[-1][1 if normalized else 0]
        converged = bool(previous > 0 and (previous - last) / previous < tol) or \
            (status == 0 and iterations_done < iterations)
    raw = A * radius ** 2
    return Embedding(points=U * radius, stress=A / denom, raw_stress=raw, stress_d=A / B if B > 0 else math.inf,
                     iterations=iterations_done, converged=converged,
                     history=np.array([(h[0], h[2]) for h in history], dtype=np.float64),
                     space=space, radius=radius,
                     meta={"objective": "normalized stress (eq. 12)" if normalized else "raw stress (eq. 3, 16)",
                           "method": "L-BFGS on x = y/|y|", "tol": tol, "evaluations": evaluations[0],
                           "objective_history": [float(h[1]) for h in history],
                           "chordal_steps": chord_iterations,
                           "optimizer_message": message, "anchor": anchor,
                           "seconds": time.perf_counter() - started})


def _lbfgs(objective, y0, f0, g0, last, record, *, iterations, tol, scale, memory=LBFGS_MEMORY):
    """Minimize by L-BFGS (two-loop recursion) with a backtracking Armijo line search.

    The objective is scaled by `scale` (1 at the start point), so the stopping rule
    "an iteration lowers f by less than `tol`" is relative to the start value. Every
    accepted step lowers f (the history is monotone). An in-house loop rather than
    scipy's L-BFGS-B: at n = 2500 on 2 cores shared with other work, L-BFGS-B spent about
    as much CPU time outside the objective as in it (`python3 benchmarks/bench_sphere.py --timing`). Returns (y, iterations, status, message); status 0 = tolerance
    met, 1 = iteration budget used, 2 = no descent found.
    """
    # Dot products by a small compiled loop, not BLAS: OpenBLAS threads a 10^4-long ddot and,
    # with the cores busy, its waiting threads cost more CPU than the objective.
    y = y0.copy()
    f, g = f0, g0.copy()
    # The newest `count` (step, gradient change) pairs in ring buffers, slot `head` next to fill;
    # the two-loop recursion over them is one compiled call (as Python loops over lists of
    # arrays it cost ~0.4 ms of single-threaded time per iteration).
    steps_mem, changes_mem = np.empty((memory, y.size)), np.empty((memory, y.size))
    rho_mem = np.empty(memory)
    count = head = 0
    step = 1.0 / max(float(np.sqrt(_dot(g, g))), 1e-300)     # first step: unit length along -g
    for it in range(1, iterations + 1):
        p = _two_loop(g, steps_mem, changes_mem, rho_mem, count, head)   # p = -H g
        slope = _dot(g, p)
        if not slope < 0:                                # lost descent: restart from steepest descent
            count = 0
            p = -g
            slope = _dot(g, p)
            step = 1.0 / max(float(np.sqrt(-slope)), 1e-300)
        accepted = False
        for _ in range(LINE_SEARCH_TRIES):
            y_new = y + step * p
            f_new, g_new = objective(y_new)
            f_new *= scale
            if f_new <= f + 1e-4 * step * slope:
                accepted = True
                break
            step *= 0.5 if f_new < 10 * f else 0.1
        if not accepted:
            return y, it - 1, 2, "line search found no descent"
        g_new = g_new * scale
        s_k = y_new - y
        t_k = g_new - g
        curvature = _dot(s_k, t_k)
        if curvature > 1e-12 * float(np.sqrt(_dot(s_k, s_k) * _dot(t_k, t_k))):
            steps_mem[head], changes_mem[head], rho_mem[head] = s_k, t_k, 1.0 / curvature
            head = (head + 1) % memory
            count = min(count + 1, memory)
        decrease = f - f_new
        y, f, g = y_new, f_new, g_new
        record(last["A"], last["f"])
        step = 1.0
        if decrease < (tol if tol is not None else RESOLUTION):
            return y, it, 0, "relative decrease below tol" if tol is not None else "decrease below float32 resolution"
    return y, iterations, 1, "iteration budget used"


def _history_row(f, radius, denom, A):
    """(raw mm^2, objective, stress normalized by sum delta^2) from the kernel's A (unit sphere)."""
    return A * radius ** 2, f, A / denom


@nb.njit(cache=True, fastmath=_FAST, nogil=True)
def _two_loop(g, steps, changes, rho, count, head):
    """p = -H g, H the L-BFGS inverse-Hessian estimate from the `count` newest pairs (1-D float64 out).

    steps, changes : (memory, N) ring buffers of s_k = y_k+1 - y_k and t_k = g_k+1 - g_k, the
    newest in slot head - 1; rho : (memory,) 1 / <s_k, t_k>. The initial H is <s, t> / <t, t>
    of the newest pair (Nocedal & Wright, eq. 7.20).
    """
    memory, size = steps.shape
    q = g.copy()
    alphas = np.empty(max(count, 1))
    for k in range(count):                               # newest first
        slot = (head - 1 - k + memory) % memory
        a = rho[slot] * _dot(steps[slot], q)
        alphas[k] = a
        t = changes[slot]
        for i in range(size):
            q[i] -= a * t[i]
    if count > 0:
        newest = (head - 1 + memory) % memory
        gamma = _dot(steps[newest], changes[newest]) / _dot(changes[newest], changes[newest])
        for i in range(size):
            q[i] *= gamma
    for k in range(count - 1, -1, -1):                   # oldest first
        slot = (head - 1 - k + memory) % memory
        b = alphas[k] - rho[slot] * _dot(changes[slot], q)
        s = steps[slot]
        for i in range(size):
            q[i] += b * s[i]
    for i in range(size):
        q[i] = -q[i]
    return q


@nb.njit(cache=True, fastmath=_FAST, nogil=True)
def _dot(a, b):
    """Dot product of two 1-D float64 arrays (vectorized, single thread)."""
    total = 0.0
    for i in range(a.shape[0]):
        total += a[i] * b[i]
    return total


@nb.njit(cache=True, parallel=True, nogil=True)
def _chord_targets(Dn):
    """(n, n) chord lengths 2 sin(delta / 2) of unit-sphere arcs delta (capped at pi)."""
    n = Dn.shape[0]
    T = np.empty((n, n))
    for i in nb.prange(n):
        for j in range(n):
            T[i, j] = 2.0 * math.sin(0.5 * min(Dn[i, j], math.pi))
    return T


@nb.njit(cache=True, parallel=True, fastmath={"reassoc", "contract", "arcp", "nsz"}, nogil=True)
def _chordal_step(T, X0, X1, X2, X3, Y0, Y1, Y2, Y3, anchor):
    """One majorization step of the chordal stress sum (|x_i - x_j| - T_ij)^2 on the unit sphere.

    Per point, the SMACOF majorizer sum_j |x - (x_j + T_ij (x_i - x_j) / |x_i - x_j|)|^2 is
    minimized over unit x by normalizing the sum of those targets (all points at once, Jacobi
    style). Coordinates as four contiguous columns (zero-padded for S^2) so the j-loop vectorizes.
    Returns the chordal raw stress of X (sum over i < j). `anchor` (or -1) is not moved.
    """
    n = X0.shape[0]
    partial = np.zeros(n)
    for i in nb.prange(n):
        a = X0[i]
        b = X1[i]
        c = X2[i]
        e = X3[i]
        rsum = 0.0
        s0 = 0.0
        s1 = 0.0
        s2 = 0.0
        s3 = 0.0
        stress = 0.0
        row = T[i]
        for j in range(n):
            d0 = a - X0[j]
            d1 = b - X1[j]
            d2 = c - X2[j]
            d3 = e - X3[j]
            rho = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3)
            t = row[j]
            err = rho - t
            stress += err * err
            r = t / rho if rho > 0.0 else 0.0
            rsum += r
            w = 1.0 - r
            s0 += w * X0[j]
            s1 += w * X1[j]
            s2 += w * X2[j]
            s3 += w * X3[j]
        # The j = i term added x_i (r = 0 there): take it out.
        y0 = s0 - a + rsum * a
        y1 = s1 - b + rsum * b
        y2 = s2 - c + rsum * c
        y3 = s3 - e + rsum * e
        norm = math.sqrt(y0 * y0 + y1 * y1 + y2 * y2 + y3 * y3)
        if i == anchor or norm == 0.0:
            Y0[i] = a
            Y1[i] = b
            Y2[i] = c
            Y3[i] = e
        else:
            Y0[i] = y0 / norm
            Y1[i] = y1 / norm
            Y2[i] = y2 / norm
            Y3[i] = y3 / norm
        partial[i] = stress
    return 0.5 * partial.sum()



_ASIN_COEFFICIENTS = (
    1.0000000000000233,
    0.1666666666465208,
    0.0750000029434041,
    0.04464268782823543,
    0.0303870276507736,
    0.022280657029678415,
    0.018421788854870596,
    0.00546320131315825,
    0.058862843812146154,
    -0.1767725753598769,
    0.5285654674118954,
    -0.9999693020873555,
    1.3027578399250188,
    -1.001989465864098,
    0.3728192882447433,
)


# asin(z) / z as a polynomial in u = z^2 on [0, 1/2] (Chebyshev fit, degree 14, converted to the power
# basis): relative error of asin below 3e-14 there.
@nb.njit(cache=True, inline="always")
def _asin_poly(u):
    """The float64 asin(z)/z polynomial in u = z^2, by Estrin's scheme (a short dependency chain)."""
    c = _ASIN_COEFFICIENTS
    u2 = u * u
    u4 = u2 * u2
    u8 = u4 * u4
    p0 = (c[0] + c[1] * u) + (c[2] + c[3] * u) * u2
    p1 = (c[4] + c[5] * u) + (c[6] + c[7] * u) * u2
    p2 = (c[8] + c[9] * u) + (c[10] + c[11] * u) * u2
    p3 = (c[12] + c[13] * u) + c[14] * u2
    return (p0 + p1 * u4) + (p2 + p3 * u4) * u8


@nb.njit(cache=True, inline="always")
def _arc_and_cos(r2):
    """(arc d = 2 asin(rho / 2), rho, cos(d / 2)) from the squared chord r2 of unit vectors; branch-free.

    Two square roots: rho and s = cos(d/2) = sqrt(1 - rho^2 / 4), which serves both the
    arc (asin z = pi/2 - asin s above z = 1/sqrt 2) and the gradient's sin d = rho s.
    libm's asin/atan2 do not vectorize and cost several times more here.
    """
    rho = math.sqrt(r2)
    u = 0.25 * r2
    c2 = max(1.0 - u, 1e-30)
    s = math.sqrt(c2)
    low = u <= 0.5
    z = 0.5 * rho if low else s
    a = z * _asin_poly(u if low else c2)
    return (2.0 * a if low else math.pi - 2.0 * a), rho, s


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def sphere_value_grad(X, Dn, grad_a, grad_b):
    """A = sum_{i<j} (d - delta)^2, B = sum_{i<j} d^2 and their Riemannian gradients (see module doc).

    X : (m, n) unit vectors as columns, m <= 4; grad_a, grad_b : (m, n) outputs.
    Arcs come from chords, d = 2 asin(rho / 2) with rho = |x_i - x_j| (no cancellation for
    close points). The tangent direction -u/|u| = (c x_i - x_j) / sin d with c = 1 - rho^2 / 2 and
    sin d = rho sqrt(1 - rho^2 / 4), written as ((x_i - x_j) - (rho^2 / 2) x_i) / sin d.
    """
    m, n = X.shape
    P = np.zeros((4, n))
    P[:m] = X
    X0 = P[0]
    X1 = P[1]
    X2 = P[2]
    X3 = P[3]
    pa = np.zeros(n)
    pb = np.zeros(n)
    G = np.zeros((8, n))
    for i in nb.prange(n):
        a0 = X0[i]
        a1 = X1[i]
        a2 = X2[i]
        a3 = X3[i]
        sa = 0.0
        sb = 0.0
        va0 = 0.0
        va1 = 0.0
        va2 = 0.0
        va3 = 0.0
        vb0 = 0.0
        vb1 = 0.0
        vb2 = 0.0
        vb3 = 0.0
        ha = 0.0
        hb = 0.0
        row = Dn[i]
        for j in range(n):
            d0 = a0 - X0[j]
            d1 = a1 - X1[j]
            d2 = a2 - X2[j]
            d3 = a3 - X3[j]
            r2 = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3
            d, rho, cos_half = _arc_and_cos(r2)
            e = d - row[j]
            if j == i:
                e = 0.0
            sa += e * e
            sb += d * d
            sine = rho * cos_half
            inv = 2.0 / sine if (sine > 0.0 and cos_half * cos_half > ANTIPODE_EPS) else 0.0
            ca = e * inv
            cb = d * inv
            va0 += ca * d0
            va1 += ca * d1
            va2 += ca * d2
            va3 += ca * d3
            vb0 += cb * d0
            vb1 += cb * d1
            vb2 += cb * d2
            vb3 += cb * d3
            ha += ca * 0.5 * r2
            hb += cb * 0.5 * r2
        G[0, i] = va0 - ha * a0
        G[1, i] = va1 - ha * a1
        G[2, i] = va2 - ha * a2
        G[3, i] = va3 - ha * a3
        G[4, i] = vb0 - hb * a0
        G[5, i] = vb1 - hb * a1
        G[6, i] = vb2 - hb * a2
        G[7, i] = vb3 - hb * a3
        pa[i] = sa
        pb[i] = sb
    for k in range(m):
        for i in range(n):
            grad_a[k, i] = G[k, i]
            grad_b[k, i] = G[4 + k, i]
    return 0.5 * pa.sum(), 0.5 * pb.sum()


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def sphere_value(X, D, scale):
    """(A, B) over i < j for unit vectors X (m, n) as columns, m <= 4, and delta = D * scale; float64.

    The reported stresses. One square root per pair: with u = rho^2 / 4 = sin^2(d/2), the arc is
    2 asin(sqrt u) for u <= 1/2 and pi - 2 asin(sqrt(1 - u)) above, so one root of the
    polynomial's own argument serves both (no rho, no cos(d/2)). The diagonal needs no test:
    r2 = 0 there gives d = 0, and D's diagonal is 0.
    """
    m, n = X.shape
    P = np.zeros((4, n))
    P[:m] = X
    X0 = P[0]
    X1 = P[1]
    X2 = P[2]
    X3 = P[3]
    pa = np.zeros(n)
    pb = np.zeros(n)
    for i in nb.prange(n):
        a0 = X0[i]
        a1 = X1[i]
        a2 = X2[i]
        a3 = X3[i]
        sa = 0.0
        sb = 0.0
        row = D[i]
        for j in range(n):
            d0 = a0 - X0[j]
            d1 = a1 - X1[j]
            d2 = a2 - X2[j]
            d3 = a3 - X3[j]
            u = 0.25 * ((d0 * d0 + d1 * d1) + (d2 * d2 + d3 * d3))
            low = u <= 0.5
            w = u if low else max(1.0 - u, 0.0)
            a = math.sqrt(w) * _asin_poly(w)
            d = 2.0 * a if low else math.pi - 2.0 * a
            e = d - row[j] * scale
            sa += e * e
            sb += d * d
        pa[i] = sa
        pb[i] = sb
    return 0.5 * pa.sum(), 0.5 * pb.sum()


@nb.njit(cache=True, parallel=True, nogil=True)
def scaled_single(D, scale):
    """(D * scale as (n, n) float32, sum of (D * scale)^2 / 2 in float64): one pass over D."""
    n = D.shape[0]
    out = np.empty((n, n), dtype=np.float32)
    sq = np.zeros(n)
    for i in nb.prange(n):
        s = 0.0
        for j in range(n):
            v = D[i, j] * scale
            out[i, j] = v
            s += v * v
        sq[i] = s
    return out, 0.5 * sq.sum()


# asin(z) / z as a polynomial in u = z^2 on [0, 1/2] for the float32 kernel (Chebyshev fit, degree 8,
# in the power basis): relative error 6e-9, below float32 rounding (6e-8).
_ASIN32_COEFFICIENTS = tuple(np.float32(c) for c in (
    1.0000000050248827, 0.16666578775688579, 0.07503730543840799, 0.043977320467709455, 0.036501366920194914,
    -0.009285261113212241, 0.11148477571675894, -0.13961942458142432, 0.12518232687214173))
_F32 = np.float32


@nb.njit(cache=True, inline="always")
def _asin_poly32(u):
    """The float32 asin(z)/z polynomial in u = z^2, by Estrin's scheme.

    Estrin rather than Horner: the degree-8 Horner chain (eight dependent FMAs, 5 cycles each
    on this Zen 1 machine) was the longest latency in the pair loop, whose ~180 micro-ops per
    8 pairs fill the reorder buffer, so a shorter chain runs more pairs at once (measured:
    20.9 vs 23.9 ms per evaluation at N = 2418, one thread).
    """
    c = _ASIN32_COEFFICIENTS
    u2 = u * u
    u4 = u2 * u2
    low = (c[0] + c[1] * u) + (c[2] + c[3] * u) * u2
    high = (c[4] + c[5] * u) + (c[6] + c[7] * u) * u2
    return low + (high + c[8] * u4) * u4


@nb.njit(cache=True, parallel=True, fastmath=_FAST, nogil=True)
def _sphere_value_grad32(X, Dn, grad_a, grad_b):
    """`sphere_value_grad` in float32 (X (m, n) and Dn (n, n) float32), one pass for values and gradients.

    The same arcs and directions, summed per point in float32 and over points in float64.
    grad_a, grad_b : (m, n) float64 outputs (Riemannian, tangent at each x_i). Returns (A, B) as float64.
    Every constant is float32 so no lane is promoted to float64. Differences from the float64
    kernel, all measured by `python3 benchmarks/bench_sphere.py --timing` (N = 2418, one thread: 29.3 -> 20.0 ms
    per evaluation):
    no test for j == i (there r2 = 0, so d = 0 and, the diagonal of Dn being 0, e = 0: the pair
    adds nothing; the test cost 8 integer-to-double conversions per 8 pairs); the sums along x_i
    (`ha`, `hb` of the float64 kernel) are not accumulated per pair but removed once per point by
    the tangent projection G - <G, x_i> x_i, which is the same thing because
    <x_i - x_j, x_i> = rho^2 / 2; 1 / sin d = 1 / sqrt(rho^2 cos^2(d/2)) straight from the squared
    chord (one reciprocal square root, no dependency on the other two roots); r2 summed as a tree.
    """
    m, n = X.shape
    P = np.zeros((4, n), dtype=np.float32)
    P[:m] = X
    X0 = P[0]
    X1 = P[1]
    X2 = P[2]
    X3 = P[3]
    zero = _F32(0.0)
    half = _F32(0.5)
    quarter = _F32(0.25)
    one = _F32(1.0)
    two = _F32(2.0)
    tiny = _F32(1e-30)
    pi = _F32(math.pi)
    antipode = _F32(ANTIPODE_EPS)
    pa = np.zeros(n)
    pb = np.zeros(n)
    G = np.zeros((8, n))
    for i in nb.prange(n):
        a0 = X0[i]
        a1 = X1[i]
        a2 = X2[i]
        a3 = X3[i]
        sa = zero
        sb = zero
        va0 = zero
        va1 = zero
        va2 = zero
        va3 = zero
        vb0 = zero
        vb1 = zero
        vb2 = zero
        vb3 = zero
        row = Dn[i]
        for j in range(n):
            d0 = a0 - X0[j]
            d1 = a1 - X1[j]
            d2 = a2 - X2[j]
            d3 = a3 - X3[j]
            r2 = (d0 * d0 + d1 * d1) + (d2 * d2 + d3 * d3)
            u = quarter * r2                                # sin^2(d / 2)
            c2 = max(one - u, tiny)                         # cos^2(d / 2)
            low = u <= half
            w = u if low else c2
            a = np.sqrt(w) * _asin_poly32(w)                # asin(sqrt w): d / 2, or pi / 2 - d / 2
            d = two * a if low else pi - two * a
            e = d - row[j]
            sa += e * e
            sb += d * d
            q = r2 * c2                                     # sin^2(d) / 4
            inv = two / np.sqrt(q) if (q > zero and c2 > antipode) else zero
            ca = e * inv
            cb = d * inv
            va0 += ca * d0
            va1 += ca * d1
            va2 += ca * d2
            va3 += ca * d3
            vb0 += cb * d0
            vb1 += cb * d1
            vb2 += cb * d2
            vb3 += cb * d3
        G[0, i] = va0
        G[1, i] = va1
        G[2, i] = va2
        G[3, i] = va3
        G[4, i] = vb0
        G[5, i] = vb1
        G[6, i] = vb2
        G[7, i] = vb3
        pa[i] = sa
        pb[i] = sb
    for i in range(n):
        # tangent projection at x_i (float64)
        ha = G[0, i] * P[0, i] + G[1, i] * P[1, i] + G[2, i] * P[2, i] + G[3, i] * P[3, i]
        hb = G[4, i] * P[0, i] + G[5, i] * P[1, i] + G[6, i] * P[2, i] + G[7, i] * P[3, i]
        for k in range(m):
            grad_a[k, i] = G[k, i] - ha * P[k, i]
            grad_b[k, i] = G[4 + k, i] - hb * P[k, i]
    return 0.5 * pa.sum(), 0.5 * pb.sum()
