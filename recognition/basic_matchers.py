"""Matchers that compare one signature of one form: moments, ICP, geodesic discs, spherical harmonics.

Each is a `Matcher` (`facescan.recognition.matcher_base`); `facescan.recognition.matchers`
names them and says which to use.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Sequence

import numpy as np

from facescan.errors import FacescanError
from facescan.geometry.measures import vertex_normals
from facescan.recognition.alignment import REFLECTION_3, align, signed_permutations
from facescan.recognition.canonical import CanonicalForm, Signature
from facescan.recognition.canonical_image import canonical_image
from facescan.recognition.harmonics import alm_magnitudes, band_energies, sh_transform
from facescan.recognition.icp import IcpTarget, icp, icp_batch, rotations_about_axes, subsample_indices
from facescan.recognition.matcher_base import Matcher, squared_distances
from facescan.recognition.moments import MomentOptions, moment_orbit, moment_signature
from facescan.recognition.regions import disc_form


# ----------------------------------------------------------------------------------------------
# moments
# ----------------------------------------------------------------------------------------------
class MomentMatcher(Matcher):
    """Moment signatures (eq. 5-7) minimized over the alignment's ambiguity group."""

    def __init__(self, name: str, space: str, **options):
        self.name, self.space = name, space
        self.options = MomentOptions(**options).validate()

    def signature(self, form: CanonicalForm) -> Signature:
        self._check_form(form)
        values, alignment = moment_signature(form.points, form.faces, space=form.space, landmarks=form.landmarks,
                                             options=self.options)
        return Signature(self.name, values, meta=dict(options=asdict(self.options), alignment=alignment.mode,
                                                      dim=form.points.shape[1],
                                                      principal_ratio=float(alignment.principal_values[1] /
                                                                            alignment.principal_values[0])))

    def _group(self, a: Signature, b: Signature) -> np.ndarray:
        if a.meta["alignment"] != b.meta["alignment"]:
            raise FacescanError(f"'{self.name}' signatures aligned differently ({a.meta['alignment']} vs "
                                f"{b.meta['alignment']}): give every form its landmarks, or use alignment='pca'")
        g3 = np.stack([np.eye(3), REFLECTION_3]) if a.meta["alignment"] == "landmarks" else signed_permutations(3)
        dim = a.meta["dim"]
        if dim == 3:
            return g3
        group = np.zeros((len(g3), dim, dim))
        group[:, :3, :3] = g3
        group[:, 3:, 3:] = np.eye(dim - 3)
        return group

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        return float(self.matrix([a], [b])[0, 0])

    def matrix(self, probes: Sequence[Signature], gallery: Sequence[Signature]) -> np.ndarray:
        """(P, G) eq. 5 minimized over the group, vectorized."""
        for s in list(probes) + list(gallery):
            self._check_pair(s, probes[0])
        group = self._group(probes[0], gallery[0]) if probes and gallery else None
        for s in list(probes) + list(gallery):
            self._group(s, probes[0])
        if group is None:
            return np.zeros((len(probes), len(gallery)))
        o = self.options
        dim = probes[0].meta["dim"]
        P = np.stack([s.values for s in probes])
        orbits = np.stack([moment_orbit(s.values, group, dim=dim, order=o.order, min_order=o.min_order)
                           for s in gallery])  # (G, g, K)
        d = ((P[:, None, None, :] - orbits[None]) ** 2).sum(-1)  # (P, G, g)
        return d.min(-1)


