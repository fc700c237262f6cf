"""Canonization: from a scanned face surface to its canonical form, one timed stage at a time.

The stages (paper Sec. III, each a plain function of its own module, each callable alone):

=========== ================================================= ==========================================
stage       function                                          gives
=========== ================================================= ==========================================
orient      ``facescan.recognition.orientation.orient``       the surface in the camera frame (only for
                                                              surfaces stated in another or no known frame)
clean       ``facescan.recognition.clean.clean``              Surface without spikes/holes, smoothed
landmarks   ``facescan.recognition.landmarks.find_landmarks`` nose tip, sellion, lip contour
crop        ``facescan.recognition.mask.crop_face``           geodesic-mask crop, remeshed to ~N points,
                                                              cut along the lips
geodesics   ``facescan.recognition.geodesics.all_pairs``      (n, n) geodesic distances, mm
embed       ``facescan.recognition.smacof`` / ``spherical``   points in R^3, S^3, S^2 or R^2
=========== ================================================= ==========================================

`canonize` composes them and records each stage's wall time (``time.perf_counter``) in
``form.meta['timings']`` (seconds). ``method='rigid'`` stops after the crop: its
"canonical form" is the crop itself (points = surface points), which is what the rigid
ICP baseline compares.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm

METHODS = ("r3", "s3", "s2", "r2", "rigid")
DEFAULT_RADIUS = {"s3": 100.0, "s2": 100.0}  # mm; least embedding error on db30 (the paper's best was 75 mm)


@dataclass
class StageTimer:
    """Wall-clock seconds per named stage (``time.perf_counter``)."""

    timings: dict = field(default_factory=dict)

    def run(self, name: str, function, *args, **kwargs):
        start = time.perf_counter()
        result = function(*args, **kwargs)
        self.timings[name] = self.timings.get(name, 0.0) + time.perf_counter() - start
        return result


# ------------------------------------------------------------------------------------- stages
def clean_stage(surface: Surface, **options) -> Surface:
    """Spike removal, hole filling and smoothing (validates the scan: NaNs, units, size)."""
    from facescan.recognition.clean import clean
    return clean(surface, **options)


def landmarks_stage(surface: Surface):
    """Nose tip, sellion and lip contour of a cleaned surface."""
    from facescan.recognition.landmarks import find_landmarks
    return find_landmarks(surface)


def crop_stage(surface: Surface, landmarks, *, n_points: int = 2500, **options):
    """Geodesic-mask crop, isotropic remesh to about `n_points`, lip cut: a `FaceCrop`."""
    from facescan.recognition.mask import crop_face
    return crop_face(surface, landmarks, n_points=n_points, **options)


def geodesics_stage(crop_surface: Surface) -> np.ndarray:
    """(n, n) float64 mm: all-pairs geodesic distances on the cropped face."""
    from facescan.recognition.geodesics import all_pairs
    return all_pairs(crop_surface)


def embed_stage(distances: np.ndarray, *, space: str = "r3", radius: float = math.inf, iterations: int | None = None,
                tol: float | None = None, anchor: int | None = None, init: np.ndarray | None = None,
                check: bool = True):
    """Embed geodesic distances (n, n) mm into `space`; returns the embedder's `Embedding`.

    `iterations` / `tol` left at None keep each embedder's own default (SMACOF: 40 iterations,
    the paper's budget; the sphere optimizers: run to their convergence tolerance).
    `check=False` skips the Euclidean embedder's pass of distance-matrix checks: only for a
    matrix straight from `geodesics_stage` (symmetric, finite, zero diagonal by construction).
    """
    options = {k: v for k, v in dict(iterations=iterations, tol=tol, init=init).items() if v is not None}
    if space in ("r3", "r2") or (space in ("s3", "s2") and math.isinf(radius)):
        # R -> inf is the Euclidean limit of the spheres (the sweep's right end).
        from facescan.recognition.smacof import embed_euclidean
        dim = 2 if space in ("r2", "s2") else 3
        return embed_euclidean(distances, dim=dim, check=check, **options)
    if space == "s3":
        from facescan.recognition.spherical import embed_s3
        return embed_s3(distances, radius=radius, **options)
    if space == "s2":
        from facescan.recognition.spherical import embed_s2
        if anchor is None:
            raise FacescanError("an S^2 embedding needs the nose tip as its anchor, and the crop has none")
        return embed_s2(distances, radius=radius, anchor=int(anchor), **options)
    raise FacescanError(f"unknown embedding space {space!r}; expected one of r3, s3, s2, r2")


# ------------------------------------------------------------------------------------- composition
def orient_stage(surface: Surface, frame: str = "auto") -> Surface:
    """The surface in the camera frame the later stages expect (`facescan.recognition.orientation.orient`).

    ``frame='auto'`` keeps a surface whose meta states the camera frame (facescan's
    scans) or the face model's frame, or states none (a `Surface` built in code), and
    estimates the orientation of any other ('unknown': a mesh file from another tool,
    `facescan.geometry.mesh_formats.read_mesh`; 'y-up', 'z-up'). 'camera', 'y-up' and
    'z-up' are taken as given.
    """
    from facescan.recognition.orientation import orient
    stated = surface.meta.get("frame")
    if frame == "auto" and stated in (None, "camera", "model"):
        return surface
    return orient(surface, frame=frame)


def crop_scan(surface: Surface, *, n_points: int = 2500, timer: StageTimer | None = None,
              clean_options: dict | None = None, crop_options: dict | None = None, frame: str = "auto"):
    """orient -> clean -> find_landmarks -> crop_face, timed into `timer`. Returns (crop, landmarks).

    The orientation estimate, when one was made, is in ``crop.meta['orientation']``.
    """
    timer = timer or StageTimer()
    if not isinstance(surface, Surface):
        raise FacescanError(f"canonize takes a Surface, got {type(surface).__name__}")
    oriented = timer.run("orient", orient_stage, surface, frame)
    if oriented is not surface:
        surface = oriented
    else:
        timer.timings.pop("orient", None)
    cleaned = timer.run("clean", clean_stage, surface, **(clean_options or {}))
    landmarks = timer.run("landmarks", landmarks_stage, cleaned)
    crop = timer.run("crop", crop_stage, cleaned, landmarks, n_points=n_points, **(crop_options or {}))
    if "orientation" in surface.meta and isinstance(getattr(crop, "meta", None), dict):
        crop.meta["orientation"] = surface.meta["orientation"]
    return crop, landmarks


def canonize(surface: Surface, *, space: str = "r3", radius: float | None = None, n_points: int = 2500,
             iterations: int | None = None, tol: float | None = None, clean_options: dict | None = None,
             crop_options: dict | None = None, frame: str = "auto") -> CanonicalForm:
    """The canonical form of a face scan.

    Parameters
    ----------
    surface : Surface
        A face scan in mm, e.g. from `facescan.geometry.mesh_formats.read_mesh` or
        `RangeGrid.to_surface`; not in the camera frame, it is oriented first (`orient_stage`).
    space : {'r3', 's3', 's2', 'r2', 'rigid'}
        Embedding space; 'rigid' keeps the crop itself (no geodesics, no embedding).
    radius : float, mm
        Sphere radius for 's3'/'s2' (default 100 mm); ``inf`` gives the Euclidean limit.
    n_points : int
        Target number of points of the remeshed crop.
    iterations, tol : int or None, float or None
        Optimizer budget or convergence tolerance; None keeps the embedder's default
        (SMACOF: the paper's 40 iterations; S^3/S^2: run to convergence).
    frame : {'auto', 'camera', 'y-up', 'z-up'}
        The surface's axes (see `orient_stage`).

    Returns
    -------
    CanonicalForm
        ``meta['timings']`` holds seconds per stage (clean, landmarks, crop, geodesics, embed, total).
    """
    if space not in METHODS:
        raise FacescanError(f"unknown canonization method {space!r}; expected one of {', '.join(METHODS)}")
    if radius is None:
        radius = DEFAULT_RADIUS.get(space, math.inf)
    radius = float(radius)
    if not radius > 0:
        raise FacescanError(f"the embedding radius must be > 0 mm (or inf), got {radius}")
    if space in ("r3", "r2", "rigid"):
        radius = math.inf
    timer = StageTimer()
    start = time.perf_counter()
    crop, landmarks = crop_scan(surface, n_points=n_points, timer=timer, clean_options=clean_options,
                                crop_options=crop_options, frame=frame)
    embedding = None
    if space != "rigid":
        distances = timer.run("geodesics", geodesics_stage, crop.surface)
        # all_pairs just built the matrix: symmetric, finite and zero-diagonal by construction.
        embedding = timer.run("embed", embed_stage, distances, space=space, radius=radius, iterations=iterations,
                              tol=tol, anchor=dict(crop.landmarks).get("nose_tip"), check=False)
    timer.timings["total"] = time.perf_counter() - start
    form = assemble_form(crop, landmarks, embedding, space=space, radius=radius, timings=timer.timings,
                         source_meta=surface.meta)
    if "orientation" in getattr(crop, "meta", {}):
        form.meta["orientation"] = _jsonable(crop.meta["orientation"])
    return form


def _finite(value):
    try:
        value = float(value)
    except (TypeError, ValueError):
        return None
    return value if math.isfinite(value) else None


def _jsonable(value):
    """Keep only what JSON can hold (numbers, strings, lists, dicts); arrays become lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist() if value.size <= 64 else f"array{list(value.shape)}"
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, (int, float, str, bool)) or value is None:
        return value
    return str(value)


