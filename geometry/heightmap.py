"""Height maps: a surface seen from a viewer, rasterized into one height per pixel of a regular grid.

What a frontal scanner gives is a height field seen from the viewer: `height_map`
rasterizes such a surface orthographically along a "view frame" (rows right, up
and out-of-the-face; `view_frame` gives the scan's) into a `HeightMap` of heights,
validity, the nearest vertex and the albedo per pixel. The landmark search, the
face mask and the isotropic remeshing all work on such maps; `rasterize_max` is
the z-buffer behind them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy import ndimage
from scipy.ndimage import map_coordinates

from facescan.errors import FacescanError
from facescan.geometry.rowwise import rows_all
from facescan.geometry.surface import Surface


def view_frame(surface: Surface) -> np.ndarray:
    """(3, 3) float64 rotation whose rows are the view frame's right, up and out-of-the-face axes.

    Camera-frame scans (OpenCV: x right, y down, z forward, face looking at
    the camera) give right = +x, up = -y, out = -z; the face model's own frame
    ('model': +y up, +z out) gives the identity.
    """
    if surface.meta.get("frame") == "model":
        return np.eye(3)
    return np.diag([1.0, -1.0, -1.0])


def fill_enclosed(mask: np.ndarray) -> np.ndarray:
    """(R, C) bool: `mask` with its holes filled (``ndimage.binary_fill_holes``, the same pixels).

    A hole is a 4-connected piece of the complement that does not reach the image border; labelling the
    complement once finds them, where binary_fill_holes dilates from the border pixel by pixel (5-10x slower).
    """
    labels, n = ndimage.label(~mask)
    if n == 0:
        return mask.copy()
    outside = np.zeros(n + 1, bool)
    for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
        outside[edge] = True
    outside[0] = False   # label 0: the mask itself
    return ~outside[labels]


@numba.njit(cache=True, nogil=True)
def rasterize_max(uv, h, faces, rows, cols):
    """Orthographic z-buffer keeping the largest height: (height, triangle id, barycentrics) per pixel.

    `uv` (n, 2) float64 vertex positions in pixels (column, row), `h` (n,) heights, `faces` (m, 3) int64, on a
    `rows` x `cols` grid: (R, C) float64 heights (-inf off the surface), (R, C) int64 triangle ids (-1 off the
    surface), (R, C, 3) float64 barycentric weights of the triangle's corners.
    """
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

    def nearest_vertices(self, surface: Surface, points: np.ndarray) -> np.ndarray:
        """(k,) indices of the vertices of `surface` (the surface this map was made of) nearest `points` (k, 3) mm.

        Looked up through the vertex image: of the vertices seen within 4 pixels of a point's pixel, the
        nearest (the first in row-major pixel order among equals); all vertices when none is seen there.
        """
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        rc = np.rint(self.to_pixel(points)).astype(np.int64)
        return _nearest_in_windows(self.vertex, surface.vertices, points, rc, 4)

    def nearest_valid_height(self, rc: np.ndarray) -> np.ndarray:
        """(k,) height of the valid pixel nearest each (row, col) of `rc` (k, 2).

        The distance transform runs on a window around the queries (grown until every nearest valid pixel lies
        well inside it, at worst the whole map): the same nearest pixels as on the whole map, ties included (the
        transform's choice among equally near pixels depends only on their relative positions), for a tenth of
        the time.
        """
        R, C = self.valid.shape
        r = np.clip(np.rint(rc[:, 0]).astype(int), 0, R - 1)
        c = np.clip(np.rint(rc[:, 1]).astype(int), 0, C - 1)
        margin = 16
        while True:
            r0, r1 = max(int(r.min()) - margin, 0), min(int(r.max()) + margin + 1, R)
            c0, c1 = max(int(c.min()) - margin, 0), min(int(c.max()) + margin + 1, C)
            whole = r0 == 0 and c0 == 0 and r1 == R and c1 == C
            missing = ~self.valid[r0:r1, c0:c1]
            if not missing.all() or whole:
                dist, (ri, ci) = ndimage.distance_transform_edt(missing, return_indices=True)
                if whole or (dist[r - r0, c - c0] <= margin - 2).all():
                    return self.height[ri[r - r0, c - c0] + r0, ci[r - r0, c - c0] + c0]
            margin *= 2

    def field_image(self, mesh: Surface, values: np.ndarray) -> np.ndarray:
        """(R, C) float64: a per-vertex field `values` (n,) of a mesh lying on the map, interpolated into the map's
        pixels (barycentric, on the mesh's own rasterization); NaN off the mesh and on triangles with a
        non-finite corner value."""
        local = mesh.vertices @ self.frame.T
        uv = np.stack([(local[:, 0] - self.u0) / self.pixel_mm, (local[:, 1] - self.v0) / self.pixel_mm], 1)
        finite = np.isfinite(values)
        faces = mesh.faces[finite[mesh.faces].all(1)]
        _, tri, bary = rasterize_max(uv, local[:, 2], faces, self.valid.shape[0], self.valid.shape[1])
        return _interpolate_corners(tri, bary, faces, np.where(finite, values, 0.0))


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
    height, tri, bary = rasterize_max(uv_px, local[:, 2], faces, int(rows), int(cols))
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


@numba.njit(cache=True, nogil=True)
def _interpolate_corners(tri, bary, faces, values):
    """(R, C) sum over the corners of each pixel's triangle of barycentric weight x corner value (NaN off the
    mesh), added in the order ``np.einsum('rck,rck->rc')`` adds three terms: (first + third) + second."""
    R, C = tri.shape
    image = np.full((R, C), np.nan)
    for r in range(R):
        for c in range(C):
            t = tri[r, c]
            if t >= 0:
                image[r, c] = ((bary[r, c, 0] * values[faces[t, 0]] + bary[r, c, 2] * values[faces[t, 2]])
                               + bary[r, c, 1] * values[faces[t, 1]])
    return image


@numba.njit(cache=True, nogil=True)
def _nearest_in_windows(vertex_image, vertices, points, rc, half):
    """Per point: of the vertices seen in the (2 half + 1)^2 pixels around its pixel `rc`, the nearest
    (first in row-major pixel order among equals); all vertices if the window sees none."""
    R, C = vertex_image.shape
    out = np.empty(len(points), np.int64)
    for k in range(len(points)):
        r, c = rc[k, 0], rc[k, 1]
        best, best_d = -1, np.inf
        for rr in range(max(r - half, 0), min(r + half + 1, R)):
            for cc in range(max(c - half, 0), min(c + half + 1, C)):
                v = vertex_image[rr, cc]
                if v < 0:
                    continue
                d = _distance(vertices, v, points, k)
                if best < 0 or d < best_d:
                    best, best_d = v, d
        if best < 0:
            for v in range(len(vertices)):
                d = _distance(vertices, v, points, k)
                if best < 0 or d < best_d:
                    best, best_d = v, d
        out[k] = best
    return out


@numba.njit(cache=True, nogil=True)
def _distance(vertices, v, points, k):
    d0 = vertices[v, 0] - points[k, 0]
    d1 = vertices[v, 1] - points[k, 1]
    d2 = vertices[v, 2] - points[k, 2]
    return np.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
