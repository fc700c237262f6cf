"""Mesh topology: edge tables, edges, adjacency, borders, connected pieces and the Euler characteristic.

The `EdgeTable` (per-vertex sorted neighbour lists in CSR form, built in one
O(m) pass by a compiled kernel) is what the functions below read; those that
take ``edge_table=`` accept one built for the same faces, so that steps which
leave the mesh unchanged share one table instead of each rebuilding it.
Triangle lists with a repeated corner (degenerate triangles) have no table
(`build_edge_table` gives None) and take a sorting path with the same results.
"""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from scipy import sparse
from scipy.sparse.csgraph import connected_components

from facescan.geometry.surface import Surface


class EdgeTable(NamedTuple):
    """Per-vertex sorted neighbour lists of a triangle list, in CSR form.

    Attributes
    ----------
    ptr : (n + 1,) int64, row v holds the entries ptr[v]:ptr[v + 1]
    nbr : (e,) int64, per entry (v, x): the neighbour x, ascending within a row
    count : (e,) int32, the number of triangles holding the edge v-x (1 on the border)
    outgoing : (e,) bool, some triangle runs v -> x
    """

    ptr: np.ndarray
    nbr: np.ndarray
    count: np.ndarray
    outgoing: np.ndarray

    def entry_rows(self) -> np.ndarray:
        """(e,) int64 row (vertex) index of each entry."""
        return np.repeat(np.arange(len(self.ptr) - 1, dtype=np.int64), np.diff(self.ptr))

    def border_vertices(self) -> np.ndarray:
        """Vertex index of each entry on an edge that only one triangle holds (a vertex once per border edge)."""
        return self.entry_rows()[self.count == 1]


@numba.njit(cache=True, nogil=True)
def _fill_edge_table(faces, n):
    """`EdgeTable` arrays (ptr, nbr, count, outgoing) of a triangle list, in one O(m) pass (no global sort).

    Corners of degenerate triangles (a repeated vertex) are not handled: see `build_edge_table`.
    """
    m = faces.shape[0]
    start = np.zeros(n + 1, np.int64)
    for t in range(m):
        for k in range(3):
            start[faces[t, k] + 1] += 1
    for v in range(n):
        start[v + 1] += start[v]
    fill = start[:-1].copy()
    # Incidences grouped by vertex, in triangle order: the corner after and the corner before it.
    after = np.empty(3 * m, np.int64)
    before = np.empty(3 * m, np.int64)
    for t in range(m):
        a = faces[t, 0]
        b = faces[t, 1]
        c = faces[t, 2]
        q = fill[a]
        after[q] = b
        before[q] = c
        fill[a] = q + 1
        q = fill[b]
        after[q] = c
        before[q] = a
        fill[b] = q + 1
        q = fill[c]
        after[q] = a
        before[q] = b
        fill[c] = q + 1
    ptr = np.zeros(n + 1, np.int64)
    nbr = np.empty(6 * m, np.int64)
    count = np.empty(6 * m, np.int32)
    outgoing = np.empty(6 * m, np.bool_)
    e = 0
    for v in range(n):
        first = e
        for q in range(start[v], start[v + 1]):
            for side in range(2):
                x = after[q] if side == 0 else before[q]
                found = -1
                for r in range(first, e):
                    if nbr[r] == x:
                        found = r
                        break
                if found < 0:
                    # insertion keeps the row sorted
                    r = e
                    while r > first and nbr[r - 1] > x:
                        nbr[r] = nbr[r - 1]
                        count[r] = count[r - 1]
                        outgoing[r] = outgoing[r - 1]
                        r -= 1
                    nbr[r] = x
                    count[r] = 0
                    outgoing[r] = False
                    found = r
                    e += 1
                count[found] += 1
                if side == 0:
                    outgoing[found] = True
        ptr[v + 1] = e
    return ptr, nbr[:e], count[:e], outgoing[:e]


