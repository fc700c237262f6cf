"""Scan cleaning: input checks, spike removal, hole filling, smoothing and loose-piece removal of a face scan.

The first stage of canonization (paper Sec. III-A, "standard processing for
scanning artifact removal"). `clean` takes a raw scan `Surface` (mm, camera
frame), checks that it is a face in millimetres (`check_scan`) and returns a
cleaned `Surface` on the same scale: spikes removed, small holes filled (the
open mouth stays open), Taubin-smoothed, loose pieces dropped.
"""

from __future__ import annotations

import numba
import numpy as np
from scipy import sparse

from facescan.errors import FacescanError
from facescan.geometry.heightmap import height_map
from facescan.geometry.measures import vertex_normals
from facescan.geometry.rowwise import rows_all
from facescan.geometry.surface import Surface
from facescan.geometry.topology import (EdgeTable, boundary_half_edges, build_edge_table, edge_components,
                                        face_components, neighbour_sums, restrict_edge_table, vertex_adjacency)
from facescan.recognition.nose import NOSE_PROTRUSION_MM, nose_protrusion

MIN_POINTS = 1000              # fewer vertices than this cannot hold a face at scan resolution
MIN_FACES = 1000
MIN_FACE_EXTENT_MM = 80.0      # a face (forehead to chin, cheek to cheek) is 150-250 mm across
METRES_EXTENT = (0.04, 1.5)    # a face measured in metres spans 0.15-0.25 "units"
SPIKE_MIN_MM = 1.0             # never call a vertex a spike for less than this off its neighbours
SPIKE_SIGMAS = 6.0             # ... or for less than this many robust sigmas of the umbrella residual
MAX_HOLE_PERIMETER_MM = 20.0   # holes up to ~6 mm across are filled; the open mouth (>= 60 mm) stays open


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
    """`remove_spikes`, also giving the `EdgeTable` of the returned surface (None if not built)."""
    removed = 0
    for _ in range(rounds):
        table = build_edge_table(surface.faces, surface.n_vertices)
        if table is None:  # degenerate triangles: the sparse-matrix way
            A = vertex_adjacency(surface.faces, surface.n_vertices)
            degree = np.asarray(A.sum(axis=1)).ravel()
            sums = A @ surface.vertices
        else:
            degree = np.diff(table.ptr).astype(np.float64)
            sums = neighbour_sums(table, surface.vertices)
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
        surface = surface.submesh(~spike)
    return surface, removed, None


def fill_holes(surface: Surface, *, max_perimeter_mm: float = MAX_HOLE_PERIMETER_MM,
               keep_open: np.ndarray | None = None, edge_table: EdgeTable | None = None) -> tuple[Surface, int]:
    """Close border loops shorter than `max_perimeter_mm` with a fan around their centroid: (surface, count).

    The longest loop (the scan's outer border) is never filled, and neither is
    any larger hole (an open mouth, an eye): those are real openings; nor a
    loop through a vertex in `keep_open` (vertex indices), e.g. the lip cut.
    `edge_table`: `build_edge_table` of the surface's faces, if the caller has it.
    """
    edges = boundary_half_edges(surface.faces, edge_table=edge_table)
    if len(edges) == 0:
        return surface, 0
    labels = edge_components(edges, surface.n_vertices)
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
    table = build_edge_table(surface.faces, surface.n_vertices)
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
    movable = np.diff(table.ptr) > 0
    movable[table.border_vertices()] = False   # border vertices (an edge with one triangle)
    out.vertices = _taubin(np.array(surface.vertices, dtype=np.float64), table.ptr, table.nbr, movable,
                           int(iterations), float(lam), float(mu))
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


def keep_main_pieces(surface: Surface, *, min_fraction: float = 0.05,
                     edge_table: EdgeTable | None = None) -> tuple[Surface, int]:
    """Drop connected pieces with fewer than `min_fraction` of the largest piece's vertices: (surface, dropped).

    The same `surface` object comes back when nothing is dropped. `edge_table`: `build_edge_table` of its faces.
    """
    out, dropped, _ = _keep_main_pieces(surface, min_fraction=min_fraction, edge_table=edge_table)
    return out, dropped


def _keep_main_pieces(surface: Surface, *, min_fraction: float, edge_table=None):
    """`keep_main_pieces`, also giving the edge table of the result when `edge_table` is given (else None).

    Whole pieces (and unused vertices) go, so every kept vertex keeps all its neighbours: the result's table
    is `restrict_edge_table` of `edge_table`.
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
    table = None if edge_table is None else restrict_edge_table(edge_table, keep)
    return surface.submesh(keep), dropped, table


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
