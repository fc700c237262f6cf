"""facescan.geometry.heightmap: rasterized heights, hole filling of masks, field interpolation and the nearest
lookups, against the numpy / scipy calls they stand for (exact equality)."""

import numpy as np
from scipy import ndimage

from facescan.geometry.heightmap import HeightMap, fill_enclosed, height_map, rasterize_max, view_frame
from facescan.geometry.surface import Surface


def test_height_map_of_a_tilted_plane():
    u, v = np.meshgrid(np.arange(0.0, 40.0, 2.0), np.arange(0.0, 30.0, 2.0))
    V = np.c_[u.ravel(), v.ravel(), 0.25 * u.ravel() + 5.0]
    a = (np.arange(14)[:, None] * 20 + np.arange(19)).ravel()
    F = np.r_[np.c_[a, a + 1, a + 21], np.c_[a, a + 21, a + 20]]
    s = Surface(V, F, albedo=np.full(len(V), 0.5), meta={"frame": "model"})
    assert np.array_equal(view_frame(s), np.eye(3))
    hm = height_map(s, pixel_mm=0.5)
    rows, cols = np.nonzero(hm.valid)
    assert hm.valid.sum() > 0.9 * (38 / 0.5) * (28 / 0.5)
    # Heights follow the plane; every valid pixel names a vertex within a pixel diagonal of its own centre.
    u_px, v_px = hm.u0 + cols * hm.pixel_mm, hm.v0 + rows * hm.pixel_mm
    assert np.allclose(hm.height[rows, cols], 0.25 * u_px + 5.0)
    assert np.allclose(hm.albedo[rows, cols], 0.5)
    assert np.abs(V[hm.vertex[rows, cols], :2] - np.c_[u_px, v_px]).max() <= 1.0 + 1e-9
    points = V[[0, 45, 130]]
    assert np.allclose(hm.to_points(hm.to_pixel(points)), points)


def test_fill_enclosed_matches_binary_fill_holes():
    rng = np.random.default_rng(2)
    cases = [np.ones((3, 4), bool), np.zeros((3, 4), bool), np.ones((1, 1), bool)]
    cases += [rng.random((rng.integers(1, 40), rng.integers(1, 40))) < rng.uniform(0.4, 0.95) for _ in range(60)]
    filled = 0
    for m in cases:
        ref = ndimage.binary_fill_holes(m)
        assert np.array_equal(fill_enclosed(m), ref)
        filled += int((ref & ~m).any())
    assert filled > 10                        # holes were there to fill


def test_field_image_is_the_barycentric_einsum(noisy_patch):
    V, F = noisy_patch(seed=8, holes=False)
    mesh = Surface(V, F, meta={"frame": "model"})
    hm = HeightMap(np.zeros((70, 70)), np.ones((70, 70), bool), np.full((70, 70), -1), None, np.eye(3), 0.0, 0.0, 0.5)
    values = np.random.default_rng(8).normal(size=len(V))
    values[F[40, 0]] = np.nan                 # triangles with an unknown corner value stay out
    faces = F[np.isfinite(values)[F].all(1)]
    _, tri, bary = rasterize_max(V[:, :2] * 2.0, V[:, 2], faces, 70, 70)
    ref = np.einsum("rck,rck->rc", bary, values[faces[np.maximum(tri, 0)]])
    ref[tri < 0] = np.nan
    assert (tri >= 0).any() and (tri < 0).any() and len(faces) < len(F)
    assert np.array_equal(hm.field_image(mesh, values), ref, equal_nan=True)


def test_nearest_valid_height_matches_the_whole_map_transform():
    rng = np.random.default_rng(10)
    valid = ndimage.binary_opening(rng.random((120, 90)) < 0.6, iterations=2)
    valid[:, :30] = False                     # a wide gap: some queries are far from valid pixels
    height = np.where(valid, rng.normal(size=valid.shape), np.nan)
    hm = HeightMap(height, valid, np.full(valid.shape, -1), None, np.eye(3), 0.0, 0.0, 0.5)
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    for _ in range(40):
        rc = rng.uniform(-5, 125, (int(rng.integers(1, 20)), 2)) * [1.0, 0.75]
        r = np.clip(np.rint(rc[:, 0]).astype(int), 0, 119)
        c = np.clip(np.rint(rc[:, 1]).astype(int), 0, 89)
        assert np.array_equal(hm.nearest_valid_height(rc), height[ri[r, c], ci[r, c]])


def test_nearest_vertices_is_the_window_search(noisy_patch):
    V, F = noisy_patch(seed=11, holes=True)
    s = Surface(V, F, meta={"frame": "model"})
    hm = height_map(s, pixel_mm=0.5)
    points = np.c_[np.random.default_rng(11).uniform(-2, 32, (60, 2)), np.zeros(60)]
    got = hm.nearest_vertices(s, points)
    rc = np.rint(hm.to_pixel(points)).astype(int)
    R, C = hm.valid.shape
    for k, (r, c) in enumerate(rc):
        cand = hm.vertex[max(r - 4, 0):min(r + 5, R), max(c - 4, 0):min(c + 5, C)].ravel()
        cand = cand[cand >= 0]
        if cand.size == 0:
            cand = np.arange(s.n_vertices)
        assert got[k] == cand[np.argmin(np.linalg.norm(s.vertices[cand] - points[k], axis=1))]
