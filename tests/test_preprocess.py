"""Tests of facescan.recognition.preprocess: input checks, spikes, holes, smoothing, pieces and the isotropic resampling."""

import numpy as np
import pytest

from facescan.geometry.surface import RangeGrid
from facescan.errors import FacescanError
from facescan.recognition import preprocess as pp
from test_preprocess_support import model_scan


def grid_surface(height_fn, *, size_mm=200.0, step_mm=1.0, z0=600.0):
    """Camera-frame height-field surface: z = z0 - height(x, y) (the height grows toward the camera)."""
    n = int(size_mm / step_mm)
    y, x = np.mgrid[0:n, 0:n] * step_mm - size_mm / 2
    points = np.stack([x, y, z0 - height_fn(x, y)], axis=2)
    return RangeGrid(points, np.ones((n, n), bool)).to_surface()


@pytest.fixture(scope="module")
def scan(face_model):
    return model_scan(face_model, expression="open", pose=(4.0, -2.0, 2.0))[0]


def test_spike_is_removed_and_nothing_else():
    plane = grid_surface(lambda x, y: 0 * x, size_mm=60.0)
    spiky = plane.copy()
    i = int(np.argmin(np.linalg.norm(spiky.vertices[:, :2], axis=1)))
    spiky.vertices[i, 2] -= 5.0
    cleaned, removed = pp.remove_spikes(spiky)
    assert removed >= 1 and removed <= 7          # the spike, at most with its ring
    assert np.abs(cleaned.vertices[:, 2] - 600.0).max() < 1e-9
    _, none = pp.remove_spikes(plane)
    assert none == 0


def test_spike_on_a_sphere_keeps_the_curvature():
    R = 80.0
    sphere = grid_surface(lambda x, y: np.sqrt(np.maximum(R * R - x * x - y * y, 0.0)), size_mm=80.0, step_mm=0.8)
    sphere.vertices[np.argmin(np.linalg.norm(sphere.vertices[:, :2] - 10.0, axis=1)), 2] += 4.0
    cleaned, removed = pp.remove_spikes(sphere)
    assert 1 <= removed <= 7
    centre = np.array([0.0, 0.0, 600.0])
    radius = np.linalg.norm(cleaned.vertices - centre, axis=1)
    assert np.abs(radius - R).max() < 0.05


def test_small_hole_is_filled_and_border_kept():
    plane = grid_surface(lambda x, y: 0.1 * x, size_mm=60.0)
    hole = np.linalg.norm(plane.vertices[:, :2] - [5.0, 5.0], axis=1) < 1.6
    holed = plane.submesh(~hole)
    assert len(pp.boundary_loops(holed)) == 2
    filled, count = pp.fill_holes(holed)
    assert count == 1 and len(pp.boundary_loops(filled)) == 1
    # The new vertex lies on the plane, and the area is back to the plane's.
    assert np.isclose(pp.surface_area(filled.vertices, filled.faces), pp.surface_area(plane.vertices, plane.faces),
                      rtol=1e-3)


def test_big_hole_stays_open():
    plane = grid_surface(lambda x, y: 0 * x, size_mm=100.0)
    mouth = (np.abs(plane.vertices[:, 0]) < 20) & (np.abs(plane.vertices[:, 1]) < 4)
    filled, count = pp.fill_holes(plane.submesh(~mouth))
    assert count == 0 and len(pp.boundary_loops(filled)) == 2


def test_smoothing_removes_noise_without_shrinking():
    rng = np.random.default_rng(1)
    R = 90.0
    sphere = grid_surface(lambda x, y: np.sqrt(np.maximum(R * R - x * x - y * y, 0.0)), size_mm=100.0)
    noisy = sphere.copy()
    noisy.vertices[:, 2] += rng.normal(0, 0.2, len(noisy.vertices))
    smoothed = pp.smooth(noisy, iterations=5)
    radius = lambda s: np.linalg.norm(s.vertices - [0, 0, 600.0], axis=1)  # noqa: E731
    assert np.std(radius(smoothed) - R) < 0.5 * np.std(radius(noisy) - R)
    assert abs(np.mean(radius(smoothed)) - R) < 0.05   # Taubin does not shrink


def test_clean_scan(scan):
    cleaned = pp.clean(scan)
    info = cleaned.meta["clean"]
    assert info["holes_filled"] >= 1 and cleaned.albedo is not None
    assert 0.9 * scan.n_vertices < cleaned.n_vertices < 1.05 * scan.n_vertices
    # No small pieces, and the open mouth is still a hole (a loop besides the outer border).
    label = pp.face_components(cleaned)[1][np.unique(cleaned.faces)]
    sizes = np.bincount(label)
    sizes = sizes[sizes > 0]
    assert sizes.min() >= 0.05 * sizes.max()      # loose bits dropped (the neck below the jaw may stay)
    assert len(pp.boundary_loops(cleaned)) >= 2
    assert np.isclose(np.ptp(cleaned.vertices[:, 0]), np.ptp(scan.vertices[:, 0]), rtol=0.05)  # still mm


def test_nan_is_an_error(scan):
    bad = scan.copy()
    bad.vertices[10] = np.nan
    with pytest.raises(FacescanError, match="NaN"):
        pp.clean(bad)


def test_metres_is_an_error(scan):
    metres = scan.copy()
    metres.vertices /= 1000.0
    with pytest.raises(FacescanError, match="metres.*1000"):
        pp.clean(metres)


def test_too_few_points_is_an_error(scan):
    few = scan.submesh(np.arange(scan.n_vertices) < 500)
    with pytest.raises(FacescanError, match="too few points"):
        pp.clean(few)


@pytest.mark.parametrize("shape", ["plane", "sphere"])
def test_no_face_is_an_error(shape):
    if shape == "plane":
        surface = grid_surface(lambda x, y: 0.05 * x, size_mm=200.0, step_mm=1.5)
    else:
        surface = grid_surface(lambda x, y: np.sqrt(np.maximum(150.0 ** 2 - x * x - y * y, 0.0)), size_mm=200.0,
                               step_mm=1.5)
    with pytest.raises(FacescanError, match="no face in view"):
        pp.clean(surface)


def test_tiny_object_is_an_error():
    small = grid_surface(lambda x, y: 0 * x, size_mm=40.0, step_mm=0.5)
    with pytest.raises(FacescanError, match="no face in view"):
        pp.clean(small)


def test_remesh_is_isotropic(scan):
    cleaned = pp.clean(scan)
    keep = np.linalg.norm(cleaned.vertices - cleaned.vertices[np.argmin(cleaned.vertices[:, 2])], axis=1) < 80
    crop = cleaned.submesh(keep)
    out = pp.remesh(crop, 2500)
    q = pp.triangle_quality(out)
    assert 0.85 * 2500 < out.n_vertices < 1.15 * 2500
    assert q["obtuse_percent"] < 12.0 and q["min_angle_p5_deg"] > 25.0
    assert out.albedo is not None and 0 <= out.albedo.min() and out.albedo.max() <= 1
    # Same surface: area within 10 % (steep rims seen edge-on and fine-scale roughness are lost),
    # every new vertex on the old surface (within noise).
    assert np.isclose(pp.surface_area(out.vertices, out.faces), pp.surface_area(crop.vertices, crop.faces), rtol=0.10)
    from scipy.spatial import cKDTree
    assert np.percentile(cKDTree(crop.vertices).query(out.vertices)[0], 95) < 1.0
