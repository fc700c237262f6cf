"""Scan preprocessing: input checks, spike removal, hole filling, smoothing and isotropic resampling of face surfaces.

The first stage of canonization (paper Sec. III-A, "standard processing for
scanning artifact removal"). `clean` takes a raw scan `Surface` (mm, camera
frame) and returns a cleaned `Surface` on the same vertices' scale; `remesh`
resamples a surface to about N points with well-shaped triangles, which the
geodesic stages need (geodesic error follows triangle quality).

Both work on what a frontal scanner gives: a surface that is a height field
seen from the viewer. `height_map` rasterizes such a surface into a regular
image of heights along the viewing direction (orthographic, in a "view frame"
whose rows are right, up and out-of-the-face), which `facescan.recognition.landmarks`
and `facescan.recognition.mask` also use.

Resampling (`remesh`, `resample`) does not use gpytoolbox's Botsch-Kobbelt
remesher: measured here it needs 1-5 s for a 50 k-vertex scan crop and keeps
every (jagged, dense) boundary vertex, leaving slivers at the border. Instead
a Poisson-disk sample with 3-D spacing h is drawn on the height map, triangulated
(Delaunay in the image plane, then intrinsic-Delaunay edge flips in 3-D),
relaxed tangentially a few times and lifted back onto the height map: tens of
milliseconds, about 10 % obtuse triangles.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import sparse
from scipy.ndimage import map_coordinates
from scipy.sparse.csgraph import connected_components
from scipy.spatial import Delaunay

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError

# ----------------------------------------------------------------------------- tolerances (mm unless stated)
MIN_POINTS = 1000              # fewer vertices than this cannot hold a face at scan resolution
MIN_FACES = 1000
MIN_FACE_EXTENT_MM = 80.0      # a face (forehead to chin, cheek to cheek) is 150-250 mm across
METRES_EXTENT = (0.04, 1.5)    # a face measured in metres spans 0.15-0.25 "units"
NOSE_PROTRUSION_MM = 6.0       # the nose tip stands 8-35 mm above the highest side of a 30-42 mm ring around it
NOSE_RING_MM = (30.0, 42.0)    # ring radii used to measure that protrusion
NOSE_SHARPNESS_MM = 5.0        # ... and 8-15 mm above the mean of a 12-18 mm ring (a sphere or cheek: 1-3 mm)
NOSE_NEAR_RING_MM = (12.0, 18.0)
SPIKE_MIN_MM = 1.0             # never call a vertex a spike for less than this off its neighbours
SPIKE_SIGMAS = 6.0             # ... or for less than this many robust sigmas of the umbrella residual
MAX_HOLE_PERIMETER_MM = 20.0   # holes up to ~6 mm across are filled; the open mouth (>= 60 mm) stays open


# ----------------------------------------------------------------------------- frames and mesh utilities

def fill_enclosed(mask: np.ndarray) -> np.ndarray:
    """(R, C) bool: `mask` with its holes filled (``ndimage.binary_fill_holes``, the same pixels).

    A hole is a 4-connected piece of the complement that does not reach the image border; labelling the
    complement once finds them, where binary_fill_holes dilates from the border pixel by pixel (5-10x slower).
    """
    from scipy import ndimage

    labels, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    outside = np.zeros(n + 1, bool)
    for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        outside[edge] = True
    outside[0] = False   # label 0: the mask itself
    return ~outside[labels]


def submesh(surface: Surface, keep: np.ndarray) -> Surface:
    """``surface.submesh(keep)`` (vertices where `keep` (n,) bool, faces with all three kept), the same arrays,
    with the faces' row test written per column (numpy's ``all(axis=1)`` on (m, 3) is ~5x slower)."""
    keep = np.asarray(keep, dtype=bool)
    if keep.shape != (surface.n_vertices,):
        return surface.submesh(keep)   # its error message
    new_index = np.full(surface.n_vertices, -1, dtype=np.int64)
    new_index[keep] = np.arange(int(keep.sum()))
    faces = new_index[surface.faces]
    faces = faces[rows_all(faces >= 0)]
    albedo = None if surface.albedo is None else surface.albedo[keep]
    pixel = None if surface.pixel is None else surface.pixel[keep]
    return Surface(surface.vertices[keep], faces, albedo, dict(surface.meta), pixel)


def view_frame(surface: Surface) -> np.ndarray:
    """(3, 3) float64 rotation whose rows are the view frame's right, up and out-of-the-face axes.

    Camera-frame scans (OpenCV: x right, y down, z forward, face looking at
    the camera) give right = +x, up = -y, out = -z; the face model's own frame
    ('model': +y up, +z out) gives the identity.
    """
    if surface.meta.get("frame") == "model":
        return np.eye(3)
    return np.diag([1.0, -1.0, -1.0])


# numpy reduces along a short axis (an (n, 3) array's rows, an (n, 2) array's columns) one row at a time,
# 10-40x slower than the same sums and extrema written per column; these give the same bits.

def row_norms(x: np.ndarray) -> np.ndarray:
    """(k,) float64 Euclidean norms of the rows of `x` (k, 3): the bits of ``np.linalg.norm(x, axis=1)``."""
    return np.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1] + x[:, 2] * x[:, 2])


def rows_all(mask: np.ndarray) -> np.ndarray:
    """(k,) bool: every entry of each row of `mask` (k, 3) bool is set."""
    return mask[:, 0] & mask[:, 1] & mask[:, 2]


def column_min(x: np.ndarray) -> np.ndarray:
    """(d,) smallest entry of each column of `x` (k, d)."""
    return np.array([x[:, j].min() for j in range(x.shape[1])])


def column_max(x: np.ndarray) -> np.ndarray:
    """(d,) largest entry of each column of `x` (k, d)."""
    return np.array([x[:, j].max() for j in range(x.shape[1])])


@numba.njit(cache=True, nogil=True)
def _edge_table(faces, n):
    """Per-vertex sorted neighbour lists of a triangle list, in one O(m) pass (no global sort).

    Returns CSR rows ``ptr`` (n + 1,) and, per entry (v, x): ``nbr`` x, ``count`` the number of
    triangles holding the edge v-x, and ``outgoing`` whether some triangle runs v -> x.
    Corners of degenerate triangles (a repeated vertex) are not handled: see `_mesh_edges`.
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


