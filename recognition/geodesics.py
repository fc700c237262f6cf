"""Geodesic distances on a cropped face mesh: all pairs (for MDS) and from a few sources (for masks).

Method
------
Fast marching in Dijkstra order (a binary heap per source) with a *point-source*
triangle update instead of the first-order planar-front update of Kimmel and
Sethian: when two vertices p, q of a triangle are final, the virtual source S is
placed in the triangle's plane (unfolded) at distance d_p from p and d_q from q,
on the far side of edge pq, and the third vertex r gets |S - r| if the straight
ray S -> r crosses the edge pq (Novotni & Klein 2002, "Computing geodesic
distances on triangular meshes"; the "unfolding" idea of exact MMP kept for one
triangle). On a developable patch this is exact for a single source, so the
error left is the curvature and ordering error, not the O(h) front error of
first-order FMM. When the ray misses the edge (obtuse corners), the update
falls back to the edge paths d_p + |pr| and d_q + |qr|.

The all-pairs matrix (``method='full'``) runs one march per source, in parallel over
sources (numba, ``prange``), and is symmetrised, ``(D + D.T) / 2``, which halves the
remaining one-sided error.

Fewer marches (``method='fast'``, the default)
----------------------------------------------
1. No march from an independent set I of vertices (no two adjacent; minimum-degree
   greedy: ~30 % of a face crop). Every neighbour of i in I is marched, so row i follows
   for all targets j at once from its neighbours' rows by the march's own update at i
   (point-source update over i's triangles (i, a, b) from D[a, j], D[b, j], or the edge
   paths): what the march from j computes at i, vectorized over j.
2. Each pair is needed once, so each marched vertex s is responsible only for its pairs
   with the marched vertices ranked before it (rank: geodesic distance from a central
   vertex), and its march stops once those are final: central marches stop early, ~24 %
   of the pops saved. Those pairs keep the responsible march's value (one side, not the
   mean of both).
Measured on 6 db30 crops (n = 2409-2509; ``benchmarks/bench_canonize.py --accuracy 6``)
against exact MMP from 20 sources each: mean relative error 0.30-0.43 % fast (mean 0.385 %)
against 0.30-0.44 % full (0.381 %), 99th percentile 1.2-1.8 % against 1.2-2.2 %; fast differs
from full by 0.05-0.07 % on average; 0.68 against 1.11 CPU-seconds per crop.

Measured (``benchmarks/bench_embeddings.py``) against pygeodesic's exact MMP
geodesics on the same isotropically remeshed ICT face crops (90 mm around the
nose tip), all pairs i != j: mean relative error 0.53 % at n = 997, 0.42 % and
0.39 % at n = 2507 / 2512 (99th percentile 1.2-1.7 %; the error is a slight
overestimate, +0.4 % on average, from edge-path fallbacks). The contract is <= 2 %.
Implementation: per-vertex stencils in CSR form (edges v -> x, each with its one or two
triangles' unfolded geometry, computed once per mesh), a 4-ary min-heap with decrease-key
holding only the front, division-free ray/edge test, and the second square root only when
the candidate improves. Cost: one march is O(n log n); n = 2500 took 1.25 CPU-seconds for
all pairs (0.5 ms per source), measured on 2 cores shared with other work
(`python3 benchmarks/bench_canonize.py`).
"""

from __future__ import annotations

import math
import os

# numba's OpenMP worker threads spin between parallel regions by default; on a machine shared
# with other jobs (as here: 2 cores, many processes) the spinning steals this process's own time
# slices. Measured at N = 2500 under load: 40 SMACOF iterations 1.66 CPU-s spinning vs 0.91
# passive. Set before the OpenMP runtime starts (first parallel kernel); a user's choice wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba as nb  # noqa: E402  (after the OpenMP setting)
import numpy as np  # noqa: E402

from facescan.errors import FacescanError  # noqa: E402

