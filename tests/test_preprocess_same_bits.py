"""Speed rewrites of facescan.recognition.preprocess / mask / landmarks give the same bits as the code they replaced.

Each rewrite (numba kernels, per-column reductions, labelling instead of hole
filling, windowed searches) is checked against the previous implementation or
the numpy / scipy call it stands for, with exact equality: canonization
results must not move when only the speed changes. The previous flip and
edge-crossing code is kept below as the reference, verbatim but not compiled
(plain Python on small meshes); the edge table is checked against half-edge
counting in numpy.
"""

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial import Delaunay, cKDTree

from facescan.geometry.surface import Surface
from facescan.recognition import landmarks as lm
from facescan.recognition import mask as mk
from facescan.recognition import preprocess as pp
from test_preprocess_kernels import _bumpy_patch


def _patch(seed=0, steep=1.0, holes=True):
    """`test_preprocess_kernels._bumpy_patch` (mm) with the bump `steep` times higher and 0.05 mm noise."""
    V, F = _bumpy_patch(n=16, seed=seed, holes=holes)
    V[:, 2] = steep * V[:, 2] + np.random.default_rng(seed).normal(scale=0.05, size=len(V))
    return V, F


# ----------------------------------------------------------------------------- previous kernels (references)

def _ref_edge_table(faces, n):
    """The edge table from half-edge counts (numpy): per vertex its sorted neighbours, how many triangles
    hold each edge and whether one runs v -> x."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    both = np.concatenate([half, half[:, ::-1]])
    pairs, count = np.unique(both, axis=0, return_counts=True)
    directed = {tuple(e) for e in half}
    outgoing = np.array([tuple(e) in directed for e in pairs])
    ptr = np.r_[0, np.cumsum(np.bincount(pairs[:, 0], minlength=n))]
    # An edge's triangles each give it once in each direction (one half-edge, one reversed): count = triangles.
    return ptr, pairs[:, 1], count, outgoing


def _ref_corner_angle(P, at, p, q):
    """Angle (radians) at `at` between the edges to p and q."""
    x0 = P[p, 0] - P[at, 0]
    x1 = P[p, 1] - P[at, 1]
    x2 = P[p, 2] - P[at, 2]
    y0 = P[q, 0] - P[at, 0]
    y1 = P[q, 1] - P[at, 1]
    y2 = P[q, 2] - P[at, 2]
    norm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) * np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    cos = (x0 * y0 + x1 * y1 + x2 * y2) / max(norm, 1e-300)
    return np.arccos(min(max(cos, -1.0), 1.0))


def _ref_orient2(uv, p, q, r):
    return (uv[q, 0] - uv[p, 0]) * (uv[r, 1] - uv[p, 1]) - (uv[q, 1] - uv[p, 1]) * (uv[r, 0] - uv[p, 0])


def _ref_half_edge(F, m, start, out_h, u, w):
    """The first half-edge u -> w in u's list (h = k * m + t), or -1 (the previous kernel's search)."""
    for q in range(start[u], start[u + 1]):
        g = out_h[q]
        kg = g // m
        if F[g - kg * m, (kg + 1) % 3] == w:
            return g
    return -1


def _ref_flip_rounds(P, F, uv, max_rounds):
    """The previous kernel (integer divisions, arccos for every interior edge), in place on F."""
    n = P.shape[0]
    m = F.shape[0]
    start = np.zeros(n + 1, np.int64)
    out_h = np.empty(3 * m, np.int64)       # half-edges grouped by their start vertex: h = k * m + t
    fill = np.empty(n, np.int64)
    cand = np.empty(3 * m, np.int64)
    twin_of = np.empty(3 * m, np.int64)
    excess = np.empty(3 * m)
    fresh = np.empty(3 * m, np.bool_)
    best = np.empty(m)
    count = np.empty(m, np.int64)
    for _ in range(max_rounds):
        # Outgoing half-edges per vertex (edge k of triangle t runs F[t, k] -> F[t, (k + 1) % 3]).
        start[:] = 0
        for t in range(m):
            for k in range(3):
                start[F[t, k] + 1] += 1
        for v in range(n):
            start[v + 1] += start[v]
        fill[:] = start[:n]
        for k in range(3):
            for t in range(m):
                v = F[t, k]
                out_h[fill[v]] = k * m + t
                fill[v] += 1
        sign_sum = 0.0
        for t in range(m):
            sign_sum += _ref_orient2(uv, F[t, 0], F[t, 1], F[t, 2])
        sign = 1.0 if sign_sum > 0 else (-1.0 if sign_sum < 0 else 0.0)
        # Interior edges a -> b (a < b) with their twin b -> a, in half-edge order.
        n_cand = 0
        n_interior = 0
        n_ok = 0
        for h in range(3 * m):
            k = h // m
            t = h - k * m
            a = F[t, k]
            b = F[t, (k + 1) % 3]
            if a >= b:
                continue
            twin = _ref_half_edge(F, m, start, out_h, b, a)
            if twin < 0:
                continue
            n_interior += 1
            c = F[t, (k + 2) % 3]
            kt = twin // m
            d = F[twin - kt * m, (kt + 2) % 3]
            ex = _ref_corner_angle(P, c, a, b) + _ref_corner_angle(P, d, a, b) - np.pi
            if not (ex > 1e-6 and sign * _ref_orient2(uv, a, d, c) > 0 and sign * _ref_orient2(uv, d, b, c) > 0):
                continue
            n_ok += 1
            # The new edge c-d must not exist yet.
            exists = _ref_half_edge(F, m, start, out_h, c, d) >= 0 or _ref_half_edge(F, m, start, out_h, d, c) >= 0
            cand[n_cand] = h
            twin_of[n_cand] = twin
            excess[n_cand] = ex
            fresh[n_cand] = not exists
            n_cand += 1
        if n_interior == 0 or n_ok == 0:
            break
        # An independent set: each triangle takes the flip with the largest excess; ties keep neither.
        best[:] = -np.inf
        for i in range(n_cand):
            if fresh[i]:
                f1 = cand[i] % m
                f2 = twin_of[i] % m
                best[f1] = max(best[f1], excess[i])
                best[f2] = max(best[f2], excess[i])
        count[:] = 0
        for i in range(n_cand):
            f1 = cand[i] % m
            f2 = twin_of[i] % m
            take = fresh[i] and best[f1] == excess[i] and best[f2] == excess[i]
            fresh[i] = take
            if take:
                count[f1] += 1
                count[f2] += 1
        flipped = 0
        for i in range(n_cand):
            if not fresh[i]:
                continue
            f1 = cand[i] % m
            f2 = twin_of[i] % m
            if count[f1] != 1 or count[f2] != 1:
                fresh[i] = False
                continue
            flipped += 1
        if flipped == 0:
            break
        for i in range(n_cand):
            if fresh[i]:
                h = cand[i]
                k = h // m
                t = h - k * m
                a = F[t, k]
                b = F[t, (k + 1) % 3]
                c = F[t, (k + 2) % 3]
                g = twin_of[i]
                kg = g // m
                f2 = g - kg * m
                d = F[f2, (kg + 2) % 3]
                # Read all four corners before writing (f1 and f2 differ, and no other flip touches them).
                F[t, 0] = a
                F[t, 1] = d
                F[t, 2] = c
                F[f2, 0] = d
                F[f2, 1] = b
                F[f2, 2] = c
    return F



def _ref_edges_cross_region(rc: np.ndarray, F: np.ndarray, region: np.ndarray, steps: int = 8) -> np.ndarray:
    """The previous numpy form of `_edges_cross_region`."""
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




# ----------------------------------------------------------------------------- tests

@pytest.mark.parametrize("seed", [0, 1])
def test_edge_table_kernel_matches_half_edge_counting(seed):
    V, F = _patch(seed=seed)
    for new, ref in zip(pp._edge_table(F, len(V)), _ref_edge_table(F, len(V))):
        assert np.array_equal(new, ref)


@pytest.mark.parametrize("seed,steep,rounds", [(0, 3.0, 30), (1, 3.0, 10), (2, 1.0, 30)])
def test_edge_flips_match_the_previous_kernel(seed, steep, rounds):
    V, F = _patch(seed=seed, steep=steep, holes=seed != 1)
    new = pp._flip_to_delaunay(V, F, V[:, :2], max_rounds=rounds)
    ref = _ref_flip_rounds(V.copy(), F.copy(), np.ascontiguousarray(V[:, :2]), rounds)
    assert not np.array_equal(ref, F)          # some edges were flipped: the test sees the kernel work
    assert np.array_equal(new, ref)


def test_edges_cross_region_matches_the_numpy_form():
    rng = np.random.default_rng(5)
    region = ndimage.binary_opening(rng.random((60, 50)) < 0.85)
    rc = rng.uniform(-3, 62, (300, 2))
    F = Delaunay(rc).simplices.astype(np.int64)
    new = pp._edges_cross_region(rc, F, region)
    assert new.any() and not new.all()
    assert np.array_equal(new, _ref_edges_cross_region(rc, F, region))


def test_short_axis_reductions_give_numpys_bits():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1000, 3)) * 100
    assert np.array_equal(pp.row_norms(x), np.linalg.norm(x, axis=1))
    mask = rng.random((1000, 3)) < 0.8
    assert np.array_equal(pp.rows_all(mask), mask.all(1))
    assert np.array_equal(pp.column_min(x[:, :2]), x[:, :2].min(0))
    assert np.array_equal(pp.column_max(x), x.max(0))
    V, F = _patch()
    p = V[F]
    a, b = p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    cos = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-300)
    assert np.array_equal(pp.triangle_angles(V, F)[:, 0], np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def test_neighbour_sums_are_the_adjacency_product():
    V, F = _patch(seed=3)
    ptr, nbr, _, _ = pp._mesh_edges(F, len(V))
    A = pp.vertex_adjacency(F, len(V))
    assert np.array_equal(pp._neighbour_sums(ptr, nbr, V), A @ V)


def test_fill_enclosed_matches_binary_fill_holes():
    rng = np.random.default_rng(2)
    cases = [np.ones((3, 4), bool), np.zeros((3, 4), bool), np.ones((1, 1), bool)]
    cases += [rng.random((rng.integers(1, 40), rng.integers(1, 40))) < rng.uniform(0.4, 0.95) for _ in range(60)]
    filled = 0
    for m in cases:
        ref = ndimage.binary_fill_holes(m)
        assert np.array_equal(pp.fill_enclosed(m), ref)
        filled += int((ref & ~m).any())
    assert filled > 10                        # holes were there to fill


def test_submesh_matches_the_surface_method():
    V, F = _patch()
    s = Surface(V, F, albedo=np.linspace(0, 1, len(V)), meta={"frame": "model"})
    keep = np.random.default_rng(4).random(len(V)) < 0.7
    a, b = pp.submesh(s, keep), s.submesh(keep)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)
    assert np.array_equal(a.albedo, b.albedo) and a.meta == b.meta


def test_shared_edge_table_gives_the_same_pieces_and_holes():
    V, F = _patch(seed=6)
    loose = np.array([[100.0, 100.0, 0.0], [101.0, 100.0, 0.0], [100.0, 101.0, 0.0]])
    s = Surface(np.vstack([V, loose]), np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]]))
    table = pp._mesh_edges(s.faces, s.n_vertices)
    kept, dropped = pp.keep_main_pieces(s, edge_table=table)
    ref_kept, ref_dropped = pp.keep_main_pieces(s)
    assert dropped == ref_dropped == 1 and np.array_equal(kept.faces, ref_kept.faces)
    # The kept mesh's table, carried over from the one given, is the table built afresh.
    _, _, carried = pp._keep_main_pieces(s, min_fraction=0.05, edge_table=table)
    for a, b in zip(carried, pp._mesh_edges(kept.faces, kept.n_vertices)):
        assert np.array_equal(a, b) and a.dtype == b.dtype
    filled, n = pp.fill_holes(ref_kept, max_perimeter_mm=40.0, edge_table=pp._mesh_edges(ref_kept.faces))
    ref_filled, ref_n = pp.fill_holes(ref_kept, max_perimeter_mm=40.0)
    assert n == ref_n == 2 and np.array_equal(filled.faces, ref_filled.faces)
    assert np.array_equal(filled.vertices, ref_filled.vertices)


def test_within_reach_is_the_k_d_tree_answer():
    rng = np.random.default_rng(7)
    points = rng.uniform(-100, 100, (5000, 3))
    for k in (1, 2, 30):
        centres = rng.uniform(-60, 60, (k, 3))
        d = cKDTree(centres).query(points)[0]
        for radius in (5.0, 35.0, 90.0):
            assert np.array_equal(mk.within_reach(points, centres, radius), d <= radius)
    # A point exactly at the radius is within reach, as with the k-d tree.
    assert mk.within_reach(np.array([[3.0, 4.0, 0.0]]), np.zeros((1, 3)), 5.0).all()


def test_margin_image_interpolation_matches_einsum():
    V, F = _patch(seed=8, holes=False)
    rng = np.random.default_rng(8)
    values = rng.normal(size=len(V))
    _, tri, bary = pp._rasterize_max(V[:, :2] * 2.0, V[:, 2], F, 70, 70)
    ref = np.einsum("rck,rck->rc", bary, values[F[np.maximum(tri, 0)]])
    ref[tri < 0] = np.nan
    assert (tri >= 0).any() and (tri < 0).any()
    assert np.array_equal(mk._interpolate_corners(tri, bary, F, values), ref, equal_nan=True)


def test_grey_closing_matches_ndimage():
    rng = np.random.default_rng(9)
    image = rng.normal(size=(60, 80)) * 5
    image[rng.random(image.shape) < 0.2] = -30.0
    for radius in (3.0, 12.0):
        footprint = lm._disk(radius)
        assert np.array_equal(lm._grey_closing(image, footprint), ndimage.grey_closing(image, footprint=footprint))


def test_nearest_valid_height_matches_the_whole_map_transform():
    rng = np.random.default_rng(10)
    valid = ndimage.binary_opening(rng.random((120, 90)) < 0.6, iterations=2)
    valid[:, :30] = False                     # a wide gap: some queries are far from valid pixels
    height = np.where(valid, rng.normal(size=valid.shape), np.nan)
    hm = pp.HeightMap(height, valid, np.full(valid.shape, -1), None, np.eye(3), 0.0, 0.0, 0.5)
    _, (ri, ci) = ndimage.distance_transform_edt(~valid, return_indices=True)
    for _ in range(40):
        rc = rng.uniform(-5, 125, (int(rng.integers(1, 20)), 2)) * [1.0, 0.75]
        r = np.clip(np.rint(rc[:, 0]).astype(int), 0, 119)
        c = np.clip(np.rint(rc[:, 1]).astype(int), 0, 89)
        assert np.array_equal(lm._nearest_valid_height(hm, rc), height[ri[r, c], ci[r, c]])


def test_nearest_vertex_lookup_matches_the_window_search():
    V, F = _patch(seed=11, holes=True)
    s = Surface(V, F, meta={"frame": "model"})
    hm = pp.height_map(s, pixel_mm=0.5)
    points = np.c_[np.random.default_rng(11).uniform(-2, 32, (60, 2)), np.zeros(60)]
    got = lm._nearest_vertex(hm, s, points)
    rc = np.rint(hm.to_pixel(points)).astype(int)
    R, C = hm.valid.shape
    for k, (r, c) in enumerate(rc):
        cand = hm.vertex[max(r - 4, 0):min(r + 5, R), max(c - 4, 0):min(c + 5, C)].ravel()
        cand = cand[cand >= 0]
        if cand.size == 0:
            cand = np.arange(s.n_vertices)
        assert got[k] == cand[np.argmin(np.linalg.norm(s.vertices[cand] - points[k], axis=1))]
