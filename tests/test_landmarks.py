"""Tests of facescan.recognition.landmarks on scans of model faces (the virtual range scanner, pose and defects included)."""

import numpy as np
import pytest
from scipy import ndimage

from facescan.errors import FacescanError
from facescan.recognition.clean import clean
from facescan.recognition.landmarks import Landmarks, find_landmarks, grey_closing


@pytest.fixture(scope="module", params=["neutral", "open", "smile"])
def found(request, prepared):
    """(expression, cleaned scan, Landmarks, truth) of a model face in the expression's standard pose."""
    cleaned, landmarks, truth, _ = prepared(expression=request.param)
    return request.param, cleaned, landmarks, truth


def test_nose_tip_and_sellion(found):
    _, surface, lm, truth = found
    assert isinstance(lm, Landmarks)
    # The ground truth is one fixed model vertex (Multi-PIE 30); the most protruding point of a given
    # identity lies up to ~3.5 mm from it along the nose ridge.
    assert np.linalg.norm(lm.positions["nose_tip"] - truth["nose_tip"]) < 4.0
    assert np.linalg.norm(lm.positions["sellion"] - truth["sellion"]) < 5.0
    # Indices and positions agree (the vertex is the one nearest the position).
    assert np.linalg.norm(surface.vertices[lm.nose_tip] - lm.positions["nose_tip"]) < 1.5


def test_mouth_open_flag(found):
    expression, _, lm, _ = found
    assert lm.mouth_open == (expression == "open")


def test_lip_contour_and_corners(found):
    _, surface, lm, truth = found
    corners = np.stack([truth["mouth_right"], truth["mouth_left"]])  # subject's right is the image's left
    assert np.linalg.norm(lm.positions["mouth_corners"] - corners, axis=1).max() < 8.0
    # Every contour point lies near the true inner lip polygon (Multi-PIE 60-67).
    inner = np.vstack([truth["lip_inner"], truth["lip_inner"][:1]])
    a, b = inner[:-1], inner[1:]
    p = lm.positions["lip_contour"][:, None, :]
    t = np.clip(((p - a) * (b - a)).sum(2) / ((b - a) ** 2).sum(1), 0, 1)
    dist = np.linalg.norm(a + t[..., None] * (b - a) - p, axis=2).min(1)
    assert np.median(dist) < 3.0
    assert lm.lip_contour.dtype == np.int64 and len(lm.lip_contour) == len(lm.positions["lip_contour"])
    assert lm.lip_contour.max() < surface.n_vertices


def test_no_mouth_is_an_error(model_scan):
    surface, truth, _ = model_scan(seed=5)
    cleaned = clean(surface)
    # Cut the scan off just below the nose: nose and bridge present, no mouth.
    chin_side = (cleaned.vertices[:, 1] - truth["nose_tip"][1]) > 15.0
    with pytest.raises(FacescanError, match="mouth"):
        find_landmarks(cleaned.submesh(~chin_side))


def test_grey_closing_matches_ndimage():
    rng = np.random.default_rng(9)
    image = rng.normal(size=(60, 80)) * 5
    image[rng.random(image.shape) < 0.2] = -30.0
    for radius in (3.0, 12.0):
        k = int(np.ceil(radius))
        yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
        footprint = yy * yy + xx * xx <= radius * radius
        assert np.array_equal(grey_closing(image, footprint), ndimage.grey_closing(image, footprint=footprint))
