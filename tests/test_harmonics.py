"""Spherical harmonic transform, SH signatures (eq. 17-19, 23) and spherical canonical images."""

import math

import numpy as np
import pytest
from scipy.special import sph_harm_y

from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.canonical_image import canonical_image, rasterize_on_sphere
from facescan.recognition.harmonics import (alm_magnitudes, band_energies, evaluate, gauss_legendre_grid, legendre_table,
                                   sh_dissimilarity, sh_transform)


def random_alm(L, rng):
    alm = (rng.normal(size=(L + 1, L + 1)) + 1j * rng.normal(size=(L + 1, L + 1))) * np.tri(L + 1)
    alm[:, 0] = alm[:, 0].real  # a real function has real m = 0 coefficients
    return alm


def rotation(axis, angle):
    k = np.asarray(axis, float) / np.linalg.norm(axis)
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(angle) * kx + (1 - math.cos(angle)) * kx @ kx


def test_legendre_table_matches_scipy_spherical_harmonics():
    L = 12
    theta = np.linspace(0.05, 3.0, 7)
    table = legendre_table(L, np.cos(theta))
    for l in range(L + 1):
        for m in range(l + 1):
            expected = sph_harm_y(l, m, theta, 0.0).real  # scipy: (n, m, polar, azimuth), with Condon-Shortley
            np.testing.assert_allclose(table[l, m], expected, atol=1e-12)


def test_round_trip_on_band_limited_function():
    rng = np.random.default_rng(0)
    for L, kwargs in ((16, {}), (10, dict(nlat=11, nlon=21))):  # default oversampled grid and the minimal one
        T = sh_transform(L, **kwargs)
        alm = random_alm(L, rng)
        image = T.synthesize(alm)
        np.testing.assert_allclose(T.analyze(image), alm, atol=1e-11)
        theta, phi = np.meshgrid(T.grid.theta, T.grid.phi, indexing="ij")
        np.testing.assert_allclose(evaluate(alm, theta, phi), image, atol=1e-11)


def test_analysis_of_a_known_function():
    """f = cos(theta) is sqrt(4 pi / 3) Y_10: a single coefficient."""
    T = sh_transform(8)
    theta, _ = np.meshgrid(T.grid.theta, T.grid.phi, indexing="ij")
    alm = T.analyze(np.cos(theta))
    expected = np.zeros_like(alm)
    expected[1, 0] = math.sqrt(4 * math.pi / 3)
    np.testing.assert_allclose(alm, expected, atol=1e-12)


def test_alm_magnitudes_invariant_to_rotation_and_reflection_about_the_pole():
    rng = np.random.default_rng(1)
    L = 20
    T = sh_transform(L)
    alm = random_alm(L, rng)
    theta, phi = np.meshgrid(T.grid.theta, T.grid.phi, indexing="ij")
    base = alm_magnitudes(T.analyze(evaluate(alm, theta, phi)))
    for angle in (0.3, 2.0, -1.234):
        rotated = alm_magnitudes(T.analyze(evaluate(alm, theta, phi + angle)))
        mirrored = alm_magnitudes(T.analyze(evaluate(alm, theta, angle - phi)))
        np.testing.assert_allclose(rotated, base, atol=1e-10)
        np.testing.assert_allclose(mirrored, base, atol=1e-10)
    # a general rotation does change them (so the test above can fail)
    R = rotation([1, 0.3, 0], 0.7)
    moved = _rotated_image(alm, T, R)
    assert np.abs(alm_magnitudes(T.analyze(moved)) - base).max() > 1e-2


def _rotated_image(alm, T, R):
    """Samples of f(R^T x) on the grid."""
    d = T.grid.directions() @ R  # rows R^T x
    th = np.arccos(np.clip(d[..., 2], -1, 1))
    ph = np.arctan2(d[..., 1], d[..., 0])
    return evaluate(alm, th, ph)


def test_band_energies_invariant_to_any_rotation():
    rng = np.random.default_rng(2)
    L = 16
    T = sh_transform(L)
    alm = random_alm(L, rng)
    base = band_energies(alm)
    for R in (rotation([1, 2, 3], 1.1), rotation([0, 1, 0], math.pi / 2), np.diag([1.0, -1.0, 1.0])):
        np.testing.assert_allclose(band_energies(T.analyze(_rotated_image(alm, T, R))), base, rtol=1e-9)


def test_eq19_is_the_squared_sum_over_all_m():
    """Derive eq. 19 with explicit m < 0 coefficients, a_{l,-m} = (-1)^m conj(a_lm)."""
    rng = np.random.default_rng(3)
    L = 9
    a, b = random_alm(L, rng), random_alm(L, rng)
    full = 0.0
    for l in range(L + 1):
        for m in range(-l, l + 1):
            ca = abs(a[l, abs(m)]) if m >= 0 else abs((-1) ** m * np.conj(a[l, -m]))
            cb = abs(b[l, abs(m)]) if m >= 0 else abs((-1) ** m * np.conj(b[l, -m]))
            full += (ca - cb) ** 2
    assert sh_dissimilarity(alm_magnitudes(a), alm_magnitudes(b)) == pytest.approx(full, rel=1e-12)
    energy = [math.sqrt(sum(abs(a[l, abs(m)]) ** 2 for m in range(-l, l + 1))) for l in range(L + 1)]
    np.testing.assert_allclose(band_energies(a), energy, rtol=1e-12)


