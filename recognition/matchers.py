"""Matchers: signatures of canonical forms and their dissimilarities, by name (the recognition stage 6).

Every matcher has a `name`, the model `space` its forms live in ('r3', 's3', 's2', or 'rigid' for
the cropped surfaces themselves), and three methods::

    signature(form: CanonicalForm) -> Signature
    dissimilarity(a: Signature, b: Signature) -> float       # >= 0, small = same face
    fit(signatures, labels) -> None                          # training split only; no-op unless trainable

Names (`MATCHERS`, `get_matcher(name, **options)`):

==================  =====  ==============================================================================
'moments'           r3     paper eq. 5-6: point moments of the aligned canonical form
'moments-mesh'      r3     paper eq. 7: triangle-area-weighted moments of the aligned canonical mesh
'aligned'           r3     trimmed point-to-plane ICP between canonical forms, started from the landmark
                           frame and its mirror image (the reflection is an isometry of R^3); RMS in mm
'rigid-icp'         rigid  the paper's baseline: trimmed ICP between the cropped surfaces themselves
                           (no reflection: a mirrored face is another face)
's3-moments'        s3     eq. 7 applied to the R^4 coordinates of an S^3 form in its reference frame
'sh-alm'            s2     |a_lm| of the spherical canonical image (eq. 17-19)
'sh-band'           s2     band energies ||a_l|| (eq. 23)
'rigid-core'        rigid  'rigid-icp' restricted to the geodesic disc of 55 mm around the nose tip (on the crop)
'aligned-core'      r3     'aligned' on the same disc's points of the whole crop's canonical form
'disc'              r3     canonical form of the disc itself: its geodesic distances (measured on the crop)
                           re-embedded by SMACOF to convergence, then compared as 'aligned' does
'disc-moments'      r3     the paper's point moments (eq. 5-6) of that disc canonical form ('-mesh': eq. 7)
'rigid-upper'       rigid  'rigid-icp' on the geodesic disc of 45 mm around the sellion (nose bridge, eyes,
                           brows: away from cheeks and mouth, which puffing and smiling stretch)
'disc-upper'        r3     'disc' on that sellion disc
'rigid-lts'         rigid  'rigid-icp' on the whole crop, every point (up to RIGID_POINTS = 4000, not a 600-point subsample),
                           fitted and scored on its best-matching 40 % (least trimmed squares): the part of the
                           face the expression moved least, wherever it is, so no fixed region has to be guessed
'fusion-rigid'      rigid  'rigid-upper' + 'rigid-lts', each probe's scores normalized over the gallery (median,
                           MAD), equal weights, normalized again (`CohortFusionMatcher`): the best system on db30;
                           needs a gallery of >= 3 signatures (no pairwise score)
'rerank-rigid'      rigid  'rigid-upper' over the gallery, its best 3 re-ordered by 'rigid-lts' + 'rigid-upper' (mm)
                           (`RerankMatcher`): G cheap pairs + 3 costly ones per probe; scores on the
                           normalized 'rigid-upper' scale; needs a gallery of >= 3 signatures
'lda:NAME'          any    NAME's signature, compared in the discriminant subspace learned by `fit`
                           (Fisher LDA after PCA); 'pca:NAME' projects on the leading principal axes
                           (the paper's "weights found from a training set by PCA")
'fusion:A+B[*w]...' any    weighted sum of the components' dissimilarities, each normalized by the
                           median and MAD of its impostor dissimilarities on the training split (`fit`);
                           unfitted, `dissimilarity_matrix` normalizes each probe's row instead
==================  =====  ==============================================================================

Which R^3 matcher is best: on development forms (8 ICT subjects incl. one twin, neutral gallery,
5 expressions each, 80 mm geodesic crop, ~1700 points, heat geodesics, 150 SMACOF iterations, no
pose change or scan noise) rank-1 error / EER were: 'aligned' 15 % / 17.5 %, 'moments-mesh'
30 % / 22 %, 'moments' 42 % / 28 %, against 'rigid-icp' 2.5 % / 3 %. On scans (db30, 30 subjects incl.
3 twin pairs, neutral gallery, expressions 1-3, 1500 points, virtual scanner with pose and defects) the
whole-crop forms did far worse ('aligned' 66.7 % / 26.7 %, 'moments' 78.9 % / 36.8 %) because the mask
border moves with the expression and the resampling; the disc forms do not see the border: 'disc'
10.0 % / 8.2 %, 'disc-moments' 61 % / 18 %, and 'rigid-core' 1.1 % / 0.3 % (H12's diagnosis,
benchmarks/bench_recognition.py). On 30 subjects x 11 expressions (330 probes, mild..extreme, incl.
puff_cheeks): 'disc' 23.9 % / 12.7 %, 'aligned' 67.0 % / 32.7 %, 'moments' 87.6 % / 43.3 %,
'rigid-icp' 20.6 % / 16.2 %, 'rigid-core' 13.0 % / 9.7 %, 'rigid-upper' 5.8 % / 4.9 %.
So `default_matcher('r3')` is 'disc'; on dev forms 'aligned' was
best; the errors come from expressions the linear model does not bend isometrically
(smile, pucker), not from alignment (rigid motion and mirroring are matched exactly, see
tests/test_matchers_faces.py).

Which rigid matcher is best: on the same 330 probes (session-1 crops), 'rigid-icp' trimmed to the
best-matching half of the crop (trim 0.5, 600 points) made 15 errors (4.5 %) against rigid-upper's 19
(5.8 %); on the hardest four expressions (puff_cheeks, smile_broad, laugh, frown_extreme; 120 probes)
rigid-icp 33 %, rigid-upper 11.7 %, trim 0.5 7.5 %, and with every crop point instead of a 600-point
subsample and trim 0.4 ('rigid-lts') 4.2 %, twins taken for their twin 2 (was 7). A sparse target
costs the twins most: 12 of 66 twin probes went to the twin with 600 points, 4-6 with all points.
So `default_matcher('rigid')` is 'rigid-lts'. Fused with 'rigid-upper' (per-probe normalized scores,
cross-validated weights, `evaluation.cross_validated_fusion`) the errors left are nearly all twins.

Twins (session 3, db30 crops of N = 1500, landmark frame, 6 mm bins): the twin's neutral differs from
the subject's by 0.37 mm RMS on the forehead and brows, 0.56 on the eyes and nose bridge, 0.67 on nose
and cheeks, 0.98 around the mouth and 0.73 on the chin, while expressions leave median residuals after
rigid-lts alignment of 0.12, 0.19, 0.30, 0.60 and 1.68 mm there: the upper face separates twins
(signal/noise about 3) and the lower face, where they differ most, is swamped by the expression (0.4
on the chin). What helped was density: on the 156 twin probes rigid-lts took 10 for the twin on crops
of N = 1500 and 6 on N = 2500 (trim 0.3: 9, 0.5: 10; a common-frame differential test against both
candidates: 7-17 by its selection rule, not better). Hence `RIGID_POINTS`.

`dissimilarity_matrix(matcher, probes, gallery)` fills a (P, G) matrix, vectorized for vector
signatures. Signatures carry the options they were made with in ``meta``; comparing signatures of
different matchers or options raises `FacescanError`.
"""

