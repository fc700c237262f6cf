"""facescan.geometry.topology against plain numpy / scipy definitions: edge tables, edges, adjacency, borders,
neighbour sums, restricted tables and the Euler characteristic (exact equality: the compiled kernels must give
the same arrays as the definitions they stand for)."""

import numpy as np
import pytest

from facescan.geometry.surface import Surface
from facescan.geometry.topology import (boundary_half_edges, boundary_loops, build_edge_table, euler_characteristic,
                                        face_components, neighbour_sums, restrict_edge_table, unique_edges,
                                        vertex_adjacency)


def half_edges(F):
    """(3m, 2) directed edges of the triangles: edge k of every triangle, k = 0, 1, 2."""
    return np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])


def reference_edge_table(faces, n):
    """The edge table from half-edge counts: per vertex its sorted neighbours, how many triangles hold each edge
    and whether one runs v -> x."""
    half = half_edges(faces)
    both = np.concatenate([half, half[:, ::-1]])
    pairs, count = np.unique(both, axis=0, return_counts=True)
    directed = {tuple(e) for e in half}
    outgoing = np.array([tuple(e) in directed for e in pairs])
    ptr = np.r_[0, np.cumsum(np.bincount(pairs[:, 0], minlength=n))]
    # An edge's triangles each give it once in each direction (one half-edge, one reversed): count = triangles.
    return ptr, pairs[:, 1], count, outgoing


def reference_border(F):
    """Half-edges whose undirected edge no other half-edge has, ordered (stably) by the edge (min, max)."""
    half = half_edges(F)
    key = [tuple(sorted(e)) for e in half]
    once = [i for i, k in enumerate(key) if key.count(k) == 1]
    once.sort(key=lambda i: key[i])
    return half[once].reshape(-1, 2)


@pytest.mark.parametrize("seed", [0, 1])
def test_edge_table_matches_half_edge_counting(noisy_patch, seed):
    V, F = noisy_patch(seed=seed)
    table = build_edge_table(F, len(V))
    for new, ref in zip(table, reference_edge_table(F, len(V))):
        assert np.array_equal(new, ref)
    assert np.array_equal(table.entry_rows(), np.repeat(np.arange(len(V)), np.diff(table.ptr)))


@pytest.mark.parametrize("holes", [False, True])
def test_edge_table_gives_the_edges_adjacency_and_border(bumpy_patch, holes):
    V, F = bumpy_patch(holes=holes)
    half = half_edges(F)
    undirected = np.unique(np.sort(half, axis=1), axis=0)
    assert np.array_equal(unique_edges(F), undirected)
    A = vertex_adjacency(F, len(V))
    dense = np.zeros((len(V), len(V)))
    dense[undirected[:, 0], undirected[:, 1]] = dense[undirected[:, 1], undirected[:, 0]] = 1
    assert np.array_equal(A.toarray(), dense) and A.has_sorted_indices
    # Border half-edges: the directed edges whose reverse is no triangle's edge, ordered by (min, max).
    present = {tuple(e) for e in half}
    border = np.array([e for e in half if (e[1], e[0]) not in present])
    border = border[np.lexsort((border.max(1), border.min(1)))]
    assert np.array_equal(boundary_half_edges(F), border)
    assert np.array_equal(np.sort(build_edge_table(F, len(V)).border_vertices()), np.sort(border.ravel()))
    assert len(boundary_loops(Surface(V, F))) == (3 if holes else 1)


def test_degenerate_triangles_give_the_same_edges_and_border(bumpy_patch):
    V, F = bumpy_patch(holes=True)
    F = np.vstack([F, [[3, 3, 7]]])   # a repeated corner: the one-pass table does not handle it
    assert build_edge_table(F) is None
    assert np.array_equal(unique_edges(F), np.unique(np.sort(half_edges(F), axis=1), axis=0))
    assert np.array_equal(boundary_half_edges(F), reference_border(F))
    assert vertex_adjacency(F, len(V))[3, 3] == 1   # the self edge


def test_neighbour_sums_are_the_adjacency_product(noisy_patch):
    V, F = noisy_patch(seed=3)
    A = vertex_adjacency(F, len(V))
    assert np.array_equal(neighbour_sums(build_edge_table(F, len(V)), V), A @ V)


def test_restricted_table_is_the_table_of_the_kept_pieces(noisy_patch):
    V, F = noisy_patch(seed=6)
    loose = np.array([[100.0, 100.0, 0.0], [101.0, 100.0, 0.0], [100.0, 101.0, 0.0]])
    s = Surface(np.vstack([V, loose]), np.vstack([F, [[len(V), len(V) + 1, len(V) + 2]]]))
    table = build_edge_table(s.faces, s.n_vertices)
    _, label = face_components(s, edge_table=table)
    keep = label == label[0]
    assert not keep.all()
    kept = s.submesh(keep)
    for a, b in zip(restrict_edge_table(table, keep), build_edge_table(kept.faces, kept.n_vertices)):
        assert np.array_equal(a, b) and a.dtype == b.dtype


def test_euler_characteristic_counts_the_holes(bumpy_patch):
    for holes, chi in ((False, 1), (True, -1)):       # a disk; a disk with two holes
        V, F = bumpy_patch(holes=holes)
        used = np.unique(F)
        assert euler_characteristic(Surface(V, F).submesh(np.isin(np.arange(len(V)), used))) == chi
