"""SMACOF into R^m: recovery of known configurations, monotone stress, stopping rule, input checks."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition import smacof


def _distances(P):
    return np.linalg.norm(P[:, None] - P[None], axis=2)


@pytest.mark.parametrize("dim", [2, 3, 4])
def test_recovers_a_euclidean_configuration(dim):
    rng = np.random.default_rng(dim)
    P = rng.normal(scale=30.0, size=(120, dim))
    D = _distances(P)
    e = smacof.embed_euclidean(D, dim=dim, iterations=200, tol=1e-10)
    assert e.points.shape == (120, dim)
    assert e.stress < 1e-8, e.stress
    assert np.allclose(_distances(e.points), D, atol=1e-3 * D.max())
    assert e.space == f"r{dim}"


@pytest.mark.parametrize("precision, slack", [("double", 1e-9), ("single", 1e-6)])
def test_stress_never_increases_and_matches_definitions(precision, slack):
    rng = np.random.default_rng(1)
    P = rng.normal(size=(80, 3)) * 20
    D = _distances(P) * (1 + 0.1 * rng.random((80, 80)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0)
    e = smacof.embed_euclidean(D, iterations=30, init=rng.normal(size=(80, 3)) * 20, precision=precision)
    assert e.meta["precision"] == precision
    raw = e.history[:, 0]
    assert len(raw) == 31 and e.iterations == 30 and not e.converged
    # Single precision: the per-iteration stresses carry float32 rounding; the final one is float64.
    assert np.all(np.diff(raw) <= slack * raw[0])
    d = _distances(e.points)
    iu = np.triu_indices(80, 1)
    expected_raw = ((d - D)[iu] ** 2).sum()
    assert e.raw_stress == pytest.approx(expected_raw, rel=1e-9)
    assert e.stress == pytest.approx(expected_raw / (D[iu] ** 2).sum(), rel=1e-9)
    assert e.stress_d == pytest.approx(expected_raw / (d[iu] ** 2).sum(), rel=1e-9)
    assert e.history[-1, 1] == pytest.approx(e.stress)


def test_tolerance_stops_and_reports_convergence():
    rng = np.random.default_rng(2)
    D = _distances(rng.normal(size=(60, 3)) * 10)
    D += 0.5 * rng.random(D.shape)
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0)
    e = smacof.embed_euclidean(D, iterations=1000, tol=1e-4)
    assert e.converged and e.iterations < 1000
    last, previous = e.history[-1, 0], e.history[-2, 0]
    assert (previous - last) / previous < 1e-4


def test_unit_weights_equal_unweighted():
    rng = np.random.default_rng(3)
    D = _distances(rng.normal(size=(40, 3)) * 10) + 1.0
    np.fill_diagonal(D, 0)
    init = rng.normal(size=(40, 3))
    a = smacof.embed_euclidean(D, iterations=15, init=init, precision="double")
    b = smacof.embed_euclidean(D, iterations=15, init=init, weights=np.ones_like(D))
    assert np.allclose(a.points, b.points, atol=1e-8)
    assert b.raw_stress == pytest.approx(a.raw_stress, rel=1e-9)


def _good():
    rng = np.random.default_rng(4)
    return _distances(rng.normal(size=(10, 3)))


@pytest.mark.parametrize("mutate, message", [
    (lambda D: D[:, :9], "square"),
    (lambda D: np.where(np.eye(10, dtype=bool), 1.0, D), "diagonal"),
    (lambda D: D + np.triu(np.full((10, 10), 0.5), 1), "not symmetric"),
    (lambda D: np.where((np.arange(10)[:, None] == 0) ^ (np.arange(10)[None] == 0), np.inf, D), "disconnected"),
    (lambda D: np.where(np.eye(10, k=1, dtype=bool) | np.eye(10, k=-1, dtype=bool), np.nan, D), "NaN"),
    (lambda D: np.where(np.eye(10, k=1, dtype=bool) | np.eye(10, k=-1, dtype=bool), -1.0, D), "negative"),
])
def test_bad_distance_matrices(mutate, message):
    with pytest.raises(FacescanError, match=message):
        smacof.embed_euclidean(mutate(_good()))


def test_bad_options():
    D = _good()
    with pytest.raises(FacescanError, match="dim"):
        smacof.embed_euclidean(D, dim=0)
    with pytest.raises(FacescanError, match="init"):
        smacof.embed_euclidean(D, init=np.zeros((9, 3)))
    with pytest.raises(FacescanError, match="tol"):
        smacof.embed_euclidean(D, tol=-1.0)
    with pytest.raises(FacescanError, match="weights"):
        smacof.embed_euclidean(D, weights=-np.ones_like(D))
    with pytest.raises(FacescanError, match="precision"):
        smacof.embed_euclidean(D, precision="half")


def test_classical_mds_matches_a_dense_eigendecomposition():
    rng = np.random.default_rng(7)
    P = rng.normal(size=(150, 3)) * np.array([40.0, 25.0, 10.0])
    D = _distances(P) * (1 + 0.02 * rng.random((150, 150)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    J = np.eye(150) - 1.0 / 150
    values, vectors = np.linalg.eigh(-0.5 * J @ (D * D) @ J)
    reference = vectors[:, ::-1][:, :3] * np.sqrt(values[::-1][:3])
    X = smacof.classical_mds(D, dim=3)
    signs = np.sign((X * reference).sum(0))
    assert np.allclose(X * signs, reference, atol=1e-6 * np.abs(reference).max())


@pytest.mark.parametrize("n", [3, 57, 400])
def test_each_pair_once_transform_equals_the_full_one(n):
    """The lower-triangle Guttman transform (R^3 path) gives the general kernel's iterate and stress."""
    rng = np.random.default_rng(n)
    P = rng.normal(size=(n, 3)) * 20
    D = _distances(P) * (1 + 0.1 * rng.random((n, n)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    X = rng.normal(size=(n, 3)) * 20
    X[1] = X[0]   # coincident points: their ratio is 0, not NaN
    Y_full = np.empty_like(X)
    raw_full = smacof.guttman_kernel(D, X, Y_full)
    bounds = smacof.pair_balanced_bounds(n, 5)
    assert bounds[0] == 0 and bounds[-1] == n and (np.diff(bounds) > 0).all()
    Xc = np.ascontiguousarray(X.T)
    Yc = np.empty_like(Xc)
    raw = smacof._guttman3(D, Xc, Yc, Yc, bounds, np.empty((len(bounds) - 1, 4, n)), np.empty(len(bounds) - 1))
    assert np.isfinite(Yc).all()
    assert np.allclose(Yc.T, Y_full, rtol=1e-12, atol=1e-12 * np.abs(Y_full).max())
    assert raw == pytest.approx(raw_full, rel=1e-12)


def _noisy_distances(n, seed):
    rng = np.random.default_rng(seed)
    P = rng.normal(size=(n, 3)) * np.array([40.0, 30.0, 12.0])
    D = _distances(P) * (1 + 0.05 * rng.random((n, n)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    return D


def test_single_precision_transform_matches_the_double_one():
    """One float32 Guttman transform against the float64 reference kernel, coincident points included."""
    n = 500
    D = _noisy_distances(n, 11)
    rng = np.random.default_rng(12)
    X = rng.normal(size=(n, 3)) * 30
    X[1] = X[0]
    bounds = smacof.pair_balanced_bounds(n, 6)
    Xc = np.ascontiguousarray(X.T)
    Y = np.empty_like(Xc)
    raw = smacof._guttman3(D, Xc, Y, Y, bounds, np.empty((len(bounds) - 1, 4, n)), np.empty(len(bounds) - 1))
    lower, half_sum = smacof.lower_single(D)
    assert lower.dtype == np.float32 and np.array_equal(np.tril(lower, -1), np.tril(D, -1).astype(np.float32))
    assert half_sum == pytest.approx(0.5 * (D ** 2).sum(), rel=1e-12)
    Ys = np.empty_like(Xc)
    Xnext = np.empty((3, n), dtype=np.float32)
    raw_s = smacof._guttman3(lower, Xc.astype(np.float32), Ys, Xnext, bounds,
                                    np.empty((len(bounds) - 1, 4, n), dtype=np.float32), np.empty(len(bounds) - 1))
    assert np.isfinite(Ys).all() and np.array_equal(Xnext, Ys.astype(np.float32))
    assert np.abs(Ys - Y).max() < 1e-5 * np.abs(Y).max()
    assert raw_s == pytest.approx(raw, rel=1e-5)


def test_single_precision_embedding_matches_the_double_one():
    D = _noisy_distances(400, 13)
    a = smacof.embed_euclidean(D, precision="double")
    b = smacof.embed_euclidean(D, precision="single")
    assert b.meta["precision"] == "single" and a.meta["precision"] == "double"
    # Measured on db30 crops (n ~ 2450): final raw stress equal to 2e-9, points to 1e-4 mm.
    assert b.raw_stress == pytest.approx(a.raw_stress, rel=1e-6)
    assert np.abs(b.points - a.points).max() < 1e-5 * np.abs(a.points).max()
    assert np.allclose(b.history[:, 0], a.history[:, 0], rtol=1e-5)
    # Unchecked: the same result on a valid matrix.
    c = smacof.embed_euclidean(D, precision="single", check=False)
    assert np.array_equal(c.points, b.points)


def test_classical_mds_reads_only_the_lower_triangle():
    D = _noisy_distances(200, 14)
    lower, _ = smacof.lower_single(D)
    lower[np.triu_indices(200)] = np.nan  # never read
    X = smacof.classical_mds_lanczos(lower, 3)
    reference = smacof.classical_mds(D, dim=3)
    signs = np.sign((X * reference).sum(0))
    assert np.allclose(X * signs, reference, atol=1e-5 * np.abs(reference).max())
