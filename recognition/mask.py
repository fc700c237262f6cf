"""The geodesic face mask with the lip cut (paper Sec. III-A, Fig. 4): crop, resample and make the mouth a hole.

`crop_face(surface, landmarks)` does, on a height map of the cleaned scan:

1. Lip cut first. The mouth region (inside the inner lip contour, dilated by
   half of `cut_width_mm`) is removed, so a closed mouth becomes a thin slit
   hole and an open mouth stays a hole: both have the same topology, and no
   geodesic crosses the mouth. Doing this *before* measuring the mask is what
   keeps the mask from drifting with expression: geodesic distances on the
   cut surface go around the mouth whether it is open or closed, so the chin
   is measured the same way in both.
2. The mask, measured once on a mesh of fixed spacing (`MASK_SPACING_MM`,
   whatever `n_points` is): geodesic distance (heat method, potpourri3d) to
   the nearer of nose tip and sellion <= `radius_mm`, or to the lip cut's
   border <= `lip_radius_mm` (union, as in the paper). Its area sets the
   final spacing for `n_points`; its zero level, interpolated into the
   height map's pixels, is the crop's fixed boundary.
3. The final isotropic resampling (`facescan.geometry.remesh.resample`) inside that
   boundary: the resampled mesh is the crop (no second threshold on a
   re-triangulated mesh, which moved the border with the resampling).
   Nose tip and sellion are forced vertices 0 and 1.
4. Topology: small enclosed holes of the height map (eyes, nostrils,
   dropouts) are filled before resampling, bow-tie vertices and small loops
   left by the crop are removed/closed, so the crop is one connected piece
   with exactly two border loops (outer + mouth), Euler characteristic 0, for
   open and closed mouths alike (`check_connected` raises otherwise).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import cv2
import numba
import numpy as np
import potpourri3d as pp3d

from facescan.errors import FacescanError
from facescan.geometry.heightmap import HeightMap, fill_enclosed, height_map
from facescan.geometry.measures import surface_area, triangle_angles, triangle_quality
from facescan.geometry.remesh import POISSON_DENSITY, resample, spacing_for
from facescan.geometry.surface import Surface
from facescan.geometry.topology import boundary_half_edges, boundary_loops, euler_characteristic, face_components
from facescan.recognition.clean import fill_holes
from facescan.recognition.landmarks import Landmarks

RADIUS_MM = 85.0        # geodesic radius around nose tip and sellion (inside cheeks and forehead)
LIP_RADIUS_MM = 30.0    # the paper's lip mask radius
CUT_WIDTH_MM = 2.5      # width of the band removed along a closed mouth's slit
PIXEL_MM = 0.5
MASK_SPACING_MM = 2.5   # spacing of the mesh the geodesic mask is measured on (fixed: the border must not follow n_points)
MAX_FILL_AREA_MM2 = 900.0   # enclosed holes up to this size (an eye's dropout) are filled in the crop
SMALL_LOOP_MM = 150.0       # border loops of the crop shorter than this, other than the mouth, are closed
SLIVER_DEG = 12.0            # border triangles with a smaller angle are trimmed from the crop
SPECK_FRACTION = 0.02   # loose bits of the crop smaller than this (of the vertices) are dropped, larger is an error
MIN_AREA_KEPT = 0.98    # a crop keeping less of the scan's surface inside its mask says so (meta 'area_note')


@dataclass
class FaceCrop:
    """The cropped, resampled face with its lip cut.

    Attributes
    ----------
    surface : Surface, mm, the scan's frame; about n_points vertices
    landmarks : dict name -> vertex index into `surface`: nose_tip (0), sellion (1),
        upper_lip, lower_lip (on the cut border near the midline), mouth_left, mouth_right
    lip_cut : (k,) int64, vertices on the mouth hole's border
    meta : dict, radii (mm), area (mm^2), spacing, triangle quality, loop counts
    """

    surface: Surface
    landmarks: dict
    lip_cut: np.ndarray
    meta: dict = field(default_factory=dict)


def within_reach(points: np.ndarray, centres: np.ndarray, radius_mm: float) -> np.ndarray:
    """(n,) bool: each of `points` (n, 3) mm lies within `radius_mm` of one of `centres` (k, 3) mm.

    One pass over the points, with the distance a k-d tree query gives (square root of the summed squared
    differences, so the same answer bit for bit): a k-d tree query costs ~0.4 us a point whatever the tree,
    and querying every vertex of a 50 k-vertex scan took 20-30 ms of the crop.
    """
    return _within_reach(np.ascontiguousarray(points, dtype=np.float64),
                         np.ascontiguousarray(np.reshape(centres, (-1, 3)), dtype=np.float64), float(radius_mm))


@numba.njit(cache=True, nogil=True)
def _within_reach(points, centres, radius):
    n = points.shape[0]
    inside = np.zeros(n, np.bool_)
    loose = radius * radius * (1.0 + 1e-9)   # no square root for points clearly out of reach
    for i in range(n):
        for j in range(centres.shape[0]):
            d0 = points[i, 0] - centres[j, 0]
            d1 = points[i, 1] - centres[j, 1]
            d2 = points[i, 2] - centres[j, 2]
            s = d0 * d0 + d1 * d1 + d2 * d2
            if s <= loose and np.sqrt(s) <= radius:
                inside[i] = True
                break
    return inside


def mouth_region(hm: HeightMap, landmarks: Landmarks, cut_width_mm: float) -> np.ndarray:
    """(R, C) bool pixels of the mouth: inside the inner lip contour, dilated by half the cut width."""
    contour = landmarks.positions["lip_contour"]
    rc = hm.to_pixel(contour)
    poly = np.round(rc[:, ::-1] * 4).astype(np.int32)  # cv2 wants (x=col, y=row); 2 bits of sub-pixel
    region = np.zeros(hm.valid.shape, np.uint8)
    cv2.fillPoly(region, [poly], 1, lineType=cv2.LINE_8, shift=2)
    thickness = max(int(round(cut_width_mm / hm.pixel_mm)), 1)
    cv2.polylines(region, [poly], True, 1, thickness=thickness, lineType=cv2.LINE_8, shift=2)
    return region.astype(bool)


def fill_interior_holes(hm: HeightMap, *, keep_open: np.ndarray, max_area_mm2: float = MAX_FILL_AREA_MM2) -> int:
    """Fill holes of the height map (eyes, nostrils, dropouts) in place, except those touching `keep_open`.

    Only holes enclosed by the surface and smaller than `max_area_mm2` are
    filled, by inpainting the heights (and albedo): the crop then has one
    outer border and the mouth hole whatever the eyes and nostrils returned,
    which keeps its topology the same from scan to scan. Returns the count.
    """
    from scipy import ndimage

    holes = fill_enclosed(hm.valid) & ~hm.valid
    labels, n = ndimage.label(holes)
    if n == 0:
        return 0
    area = np.bincount(labels.ravel(), minlength=n + 1) * hm.pixel_mm ** 2
    near_mouth = np.unique(labels[cv2.dilate(keep_open.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0])
    fill = (area <= max_area_mm2)
    fill[0] = False
    fill[near_mouth] = False
    target = fill[labels]
    if not target.any():
        return 0
    base = float(np.nanmin(hm.height))
    # Inpaint relative heights in float32 (cv2.inpaint works on 1-channel float images).
    h = np.where(hm.valid, hm.height - base, 0.0).astype(np.float32)
    h = cv2.inpaint(h, target.astype(np.uint8), 3, cv2.INPAINT_TELEA)
    hm.height[target] = h[target] + base
    if hm.albedo is not None:
        a = np.where(hm.valid, hm.albedo, 0.0).astype(np.float32)
        hm.albedo[target] = cv2.inpaint(a, target.astype(np.uint8), 3, cv2.INPAINT_TELEA)[target]
    hm.valid[target] = True
    return int(fill.sum())


def _geodesic_margin(surface: Surface, n_forced: int, lip_vertices: np.ndarray, radius: float,
                     lip_radius: float) -> tuple[np.ndarray, dict]:
    """Per-vertex signed margin (mm, >= 0 inside the mask) and the distance fields.

    Vertex 0 is the nose tip, 1 the sellion; vertices off the nose's
    connected piece get -inf.
    """
    n = surface.n_vertices
    _, label = face_components(surface)
    piece = label == label[0]
    sub = surface.submesh(piece)
    index = np.full(n, -1)
    index[piece] = np.arange(int(piece.sum()))
    solver = pp3d.MeshHeatMethodDistanceSolver(sub.vertices, sub.faces)
    d_nose = np.full(n, np.inf)
    d_sellion = np.full(n, np.inf)
    d_lip = np.full(n, np.inf)
    d_nose[piece] = solver.compute_distance(0)
    if piece[1]:
        d_sellion[piece] = solver.compute_distance(int(index[1]))
    lips = index[lip_vertices]
    lips = lips[lips >= 0]
    if lips.size:
        d_lip[piece] = solver.compute_distance_multisource(lips.tolist())
    margin = np.maximum(radius - np.minimum(d_nose, d_sellion), lip_radius - d_lip)
    return margin, {"nose": d_nose, "sellion": d_sellion, "lip": d_lip}


def _lip_border(surface: Surface, hm: HeightMap, near_mouth: np.ndarray, reach_px: float) -> np.ndarray:
    """Border vertices of `surface` within `reach_px` pixels of the mouth region (the lip cut's border)."""
    border = np.unique(boundary_half_edges(surface.faces).ravel())
    if border.size == 0:
        return border
    dist = cv2.distanceTransform((~near_mouth).astype(np.uint8), cv2.DIST_L2, 5)
    rc = np.rint(hm.to_pixel(surface.vertices[border])).astype(int)
    rc[:, 0] = np.clip(rc[:, 0], 0, dist.shape[0] - 1)
    rc[:, 1] = np.clip(rc[:, 1], 0, dist.shape[1] - 1)
    return border[dist[rc[:, 0], rc[:, 1]] <= reach_px]


def crop_face(surface: Surface, landmarks: Landmarks, *, n_points: int = 2500, radius_mm: float = RADIUS_MM,
              lip_radius_mm: float = LIP_RADIUS_MM, cut_width_mm: float = CUT_WIDTH_MM,
              pixel_mm: float = PIXEL_MM) -> FaceCrop:
    """Crop the face by the geodesic mask, resample it to ~`n_points` and cut it along the lips.

    Parameters
    ----------
    surface : Surface
        The cleaned scan (`facescan.recognition.clean.clean`), mm.
    landmarks : Landmarks
        From `landmarks.find_landmarks(surface)`.
    n_points : int
        Target vertex count of the crop (within ~10 %).
    radius_mm : float
        Geodesic radius around nose tip and sellion.
    lip_radius_mm : float
        Geodesic radius around the lip cut.
    cut_width_mm : float
        Width of the band removed along the lips (what makes a closed mouth a hole).
    pixel_mm : float
        Resolution of the height map the crop is resampled from.

    Returns
    -------
    FaceCrop

    Raises
    ------
    FacescanError
        Bad parameters, or a mask that is not one connected piece with a mouth hole.
    """
    if n_points < 100:
        raise FacescanError(f"crop_face needs n_points >= 100, got {n_points}")
    if not (radius_mm > 0 and lip_radius_mm >= 0 and cut_width_mm > 0):
        raise FacescanError("crop_face radii must be positive (radius_mm > 0, lip_radius_mm >= 0, cut_width_mm > 0)")
    P = landmarks.positions
    anchors = np.vstack([P["nose_tip"], P["sellion"]])
    lip = np.asarray(P["lip_contour"]).reshape(-1, 3)
    # Geodesic >= Euclidean: nothing outside these balls can be in the mask.
    keep = within_reach(surface.vertices, anchors, radius_mm + 5.0) | within_reach(surface.vertices, lip[::3],
                                                                                    lip_radius_mm + 5.0)
    hm = height_map(surface, pixel_mm=pixel_mm, keep=keep)
    mouth = mouth_region(hm, landmarks, cut_width_mm)
    filled = fill_interior_holes(hm, keep_open=mouth)
    region = hm.valid & ~mouth

    # Pass 1: the mask, measured once on a mesh of fixed spacing (MASK_SPACING_MM, whatever n_points is), so the
    # border does not move with the final resampling.
    # (Its albedo is never used: resampled without it.)
    coarse = resample(replace(hm, albedo=None), region, MASK_SPACING_MM, seeds=anchors, barrier=mouth,
                      relax_iterations=1)
    lips_c = _lip_border(coarse, hm, mouth, MASK_SPACING_MM / pixel_mm)
    margin_c, _ = _geodesic_margin(coarse, 2, lips_c, radius_mm, lip_radius_mm)
    inside = margin_c >= 0
    tri_in = inside[coarse.faces].mean(1)
    tri_area = 0.5 * np.linalg.norm(np.cross(coarse.vertices[coarse.faces[:, 1]] - coarse.vertices[coarse.faces[:, 0]],
                                             coarse.vertices[coarse.faces[:, 2]] - coarse.vertices[coarse.faces[:, 0]]),
                                    axis=1)
    area = float((tri_in * tri_area).sum())
    if area <= 0:
        raise FacescanError("the geodesic mask is empty: nose tip and sellion do not lie on the scanned surface")

    # Pass 2: the final resampling inside that fixed boundary (the zero level of the interpolated margin); the
    # mesh is the crop, no per-vertex threshold on a re-triangulated mesh.
    spacing = spacing_for(area, n_points) * POISSON_DENSITY
    grow = hm.field_image(coarse, margin_c)
    # Holes of the mask mesh (a dropped triangle) must not become holes of the crop: fill them.
    region2 = region & fill_enclosed(np.nan_to_num(grow, nan=-np.inf) >= 0.0)
    mesh = resample(hm, region2, spacing, seeds=anchors, barrier=mouth, relax_iterations=3)
    crop = _crop(mesh, np.ones(mesh.n_vertices, bool))
    crop.surface = check_connected(remove_pinches(trim_border_slivers(drop_nonmanifold(crop.surface))))
    lip_cut = _lip_border(crop.surface, hm, mouth, 1.5 * spacing / pixel_mm)
    # Small loops left by the resampling (a missing triangle or two) would change the topology: close them.
    crop.surface, closed = fill_holes(crop.surface, max_perimeter_mm=SMALL_LOOP_MM, keep_open=lip_cut)
    loops = boundary_loops(crop.surface)
    crop.lip_cut = lip_cut
    crop.landmarks.update(_lip_landmarks(crop.surface, lip_cut, landmarks))
    crop.surface.meta = dict(surface.meta, crop={"n_points_target": int(n_points)})
    crop.meta = {"radius_mm": float(radius_mm), "lip_radius_mm": float(lip_radius_mm),
                 "cut_width_mm": float(cut_width_mm), "spacing_mm": float(spacing),
                 "mask_area_mm2": surface_area(crop.surface.vertices, crop.surface.faces),
                 "coarse_mask_area_mm2": area, "mouth_open": bool(landmarks.mouth_open),
                 "n_boundary_loops": len(loops), "holes_filled": filled, "loops_closed": closed, "euler_characteristic": euler_characteristic(crop.surface),
                 "quality": triangle_quality(crop.surface)}
    crop.meta.update(area_kept(surface, hm, region2, keep, crop.meta["mask_area_mm2"]))
    if lip_cut.size == 0:
        raise FacescanError("the crop has no lip cut: the mouth region does not lie inside the mask; "
                            "check the landmarks (lip contour) or enlarge lip_radius_mm")
    return crop


def area_kept(surface: Surface, hm: HeightMap, region: np.ndarray, keep: np.ndarray, crop_area_mm2: float) -> dict:
    """How much of the scan's own surface inside the crop's region the crop kept: meta entries for `FaceCrop.meta`.

    The crop is resampled from a height map, which sees one layer of the
    surface: where the scan folds over itself (a profile view, a full head,
    an ear) the layers behind are lost. The scan's area inside the crop is
    that of its triangles (among `keep`) whose centroids fall in `region`,
    hidden or not; below MIN_AREA_KEPT of it, 'area_note' says what was lost.
    """
    faces = surface.faces[keep[surface.faces].all(1)]
    corners = surface.vertices[faces]
    rc = np.rint(hm.to_pixel(corners.mean(1))).astype(np.int64)
    inside = (rc[:, 0] >= 0) & (rc[:, 0] < region.shape[0]) & (rc[:, 1] >= 0) & (rc[:, 1] < region.shape[1])
    inside[inside] = region[rc[inside, 0], rc[inside, 1]]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    source = float(areas[inside].sum())
    kept = crop_area_mm2 / source if source > 0 else 1.0
    entries = {"source_area_mm2": source, "area_kept": kept}
    if kept < MIN_AREA_KEPT:
        entries["area_note"] = (f"the crop keeps {100 * kept:.1f} % of the scan's {source:.0f} mm^2 inside its mask: "
                                "the surface folds over itself as seen from the face's front (a profile, a full "
                                "head, hair over the face), and the hidden layers are not in the crop")
    return entries


def check_connected(surface: Surface, *, anchors=(0, 1), speck_fraction: float = SPECK_FRACTION) -> Surface:
    """The piece of `surface` holding the `anchors` vertices; FacescanError if the mesh is really in pieces.

    Specks (pieces under `speck_fraction` of the vertices) are dropped; a
    larger second piece, or anchors in different pieces, is an error: a
    disconnected mask would make some geodesic distances infinite.
    """
    n, label = face_components(surface)
    used = np.zeros(surface.n_vertices, bool)
    used[surface.faces.ravel()] = True
    size = np.bincount(label[used], minlength=n)
    main = label[anchors[0]]
    if any(label[a] != main for a in anchors):
        raise FacescanError("the geodesic mask is disconnected: nose tip and sellion fall in different pieces "
                            "(a hole across the nasal bridge?); check the scan and the landmarks")
    others = size.copy()
    others[main] = 0
    if others.max(initial=0) > speck_fraction * surface.n_vertices:
        raise FacescanError(f"the geodesic mask is disconnected: a second piece of {int(others.max())} vertices "
                            f"beside the face's {int(size[main])}; the lip cut or a hole splits the face")
    return surface.submesh(label == main) if (label != main).any() else surface


def trim_border_slivers(surface: Surface, *, min_angle_deg: float = SLIVER_DEG, rounds: int = 3) -> Surface:
    """Drop triangles on the border with an angle below `min_angle_deg` (slivers left along the crop's edge).

    Interior triangles are never touched (the resampling keeps them well
    shaped); vertex 0 and 1 stay.
    """
    for _ in range(rounds):
        edges = boundary_half_edges(surface.faces)
        if len(edges) == 0:
            break
        on_border = np.zeros(surface.n_vertices, bool)
        on_border[edges.ravel()] = True
        border_face = on_border[surface.faces].sum(1) >= 2
        thin = border_face & (triangle_angles(surface.vertices, surface.faces).min(1) < min_angle_deg)
        if not thin.any():
            break
        surface = Surface(surface.vertices, surface.faces[~thin], surface.albedo, surface.meta, surface.pixel)
    return surface


def drop_nonmanifold(surface: Surface) -> Surface:
    """Drop the triangles on edges shared by more than two triangles (a fold-over left by the resampling).

    The gap left behind is a small loop that the crop's hole filling closes,
    so the crop stays a manifold annulus (Euler characteristic 0).
    """
    F = surface.faces
    E = np.sort(np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]]), axis=1)
    key = E[:, 0].astype(np.int64) * (surface.n_vertices + 1) + E[:, 1]
    _, inverse, count = np.unique(key, return_inverse=True, return_counts=True)
    bad = (count[inverse] > 2).reshape(3, -1).any(0)
    if not bad.any():
        return surface
    return Surface(surface.vertices, F[~bad], surface.albedo, surface.meta, surface.pixel)