# ----------------------------------------------------------------------------------------------
# ICP
# ----------------------------------------------------------------------------------------------
class IcpMatcher(Matcher):
    """Trimmed point-to-plane ICP between subsampled point sets in their landmark frames.

    Options: points (subsample size carried by the signature), source_points (the moving side's subsample of
    those, 0 = all; the fixed side always uses all `points`), trim, iterations, tolerance (mm),
    coarse_points and coarse_iterations (the multi-start stage, all starts in one batch),
    start_angles (deg) about start_axes (frame axes; 2 = the face normal, the least certain one),
    reflections (also start from the mirror image), symmetric (average the a->b RMS with a short
    b->a refinement, back_iterations, started from the inverse transform).
    """

    def __init__(self, name: str, space: str, *, use_surface: bool, reflections: bool, points: int = 600,
                 trim: float = 0.85, iterations: int = 12, coarse_points: int = 150, coarse_iterations: int = 6,
                 start_angles: tuple = (-15.0, 15.0), start_axes: tuple = (2,), back_iterations: int = 6,
                 tolerance: float = 1e-3, symmetric: bool = True, source_points: int = 0):
        self.name, self.space = name, space
        self.use_surface = use_surface
        self.options = dict(points=int(points), trim=float(trim), iterations=int(iterations),
                            coarse_points=int(coarse_points), coarse_iterations=int(coarse_iterations),
                            start_angles=[float(a) for a in start_angles], start_axes=[int(a) for a in start_axes],
                            back_iterations=int(back_iterations), tolerance=float(tolerance),
                            reflections=bool(reflections), symmetric=bool(symmetric), source_points=int(source_points))
        base = rotations_about_axes(tuple(start_angles), tuple(start_axes))
        self._starts = np.concatenate([base, base @ REFLECTION_3]) if reflections else base

    def signature(self, form: CanonicalForm) -> Signature:
        self._check_form(form)
        pts = form.surface_points if self.use_surface else form.points
        if pts.shape[1] != 3:
            raise FacescanError(f"'{self.name}' works on 3D points, got {pts.shape[1]}D")
        alignment = align(pts, faces=form.faces, space="r3", landmarks=form.landmarks)
        aligned = alignment.apply(pts)
        normals = vertex_normals(pts, form.faces) @ alignment.frame.T
        keep = subsample_indices(len(pts), self.options["points"])
        values = np.concatenate([aligned[keep].ravel(), normals[keep].ravel()])
        return Signature(self.name, values, meta=dict(options=self.options, n=len(keep), alignment=alignment.mode))

    def _unpack(self, s: Signature):
        key = id(s)
        cache = self.__dict__.setdefault("_cache", {})
        hit = cache.get(key)
        if hit is not None and hit[0] is s:
            return hit[1]
        n = s.meta["n"]
        pts = s.values[: 3 * n].reshape(n, 3)
        nrm = s.values[3 * n:].reshape(n, 3)
        coarse = subsample_indices(n, self.options["coarse_points"], seed=1)
        # the source side may be a subsample of the (dense) target side: the cost follows the source,
        # the accuracy of the nearest neighbours the target
        source = pts[subsample_indices(n, self.options["source_points"], seed=2)] if self.options["source_points"] else pts
        packed = (source, IcpTarget.build(pts, nrm), pts[coarse])
        if len(cache) > 4096:
            cache.clear()
        cache[key] = (s, packed)
        return packed

    def _one_way(self, src, src_coarse, target: IcpTarget, starts) -> tuple[float, np.ndarray, np.ndarray]:
        o = self.options
        # frames are centred, so every start is a rotation about the centroid; all starts run at once
        rr, tt, rms, _ = icp_batch(src_coarse, target, starts, np.zeros((len(starts), 3)),
                                   iterations=o["coarse_iterations"], trim=o["trim"], tolerance=o["tolerance"])
        best = int(np.argmin(rms))
        res = icp(src, target, rotation=rr[best], translation=tt[best], iterations=o["iterations"], trim=o["trim"],
                  tolerance=o["tolerance"])
        return res.rms, res.rotation, res.translation

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        self._check_pair(a, b)
        if a.meta["alignment"] != b.meta["alignment"]:
            raise FacescanError(f"'{self.name}' signatures aligned differently; give every form its landmarks")
        pa, ta, ca = self._unpack(a)
        pb, tb, cb = self._unpack(b)
        starts = self._starts
        if a.meta["alignment"] == "pca":  # no landmark frame: search every axis order and sign
            starts = signed_permutations(3) if self.options["reflections"] else \
                signed_permutations(3)[np.linalg.det(signed_permutations(3)) > 0]
        rms_ab, r, t = self._one_way(pa, ca, tb, starts)
        if not self.options["symmetric"]:
            return rms_ab
        # b -> a starts from the inverse of the a -> b solution: a short refinement, no search
        r_inv = r.T
        back = icp(pb, ta, rotation=r_inv, translation=-r_inv @ t, iterations=self.options["back_iterations"],
                   trim=self.options["trim"], tolerance=self.options["tolerance"])
        return 0.5 * (rms_ab + back.rms)


