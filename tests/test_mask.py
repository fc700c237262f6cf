"""Tests of facescan.recognition.mask: geodesic crop with the lip cut on scans of model faces."""

import numpy as np
import potpourri3d as pp3d
import pytest
from scipy.spatial import cKDTree

from facescan.errors import FacescanError
from facescan.geometry.surface import Surface
from facescan.geometry.topology import boundary_loops
from facescan.recognition.mask import FaceCrop, check_connected, crop_face, within_reach


@pytest.fixture(scope="module")
def crop_of(prepared):
    """``crop_of(expression)``: (FaceCrop, cleaned scan, camera-frame model vertices) of a model face in the
    expression's standard pose, cropped once per module."""
    crops = {}

    def crop(expression):
        if expression not in crops:
            cleaned, landmarks, _, cam = prepared(expression=expression)
            crops[expression] = (crop_face(cleaned, landmarks), cleaned, cam)
        return crops[expression]
    return crop


@pytest.mark.parametrize("expression", ["neutral", "open", "smile"])
def test_crop_size_quality_and_landmarks(crop_of, prepared, expression):
    crop, cleaned, _ = crop_of(expression)
    assert isinstance(crop, FaceCrop)
    assert 0.85 * 2500 <= crop.surface.n_vertices <= 1.15 * 2500
    q = crop.meta["quality"]
    assert q["obtuse_percent"] < 12.0 and q["min_angle_p5_deg"] > 25.0
    lm = prepared(expression=expression)[1]
    assert np.linalg.norm(crop.surface.vertices[crop.landmarks["nose_tip"]] - lm.positions["nose_tip"]) < 1e-6
    assert np.linalg.norm(crop.surface.vertices[crop.landmarks["sellion"]] - lm.positions["sellion"]) < 1e-6
    assert crop.surface.albedo is not None


def test_open_and_closed_mouth_have_one_topology(crop_of):
    closed, _, _ = crop_of("neutral")
    opened, _, _ = crop_of("open")
    for crop in (closed, opened):
        assert len(boundary_loops(crop.surface)) == 2          # the outer border and the mouth
        assert crop.meta["euler_characteristic"] == 0             # a disk with one hole
        assert crop.lip_cut.size >= 10
    assert check_connected(closed.surface).n_vertices == closed.surface.n_vertices


@pytest.mark.parametrize("expression", ["neutral", "open"])
def test_geodesics_go_around_the_mouth(crop_of, expression):
    crop, _, _ = crop_of(expression)
    V, F = crop.surface.vertices, crop.surface.faces
    upper, lower = crop.landmarks["upper_lip"], crop.landmarks["lower_lip"]
    geodesic = pp3d.MeshHeatMethodDistanceSolver(V, F).compute_distance(upper)[lower]
    euclidean = np.linalg.norm(V[upper] - V[lower])
    assert geodesic > 1.8 * euclidean and geodesic > euclidean + 25.0


@pytest.mark.parametrize("expression", ["open", "smile"])
def test_mask_does_not_drift_with_expression(crop_of, face_model, expression):
    """The same model face vertices fall inside the mask for neutral and expressive scans."""
    face = face_model.region_mask("face")

    def inside(name):
        crop, cleaned, cam = crop_of(name)
        seen = cKDTree(cleaned.vertices).query(cam)[0] < 1.5
        return cKDTree(crop.surface.vertices).query(cam)[0] < 2.5, seen

    a, seen_a = inside("neutral")
    b, seen_b = inside(expression)
    both = face & seen_a & seen_b
    iou = (a & b & both).sum() / ((a | b) & both).sum()
    assert iou > 0.9
    area = [crop_of(n)[0].meta["mask_area_mm2"] for n in ("neutral", expression)]
    assert abs(area[1] - area[0]) < 0.08 * area[0]


def test_disconnected_mask_is_an_error():
    tri = np.array([[0, 1, 2], [0, 2, 3]])
    square = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0]], float)
    two = Surface(np.vstack([square, square + [50, 0, 0]]), np.vstack([tri, tri + 4]))
    with pytest.raises(FacescanError, match="disconnected"):
        check_connected(two, anchors=(0, 4))
    with pytest.raises(FacescanError, match="disconnected"):
        check_connected(two, anchors=(0, 1))


def test_bad_parameters_are_errors(prepared):
    cleaned, landmarks, _, _ = prepared(expression="neutral")
    with pytest.raises(FacescanError, match="n_points"):
        crop_face(cleaned, landmarks, n_points=10)
    with pytest.raises(FacescanError, match="radii"):
        crop_face(cleaned, landmarks, radius_mm=-5)


def test_within_reach_is_the_k_d_tree_answer():
    rng = np.random.default_rng(7)
    points = rng.uniform(-100, 100, (5000, 3))
    for k in (1, 2, 30):
        centres = rng.uniform(-60, 60, (k, 3))
        d = cKDTree(centres).query(points)[0]
        for radius in (5.0, 35.0, 90.0):
            assert np.array_equal(within_reach(points, centres, radius), d <= radius)
    # A point exactly at the radius is within reach, as with the k-d tree.
    assert within_reach(np.array([[3.0, 4.0, 0.0]]), np.zeros((1, 3)), 5.0).all()
