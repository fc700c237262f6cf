"""Tests of facescan.recognition.clean: input checks, spikes, holes, smoothing and loose pieces."""

import numpy as np
import pytest
from scipy import sparse

from facescan.errors import FacescanError
from facescan.geometry.measures import surface_area
from facescan.geometry.surface import RangeGrid, Surface
from facescan.geometry.topology import boundary_half_edges, boundary_loops, build_edge_table, face_components
from facescan.recognition.clean import clean, fill_holes, keep_main_pieces, remove_spikes, smooth


def grid_surface(height_fn, *, size_mm=200.0, step_mm=1.0, z0=600.0):
    """Camera-frame height-field surface: z = z0 - height(x, y) (the height grows toward the camera)."""
    n = int(size_mm / step_mm)
    y, x = np.mgrid[0:n, 0:n] * step_mm - size_mm / 2
    points = np.stack([x, y, z0 - height_fn(x, y)], axis=2)
    return RangeGrid(points, np.ones((n, n), bool)).to_surface()


@pytest.fixture(scope="module")
def scan(model_scan):
    return model_scan(expression="open", pose=(4.0, -2.0, 2.0))[0]


def test_spike_is_removed_and_nothing_else():
    plane = grid_surface(lambda x, y: 0 * x, size_mm=60.0)
    spiky = plane.copy()
    i = int(np.argmin(np.linalg.norm(spiky.vertices[:, :2], axis=1)))
    spiky.vertices[i, 2] -= 5.0
    cleaned, removed = remove_spikes(spiky)
    assert removed >= 1 and removed <= 7          # the spike, at most with its ring
    assert np.abs(cleaned.vertices[:, 2] - 600.0).max() < 1e-9
    _, none = remove_spikes(plane)
    assert none == 0


def test_spike_on_a_sphere_keeps_the_curvature():
    R = 80.0
    sphere = grid_surface(lambda x, y: np.sqrt(np.maximum(R * R - x * x - y * y, 0.0)), size_mm=80.0, step_mm=0.8)
    sphere.vertices[np.argmin(np.linalg.norm(sphere.vertices[:, :2] - 10.0, axis=1)), 2] += 4.0
    cleaned, removed = remove_spikes(sphere)
    assert 1 <= removed <= 7
    centre = np.array([0.0, 0.0, 600.0])
    radius = np.linalg.norm(cleaned.vertices - centre, axis=1)
    assert np.abs(radius - R).max() < 0.05


def test_small_hole_is_filled_and_border_kept():
    plane = grid_surface(lambda x, y: 0.1 * x, size_mm=60.0)
    hole = np.linalg.norm(plane.vertices[:, :2] - [5.0, 5.0], axis=1) < 1.6
    holed = plane.submesh(~hole)
    assert len(boundary_loops(holed)) == 2
    filled, count = fill_holes(holed)
    assert count == 1 and len(boundary_loops(filled)) == 1
    # The new vertex lies on the plane, and the area is back to the plane's.
    assert np.isclose(surface_area(filled.vertices, filled.faces), surface_area(plane.vertices, plane.faces),
                      rtol=1e-3)


def test_big_hole_stays_open():
    plane = grid_surface(lambda x, y: 0 * x, size_mm=100.0)
    mouth = (np.abs(plane.vertices[:, 0]) < 20) & (np.abs(plane.vertices[:, 1]) < 4)
    filled, count = fill_holes(plane.submesh(~mouth))
    assert count == 0 and len(boundary_loops(filled)) == 2


def test_smoothing_removes_noise_without_shrinking():
    rng = np.random.default_rng(1)
    R = 90.0
    sphere = grid_surface(lambda x, y: np.sqrt(np.maximum(R * R - x * x - y * y, 0.0)), size_mm=100.0)
    noisy = sphere.copy()
    noisy.vertices[:, 2] += rng.normal(0, 0.2, len(noisy.vertices))
    smoothed = smooth(noisy, iterations=5)
    radius = lambda s: np.linalg.norm(s.vertices - [0, 0, 600.0], axis=1)  # noqa: E731
    assert np.std(radius(smoothed) - R) < 0.5 * np.std(radius(noisy) - R)
    assert abs(np.mean(radius(smoothed)) - R) < 0.05   # Taubin does not shrink


