"""Matchers for S^3 canonical forms beyond moments: ICP in the tangent space at the nose tip (whole crop or disc).

The isometries of the 3-sphere are O(4). Those that keep the nose tip where it is act on the
tangent space at the nose tip as O(3), and the logarithmic map there,

    log_n(x) = R * arc(n, x) * (x - <n, x> n) / |x - <n, x> n|     (unit n, x; mm),

turns them into rotations and reflections of R^3 about the origin. So two S^3 forms of the same face
that differ by a sphere isometry (and a small slide of the nose tip) become two R^3 point sets that
an R^3 rigid alignment matches. The log map is exact along geodesics from the nose tip; elsewhere
it distorts by O((arc / R)^2), the same for every face at one radius, which is what a matcher needs.

Names (registered into `facescan.recognition.matchers.MATCHERS` by `register_sphere_matchers`):

============  =====  =====================================================================================
's3-aligned'  s3     the whole crop's S^3 form, log-mapped at the nose tip, compared by the R^3 'aligned'
                     ICP (trimmed point-to-plane, landmark frame and its mirror image)
's3-disc'     s3     the geodesic disc of 55 mm around the nose tip (distances measured on the crop)
                     re-embedded in S^3 at the form's radius from the crop's S^3 points, then as
                     's3-aligned': the S^3 counterpart of the R^3 'disc' matcher, so that the two
                     spaces are compared with the same matcher
============  =====  =====================================================================================
"""

from __future__ import annotations

import math

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm, Signature
from facescan.recognition.matcher_base import check_made_by
from facescan.recognition.regions import geodesic_disc, restrict_form

DISC_RADIUS = 55.0  # mm, as the R^3 'disc' matcher


def log_map(points: np.ndarray, anchor: int, *, radius: float) -> np.ndarray:
    """Logarithmic map of points on the sphere |x| = radius (R^4, any dim) at points[anchor] into R^(dim-1).

    Parameters
    ----------
    points : (n, k) float64, mm, on |x| = radius
    anchor : int, the tangent point (the nose tip)
    radius : float, mm

    Returns
    -------
    (n, k - 1) float64, mm: coordinates in an orthonormal basis of the tangent space at the anchor;
    |log(x)| is the arc length from the anchor.
    """
    X = np.asarray(points, dtype=np.float64)
    if not (math.isfinite(radius) and radius > 0):
        raise FacescanError(f"the log map needs a finite sphere radius > 0 mm, got {radius}")
    U = X / np.linalg.norm(X, axis=1, keepdims=True)
    n = U[anchor]
    c = np.clip(U @ n, -1.0, 1.0)
    T = U - c[:, None] * n
    s = np.linalg.norm(T, axis=1)
    arc = np.arctan2(s, c)
    scale = np.divide(arc, s, out=np.ones_like(s), where=s > 1e-15)
    V = T * scale[:, None] * radius
    # an orthonormal basis of the tangent space at n (the complement of n), fixed per anchor direction
    basis = np.linalg.svd(np.eye(len(n)) - np.outer(n, n))[0][:, : len(n) - 1]
    return V @ basis


def _tangent_form(form: CanonicalForm, points: np.ndarray | None = None, keep: np.ndarray | None = None) -> CanonicalForm:
    """The R^3 form of an S^3 form's log map at its nose tip (optionally of the sub-form on `keep`)."""
    sub = form if keep is None else restrict_form(form, keep, points=points)
    if points is not None and keep is None:
        sub = CanonicalForm(points=points, faces=form.faces, space=form.space, radius=form.radius,
                            surface_points=form.surface_points, albedo=form.albedo, landmarks=form.landmarks,
                            stress=form.stress, iterations=form.iterations, meta=form.meta)
    nose = sub.landmarks.get("nose_tip")
    if nose is None:
        raise FacescanError("the S^3 tangent matchers need the form's nose tip landmark; the form has none")
    tangent = log_map(sub.points, int(nose), radius=sub.radius)
    return CanonicalForm(points=tangent, faces=sub.faces, space="r3", radius=math.inf,
                         surface_points=sub.surface_points, albedo=sub.albedo, landmarks=sub.landmarks,
                         stress=sub.stress, iterations=sub.iterations, meta=dict(sub.meta))


