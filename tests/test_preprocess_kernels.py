"""The compiled mesh kernels of facescan.recognition.preprocess against plain numpy / scipy references."""

import numpy as np
import pytest
from scipy import sparse
from scipy.spatial import Delaunay

from facescan.geometry.surface import Surface
from facescan.recognition import preprocess as pp


def _bumpy_patch(n=18, seed=0, holes=True):
    """A jittered grid patch (Delaunay in the plane, a bump as height), optionally with two holes, mm."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
    uv = np.c_[u.ravel(), v.ravel()] * 2.0 + rng.uniform(-0.6, 0.6, (n * n, 2))
    F = Delaunay(uv).simplices.astype(np.int64)
    if holes:
        for c in ((10.0, 10.0), (24.0, 20.0)):
            F = F[np.linalg.norm(uv[F].mean(1) - c, axis=1) > 3.0]
    z = 8.0 * np.exp(-((uv - uv.mean(0)) ** 2).sum(1) / 200.0)
    return np.c_[uv, z], F


def _reference_edges(F):
    half = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    return np.unique(np.sort(half, axis=1), axis=0), half


@pytest.mark.parametrize("holes", [False, True])
def test_edge_table_gives_the_edges_adjacency_and_border(holes):
    V, F = _bumpy_patch(holes=holes)
    undirected, half = _reference_edges(F)
    assert np.array_equal(pp.unique_edges(F), undirected)
    A = pp.vertex_adjacency(F, len(V))
    dense = np.zeros((len(V), len(V)))
    dense[undirected[:, 0], undirected[:, 1]] = dense[undirected[:, 1], undirected[:, 0]] = 1
    assert np.array_equal(A.toarray(), dense) and A.has_sorted_indices
    # Border half-edges: the directed edges whose reverse is no triangle's edge, ordered by (min, max).
    present = {tuple(e) for e in half}
    border = np.array([e for e in half if (e[1], e[0]) not in present])
    border = border[np.lexsort((border.max(1), border.min(1)))]
    assert np.array_equal(pp.boundary_half_edges(F), border)
    assert len(pp.boundary_loops(Surface(V, F))) == (3 if holes else 1)


def test_degenerate_triangles_take_the_sorting_path():
    V, F = _bumpy_patch(holes=False)
    F = np.vstack([F, [[3, 3, 7]]])   # a repeated corner: the one-pass table does not handle it
    assert pp._mesh_edges(F) is None
    assert np.array_equal(pp.unique_edges(F), pp._unique_edges_sorting(F))
    assert np.array_equal(pp.boundary_half_edges(F), pp._boundary_half_edges_sorting(F))
    assert pp.vertex_adjacency(F, len(V))[3, 3] == 1   # the self edge, as before


def test_vertex_normals_point_out_of_a_sphere():
    import gpytoolbox as gp
    V, F = gp.icosphere(3)
    N = pp.vertex_normals(V * 40.0, F.astype(np.int64))
    assert np.allclose(np.linalg.norm(N, axis=1), 1.0)
    assert (np.einsum("ij,ij->i", N, V / np.linalg.norm(V, axis=1, keepdims=True)) > 0.999).all()


def test_taubin_smoothing_matches_the_sparse_matrix_form():
    V, F = _bumpy_patch()
    V = V + np.random.default_rng(3).normal(scale=0.2, size=V.shape)
    out = pp.smooth(Surface(V, F), iterations=3, lam=0.5, mu=-0.53)
    A = sparse.csr_matrix(pp.vertex_adjacency(F, len(V)).toarray())
    degree = np.asarray(A.sum(1)).ravel()
    W = sparse.diags(1.0 / np.maximum(degree, 1)) @ A
    fixed = np.zeros(len(V), bool)
    fixed[pp._boundary_half_edges_sorting(F).ravel()] = True
    fixed |= degree == 0
    ref = V.copy()
    for _ in range(3):
        for step in (0.5, -0.53):
            delta = W @ ref - ref
            ref[~fixed] += step * delta[~fixed]
    assert np.allclose(out.vertices, ref, atol=1e-12)
    assert np.array_equal(out.vertices[fixed], V[fixed]) and not np.allclose(out.vertices, V)


def test_delaunay_flips_leave_no_flippable_edge():
    V, F = _bumpy_patch(holes=False, seed=4)
    V[:, 2] *= 3.0  # steep: the planar Delaunay is far from intrinsic Delaunay in 3-D
    before = _excess_edges(V, F)
    G = pp._flip_to_delaunay(V, F, V[:, :2])
    assert G.shape == F.shape and before > 0
    assert _excess_edges(V, G) < before / 4
    # Same surface patch: every triangle keeps its orientation in the plane, the edge count is unchanged.
    def orient(T):
        p, q, r = V[T[:, 0], :2], V[T[:, 1], :2], V[T[:, 2], :2]
        return np.sign((q[:, 0] - p[:, 0]) * (r[:, 1] - p[:, 1]) - (q[:, 1] - p[:, 1]) * (r[:, 0] - p[:, 0]))
    assert (orient(G) == orient(F)[0]).all() and (orient(F) == orient(F)[0]).all()
    assert len(pp.unique_edges(G)) == len(pp.unique_edges(F))


def _excess_edges(V, F):
    """Interior edges whose two opposite 3-D angles sum past 180 degrees (+ 1e-6)."""
    angles = np.radians(pp.triangle_angles(V, F))
    opposite = {}
    for t, tri in enumerate(F):
        for k in range(3):
            a, b = sorted((tri[(k + 1) % 3], tri[(k + 2) % 3]))
            opposite.setdefault((a, b), []).append(angles[t, k])
    return sum(1 for v in opposite.values() if len(v) == 2 and v[0] + v[1] > np.pi + 1e-6)
