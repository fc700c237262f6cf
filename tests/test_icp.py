"""Trimmed ICP: recovery of known rigid motions, partial overlap, multi-start, normals and errors."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.geometry.measures import vertex_normals
from facescan.recognition.icp import (IcpTarget, icp, icp_batch, multi_start_icp, rotation_from_vector, rotations_about_axes,
                                      subsample_indices)


def bumpy_surface(n=40, size=80.0):
    """A height field (mm) with a few smooth bumps, as a triangle mesh."""
    u, v = np.meshgrid(np.linspace(-size / 2, size / 2, n), np.linspace(-size / 2, size / 2, n))
    jitter = np.random.default_rng(n).uniform(-0.3, 0.3, size=(2,) + u.shape) * size / n  # a regular grid aliases
    u, v = u + jitter[0], v + jitter[1]
    z = 12 * np.exp(-(u ** 2 + v ** 2) / 300) + 4 * np.sin(u / 9) * np.cos(v / 13)
    pts = np.column_stack([u.ravel(), v.ravel(), z.ravel()])
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a = i * n + j
            faces += [[a, a + 1, a + n + 1], [a, a + n + 1, a + n]]
    return pts, np.array(faces)


def test_vertex_normals_of_a_plane_and_a_sphere():
    pts, faces = bumpy_surface(n=10)
    flat = pts.copy()
    flat[:, 2] = 0
    normals = vertex_normals(flat, faces)
    np.testing.assert_allclose(np.abs(normals[:, 2]), 1.0)
    from scipy.spatial import ConvexHull
    sphere = np.random.default_rng(0).normal(size=(300, 3))
    sphere /= np.linalg.norm(sphere, axis=1, keepdims=True)
    faces = ConvexHull(sphere).simplices
    a, b, c = sphere[faces[:, 0]], sphere[faces[:, 1]], sphere[faces[:, 2]]
    outward = (np.cross(b - a, c - a) * (a + b + c)).sum(1) > 0
    faces = np.where(outward[:, None], faces, faces[:, ::-1])  # hull simplices come unoriented
    n = vertex_normals(sphere, faces)
    cosines = (n * sphere).sum(1)
    assert cosines.min() > 0.9 and np.median(cosines) > 0.99


@pytest.mark.parametrize("method", ["point-to-plane", "point-to-point"])
def test_icp_recovers_a_known_motion(method):
    pts, faces = bumpy_surface()
    target = IcpTarget.build(pts, vertex_normals(pts, faces))
    rng = np.random.default_rng(1)
    true_r = rotation_from_vector(np.deg2rad([4.0, -3.0, 6.0]))
    true_t = np.array([2.0, -1.5, 1.0])
    source = (pts - true_t) @ true_r  # target = true_r @ source + true_t
    if method == "point-to-plane":  # a subsample with noise: point-to-plane slides along the surface
        source = source[subsample_indices(len(source), 700, seed=2)] + rng.normal(scale=0.02, size=(700, 3))
    res = icp(source, target, iterations=100, trim=1.0, method=method, tolerance=1e-9)
    np.testing.assert_allclose(res.rotation, true_r, atol=2e-3)
    np.testing.assert_allclose(res.translation, true_t, atol=0.1)
    assert res.rms < 0.1


def test_trimming_handles_partial_overlap():
    pts, faces = bumpy_surface()
    target = IcpTarget.build(pts, vertex_normals(pts, faces))
    true_r = rotation_from_vector(np.deg2rad([0.0, 2.0, -5.0]))
    true_t = np.array([1.0, 0.5, -0.5])
    part = pts[pts[:, 0] > -10]  # 62 % of the surface, plus a flap that is not on the target at all
    flap = part[part[:, 0] > 30] + [0, 0, 15.0]
    source = (np.vstack([part, flap]) - true_t) @ true_r
    res = icp(source, target, iterations=60, trim=0.8, tolerance=1e-8)
    np.testing.assert_allclose(res.rotation, true_r, atol=3e-3)
    assert res.rms < 0.05
    untrimmed = icp(source, target, iterations=60, trim=1.0, tolerance=1e-8)
    assert untrimmed.rms > 5 * res.rms


def test_multi_start_escapes_a_bad_start_and_batch_matches_single_runs():
    pts, faces = bumpy_surface()
    target = IcpTarget.build(pts, vertex_normals(pts, faces))
    true_r = rotation_from_vector(np.deg2rad([0.0, 0.0, 70.0]))  # too far for a single start at identity
    source = pts[subsample_indices(len(pts), 500)] @ true_r
    single = icp(source, target, iterations=40, trim=0.9)
    starts = rotations_about_axes(tuple(range(-180, 180, 30)), (2,))
    best = multi_start_icp(source, target, starts, iterations=40, trim=0.9, centre_source=np.zeros(3),
                           centre_target=np.zeros(3))
    assert best.rms < 0.05 < single.rms
    np.testing.assert_allclose(best.rotation, true_r, atol=1e-3)
    r, t, rms, _ = icp_batch(source, target, starts[:3], np.zeros((3, 3)), iterations=5, trim=0.9, tolerance=0)
    for k in range(3):
        one = icp(source, target, rotation=starts[k], iterations=5, trim=0.9, tolerance=0)
        np.testing.assert_allclose(r[k], one.rotation, atol=1e-12)
        assert rms[k] == pytest.approx(one.rms, rel=1e-9)


def test_improper_start_stays_improper():
    pts, faces = bumpy_surface(n=20)
    mirror = np.diag([-1.0, 1.0, 1.0])
    target = IcpTarget.build(pts, vertex_normals(pts, faces))
    source = pts @ mirror  # a mirror image of the target
    res = icp(source, target, rotation=mirror, iterations=10)
    assert np.linalg.det(res.rotation) == pytest.approx(-1.0)
    assert res.rms < 1e-6


def test_icp_errors():
    pts, faces = bumpy_surface(n=10)
    with pytest.raises(FacescanError, match="target normals must be"):
        IcpTarget.build(pts, np.zeros((3, 3)))
    target = IcpTarget.build(pts)
    with pytest.raises(FacescanError, match="needs target normals"):
        icp(pts, target)
    with pytest.raises(FacescanError, match="non-finite"):
        icp(np.full((10, 3), np.nan), target, method="point-to-point")
    with pytest.raises(FacescanError, match=r"\(n >= 6, 3\)"):
        icp(np.zeros((4, 2)), target, method="point-to-point")
    with pytest.raises(FacescanError, match="trim"):
        icp(pts, target, method="point-to-point", trim=0)
    with pytest.raises(FacescanError, match="unknown ICP method"):
        icp(pts, target, method="magic")
