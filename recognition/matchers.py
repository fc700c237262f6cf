"""The matchers by name (recognition stage 6): `get_matcher`, `MATCHERS`, `default_matcher`, `dissimilarity_matrix`.

A matcher (`Matcher`) turns a canonical form into a signature, ``signature(form)``, and two
signatures into a dissimilarity, ``dissimilarity(a, b)`` (>= 0, small = same face);
``fit(signatures, labels)`` learns from a training split for the trainable ones.
`dissimilarity_matrix(matcher, probes, gallery)` fills a (P, G) matrix. Signatures carry the
options they were made with in ``meta``: comparing signatures of different matchers or
options raises `FacescanError`. Each matcher reads forms of one model space: 'r3', 's3', 's2',
or 'rigid' (the cropped surface that every canonical form carries).

Rigid matchers: ICP between cropped surfaces (no reflection: a mirrored face is another face).
Signature: a subsample of the crop's points and normals in its landmark frame; dissimilarity:
the trimmed point-to-plane RMS residual in mm, averaged over both directions.

``rigid-icp``
    The paper's baseline: the whole crop, 600 points, trim 0.85.
``rigid-lts``
    The whole crop, every point up to `RIGID_POINTS`, fitted and scored on its best-matching 40 %
    (least trimmed squares): the part the expression moved least, wherever it is, with no region
    guessed in advance. ``default_matcher('rigid')``.
``rigid-upper``
    The geodesic disc of 45 mm around the sellion (nose bridge, eyes, brows: away from the cheeks
    and mouth that puffing and smiling stretch), every point up to `RIGID_POINTS`. Cheap and
    accurate: the first stage of 'rerank-rigid' and half of 'fusion-rigid'.
``rigid-core``
    'rigid-icp' on the geodesic disc of 55 mm around the nose tip.
``fusion-rigid``
    'rigid-upper' + 'rigid-lts', each probe's row normalized over the gallery (median, MAD), summed
    with equal weights and normalized again (`CohortFusionMatcher`). The most accurate system;
    scores are on the normalized scale, so it needs a gallery of >= `MIN_COHORT` signatures and has
    no pairwise score.
``rerank-rigid``
    'rigid-upper' over the whole gallery, its best 3 re-ordered by 'rigid-lts' + 'rigid-upper' in
    mm (`RerankMatcher`): G cheap pairs and 3 costly ones per probe instead of 2 G, scores on the
    normalized 'rigid-upper' scale; needs >= `MIN_COHORT` gallery signatures. The station's matcher.

R^3 canonical-form matchers (the paper's expression-invariant representation):

``moments``
    Paper eq. 5-6: point moments of the canonical form in its landmark frame, eq. 5 minimized over
    the frame's ambiguity (its mirror image; all 48 axis orders and signs for a form without
    landmarks). A vector signature, the cheapest to compare.
``moments-mesh``
    Paper eq. 7: triangle-area-weighted moments of the canonical mesh; otherwise as 'moments'.
``aligned``
    Trimmed point-to-plane ICP between whole canonical forms, started from the landmark frame and
    its mirror image (a reflection is an isometry of R^3); RMS in mm.
``aligned-core``
    'aligned' on the 55 mm nose disc's points of the whole crop's canonical form.
``disc``
    The canonical form of the 55 mm nose disc itself: its geodesic distances (measured on the crop)
    embedded again by SMACOF to convergence, then compared as 'aligned' does. The mask border,
    which moves with the expression, cannot move this form. A costly signature (one SMACOF run);
    ``default_matcher('r3')``.
``disc-moments``, ``disc-moments-mesh``
    The moments of eq. 5-6 (resp. eq. 7) of that disc canonical form.
``disc-upper``
    'disc' on the 45 mm sellion disc.

Sphere matchers:

``s3-moments``
    Eq. 7 applied to the R^4 coordinates of an S^3 form in its reference frame. ``default_matcher('s3')``.
``s3-aligned``, ``s3-disc``
    'aligned' and 'disc' in the tangent space at the nose tip of an S^3 form
    (`facescan.recognition.sphere_matchers`).
``sh-alm``
    |a_lm| of the spherical canonical image (paper eq. 17-19), the albedo warped onto S^2;
    invariant to rotations about the pole. ``default_matcher('s2')``.
``sh-band``
    Band energies ||a_l|| of that image (eq. 23), invariant to every rotation of the sphere.

Composite names, built by `get_matcher` from the names above:

``lda:NAME``, ``pca:NAME``
    NAME's signature compared in a subspace learned by `fit` on a training split: Fisher LDA after
    PCA, or the leading principal axes (the paper's "weights found from a training set by PCA").
    Evaluation scores them by subject-disjoint cross-validation.
``fusion:A+B[*w]...``
    Weighted sum of the components' dissimilarities, each normalized by the median and MAD of its
    impostor dissimilarities on the training split (`fit`); unfitted, `dissimilarity_matrix`
    normalizes each probe's row instead.

Which matcher won where, with the measured figures: docs/recognition-results.md.
"""

