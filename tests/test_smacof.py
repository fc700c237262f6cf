"""SMACOF into R^m: recovery of known configurations, monotone stress, stopping rule, input checks."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from recognition import smacof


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


def test_stress_never_increases_and_matches_definitions():
    rng = np.random.default_rng(1)
    P = rng.normal(size=(80, 3)) * 20
    D = _distances(P) * (1 + 0.1 * rng.random((80, 80)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0)
    e = smacof.embed_euclidean(D, iterations=30, init=rng.normal(size=(80, 3)) * 20)
    raw = e.history[:, 0]
    assert len(raw) == 31 and e.iterations == 30 and not e.converged
    assert np.all(np.diff(raw) <= 1e-9 * raw[0])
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
    a = smacof.embed_euclidean(D, iterations=15, init=init)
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
