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

The all-pairs matrix runs one march per source, in parallel over sources
(numba, ``prange``), and is symmetrised, ``(D + D.T) / 2``, which halves the
remaining one-sided error.

Measured (``benchmarks/bench_embeddings.py``) against pygeodesic's exact MMP
geodesics on the same isotropically remeshed ICT face crops (90 mm around the
nose tip), all pairs i != j: mean relative error 0.53 % at n = 997, 0.42 % and
0.39 % at n = 2507 / 2512 (99th percentile 1.2-1.7 %; the error is a slight
overestimate, +0.4 % on average, from edge-path fallbacks). The contract is <= 2 %.
Implementation: per-vertex stencils in CSR form (edges v -> x, each with its one or two
triangles' unfolded geometry, computed once per mesh), a 4-ary min-heap with decrease-key
holding only the front, division-free ray/edge test, and the second square root only when
the candidate improves. Cost: one march is O(n log n); n = 2500 took 1.25 CPU-seconds for
all pairs (0.5 ms per source; 2.0 before these changes) on a heavily shared 2-core machine.
"""

from __future__ import annotations

import os

# numba's OpenMP worker threads spin between parallel regions by default; on a machine shared
# with other jobs (as here: 2 cores, many processes) the spinning steals this process's own time
# slices. Measured at N = 2500 under load: 40 SMACOF iterations 1.66 CPU-s spinning vs 0.91
# passive. Set before the OpenMP runtime starts (first parallel kernel); a user's choice wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numba as nb  # noqa: E402  (after the OpenMP setting)
import numpy as np  # noqa: E402

from facescan.errors import FacescanError  # noqa: E402

def all_pairs(surface) -> np.ndarray:
    """Geodesic distances between all vertex pairs of a triangle mesh.

    Parameters
    ----------
    surface : Surface
        A connected triangle mesh in mm (a cropped, isotropically remeshed face:
        the method's accuracy depends on well-shaped triangles).

    Returns
    -------
    (n, n) float64, mm
        Symmetric, zero diagonal.

    Raises
    ------
    FacescanError
        If the mesh is empty, has unreferenced vertices, degenerate triangles,
        or is disconnected (some pairs have no path: a disconnected mask).
    """
    vertices, faces = _checked_mesh(surface)
    n = len(vertices)
    D = np.empty((n, n), dtype=np.float64)
    _march_sources(vertices, faces, np.arange(n, dtype=np.int64), D)
    # Symmetrise in place without a second (n, n) temporary; the same pass tells whether every
    # pair was reached (an unreached one stays infinite).
    if not _symmetrise(D):
        _raise_if_disconnected(D, np.arange(n))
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
    _march_sources(vertices, faces, sources, D)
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
                            "(recognition.preprocess.clean)")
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


def _stencils(vertices, faces):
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


def _march_sources(vertices, faces, sources, out):
    stencils = _stencils(vertices, faces)
    n_chunks = max(1, min(len(sources), 4 * nb.get_num_threads()))
    _march_all(*stencils, sources, out, n_chunks)


def _raise_if_disconnected(D, sources):
    if not np.isfinite(D).all():
        rows = np.flatnonzero(~np.isfinite(D).all(axis=1))
        unreached = int((~np.isfinite(D[rows[0]])).sum())
        raise FacescanError(
            f"the mesh is disconnected (disconnected mask): {unreached} of {D.shape[1]} vertices cannot be "
            f"reached from vertex {int(sources[rows[0]])}; keep only the connected component of the face "
            "(e.g. the one holding the nose tip) before computing geodesics")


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
def _march(source, v_ptr, e_x, e_len, e_w, w_y, w_geo, dist, state, keys, vals, pos):
    """One fast march from `source`; fills dist (n,) in mm. state: 0 far, 1 trial (in the heap), 2 final."""
    n = dist.shape[0]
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
def _march_all(v_ptr, e_x, e_len, e_w, w_y, w_geo, sources, out, n_chunks):
    n = out.shape[1]
    k = sources.shape[0]
    step = (k + n_chunks - 1) // n_chunks
    for chunk in nb.prange(n_chunks):
        # Work buffers once per chunk, reused by every march in it.
        state = np.zeros(n, dtype=np.int8)
        keys = np.empty(n, dtype=np.float64)
        vals = np.empty(n, dtype=np.int32)
        pos = np.empty(n, dtype=np.int32)
        for i in range(chunk * step, min(k, (chunk + 1) * step)):
            _march(sources[i], v_ptr, e_x, e_len, e_w, w_y, w_geo, out[i], state, keys, vals, pos)
