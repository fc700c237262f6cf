"""Orientation: which way a scanned face looks and which way is up, found from the mesh alone.

The canonization stages expect a scan in the camera frame (OpenCV: x right,
y down, the camera looking along +z at a face that looks back along -z).
Scans from other tools come in any frame. `estimate_orientation` finds the
face in any orientation and returns the rotation into that frame:

1. Search. Heights of the surface's points are splatted along ~80 view
   directions spread over the sphere (`fibonacci_directions`) into coarse
   height maps of the surface's outer side, and each is scored by its most
   nose-like point (`nose_like`: the ring tests of
   `facescan.recognition.nose.nose_protrusion`, standing out of a 12-18 mm
   and a 30-42 mm ring, on surface seen within NOSE_FACING_DEG of its
   normal). This score does not depend on the roll about the view, so the
   search is over directions only.
2. Verify. The few best distinct nose candidates (outlier islands left out)
   are each given a midline: the roll and sideways offset of the mirror line
   through the nose that makes the surface most bilaterally symmetric (a
   linear tilt, which a view turned from the face's midplane adds, removed).
   A candidate is a face when it protrudes like a nose and the surface
   around it is symmetric; of those, the best scores wins. If none is found
   with the nose's surroundings fully seen, the search is repeated letting
   one side of the nose be missing (a head turned far from the scanner).
3. Settle. The out axis becomes the normal of the face plane fitted within
   FACE_PLANE_RADIUS_MM of the nose (a head turned from the scanner is turned
   back to frontal), and the nose and midline are found again along it, so
   the answer depends on the surface, not on the search's grid. For a
   single-view scan seen nearly frontally, the scanner's own view direction
   is used instead where the scan shows it (depth noise runs along the
   scanner's rays, `scanner_direction`): the frame the later stages were
   tuned on. Up along the midline is the side where the nose continues as a
   ridge (the bridge), not the upper lip's side (`_up_score`).

`Orientation.apply` turns a surface into the camera frame (the nose tip on
the optical axis, CAMERA_NOSE_DISTANCE_MM away). `orient` is the one call:
``frame='auto'`` estimates, 'camera', 'y-up' (+y up, the face toward +z:
glTF, the face model) and 'z-up' (+z up, the face toward -y) are taken as
given. A mesh with no face in any orientation raises FacescanError.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import map_coordinates

from facescan.errors import FacescanError
from facescan.geometry.heightmap import HeightMap
from facescan.geometry.surface import Surface
from facescan.recognition.nose import NOSE_CAP_MM, NOSE_PROTRUSION_MM

FRAMES = ("auto", "camera", "y-up", "z-up")
# Rows right, up, out (the way the face looks) of each fixed convention, in that convention's coordinates.
CONVENTION_AXES = {
    "camera": np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]),
    "y-up": np.eye(3),
    "z-up": np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]]),
}
CAMERA_AXES = CONVENTION_AXES["camera"]
CAMERA_NOSE_DISTANCE_MM = 600.0    # where the facescan scanners place the nose tip on the optical axis
N_SEARCH_DIRECTIONS = 80           # ~24 degrees apart: a nose stands out over a wider cone of views than that
GRAZING_DEG = 75.0                 # the search draws surface seen at less than this from its normal
SEARCH_PIXEL_MM = 4.0              # coarse maps of the search
VERIFY_PIXEL_MM = 2.0              # maps of the verification and settling
MIN_PIECE_FRACTION = 0.01          # smaller connected pieces are left out of the search (outlier islands)
MAX_SEARCH_POINTS = 15_000         # the search splats at most this many points
N_CANDIDATES = 6                   # distinct nose candidates verified
DISTINCT_NOSE_MM = 30.0            # candidates' noses at least this far apart
ROLL_STEP_DEG = 6.0
MIDLINE_OFFSET_MM = 10.0           # the midline is searched this far either side of the nose estimate
SYMMETRY_WINDOW_MM = ((-45.0, 45.0), (-55.0, 45.0))   # lateral, vertical (from the nose) region mirrored
NOSE_FACING_DEG = 50.0             # a nose candidate's surface faces the view within this
MIN_RING_SEEN = 0.6                # each ring sector around a nose candidate at least this much seen
MAX_NOSE_PROTRUSION_MM = 40.0     # a nose stands 8-35 mm out of its 30-42 mm ring (see facescan.recognition.nose)
MAX_ASYMMETRY_MM = 4.5             # a face's median mirror difference is a few tenths to 2 mm; clutter is far above
MAX_BRIDGE_RISE_MM = 30.0          # a midline profile differing more above and below the tip: a cliff, not a face
RIDGE_SIDE_MM = 10.0               # the bridge's prominence: the midline against the surface this far to each side
RIDGE_SPAN_MM = (10.0, 25.0)       # ... this far above the tip (the bridge) against as far below (the upper lip)
NOSE_CAP_REACH_MM = 10.0           # the tip's cap is searched this far from the nose estimate
FACE_PLANE_RADIUS_MM = 65.0
NOSE_CORE_MM = 22.0                # the nose itself is left out of the plane fit
SCANNER_AGREEMENT_DEG = 12.0       # the scanner's view direction is used when this close to the face plane's normal
SCANNER_RAYS_RADIUS_MM = 70.0      # the scanner's direction is measured on the rays within this of the nose
MIN_NOISE_ANISOTROPY = 2.0         # depth noise along one direction: its variance this many times the others'


@dataclass(frozen=True)
class _Bars:
    """How much of a nose's surroundings must be seen: all of it (frontal views), or one side may miss."""

    name: str
    min_sectors: int       # far-ring sectors (of 8) at least MIN_RING_SEEN seen
    min_pairs: float       # fraction of the symmetry window's mirrored pairs both seen


