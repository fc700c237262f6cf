"""Tests of facescan.recognition.mask's border stability: the crop region must not follow the resampling."""

import cv2
import numpy as np

from facescan.geometry.surface import Surface
from facescan.geometry.topology import boundary_loops
from facescan.recognition.mask import crop_face, drop_nonmanifold


def _footprint(surface: Surface, origin: np.ndarray) -> np.ndarray:
    """(300, 300) bool: the mesh's camera-x-y footprint at 1 mm, centred on `origin`."""
    image = np.zeros((300, 300), np.uint8)
    pts = np.round((surface.vertices[:, :2] - origin[:2] + 150.0) * 4).astype(np.int32)
    cv2.fillPoly(image, list(pts[surface.faces]), 1, shift=2)
    return image.astype(bool)


def test_crop_region_does_not_move_with_n_points(prepared):
    cleaned, landmarks, _, _ = prepared(expression="neutral")
    small, large = (crop_face(cleaned, landmarks, n_points=n) for n in (1500, 2500))
    assert abs(small.meta["coarse_mask_area_mm2"] - large.meta["coarse_mask_area_mm2"]) < 1e-6  # one mask
    a = _footprint(small.surface, landmarks.positions["nose_tip"])
    b = _footprint(large.surface, landmarks.positions["nose_tip"])
    # Old code (each resampling re-thresholded): IoU 0.966, ~670 mm^2 differing; now 0.98, ~375 mm^2.
    assert (a & b).sum() / (a | b).sum() > 0.975
    for crop in (small, large):
        assert len(boundary_loops(crop.surface)) == 2 and crop.meta["euler_characteristic"] == 0


def test_fold_over_triangles_are_dropped():
    square = np.array([[0, 0, 0], [10, 0, 0], [10, 10, 0], [0, 10, 0], [5, -8, 3]], float)
    faces = np.array([[0, 1, 2], [0, 2, 3], [1, 0, 4], [0, 1, 4]])  # edge 0-1 in three triangles
    out = drop_nonmanifold(Surface(square, faces))
    assert out.n_faces == 1 and sorted(out.faces[0]) == [0, 2, 3]
    clean = Surface(square, faces[:2])
    assert drop_nonmanifold(clean).n_faces == 2
