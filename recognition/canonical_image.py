"""Spherical canonical images: the face albedo warped onto S^2 through an S^2 canonical form (paper Sec. V).

The S^2 embedding places each surface point on the sphere |x| = R with the nose tip at the north
pole. The image at a grid node is the albedo linearly interpolated over the embedded triangle
that contains the node, with barycentric coordinates of the node's central projection onto the
triangle's plane (exact linear interpolation on a flat triangle, the natural choice for small
spherical triangles). Rasterization is vectorized: a KD-tree over triangle centroids proposes the
`candidates` nearest triangles of each node, and the first whose three barycentric coordinates
are all >= -1e-9 wins; nodes no triangle covers are outside the face.

Outside the face the image is ``fill``: 'zero' (default: the support shape then belongs to the
signature, as in the paper's images) or 'mean' (the mean albedo inside, which removes the step
at the face border and so the ringing it causes in the harmonics).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facescan.errors import FacescanError
from facescan.recognition.harmonics import SphereGrid

FILLS = ("zero", "mean")


def _rotation_to_north(direction: np.ndarray) -> np.ndarray:
    """Proper rotation (3, 3) taking unit `direction` to +z (shortest arc)."""
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(direction, z)
    c = float(direction @ z)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def triangle_duals(triangles: np.ndarray) -> np.ndarray:
    """Per-triangle (m, 3, 3) cross products (b x c, c x a, a x b) used by `sphere_barycentric`."""
    a, b, c = triangles[:, 0], triangles[:, 1], triangles[:, 2]
    return np.stack([np.cross(b, c), np.cross(c, a), np.cross(a, b)], axis=1)


def sphere_barycentric(directions: np.ndarray, duals: np.ndarray) -> np.ndarray:
    """Barycentric coordinates (q, 3) of the central projections of unit vectors (q, 3) onto triangles.

    `duals` (q, 3, 3) are the triangles' `triangle_duals`: for u = w0 a + w1 b + w2 c (up to scale)
    the weights are the triple products det(u, b, c), det(u, c, a), det(u, a, b), normalized to sum 1.
    """
    w = np.einsum("qk,qik->qi", directions, duals)
    total = w.sum(1, keepdims=True)
    return np.divide(w, total, out=np.full_like(w, -1.0), where=np.abs(total) > 1e-300)


def rasterize_on_sphere(vertices: np.ndarray, faces: np.ndarray, values: np.ndarray, directions: np.ndarray,
                        *, candidates: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Linear interpolation of per-vertex values over spherical triangles at query directions.

    Parameters
    ----------
    vertices : (n, 3) float64, unit vectors (the S^2 form divided by its radius)
    faces : (m, 3) int64
    values : (n,) float64
    directions : (q, 3) float64, unit vectors of the query nodes
    candidates : int, nearest triangles (by centroid) tested per node

    Returns
    -------
    image : (q,) float64 (0 where outside)
    inside : (q,) bool
    """
    tri = vertices[faces]                                   # (m, 3, 3)
    duals = triangle_duals(tri)
    centroids = tri.mean(1)
    centroids /= np.linalg.norm(centroids, axis=1, keepdims=True)
    # a node farther from every centroid than the largest centroid-vertex chord is outside
    reach = np.linalg.norm(tri - centroids[:, None, :], axis=2).max()
    k = min(candidates, len(faces))
    dist, cand = cKDTree(centroids).query(directions, k=k, distance_upper_bound=reach * 1.01)
    dist, cand = dist.reshape(len(directions), k), cand.reshape(len(directions), k)
    image = np.zeros(len(directions))
    inside = np.zeros(len(directions), dtype=bool)
    for j in range(k):  # k short vectorized passes, nearest candidates first
        todo = np.flatnonzero(~inside & np.isfinite(dist[:, j]))
        if not todo.size:
            continue
        t = cand[todo, j]
        w = sphere_barycentric(directions[todo], duals[t])
        hit = (w >= -1e-9).all(1) & (np.einsum("qk,qk->q", directions[todo], centroids[t]) > 0)
        rows = todo[hit]
        image[rows] = (w[hit] * values[faces[t[hit]]]).sum(1)
        inside[rows] = True
    return image, inside


def canonical_image(form, grid: SphereGrid, *, fill: str = "zero", values: np.ndarray | None = None,
                    candidates: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """The spherical canonical image of an S^2 canonical form on a grid.

    Parameters
    ----------
    form : CanonicalForm with space 's2' (points (n, 3) on |x| = R, nose tip at the north pole)
        and albedo (n,), unless `values` is given.
    grid : SphereGrid (see `facescan.recognition.harmonics.sh_transform(...).grid`)
    fill : {'zero', 'mean'}, value outside the face
    values : (n,) float64, optional; per-point values to warp instead of the albedo

    Returns
    -------
    image : (nlat, nlon) float64
    inside : (nlat, nlon) bool, nodes covered by the face
    """
    if form.space != "s2":
        raise FacescanError(f"canonical images need an S^2 canonical form, got space {form.space!r}; "
                            "canonize with space='s2'")
    if fill not in FILLS:
        raise FacescanError(f"unknown fill {fill!r}; expected one of {FILLS}")
    if values is None:
        if form.albedo is None:
            raise FacescanError("the form has no albedo to warp: canonize a textured scan, or pass values=")
        values = form.albedo
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.shape != (form.n_points,):
        raise FacescanError(f"values must be ({form.n_points},), got {values.shape}")
    if not np.isfinite(values).all():
        raise FacescanError("texture values to warp contain NaN or infinity")
    unit = form.points / np.linalg.norm(form.points, axis=1, keepdims=True)
    nose = form.landmarks.get("nose_tip")
    if nose is not None:
        # the embedding anchors the nose at the pole; re-anchor exactly in case it drifted numerically
        unit = unit @ _rotation_to_north(unit[nose]).T
    # only rings that can meet the face are rasterized (the face is a cap around the pole)
    reach = np.arccos(np.clip(unit[:, 2].min(), -1.0, 1.0))
    rows = np.flatnonzero(grid.theta <= reach + 1e-6)
    image = np.zeros(grid.shape)
    inside = np.zeros(grid.shape, dtype=bool)
    if rows.size:
        directions = grid.directions()[rows].reshape(-1, 3)
        part, part_inside = rasterize_on_sphere(unit, form.faces, values, directions, candidates=candidates)
        image[rows] = part.reshape(len(rows), -1)
        inside[rows] = part_inside.reshape(len(rows), -1)
    if fill == "mean" and inside.any():
        image[~inside] = image[inside].mean()
    return image, inside