FRONTAL_VIEW = _Bars("frontal", 8, 0.25)
PARTIAL_VIEW = _Bars("partial", 5, 0.12)     # tried when no face is found with FRONTAL_VIEW: heads turned far


@dataclass
class Orientation:
    """Where a face in a surface looks, and the rigid motion into the camera frame.

    Attributes
    ----------
    rotation : (3, 3) float64, input coordinates -> camera frame
    translation : (3,) float64 mm: ``x_cam = rotation @ x + translation``
    out, up : (3,) float64 unit vectors, input coordinates: the way the face looks, and up along its midline
    nose : (3,) float64 mm, input coordinates: the nose tip estimate (None for a fixed convention)
    confidence : float in [0, 1]
    method : str, 'scanner direction' | 'face plane' | the fixed convention's name
    details : dict, JSON-serialisable scores of the estimate
    """

    rotation: np.ndarray
    translation: np.ndarray
    out: np.ndarray
    up: np.ndarray
    nose: np.ndarray | None
    confidence: float
    method: str
    details: dict = field(default_factory=dict)

    def apply(self, surface: Surface) -> Surface:
        """`surface` moved into the camera frame (meta['frame'] = 'camera', meta['orientation'] = this estimate)."""
        vertices = surface.vertices @ self.rotation.T + self.translation
        meta = dict(surface.meta, frame="camera", orientation=self.to_dict())
        return Surface(vertices, surface.faces, surface.albedo, meta, surface.pixel)

    def to_input(self, points: np.ndarray) -> np.ndarray:
        """Camera-frame points (..., 3) mm back into the input's coordinates."""
        return (np.asarray(points, dtype=np.float64) - self.translation) @ self.rotation

    def to_dict(self) -> dict:
        return {"method": self.method, "confidence": round(float(self.confidence), 3),
                "rotation": np.round(self.rotation, 9).tolist(), "translation_mm": np.round(self.translation, 6).tolist(),
                "out": np.round(self.out, 6).tolist(), "up": np.round(self.up, 6).tolist(),
                "nose_mm": None if self.nose is None else np.round(self.nose, 3).tolist(), **self.details}


# ------------------------------------------------------------------------------------------------ the one call
def orient(surface: Surface, *, frame: str = "auto") -> Surface:
    """`surface` in the camera frame: its orientation estimated (``frame='auto'``) or taken from `frame`.

    'auto' leaves a surface whose meta says frame 'camera' (facescan's own
    scans) as it is; anything else is estimated (`estimate_orientation`).
    """
    if frame not in FRAMES:
        raise FacescanError(f"unknown frame {frame!r}; give one of {', '.join(FRAMES)}")
    if frame == "auto" and surface.meta.get("frame") == "camera":
        return surface
    if frame == "auto" and surface.meta.get("frame") == "model":
        frame = "y-up"
    estimate = estimate_orientation(surface) if frame == "auto" else convention_orientation(surface, frame)
    return estimate.apply(surface)


def convention_orientation(surface: Surface, frame: str) -> Orientation:
    """The `Orientation` of a fixed axis convention; placed so the surface's nearest point is in front of the camera."""
    if frame not in CONVENTION_AXES:
        raise FacescanError(f"unknown frame {frame!r}; give one of {', '.join(CONVENTION_AXES)}")
    axes = CONVENTION_AXES[frame]
    rotation = CAMERA_AXES.T @ axes     # input -> (right, up, out) -> camera
    local = surface.vertices @ rotation.T
    centre = np.median(local, axis=0)
    nearest = np.percentile(local[:, 2], 0.5)
    translation = np.array([-centre[0], -centre[1], CAMERA_NOSE_DISTANCE_MM - nearest])
    return Orientation(rotation, translation, axes[2].copy(), axes[1].copy(), None, 1.0, frame,
                       {"frame_given": frame})