def _mesh_edges(faces: np.ndarray, n_vertices: int | None = None):
    """`_edge_table` of `faces` (m, 3), or None for meshes it does not handle (degenerate triangles).

    The functions below that take ``edge_table=`` accept this (for the same faces, any n_vertices >= theirs)
    so that steps which leave the mesh unchanged can share one table instead of each rebuilding it.
    """
    faces = np.ascontiguousarray(faces, dtype=np.int64)
    if len(faces) and ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])).any():
        return None
    n = (int(faces.max()) + 1 if len(faces) else 0) if n_vertices is None else int(n_vertices)
    return _edge_table(faces, n)


def _row_of_entries(ptr: np.ndarray) -> np.ndarray:
    """(e,) int64 row index of each CSR entry."""
    return np.repeat(np.arange(len(ptr) - 1, dtype=np.int64), np.diff(ptr))


def unique_edges(faces: np.ndarray) -> np.ndarray:
    """(e, 2) int64 undirected edges (sorted pairs) of a triangle list (m, 3), in ascending order."""
    table = _mesh_edges(faces)
    if table is None:
        return _unique_edges_sorting(faces)
    ptr, nbr, _, _ = table
    row = _row_of_entries(ptr)
    upper = nbr > row
    return np.stack([row[upper], nbr[upper]], 1)


def _unique_edges_sorting(faces: np.ndarray) -> np.ndarray:
    """`unique_edges` by sorting integer keys (any triangle list, degenerate ones included)."""
    half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    lo, hi = half.min(1), half.max(1)
    base = int(hi.max()) + 1 if len(hi) else 1
    # 1-D integer keys, sorted: numpy's unique (axis=0, or hashed) is many times slower here.
    key = np.sort(lo * base + hi)
    key = key[np.r_[True, key[1:] != key[:-1]]] if len(key) else key
    return np.stack([key // base, key % base], 1)


def vertex_adjacency(faces: np.ndarray, n_vertices: int, *, edge_table=None) -> sparse.csr_matrix:
    """(n, n) symmetric 0/1 CSR matrix of mesh edges (sorted indices); `edge_table`: `_mesh_edges(faces, n)`."""
    table = _mesh_edges(faces, n_vertices) if edge_table is None else edge_table
    if table is None:
        half = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        rows, cols = np.r_[half[:, 0], half[:, 1]], np.r_[half[:, 1], half[:, 0]]
        A = sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n_vertices, n_vertices))
        A.data[:] = 1.0  # shared edges were summed
        return A
    ptr, nbr, _, _ = table
    A = sparse.csr_matrix((np.ones(len(nbr)), nbr, ptr), shape=(n_vertices, n_vertices))
    A.has_sorted_indices = True
    return A


def boundary_half_edges(faces: np.ndarray, *, edge_table=None) -> np.ndarray:
    """(b, 2) int64 directed edges (a, b) whose triangle has no neighbour across them (mesh border).

    Ordered by their undirected edge (min, max) ascending. `edge_table`: `_mesh_edges(faces)`, if known.
    """
    if len(faces) == 0:
        return np.zeros((0, 2), np.int64)
    table = _mesh_edges(faces) if edge_table is None else edge_table
    if table is None:
        return _boundary_half_edges_sorting(faces)
    ptr, nbr, count, outgoing = table
    row = _row_of_entries(ptr)
    pick = (nbr > row) & (count == 1)
    a, b, forward = row[pick], nbr[pick], outgoing[pick]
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


def boundary_loops(surface: Surface) -> list[np.ndarray]:
    """Border loops as arrays of vertex indices (unordered within a loop), longest perimeter first."""
    edges = boundary_half_edges(surface.faces)
    if len(edges) == 0:
        return []
    labels = _edge_components(edges, surface.n_vertices)
    perimeter = np.bincount(labels, weights=np.linalg.norm(
        surface.vertices[edges[:, 0]] - surface.vertices[edges[:, 1]], axis=1))
    order = np.argsort(-perimeter)
    return [np.unique(edges[labels == k].ravel()) for k in order]