def remove_pinches(surface: Surface, *, rounds: int = 5) -> Surface:
    """Drop border vertices where two border loops touch (a bow-tie), so every border is a simple loop.

    Cropping by a per-vertex threshold can leave triangles meeting at a
    single vertex; such pinches make the loop count and the topology depend
    on the scan. Removing the pinch vertex (and its triangles) repeats until
    none is left. Vertex 0 and 1 (nose tip, sellion) are never removed.
    """
    for _ in range(rounds):
        starts = boundary_half_edges(surface.faces)[:, 0]
        count = np.bincount(starts, minlength=surface.n_vertices)
        pinch = count > 1
        pinch[:2] = False
        if not pinch.any():
            break
        surface = surface.submesh(~pinch)
    used = np.zeros(surface.n_vertices, bool)
    used[surface.faces.ravel()] = True
    used[:2] = True
    return surface.submesh(used) if not used.all() else surface


def _crop(mesh: Surface, inside: np.ndarray) -> FaceCrop:
    """Keep the vertices inside the mask, check the result is one piece containing nose and sellion."""
    if not (inside[0] and inside[1]):
        raise FacescanError("the geodesic mask does not contain the nose tip and the sellion")
    sub = check_connected(mesh.submesh(inside))
    return FaceCrop(surface=sub, landmarks={"nose_tip": 0, "sellion": 1}, lip_cut=np.zeros(0, np.int64))