def test_transform_errors():
    with pytest.raises(FacescanError, match="band limit"):
        sh_transform(-1)
    with pytest.raises(FacescanError, match="too coarse"):
        sh_transform(10, nlat=8, nlon=30)
    T = sh_transform(4)
    with pytest.raises(FacescanError, match="grid"):
        T.analyze(np.zeros((3, 3)))
    with pytest.raises(FacescanError, match="alm must be"):
        T.synthesize(np.zeros((3, 3)))


# ---------------------------------------------------------------------------------------------
# canonical images
# ---------------------------------------------------------------------------------------------
def cap_form(radius=90.0, cap=0.9, n_rings=14, values=None):
    """A triangulated spherical cap (nose tip = vertex 0 at the pole) as an S^2 canonical form."""
    pts = [np.array([0.0, 0.0, 1.0])]
    rings = []
    for i in range(1, n_rings + 1):
        th = cap * i / n_rings
        k = 6 * i
        ph = 2 * np.pi * (np.arange(k) + 0.5 * (i % 2)) / k
        rings.append(len(pts) + np.arange(k))
        pts += list(np.stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.full(k, np.cos(th))], 1))
    pts = np.array(pts)
    from scipy.spatial import ConvexHull
    hull = ConvexHull(np.vstack([pts, [0, 0, -1.0]]))  # the cap's triangulation = hull minus the faces at the bottom
    faces = hull.simplices[(hull.simplices < len(pts)).all(1)]
    albedo = pts[:, 2] if values is None else values(pts)
    return CanonicalForm(points=pts * radius, faces=faces, space="s2", radius=radius, surface_points=pts * radius,
                         albedo=albedo, landmarks={"nose_tip": 0})


def test_canonical_image_interpolates_linearly_inside_and_fills_outside():
    form = cap_form()
    grid = sh_transform(32).grid
    image, inside = canonical_image(form, grid)
    theta = np.broadcast_to(grid.theta[:, None], grid.shape)
    assert inside[theta < 0.88].all() and not inside[theta > 0.92].any()
    # albedo = cos(theta) at the vertices: linear interpolation is exact to second order in the edge length
    np.testing.assert_allclose(image[inside], np.cos(theta[inside]), atol=2e-3)
    assert (image[~inside] == 0).all()
    filled, _ = canonical_image(form, grid, fill="mean")
    assert filled[~inside] == pytest.approx(np.full((~inside).sum(), image[inside].mean()))


def test_rasterize_on_sphere_against_slow_reference():
    form = cap_form(n_rings=4)
    unit = form.points / form.radius
    rng = np.random.default_rng(4)
    q = rng.normal(size=(80, 3))
    q[:, 2] = np.abs(q[:, 2]) + 1.0
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    values = rng.uniform(size=len(unit))
    fast, inside = rasterize_on_sphere(unit, form.faces, values, q)
    for i in range(len(q)):  # every triangle tried for every direction, by solving q = t (w0 a + w1 b + w2 c)
        found = None
        for f in form.faces:
            x = np.linalg.solve(unit[f].T, q[i])
            if (x >= -1e-9).all():
                found = x / x.sum() @ values[f]
                break
        assert inside[i] == (found is not None)
        if found is not None:
            assert fast[i] == pytest.approx(found, abs=1e-9)


def test_sh_signatures_of_a_rotated_or_mirrored_canonical_image():
    from facescan.recognition.matchers import get_matcher
    texture = lambda p: 0.5 + 0.3 * np.sin(7 * p[:, 0]) * np.cos(5 * p[:, 1]) + 0.2 * p[:, 0]
    form = cap_form(n_rings=22, values=texture)
    for name in ("sh-alm", "sh-band"):
        m = get_matcher(name, band_limit=24)
        base = m.signature(form)
        for R in (rotation([0, 0, 1], 0.77), np.diag([1.0, -1.0, 1.0]) @ rotation([0, 0, 1], 2.1)):
            pts = form.points @ R.T
            moved = CanonicalForm(points=pts, faces=form.faces, space="s2", radius=form.radius,
                                  surface_points=form.surface_points, albedo=texture(pts / form.radius @ R),
                                  landmarks=form.landmarks)
            other = m.signature(moved)
            # resampling the rotated image on the grid costs a little; other textures are far away
            assert m.dissimilarity(base, other) < 1e-3 * (base.values ** 2).sum()
        other_texture = 0.5 + 0.3 * np.sin(11 * form.points[:, 1] / form.radius) - 0.2 * form.points[:, 0] / form.radius
        different = CanonicalForm(points=form.points, faces=form.faces, space="s2", radius=form.radius,
                                  surface_points=form.surface_points, albedo=other_texture, landmarks=form.landmarks)
        assert m.dissimilarity(base, m.signature(different)) > 1e-2 * (base.values ** 2).sum()


def test_canonical_image_errors():
    form = cap_form()
    grid = gauss_legendre_grid(8, 16)
    with pytest.raises(FacescanError, match="fill"):
        canonical_image(form, grid, fill="blue")
    r3 = CanonicalForm(points=form.points, faces=form.faces, space="r3", radius=math.inf,
                       surface_points=form.surface_points)
    with pytest.raises(FacescanError, match="S\\^2 canonical form"):
        canonical_image(r3, grid)
    bare = CanonicalForm(points=form.points, faces=form.faces, space="s2", radius=90.0,
                         surface_points=form.surface_points)
    with pytest.raises(FacescanError, match="no albedo"):
        canonical_image(bare, grid)
    with pytest.raises(FacescanError, match="values must be"):
        canonical_image(form, grid, values=np.zeros(3))
    with pytest.raises(FacescanError, match="NaN"):
        canonical_image(form, grid, values=np.full(form.n_points, np.nan))
