"""Moments (paper eq. 5-7): known values, the signed-permutation action, options and errors."""

import itertools
import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.alignment import random_isometry, signed_permutations
from facescan.recognition.moments import (MomentOptions, exponents, mesh_moments, moment_dissimilarity, moment_orbit,
                                 moment_signature, point_moments)


def test_exponents_enumerate_every_monomial_once():
    for dim, order in ((3, 4), (4, 3), (2, 6)):
        exps = exponents(dim, order)
        assert len(exps) == math.comb(order + dim, dim)
        assert len({tuple(p) for p in exps}) == len(exps)
        assert (np.diff(exps.sum(1)) >= 0).all()
    assert len(exponents(3, 4, 2)) == math.comb(7, 3) - 4


def test_point_moments_against_a_plain_loop():
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(17, 3))
    exps = exponents(3, 4)
    expected = [sum(np.prod(x ** p) for x in pts) for p in exps]
    np.testing.assert_allclose(point_moments(pts, exps, density="sum"), expected, rtol=1e-12)
    np.testing.assert_allclose(point_moments(pts, exps), np.array(expected) / len(pts), rtol=1e-12)


def test_mesh_moments_of_one_triangle():
    pts = np.array([[0.0, 0, 0], [3, 0, 0], [0, 3, 0]])
    exps = exponents(3, 3)
    m = mesh_moments(pts, np.array([[0, 1, 2]]), exps, density="sum")
    expected = [4.5 * np.prod(np.array([1.0, 1.0, 0.0]) ** p) for p in exps]  # area 4.5, centroid (1, 1, 0)
    np.testing.assert_allclose(m, expected, rtol=1e-12)


def test_mesh_moments_do_not_depend_on_subdivision_to_first_order():
    """Eq. 7 is a quadrature of the surface moments: refining the mesh converges, point sums do not."""
    u, v = np.meshgrid(np.linspace(0, 40, 21), np.linspace(0, 30, 16))
    pts = np.column_stack([u.ravel(), v.ravel(), np.zeros(u.size)])
    faces = []
    for i, j in itertools.product(range(15), range(20)):
        a = i * 21 + j
        faces += [[a, a + 1, a + 22], [a, a + 22, a + 21]]
    faces = np.array(faces)
    exps = exponents(3, 2)
    m = mesh_moments(pts, faces, exps)
    # exact moments of the uniform rectangle [0, 40] x [0, 30]: E[x] = 20, E[x^2] = 1600/3, E[xy] = 300
    lookup = {tuple(p): val for p, val in zip(exps, m)}
    assert lookup[(1, 0, 0)] == pytest.approx(20.0)
    assert lookup[(1, 1, 0)] == pytest.approx(300.0, rel=1e-3)  # centroid rule: exact to O(h^2)
    assert lookup[(2, 0, 0)] == pytest.approx(1600 / 3, rel=3e-3)


def test_group_action_equals_recomputing_the_moments():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(30, 3)) * [3, 2, 1] + [1, -1, 0.5]
    for dim, order, min_order in ((3, 4, 0), (3, 3, 2)):
        exps = exponents(dim, order, min_order)
        m = point_moments(pts, exps)
        group = signed_permutations(3)
        orbit = moment_orbit(m, group, dim=dim, order=order, min_order=min_order)
        for q, row in zip(group, orbit):
            np.testing.assert_allclose(row, point_moments(pts @ q.T, exps), rtol=1e-10, atol=1e-12)


def test_moment_signature_is_invariant_to_isometries_with_pca_alignment():
    rng = np.random.default_rng(2)
    pts = rng.normal(size=(500, 3)) * [30, 26, 8]
    pts[:, 2] += 0.01 * pts[:, 0] ** 2
    faces = np.array([[i, i + 1, i + 2] for i in range(0, 498, 2)])
    options = MomentOptions(order=4, alignment="pca")
    base, alignment = moment_signature(pts, faces, options=options)
    for reflect in (False, True):
        q, t = random_isometry(3, rng, reflect=reflect, translation_scale=40)
        moved, _ = moment_signature(pts @ q.T + t, faces, options=options)
        d = moment_dissimilarity(base, moved, alignment.group, dim=3, order=4, min_order=2)
        assert d < 1e-14 * (base ** 2).sum()
    # a different shape is far
    other, _ = moment_signature(pts * [1.1, 1.0, 1.0], faces, options=options)
    assert moment_dissimilarity(base, other, alignment.group, dim=3, order=4, min_order=2) > 1e-3 * (base ** 2).sum()


def test_scale_is_kept_and_units_rescale_orders():
    rng = np.random.default_rng(3)
    pts = rng.normal(size=(200, 3)) * [20, 15, 5]
    a, _ = moment_signature(pts, None, options=MomentOptions(mesh=False, order=3, alignment="pca", unit=1.0))
    b, _ = moment_signature(2 * pts, None, options=MomentOptions(mesh=False, order=3, alignment="pca", unit=1.0))
    orders = exponents(3, 3, 2).sum(1)
    np.testing.assert_allclose(b, a * 2.0 ** orders, rtol=1e-9, atol=1e-9)  # size is not normalized away
    c, _ = moment_signature(pts, None, options=MomentOptions(mesh=False, order=3, alignment="pca", unit=10.0))
    np.testing.assert_allclose(c, a / 10.0 ** orders, rtol=1e-12)


def test_moment_errors():
    pts = np.random.default_rng(4).normal(size=(20, 3))
    with pytest.raises(FacescanError, match="order"):
        MomentOptions(order=0).validate()
    with pytest.raises(FacescanError, match="min_order"):
        MomentOptions(order=3, min_order=4).validate()
    with pytest.raises(FacescanError, match="density"):
        MomentOptions(density="median").validate()
    with pytest.raises(FacescanError, match="unit"):
        MomentOptions(unit=0).validate()
    with pytest.raises(FacescanError, match="triangles"):
        moment_signature(pts, None, options=MomentOptions(mesh=True, alignment="pca"))