# ------------------------------------------------------------------------------------------------ estimate
def estimate_orientation(surface: Surface) -> Orientation:
    """The face's out and up directions in `surface` (any orientation), and the motion into the camera frame.

    Raises FacescanError when no point of the surface, seen from any
    direction, stands out like a nose with a symmetric face around it.
    """
    vertices = np.asarray(surface.vertices, dtype=np.float64)
    finite = np.isfinite(vertices).all(1)
    if finite.sum() < 1000:
        raise FacescanError(f"the surface has {int(finite.sum())} finite vertices: too few to find a face")
    if surface.n_faces == 0:
        raise FacescanError("the surface has no triangles: mesh the point cloud first (facescan.geometry.mesh_formats)")
    finite &= _in_large_pieces(surface)
    normals = _smooth_normals(np.where(finite[:, None], vertices, 0.0), surface.faces)[finite]
    points = vertices[finite]
    step = max(1, len(points) // MAX_SEARCH_POINTS)
    found, reasons = None, []
    for bars in (FRONTAL_VIEW, PARTIAL_VIEW):
        # Triangles are taken to wind counter-clockwise seen from outside (facescan's scans, most tools); a mesh
        # wound the other way shows no nose from outside and is searched again turned over.
        for sign in (1.0, -1.0):
            candidates = _search(points[::step], sign * normals[::step], bars)
            found, reason = _best_face(points, candidates, bars)
            if found is not None:
                break
            reasons.append(reason)
        if found is not None:
            break
    if found is None:
        raise FacescanError(f"no face found in any orientation: {reasons[0]}; is this a face scan?")
    protrusion, best, faces, n_candidates = found
    out, up, nose = _settle(points, best["out"], best["up"], best["nose"], bars)
    details = {"protrusion_mm": round(float(protrusion), 2), "asymmetry_mm": round(float(best["asymmetry_mm"]), 2),
               "bridge_rise_mm": round(float(best["bridge_rise_mm"]), 2), "n_candidates": n_candidates,
               "n_faces": len(faces), "view": bars.name}
    method = "face plane"
    scanner = scanner_direction(surface, near=nose)
    if scanner is not None:
        toward = scanner if scanner @ out > 0 else -scanner
        angle = float(np.degrees(np.arccos(np.clip(toward @ out, -1.0, 1.0))))
        details["scanner_to_face_deg"] = round(angle, 2)
        if angle <= SCANNER_AGREEMENT_DEG:
            out, method = toward, "scanner direction"
            up = _orthonormal_up(up, out)
    # Up or down along the midline, decided in the final view (which is frontal), around the tip's cap.
    nose = nose_cap(points, nose, out)
    hm = _window_map(points, out, nose, up_hint=up)
    roll = _best_roll(hm, nose, bars, layout=True)
    if roll is not None:
        up = _orthonormal_up(np.cos(roll[0]) * hm.frame[1] + np.sin(roll[0]) * hm.frame[0], out)
    confidence = _confidence(protrusion, best, faces)
    rotation = CAMERA_AXES.T @ np.stack([np.cross(up, out), up, out])
    translation = np.array([0.0, 0.0, CAMERA_NOSE_DISTANCE_MM]) - rotation @ nose
    return Orientation(rotation, translation, out, up, nose, confidence, method, details)


def nose_cap(points: np.ndarray, nose: np.ndarray, out: np.ndarray) -> np.ndarray:
    """The nose tip seen along `out`: the centroid of the points within NOSE_CAP_MM of the highest one near `nose`.

    The most protruding pixel of a coarse map can sit a few mm down the
    columella; the cap's centroid is where the landmarks put the tip.
    """
    near = points[np.linalg.norm(points - nose, axis=1) <= NOSE_CAP_REACH_MM]
    if len(near) == 0:
        return nose
    height = near @ out
    return near[height >= height.max() - NOSE_CAP_MM].mean(0)


def _in_large_pieces(surface: Surface) -> np.ndarray:
    """(n,) bool: vertices of connected pieces holding at least MIN_PIECE_FRACTION of the vertices.

    Scanner outliers (interreflections, hair) float off the face as small islands; one
    standing 5-20 mm out of the forehead looks like a nose to a coarse search.
    """
    from facescan.geometry.topology import face_components

    _, label = face_components(surface)
    size = np.bincount(label)
    return size[label] >= MIN_PIECE_FRACTION * surface.n_vertices


def _smooth_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """(n, 3) unit vertex normals averaged over each vertex's ring: depth noise tilts single normals by 15-20 deg."""
    from facescan.geometry.measures import vertex_normals
    from facescan.geometry.topology import vertex_adjacency

    normals = vertex_normals(vertices, faces)
    summed = normals + vertex_adjacency(faces, len(vertices)) @ normals
    return summed / np.maximum(np.linalg.norm(summed, axis=1, keepdims=True), 1e-12)


def _best_face(points, candidates, bars):
    """((protrusion, verdict, faces, n candidates), None) for the best face among `candidates`, or (None, why not)."""
    if not candidates or candidates[0][0] < 0.75 * NOSE_PROTRUSION_MM:
        best = candidates[0][0] if candidates else float("-inf")
        return None, (f"seen from every direction, nothing stands out like a nose (best nose score {best:.1f} mm, "
                      f"a nose scores >= {0.75 * NOSE_PROTRUSION_MM:g})")
    verified = []
    for protrusion, out, nose in candidates:
        if protrusion < 0.75 * NOSE_PROTRUSION_MM:
            continue
        verdict = _verify(points, out, nose, bars)
        if verdict is not None:
            verified.append((protrusion, verdict))
    faces = [v for v in verified if v[1]["asymmetry_mm"] <= MAX_ASYMMETRY_MM
             and v[1]["bridge_rise_mm"] <= MAX_BRIDGE_RISE_MM]
    if not faces:
        asym = min((v[1]["asymmetry_mm"] for v in verified), default=float("nan"))
        return None, (f"{len(verified)} nose-like points, none with a symmetric face around it and a nasal bridge "
                      f"above (least mirror difference {asym:.1f} mm, a face has < {MAX_ASYMMETRY_MM:g} mm)")
    faces.sort(key=lambda item: _face_score(item[0], item[1]), reverse=True)
    return (faces[0][0], faces[0][1], faces, len(candidates)), None


def _face_score(protrusion: float, verdict: dict) -> float:
    """Ranks verified candidates: nose-like, symmetric, with the bridge above the tip."""
    return min(protrusion, 15.0) - 2.0 * verdict["asymmetry_mm"] + min(verdict["bridge_rise_mm"], 6.0)


def _confidence(protrusion: float, best: dict, faces: list) -> float:
    """0..1: how nose-like and symmetric the winner is, and how far ahead of the runner-up."""
    nose = np.clip((protrusion - 0.75 * NOSE_PROTRUSION_MM) / NOSE_PROTRUSION_MM, 0.0, 1.0)
    symmetry = np.clip((MAX_ASYMMETRY_MM - best["asymmetry_mm"]) / (MAX_ASYMMETRY_MM - 1.0), 0.0, 1.0)
    bridge = np.clip(best["bridge_rise_mm"] / 4.0, 0.0, 1.0)
    margin = 1.0
    if len(faces) > 1:
        # A second distinct face-like candidate close in score leaves doubt.
        gap = _face_score(*faces[0]) - _face_score(*faces[1])
        margin = float(np.clip(gap / 5.0, 0.0, 1.0)) * 0.5 + 0.5
    return float(nose * symmetry * bridge * margin)


# ------------------------------------------------------------------------------------------------ search
def fibonacci_directions(n: int) -> np.ndarray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], 1)


