"""S^3 and S^2 MDS: the derived gradient against finite differences, the kernels against the definitions,
known answers, input checks.

The kernels are checked on points that reach both branches of the arc formula (arcs below and above
pi/2), nearly coincident and nearly antipodal pairs, against an arccos reference.
"""

import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition import spherical


def _unit(rng, n, m):
    X = rng.normal(size=(n, m))
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def _arcs(U):
    d = np.arccos(np.clip(U @ U.T, -1, 1))
    np.fill_diagonal(d, 0.0)
    return d


def _normalized(X):
    return X / np.linalg.norm(X, axis=1, keepdims=True)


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
    A, B = spherical.sphere_value_grad(X, Dn, ga, gb)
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


def _spread_points(rng, n, m):
    """Points over most of the sphere: arcs from ~0 to near pi, a near-duplicate and a near-antipodal pair."""
    U = _normalized(rng.normal(size=(n, m)) * 0.9 + np.eye(m)[m - 1])
    U[1] = U[0] + 1e-5 * rng.normal(size=m)
    U[3] = -U[2] + 1e-3 * rng.normal(size=m)
    return _normalized(U)


def _slow_values(U, Dn):
    """(A, B) from the definitions (arccos)."""
    A = _objective_slow(U, Dn, False)
    return A, A / _objective_slow(U, Dn, True)


@pytest.mark.parametrize("m", [4, 3])
def test_float64_stress_kernel_matches_arccos_definition(m):
    rng = np.random.default_rng(21)
    U = _spread_points(rng, 200, m)
    arcs = _arcs(U)
    assert arcs.max() > 2.8 and (arcs > np.pi / 2).mean() > 0.2      # both branches used
    D = _arcs(_spread_points(rng, 200, m)) * 87.0                      # mm, on a sphere of R = 87
    A, B = spherical.sphere_value(np.ascontiguousarray(U.T), D, 1.0 / 87.0)
    A_ref, B_ref = _slow_values(U, D / 87.0)
    assert A == pytest.approx(A_ref, rel=1e-10) and B == pytest.approx(B_ref, rel=1e-10)


@pytest.mark.parametrize("m", [4, 3])
def test_float32_kernel_matches_float64_over_the_whole_sphere(m):
    """Values and Riemannian gradients of the float32 kernel against the float64 reference kernel."""
    rng = np.random.default_rng(22)
    U = _spread_points(rng, 257, m)                                    # not a multiple of the vector width
    Dn = _arcs(_spread_points(rng, 257, m))
    X = np.ascontiguousarray(U.T)
    ga, gb, ga32, gb32 = (np.empty_like(X) for _ in range(4))
    A, B = spherical.sphere_value_grad(X, Dn, ga, gb)
    A32, B32 = spherical._sphere_value_grad32(X.astype(np.float32), Dn.astype(np.float32), ga32, gb32)
    assert A32 == pytest.approx(A, rel=2e-6) and B32 == pytest.approx(B, rel=2e-6)
    # Tangent at each point, like the reference.
    assert np.abs(np.einsum("kn,kn->n", ga32, X)).max() < 1e-6 * np.abs(ga).max()
    for g32, g in ((ga32, ga), (gb32, gb)):
        assert np.abs(g32 - g).max() < 1e-4 * np.abs(g).max()
        assert np.median(np.linalg.norm(g32 - g, axis=0) / np.linalg.norm(g, axis=0)) < 1e-5


def test_float32_gradient_matches_finite_differences():
    """The normalized-stress gradient from the float32 kernel against central differences of the definition."""
    rng = np.random.default_rng(23)
    n, m = 40, 4
    U = _spread_points(rng, n, m)
    Dn = _arcs(_spread_points(rng, n, m)) * 0.8
    X = np.ascontiguousarray(U.T).astype(np.float32)
    ga, gb = np.empty((m, n)), np.empty((m, n))
    A, B = spherical._sphere_value_grad32(X, Dn.astype(np.float32), ga, gb)
    U = np.ascontiguousarray(X.T, dtype=np.float64)                  # the points the kernel saw

    def sigma(V):
        a, b = _slow_values(V, Dn)
        return a / b

    f = A / B
    grad = ((ga - f * gb) / B).T
    h = 1e-5
    for k in [0, 4, 9, 17, 30]:                                        # not 0/1 (near-duplicate) pairs only
        for _ in range(2):
            v = rng.normal(size=m)
            v -= (v @ U[k]) * U[k]
            v /= np.linalg.norm(v)
            plus, minus = U.copy(), U.copy()
            plus[k] = np.cos(h) * U[k] + np.sin(h) * v
            minus[k] = np.cos(h) * U[k] - np.sin(h) * v
            fd = (sigma(plus) - sigma(minus)) / (2 * h)
            assert grad[k] @ v == pytest.approx(fd, rel=2e-3, abs=1e-6 * abs(f))


def test_asin_polynomials_are_accurate():
    """float64 polynomial below 1e-13 relative, float32 one below float32 rounding, on [0, 1/2]."""
    u = np.linspace(0.0, 0.5, 4001)
    z = np.sqrt(u)
    exact = np.where(z > 0, np.arcsin(z) / np.where(z > 0, z, 1.0), 1.0)
    for coefficients, bound in ((spherical._ASIN_COEFFICIENTS, 1e-13), (spherical._ASIN32_COEFFICIENTS, 6e-8)):
        approx = np.polynomial.polynomial.polyval(u, np.array(coefficients, dtype=np.float64))
        assert np.abs(approx / exact - 1).max() < bound


def test_scaled_single_copy_and_normalization():
    rng = np.random.default_rng(24)
    D = rng.random((130, 130)) * 150.0
    out, half_sum = spherical.scaled_single(D, 1.0 / 75.0)
    assert out.dtype == np.float32 and out.shape == D.shape
    assert np.abs(out - D / 75.0).max() <= 2.5e-7                    # float32 rounding of values < 2
    assert half_sum == pytest.approx(0.5 * ((D / 75.0) ** 2).sum(), rel=1e-12)


def test_reported_stress_is_float64_and_consistent_with_sphere_stress():
    """embed_s3's reported stresses equal an independent float64 evaluation of its result."""
    rng = np.random.default_rng(25)
    U = _normalized(rng.normal(size=(150, 4)) * 0.5 + np.eye(4)[3])
    D = _arcs(U) * 100.0 * (1 + 0.02 * np.cos(np.arange(150))[:, None] * np.cos(np.arange(150))[None])
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    e = spherical.embed_s3(D, radius=100.0)
    A_ref, B_ref = _slow_values(e.points / 100.0, D / 100.0)
    assert e.stress_d == pytest.approx(A_ref / B_ref, rel=1e-9)
    assert e.raw_stress == pytest.approx(A_ref * 100.0 ** 2, rel=1e-9)
    assert e.converged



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
    from facescan.recognition.smacof import embed_euclidean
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