def all_pairs(surface, *, method: str = "fast") -> np.ndarray:
    """Geodesic distances between all vertex pairs of a triangle mesh.

    Parameters
    ----------
    surface : Surface
        A connected triangle mesh in mm (a cropped, isotropically remeshed face:
        the method's accuracy depends on well-shaped triangles).
    method : {'fast', 'full'}
        'full' marches from every vertex and symmetrises, (D + D.T) / 2. 'fast' (see the
        module docstring) marches only from the vertices outside an independent set, stops
        each march once the pairs it is responsible for are final, and fills the rest by the
        march's own triangle update from neighbouring rows: about half the work, same
        accuracy against exact geodesics.

    Returns
    -------
    (n, n) float64, mm
        Symmetric, zero diagonal, finite (the checks `facescan.recognition.smacof.check_distance_matrix`
        makes hold by construction).

    Raises
    ------
    FacescanError
        If the mesh is empty, has unreferenced vertices, degenerate triangles,
        or is disconnected (some pairs have no path: a disconnected mask).
    """
    if method not in ("fast", "full"):
        raise FacescanError(f"unknown all-pairs geodesic method {method!r}; expected 'fast' or 'full'")
    vertices, faces = _checked_mesh(surface)
    n = len(vertices)
    stencils = march_stencils(vertices, faces)
    _raise_if_disconnected_mesh(stencils[0], stencils[1])
    D = np.empty((n, n), dtype=np.float64)
    if method == "full":
        march_rows(stencils, np.arange(n, dtype=np.int64), D)
        _symmetrise(D)
        return D
    _fast_all_pairs(vertices, faces, stencils, D)
    return D


def distances_from(surface, sources) -> np.ndarray:
    """Geodesic distances from each of a few source vertices to every vertex.

    Parameters
    ----------
    surface : Surface
        Triangle mesh in mm.
    sources : (k,) int
        Vertex indices.

    Returns
    -------
    (k, n) float64, mm
        Row i holds the distances from ``sources[i]``; not symmetrised (one march each).
    """
    vertices, faces = _checked_mesh(surface)
    n = len(vertices)
    sources = np.asarray(sources)
    if sources.ndim == 0:
        sources = sources.reshape(1)
    if sources.ndim != 1 or sources.size == 0 or not np.issubdtype(sources.dtype, np.integer):
        raise FacescanError(f"sources must be a non-empty 1-D array of vertex indices, got {sources!r}")
    if sources.min() < 0 or sources.max() >= n:
        raise FacescanError(f"source vertex indices must lie in 0..{n - 1}, got {sources.min()}..{sources.max()}")
    sources = sources.astype(np.int64)
    D = np.empty((len(sources), n), dtype=np.float64)
    march_rows(march_stencils(vertices, faces), sources, D)
    _raise_if_disconnected(D, sources)
    return D


# ----------------------------------------------------------------------------- checks and set-up

def _checked_mesh(surface):
    vertices = np.asarray(surface.vertices, dtype=np.float64)
    faces = np.asarray(surface.faces, dtype=np.int64)
    n = len(vertices)
    if n < 3 or len(faces) == 0:
        raise FacescanError(f"geodesics need a triangle mesh; got {n} vertices and {len(faces)} triangles")
    if not np.isfinite(vertices).all():
        raise FacescanError("surface vertices contain NaN or infinite coordinates; clean the surface first "
                            "(facescan.recognition.clean.clean)")
    used = np.zeros(n, dtype=bool)
    used[faces.ravel()] = True
    if not used.all():
        raise FacescanError(f"{int((~used).sum())} of {n} vertices belong to no triangle; drop unreferenced "
                            "vertices before computing geodesics (they would have no distance)")
    lengths = _face_edge_lengths(vertices, faces)
    if (lengths <= 0).any():
        raise FacescanError(f"{int((lengths <= 0).any(axis=1).sum())} triangles have a zero-length edge; "
                            "remesh the surface (isotropic remeshing) before computing geodesics")
    return vertices, faces


def _face_edge_lengths(vertices, faces):
    """(m, 3) float64 mm: length of the edge opposite each triangle corner."""
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    return np.stack([np.linalg.norm(c - b, axis=1), np.linalg.norm(a - c, axis=1),
                     np.linalg.norm(b - a, axis=1)], axis=1)


