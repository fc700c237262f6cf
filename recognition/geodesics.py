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
Cost: one march is O(n log n); n = 2500 took 2.1 CPU-seconds on a heavily shared
2-core machine (about 0.4-1 ms per source per core).
"""

from __future__ import annotations

import numba as nb
import numpy as np

from facescan.errors import FacescanError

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
    _raise_if_disconnected(D, np.arange(n))
    # Symmetrise in place without a second (n, n) temporary.
    _symmetrise(D)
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


def _wedges(vertices, faces):
    """Per-vertex update stencils, precomputed once per mesh.

    Each triangle (v, x, y) gives vertex v two wedges: "update x, with y as the
    second known corner" and the same with x and y swapped. A wedge stores the
    target x, the partner y and the unfolded triangle: lengths |vx|, c = |vy|,
    1 / (2c), the target's plane coordinates (rx, ry) in the frame v = (0, 0),
    y = (c, 0), and |xy|.

    Returns
    -------
    ptr : (n + 1,) int64, CSR offsets by vertex v
    target, partner : (w,) int32
    geometry : (w, 6) float32, mm (and 1/mm for 1/(2c))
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
    geometry = np.stack([lvx, lvy, 0.5 / lvy, rx, ry, lxy], axis=1)
    order = np.argsort(v, kind="stable")
    ptr = np.zeros(n + 1, dtype=np.int64)
    np.cumsum(np.bincount(v, minlength=n), out=ptr[1:])
    # int32 / float32 halve the stencil memory (it is read once per popped vertex per march);
    # distances stay float64.
    return (ptr, x[order].astype(np.int32), y[order].astype(np.int32),
            np.ascontiguousarray(geometry[order], dtype=np.float32))


def _march_sources(vertices, faces, sources, out):
    w_ptr, w_x, w_y, w_geo = _wedges(vertices, faces)
    n_chunks = max(1, min(len(sources), 4 * nb.get_num_threads()))
    # A push needs a strict improvement found while scanning one wedge, and each wedge is
    # scanned once per march (when its vertex is popped): wedges + 1 entries always suffice.
    _march_all(w_ptr, w_x, w_y, w_geo, sources, out, n_chunks, len(w_x) + 1)


def _raise_if_disconnected(D, sources):
    if not np.isfinite(D).all():
        rows = np.flatnonzero(~np.isfinite(D).all(axis=1))
        unreached = int((~np.isfinite(D[rows[0]])).sum())
        raise FacescanError(
            f"the mesh is disconnected (disconnected mask): {unreached} of {D.shape[1]} vertices cannot be "
            f"reached from vertex {int(sources[rows[0]])}; keep only the connected component of the face "
            "(e.g. the one holding the nose tip) before computing geodesics")


# ----------------------------------------------------------------------------- numba kernels

@nb.njit(cache=True, parallel=True)
def _symmetrise(D):
    n = D.shape[0]
    for i in nb.prange(n):
        D[i, i] = 0.0
        for j in range(i + 1, n):
            m = 0.5 * (D[i, j] + D[j, i])
            D[i, j] = m
            D[j, i] = m


@nb.njit(cache=True, inline="always")
def _heap_push(keys, vals, size, key, val):
    i = size
    keys[i] = key
    vals[i] = val
    while i > 0:
        parent = (i - 1) >> 1
        if keys[parent] <= key:
            break
        keys[i] = keys[parent]
        vals[i] = vals[parent]
        i = parent
    keys[i] = key
    vals[i] = val
    return size + 1


@nb.njit(cache=True, inline="always")
def _heap_pop(keys, vals, size):
    """Remove the root; return the new size (the caller read keys[0], vals[0] first)."""
    size -= 1
    key = keys[size]
    val = vals[size]
    i = 0
    while True:
        child = 2 * i + 1
        if child >= size:
            break
        if child + 1 < size and keys[child + 1] < keys[child]:
            child += 1
        if keys[child] >= key:
            break
        keys[i] = keys[child]
        vals[i] = vals[child]
        i = child
    keys[i] = key
    vals[i] = val
    return size


@nb.njit(cache=True)
def _march(source, w_ptr, w_x, w_y, w_geo, dist, alive, keys, vals):
    """One fast march from `source`; fills dist (n,) in mm."""
    n = dist.shape[0]
    for v in range(n):
        dist[v] = np.inf
        alive[v] = False
    dist[source] = 0.0
    size = _heap_push(keys, vals, 0, 0.0, source)
    capacity = keys.shape[0]
    while size > 0:
        d = keys[0]
        v = vals[0]
        size = _heap_pop(keys, vals, size)
        if alive[v] or d > dist[v]:
            continue
        alive[v] = True
        for w in range(w_ptr[v], w_ptr[v + 1]):
            x = w_x[w]
            if alive[x]:
                continue
            lvx = w_geo[w, 0]
            best = d + lvx
            y = w_y[w]
            if alive[y]:
                dy = dist[y]
                edge = dy + w_geo[w, 5]
                if edge < best:
                    best = edge
                # Point-source update with p = v at the origin, q = y at (c, 0), x at (rx, ry), ry >= 0:
                # the virtual source S is at distance d from v and dy from y, below the edge.
                c = w_geo[w, 1]
                sx = (d * d - dy * dy + c * c) * w_geo[w, 2]
                h2 = d * d - sx * sx
                if h2 >= 0.0:
                    sy = -np.sqrt(h2)
                    rx = w_geo[w, 3]
                    ry = w_geo[w, 4]
                    # The ray S -> x must cross the edge v-y (0 <= crossing <= c).
                    cross = sx + (rx - sx) * (-sy) / (ry - sy)
                    if cross >= 0.0 and cross <= c:
                        t = np.sqrt((rx - sx) * (rx - sx) + (ry - sy) * (ry - sy))
                        if t < best:
                            best = t
            if best < dist[x]:
                dist[x] = best
                if size < capacity:
                    size = _heap_push(keys, vals, size, best, x)


@nb.njit(cache=True, parallel=True)
def _march_all(w_ptr, w_x, w_y, w_geo, sources, out, n_chunks, capacity):
    n = out.shape[1]
    k = sources.shape[0]
    step = (k + n_chunks - 1) // n_chunks
    for chunk in nb.prange(n_chunks):
        alive = np.zeros(n, dtype=np.bool_)
        keys = np.empty(capacity, dtype=np.float64)
        vals = np.empty(capacity, dtype=np.int64)
        for i in range(chunk * step, min(k, (chunk + 1) * step)):
            _march(sources[i], w_ptr, w_x, w_y, w_geo, out[i], alive, keys, vals)