def view_axes(out: np.ndarray, up_hint: np.ndarray | None = None) -> np.ndarray:
    """(3, 3) rows right, up, out for a view along `out` (up: `up_hint` made orthogonal, else any)."""
    out = np.asarray(out, dtype=np.float64) / np.linalg.norm(out)
    if up_hint is None:
        up_hint = np.eye(3)[int(np.argmin(np.abs(out)))]
    up = _orthonormal_up(up_hint, out)
    return np.stack([np.cross(up, out), up, out])


def _orthonormal_up(up: np.ndarray, out: np.ndarray) -> np.ndarray:
    up = np.asarray(up, dtype=np.float64) - (up @ out) * out
    norm = np.linalg.norm(up)
    if norm < 1e-9:
        raise FacescanError("the up direction is parallel to the view direction")
    return up / norm


def splat_height_map(points: np.ndarray, axes: np.ndarray, pixel_mm: float, *, centre=None,
                     half_size_mm: float | None = None, values: np.ndarray | None = None):
    """A height map of points (the largest height per pixel) along `axes` (rows right, up, out).

    With `centre` (3,) and `half_size_mm`, only a square window around the centre is drawn.
    With `values` (n,), returns (HeightMap, (R, C) float64 map of the value of each pixel's highest point).
    """
    local = points @ axes.T
    if centre is not None:
        c = np.asarray(centre, dtype=np.float64) @ axes.T
        inside = (np.abs(local[:, 0] - c[0]) <= half_size_mm) & (np.abs(local[:, 1] - c[1]) <= half_size_mm)
        local = local[inside]
        values = None if values is None else values[inside]
        lo = c[:2] - half_size_mm
        size = int(np.ceil(2 * half_size_mm / pixel_mm)) + 1
        shape = (size, size)
    else:
        lo = local[:, :2].min(0)
        cols, rows = (np.ceil((local[:, :2].max(0) - lo) / pixel_mm).astype(int) + 1)
        shape = (int(rows), int(cols))
    height = np.full(shape[0] * shape[1], -np.inf)
    if len(local):
        col = np.clip(np.rint((local[:, 0] - lo[0]) / pixel_mm).astype(np.int64), 0, shape[1] - 1)
        row = np.clip(np.rint((local[:, 1] - lo[1]) / pixel_mm).astype(np.int64), 0, shape[0] - 1)
        pixel = row * shape[1] + col
        np.maximum.at(height, pixel, local[:, 2])
    value_map = np.full(shape[0] * shape[1], np.nan)
    if values is not None and len(local):
        winner = local[:, 2] == height[pixel]
        value_map[pixel[winner]] = values[winner]
    height = height.reshape(shape)
    valid = np.isfinite(height)
    height = np.where(valid, height, np.nan)
    hm = HeightMap(height, valid, np.full(shape, -1, np.int64), None, axes, float(lo[0]), float(lo[1]),
                   float(pixel_mm))
    return hm if values is None else (hm, value_map.reshape(shape))


