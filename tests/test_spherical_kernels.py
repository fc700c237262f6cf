"""The spherical MDS kernels against the definitions: float32 optimizer kernel, float64 stress, scaled copy.

Each kernel is checked on configurations that reach both branches of the arc formula
(arcs below and above pi/2), nearly coincident and nearly antipodal pairs, and against
an arccos reference, so a change to any kernel's arithmetic that moves its result fails here.
"""

import numpy as np
import pytest

from recognition import spherical


def _unit(X):
    return X / np.linalg.norm(X, axis=1, keepdims=True)


def _arcs(U):
    d = np.arccos(np.clip(U @ U.T, -1, 1))
    np.fill_diagonal(d, 0.0)
    return d


def _spread_points(rng, n, m):
    """Points over most of the sphere: arcs from ~0 to near pi, a near-duplicate and a near-antipodal pair."""
    U = _unit(rng.normal(size=(n, m)) * 0.9 + np.eye(m)[m - 1])
    U[1] = _unit((U[0] + 1e-5 * rng.normal(size=m))[None])[0]
    U[3] = _unit((-U[2] + 1e-3 * rng.normal(size=m))[None])[0]
    return U


def _slow_values(U, Dn):
    d = _arcs(U)
    iu = np.triu_indices(len(U), 1)
    return ((d - Dn)[iu] ** 2).sum(), (d[iu] ** 2).sum()


@pytest.mark.parametrize("m", [4, 3])
def test_float64_stress_kernel_matches_arccos_definition(m):
    rng = np.random.default_rng(21)
    U = _spread_points(rng, 200, m)
    arcs = _arcs(U)
    assert arcs.max() > 2.8 and (arcs > np.pi / 2).mean() > 0.2      # both branches used
    D = _arcs(_spread_points(rng, 200, m)) * 87.0                      # mm, on a sphere of R = 87
    A, B = spherical._sphere_value(np.ascontiguousarray(U.T), D, 1.0 / 87.0)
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
    A, B = spherical._sphere_value_grad(X, Dn, ga, gb)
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
    out, half_sum = spherical._scaled_single(D, 1.0 / 75.0)
    assert out.dtype == np.float32 and out.shape == D.shape
    assert np.array_equal(out, (D / 75.0).astype(np.float32)) or np.abs(out - D / 75.0).max() < 1e-6
    assert half_sum == pytest.approx(0.5 * ((D / 75.0) ** 2).sum(), rel=1e-12)


def test_reported_stress_is_float64_and_consistent_with_sphere_stress():
    """embed_s3's reported stresses equal an independent float64 evaluation of its result."""
    rng = np.random.default_rng(25)
    U = _unit(rng.normal(size=(150, 4)) * 0.5 + np.eye(4)[3])
    D = _arcs(U) * 100.0 * (1 + 0.02 * np.cos(np.arange(150))[:, None] * np.cos(np.arange(150))[None])
    D = 0.5 * (D + D.T)
    np.fill_diagonal(D, 0.0)
    e = spherical.embed_s3(D, radius=100.0)
    A_ref, B_ref = _slow_values(e.points / 100.0, D / 100.0)
    assert e.stress_d == pytest.approx(A_ref / B_ref, rel=1e-9)
    assert e.raw_stress == pytest.approx(A_ref * 100.0 ** 2, rel=1e-9)
    assert e.converged