def test_clean_scan(scan):
    cleaned = clean(scan)
    info = cleaned.meta["clean"]
    assert info["holes_filled"] >= 1 and cleaned.albedo is not None
    assert 0.9 * scan.n_vertices < cleaned.n_vertices < 1.05 * scan.n_vertices
    # No small pieces, and the open mouth is still a hole (a loop besides the outer border).
    label = face_components(cleaned)[1][np.unique(cleaned.faces)]
    sizes = np.bincount(label)
    sizes = sizes[sizes > 0]
    assert sizes.min() >= 0.05 * sizes.max()      # loose bits dropped (the neck below the jaw may stay)
    assert len(boundary_loops(cleaned)) >= 2
    assert np.isclose(np.ptp(cleaned.vertices[:, 0]), np.ptp(scan.vertices[:, 0]), rtol=0.05)  # still mm


def test_nan_is_an_error(scan):
    bad = scan.copy()
    bad.vertices[10] = np.nan
    with pytest.raises(FacescanError, match="NaN"):
        clean(bad)


def test_metres_is_an_error(scan):
    metres = scan.copy()
    metres.vertices /= 1000.0
    with pytest.raises(FacescanError, match="metres.*1000"):
        clean(metres)


def test_too_few_points_is_an_error(scan):
    few = scan.submesh(np.arange(scan.n_vertices) < 500)
    with pytest.raises(FacescanError, match="too few points"):
        clean(few)


@pytest.mark.parametrize("shape", ["plane", "sphere"])
def test_no_face_is_an_error(shape):
    if shape == "plane":
        surface = grid_surface(lambda x, y: 0.05 * x, size_mm=200.0, step_mm=1.5)
    else:
        surface = grid_surface(lambda x, y: np.sqrt(np.maximum(150.0 ** 2 - x * x - y * y, 0.0)), size_mm=200.0,
                               step_mm=1.5)
    with pytest.raises(FacescanError, match="no face in view"):
        clean(surface)


def test_tiny_object_is_an_error():
    small = grid_surface(lambda x, y: 0 * x, size_mm=40.0, step_mm=0.5)
    with pytest.raises(FacescanError, match="no face in view"):
        clean(small)


def test_taubin_smoothing_matches_the_sparse_matrix_form(bumpy_patch):
    V, F = bumpy_patch()
    V = V + np.random.default_rng(3).normal(scale=0.2, size=V.shape)
    out = smooth(Surface(V, F), iterations=3, lam=0.5, mu=-0.53)
    undirected = np.unique(np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1), axis=0)
    A = sparse.coo_matrix((np.ones(2 * len(undirected)), (np.r_[undirected[:, 0], undirected[:, 1]],
                                                       np.r_[undirected[:, 1], undirected[:, 0]])),
                          shape=(len(V), len(V))).tocsr()
    degree = np.asarray(A.sum(1)).ravel()
    W = sparse.diags(1.0 / np.maximum(degree, 1)) @ A
    fixed = np.zeros(len(V), bool)
    fixed[boundary_half_edges(F).ravel()] = True
    fixed |= degree == 0
    ref = V.copy()
    for _ in range(3):
        for step in (0.5, -0.53):
            delta = W @ ref - ref
            ref[~fixed] += step * delta[~fixed]
    assert np.allclose(out.vertices, ref, atol=1e-12)
    assert np.array_equal(out.vertices[fixed], V[fixed]) and not np.allclose(out.vertices, V)


def test_a_shared_edge_table_gives_the_same_pieces_and_holes(noisy_patch):
    V, F = noisy_patch(seed=6)
    loose = np.array([[100.0, 100.0, 0.0], [101.0, 100.0, 0.0], [100.0, 101.0, 0.0]])
    s = Surface(np.vstack([V, loose]), np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]]))
    kept, dropped = keep_main_pieces(s, edge_table=build_edge_table(s.faces, s.n_vertices))
    ref_kept, ref_dropped = keep_main_pieces(s)
    assert dropped == ref_dropped == 1 and np.array_equal(kept.faces, ref_kept.faces)
    filled, n = fill_holes(ref_kept, max_perimeter_mm=40.0, edge_table=build_edge_table(ref_kept.faces))
    ref_filled, ref_n = fill_holes(ref_kept, max_perimeter_mm=40.0)
    assert n == ref_n == 2 and np.array_equal(filled.faces, ref_filled.faces)
    assert np.array_equal(filled.vertices, ref_filled.vertices)