def nose_like(hm: HeightMap, *, min_sectors: int = 8, seen_fraction: float = MIN_RING_SEEN) -> np.ndarray:
    """(R, C) nose score mm (-inf where unmeasurable) for a search map: `nose_protrusion`'s two ring tests.

    Unlike the scan check's version, a far-ring sector counts only when at least `seen_fraction` of it
    is seen, and `min_sectors` of the 8 must count (a head turned far from the scanner hides the far
    side of its nose, `PARTIAL_VIEW` lets three sectors miss); the bar is the highest counted sector.
    """
    from facescan.recognition.nose import (
        NOSE_NEAR_RING_MM,
        NOSE_RING_MM,
        NOSE_SHARPNESS_MM,
        sector_means,
    )

    px = hm.pixel_mm
    far, far_seen = sector_means(hm.height, hm.valid, (NOSE_RING_MM[0] / px, NOSE_RING_MM[1] / px))
    near, near_seen = sector_means(hm.height, hm.valid, (NOSE_NEAR_RING_MM[0] / px, NOSE_NEAR_RING_MM[1] / px),
                                   n_sectors=1)
    counted = far_seen >= seen_fraction
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)      # all-NaN sector stacks: unseen pixels, dropped below
        bar = np.nanmax(np.where(counted, far, np.nan), axis=0)
        score = np.minimum(hm.height - bar, (hm.height - near[0]) * (NOSE_PROTRUSION_MM / NOSE_SHARPNESS_MM))
    ok = hm.valid & (counted.sum(0) >= min_sectors) & (near_seen[0] >= seen_fraction / 2)
    # Seen edge-on, a shell's silhouette towers over what lies beside it: no nose stands out that far.
    ok &= np.isfinite(score) & (score <= MAX_NOSE_PROTRUSION_MM)
    return np.where(ok, score, -np.inf)


def _nose_of(hm: HeightMap, bars: _Bars, facing: np.ndarray | None = None) -> tuple[float, np.ndarray]:
    """(score mm, 3-D point) of the most nose-like pixel of a height map.

    `facing` (R, C): cosine between the view and the surface normal per pixel; a nose tip is seen
    within NOSE_FACING_DEG of its normal (a shell's rim, the other strong protrusion, only obliquely).
    """
    score = nose_like(hm, min_sectors=bars.min_sectors)
    if facing is not None:
        with np.errstate(invalid="ignore"):
            score = np.where(facing >= np.cos(np.radians(NOSE_FACING_DEG)), score, -np.inf)
    if not np.isfinite(score).any():
        return float("-inf"), np.zeros(3)
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    point = hm.to_points(np.array([[r, c]], dtype=float), height=np.array([hm.height[r, c]]))[0]
    return float(score[r, c]), point