from __future__ import annotations

from typing import Callable

from facescan.errors import FacescanError
from facescan.recognition.basic_matchers import DiscMatcher, DiscVectorMatcher, IcpMatcher, MomentMatcher, ShMatcher
from facescan.recognition.composite_matchers import (MIN_COHORT, CohortFusionMatcher, FusionMatcher, LearnedMatcher,
                                                     RerankMatcher)
from facescan.recognition.matcher_base import Matcher, dissimilarity_matrix
from facescan.recognition.code_index import register_code_matchers
from facescan.recognition.sphere_matchers import register_sphere_matchers

__all__ = ["DEFAULTS", "MATCHERS", "MIN_COHORT", "RIGID_POINTS", "Matcher", "default_matcher", "dissimilarity_matrix",
           "get_matcher"]

# 'rigid-lts' and 'rigid-upper' use every point of the crop (resp. disc) up to this many, not a 600-point
# subsample: a denser target separates twins better (docs/recognition-results.md). A crop of N <= 1500
# points is used whole either way.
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
    # equal weights: the middle of the weights cross-validated fusion learns for these two
    "fusion-rigid": lambda **o: CohortFusionMatcher("fusion-rigid", [MATCHERS["rigid-upper"](**o), MATCHERS["rigid-lts"](**o)],
                                                    [1.0, 1.0]),
    # the station's cheaper variant: rigid-upper over the gallery, its best 3 re-ordered by rigid-lts + rigid-upper
    "rerank-rigid": lambda top=3, **o: RerankMatcher("rerank-rigid", MATCHERS["rigid-upper"](**o),
                                                     MATCHERS["rigid-lts"](**o), top=top),
}

register_sphere_matchers(MATCHERS)  # the S^3 tangent-space matchers: s3-aligned, s3-disc
register_code_matchers(MATCHERS)  # the face code alone ('code') and in front of the ICP ('shortlist')

DEFAULTS = {"r3": "disc", "rigid": "rigid-lts", "s3": "s3-moments", "s2": "sh-alm"}


def get_matcher(name: str, **options) -> Matcher:
    """A fresh matcher by name (see the module docstring, which also explains 'lda:', 'pca:' and 'fusion:' names).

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


def _disc(name: str, base: str, *, reembed: bool, core_radius: float = 55.0, centre: str = "nose_tip",
          **options) -> DiscMatcher:
    """The registered matcher `base` (made with `options`) applied to a geodesic disc of `core_radius` mm around `centre`."""
    inner = MATCHERS[base](**options)
    kind = DiscVectorMatcher if hasattr(inner, "matrix") else DiscMatcher
    return kind(name, inner, core_radius=core_radius, reembed=reembed, centre=centre)