def assemble_form(crop, landmarks, embedding, *, space: str, radius: float, timings: dict | None = None,
                  source_meta: dict | None = None) -> CanonicalForm:
    """The `CanonicalForm` of a crop and its embedding (`embedding` None: the rigid crop itself).

    Split out of `canonize` so a streaming pipeline can run the geodesics and the
    embedding as stages of their own and still build the same form.
    """
    crop_surface = crop.surface
    crop_landmarks = {str(k): int(v) for k, v in dict(crop.landmarks).items()}
    meta = dict(source=dict(source_meta if source_meta is not None else crop_surface.meta),
                n_points=int(crop_surface.n_vertices), mouth_open=bool(getattr(landmarks, "mouth_open", False)),
                lip_cut=np.asarray(getattr(crop, "lip_cut", []), dtype=np.int64).tolist(),
                crop=_jsonable(getattr(crop, "meta", {})), method=space)
    radius = float(radius)
    if embedding is None:
        points, stress, used, converged, stored_space = crop_surface.vertices, 0.0, 0, True, "r3"
    else:
        points = np.asarray(embedding.points, dtype=np.float64)
        stress = float(getattr(embedding, "stress", math.nan))
        used = int(getattr(embedding, "iterations", 0))
        converged = bool(getattr(embedding, "converged", False))
        stored_space = ("r3" if space == "s3" and math.isinf(radius)
                        else "r2" if space == "s2" and math.isinf(radius) else space)
        meta.update(stress_kind=str(getattr(embedding, "stress_kind", "normalized")),
                    stress_raw=_finite(getattr(embedding, "raw_stress", None)),
                    stress_d=_finite(getattr(embedding, "stress_d", None)))
    meta.update(converged=converged, timings=dict(timings or {}))
    return CanonicalForm(points=points, faces=crop_surface.faces, space=stored_space, radius=radius,
                         surface_points=crop_surface.vertices, albedo=crop_surface.albedo,
                         landmarks=crop_landmarks, stress=stress, iterations=used, meta=meta)
