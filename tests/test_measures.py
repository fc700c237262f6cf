"""facescan.geometry.measures and .rowwise: vertex normals, angles and the short-axis reductions against their
numpy definitions (exact equality), and normals pointing out of a sphere."""

import numpy as np

from facescan.geometry.measures import surface_area, triangle_angles, triangle_quality, vertex_normals
from facescan.geometry.rowwise import column_max, column_min, row_norms, rows_all
from facescan.geometry.surface import Surface


def test_vertex_normals_point_out_of_a_sphere():
    import gpytoolbox as gp
    V, F = gp.icosphere(3)
    N = vertex_normals(V * 40.0, F.astype(np.int64))
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", N, V / np.linalg.norm(V, axis=1, keepdims=True)) > 0.999).all()


def test_vertex_normals_are_the_triangle_order_sum(noisy_patch):
    V, F = noisy_patch(seed=2, steep=3.0)
    e1, e2 = V[F[:, 1], :2] - V[F[:, 0], :2], V[F[:, 2], :2] - V[F[:, 0], :2]
    F = np.where((e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0)[:, None], F[:, ::-1], F)   # all counter-clockwise
    V = np.vstack([V, [[50.0, 50.0, 0.0]]])        # a vertex in no triangle: zero normal
    # The definition: each triangle's cross product (twice its area along its normal) added to its three
    # corners, triangle after triangle, then scaled to unit length.
    cross = np.cross(V[F[:, 1]] - V[F[:, 0]], V[F[:, 2]] - V[F[:, 0]])
    total = np.zeros_like(V)
    np.add.at(total, F.ravel(), np.repeat(cross, 3, axis=0))
    ref = total / np.maximum(np.linalg.norm(total, axis=1), 1e-12)[:, None]
    N = vertex_normals(V, F)
    assert np.array_equal(N, ref)
    assert np.array_equal(N[-1], np.zeros(3)) and N[np.unique(F), 2].min() > 0   # counter-clockwise seen from +z


def test_short_axis_reductions_give_numpys_bits(noisy_patch):
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1000, 3)) * 100
    assert np.array_equal(row_norms(x), np.linalg.norm(x, axis=1))
    mask = rng.random((1000, 3)) < 0.8
    assert np.array_equal(rows_all(mask), mask.all(1))
    assert np.array_equal(column_min(x[:, :2]), x[:, :2].min(0))
    assert np.array_equal(column_max(x), x.max(0))
    V, F = noisy_patch()
    p = V[F]
    a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    assert np.array_equal(triangle_angles(V, F)[:, 0], np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_area_and_quality_of_a_flat_grid():
    # Two right isosceles triangles per unit square of a 10 x 10 mm grid.
    u, v = np.meshgrid(np.arange(11.0), np.arange(11.0))
    V = np.c_[u.ravel(), v.ravel(), np.zeros(121)]
    a = (np.arange(10)[:, None] * 11 + np.arange(10)).ravel()
    F = np.r_[np.c_[a, a + 1, a + 12], np.c_[a, a + 12, a + 11]]
    assert np.isclose(surface_area(V, F), 100.0)
    q = triangle_quality(Surface(V, F))
    assert q["obtuse_percent"] == 0.0 and np.isclose(q["min_angle_deg"], 45.0)
    assert np.isclose(triangle_angles(V, F).sum(1), 180.0).all()