def build_edge_table(faces: np.ndarray, n_vertices: int | None = None) -> EdgeTable | None:
    """The `EdgeTable` of `faces` (m, 3) over `n_vertices` rows (default: the largest index + 1), or None for
    triangle lists with a degenerate triangle (a repeated corner), which it does not handle.

    A table built for `n_vertices` serves the functions below for the same faces and any n >= the faces'.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if len(faces) and ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])).any():
        return None
    n = (int(faces.max()) + 1 if len(faces) else 0) if n_vertices is None else int(n_vertices)
    return EdgeTable(*_fill_edge_table(faces, n))


def restrict_edge_table(table: EdgeTable, keep: np.ndarray) -> EdgeTable:
    """The table of the submesh on the vertices `keep` (n,) bool, when every kept vertex keeps all its neighbours
    (whole connected pieces kept): the kept rows with the neighbours renumbered, the arrays `build_edge_table`
    would give for the submesh's faces."""
    degree = np.diff(table.ptr)
    entries = np.repeat(keep, degree)
    renumber = np.cumsum(keep) - 1
    return EdgeTable(np.r_[0, np.cumsum(degree[keep])].astype(table.ptr.dtype), renumber[table.nbr[entries]],
                     table.count[entries], table.outgoing[entries])


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) int64 undirected edges (sorted pairs) of a triangle list (m, 3), in ascending order."""
    table = build_edge_table(faces)
    if table is None:
        return _unique_edges_sorting(faces)
    row = table.entry_rows()
    upper = table.nbr > row
    return np.stack([row[upper], table.nbr[upper]], 1)


def _unique_edges_sorting(faces: np.ndarray) -> np.ndarray:
    """`unique_edges` by sorting integer keys (any triangle list, degenerate ones included)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo, hi = half.min(1), half.max(1)
    base = int(hi.max()) + 1 if len(hi) else 1
    # 1-D integer keys, sorted: numpy's unique (axis=0, or hashed) is many times slower here.
    key = np.sort(lo * base + hi)
    key = key[np.r_[True, key[1:] != key[:-1]]] if len(key) else key
    return np.stack([key // base, key % base], 1)


def vertex_adjacency(faces: np.ndarray, n_vertices: int, *, edge_table: EdgeTable | None = None) -> sparse.csr_matrix:
    """(n, n) symmetric 0/1 CSR matrix of mesh edges (sorted indices); `edge_table`: `build_edge_table(faces, n)`."""
    table = build_edge_table(faces, n_vertices) if edge_table is None else edge_table
    if table is None:
        half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        rows, cols = np.r_[half[:, 0], half[:, 1]], np.r_[half[:, 1], half[:, 0]]
        A = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
        A.data[:] = 1.0  # shared edges were summed
        return A
    A = sparse.csr_matrix((np.ones(len(table.nbr)), table.nbr, table.ptr), shape=(n_vertices, n_vertices))
    A.has_sorted_indices = True
    return A


@numba.njit(cache=True, nogil=True)
def _neighbour_sums(ptr, nbr, vertices):
    """`neighbour_sums` on the table's arrays."""
    n = len(ptr) - 1
    out = np.zeros((n, 3))
    for i in range(n):
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        for k in range(ptr[i], ptr[i + 1]):
            j = nbr[k]
            a0 += vertices[j, 0]
            a1 += vertices[j, 1]
            a2 += vertices[j, 2]
        out[i, 0] = a0
        out[i, 1] = a1
        out[i, 2] = a2
    return out


def neighbour_sums(table: EdgeTable, vertices: np.ndarray) -> np.ndarray:
    """(n, 3) sum of each vertex's neighbours' positions, added in ascending neighbour order from 0: the bits of
    the 0/1 adjacency matrix product ``vertex_adjacency(...) @ vertices``."""
    return _neighbour_sums(table.ptr, table.nbr, np.ascontiguousarray(vertices, dtype=np.float64))


def boundary_half_edges(faces: np.ndarray, *, edge_table: EdgeTable | None = None) -> np.ndarray:
    """(b, 2) int64 directed edges (a, b) whose triangle has no neighbour across them (mesh border).

    Ordered by their undirected edge (min, max) ascending. `edge_table`: `build_edge_table(faces)`, if known.
    """
    if len(faces) == 0:
        return np.zeros((0, 2), np.int64)
    table = build_edge_table(faces) if edge_table is None else edge_table
    if table is None:
        return _boundary_half_edges_sorting(faces)
    row = table.entry_rows()
    pick = (table.nbr > row) & (table.count == 1)
    a, b, forward = row[pick], table.nbr[pick], table.outgoing[pick]
    return np.stack([np.where(forward, a, b), np.where(forward, b, a)], 1)


def _boundary_half_edges_sorting(faces: np.ndarray) -> np.ndarray:
    """`boundary_half_edges` by sorting integer keys (any triangle list, degenerate ones included)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    base = int(half.max()) + 1
    key = half.min(1) * base + half.max(1)
    order = np.argsort(key, kind="stable")
    k = key[order]
    start = np.r_[True, k[1:] != k[:-1]]
    run = np.cumsum(start) - 1
    counts = np.bincount(run)
    return half[order[counts[run] == 1]]


def edge_components(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """(e,) int64 component label (0..k-1) of each edge in the graph the edges (e, 2) form."""
    graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    lab = vertex_label[edges[:, 0]]
    present = np.zeros(int(lab.max()) + 1, bool)
    present[lab] = True
    return (np.cumsum(present) - 1)[lab]   # dense 0..k-1 labels (np.unique is slow here)


def boundary_loops(surface: Surface) -> list[np.ndarray]:
    """Border loops as arrays of vertex indices (unordered within a loop), longest perimeter first."""
    edges = boundary_half_edges(surface.faces)
    if len(edges) == 0:
        return []
    labels = edge_components(edges, surface.n_vertices)
    perimeter = np.bincount(labels, weights=np.linalg.norm(
        surface.vertices[edges[:, 0]] - surface.vertices[edges[:, 1]], axis=1))
    order = np.argsort(-perimeter)
    return [np.unique(edges[labels == k].ravel()) for k in order]


def face_components(surface: Surface, *, edge_table: EdgeTable | None = None) -> tuple[int, np.ndarray]:
    """(count, (n,) int label per vertex) of the mesh's connected pieces; unused vertices get their own label."""
    return connected_components(vertex_adjacency(surface.faces, surface.n_vertices, edge_table=edge_table),
                                directed=False)


def euler_characteristic(surface: Surface) -> int:
    """V - E + F of the mesh (0 for a disk with one hole, 1 for a disk)."""
    return int(surface.n_vertices - len(unique_edges(surface.faces)) + surface.n_faces)
