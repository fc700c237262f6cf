"""Surfaces: the triangle mesh every acquisition path produces and every recognition stage takes.

Two data types live here, with the one conversion between them:

`RangeGrid`
    What a scanner measures: a point per camera pixel, in millimetres in the
    camera frame (OpenCV axes: x right, y down, z forward), a validity mask and
    an optional texture (grayscale, linear, 0..1). The coded-light decoder
    (`acquisition`) and the virtual range scanner (`sim`) both make one.

`Surface`
    A triangle mesh in millimetres with an optional per-vertex albedo. It is
    what `RangeGrid.to_surface` gives, what PLY files hold
    (`facescan.geometry.mesh_io`) and what `facescan.recognition.clean` starts from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numba
import numpy as np

from facescan.errors import FacescanError

# A range-grid edge longer than this many times the median edge is taken to
# bridge a depth jump (nose side, chin over neck) and is not triangulated.
DEPTH_JUMP_EDGE_FACTOR = 4.0


@dataclass
class Surface:
    """A triangle mesh in millimetres.

    Attributes
    ----------
    vertices : (n, 3) float64
        Vertex positions in mm. The frame is named in ``meta['frame']``
        ('camera' for scans, 'model' for the face model's own axes).
    faces : (m, 3) int64
        Vertex indices of each triangle, counter-clockwise seen from outside
        (for a scan: seen from the camera).
    albedo : (n,) float32 or None
        Grayscale reflectance per vertex, linear, in [0, 1].
    meta : dict
        JSON-serialisable facts about where the surface came from.
    pixel : (n, 2) int64 or None
        (row, col) of the range-grid pixel each vertex came from, for surfaces
        made by `RangeGrid.to_surface`; not stored in PLY files.
    """

    vertices: np.ndarray
    faces: np.ndarray
    albedo: np.ndarray | None = None
    meta: dict = field(default_factory=dict)
    pixel: np.ndarray | None = None

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise FacescanError(f"surface vertices must be an (n, 3) array, got shape {self.vertices.shape}")
        if self.faces.size == 0:
            self.faces = self.faces.reshape(0, 3)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise FacescanError(f"surface faces must be an (m, 3) array of vertex indices, got shape {self.faces.shape}")
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise FacescanError(
                f"surface faces index vertices 0..{len(self.vertices) - 1} but hold indices "
                f"{self.faces.min()}..{self.faces.max()}: the face list does not belong to these vertices"
            )
        if self.albedo is not None:
            self.albedo = np.ascontiguousarray(self.albedo, dtype=np.float32).reshape(-1)
            if len(self.albedo) != len(self.vertices):
                raise FacescanError(
                    f"surface albedo has {len(self.albedo)} values for {len(self.vertices)} vertices"
                )
        if self.pixel is not None:
            self.pixel = np.asarray(self.pixel, dtype=np.int64).reshape(-1, 2)
            if len(self.pixel) != len(self.vertices):
                raise FacescanError(f"surface pixel map has {len(self.pixel)} rows for {len(self.vertices)} vertices")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_faces(self) -> int:
        return len(self.faces)

    def copy(self) -> "Surface":
        return Surface(self.vertices.copy(), self.faces.copy(),
                       None if self.albedo is None else self.albedo.copy(), json.loads(json.dumps(self.meta)),
                       None if self.pixel is None else self.pixel.copy())

    def submesh(self, keep: np.ndarray) -> "Surface":
        """The surface restricted to vertices where `keep` (n,) bool is True; faces need all three kept."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (self.n_vertices,):
            raise FacescanError(f"submesh mask must have one entry per vertex ({self.n_vertices}), got {keep.shape}")
        new_index = np.full(self.n_vertices, -1, dtype=np.int64)
        new_index[keep] = np.arange(int(keep.sum()))
        faces = new_index[self.faces]
        # The row test per column: numpy's all(axis=1) on (m, 3) is ~5x slower (same mask).
        faces = faces[(faces[:, 0] >= 0) & (faces[:, 1] >= 0) & (faces[:, 2] >= 0)]
        albedo = None if self.albedo is None else self.albedo[keep]
        pixel = None if self.pixel is None else self.pixel[keep]
        return Surface(self.vertices[keep], faces, albedo, dict(self.meta), pixel)


@dataclass
class RangeGrid:
    """A range image: one 3-D point per camera pixel.

    Attributes
    ----------
    points : (H, W, 3) float64
        Point seen by each pixel, mm, camera frame (x right, y down, z forward);
        NaN where `valid` is False.
    valid : (H, W) bool
        Pixels with a measurement.
    texture : (H, W) float32 or None
        Grayscale intensity per pixel, linear, in [0, 1].
    meta : dict
        JSON-serialisable facts (resolution, source, defect model, ...).
    """

    points: np.ndarray
    valid: np.ndarray
    texture: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float64)
        self.valid = np.asarray(self.valid, dtype=bool)
        if self.points.ndim != 3 or self.points.shape[2] != 3:
            raise FacescanError(f"range grid points must be (H, W, 3), got shape {self.points.shape}")
        if self.valid.shape != self.points.shape[:2]:
            raise FacescanError(f"range grid mask has shape {self.valid.shape}, points {self.points.shape[:2]}")
        if self.texture is not None:
            self.texture = np.asarray(self.texture, dtype=np.float32)
            if self.texture.shape != self.valid.shape:
                raise FacescanError(f"range grid texture has shape {self.texture.shape}, mask {self.valid.shape}")
        # A pixel is valid only if its point is finite: NaNs never leak into a mesh.
        p = self.points
        self.valid = self.valid & np.isfinite(p[..., 0] + p[..., 1] + p[..., 2])  # one pass; NaN/inf propagate

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean()) if self.valid.size else 0.0

    def to_surface(self, *, max_edge_mm: float | None = None) -> Surface:
        """Triangulate valid neighbouring pixels into a mesh, dropping edges across depth jumps.

        Each 2x2 pixel cell gives up to two triangles (split along the shorter
        diagonal). A triangle is kept when its three pixels are valid and none
        of its edges is longer than `max_edge_mm` (default: DEPTH_JUMP_EDGE_FACTOR
        times the median horizontal edge). Unused vertices are dropped; the
        surface's `pixel` holds the (row, col) of every vertex.
        """
        H, W = self.valid.shape
        if int(self.valid.sum()) < 3:
            raise FacescanError(
                f"range grid has {int(self.valid.sum())} valid pixels of {H * W}: nothing to triangulate "
                "(is anything in front of the scanner, and is it lit?)"
            )
        points = np.ascontiguousarray(self.points)
        if max_edge_mm is None:
            horizontal = np.linalg.norm(points[:, 1:] - points[:, :-1], axis=-1)[self.valid[:, 1:] & self.valid[:, :-1]]
            if horizontal.size == 0:
                raise FacescanError("range grid has no two horizontally adjacent valid pixels: nothing to triangulate")
            max_edge_mm = DEPTH_JUMP_EDGE_FACTOR * float(np.median(horizontal))
        faces = _grid_triangles(points, np.ascontiguousarray(self.valid), float(max_edge_mm))
        used = np.zeros(H * W, dtype=bool)
        used[faces.ravel()] = True
        new_index = np.full(H * W, -1, dtype=np.int64)
        new_index[used] = np.arange(int(used.sum()))
        rows, cols = np.divmod(np.flatnonzero(used), W)
        albedo = None if self.texture is None else self.texture.ravel()[used]
        meta = dict(self.meta, frame=self.meta.get("frame", "camera"), units="mm",
                    grid_shape=[H, W], max_edge_mm=float(max_edge_mm))
        p = self.points.reshape(-1, 3)
        return Surface(p[used], new_index[faces], albedo, meta, pixel=np.stack([rows, cols], 1))