from __future__ import annotations

from dataclasses import asdict
from typing import Callable, Sequence

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.alignment import REFLECTION_3, align, signed_permutations
from facescan.recognition.canonical import CanonicalForm, Signature
from facescan.recognition.canonical_image import canonical_image
from facescan.recognition.harmonics import alm_magnitudes, band_energies, sh_transform
from facescan.recognition.icp import IcpTarget, icp, icp_batch, rotations_about_axes, subsample_indices, vertex_normals
from facescan.recognition.moments import MomentOptions, moment_orbit, moment_signature
from facescan.recognition.regions import disc_form, geodesic_disc, restrict_form  # noqa: F401  (re-exported)
from facescan.recognition.sphere_matchers import register_sphere_matchers


class Matcher:
    """Base class: a named signature and its dissimilarity (see the module docstring)."""

    name: str = ""
    space: str = ""
    trainable: bool = False

    def signature(self, form: CanonicalForm) -> Signature:
        raise NotImplementedError

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        raise NotImplementedError

    def fit(self, signatures: Sequence[Signature], labels: Sequence) -> None:
        """Learn from a training split (never from test subjects). Default: nothing to learn."""

    def __getstate__(self) -> dict:
        # sent to worker processes with its options; per-signature caches (KD-trees keyed by id()) stay home
        return {k: v for k, v in self.__dict__.items() if k not in ("_cache", "_bases")}

    # --- helpers shared by subclasses -------------------------------------------------------
    def _check_form(self, form: CanonicalForm) -> None:
        if not isinstance(form, CanonicalForm):
            raise FacescanError(f"matcher '{self.name}' needs a CanonicalForm, got {type(form).__name__}")
        wanted = "r3" if self.space == "rigid" else self.space
        if self.space != "rigid" and form.space != wanted:
            raise FacescanError(f"matcher '{self.name}' compares {wanted} canonical forms; this form is in "
                                f"{form.space} (canonize with space='{wanted}' or pick a {form.space} matcher)")

    def _check_pair(self, a: Signature, b: Signature) -> None:
        for s in (a, b):
            if s.matcher != self.name:
                raise FacescanError(f"signature made by matcher '{s.matcher}' given to matcher '{self.name}'")
        if a.meta.get("options") != b.meta.get("options"):
            raise FacescanError(f"'{self.name}' signatures made with different options: "
                                f"{a.meta.get('options')} vs {b.meta.get('options')}; re-enroll with one setting")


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
# stable core: a fixed-radius geodesic disc around the nose tip
# ----------------------------------------------------------------------------------------------


