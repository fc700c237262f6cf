"""Mesh measures: vertex normals, surface area, triangle angles and triangle-shape statistics.

`vertex_normals` is the one vertex-normal routine of the package (cleaning,
remeshing, ICP, the virtual range scanner): one compiled pass over the
triangles, each adding its normal to its three corners in triangle order.
"""

from __future__ import annotations

import numba
import numpy as np

from facescan.geometry.rowwise import row_norms
from facescan.geometry.surface import Surface
from facescan.geometry.topology import unique_edges


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) float64 unit area-weighted vertex normals of a mesh (n, 3) mm, (m, 3) triangles; zero for vertices
    in no triangle (they never pull in point-to-plane ICP).

    Counter-clockwise triangles (seen from outside) give outward normals.
    """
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
