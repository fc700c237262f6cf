"""S^3 and S^2 MDS: the derived gradient against finite differences, known answers, input checks."""

import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from recognition import spherical


def _unit(rng, n, m):
    X = rng.normal(size=(n, m))
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def _arcs(U):
    d = np.arccos(np.clip(U @ U.T, -1, 1))
    np.fill_diagonal(d, 0.0)
    return d


def _objective_slow(U, Dn, normalized):
    """Stress from the definitions with arccos (the slow, obvious reference)."""
    d = _arcs(U)
    iu = np.triu_indices(len(U), 1)
    A = ((d - Dn)[iu] ** 2).sum()
    return A / (d[iu] ** 2).sum() if normalized else A


@pytest.mark.parametrize("normalized, m", [(True, 4), (False, 3)])
def test_gradient_matches_finite_differences(normalized, m):
    rng = np.random.default_rng(7)
    n = 25
    U = _unit(rng, n, m) * 0.3 + np.eye(m)[m - 1]       # a cap, like a face on the sphere
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    U[3] = U[2] + 1e-9 * rng.normal(size=m)              # a nearly coincident pair: d -> 0 stays stable
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    Dn = _arcs(_unit(rng, n, m) * 0.2 + np.eye(m)[m - 1]) * 1.1
    X = np.ascontiguousarray(U.T)
    ga, gb = np.empty_like(X), np.empty_like(X)
    A, B = spherical._sphere_value_grad(X, Dn, ga, gb)
    f = A / B if normalized else A
    assert f == pytest.approx(_objective_slow(U, Dn, normalized), rel=1e-9)
    grad = ((ga - f * gb) / B if normalized else ga).T
    assert np.isfinite(grad).all()
    h = 1e-6
    # Not points 2 and 3: d is not differentiable where they meet (like |x| at 0), so no
    # finite difference there; their gradient only has to stay finite (checked above).
    for k in [0, 5, 8, 11]:
        for _ in range(3):
            v = rng.normal(size=m)
            v -= (v @ U[k]) * U[k]                        # a tangent direction at x_k
            plus, minus = U.copy(), U.copy()
            plus[k] = np.cos(h) * U[k] + np.sin(h) * v / np.linalg.norm(v)
            minus[k] = np.cos(h) * U[k] - np.sin(h) * v / np.linalg.norm(v)
            fd = (_objective_slow(plus, Dn, normalized) - _objective_slow(minus, Dn, normalized)) / (2 * h)
            analytic = grad[k] @ (v / np.linalg.norm(v))
            assert analytic == pytest.approx(fd, rel=1e-4, abs=1e-7 * abs(f) + 1e-12)


@pytest.mark.parametrize("m", [4, 3])
def test_float32_kernel_matches_float64(m):
    """The optimizer's float32 kernel: objective and gradient agree with the float64 one (and so the definitions)."""
    rng = np.random.default_rng(12)
    n = 300
    U = _unit(rng, n, m) * 0.4 + np.eye(m)[m - 1]
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    Dn = _arcs(_unit(rng, n, m) * 0.3 + np.eye(m)[m - 1])
    X = np.ascontiguousarray(U.T)
    ga, gb, ga32, gb32 = (np.empty_like(X) for _ in range(4))
    A, B = spherical._sphere_value_grad(X, Dn, ga, gb)
    A32, B32 = spherical._sphere_value_grad32(X.astype(np.float32), Dn.astype(np.float32), ga32, gb32)
    assert A32 == pytest.approx(A, rel=1e-6) and B32 == pytest.approx(B, rel=1e-6)
    assert A == pytest.approx(_objective_slow(U, Dn, False), rel=1e-9)
    assert np.abs(ga32 - ga).max() < 1e-4 * np.abs(ga).max()
    assert np.abs(gb32 - gb).max() < 1e-4 * np.abs(gb).max()


def test_float32_arc_polynomial():
    """asin(z)/z polynomial of the float32 kernel: relative error below float32 rounding on [0, 1/2]."""
    u = np.linspace(0.0, 0.5, 2001)
    z = np.sqrt(u)
    exact = np.where(z > 0, np.arcsin(z) / np.where(z > 0, z, 1.0), 1.0)
    c = np.array(spherical._ASIN32_COEFFICIENTS, dtype=np.float64)
    approx = np.polynomial.polynomial.polyval(u, c)
    assert np.abs(approx / exact - 1).max() < 6e-8


def _cap_on_sphere(rng, n, m, radius, spread):
    U = _unit(rng, n, m) * spread + np.eye(m)[m - 1]
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    return U, radius * _arcs(U)


def test_s3_recovers_points_on_the_sphere():
    rng = np.random.default_rng(8)
    radius = 80.0
    U, D = _cap_on_sphere(rng, 90, 4, radius, 0.5)
    e = spherical.embed_s3(D, radius=radius, iterations=500, tol=1e-10)
    assert e.points.shape == (90, 4) and e.space == "s3" and e.radius == radius
    assert np.allclose(np.linalg.norm(e.points, axis=1), radius)
    assert e.stress_d < 1e-6, e.stress_d
    raw, stress, stress_d = spherical.sphere_stress(D, e.points, radius=radius)
    assert raw == pytest.approx(e.raw_stress, rel=1e-6) and stress_d == pytest.approx(e.stress_d, rel=1e-6)
    # A too small sphere cannot hold these distances: the stress is clearly higher.
    small = spherical.embed_s3(D, radius=0.4 * radius, iterations=200)
    assert small.stress > 100 * e.stress + 1e-4