def march_stencils(vertices, faces):
    """Per-vertex update stencils in CSR form, precomputed once per mesh.

    Each triangle (v, x, y) gives vertex v two wedges: "update x, with y as the
    second known corner" and the same with x and y swapped. Wedges are grouped by
    their directed edge v -> x (one or two triangles share it), so a march visits each
    neighbour x of a popped vertex once, does the edge update d_v + |vx| once, and then
    the point-source update of each triangle on that edge whose third corner is final.
    A wedge stores the unfolded triangle in the frame v = (0, 0), y = (c, 0):
    c = |vy|, 1 / (2c), the target's plane coordinates (rx, ry >= 0), and |xy|.

    Returns
    -------
    v_ptr : (n + 1,) int32, CSR offsets of each vertex's edges
    e_x : (e,) int32, edge target; e_len : (e,) float64 mm, |vx|
    e_w : (e + 1,) int32, CSR offsets of each edge's wedges
    w_y : (w,) int32, the wedge's second known corner
    w_geo : (w, 5) float64: c, 1 / (2c), rx, ry, |xy| (mm, 1/mm)
    """
    n = len(vertices)
    lengths = _face_edge_lengths(vertices, faces)
    corner = np.repeat(np.arange(3), 2)          # iv for the 6 wedges of a face
    turn = np.tile(np.arange(2), 3)
    ix = (corner + 1 + turn) % 3
    iy = (corner + 2 - turn) % 3
    v = faces[:, corner].ravel()
    x = faces[:, ix].ravel()
    y = faces[:, iy].ravel()
    lvx = lengths[:, iy].ravel()                # the edge v-x is opposite corner iy
    lvy = lengths[:, ix].ravel()
    lxy = lengths[:, corner].ravel()
    rx = (lvx * lvx - lxy * lxy + lvy * lvy) / (2.0 * lvy)
    ry = np.sqrt(np.maximum(lvx * lvx - rx * rx, 0.0))
    order = np.lexsort((x, v))
    v, x, y, lvx = v[order], x[order], y[order], lvx[order]
    geometry = np.stack([lvy, 0.5 / lvy, rx, ry, lxy], axis=1)[order]
    first = np.flatnonzero(np.concatenate([[True], (v[1:] != v[:-1]) | (x[1:] != x[:-1])]))
    v_ptr = np.zeros(n + 1, dtype=np.int32)
    np.cumsum(np.bincount(v[first], minlength=n), out=v_ptr[1:])
    e_w = np.append(first, len(v)).astype(np.int32)
    return (v_ptr, x[first].astype(np.int32), np.ascontiguousarray(lvx[first]), e_w, y.astype(np.int32),
            np.ascontiguousarray(geometry))


def march_rows(stencils, sources, out, *, needed=None, rows=None):
    """Marches from `sources` (k,) into out[rows[i]] (default row i); `needed` (k,) stops march i early.

    A march with needed[i] = m >= 0 stops once the m vertices of rank 0..m-1 (the
    rank array is stencils' companion, see `_fast_all_pairs`) are final; -1 runs it to the end.
    """
    k = len(sources)
    n = out.shape[1]
    rank = np.full(n, -1, dtype=np.int64) if needed is None else needed[1]
    needed = np.full(k, -1, dtype=np.int64) if needed is None else needed[0]
    rows = np.arange(k, dtype=np.int64) if rows is None else rows
    n_chunks = max(1, min(k, 4 * nb.get_num_threads()))
    _march_all(*stencils, sources, rank, needed, rows, out, n_chunks)