def _search(points: np.ndarray, normals: np.ndarray, bars: _Bars) -> list:
    """The best distinct nose candidates over the sphere of views: [(score mm, out (3,), nose (3,))], best first.

    Each view draws only the points whose outer side (`normals`) it sees at less than GRAZING_DEG from
    the normal: seen edge-on, a shell's silhouette would tower over its surroundings like a nose, and
    seen from inside, a face's jaw is a dome.
    """
    found = []
    for out in fibonacci_directions(N_SEARCH_DIRECTIONS):
        seen = normals @ out >= np.cos(np.radians(GRAZING_DEG))
        if seen.sum() < 100:
            continue
        hm, facing = splat_height_map(points[seen], view_axes(out), SEARCH_PIXEL_MM, values=normals[seen] @ out)
        score, nose = _nose_of(hm, bars, facing)
        if np.isfinite(score):
            found.append((score, out, nose))
    found.sort(key=lambda item: item[0], reverse=True)
    distinct = []
    for score, out, nose in found:
        # Views of the same nose from neighbouring directions are one candidate (the best-scoring view).
        if all(np.linalg.norm(nose - other[2]) > DISTINCT_NOSE_MM or out @ other[1] < 0.3 for other in distinct):
            distinct.append((score, out, nose))
        if len(distinct) == N_CANDIDATES:
            break
    return distinct


# ------------------------------------------------------------------------------------------------ verify
def _window_map(points, out, nose, up_hint=None, half_size_mm=90.0) -> HeightMap:
    return splat_height_map(points, view_axes(out, up_hint), VERIFY_PIXEL_MM, centre=nose, half_size_mm=half_size_mm)


def _verify(points: np.ndarray, out: np.ndarray, nose: np.ndarray, bars: _Bars):
    """The up vector and symmetry of a nose candidate, or None when too little is seen around it.

    Seen from the search's direction, a head turned far from it is
    asymmetric (one side hidden, the other foreshortened); it is looked at
    again along its face plane's normal, and the more symmetric view kept.
    """
    verdict = _verdict_along(points, out, nose, bars)
    if verdict is None or verdict["asymmetry_mm"] <= MAX_ASYMMETRY_MM / 2:
        return verdict
    turned = face_plane_normal(points, verdict["nose"], out)
    if turned @ out < np.cos(np.radians(50.0)):
        return verdict
    second = _verdict_along(points, turned, verdict["nose"], bars, up_hint=verdict["up"])
    return second if second is not None and second["asymmetry_mm"] < verdict["asymmetry_mm"] else verdict


def _verdict_along(points, out, nose, bars, up_hint=None):
    hm = _window_map(points, out, nose, up_hint=up_hint)
    score, refined = _nose_of(hm, bars)
    if np.isfinite(score) and np.linalg.norm(refined - nose) < DISTINCT_NOSE_MM:
        nose = refined
    roll = _best_roll(hm, nose, bars)
    if roll is None:
        return None
    angle, asymmetry, rise, midline = roll
    up = np.cos(angle) * hm.frame[1] + np.sin(angle) * hm.frame[0]
    nose = midline if np.all(np.isfinite(midline)) else nose
    return {"out": out, "up": up, "nose": nose, "asymmetry_mm": asymmetry, "bridge_rise_mm": rise,
            "protrusion_mm": float(score)}


def _best_roll(hm: HeightMap, nose: np.ndarray, bars: _Bars, *, layout: bool = False):
    """(roll rad from the map's up toward its right, mirror difference mm, bridge rise mm, midline point (3,)) or None.

    The mirror line is searched over rolls (ROLL_STEP_DEG apart, then 1
    degree) and sideways offsets from the nose estimate (which is seldom
    exactly on the midline; 2 mm apart, then 0.5 mm): the most symmetric
    line is the midline. Of its two directions, up is the one with the nasal
    bridge above the tip or, with `layout` (a view along the scanner's or the
    face's own direction), the one `_up_score` prefers.
    """
    tip = hm.to_pixel(nose[None])[0]
    height = np.where(hm.valid, hm.height, np.nan)
    s = np.arange(2.0, SYMMETRY_WINDOW_MM[0][1] + 1e-9, VERIFY_PIXEL_MM)
    t = np.arange(SYMMETRY_WINDOW_MM[1][0], SYMMETRY_WINDOW_MM[1][1] + 1e-9, VERIFY_PIXEL_MM)
    ss, tt = np.meshgrid(s, t)

    def search(around, angles_deg, offsets_mm, best):
        for angle in np.radians(angles_deg):
            lateral = np.array([-np.sin(angle), np.cos(angle)])
            for offset in offsets_mm:
                centre = around + offset * lateral / hm.pixel_mm
                asym = _asymmetry(hm, height, centre, angle, ss, tt, bars.min_pairs)
                if asym is not None and (best is None or asym < best[1]):
                    best = (angle, asym, centre)
        return best

    best = search(tip, np.arange(0.0, 180.0, ROLL_STEP_DEG),
                  np.arange(-MIDLINE_OFFSET_MM, MIDLINE_OFFSET_MM + 1e-9, 2.0), None)
    if best is None:
        return None
    best = search(best[2], np.degrees(best[0]) + np.arange(-ROLL_STEP_DEG, ROLL_STEP_DEG + 1e-9, 1.0),
                  np.arange(-1.5, 1.5 + 1e-9, 0.5), best)
    angle, asym, centre = best
    rise = _bridge_rise(hm, height, centre, angle)
    if rise < 0:
        angle, rise = angle + np.pi, -rise
    if layout and _up_score(hm, height, centre, angle) < 0:
        angle += np.pi
    return angle, asym, rise, hm.to_points(centre[None])[0]


