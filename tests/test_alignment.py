"""Alignment of canonical forms: principal and landmark frames, their ambiguity groups, R^3 and S^3."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.alignment import (REFLECTION_3, align, random_isometry, signed_permutations,
                                   triangle_areas_and_centroids)


def face_like(rng, n=400):
    """A flattened, nearly round cloud with a 'nose' bump, plus nose and sellion indices."""
    u = rng.uniform(-1, 1, size=(n, 2)) * [50.0, 46.0]  # nearly round in-plane: the PCA axes are ambiguous
    z = 25 * np.exp(-((u[:, 0] / 12) ** 2 + ((u[:, 1] + 5) / 18) ** 2)) - 0.004 * (u ** 2).sum(1)
    pts = np.column_stack([u, z])
    nose = int(np.argmax(z))
    sellion = int(np.argmin(np.abs(u[:, 0]) + np.abs(u[:, 1] - 25)))
    return pts, {"nose_tip": nose, "sellion": sellion}


def test_signed_permutations():
    for dim, count in ((2, 8), (3, 48), (4, 384)):
        g = signed_permutations(dim)
        assert g.shape == (count, dim, dim)
        np.testing.assert_array_equal(g[0], np.eye(dim))
        np.testing.assert_allclose(g @ g.transpose(0, 2, 1), np.broadcast_to(np.eye(dim), g.shape), atol=0)
        assert len({q.tobytes() for q in g}) == count


def test_triangle_areas_in_any_dimension():
    tri = np.array([[0, 1, 2]])
    pts3 = np.array([[0, 0, 0], [3.0, 0, 0], [0, 4.0, 0]])
    areas, centroids = triangle_areas_and_centroids(pts3, tri)
    assert areas[0] == pytest.approx(6.0)
    np.testing.assert_allclose(centroids[0], [1, 4 / 3, 0])
    q, _ = random_isometry(4, np.random.default_rng(0))
    pts4 = np.column_stack([pts3, np.zeros(3)]) @ q.T
    assert triangle_areas_and_centroids(pts4, tri)[0][0] == pytest.approx(6.0)


def test_pca_frame_recovers_known_axes():
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(2000, 3)) * [30.0, 10.0, 3.0]
    q, t = random_isometry(3, rng, translation_scale=50)
    a = align(pts @ q.T + t, space="r3", mode="pca")
    assert a.mode == "pca" and len(a.group) == 48
    # frame rows are the original axes up to sign
    np.testing.assert_allclose(np.abs(a.frame @ q), np.eye(3), atol=0.03)
    np.testing.assert_allclose(a.centre, t, atol=1.5)


@pytest.mark.parametrize("reflect", [False, True])
def test_landmark_frame_is_invariant_up_to_its_group(reflect):
    rng = np.random.default_rng(2)
    pts, lm = face_like(rng)
    base = align(pts, space="r3", landmarks=lm)
    assert base.mode == "landmarks"
    np.testing.assert_array_equal(base.group[1], REFLECTION_3)
    q, t = random_isometry(3, rng, reflect=reflect, translation_scale=100)
    moved = align(pts @ q.T + t, space="r3", landmarks=lm)
    a, b = base.apply(pts), moved.apply(pts @ q.T + t)
    errors = [np.abs(a - b @ g.T).max() for g in base.group]
    assert min(errors) < 1e-9
    assert max(errors) > 1.0  # the two group elements really differ


def test_landmark_frame_axes_point_along_the_face():
    rng = np.random.default_rng(3)
    pts, lm = face_like(rng)
    a = align(pts, space="r3", landmarks=lm)
    aligned = a.apply(pts)
    assert aligned[lm["nose_tip"], 2] > 10          # z points out of the face, through the nose
    assert aligned[lm["sellion"], 1] > aligned[lm["nose_tip"], 1] + 10  # y from the nose up to the sellion


def test_pca_frame_is_invariant_up_to_its_48_element_group():
    rng = np.random.default_rng(4)
    pts, _ = face_like(rng)
    faces = np.array([[i, i + 1, i + 2] for i in range(0, 390, 3)])
    base = align(pts, faces=faces, space="r3", mode="pca")
    q, t = random_isometry(3, rng, reflect=True, translation_scale=30)
    other = align(pts @ q.T + t, faces=faces, space="r3", mode="pca")
    a, b = base.apply(pts), other.apply(pts @ q.T + t)
    assert min(np.abs(a - b @ g.T).max() for g in base.group) < 1e-8


def test_s3_alignment_has_no_translation_and_is_o4_invariant():
    rng = np.random.default_rng(5)
    pts, lm = face_like(rng)
    R = 90.0
    x = pts - pts.mean(0)
    r = np.linalg.norm(x, axis=1, keepdims=True)
    s3 = R * np.hstack([np.sin(r / R) * x / r, np.cos(r / R)])  # exponential map at the pole of S^3
    base = align(s3, space="s3", landmarks=lm)
    np.testing.assert_array_equal(base.centre, np.zeros(4))
    assert base.group.shape == (2, 4, 4)
    for reflect in (False, True):
        q, _ = random_isometry(4, rng, reflect=reflect)
        moved = align(s3 @ q.T, space="s3", landmarks=lm)
        a, b = base.apply(s3), moved.apply(s3 @ q.T)
        assert min(np.abs(a - b @ g.T).max() for g in base.group) < 1e-9
        assert np.all(b[:, 3] > 0)  # the 4th axis is the form's mean direction


def test_alignment_errors():
    rng = np.random.default_rng(6)
    pts, lm = face_like(rng, n=50)
    with pytest.raises(FacescanError, match="unknown alignment mode"):
        align(pts, mode="best")
    with pytest.raises(FacescanError, match="needs 'nose_tip' and 'sellion'"):
        align(pts, mode="landmarks", landmarks={"nose_tip": 1})
    with pytest.raises(FacescanError, match="not a point index"):
        align(pts, landmarks={"nose_tip": 1, "sellion": 999})
    with pytest.raises(FacescanError, match=r"\(n >= 4, 4\)"):
        align(pts, space="s3")
    with pytest.raises(FacescanError, match="'r3' and 's3'"):
        align(pts, space="s2")
    with pytest.raises(FacescanError, match="coincide"):
        align(pts, landmarks={"nose_tip": 3, "sellion": 3})
    with pytest.raises(FacescanError, match="zero mean direction"):
        sym = np.vstack([np.eye(4), -np.eye(4)])
        align(sym, space="s3", mode="pca")
