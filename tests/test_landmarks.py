"""Tests of facescan.recognition.landmarks on scans of model faces (H1's virtual scanner, pose and defects included)."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition import preprocess as pp
from facescan.recognition.landmarks import Landmarks, find_landmarks
from test_preprocess_support import model_scan, prepared

CASES = [("neutral", (0.0, 0.0, 0.0)), ("open", (4.0, -3.0, 3.0)), ("smile", (-4.0, 2.0, -3.0))]


@pytest.fixture(scope="module", params=CASES, ids=[c[0] for c in CASES])
def found(request, face_model):
    expression, pose = request.param
    cleaned, landmarks, truth, _ = prepared(face_model, seed=5, expression=expression, pose=pose)
    return expression, cleaned, landmarks, truth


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


def test_no_mouth_is_an_error(face_model):
    surface, truth, _ = model_scan(face_model, seed=5)
    cleaned = pp.clean(surface)
    # Cut the scan off just below the nose: nose and bridge present, no mouth.
    chin_side = (cleaned.vertices[:, 1] - truth["nose_tip"][1]) > 15.0
    with pytest.raises(FacescanError, match="mouth"):
        find_landmarks(cleaned.submesh(~chin_side))