def _rolled_pixels(tip, angle, s_mm, t_mm, pixel_mm):
    """Pixel (row, col) of face-aligned offsets (s lateral, t up) at roll `angle` (up turned toward the right)."""
    up = np.array([np.cos(angle), np.sin(angle)])         # (row, col) direction of the face's up
    lateral = np.array([-np.sin(angle), np.cos(angle)])   # (row, col) direction of the face's right
    rows = tip[0] + (t_mm * up[0] + s_mm * lateral[0]) / pixel_mm
    cols = tip[1] + (t_mm * up[1] + s_mm * lateral[1]) / pixel_mm
    return np.stack([rows.ravel(), cols.ravel()])


def _asymmetry(hm, height, tip, angle, ss, tt, min_pairs):
    """Median |h(s, t) - h(-s, t) - a s| mm (a: the best tilt) over mirrored pairs both seen; None when too few are."""
    right = map_coordinates(height, _rolled_pixels(tip, angle, ss, tt, hm.pixel_mm), order=1, cval=np.nan)
    left = map_coordinates(height, _rolled_pixels(tip, angle, -ss, tt, hm.pixel_mm), order=1, cval=np.nan)
    both = np.isfinite(right) & np.isfinite(left)
    if both.mean() < min_pairs:
        return None
    difference, lateral = right[both] - left[both], ss.ravel()[both]
    # A view turned sideways from the face's midplane tilts the height map: h(s) - h(-s) gains ~2 s tan(yaw).
    slope = float(difference @ lateral / (lateral @ lateral))
    return float(np.median(np.abs(difference - slope * lateral)))


def _bridge_rise(hm, height, tip, angle) -> float:
    """Mean height 6-20 mm above the tip along the midline minus that 6-20 mm below (mm).

    A candidate's midline is not flat: a nose's profile differs above and below its tip by a few mm;
    a profile differing by more than MAX_BRIDGE_RISE_MM is a cliff, not a face.
    """
    t = np.arange(6.0, 20.0 + 1e-9, 1.0)
    s = np.zeros_like(t)
    above = map_coordinates(height, _rolled_pixels(tip, angle, s, t, hm.pixel_mm), order=1, cval=np.nan)
    below = map_coordinates(height, _rolled_pixels(tip, angle, s, -t, hm.pixel_mm), order=1, cval=np.nan)
    if not (np.isfinite(above).any() and np.isfinite(below).any()):
        return 0.0
    return float(np.nanmean(above) - np.nanmean(below))


