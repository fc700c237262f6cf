"""Isotropic remeshing of height-field surfaces: about N points, well-shaped triangles, borders and holes kept.

`remesh` resamples a surface (a scan or a face crop) to about N points;
`resample` meshes a region of a `HeightMap` at a given spacing, with forced
vertices (landmarks) and barrier pixels no triangle may cross (a lip cut),
which the face mask needs. Geodesic error follows triangle quality, so the
geodesic stages need such meshes.

This does not use gpytoolbox's Botsch-Kobbelt remesher: it needs 1-5 s for a
50 k-vertex scan crop and keeps every (jagged, dense) boundary vertex, leaving
slivers at the border. Instead a Poisson-disk sample with 3-D spacing h is
drawn on the height map, triangulated (Delaunay in the image plane, then
intrinsic-Delaunay edge flips in 3-D, `flip_to_delaunay`), relaxed
tangentially a few times and lifted back onto the height map: tens of
milliseconds, about 10 % obtuse triangles.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy.spatial import Delaunay

from facescan.errors import FacescanError
from facescan.geometry.heightmap import HeightMap, height_map
from facescan.geometry.measures import surface_area, triangle_quality, vertex_normals
from facescan.geometry.rowwise import column_max, column_min, row_norms
from facescan.geometry.surface import Surface
from facescan.geometry.topology import boundary_half_edges, build_edge_table, neighbour_sums, vertex_adjacency

MAX_EDGE_SPACINGS = 4.0  # a resampled triangle with a longer edge bridges a gap: dropped

# Poisson-disk samples relaxed on a surface are sparser than a perfect lattice of the same radius.
POISSON_DENSITY = 0.76


@numba.njit(cache=True, nogil=True)
def _poisson_disk(points, order, n_forced, radius, cell_lo, n_cells_u, n_cells_v):
    """Greedy Poisson-disk selection in 3-D over candidates in `order` (first `n_forced` always kept)."""
    cap = 16
    grid = np.full((n_cells_v, n_cells_u, cap), -1, np.int64)
    fill = np.zeros((n_cells_v, n_cells_u), np.int64)
    chosen = np.empty(len(order), np.int64)
    n = 0
    r2 = radius * radius
    for k in range(len(order)):
        i = order[k]
        cu = int((points[i, 0] - cell_lo[0]) / radius)
        cv = int((points[i, 1] - cell_lo[1]) / radius)
        ok = True
        if k >= n_forced:
            for dv in range(-1, 2):
                for du in range(-1, 2):
                    a, b = cv + dv, cu + du
                    if a < 0 or b < 0 or a >= n_cells_v or b >= n_cells_u:
                        continue
                    for s in range(fill[a, b]):
                        j = grid[a, b, s]
                        d = 0.0
                        for q in range(3):
                            d += (points[i, q] - points[j, q]) ** 2
                        if d < r2:
                            ok = False
                            break
                    if not ok:
                        break
                if not ok:
                    break
        if ok and fill[cv, cu] < cap:
            grid[cv, cu, fill[cv, cu]] = i
            fill[cv, cu] += 1
            chosen[n] = i
            n += 1
    return chosen[:n]


def flip_to_delaunay(P: np.ndarray, F: np.ndarray, uv: np.ndarray, max_rounds: int = 30) -> np.ndarray:
    """Flip edges whose two opposite 3-D angles sum past 180 degrees (intrinsic Delaunay), in batches.

    A flip is taken only if both new triangles keep a positive orientation in
    the image plane `uv` (no fold-over) and the new edge does not exist yet.
    Each round flips an independent set (a triangle takes part in at most one
    flip: the one with the largest excess), so the result does not depend on
    the order the edges are visited in.
    """
    return _flip_rounds(np.ascontiguousarray(P, dtype=np.float64), np.array(F, dtype=np.int64),
                        np.ascontiguousarray(uv, dtype=np.float64), int(max_rounds))


@numba.njit(cache=True, nogil=True)
def _corner_dot(P, at, p, q):
    """Dot product of the edges from vertex `at` to p and to q (3-D), as `_corner_cos` computes it."""
    return ((P[p, 0] - P[at, 0]) * (P[q, 0] - P[at, 0]) + (P[p, 1] - P[at, 1]) * (P[q, 1] - P[at, 1])
            + (P[p, 2] - P[at, 2]) * (P[q, 2] - P[at, 2]))


@numba.njit(cache=True, nogil=True)
def _corner_cos(P, at, p, q):
    """Cosine (clipped to [-1, 1]) of the angle at vertex `at` between the edges to p and q (3-D)."""
    x0 = P[p, 0] - P[at, 0]
    x1 = P[p, 1] - P[at, 1]
    x2 = P[p, 2] - P[at, 2]
    y0 = P[q, 0] - P[at, 0]
    y1 = P[q, 1] - P[at, 1]
    y2 = P[q, 2] - P[at, 2]
    norm = np.sqrt(x0 * x0 + x1 * x1 + x2 * x2) * np.sqrt(y0 * y0 + y1 * y1 + y2 * y2)
    cos = (x0 * y0 + x1 * y1 + x2 * y2) / max(norm, 1e-300)
    return min(max(cos, -1.0), 1.0)


@numba.njit(cache=True, nogil=True)
def _orient2(uv, p, q, r):
    return (uv[q, 0] - uv[p, 0]) * (uv[r, 1] - uv[p, 1]) - (uv[q, 1] - uv[p, 1]) * (uv[r, 0] - uv[p, 0])


@numba.njit(cache=True, nogil=True)
def _flip_rounds(P, F, uv, max_rounds):
    """`flip_to_delaunay` in place on F (m, 3); returns F.

    Half-edge h = k * m + t is edge k of triangle t, running F[t, k] -> F[t, (k + 1) % 3]; half-edges are
    visited in that order. Each per-vertex list stores the half-edge's triangle, corner and end vertex, so
    the twin searches need no integer division (which dominated the kernel's time).
    """
    n = P.shape[0]
    m = F.shape[0]
    start = np.zeros(n + 1, np.int64)
    out_t = np.empty(3 * m, np.int64)       # half-edges grouped by their start vertex: triangle,
    out_k = np.empty(3 * m, np.int64)       # corner,
    out_end = np.empty(3 * m, np.int64)     # and end vertex
    fill = np.empty(n, np.int64)
    cand_t = np.empty(3 * m, np.int64)      # candidate flips: the half-edge a -> b (triangle, corner) ...
    cand_k = np.empty(3 * m, np.int64)
    twin_t = np.empty(3 * m, np.int64)      # ... and its twin b -> a
    twin_k = np.empty(3 * m, np.int64)
    excess = np.empty(3 * m)
    fresh = np.empty(3 * m, np.bool_)
    best = np.empty(m)
    count = np.empty(m, np.int64)
    for _ in range(max_rounds):
        # Outgoing half-edges per vertex, in half-edge order.
        start[:] = 0
        for t in range(m):
            for k in range(3):
                start[F[t, k] + 1] += 1
        for v in range(n):
            start[v + 1] += start[v]
        fill[:] = start[:n]
        for k in range(3):
            k1 = 1 if k == 0 else (2 if k == 1 else 0)
            for t in range(m):
                v = F[t, k]
                q = fill[v]
                out_t[q] = t
                out_k[q] = k
                out_end[q] = F[t, k1]
                fill[v] = q + 1
        sign_sum = 0.0
        for t in range(m):
            sign_sum += _orient2(uv, F[t, 0], F[t, 1], F[t, 2])
        sign = 1.0 if sign_sum > 0 else (-1.0 if sign_sum < 0 else 0.0)
        # Interior edges a -> b (a < b) with their twin b -> a, in half-edge order.
        n_cand = 0
        n_interior = 0
        n_ok = 0
        for k in range(3):
            k1 = 1 if k == 0 else (2 if k == 1 else 0)
            k2 = 2 if k == 0 else (0 if k == 1 else 1)
            for t in range(m):
                a = F[t, k]
                b = F[t, k1]
                if a >= b:
                    continue
                tq = -1
                for q in range(start[b], start[b + 1]):
                    if out_end[q] == a:
                        tq = q
                        break
                if tq < 0:
                    continue
                n_interior += 1
                c = F[t, k2]
                g_t = out_t[tq]
                g_k = out_k[tq]
                d = F[g_t, 2 if g_k == 0 else (0 if g_k == 1 else 1)]
                # The angles at c and d sum past 180 degrees only if cos_c + cos_d < 0 (arccos decreases), so the
                # arccos (the costly part) is needed only then, and not at all when both angles are acute (both
                # dot products > 0, the usual case: no square roots either); the excess compared is computed
                # exactly as ever.
                if _corner_dot(P, c, a, b) > 0.0 and _corner_dot(P, d, a, b) > 0.0:
                    continue
                cos_c = _corner_cos(P, c, a, b)
                cos_d = _corner_cos(P, d, a, b)
                if cos_c + cos_d > 0.0:
                    continue
                ex = np.arccos(cos_c) + np.arccos(cos_d) - np.pi
                if not (ex > 1e-6 and sign * _orient2(uv, a, d, c) > 0 and sign * _orient2(uv, d, b, c) > 0):
                    continue
                n_ok += 1
                # The new edge c-d must not exist yet.
                exists = False
                for q in range(start[c], start[c + 1]):
                    if out_end[q] == d:
                        exists = True
                        break
                if not exists:
                    for q in range(start[d], start[d + 1]):
                        if out_end[q] == c:
                            exists = True
                            break
                cand_t[n_cand] = t
                cand_k[n_cand] = k
                twin_t[n_cand] = g_t
                twin_k[n_cand] = g_k
                excess[n_cand] = ex
                fresh[n_cand] = not exists
                n_cand += 1
        if n_interior == 0 or n_ok == 0:
            break
        # An independent set: each triangle takes the flip with the largest excess; ties keep neither.
        best[:] = -np.inf
        for i in range(n_cand):
            if fresh[i]:
                f1 = cand_t[i]
                f2 = twin_t[i]
                best[f1] = max(best[f1], excess[i])
                best[f2] = max(best[f2], excess[i])
        count[:] = 0
        for i in range(n_cand):
            f1 = cand_t[i]
            f2 = twin_t[i]
            take = fresh[i] and best[f1] == excess[i] and best[f2] == excess[i]
            fresh[i] = take
            if take:
                count[f1] += 1
                count[f2] += 1
        flipped = 0
        for i in range(n_cand):
            if not fresh[i]:
                continue
            if count[cand_t[i]] != 1 or count[twin_t[i]] != 1:
                fresh[i] = False
                continue
            flipped += 1
        if flipped == 0:
            break
        for i in range(n_cand):
            if fresh[i]:
                t = cand_t[i]
                k = cand_k[i]
                a = F[t, k]
                b = F[t, 1 if k == 0 else (2 if k == 1 else 0)]
                c = F[t, 2 if k == 0 else (0 if k == 1 else 1)]
                f2 = twin_t[i]
                kg = twin_k[i]
                d = F[f2, 2 if kg == 0 else (0 if kg == 1 else 1)]
                # Read all four corners before writing (f1 and f2 differ, and no other flip touches them).
                F[t, 0] = a
                F[t, 1] = d
                F[t, 2] = c
                F[f2, 0] = d
                F[f2, 1] = b
                F[f2, 2] = c
    return F


def triangles_leaving_region(rc: np.ndarray, F: np.ndarray, region: np.ndarray, steps: int = 8) -> np.ndarray:
    """(m,) bool: a triangle of `F` (m, 3) leaves the pixels `region` (R, C) bool, its corners at (row, col) `rc`.

    It leaves when one of the `steps` - 1 inner points of an edge, rounded to a pixel, is outside the region (or
    off the image), or its centroid's pixel (clipped to the image) is.
    """
    fractions = np.linspace(0.0, 1.0, steps + 1)[1:-1]
    return _triangles_leaving_region(np.ascontiguousarray(rc, dtype=np.float64),
                                     np.ascontiguousarray(F, dtype=np.int64),
                                     np.ascontiguousarray(region, dtype=np.bool_), fractions)


@numba.njit(cache=True, nogil=True)
def _triangles_leaving_region(rc, F, region, fractions):
    """`triangles_leaving_region`: the points p + s (q - p) of each edge rounded to pixels, then the centroid (the
    centroid too: thin triangles around a narrow gap)."""
    R, C = region.shape
    m = F.shape[0]
    bad = np.zeros(m, np.bool_)
    for t in range(m):
        for k in range(3):
            p = F[t, k]
            q = F[t, (k + 1) % 3]
            for s in fractions:
                r = int(np.rint(rc[p, 0] + s * (rc[q, 0] - rc[p, 0])))
                c = int(np.rint(rc[p, 1] + s * (rc[q, 1] - rc[p, 1])))
                if r < 0 or r >= R or c < 0 or c >= C or not region[r, c]:
                    bad[t] = True
        a, b, c3 = F[t, 0], F[t, 1], F[t, 2]
        r = int(np.rint((rc[a, 0] + rc[b, 0] + rc[c3, 0]) / 3.0))
        c = int(np.rint((rc[a, 1] + rc[b, 1] + rc[c3, 1]) / 3.0))
        r = min(max(r, 0), R - 1)
        c = min(max(c, 0), C - 1)
        if not region[r, c]:
            bad[t] = True
    return bad


def resample(hm: HeightMap, region: np.ndarray, spacing_mm: float, *, seeds: np.ndarray | None = None,
             barrier: np.ndarray | None = None, relax_iterations: int = 4, rng_seed: int = 0) -> Surface:
    """Well-shaped triangle mesh with ~`spacing_mm` edges over the pixels `region` of a height map.

    Parameters
    ----------
    hm : HeightMap
    region : (R, C) bool, pixels to cover (a subset of ``hm.valid``)
    spacing_mm : float, target edge length (3-D Poisson-disk radius), mm
    seeds : (k, 3) float, optional
        Points (mm, on the surface) that become vertices 0..k-1 (e.g. landmarks).
    barrier : (R, C) bool, optional
        Pixels no triangle may cross (e.g. the lip cut, thinner than the
        spacing). Elsewhere a triangle is kept when its corners are in the
        region and its edges are shorter than 2.5 spacings, so gaps narrower
        than that (nostrils, dropouts) are bridged.
    relax_iterations : int
        Rounds of tangential relaxation + edge flips.

    Returns
    -------
    Surface
        Vertices on the height map (mm, the map's frame undone), faces
        counter-clockwise seen from the viewer, albedo sampled from the map.
    """
    region = region & hm.valid
    rows, cols = np.nonzero(region)
    if rows.size < 3:
        raise FacescanError("the region to resample is empty: nothing of the surface lies inside it")
    rc = np.stack([rows, cols], 1).astype(np.float64)
    cand = np.stack([hm.u0 + cols * hm.pixel_mm, hm.v0 + rows * hm.pixel_mm, hm.height[rows, cols]], 1)
    rng = np.random.default_rng(rng_seed)
    order = rng.permutation(len(cand))
    n_forced = 0
    if seeds is not None and len(seeds):
        seed_rc = hm.to_pixel(seeds)
        seed_local = np.asarray(seeds, dtype=np.float64).reshape(-1, 3) @ hm.frame.T
        rc = np.vstack([seed_rc, rc])
        cand = np.vstack([seed_local, cand])
        order = np.r_[np.arange(len(seed_local)), order + len(seed_local)]
        n_forced = len(seed_local)
    lo = column_min(cand[:, :2]) - spacing_mm
    n_cells = (np.ceil((column_max(cand[:, :2]) + spacing_mm - lo) / spacing_mm)).astype(int) + 1
    chosen = _poisson_disk(cand, order, n_forced, float(spacing_mm), lo, int(n_cells[0]), int(n_cells[1]))
    chosen = np.r_[np.arange(n_forced), np.sort(chosen[n_forced:])]
    local, rc = cand[chosen].copy(), rc[chosen].copy()
    if len(local) < 3:
        raise FacescanError(f"only {len(local)} points fit the region at {spacing_mm} mm spacing: region too small")
    F = Delaunay(local[:, :2]).simplices.astype(np.int64)
    # Delaunay covers the convex hull: drop triangles reaching outside the region or across the barrier.
    # (Edge length is no test here: on steep parts such as the nose sides a short image-plane edge is a long
    # 3-D one until the 3-D flips below fix it.)
    blocked = region if barrier is None else region & ~barrier
    F = F[~triangles_leaving_region(rc, F, blocked)]
    P = local  # view-frame coordinates while we work
    F = _orient_up(P, F)
    F = flip_to_delaunay(P, F, P[:, :2])
    fixed = np.zeros(len(P), bool)
    fixed[:n_forced] = True
    for _ in range(relax_iterations):
        P, rc = _relax(hm, region, P, rc, F, fixed)
        F = flip_to_delaunay(P, F, P[:, :2], max_rounds=10)
    longest = np.maximum.reduce([row_norms(P[F[:, k]] - P[F[:, (k + 1) % 3]]) for k in range(3)])
    F = F[longest <= MAX_EDGE_SPACINGS * spacing_mm]
    used = np.zeros(len(P), bool)
    used[F.ravel()] = True
    used[:n_forced] = True
    new = np.cumsum(used) - 1
    P, rc, F = P[used], rc[used], new[F]
    albedo = None
    if hm.albedo is not None:
        mean_albedo = float(np.nanmean(hm.albedo))
        albedo = hm.sample(np.nan_to_num(hm.albedo, nan=mean_albedo), rc)
        albedo = np.clip(np.nan_to_num(albedo, nan=mean_albedo), 0, 1)
    return Surface(P @ hm.frame, F, albedo, {"resampled_spacing_mm": float(spacing_mm)})


def _orient_up(P: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Make every triangle counter-clockwise seen from the viewer (+out axis)."""
    n = np.cross(P[F[:, 1]] - P[F[:, 0]], P[F[:, 2]] - P[F[:, 0]])
    flip = n[:, 2] < 0
    F = F.copy()
    F[flip] = F[flip][:, [0, 2, 1]]
    return F


def _relax(hm, region, P, rc, F, fixed):
    """One round of tangential (uniform Laplacian) relaxation, lifted back onto the height map; borders fixed."""
    n = len(P)
    table = build_edge_table(F, n)
    if table is None:
        A = vertex_adjacency(F, n)
        border = boundary_half_edges(F).ravel()
        degree = np.asarray(A.sum(axis=1)).ravel()
        sums = A @ P
    else:  # one neighbour table gives the neighbour sums (the adjacency product's bits), degrees and border
        border = table.border_vertices()
        degree = np.diff(table.ptr).astype(np.float64)
        sums = neighbour_sums(table, P)
    movable = (degree > 0) & ~fixed
    movable[border] = False
    target = sums / np.maximum(degree, 1)[:, None]
    normal = vertex_normals(P, F)
    delta = target - P
    delta -= (delta * normal).sum(1, keepdims=True) * normal
    new_rc = rc + delta[:, [1, 0]] / hm.pixel_mm
    idx = np.flatnonzero(movable)
    h = hm.sample(hm.height, new_rc[idx])
    r = np.clip(np.rint(new_rc[idx, 0]).astype(int), 0, region.shape[0] - 1)
    c = np.clip(np.rint(new_rc[idx, 1]).astype(int), 0, region.shape[1] - 1)
    ok = np.isfinite(h) & region[r, c]
    idx, h = idx[ok], h[ok]
    P, rc = P.copy(), rc.copy()
    rc[idx] = new_rc[idx]
    P[idx] = np.stack([hm.u0 + rc[idx, 1] * hm.pixel_mm, hm.v0 + rc[idx, 0] * hm.pixel_mm, h], 1)
    return P, rc


def spacing_for(area_mm2: float, n_points: int) -> float:
    """Edge length (mm) of an equilateral mesh with `n_points` vertices over `area_mm2` (n ~ 2A / (sqrt(3) h^2))."""
    return float(np.sqrt(2.0 * area_mm2 / (np.sqrt(3.0) * n_points)))


def remesh(surface: Surface, n_points: int = 2500, *, pixel_mm: float | None = None,
           relax_iterations: int = 4) -> Surface:
    """Isotropic resampling of a height-field surface (a scan or a face crop) to about `n_points` vertices.

    Parameters
    ----------
    surface : Surface, mm; must be a height field seen along `view_frame(surface)` (what a scanner gives)
    n_points : int, target vertex count
    pixel_mm : float, optional, height-map resolution (default: a sixth of the target spacing)

    Returns
    -------
    Surface
        About `n_points` vertices (within ~10 %), near-equilateral triangles,
        holes and borders kept, albedo interpolated; ``meta['remesh']`` has
        the spacing and triangle quality.
    """
    if n_points < 10:
        raise FacescanError(f"remesh needs n_points >= 10, got {n_points}")
    if surface.n_faces == 0:
        raise FacescanError("remesh needs a surface with triangles")
    area = surface_area(surface.vertices, surface.faces)
    spacing = spacing_for(area, n_points) * POISSON_DENSITY
    pixel = spacing / 6.0 if pixel_mm is None else float(pixel_mm)
    hm = height_map(surface, pixel_mm=pixel)
    out = resample(hm, hm.valid, spacing, relax_iterations=relax_iterations)
    out.meta = dict(surface.meta, remesh={"target_points": int(n_points), "spacing_mm": spacing,
                                          **triangle_quality(out)})
    return out