def test_s3_large_radius_matches_r3():
    from recognition.smacof import embed_euclidean
    rng = np.random.default_rng(9)
    P = rng.normal(size=(70, 3)) * 20
    D = np.linalg.norm(P[:, None] - P[None], axis=2) * (1 + 0.05 * rng.random((70, 70)))
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0)
    flat = embed_euclidean(D, iterations=500, tol=1e-9)
    e = spherical.embed_s3(D, radius=1e4, init=flat.points, tol=1e-9)
    assert e.converged
    assert e.stress == pytest.approx(flat.stress, rel=0.02)
    objective = np.array(e.meta["objective_history"])
    assert np.all(np.diff(objective) <= 1e-12)


def test_s2_recovers_points_with_anchor_at_pole():
    rng = np.random.default_rng(10)
    radius = 90.0
    U, D = _cap_on_sphere(rng, 80, 3, radius, 0.6)
    anchor = 5
    e = spherical.embed_s2(D, radius=radius, anchor=anchor, iterations=500, tol=1e-10)
    assert e.points.shape == (80, 3) and e.space == "s2"
    assert np.allclose(e.points[anchor], [0, 0, radius])
    assert np.allclose(np.linalg.norm(e.points, axis=1), radius)
    assert e.stress < 1e-6, e.stress
    # Arcs from the anchor are the colatitudes.
    assert np.allclose(radius * np.arccos(np.clip(e.points[:, 2] / radius, -1, 1)), D[anchor], atol=0.05)


def test_bad_inputs():
    rng = np.random.default_rng(11)
    _, D = _cap_on_sphere(rng, 12, 4, 80.0, 0.3)
    for radius in (0.0, -5.0, float("nan")):
        with pytest.raises(FacescanError, match="radius"):
            spherical.embed_s3(D, radius=radius)
        with pytest.raises(FacescanError, match="radius"):
            spherical.embed_s2(D, radius=radius, anchor=0)
    with pytest.raises(FacescanError, match="embed_euclidean"):
        spherical.embed_s3(D, radius=math.inf)
    asym = D.copy()
    asym[0, 1] += 1.0
    with pytest.raises(FacescanError, match="not symmetric"):
        spherical.embed_s3(asym, radius=80.0)
    disconnected = D.copy()
    disconnected[0, 1:] = disconnected[1:, 0] = np.inf
    with pytest.raises(FacescanError, match="disconnected"):
        spherical.embed_s3(disconnected, radius=80.0)
    with pytest.raises(FacescanError, match="disconnected"):
        spherical.embed_s2(disconnected, radius=80.0, anchor=0)
    for anchor in (12, -1, True, 2.0):
        with pytest.raises(FacescanError, match="anchor"):
            spherical.embed_s2(D, radius=80.0, anchor=anchor)
    with pytest.raises(FacescanError, match="init"):
        spherical.embed_s3(D, radius=80.0, init=np.ones((12, 5)))
    with pytest.raises(FacescanError, match="init"):
        spherical.embed_s2(D, radius=80.0, anchor=0, init=np.full((12, 2), np.nan))
    with pytest.raises(FacescanError, match="not symmetric"):
        spherical.embed_s2(asym, radius=80.0, anchor=0)
    nan = D.copy()
    nan[2, 3] = nan[3, 2] = np.nan
    with pytest.raises(FacescanError, match="NaN"):
        spherical.embed_s3(nan, radius=80.0)
    with pytest.raises(FacescanError, match="square"):
        spherical.embed_s3(D[:, :5], radius=80.0)
    with pytest.raises(FacescanError, match="iterations"):
        spherical.embed_s3(D, radius=80.0, iterations=-1)
    with pytest.raises(FacescanError, match="tol"):
        spherical.embed_s2(D, radius=80.0, anchor=0, tol=-1e-3)
    with pytest.raises(FacescanError, match="radius"):
        spherical.sphere_stress(D, np.ones((12, 4)), radius=0.0)


def test_s2_face_larger_than_half_the_sphere_still_descends():
    """Distances beyond pi R from the anchor: the start must not pile points on the antipode (no descent there)."""
    rng = np.random.default_rng(13)
    P = rng.uniform(-1, 1, size=(400, 2)) * np.array([110.0, 80.0])
    P[0] = 0.0
    D = np.linalg.norm(P[:, None] - P[None], axis=2)
    radius = 30.0                                       # pi R = 94 mm < the farthest point (~135 mm)
    assert D[0].max() > math.pi * radius
    e = spherical.embed_s2(D, radius=radius, anchor=0, iterations=200)
    assert e.iterations > 3 and e.meta["optimizer_message"] != "line search found no descent"
    assert e.history[-1, 1] < 0.7 * e.history[0, 1]
    assert np.isfinite(e.points).all()