def _edge_components(edges: np.ndarray, n_vertices: int) -> np.ndarray:
    """Component label of each edge in the graph the edges form."""
    graph = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_vertices, n_vertices))
    _, vertex_label = connected_components(graph, directed=False)
    lab = vertex_label[edges[:, 0]]
    present = np.zeros(int(lab.max()) + 1, bool)
    present[lab] = True
    return (np.cumsum(present) - 1)[lab]   # dense 0..k-1 labels (np.unique is slow here)


def face_components(surface: Surface, *, edge_table=None) -> tuple[int, np.ndarray]:
    """(count, (n,) int label per vertex) of the mesh's connected pieces; unused vertices get their own label."""
    return connected_components(vertex_adjacency(surface.faces, surface.n_vertices, edge_table=edge_table),
                                directed=False)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit area-weighted vertex normals (zero for unused vertices)."""
    normal = _summed_face_normals(np.ascontiguousarray(vertices, dtype=np.float64),
                                  np.ascontiguousarray(faces, dtype=np.int64))
    return normal / np.maximum(row_norms(normal), 1e-12)[:, None]


@numba.njit(cache=True, nogil=True)
def _summed_face_normals(vertices, faces):
    """(n, 3) sum of the (twice-area) normals of each vertex's triangles, added in triangle order."""
    out = np.zeros((vertices.shape[0], 3))
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        u0 = vertices[b, 0] - vertices[a, 0]
        u1 = vertices[b, 1] - vertices[a, 1]
        u2 = vertices[b, 2] - vertices[a, 2]
        w0 = vertices[c, 0] - vertices[a, 0]
        w1 = vertices[c, 1] - vertices[a, 1]
        w2 = vertices[c, 2] - vertices[a, 2]
        n0 = u1 * w2 - u2 * w1
        n1 = u2 * w0 - u0 * w2
        n2 = u0 * w1 - u1 * w0
        for v in (a, b, c):
            out[v, 0] += n0
            out[v, 1] += n1
            out[v, 2] += n2
    return out


def surface_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    """Total triangle area, mm^2."""
    return float(0.5 * np.linalg.norm(np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                                               vertices[faces[:, 2]] - vertices[faces[:, 0]]), axis=1).sum())


