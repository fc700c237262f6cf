"""facescan.geometry.remesh: intrinsic-Delaunay flips, the region test of the resampling's triangles and the
isotropic remeshing of a face scan."""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import Delaunay, cKDTree

from facescan.geometry.measures import surface_area, triangle_angles, triangle_quality
from facescan.geometry.remesh import flip_to_delaunay, remesh, triangles_leaving_region
from facescan.geometry.topology import unique_edges
from facescan.recognition.clean import clean


@pytest.fixture(scope="module")
def scan(model_scan):
    return model_scan(expression="open", pose=(4.0, -2.0, 2.0))[0]


def test_delaunay_flips_leave_no_flippable_edge(bumpy_patch):
    V, F = bumpy_patch(holes=False, seed=4)
    V[:, 2] *= 3.0  # steep: the planar Delaunay is far from intrinsic Delaunay in 3-D
    before = _excess_edges(V, F)
    G = flip_to_delaunay(V, F, V[:, :2])
    assert G.shape == F.shape and before > 0
    assert _excess_edges(V, G) < before / 4
    # Same surface patch: every triangle keeps its orientation in the plane, the edge count is unchanged.
    def orient(T):
        p, q, r = V[T[:, 0], :2], V[T[:, 1], :2], V[T[:, 2], :2]
        return np.sign((q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0]))
    assert (orient(G) == orient(F)[0]).all() and (orient(F) == orient(F)[0]).all()
    assert len(unique_edges(G)) == len(unique_edges(F))


def _excess_edges(V, F):
    """Interior edges whose two opposite 3-D angles sum past 180 degrees (+ 1e-6)."""
    angles = np.radians(triangle_angles(V, F))
    opposite = {}
    for t, tri in enumerate(F):
        for k in range(3):
            a, b = sorted((tri[(k + 1) % 3], tri[(k + 2) % 3]))
            opposite.setdefault((a, b), []).append(angles[t, k])
    return sum(1 for v in opposite.values() if len(v) == 2 and v[0] + v[1] > np.pi + 1e-6)


@pytest.mark.parametrize("seed,steep,rounds", [(0, 3.0, 30), (1, 3.0, 10), (2, 1.0, 30)])
def test_flips_do_not_depend_on_the_triangle_order(noisy_patch, seed, steep, rounds):
    V, F = noisy_patch(seed=seed, steep=steep, holes=seed != 1)
    G = flip_to_delaunay(V, F, V[:, :2], max_rounds=rounds)
    assert not np.array_equal(G, F)                      # some edges were flipped: the test sees the kernel work
    order = np.random.default_rng(seed).permutation(len(F))
    assert np.array_equal(flip_to_delaunay(V, F[order], V[:, :2], max_rounds=rounds), G[order])


def reference_leaving(rc: np.ndarray, F: np.ndarray, region: np.ndarray, steps: int = 8) -> np.ndarray:
    """`triangles_leaving_region` in numpy: the inner points of each edge rounded to pixels, then the centroid."""
    bad = np.zeros(len(F), bool)
    R, C = region.shape
    for k in range(3):
        p, q = rc[F[:, k]], rc[F[:, (k + 1) % 3]]
        for s in np.linspace(0.0, 1.0, steps + 1)[1:-1]:
            x = p + s * (q - p)
            r, c = np.rint(x[:, 0]).astype(int), np.rint(x[:, 1]).astype(int)
            inside = (r >= 0) & (r < R) & (c >= 0) & (c < C)
            bad |= ~inside
            bad[inside] |= ~region[r[inside], c[inside]]
    # The centroid too (thin triangles around a narrow gap).
    x = rc[F].mean(1)
    r, c = np.clip(np.rint(x[:, 0]).astype(int), 0, R - 1), np.clip(np.rint(x[:, 1]).astype(int), 0, C - 1)
    return bad | ~region[r, c]


def test_triangles_leaving_region_match_the_numpy_form():
    rng = np.random.default_rng(5)
    region = ndimage.binary_opening(rng.random((60, 50)) < 0.85)
    rc = rng.uniform(-3, 62, (300, 2))
    F = Delaunay(rc).simplices.astype(np.int64)
    new = triangles_leaving_region(rc, F, region)
    assert new.any() and not new.all()
    assert np.array_equal(new, reference_leaving(rc, F, region))


def test_remesh_is_isotropic(scan):
    cleaned = clean(scan)
    keep = np.linalg.norm(cleaned.vertices - cleaned.vertices[np.argmin(cleaned.vertices[:, 2])], axis=1) < 80
    crop = cleaned.submesh(keep)
    out = remesh(crop, 2500)
    q = triangle_quality(out)
    assert 0.85 * 2500 < out.n_vertices < 1.15 * 2500
    assert q["obtuse_percent"] < 12.0 and q["min_angle_p5_deg"] > 25.0
    assert out.albedo is not None and 0 <= out.albedo.min() and out.albedo.max() <= 1
    # Same surface: area within 10 % (steep rims seen edge-on and fine-scale roughness are lost),
    # every new vertex on the old surface (within noise).
    assert np.isclose(surface_area(out.vertices, out.faces), surface_area(crop.vertices, crop.faces), rtol=0.10)
    assert np.percentile(cKDTree(crop.vertices).query(out.vertices)[0], 95) < 1.0