def _raise_if_disconnected_mesh(v_ptr, e_x):
    """The disconnected-mask error of `_raise_if_disconnected`, from the edge graph alone (before any march)."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    n = len(v_ptr) - 1
    graph = csr_matrix((np.ones(len(e_x), dtype=np.int8), e_x, v_ptr), shape=(n, n))
    count, label = connected_components(graph, directed=False)
    if count > 1:
        raise _disconnected_error(int((label != label[0]).sum()), n, 0)


def _disconnected_error(unreached, n, source):
    return FacescanError(
        f"the mesh is disconnected (disconnected mask): {unreached} of {n} vertices cannot be "
        f"reached from vertex {source}; keep only the connected component of the face "
        "(e.g. the one holding the nose tip) before computing geodesics")


def _fast_all_pairs(vertices, faces, stencils, D):
    """Fill D (n, n) with the 'fast' method of `all_pairs` (module docstring, "Fewer marches")."""
    n = len(vertices)
    completed = independent_set(stencils[0], stencils[1])
    marched = np.flatnonzero(~completed)
    # Rank the marched vertices by geodesic distance from a central one: march k is responsible
    # for the pairs it forms with the k vertices ranked before it (closer to the centre), so
    # central marches stop early and peripheral ones, whose partners are everywhere, run long.
    centre = int(np.argmin(((vertices - vertices.mean(axis=0)) ** 2).sum(axis=1)))
    from_centre = np.empty((1, n))
    march_rows(stencils, np.array([centre], dtype=np.int64), from_centre)
    marched = marched[np.argsort(from_centre[0, marched], kind="stable")]
    rank = np.full(n, -1, dtype=np.int64)
    rank[marched] = np.arange(len(marched))
    # March 0 is responsible for no pair: its row comes entirely from the others (its diagonal
    # is read by the completion before the last merge sets every diagonal).
    march_rows(stencils, marched[1:], D, needed=(np.arange(1, len(marched), dtype=np.int64), rank),
                rows=marched[1:])
    D[marched[0], marched[0]] = 0.0
    _merge_marched_pairs(D, rank)
    rows = np.flatnonzero(completed)
    triangles = completion_triangles(vertices, faces, completed)
    # Completed rows against marched columns (their completed columns are not known yet: the
    # neighbours' rows hold march leftovers there), then the marched rows take those values...
    complete_rows(D, rows, rows, *triangles)
    columns = _transpose_completed(D, rows, rank)
    # ... so the completed columns of every row are known, and the completed-completed pairs
    # follow from them, on that compact copy of those columns (contiguous, unlike a gather).
    complete_rows(columns, rows, np.arange(len(rows)), *triangles)
    _put_completed_block(D, rows, columns)


def completion_triangles(vertices, faces, completed):
    """Each completed vertex i's triangles (i, a, b) in the march's unfolded frame, CSR by rank in `completed`.

    Returns
    -------
    t_ptr : (k + 1,) int64, offsets per completed vertex (in index order)
    t_a, t_b : (t,) int64, the other two corners
    t_geo : (t, 6) float64: c = |ab|, 1 / (2c), i's plane coordinates (rx, ry >= 0) with a at
        (0, 0) and b at (c, 0), |ia|, |ib| (mm, 1/mm)
    """
    lengths = _face_edge_lengths(vertices, faces)
    slot = np.cumsum(completed) - 1
    parts = []
    for k in range(3):
        hit = np.flatnonzero(completed[faces[:, k]])
        la = lengths[hit, (k + 2) % 3]     # |ia| is opposite corner b = k + 2
        lb = lengths[hit, (k + 1) % 3]
        c = lengths[hit, k]
        rx = (la * la - lb * lb + c * c) / (2.0 * c)
        ry = np.sqrt(np.maximum(la * la - rx * rx, 0.0))
        parts.append((slot[faces[hit, k]], faces[hit, (k + 1) % 3], faces[hit, (k + 2) % 3],
                      np.stack([c, 0.5 / c, rx, ry, la, lb], axis=1)))
    owner = np.concatenate([p[0] for p in parts])
    order = np.argsort(owner, kind="stable")
    t_ptr = np.zeros(int(completed.sum()) + 1, dtype=np.int64)
    np.cumsum(np.bincount(owner, minlength=len(t_ptr) - 1), out=t_ptr[1:])
    return (t_ptr, np.concatenate([p[1] for p in parts])[order].astype(np.int64),
            np.concatenate([p[2] for p in parts])[order].astype(np.int64),
            np.ascontiguousarray(np.concatenate([p[3] for p in parts])[order]))


def _raise_if_disconnected(D, sources):
    if not np.isfinite(D).all():
        rows = np.flatnonzero(~np.isfinite(D).all(axis=1))
        raise _disconnected_error(int((~np.isfinite(D[rows[0]])).sum()), D.shape[1], int(sources[rows[0]]))


# ----------------------------------------------------------------------------- numba kernels

@nb.njit(cache=True, parallel=True, nogil=True)
def _symmetrise(D):
    """D <- (D + D.T) / 2 in place, zero diagonal; True when every entry is finite.

    In 64 x 64 tiles so the transposed reads stay in cache.
    """
    n = D.shape[0]
    tile = 64
    n_tiles = (n + tile - 1) // tile
    finite = np.ones(n_tiles, dtype=np.bool_)
    for bi in nb.prange(n_tiles):
        i0 = bi * tile
        i1 = min(n, i0 + tile)
        ok = True
        for bj in range(bi, n_tiles):
            j0 = bj * tile
            j1 = min(n, j0 + tile)
            for i in range(i0, i1):
                for j in range(max(j0, i + 1), j1):
                    m = 0.5 * (D[i, j] + D[j, i])
                    ok &= m < np.inf   # distances are >= 0; False for inf and NaN
                    D[i, j] = m
                    D[j, i] = m
            if bi == bj:
                for i in range(i0, i1):
                    D[i, i] = 0.0
        finite[bi] = ok
    return finite.all()


# The priority queue is a 4-ary min-heap of trial vertices with decrease-key (pos[v] is v's slot):
# it holds only the front (no stale entries), and 4 children per node halve the depth of a binary heap.

@nb.njit(cache=True, inline="always")
def _sift_up(keys, vals, pos, i, key, val):
    while i > 0:
        parent = (i - 1) >> 2
        parent_key = keys[parent]
        if parent_key <= key:
            break
        parent_val = vals[parent]
        keys[i] = parent_key
        vals[i] = parent_val
        pos[parent_val] = i
        i = parent
    keys[i] = key
    vals[i] = val
    pos[val] = i


@nb.njit(cache=True, inline="always")
def _pop_root(keys, vals, pos, size):
    """Remove the root; return the new size (the caller read keys[0], vals[0] first)."""
    size -= 1
    key = keys[size]
    val = vals[size]
    i = 0
    while True:
        first = 4 * i + 1
        if first >= size:
            break
        child = first
        child_key = keys[first]
        for k in range(first + 1, min(first + 4, size)):
            if keys[k] < child_key:
                child_key = keys[k]
                child = k
        if child_key >= key:
            break
        child_val = vals[child]
        keys[i] = child_key
        vals[i] = child_val
        pos[child_val] = i
        i = child
    keys[i] = key
    vals[i] = val
    pos[val] = i
    return size


@nb.njit(cache=True, nogil=True)
def _march(source, rank, needed, v_ptr, e_x, e_len, e_w, w_y, w_geo, dist, state, keys, vals, pos):
    """One fast march from `source`; fills dist (n,) in mm. state: 0 far, 1 trial (in the heap), 2 final.

    Stops once the `needed` vertices with 0 <= rank < needed are final (needed = -1: never;
    the vertices left unfinished then hold upper bounds, which the caller overwrites).
    """
    n = dist.shape[0]
    found = 0
    for v in range(n):
        dist[v] = np.inf
        state[v] = 0
    dist[source] = 0.0
    keys[0] = 0.0
    vals[0] = source
    pos[source] = 0
    state[source] = 1
    size = 1
    while size > 0:
        d = keys[0]
        v = vals[0]
        size = _pop_root(keys, vals, pos, size)
        state[v] = 2
        if 0 <= rank[v] < needed:
            found += 1
            if found == needed:
                break
        dd = d * d
        for e in range(v_ptr[v], v_ptr[v + 1]):
            x = e_x[e]
            if state[x] == 2:
                continue
            best = d + e_len[e]
            for w in range(e_w[e], e_w[e + 1]):
                y = w_y[w]
                if state[y] != 2:
                    continue
                dy = dist[y]
                edge = dy + w_geo[w, 4]
                if edge < best:
                    best = edge
                # Point-source update with p = v at the origin, q = y at (c, 0), x at (rx, ry), ry >= 0:
                # the virtual source S = (sx, -sy) is at distance d from v and dy from y, below the edge.
                c = w_geo[w, 0]
                sx = (dd - dy * dy + c * c) * w_geo[w, 1]
                h2 = dd - sx * sx
                if h2 >= 0.0:
                    sy = np.sqrt(h2)
                    rx = w_geo[w, 2]
                    ry = w_geo[w, 3]
                    # The ray S -> x must cross the edge v-y at 0 <= crossing <= c; the crossing
                    # times (ry + sy) > 0 is sx ry + rx sy (no division).
                    crossing = sx * ry + rx * sy
                    if crossing >= 0.0 and crossing <= c * (ry + sy):
                        ex = rx - sx
                        ey = ry + sy
                        t2 = ex * ex + ey * ey
                        if t2 < best * best:
                            best = np.sqrt(t2)
            if best < dist[x]:
                dist[x] = best
                if state[x] == 0:
                    state[x] = 1
                    _sift_up(keys, vals, pos, size, best, x)
                    size += 1
                else:
                    _sift_up(keys, vals, pos, pos[x], best, x)


@nb.njit(cache=True, parallel=True, nogil=True)
def _march_all(v_ptr, e_x, e_len, e_w, w_y, w_geo, sources, rank, needed, rows, out, n_chunks):
    n = out.shape[1]
    k = sources.shape[0]
    for chunk in nb.prange(n_chunks):
        # Work buffers once per chunk, reused by every march in it.
        state = np.zeros(n, dtype=np.int8)
        keys = np.empty(n, dtype=np.float64)
        vals = np.empty(n, dtype=np.int32)
        pos = np.empty(n, dtype=np.int32)
        # Interleaved, not contiguous, so that chunks share marches of every length.
        for i in range(chunk, k, n_chunks):
            _march(sources[i], rank, needed[i], v_ptr, e_x, e_len, e_w, w_y, w_geo, out[rows[i]], state, keys, vals,
                   pos)


@nb.njit(cache=True, nogil=True)
def independent_set(v_ptr, e_x):
    """(n,) bool: a maximal independent set of the edge graph (CSR v_ptr, e_x), minimum-degree greedy.

    Takes the free vertex with the fewest free neighbours next (a heap with decrease-key):
    29.4-29.9 % of a db30 crop against 27.5-28.1 % for a static low-degree-first order. Each
    vertex left out of the marches saves one march.
    """
    n = v_ptr.shape[0] - 1
    state = np.zeros(n, dtype=np.int8)  # 0 free, 1 in the set, 2 has a neighbour in the set
    keys = np.empty(n, dtype=np.float64)
    vals = np.empty(n, dtype=np.int32)
    pos = np.empty(n, dtype=np.int32)
    size = 0
    for v in range(n):
        _sift_up(keys, vals, pos, size, float(v_ptr[v + 1] - v_ptr[v]), v)
        size += 1
    while size > 0:
        v = vals[0]
        size = _pop_root(keys, vals, pos, size)
        if state[v] != 0:
            continue
        state[v] = 1
        for e in range(v_ptr[v], v_ptr[v + 1]):
            u = e_x[e]
            if state[u] != 0:
                continue
            state[u] = 2
            for f in range(v_ptr[u], v_ptr[u + 1]):
                w = e_x[f]
                if state[w] == 0:  # still in the heap: one free neighbour fewer
                    _sift_up(keys, vals, pos, pos[w], keys[pos[w]] - 1.0, w)
    return state == 1


@nb.njit(cache=True, parallel=True, nogil=True, fastmath={"contract", "nsz"})
def complete_rows(D, rows, diagonal, t_ptr, t_a, t_b, t_geo):
    """Row i = rows[k] of D from its neighbours' rows, for every column; D[i, diagonal[k]] = 0.

    The value at i of the march from j is the march's own update at i: over i's triangles
    (i, a, b), the point-source update from D[a, j] and D[b, j] (see `_march`) or the edge
    paths D[a, j] + |ia|, D[b, j] + |ib|, whichever is least. Branch-free over contiguous
    columns, so it vectorizes (an index-list version with gathers was 4x slower).
    """
    m = D.shape[1]
    for k in nb.prange(rows.shape[0]):
        out = D[rows[k]]
        for j in range(m):
            out[j] = np.inf
        for t in range(t_ptr[k], t_ptr[k + 1]):
            A = D[t_a[t]]
            B = D[t_b[t]]
            c = t_geo[t, 0]
            half_inv_c = t_geo[t, 1]
            rx = t_geo[t, 2]
            ry = t_geo[t, 3]
            la = t_geo[t, 4]
            lb = t_geo[t, 5]
            for j in range(m):
                da = A[j]
                db = B[j]
                edge = min(da + la, db + lb)
                sx = (da * da - db * db + c * c) * half_inv_c
                h2 = da * da - sx * sx
                sy = math.sqrt(max(h2, 0.0))
                crossing = sx * ry + rx * sy
                ex = rx - sx
                ey = ry + sy
                ray2 = ex * ex + ey * ey
                through = h2 >= 0.0 and crossing >= 0.0 and crossing <= c * (ry + sy)
                # Squared candidates: one square root per pair at the end, not one per triangle.
                candidate = min(edge * edge, ray2) if through else edge * edge
                out[j] = min(out[j], candidate)
        for j in range(m):
            out[j] = math.sqrt(out[j])
        out[diagonal[k]] = 0.0


@nb.njit(cache=True, parallel=True, nogil=True)
def _merge_marched_pairs(D, rank):
    """Marched pairs (rank >= 0 both) take the value of the march responsible (the later-ranked one), in place.

    In 64 x 64 tiles so the transposed reads stay in cache; other pairs are left alone.
    """
    n = D.shape[0]
    tile = 64
    n_tiles = (n + tile - 1) // tile
    for bi in nb.prange(n_tiles):
        i0 = bi * tile
        i1 = min(n, i0 + tile)
        for bj in range(bi, n_tiles):
            j0 = bj * tile
            j1 = min(n, j0 + tile)
            for i in range(i0, i1):
                ri = rank[i]
                if ri < 0:
                    continue
                for j in range(max(j0, i + 1), j1):
                    rj = rank[j]
                    if rj > ri:
                        D[i, j] = D[j, i]
                    elif rj >= 0:
                        D[j, i] = D[i, j]


@nb.njit(cache=True, parallel=True, nogil=True)
def _transpose_completed(D, rows, rank):
    """Marched-completed pairs take the completed row's value: D[s, i] = D[i, s] for i in rows, s marched.

    Returns those columns, D[:, rows] (n, k), as a contiguous copy for the second completion
    pass. In blocks of 64 rows s, so each completed row is read 64 entries at a time.
    """
    n = D.shape[0]
    k = rows.shape[0]
    out = np.empty((n, k))
    tile = 64
    for b in nb.prange((n + tile - 1) // tile):
        s0 = b * tile
        s1 = min(n, s0 + tile)
        for c in range(k):
            source = D[rows[c]]
            for s in range(s0, s1):
                value = source[s]
                out[s, c] = value
                if rank[s] >= 0:
                    D[s, rows[c]] = value
    return out


@nb.njit(cache=True, parallel=True, nogil=True)
def _put_completed_block(D, rows, columns):
    """Completed pairs take the mean of both completed rows (columns[i, c] holds row i at rows[c]); diagonal 0."""
    k = rows.shape[0]
    n = D.shape[0]
    for a in nb.prange(k):
        i = rows[a]
        for c in range(k):
            D[i, rows[c]] = 0.5 * (columns[i, c] + columns[rows[c], a])
    for i in nb.prange(n):
        D[i, i] = 0.0