def s3_disc_form(form: CanonicalForm, radius: float = DISC_RADIUS, *, tol: float = 1e-5,
                 iterations: int = 300) -> tuple[np.ndarray, np.ndarray]:
    """The geodesic disc of `radius` mm around the nose tip re-embedded in S^3 at the form's radius.

    Returns (keep (k,) int64 vertex indices into the form, points (k, 4) float64 mm on |x| = form.radius).
    """
    from facescan.geometry.surface import Surface
    from facescan.recognition.geodesics import distances_from
    from facescan.recognition.spherical import embed_s3
    keep = geodesic_disc(form, radius)
    D = distances_from(Surface(vertices=form.surface_points, faces=form.faces), keep)[:, keep]
    D = 0.5 * (D + D.T)  # fast marching is not exactly symmetric
    np.fill_diagonal(D, 0.0)
    embedding = embed_s3(D, radius=form.radius, init=form.points[keep], tol=tol, iterations=iterations)
    return keep, np.asarray(embedding.points, dtype=np.float64)


class TangentMatcher:
    """An R^3 matcher applied to the log map of an S^3 form at its nose tip (see the module docstring).

    Duck-typed like `facescan.recognition.matcher_base.Matcher` (name, space, trainable, signature, dissimilarity,
    fit); the R^3 matcher it applies, `base`, is handed in by the registry (`matchers.MATCHERS`), so this
    module sits below the matchers module and imports nothing from it.
    """

    space = "s3"
    trainable = False

    def __init__(self, name: str, *, disc: bool, base, core_radius: float = DISC_RADIUS):
        self.name, self.disc, self.core_radius = name, bool(disc), float(core_radius)
        self.base = base
        self.costly_signature = self.disc  # evaluation computes such signatures in worker processes
        self._bases: dict = {}

    def fit(self, signatures, labels) -> None:
        """Nothing to learn."""

    def signature(self, form: CanonicalForm) -> Signature:
        if not isinstance(form, CanonicalForm):
            raise FacescanError(f"matcher '{self.name}' needs a CanonicalForm, got {type(form).__name__}")
        if form.space != "s3":
            raise FacescanError(f"matcher '{self.name}' compares s3 canonical forms; this form is in {form.space} "
                                "(canonize with space='s3')")
        if self.disc:
            keep, points = s3_disc_form(form, self.core_radius)
            tangent = _tangent_form(form, points=points, keep=keep)
        else:
            tangent = _tangent_form(form)
        s = self.base.signature(tangent)
        meta = dict(s.meta, base=s.matcher, disc=self.disc, core_radius=self.core_radius, radius=form.radius)
        return Signature(self.name, s.values, meta=meta)

    def _base_signature(self, s: Signature) -> Signature:
        hit = self._bases.get(id(s))
        if hit is None or hit[0] is not s:
            if len(self._bases) > 4096:
                self._bases.clear()
            hit = self._bases[id(s)] = (s, Signature(s.meta["base"], s.values, meta=s.meta))
        return hit[1]

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        check_made_by(self.name, a, b)
        if a.meta.get("radius") != b.meta.get("radius"):
            raise FacescanError(f"'{self.name}' signatures of different sphere radii ({a.meta.get('radius')} vs "
                                f"{b.meta.get('radius')} mm); canonize every face at one radius")
        return self.base.dissimilarity(self._base_signature(a), self._base_signature(b))

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_bases"] = {}
        return state


def register_sphere_matchers(registry: dict) -> None:
    """Add 's3-aligned' and 's3-disc' to a matcher registry (name -> factory of keyword options).

    Both apply the registry's 'aligned' matcher (made with the keyword options) in the tangent space;
    `core_radius` is the disc's.
    """
    def factory(name: str, disc: bool):
        def make(core_radius: float = DISC_RADIUS, **options):
            return TangentMatcher(name, disc=disc, base=registry["aligned"](**options), core_radius=core_radius)
        return make
    registry.setdefault("s3-aligned", factory("s3-aligned", False))
    registry.setdefault("s3-disc", factory("s3-disc", True))