def _lip_landmarks(surface: Surface, lip_cut: np.ndarray, landmarks: Landmarks) -> dict:
    """Cut-border vertices: upper_lip / lower_lip (nearest the midline on each side of the mouth line), corners.

    A border vertex is on the upper side when it lies above the mouth line
    (the middle of the inner lip contour's upper and lower lines) at its
    lateral position, in the face-aligned frame of the landmarks.
    """
    if lip_cut.size == 0:
        return {}
    P = landmarks.positions
    frame, origin = landmarks.frame, P["nose_tip"]
    local = lambda X: (np.asarray(X).reshape(-1, 3) - origin) @ frame.T  # noqa: E731
    upper, lower = local(P["lip_upper"]), local(P["lip_lower"])
    v = local(surface.vertices[lip_cut])
    order = np.argsort(upper[:, 0])
    middle = 0.5 * (np.interp(v[:, 0], upper[order, 0], upper[order, 1])
                    + np.interp(v[:, 0], lower[np.argsort(lower[:, 0]), 0], lower[np.argsort(lower[:, 0]), 1]))
    above = v[:, 1] > middle
    out = {}
    for name, side in (("upper_lip", above), ("lower_lip", ~above)):
        if side.any():
            out[name] = int(lip_cut[side][np.argmin(np.abs(v[side, 0]))])
    corners = local(P["mouth_corners"])
    for name, corner in (("mouth_left", corners[0]), ("mouth_right", corners[1])):
        out[name] = int(lip_cut[np.argmin(np.linalg.norm(v[:, :2] - corner[:2], axis=1))])
    return out