def _up_score(hm, height, centre, angle) -> float:
    """> 0 when the map's direction `angle` along the midline through `centre` (the tip) is the face's up.

    The nasal bridge above the tip is a ridge; the upper lip below it is not.
    The ridge's prominence at each distance t along the midline is the height
    on the midline minus the mean of the heights RIDGE_SIDE_MM to either side
    (of the one seen, where the other is hidden);
    the score is its mean 10-25 mm above the tip minus that 10-25 mm below.
    Lateral differences cancel any tilt of the view, and no expression moves
    the bridge (`benchmarks/bench_orientation.py` measures the whole estimate).
    Where the lip side is not seen (an open mouth), the cheeks decide: those
    beside the nose below stand out more than the eye region above.
    """
    def samples(s, t):
        ss, tt = np.meshgrid(s, t)
        return map_coordinates(height, _rolled_pixels(centre, angle, ss, tt, hm.pixel_mm), order=1,
                               cval=np.nan).reshape(ss.shape)

    def prominence(t):
        middle = samples(np.array([0.0]), t)[:, 0]
        sides = samples(np.array([-RIDGE_SIDE_MM, RIDGE_SIDE_MM]), t)
        # One side suffices: a face turned from the view hides the far side of its bridge.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            ridge = middle - np.nanmean(sides, axis=1)
        return float(np.nanmean(ridge)) if np.isfinite(ridge).any() else np.nan

    t = np.arange(RIDGE_SPAN_MM[0], RIDGE_SPAN_MM[1] + 1e-9, 1.0)
    score = prominence(t) - prominence(-t)
    if np.isfinite(score):
        return score
    s = np.arange(15.0, 35.0 + 1e-9, 1.0)
    s = np.concatenate([-s, s])
    t = np.arange(10.0, 25.0 + 1e-9, 1.0)
    below, above = samples(s, -t), samples(s, t)
    if not (np.isfinite(below).any() and np.isfinite(above).any()):
        return 0.0
    return float(np.nanmean(below) - np.nanmean(above))


# ------------------------------------------------------------------------------------------------ settle
def face_plane_normal(points: np.ndarray, nose: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Unit normal (on `toward`'s side) of the plane fitted to the points 22-65 mm from the nose tip."""
    d = np.linalg.norm(points - nose, axis=1)
    ring = points[(d >= NOSE_CORE_MM) & (d <= FACE_PLANE_RADIUS_MM)]
    if len(ring) < 50:
        return toward / np.linalg.norm(toward)
    centred = ring - ring.mean(0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    normal = axes[2]
    return normal if normal @ toward > 0 else -normal


def _settle(points, out, up, nose, bars, rounds: int = 3):
    """(out, up, nose) at a fixed point of: face-plane normal around the nose, nose and up seen along it."""
    for _ in range(rounds):
        new_out = face_plane_normal(points, nose, out)
        # A plane fit near a face's edge can swing far; take at most a 35-degree step from the verified view.
        if new_out @ out < np.cos(np.radians(35.0)):
            break
        hm = _window_map(points, new_out, nose, up_hint=up)
        score, refined = _nose_of(hm, bars)
        if np.isfinite(score) and np.linalg.norm(refined - nose) < 15.0:
            nose = refined
        roll = _best_roll(hm, nose, bars)
        moved = np.degrees(np.arccos(np.clip(new_out @ out, -1.0, 1.0)))
        out = new_out
        if roll is not None:
            up = np.cos(roll[0]) * hm.frame[1] + np.sin(roll[0]) * hm.frame[0]
            nose = roll[3] if np.all(np.isfinite(roll[3])) else nose
        up = _orthonormal_up(up, out)
        if moved < 0.5:
            break
    return out, _orthonormal_up(up, out), nose


def scanner_direction(surface: Surface, *, near: np.ndarray | None = None, radius_mm: float = SCANNER_RAYS_RADIUS_MM):
    """Unit direction (either sign) along which the scan's depth noise runs, or None when it runs along none.

    A single-view structured-light or laser scan measures depth along the
    scanner's rays, so its noise (the vertices' offsets from their neighbours'
    mean) is elongated along the view direction: the mean ray direction of
    the vertices used, all or those within `radius_mm` of `near` (the rays
    through the face, not the shoulders'). Merged multi-view or smoothed
    meshes show no such direction.
    """
    if surface.n_faces == 0:
        return None
    from facescan.geometry.topology import boundary_half_edges, vertex_adjacency

    adjacency = vertex_adjacency(surface.faces, surface.n_vertices).astype(np.float64)
    degree = np.asarray(adjacency.sum(1)).ravel()
    residual = surface.vertices - (adjacency @ surface.vertices) / np.maximum(degree, 1.0)[:, None]
    border = np.zeros(surface.n_vertices, bool)
    border[boundary_half_edges(surface.faces).ravel()] = True
    length = np.linalg.norm(residual, axis=1)
    inner = ~border & (degree >= 5) & np.isfinite(length)
    if near is not None:
        inner &= np.linalg.norm(surface.vertices - near, axis=1) <= radius_mm
    if inner.sum() < 1000:
        return None
    # Spikes and depth jumps would dominate a plain scatter matrix; cut at a robust bound.
    bound = 4.0 * float(np.median(length[inner]))
    use = residual[inner & (length <= bound)]
    values, vectors = np.linalg.eigh(use.T @ use)
    if values[-1] < MIN_NOISE_ANISOTROPY * values[-2]:
        return None
    return vectors[:, -1]