def triangle_angles(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(m, 3) float64 interior angles in degrees, the angle at each corner."""
    p = vertices[faces]
    angles = np.empty((len(faces), 3))
    for k in range(3):
        a, b = p[:, (k + 1) % 3] - p[:, k], p[:, (k + 2) % 3] - p[:, k]
        ab = a * b
        cos = (ab[:, 0] + ab[:, 1] + ab[:, 2]) / np.maximum(row_norms(a) * row_norms(b), 1e-300)
        angles[:, k] = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return angles


def triangle_quality(surface: Surface) -> dict:
    """Shape statistics of the triangles: obtuse %, minimum angle (min, 5th percentile, median), degrees."""
    angles = triangle_angles(surface.vertices, surface.faces)
    smallest = angles.min(1)
    edges = unique_edges(surface.faces)
    length = np.linalg.norm(surface.vertices[edges[:, 0]] - surface.vertices[edges[:, 1]], axis=1)
    return {"n_vertices": surface.n_vertices, "n_faces": surface.n_faces,
            "obtuse_percent": float(100.0 * (angles.max(1) > 90.0).mean()),
            "min_angle_deg": float(smallest.min()), "min_angle_p5_deg": float(np.percentile(smallest, 5)),
            "min_angle_median_deg": float(np.median(smallest)),
            "edge_mean_mm": float(length.mean()), "edge_cv": float(length.std() / length.mean())}


# ----------------------------------------------------------------------------- height maps

@numba.njit(cache=True, nogil=True)
def _rasterize_max(uv, h, faces, rows, cols):
    """Orthographic z-buffer keeping the largest height: (height, triangle id, barycentrics) per pixel."""
    height = np.full((rows, cols), -np.inf)
    tri = np.full((rows, cols), -1, np.int64)
    bary = np.zeros((rows, cols, 3))
    for t in range(faces.shape[0]):
        a, b, c = faces[t, 0], faces[t, 1], faces[t, 2]
        x0, y0, x1, y1, x2, y2 = uv[a, 0], uv[a, 1], uv[b, 0], uv[b, 1], uv[c, 0], uv[c, 1]
        den = (y1 - y2) * (x0 - x2) + (x2 - x1) * (y0 - y2)
        if abs(den) < 1e-12:
            continue
        c0 = max(int(np.ceil(min(x0, x1, x2))), 0)
        c1 = min(int(np.floor(max(x0, x1, x2))), cols - 1)
        r0 = max(int(np.ceil(min(y0, y1, y2))), 0)
        r1 = min(int(np.floor(max(y0, y1, y2))), rows - 1)
        for r in range(r0, r1 + 1):
            for col in range(c0, c1 + 1):
                l0 = ((y1 - y2) * (col - x2) + (x2 - x1) * (r - y2)) / den
                l1 = ((y2 - y0) * (col - x2) + (x0 - x2) * (r - y2)) / den
                l2 = 1.0 - l0 - l1
                if l0 < -1e-9 or l1 < -1e-9 or l2 < -1e-9:
                    continue
                z = l0 * h[a] + l1 * h[b] + l2 * h[c]
                if z > height[r, col]:
                    height[r, col] = z
                    tri[r, col] = t
                    bary[r, col, 0] = l0
                    bary[r, col, 1] = l1
                    bary[r, col, 2] = l2
    return height, tri, bary


@dataclass
class HeightMap:
    """A surface rasterized along the viewing direction: one height per pixel of a regular grid.

    Pixel (row, col) has its centre at view-frame coordinates
    ``u = u0 + col * pixel_mm`` (right), ``v = v0 + row * pixel_mm`` (up).

    Attributes
    ----------
    height : (R, C) float64, mm along the view frame's out axis; NaN where the surface is absent
    valid : (R, C) bool
    vertex : (R, C) int64, the surface vertex nearest each valid pixel (-1 elsewhere)
    albedo : (R, C) float32 or None
    frame : (3, 3) float64, rows right, up, out (see `view_frame`)
    u0, v0, pixel_mm : float, mm
    """

    height: np.ndarray
    valid: np.ndarray
    vertex: np.ndarray
    albedo: np.ndarray | None
    frame: np.ndarray
    u0: float
    v0: float
    pixel_mm: float

    def to_pixel(self, points: np.ndarray) -> np.ndarray:
        """3-D points (k, 3) mm -> (k, 2) float (row, col) pixel coordinates."""
        uv = np.asarray(points, dtype=np.float64).reshape(-1, 3) @ self.frame[:2].T
        return np.stack([(uv[:, 1] - self.v0) / self.pixel_mm, (uv[:, 0] - self.u0) / self.pixel_mm], 1)

    def to_points(self, rc: np.ndarray, height: np.ndarray | None = None) -> np.ndarray:
        """(k, 2) (row, col) pixel coordinates -> (k, 3) 3-D points on the map (NaN off the surface)."""
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        h = self.sample(self.height, rc) if height is None else height
        u, v = self.u0 + rc[:, 1] * self.pixel_mm, self.v0 + rc[:, 0] * self.pixel_mm
        return np.stack([u, v, h], 1) @ self.frame

    def sample(self, image: np.ndarray, rc: np.ndarray) -> np.ndarray:
        """Bilinear samples (k,) of `image` (R, C) at (row, col) positions; NaN next to invalid pixels."""
        return map_coordinates(np.asarray(image, dtype=np.float64), np.asarray(rc, dtype=np.float64).T,
                               order=1, mode="constant", cval=np.nan)


def height_map(surface: Surface, *, pixel_mm: float = 1.0, frame: np.ndarray | None = None,
               keep: np.ndarray | None = None) -> HeightMap:
    """Rasterize `surface` into a `HeightMap` (largest height wins where the surface folds over).

    Parameters
    ----------
    surface : Surface, mm
    pixel_mm : float, grid spacing in mm
    frame : (3, 3) float, optional; default `view_frame(surface)`
    keep : (n,) bool, optional; only triangles with all corners kept are drawn
    """
    frame = view_frame(surface) if frame is None else np.asarray(frame, dtype=np.float64)
    faces = surface.faces if keep is None else surface.faces[rows_all(np.asarray(keep, bool)[surface.faces])]
    if len(faces) == 0:
        raise FacescanError("nothing to rasterize: the surface has no triangles in the requested region")
    local = surface.vertices @ frame.T
    lo, hi = _used_extent(local, faces)
    lo, hi = lo - pixel_mm, hi + pixel_mm
    cols, rows = (np.ceil((hi - lo) / pixel_mm).astype(int) + 1)
    if rows * cols > 40_000_000:
        raise FacescanError(f"a {rows}x{cols} height map at {pixel_mm} mm is too large: the surface spans "
                            f"{hi - lo} mm; is it in millimetres?")
    uv_px = _to_pixels(local, lo, float(pixel_mm))
    height, tri, bary = _rasterize_max(uv_px, local[:, 2], faces, int(rows), int(cols))
    valid = tri >= 0
    height[~valid] = np.nan
    has_albedo = surface.albedo is not None
    vertex, albedo = _pixel_lookup(tri, bary, faces, np.asarray(surface.albedo if has_albedo else np.zeros(1),
                                                               dtype=np.float64), has_albedo)
    return HeightMap(height, valid, vertex, albedo if has_albedo else None, frame, float(lo[0]), float(lo[1]),
                     float(pixel_mm))


@numba.njit(cache=True, nogil=True)
def _used_extent(local, faces):
    """(2,) smallest and (2,) largest (u, v) of the vertices the triangles use (one pass, no mask)."""
    lo = np.full(2, np.inf)
    hi = np.full(2, -np.inf)
    for t in range(faces.shape[0]):
        for k in range(3):
            v = faces[t, k]
            for j in range(2):
                x = local[v, j]
                if x < lo[j]:
                    lo[j] = x
                if x > hi[j]:
                    hi[j] = x
    return lo, hi


@numba.njit(cache=True, nogil=True)
def _to_pixels(local, lo, pixel_mm):
    """(n, 2) pixel coordinates (local[:, :2] - lo) / pixel_mm."""
    out = np.empty((local.shape[0], 2))
    for i in range(local.shape[0]):
        out[i, 0] = (local[i, 0] - lo[0]) / pixel_mm
        out[i, 1] = (local[i, 1] - lo[1]) / pixel_mm
    return out


@numba.njit(cache=True, nogil=True)
def _pixel_lookup(tri, bary, faces, albedo, has_albedo):
    """Per pixel: the triangle corner with the largest barycentric weight (-1 off the surface) and,
    if `has_albedo`, the barycentric albedo (float32, NaN off the surface)."""
    rows, cols = tri.shape
    vertex = np.full((rows, cols), -1, np.int64)
    image = np.full((rows, cols) if has_albedo else (1, 1), np.nan, np.float32)
    for r in range(rows):
        for c in range(cols):
            t = tri[r, c]
            if t < 0:
                continue
            k = 0
            best = bary[r, c, 0]
            for q in range(1, 3):
                if bary[r, c, q] > best:   # the first largest, as np.argmax
                    best = bary[r, c, q]
                    k = q
            vertex[r, c] = faces[t, k]
            if has_albedo:
                total = 0.0
                for q in range(3):
                    total += bary[r, c, q] * albedo[faces[t, q]]
                image[r, c] = np.float32(total)
    return vertex, image


def sector_means(image: np.ndarray, valid: np.ndarray, radii_px: tuple, n_sectors: int = 8):
    """Mean of `image` over the valid pixels of each of `n_sectors` sectors of an annulus around every pixel.

    Returns (n_sectors, R, C) float32 means (NaN where a sector has no valid
    pixel) and (n_sectors, R, C) valid fractions.
    """
    import cv2

    r_in, r_out = radii_px
    k = int(np.ceil(r_out))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    d, angle = np.hypot(yy, xx), np.arctan2(yy, xx)
    sector = np.floor((angle + np.pi) / (2 * np.pi) * n_sectors).astype(int) % n_sectors
    values = np.where(valid, image, 0.0).astype(np.float32)
    weight = valid.astype(np.float32)
    means, fractions = [], []
    for j in range(n_sectors):
        kernel = ((d >= r_in) & (d <= r_out) & (sector == j)).astype(np.float32)
        total = cv2.filter2D(values, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        count = cv2.filter2D(weight, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore"):
            means.append(np.where(count > 0.5, total / np.maximum(count, 1e-6), np.nan))
        fractions.append(count / kernel.sum())
    return np.stack(means), np.stack(fractions)


def nose_protrusion(hm: HeightMap, *, min_sectors: int = 6, far_bar=None) -> np.ndarray:
    """(R, C) nose score (mm): how far each pixel stands out of its near and far surroundings.

    The score is the smaller of (a) the height above the highest of 8 sector
    means of a 30-42 mm ring, scaled so that NOSE_PROTRUSION_MM is the same
    bar, and (b) the height above the mean of a 12-18 mm ring times
    NOSE_PROTRUSION_MM / NOSE_SHARPNESS_MM. A nose tip passes both: it stands
    out on every side (a chin does not: the lips above are nearly as high) and
    falls off within 15 mm (a large sphere or a puffed cheek does not).
    Pixels with fewer than `min_sectors` sectors at least 30 % seen get -inf.
    `far_bar`, if given, replaces the highest sector as the far ring's bar: a
    function of the (8, R, C) sector means (-inf where unseen) giving (R, C).
    """
    means, fractions = sector_means(hm.height, hm.valid, (NOSE_RING_MM[0] / hm.pixel_mm,
                                                          NOSE_RING_MM[1] / hm.pixel_mm))
    seen = fractions >= 0.3
    means = np.where(seen, means, -np.inf)
    highest = np.max(means, axis=0) if far_bar is None else far_bar(means)
    near, near_fraction = sector_means(hm.height, hm.valid, (NOSE_NEAR_RING_MM[0] / hm.pixel_mm,
                                                             NOSE_NEAR_RING_MM[1] / hm.pixel_mm), n_sectors=1)
    sharp = (hm.height - near[0]) * (NOSE_PROTRUSION_MM / NOSE_SHARPNESS_MM)
    score = np.minimum(hm.height - highest, sharp)
    ok = hm.valid & (seen.sum(0) >= min_sectors) & (near_fraction[0] > 0.5)
    return np.where(ok & np.isfinite(score), score, -np.inf)


# ----------------------------------------------------------------------------- input checks

def check_scan(surface: Surface, *, min_points: int = MIN_POINTS, min_faces: int = MIN_FACES) -> None:
    """Raise FacescanError unless `surface` looks like a face scan in millimetres.

    Checks, in order: finite coordinates, enough vertices and triangles,
    millimetres (not metres), a face-sized extent, and a nose-like
    protrusion seen from the viewer (no face in view otherwise).
    """
    if not isinstance(surface, Surface):
        raise FacescanError(f"expected an facescan.geometry.surface.Surface, got {type(surface).__name__}")
    finite = np.isfinite(surface.vertices)
    bad = ~rows_all(finite) if not finite.all() else np.zeros(surface.n_vertices, bool)
    if bad.any():
        raise FacescanError(f"the scan has {int(bad.sum())} of {surface.n_vertices} vertices with NaN or infinite "
                            "coordinates; drop invalid points before meshing (RangeGrid.to_surface does) and re-run")
    if surface.n_vertices < min_points or surface.n_faces < min_faces:
        raise FacescanError(f"the scan has {surface.n_vertices} vertices and {surface.n_faces} triangles; a face "
                            f"needs at least {min_points} and {min_faces}: too few points (is the face in view, "
                            "lit and in focus?)")
    used = np.zeros(surface.n_vertices, bool)
    used[surface.faces.ravel()] = True
    lo, hi = np.array([np.percentile(surface.vertices[used, j], [1, 99]) for j in range(3)]).T
    extent = float((hi - lo).max())
    if METRES_EXTENT[0] <= extent <= METRES_EXTENT[1]:
        raise FacescanError(f"the scan spans only {extent:.3g} units across, as a face measured in metres would "
                            "(0.15-0.25); facescan works in millimetres: scale the vertices by 1000")
    if extent < MIN_FACE_EXTENT_MM:
        raise FacescanError(f"the scan spans {extent:.1f} mm across; a face spans 150-250 mm: no face in view "
                            "(or the wrong units)")
    hm = height_map(surface, pixel_mm=2.0)
    protrusion = nose_protrusion(hm)
    best = float(protrusion.max()) if np.isfinite(protrusion).any() else float("nan")
    if not best >= NOSE_PROTRUSION_MM:
        raise FacescanError(f"no face in view: nothing stands out of the surface like a nose (best nose score "
                            f"{best:.1f} mm; a nose scores >= {NOSE_PROTRUSION_MM:.0f}: it stands out of its 30-42 mm "
                            "surroundings on every side and falls off within 15 mm); "
                            "check that the subject faces the scanner")


# ----------------------------------------------------------------------------- cleaning steps

def remove_spikes(surface: Surface, *, min_mm: float = SPIKE_MIN_MM, sigmas: float = SPIKE_SIGMAS,
                  rounds: int = 2) -> tuple[Surface, int]:
    """Drop vertices that stand off their neighbours' mean along the normal (spikes): (surface, count).

    The residual is the umbrella vector (neighbour mean minus vertex) along the
    vertex normal; a vertex is a spike when it exceeds both `min_mm` and
    `sigmas` robust standard deviations (1.4826 MAD) of all residuals. A second
    round catches neighbours a big spike had dragged along.
    """
    surface, removed, _ = _remove_spikes(surface, min_mm=min_mm, sigmas=sigmas, rounds=rounds)
    return surface, removed


def _remove_spikes(surface: Surface, *, min_mm: float, sigmas: float, rounds: int):
    """`remove_spikes`, also giving the `_mesh_edges` table of the returned surface (None if not built)."""
    removed = 0
    for _ in range(rounds):
        table = _mesh_edges(surface.faces, surface.n_vertices)
        if table is None:  # degenerate triangles: the sparse-matrix way
            A = vertex_adjacency(surface.faces, surface.n_vertices)
            degree = np.asarray(A.sum(axis=1)).ravel()
            sums = A @ surface.vertices
        else:
            ptr, nbr, _, _ = table
            degree = np.diff(ptr).astype(np.float64)
            sums = _neighbour_sums(ptr, nbr, surface.vertices)
        has = degree > 0
        mean = sums[has] / degree[has, None]
        normal = vertex_normals(surface.vertices, surface.faces)[has]
        along = (mean - surface.vertices[has]) * normal
        residual = np.abs(along[:, 0] + along[:, 1] + along[:, 2])
        sigma = 1.4826 * np.median(np.abs(residual - np.median(residual)))
        spike = np.zeros(surface.n_vertices, bool)
        spike[np.flatnonzero(has)] = residual > max(min_mm, sigmas * sigma)
        if not spike.any():
            return surface, removed, table
        removed += int(spike.sum())
        surface = submesh(surface, ~spike)
    return surface, removed, None


@numba.njit(cache=True, nogil=True)
def _neighbour_sums(ptr, nbr, vertices):
    """(n, 3) sum of each vertex's neighbours' positions, added in ascending neighbour order from 0 (the bits of
    the 0/1 adjacency matrix product ``A @ vertices``)."""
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


def fill_holes(surface: Surface, *, max_perimeter_mm: float = MAX_HOLE_PERIMETER_MM,
               keep_open: np.ndarray | None = None, edge_table=None) -> tuple[Surface, int]:
    """Close border loops shorter than `max_perimeter_mm` with a fan around their centroid: (surface, count).

    The longest loop (the scan's outer border) is never filled, and neither is
    any larger hole (an open mouth, an eye): those are real openings; nor a
    loop through a vertex in `keep_open` (vertex indices), e.g. the lip cut.
    `edge_table`: `_mesh_edges` of the surface's faces, if the caller has it.
    """
    edges = boundary_half_edges(surface.faces, edge_table=edge_table)
    if len(edges) == 0:
        return surface, 0
    labels = _edge_components(edges, surface.n_vertices)
    length = np.linalg.norm(surface.vertices[edges[:, 0]] - surface.vertices[edges[:, 1]], axis=1)
    perimeter = np.bincount(labels, weights=length)
    fill = perimeter <= max_perimeter_mm
    fill[np.argmax(perimeter)] = False
    if keep_open is not None and len(keep_open):
        protected = np.isin(edges[:, 0], keep_open) | np.isin(edges[:, 1], keep_open)
        fill[np.unique(labels[protected])] = False
    if not fill.any():
        return surface, 0
    holes = np.flatnonzero(fill)
    new_id = np.full(len(perimeter), -1)
    new_id[holes] = surface.n_vertices + np.arange(len(holes))
    sel = fill[labels]
    e, lab = edges[sel], labels[sel]
    # Each loop vertex appears as the start of one border edge, so this is the loop's vertex mean.
    count = np.bincount(lab, minlength=len(perimeter))[holes]
    centroid = np.stack([np.bincount(lab, weights=surface.vertices[e[:, 0], k], minlength=len(perimeter))[holes]
                         for k in range(3)], 1) / count[:, None]
    # The border edge runs a->b in its triangle, so the new triangle runs b->a (same orientation).
    new_faces = np.stack([e[:, 1], e[:, 0], new_id[lab]], 1)
    albedo = surface.albedo
    if albedo is not None:
        albedo = np.r_[albedo, (np.bincount(lab, weights=albedo[e[:, 0]], minlength=len(perimeter))[holes] / count)]
    out = Surface(np.vstack([surface.vertices, centroid]), np.vstack([surface.faces, new_faces]), albedo,
                  dict(surface.meta))
    return out, int(len(holes))


def smooth(surface: Surface, *, iterations: int = 5, lam: float = 0.5, mu: float = -0.53) -> Surface:
    """Taubin lambda|mu smoothing (uniform Laplacian, border vertices fixed): removes noise without shrinking."""
    if iterations <= 0:
        return surface
    table = _mesh_edges(surface.faces, surface.n_vertices)
    out = surface.copy()
    if table is None:  # degenerate triangles: the sparse-matrix way
        A = vertex_adjacency(surface.faces, surface.n_vertices)
        degree = np.asarray(A.sum(axis=1)).ravel()
        movable = degree > 0
        movable[boundary_half_edges(surface.faces).ravel()] = False
        W = sparse.diags(np.where(degree > 0, 1.0 / np.maximum(degree, 1), 0.0)) @ A
        v = surface.vertices.copy()
        for _ in range(iterations):
            for step in (lam, mu):
                delta = W @ v - v
                v[movable] += step * delta[movable]
        out.vertices = v
        return out
    ptr, nbr, count, _ = table
    movable = np.diff(ptr) > 0
    movable[_row_of_entries(ptr)[count == 1]] = False   # border vertices (an edge with one triangle)
    out.vertices = _taubin(np.array(surface.vertices, dtype=np.float64), ptr, nbr, movable, int(iterations),
                           float(lam), float(mu))
    return out


@numba.njit(cache=True, nogil=True)
def _taubin(v, ptr, nbr, movable, iterations, lam, mu):
    """Taubin rounds in place on v (n, 3): v += step (mean of neighbours - v), Jacobi-style, movable vertices only."""
    n = v.shape[0]
    target = np.empty_like(v)
    for _ in range(iterations):
        for r in range(2):
            step = lam if r == 0 else mu
            for i in range(n):
                if not movable[i]:
                    continue
                w = 1.0 / (ptr[i + 1] - ptr[i])
                a0 = 0.0
                a1 = 0.0
                a2 = 0.0
                # Descending neighbour order: the order scipy's (diag @ A) @ v summed in before (same bits).
                for k in range(ptr[i + 1] - 1, ptr[i] - 1, -1):
                    j = nbr[k]
                    a0 += w * v[j, 0]
                    a1 += w * v[j, 1]
                    a2 += w * v[j, 2]
                target[i, 0] = v[i, 0] + step * (a0 - v[i, 0])
                target[i, 1] = v[i, 1] + step * (a1 - v[i, 1])
                target[i, 2] = v[i, 2] + step * (a2 - v[i, 2])
            for i in range(n):
                if movable[i]:
                    v[i, 0] = target[i, 0]
                    v[i, 1] = target[i, 1]
                    v[i, 2] = target[i, 2]
    return v


def keep_main_pieces(surface: Surface, *, min_fraction: float = 0.05, edge_table=None) -> tuple[Surface, int]:
    """Drop connected pieces with fewer than `min_fraction` of the largest piece's vertices: (surface, dropped).

    The same `surface` object comes back when nothing is dropped. `edge_table`: `_mesh_edges` of its faces.
    """
    out, dropped, _ = _keep_main_pieces(surface, min_fraction=min_fraction, edge_table=edge_table)
    return out, dropped


def _keep_main_pieces(surface: Surface, *, min_fraction: float, edge_table=None):
    """`keep_main_pieces`, also giving the edge table of the result when `edge_table` is given (else None).

    Whole pieces (and unused vertices) go, so every kept vertex keeps all its neighbours: the result's table
    is the kept rows of `edge_table` with the neighbours renumbered (the same arrays `_mesh_edges` gives).
    """
    n, label = face_components(surface, edge_table=edge_table)
    used = np.zeros(surface.n_vertices, bool)
    used[surface.faces.ravel()] = True
    size = np.bincount(label[used], minlength=n)
    keep_piece = size >= min_fraction * size.max()
    keep = keep_piece[label] & used
    dropped = int((size[~keep_piece] > 0).sum())
    if keep.all():
        return surface, dropped, edge_table
    table = None
    if edge_table is not None:
        ptr, nbr, count, outgoing = edge_table
        degree = np.diff(ptr)
        entries = np.repeat(keep, degree)
        renumber = np.cumsum(keep) - 1
        table = (np.r_[0, np.cumsum(degree[keep])].astype(ptr.dtype), renumber[nbr[entries]],
                 count[entries], outgoing[entries])
    return submesh(surface, keep), dropped, table


def clean(surface: Surface, *, min_points: int = MIN_POINTS, spike_min_mm: float = SPIKE_MIN_MM,
          spike_sigmas: float = SPIKE_SIGMAS, max_hole_perimeter_mm: float = MAX_HOLE_PERIMETER_MM,
          smoothing_iterations: int = 5, min_piece_fraction: float = 0.05) -> Surface:
    """Check a raw face scan and remove its artifacts: spikes, small holes, noise, loose pieces.

    Parameters
    ----------
    surface : Surface
        A scan in mm (camera frame for scans; see `view_frame`).
    min_points : int
        Fewer vertices than this is an error (too few points).
    spike_min_mm, spike_sigmas : float
        Spike thresholds (see `remove_spikes`).
    max_hole_perimeter_mm : float
        Holes with a shorter border are filled (see `fill_holes`); the mouth is never this small.
    smoothing_iterations : int
        Taubin smoothing rounds (0 = none).
    min_piece_fraction : float
        Pieces smaller than this fraction of the largest are dropped.

    Returns
    -------
    Surface
        New vertices/faces (indices change), albedo carried over, mm kept;
        ``meta['clean']`` counts what was removed and filled.

    Raises
    ------
    FacescanError
        NaN/inf coordinates, too few points, metres instead of mm, no face in view.
    """
    check_scan(surface, min_points=min_points)
    # The edge table of the de-spiked mesh serves the next steps as long as they leave the mesh as it is.
    out, spikes, table = _remove_spikes(surface, min_mm=spike_min_mm, sigmas=spike_sigmas, rounds=2)
    out, pieces, table = _keep_main_pieces(out, min_fraction=min_piece_fraction, edge_table=table)
    out, holes = fill_holes(out, max_perimeter_mm=max_hole_perimeter_mm, edge_table=table)
    out = smooth(out, iterations=smoothing_iterations)
    out.pixel = None
    out.meta = dict(surface.meta, clean={"spikes_removed": spikes, "holes_filled": holes, "pieces_dropped": pieces,
                                         "smoothing_iterations": smoothing_iterations,
                                         "n_vertices_in": surface.n_vertices, "n_vertices_out": out.n_vertices})
    return out


# ----------------------------------------------------------------------------- isotropic resampling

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


def _flip_to_delaunay(P: np.ndarray, F: np.ndarray, uv: np.ndarray, max_rounds: int = 30) -> np.ndarray:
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
    """`_flip_to_delaunay` in place on F (m, 3); returns F.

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


def _edges_cross_region(rc: np.ndarray, F: np.ndarray, region: np.ndarray, steps: int = 8) -> np.ndarray:
    """(m,) bool: some point along an edge of the triangle lies outside `region` (R, C) bool (pixel coords rc)."""
    fractions = np.linspace(0.0, 1.0, steps + 1)[1:-1]
    return _edges_cross_region_kernel(np.ascontiguousarray(rc, dtype=np.float64), np.ascontiguousarray(F, dtype=np.int64),
                                      np.ascontiguousarray(region, dtype=np.bool_), fractions)


@numba.njit(cache=True, nogil=True)
def _edges_cross_region_kernel(rc, F, region, fractions):
    """`_edges_cross_region`: the points p + s (q - p) of each edge rounded to pixels, then the centroid (the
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
    F = F[~_edges_cross_region(rc, F, blocked)]
    P = local  # view-frame coordinates while we work
    F = _orient_up(P, F)
    F = _flip_to_delaunay(P, F, P[:, :2])
    fixed = np.zeros(len(P), bool)
    fixed[:n_forced] = True
    for _ in range(relax_iterations):
        P, rc = _relax(hm, region, P, rc, F, fixed)
        F = _flip_to_delaunay(P, F, P[:, :2], max_rounds=10)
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
    table = _mesh_edges(F, n)
    if table is None:
        A = vertex_adjacency(F, n)
        border = boundary_half_edges(F).ravel()
        degree = np.asarray(A.sum(axis=1)).ravel()
        sums = A @ P
    else:  # one neighbour table gives the neighbour sums (the adjacency product's bits), degrees and border
        ptr, nbr, count, _ = table
        border = _row_of_entries(ptr)[count == 1]
        degree = np.diff(ptr).astype(np.float64)
        sums = _neighbour_sums(ptr, nbr, np.ascontiguousarray(P, dtype=np.float64))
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


MAX_EDGE_SPACINGS = 4.0  # a resampled triangle with a longer edge bridges a gap: dropped

# Poisson-disk samples relaxed on a surface are sparser than a perfect lattice of the same radius.
POISSON_DENSITY = 0.76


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