# ----------------------------------------------------------------------------------------------
# geodesic discs: a stable core around a landmark
# ----------------------------------------------------------------------------------------------


class DiscMatcher(Matcher):
    """A matcher applied to a geodesic disc around a landmark (`disc_form`: nose tip or sellion) instead of the whole crop.

    ``reembed=False`` keeps the disc's points of the whole crop's form; ``reembed=True`` embeds
    the disc's own geodesic distances again (a canonical form the mask border cannot move), which
    costs a SMACOF run per signature.
    """

    def __init__(self, name: str, base: Matcher, *, core_radius: float = 55.0, reembed: bool = False,
                 centre: str = "nose_tip"):
        self.name, self.space, self.base, self.centre = name, base.space, base, str(centre)
        self.core_radius, self.reembed = float(core_radius), bool(reembed)
        self.costly_signature = self.reembed  # evaluation computes such signatures in worker processes

    def signature(self, form: CanonicalForm) -> Signature:
        self._check_form(form)
        s = self.base.signature(disc_form(form, self.core_radius, reembed=self.reembed, centre=self.centre))
        meta = dict(s.meta, core_radius=self.core_radius, reembed=self.reembed, centre=self.centre, base=s.matcher)
        return Signature(self.name, s.values, meta=meta)

    def _base(self, s: Signature) -> Signature:
        # one base signature per disc signature, so the base matcher's per-signature caches (ICP targets) hit
        cache = self.__dict__.setdefault("_bases", {})
        hit = cache.get(id(s))
        if hit is None or hit[0] is not s:
            if len(cache) > 4096:
                cache.clear()
            hit = cache[id(s)] = (s, Signature(s.meta["base"], s.values, meta=s.meta))
        return hit[1]

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        self._check_pair(a, b)
        return self.base.dissimilarity(self._base(a), self._base(b))


class DiscVectorMatcher(DiscMatcher):
    """`DiscMatcher` over a base with a vectorized `matrix` (moments)."""

    def matrix(self, probes, gallery) -> np.ndarray:
        return self.base.matrix([self._base(s) for s in probes], [self._base(s) for s in gallery])


# ----------------------------------------------------------------------------------------------
# spherical harmonics
# ----------------------------------------------------------------------------------------------
class ShMatcher(Matcher):
    """|a_lm| (kind 'alm') or ||a_l|| (kind 'band') of the spherical canonical image; eq. 19 dissimilarity."""

    space = "s2"

    def __init__(self, name: str, *, kind: str, band_limit: int = 32, fill: str = "zero", lmax_used: int | None = None):
        if kind not in ("alm", "band"):
            raise FacescanError(f"SH signature kind must be 'alm' or 'band', got {kind!r}")
        self.name, self.kind = name, kind
        self.options = dict(kind=kind, band_limit=int(band_limit), fill=fill)
        self._transform = sh_transform(int(band_limit))

    def image(self, form: CanonicalForm) -> tuple[np.ndarray, np.ndarray]:
        """The canonical image (nlat, nlon) and its face mask on this matcher's grid."""
        return canonical_image(form, self._transform.grid, fill=self.options["fill"])

    def signature(self, form: CanonicalForm) -> Signature:
        self._check_form(form)
        image, inside = self.image(form)
        alm = self._transform.analyze(image)
        values = alm_magnitudes(alm) if self.kind == "alm" else band_energies(alm)
        return Signature(self.name, values, meta=dict(options=self.options, coverage=float(inside.mean()),
                                                      radius=form.radius))

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        self._check_pair(a, b)
        return float(((a.values - b.values) ** 2).sum())

    def matrix(self, probes, gallery) -> np.ndarray:
        for s in list(probes) + list(gallery):
            self._check_pair(s, probes[0])
        return squared_distances(np.stack([s.values for s in probes]), np.stack([s.values for s in gallery]))
