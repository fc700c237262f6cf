"""Regions of a canonical form that matchers compare: geodesic discs around a landmark, and sub-forms.

A disc measured geodesically on the cropped surface is the same patch of skin
whatever an expression does to the mask border, so the matchers that need a
stable core (the rigid and disc matchers, the S^3 tangent matchers) cut it here.
"""

from __future__ import annotations

import numpy as np

from facescan.errors import FacescanError
from facescan.geometry.surface import Surface
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.geodesics import distances_from
from facescan.recognition.smacof import embed_euclidean


def geodesic_disc(form: CanonicalForm, radius: float, *, centre: str = "nose_tip") -> np.ndarray:
    """Indices (k,) int64 of the form's vertices within geodesic `radius` (mm) of a landmark (`centre`) on the crop.

    The distances are measured on the cropped surface (``form.surface_points``), so the disc is
    the same patch of skin whatever the expression does to the mask border (near-isometry).
    """
    if centre not in form.landmarks:
        raise FacescanError(f"a geodesic core needs the form's {centre.replace('_', ' ')} landmark; the form has none")
    if not radius > 0:
        raise FacescanError(f"core radius must be > 0 mm, got {radius}")
    d = distances_from(Surface(vertices=form.surface_points, faces=form.faces), [int(form.landmarks[centre])])[0]
    keep = np.flatnonzero(d <= radius)
    # the frame's landmarks stay in even when a misplaced sellion lies outside the disc
    keep = np.union1d(keep, [int(form.landmarks[k]) for k in ("nose_tip", "sellion") if k in form.landmarks])
    if len(keep) < 50:
        raise FacescanError(f"only {len(keep)} crop vertices lie within {radius:g} mm of the {centre.replace('_', ' ')}; "
                            "give a larger core radius")
    return keep


def restrict_form(form: CanonicalForm, keep: np.ndarray, points: np.ndarray | None = None) -> CanonicalForm:
    """The sub-form on vertices `keep` (triangles with all three corners kept), landmarks re-indexed.

    `points` (len(keep), dim) replaces the embedded coordinates (a re-embedding of the disc).
    """
    remap = -np.ones(len(form.points), dtype=np.int64)
    remap[keep] = np.arange(len(keep))
    faces = remap[form.faces]
    faces = faces[(faces >= 0).all(1)]
    landmarks = {k: int(remap[v]) for k, v in form.landmarks.items() if remap[v] >= 0}
    return CanonicalForm(points=form.points[keep] if points is None else points, faces=faces, space=form.space,
                         radius=form.radius, surface_points=form.surface_points[keep],
                         albedo=None if form.albedo is None else form.albedo[keep], landmarks=landmarks,
                         stress=form.stress, iterations=form.iterations, meta=dict(form.meta))


def disc_form(form: CanonicalForm, radius: float, *, reembed: bool, tol: float = 1e-6,
              iterations: int = 1000, centre: str = "nose_tip") -> CanonicalForm:
    """The geodesic disc of `radius` mm around the nose tip as a form of its own.

    reembed=False keeps the disc's points of the whole crop's embedding (ICP on a stable core);
    reembed=True embeds the disc's own geodesic distances (measured on the whole crop, so paths
    may leave the disc) by SMACOF run to convergence (`tol`), starting from the crop's embedding:
    a canonical form that the mask border cannot move.
    """
    if form.space != "r3":
        raise FacescanError(f"geodesic discs are made of R^3 forms, got a '{form.space}' form")
    keep = geodesic_disc(form, radius, centre=centre)
    if not reembed:
        return restrict_form(form, keep)
    sub = restrict_form(form, keep)
    D = distances_from(Surface(vertices=form.surface_points, faces=form.faces), keep)[:, keep]
    D = 0.5 * (D + D.T)  # fast marching is not exactly symmetric
    embedding = embed_euclidean(D, iterations=iterations, tol=tol, init=form.points[keep] - form.points[keep].mean(0))
    return restrict_form(form, keep, points=np.asarray(embedding.points, dtype=np.float64)) if len(sub.faces) else sub
