"""Matchers built from other matchers: learned metrics (LDA, PCA), score-level fusions, and re-ranking.

Each is a `Matcher` (`facescan.recognition.matcher_base`) whose components are matchers
themselves; the normalizations they decide with are `facescan.recognition.scores`'.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import eigh

from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm, Signature
from facescan.recognition.matcher_base import Matcher, dissimilarity_matrix, squared_distances
from facescan.recognition.scores import normalize_rows, rerank, robust_impostor_scale, top_candidates

# Scores normalized per probe over the gallery (median and MAD) mean something only against this many
# gallery signatures.
MIN_COHORT = 3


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
        return squared_distances(self._project(np.stack([s.values for s in probes])),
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
    (median and MAD, `normalize_rows`). Median and MAD, not mean and std: one diverged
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
        """Each component's (P, G) dissimilarities of the probes to the gallery."""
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
        mats = self.component_matrices(signatures, signatures)
        self.scales = [robust_impostor_scale(m, labels, labels) for m in mats]

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        if self.scales is None:
            raise FacescanError(f"'{self.name}' must be fitted on a training split for pairwise use "
                                "(matcher.fit(signatures, labels)); dissimilarity_matrix works unfitted")
        return float(self.matrix([a], [b])[0, 0])

    def matrix(self, probes, gallery) -> np.ndarray:
        mats = self.component_matrices(probes, gallery)
        if self.scales is None and len(gallery) < MIN_COHORT:
            raise FacescanError(f"an unfitted '{self.name}' normalizes each probe over the gallery, which needs "
                                f">= {MIN_COHORT} gallery signatures (got {len(gallery)}); fit it on a training split instead")
        total = np.zeros((len(probes), len(gallery)))
        for i, (m, w) in enumerate(zip(mats, self.weights)):
            if self.scales is not None:
                mu, sd = self.scales[i]
                total += w * (m - mu) / sd
            else:  # per-probe robust normalization over the gallery: label-free (see normalize_rows)
                total += w * normalize_rows(m)
        return total


class CohortFusionMatcher(FusionMatcher):
    """A fixed-weight fusion scored against a gallery as cohort: each component's probe row is normalized
    over the gallery (median and MAD, `normalize_rows`), summed with `weights`, and the sum
    normalized again, exactly as `facescan.evaluation.cross_validation.cross_validated_fusion` scores
    its test rows. Nothing is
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
        self.require_cohort(gallery)
        mats = self.component_matrices(probes, gallery)
        return normalize_rows(sum(w * normalize_rows(m) for m, w in zip(mats, self.weights)))


class RerankMatcher(CohortFusionMatcher):
    """A cheap first matcher over the whole gallery, then its `top` candidates re-ordered by a costlier one.

    components = [first, finer]. The probe's row of `first` is normalized over the gallery; only its
    `top` candidates are matched by `finer`, and ordered by the sum of both raw dissimilarities (RMS
    residuals in mm for the rigid matchers, so they add without weights); `rerank` hands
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
        self.require_cohort(gallery)
        first, finer = self.components
        ps, gs = [self.split(s) for s in probes], [self.split(s) for s in gallery]
        coarse = dissimilarity_matrix(first, [p[0] for p in ps], [g[0] for g in gs])
        normalized = normalize_rows(coarse)
        candidates = top_candidates(normalized, self.top)
        refined = np.array([[finer.dissimilarity(ps[i][1], gs[j][1]) + coarse[i, j] for j in row]
                            for i, row in enumerate(candidates)])
        return rerank(normalized, refined, candidates)