@numba.njit(cache=True, nogil=True)
def _grid_triangles(points, valid, max_edge):
    """(m, 3) int64 triangles of a range grid: per 2x2 cell (a b / c d), up to two, split on the shorter diagonal.

    A triangle needs its three pixels valid and every edge <= `max_edge`. Image
    rows grow downward, so (a, c, d) is counter-clockwise seen from the camera.
    """
    H, W = valid.shape
    out = np.empty((2 * (H - 1) * (W - 1), 3), np.int64)
    n = 0
    for r in range(H - 1):
        for col in range(W - 1):
            a, b, c, d = r * W + col, r * W + col + 1, (r + 1) * W + col, (r + 1) * W + col + 1
            va, vb, vc, vd = valid[r, col], valid[r, col + 1], valid[r + 1, col], valid[r + 1, col + 1]
            if va + vb + vc + vd < 3:
                continue
            pa, pb, pc, pd = points[r, col], points[r, col + 1], points[r + 1, col], points[r + 1, col + 1]
            ad = np.sqrt(((pa - pd) ** 2).sum()) if va and vd else np.inf
            bc = np.sqrt(((pb - pc) ** 2).sum()) if vb and vc else np.inf
            if ad <= bc:
                candidates = ((a, c, d, va and vc and vd), (a, d, b, va and vd and vb))
            else:
                candidates = ((a, c, b, va and vc and vb), (b, c, d, vb and vc and vd))
            for i, j, k, ok in candidates:
                if not ok:
                    continue
                pi, pj, pk = points[i // W, i % W], points[j // W, j % W], points[k // W, k % W]
                if (np.sqrt(((pi - pj) ** 2).sum()) <= max_edge and np.sqrt(((pj - pk) ** 2).sum()) <= max_edge
                        and np.sqrt(((pk - pi) ** 2).sum()) <= max_edge):
                    out[n, 0], out[n, 1], out[n, 2] = i, j, k
                    n += 1
    return out[:n]
