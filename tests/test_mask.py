"""Tests of facescan.recognition.mask: geodesic crop with the lip cut on scans of model faces."""

import numpy as np
import potpourri3d as pp3d
import pytest
from scipy.spatial import cKDTree

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.recognition import preprocess as pp
from facescan.recognition.mask import FaceCrop, check_connected, crop_face
from test_landmarks import CASES
from test_preprocess_support import prepared

_CROPS = {}


def crop_of(model, expression):
    if expression not in _CROPS:
        pose = dict(CASES)[expression]
        cleaned, landmarks, truth, cam = prepared(model, seed=5, expression=expression, pose=pose)
        _CROPS[expression] = (crop_face(cleaned, landmarks), cleaned, cam)
    return _CROPS[expression]


@pytest.mark.parametrize("expression", ["neutral", "open", "smile"])
def test_crop_size_quality_and_landmarks(face_model, expression):
    crop, cleaned, _ = crop_of(face_model, expression)
    assert isinstance(crop, FaceCrop)
    assert 0.85 * 2500 <= crop.surface.n_vertices <= 1.15 * 2500
    q = crop.meta["quality"]
    assert q["obtuse_percent"] < 12.0 and q["min_angle_p5_deg"] > 25.0
    lm = prepared(face_model, seed=5, expression=expression, pose=dict(CASES)[expression])[1]
    assert np.linalg.norm(crop.surface.vertices[crop.landmarks["nose_tip"]] - lm.positions["nose_tip"]) < 1e-6
    assert np.linalg.norm(crop.surface.vertices[crop.landmarks["sellion"]] - lm.positions["sellion"]) < 1e-6
    assert crop.surface.albedo is not None


def test_open_and_closed_mouth_have_one_topology(face_model):
    closed, _, _ = crop_of(face_model, "neutral")
    opened, _, _ = crop_of(face_model, "open")
    for crop in (closed, opened):
        assert len(pp.boundary_loops(crop.surface)) == 2          # the outer border and the mouth
        assert crop.meta["euler_characteristic"] == 0             # a disk with one hole
        assert crop.lip_cut.size >= 10
    assert check_connected(closed.surface).n_vertices == closed.surface.n_vertices


@pytest.mark.parametrize("expression", ["neutral", "open"])
def test_geodesics_go_around_the_mouth(face_model, expression):
    crop, _, _ = crop_of(face_model, expression)
    V, F = crop.surface.vertices, crop.surface.faces
    upper, lower = crop.landmarks["upper_lip"], crop.landmarks["lower_lip"]
    geodesic = pp3d.MeshHeatMethodDistanceSolver(V, F).compute_distance(upper)[lower]
    euclidean = np.linalg.norm(V[upper] - V[lower])
    assert geodesic > 1.8 * euclidean and geodesic > euclidean + 25.0


@pytest.mark.parametrize("expression", ["open", "smile"])
def test_mask_does_not_drift_with_expression(face_model, expression):
    """The same model face vertices fall inside the mask for neutral and expressive scans."""
    face = face_model.region_mask("face")

    def inside(name):
        crop, cleaned, cam = crop_of(face_model, name)
        seen = cKDTree(cleaned.vertices).query(cam)[0] < 1.5
        return cKDTree(crop.surface.vertices).query(cam)[0] < 2.5, seen

    a, seen_a = inside("neutral")
    b, seen_b = inside(expression)
    both = face & seen_a & seen_b
    iou = (a & b & both).sum() / ((a | b) & both).sum()
    assert iou > 0.9
    area = [crop_of(face_model, n)[0].meta["mask_area_mm2"] for n in ("neutral", expression)]
    assert abs(area[1] - area[0]) < 0.08 * area[0]


def test_disconnected_mask_is_an_error():
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    square = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    two = Surface(np.vstack([square, square + [50, 0, 0]]), np.vstack([tri, tri + 4]))
    with pytest.raises(FacescanError, match="disconnected"):
        check_connected(two, anchors=(0, 4))
    with pytest.raises(FacescanError, match="disconnected"):
        check_connected(two, anchors=(0, 1))


def test_bad_parameters_are_errors(face_model):
    cleaned, landmarks, _, _ = prepared(face_model, seed=5, expression="neutral", pose=dict(CASES)["neutral"])
    with pytest.raises(FacescanError, match="n_points"):
        crop_face(cleaned, landmarks, n_points=10)
    with pytest.raises(FacescanError, match="radii"):
        crop_face(cleaned, landmarks, radius_mm=-5)