class DiscMatcher(Matcher):
    """A matcher applied to the geodesic disc around the nose tip (see `disc_form`) instead of the whole crop."""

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


def _disc(name: str, base: str, *, reembed: bool, core_radius: float = 55.0, centre: str = "nose_tip",
          **options) -> DiscMatcher:
    inner = MATCHERS[base](**options)
    kind = DiscVectorMatcher if hasattr(inner, "matrix") else DiscMatcher
    return kind(name, inner, core_radius=core_radius, reembed=reembed, centre=centre)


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
        return _squared_distances(np.stack([s.values for s in probes]), np.stack([s.values for s in gallery]))


def _squared_distances(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    d = (p * p).sum(1)[:, None] + (g * g).sum(1)[None, :] - 2 * p @ g.T
    return np.maximum(d, 0.0)


# ----------------------------------------------------------------------------------------------
# learned metrics
# ----------------------------------------------------------------------------------------------
class LearnedMatcher(Matcher):
    """A vector signature compared in a subspace learned on a training split: Fisher LDA ('lda') or PCA ('pca').

    `fit` centres the training signatures and keeps their principal axes: for PCA those holding
    `variance` of the variance, for LDA all up to N - C (so the within-class scatter is invertible);
    LDA then solves the generalized eigenproblem S_b v = lambda (S_w + eps) v, keeping C - 1 axes
    (within-class whitened). Dissimilarity: squared Euclidean distance of projections.
    """

    trainable = True

    def __init__(self, kind: str, base: Matcher, *, variance: float = 0.99, regularization: float = 1e-6):
        if kind not in ("lda", "pca"):
            raise FacescanError(f"learned metric kind must be 'lda' or 'pca', got {kind!r}")
        self.kind, self.base = kind, base
        self.name = f"{kind}:{base.name}"
        self.space = base.space
        self.variance, self.regularization = float(variance), float(regularization)
        self.mean = None
        self.projection = None

    def signature(self, form: CanonicalForm) -> Signature:
        s = self.base.signature(form)
        return Signature(self.name, s.values, meta=s.meta)

    def fit(self, signatures, labels) -> None:
        x = np.stack([s.values for s in signatures])
        labels = np.asarray(labels)
        if len(x) != len(labels):
            raise FacescanError(f"fit got {len(x)} signatures but {len(labels)} labels")
        classes, y = np.unique(labels, return_inverse=True)
        if len(classes) < 2:
            raise FacescanError("learning a metric needs training signatures of at least 2 subjects")
        self.mean = x.mean(0)
        xc = x - self.mean
        u, s, vt = np.linalg.svd(xc, full_matrices=False)
        var = s ** 2
        rank = int((var > var[0] * 1e-12).sum())
        if self.kind == "lda":
            # every non-degenerate axis the scatter allows: a variance cut would drop exactly the
            # low-variance axes where identity often lives
            keep = min(rank, len(x) - len(classes))
        else:
            keep = int(np.searchsorted(np.cumsum(var) / var.sum(), self.variance) + 1)
        keep = max(1, min(keep, rank))
        basis = vt[:keep].T  # (d, r)
        if self.kind == "pca":
            self.projection = basis
            return
        z = xc @ basis
        means = np.stack([z[y == c].mean(0) for c in range(len(classes))])
        within = z - means[y]
        sw = within.T @ within / len(z)
        counts = np.bincount(y)
        sb = (means * counts[:, None]).T @ means / len(z)  # z is centred, so this is the between scatter
        sw += self.regularization * np.trace(sw) / keep * np.eye(keep)
        from scipy.linalg import eigh
        evals, evecs = eigh(sb, sw)
        k = min(len(classes) - 1, keep)
        self.projection = basis @ evecs[:, ::-1][:, :k]

    def _project(self, v: np.ndarray) -> np.ndarray:
        if self.projection is None:
            raise FacescanError(f"matcher '{self.name}' must be fitted on a training split first: "
                                "matcher.fit(signatures, labels)")
        return (v - self.mean) @ self.projection

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        self._check_pair(a, b)
        return float(((self._project(a.values) - self._project(b.values)) ** 2).sum())

    def matrix(self, probes, gallery) -> np.ndarray:
        for s in list(probes) + list(gallery):
            self._check_pair(s, probes[0])
        return _squared_distances(self._project(np.stack([s.values for s in probes])),
                                  self._project(np.stack([s.values for s in gallery])))


# ----------------------------------------------------------------------------------------------
# fusion
# ----------------------------------------------------------------------------------------------
class FusionMatcher(Matcher):
    """Weighted sum of normalized component dissimilarities (score-level fusion).

    The signature is the components' values concatenated (lengths and metas in ``meta``), so the
    components must share a space (all on one CanonicalForm; 'rigid' combines with any, since
    every form carries its cropped surface). `fit` fits trainable components,
    then records the median and scaled MAD of each component's impostor (different-subject)
    dissimilarities on the training split; the fused dissimilarity is ``sum_i w_i (d_i - med_i) / mad_i``.
    Unfitted, `matrix` normalizes each probe's row of each component over the gallery instead
    (median and MAD, `evaluation.normalize_rows`). Median and MAD, not mean and std: one diverged
    ICP among the impostors would otherwise set the scale.
    """

    trainable = True

    def __init__(self, components: list[Matcher], weights: list[float]):
        spaces = {c.space for c in components}
        if "rigid" in spaces and len(spaces) > 1:
            spaces.discard("rigid")  # the rigid matcher reads surface_points, which every form carries
        if len(spaces) != 1:
            raise FacescanError(f"fusion components must share one space (one canonical form); got {sorted(spaces)}")
        self.components, self.weights = components, [float(w) for w in weights]
        self.space = spaces.pop()
        self.name = "fusion:" + "+".join(c.name if w == 1 else f"{c.name}*{w:g}" for c, w in zip(components, weights))
        self.scales = None

    def signature(self, form: CanonicalForm) -> Signature:
        parts = [c.signature(form) for c in self.components]
        return Signature(self.name, np.concatenate([p.values for p in parts]),
                         meta=dict(options=[p.meta.get("options") for p in parts], lengths=[len(p.values) for p in parts],
                                   parts=[dict(matcher=p.matcher, meta=p.meta) for p in parts]))

    def split(self, s: Signature) -> list[Signature]:
        """The component signatures inside a fusion signature."""
        if s.matcher != self.name:
            raise FacescanError(f"signature made by matcher '{s.matcher}' given to matcher '{self.name}'")
        bounds = np.cumsum([0] + s.meta["lengths"])
        return [Signature(p["matcher"], s.values[lo:hi], meta=p["meta"])
                for p, lo, hi in zip(s.meta["parts"], bounds[:-1], bounds[1:])]

    def component_matrices(self, probes, gallery) -> list[np.ndarray]:
        ps = [self.split(s) for s in probes]
        gs = [self.split(s) for s in gallery]
        return [dissimilarity_matrix(c, [p[i] for p in ps], [g[i] for g in gs]) for i, c in enumerate(self.components)]

    def fit(self, signatures, labels) -> None:
        labels = np.asarray(labels)
        parts = [self.split(s) for s in signatures]
        for i, c in enumerate(self.components):
            if c.trainable:
                c.fit([p[i] for p in parts], labels)
        impostor = labels[:, None] != labels[None, :]
        if not impostor.any():
            raise FacescanError("fusion needs training signatures of at least 2 subjects")
        from facescan.recognition.scores import robust_impostor_scale
        mats = self.component_matrices(signatures, signatures)
        self.scales = [robust_impostor_scale(m, labels, labels) for m in mats]

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        if self.scales is None:
            raise FacescanError(f"'{self.name}' must be fitted on a training split for pairwise use "
                                "(matcher.fit(signatures, labels)); dissimilarity_matrix works unfitted")
        return float(self.matrix([a], [b])[0, 0])

    def matrix(self, probes, gallery) -> np.ndarray:
        from facescan.recognition.scores import normalize_rows
        mats = self.component_matrices(probes, gallery)
        if self.scales is None and len(gallery) < MIN_COHORT:
            raise FacescanError(f"an unfitted '{self.name}' normalizes each probe over the gallery, which needs "
                                f">= {MIN_COHORT} gallery signatures (got {len(gallery)}); fit it on a training split instead")
        total = np.zeros((len(probes), len(gallery)))
        for i, (m, w) in enumerate(zip(mats, self.weights)):
            if self.scales is not None:
                mu, sd = self.scales[i]
                total += w * (m - mu) / sd
            else:  # per-probe robust normalization over the gallery: label-free (see evaluation.normalize_rows)
                total += w * normalize_rows(m)
        return total


# Scores normalized per probe over the gallery (median and MAD) mean something only against this many
# gallery signatures.
MIN_COHORT = 3


class CohortFusionMatcher(FusionMatcher):
    """A fixed-weight fusion scored against a gallery as cohort: each component's probe row is normalized
    over the gallery (median and MAD, `evaluation.normalize_rows`), summed with `weights`, and the sum
    normalized again, exactly as `evaluation.cross_validated_fusion` scores its test rows. Nothing is
    learned, so it needs no training split; but a score only means something against a gallery of
    >= 3 signatures, so there is no pairwise `dissimilarity` (use `dissimilarity_matrix` or a gallery's
    identify/verify with ``matrix=``). Verification thresholds are on this normalized scale.
    """

    trainable = False
    cohort_normalized = True
    parallel_rows = True   # each probe row is scored alone: evaluation may split rows over processes

    def __init__(self, name: str, components: list[Matcher], weights: list[float]):
        super().__init__(components, weights)
        self.name = name

    def fit(self, signatures, labels) -> None:
        """Nothing to learn (the normalization is per probe); kept for the Matcher interface."""

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        raise FacescanError(f"'{self.name}' normalizes a probe's scores over a gallery, so one pair has no score: "
                            "score a probe against >= 3 gallery signatures (dissimilarity_matrix, "
                            "Gallery.identify/verify with matrix=)")

    def require_cohort(self, gallery) -> None:
        """Raise a FacescanError saying what to do when `gallery` is too small to normalize a probe over."""
        if len(gallery) < MIN_COHORT:
            raise FacescanError(f"'{self.name}' normalizes each probe over the gallery, which needs >= {MIN_COHORT} "
                                f"gallery signatures (got {len(gallery)}); enroll more people or use one of its "
                                f"components ({', '.join(c.name for c in self.components)})")

    def matrix(self, probes, gallery) -> np.ndarray:
        from facescan.recognition.scores import normalize_rows
        self.require_cohort(gallery)
        mats = self.component_matrices(probes, gallery)
        return normalize_rows(sum(w * normalize_rows(m) for m, w in zip(mats, self.weights)))


class RerankMatcher(CohortFusionMatcher):
    """A cheap first matcher over the whole gallery, then its `top` candidates re-ordered by a costlier one.

    components = [first, finer]. The probe's row of `first` is normalized over the gallery; only its
    `top` candidates are matched by `finer`, and ordered by the sum of both raw dissimilarities (RMS
    residuals in mm for the rigid matchers, so they add without weights); `evaluation.rerank` hands
    the candidates' normalized first-stage scores out in that order, so scores stay on the first
    stage's normalized scale (one verification threshold). Cost per probe: G first-stage pairs plus
    `top` finer ones, instead of G of each.
    """

    def __init__(self, name: str, first: Matcher, finer: Matcher, *, top: int = 3):
        super().__init__(name, [first, finer], [1.0, 1.0])
        if int(top) < 1:
            raise FacescanError(f"re-ranking needs top >= 1 candidates, got {top}")
        self.top = int(top)

    def matrix(self, probes, gallery) -> np.ndarray:
        from facescan.recognition.scores import normalize_rows, rerank, top_candidates
        self.require_cohort(gallery)
        first, finer = self.components
        ps, gs = [self.split(s) for s in probes], [self.split(s) for s in gallery]
        coarse = dissimilarity_matrix(first, [p[0] for p in ps], [g[0] for g in gs])
        normalized = normalize_rows(coarse)
        candidates = top_candidates(normalized, self.top)
        refined = np.array([[finer.dissimilarity(ps[i][1], gs[j][1]) + coarse[i, j] for j in row]
                            for i, row in enumerate(candidates)])
        return rerank(normalized, refined, candidates)


# ----------------------------------------------------------------------------------------------
# registry
# ----------------------------------------------------------------------------------------------
# 'rigid-lts' and 'rigid-upper' use every point of the crop (resp. disc) up to this many: a denser target
# separates twins better (db30 twin probes, rigid-lts: 10 of 156 taken for the twin on crops of N = 1500,
# 6 on N = 2500; benchmarks/bench_recognition.py). At N <= 1500 nothing changes (the crop has fewer points).
RIGID_POINTS = 4000

MATCHERS: dict[str, Callable[..., Matcher]] = {
    "moments": lambda **o: MomentMatcher("moments", "r3", **{"mesh": False, **o}),
    "moments-mesh": lambda **o: MomentMatcher("moments-mesh", "r3", **{"mesh": True, **o}),
    "s3-moments": lambda **o: MomentMatcher("s3-moments", "s3", **{"mesh": True, **o}),
    "aligned": lambda **o: IcpMatcher("aligned", "r3", use_surface=False, reflections=True, **o),
    "rigid-icp": lambda **o: IcpMatcher("rigid-icp", "rigid", use_surface=True, reflections=False, **o),
    "sh-alm": lambda **o: ShMatcher("sh-alm", kind="alm", **o),
    "sh-band": lambda **o: ShMatcher("sh-band", kind="band", **o),
    "aligned-core": lambda **o: _disc("aligned-core", "aligned", reembed=False, **o),
    "disc": lambda **o: _disc("disc", "aligned", reembed=True, **o),
    "disc-moments": lambda **o: _disc("disc-moments", "moments", reembed=True, **o),
    "disc-moments-mesh": lambda **o: _disc("disc-moments-mesh", "moments-mesh", reembed=True, **o),
    "rigid-core": lambda **o: _disc("rigid-core", "rigid-icp", reembed=False, **o),
    "rigid-upper": lambda **o: _disc("rigid-upper", "rigid-icp", reembed=False,
                                     **{"centre": "sellion", "core_radius": 45.0, "points": RIGID_POINTS, **o}),
    "disc-upper": lambda **o: _disc("disc-upper", "aligned", reembed=True, **{"centre": "sellion", "core_radius": 45.0, **o}),
    "rigid-lts": lambda **o: IcpMatcher("rigid-lts", "rigid", use_surface=True, reflections=False,
                                        **{"trim": 0.4, "points": RIGID_POINTS, **o}),
    # the best system measured (db30, all 780 probes): equal weights, the middle of the cross-validated ones
    "fusion-rigid": lambda **o: CohortFusionMatcher("fusion-rigid", [MATCHERS["rigid-upper"](**o), MATCHERS["rigid-lts"](**o)],
                                                    [1.0, 1.0]),
    # the station's cheaper variant: rigid-upper over the gallery, its best 3 re-ordered by rigid-lts + rigid-upper
    "rerank-rigid": lambda top=3, **o: RerankMatcher("rerank-rigid", MATCHERS["rigid-upper"](**o),
                                                     MATCHERS["rigid-lts"](**o), top=top),
}

register_sphere_matchers(MATCHERS)  # the S^3 tangent-space matchers: s3-aligned, s3-disc

DEFAULTS = {"r3": "disc", "rigid": "rigid-lts", "s3": "s3-moments", "s2": "sh-alm"}


def get_matcher(name: str, **options) -> Matcher:
    """A fresh matcher by name (see the module docstring for 'lda:', 'pca:' and 'fusion:' names).

    `options` go to a plain matcher's constructor (e.g. ``order=5`` for moments); composite names
    take their components' defaults.
    """
    if not isinstance(name, str) or not name:
        raise FacescanError(f"matcher name must be a non-empty string, got {name!r}")
    if name.startswith("fusion:"):
        components, weights = [], []
        for term in name[len("fusion:"):].split("+"):
            part, _, weight = term.partition("*")
            try:
                weights.append(float(weight) if weight else 1.0)
            except ValueError:
                raise FacescanError(f"bad fusion weight {weight!r} in {name!r}: use e.g. 'fusion:aligned*2+moments'") from None
            components.append(get_matcher(part.strip()))
        if len(components) < 2:
            raise FacescanError(f"a fusion needs at least two matchers, got {name!r}")
        return FusionMatcher(components, weights)
    for kind in ("lda", "pca"):
        if name.startswith(kind + ":"):
            return LearnedMatcher(kind, get_matcher(name[len(kind) + 1:]), **options)
    if name not in MATCHERS:
        raise FacescanError(f"unknown matcher {name!r}; known: {', '.join(sorted(MATCHERS))} "
                            "(and 'lda:NAME', 'pca:NAME', 'fusion:A+B')")
    return MATCHERS[name](**options)


def default_matcher(method: str) -> str:
    """The best matcher's name for a method ('r3', 'rigid', 's3', 's2')."""
    if method not in DEFAULTS:
        raise FacescanError(f"unknown method {method!r}; expected one of {sorted(DEFAULTS)}")
    return DEFAULTS[method]


def dissimilarity_matrix(matcher: Matcher, probes: Sequence[Signature], gallery: Sequence[Signature]) -> np.ndarray:
    """(P, G) float64 dissimilarities of every probe to every gallery signature."""
    if hasattr(matcher, "matrix"):
        return np.asarray(matcher.matrix(list(probes), list(gallery)), dtype=np.float64)
    out = np.empty((len(probes), len(gallery)))
    for i, p in enumerate(probes):
        for j, g in enumerate(gallery):
            out[i, j] = matcher.dissimilarity(p, g)
    return out
