"""Subject-disjoint cross-validation: scores of trainable matchers, and weights of score-level fusions.

Subjects are split into folds round robin over their sorted ids; whatever is learned for a fold
(a metric, fusion weights, a normalization) is learned on the other folds' subjects only, so
no figure is measured on a subject that was trained on.
"""

from __future__ import annotations

import itertools

import numpy as np

from facescan.errors import FacescanError
from facescan.evaluation.metrics import ScanLabel, equal_error_rate, match_ranks
from facescan.recognition.matchers import dissimilarity_matrix, get_matcher
from facescan.recognition.scores import genuine_impostor, normalize_rows, robust_impostor_scale

FUSION_NORMALIZATIONS = ("probe", "training")


def cross_validated_scores(matcher_name: str, signatures: dict, labels: list[ScanLabel], probe_idx: list[int],
                           gallery_idx: list[int], *, folds: int = 3) -> np.ndarray:
    """(P, G) scores of a trainable matcher, never trained on the subjects it scores.

    Subjects are split into `folds` groups; for each group a fresh matcher is fitted on every scan
    of the other groups' subjects, then scores that group's probes against the whole gallery.
    """
    subjects = np.unique([labels[i].subject for i in probe_idx + gallery_idx])
    if subjects.size < folds + 1:
        raise FacescanError(f"a trained matcher needs more subjects than folds ({subjects.size} subjects, {folds} folds)")
    fold_of = {int(s): k % folds for k, s in enumerate(subjects)}
    scores = np.empty((len(probe_idx), len(gallery_idx)))
    gallery_signatures = [signatures[i] for i in gallery_idx]
    for fold in range(folds):
        train = [i for i in signatures if fold_of.get(labels[i].subject, -1) != fold]
        rows = [r for r, i in enumerate(probe_idx) if fold_of[labels[i].subject] == fold]
        if not rows:
            continue
        matcher = get_matcher(matcher_name)
        matcher.fit([signatures[i] for i in train], [labels[i].subject for i in train])
        scores[rows] = dissimilarity_matrix(matcher, [signatures[probe_idx[r]] for r in rows], gallery_signatures)
    return scores


def cross_validated_fusion(score_matrices: list[np.ndarray], probes: list[ScanLabel], gallery: list[ScanLabel], *,
                           folds: int = 3, steps: int = 21, normalization: str = "probe") -> tuple[np.ndarray, list[dict]]:
    """Score-level fusion of several (P, G) dissimilarity matrices, trained by subject-disjoint cross-validation.

    Subjects are split into `folds` groups (round robin over sorted subject ids). For each group the
    weights are chosen on the other groups only: their probes scored against their gallery scans (no
    test subject anywhere), a grid over the simplex (`steps` values per weight) minimizing training
    rank-1 errors, then training EER. The held-out group's probe rows are then fused with those
    weights against the whole gallery.

    Every fold's fused scores must end on ONE scale, since the EER pools all folds under one
    threshold (a per-fold scale, e.g. a z-norm whose std one diverged ICP inflates in one fold and not
    in another, wrecks the pooled EER while leaving each fold's ranking intact). Two ways:

    * ``normalization='probe'`` (default): every matrix and the fused sum are normalized per probe
      row (`normalize_rows`: median and MAD over the gallery), which needs no training at all, so
      the scale is the same in every fold by construction. Training rows are normalized over
      training columns only.
    * ``normalization='training'``: each matrix is z-normalized by the median and MAD of its impostor
      scores on the training block (`robust_impostor_scale`), and the fused sum again by the
      training block's fused impostors, so each fold maps its training impostors to median 0, MAD 1.

    Returns
    -------
    fused : (P, G) float64
    per_fold : list of {fold, test_subjects, weights, scales (None for 'probe'), train_rank1_error, train_eer}
    """
    mats = _fusion_inputs(score_matrices, probes, gallery, normalization)
    p_subj = np.array([p.subject for p in probes])
    g_subj = np.array([g.subject for g in gallery])
    subjects = np.unique(g_subj)
    if subjects.size < 2 * folds:
        raise FacescanError(f"cross-validated fusion needs at least {2 * folds} subjects, got {subjects.size}")
    fold_of = {int(s): k % folds for k, s in enumerate(subjects)}
    candidates = _simplex_grid(len(mats), steps)
    fused = np.empty_like(mats[0])
    per_fold = []
    for fold in range(folds):
        test_rows = np.array([fold_of[int(s)] == fold for s in p_subj])
        if not test_rows.any():
            continue
        train_rows = ~test_rows & np.array([fold_of.get(int(s), -1) != fold for s in p_subj])
        train_cols = np.array([fold_of[int(s)] != fold for s in g_subj])
        f, best, scales, best_key = _fold_fusion(mats, train_rows, train_cols, p_subj[train_rows], g_subj[train_cols],
                                                 candidates, normalization)
        fused[test_rows] = f[test_rows]
        per_fold.append(dict(fold=fold, test_subjects=sorted(int(s) for s in subjects if fold_of[int(s)] == fold),
                             weights=[float(w) for w in best], scales=scales, normalization=normalization,
                             train_rank1_error=best_key[0] / max(int(train_rows.sum()), 1), train_eer=best_key[1]))
    return fused, per_fold


def _fusion_inputs(score_matrices: list, probes: list, gallery: list, normalization: str) -> list[np.ndarray]:
    """The matrices as float64, refused unless there are >= 2, all finite and (len(probes), len(gallery))."""
    if normalization not in FUSION_NORMALIZATIONS:
        raise FacescanError(f"unknown fusion normalization {normalization!r}; expected one of {FUSION_NORMALIZATIONS}")
    mats = [np.asarray(m, dtype=np.float64) for m in score_matrices]
    if len(mats) < 2 or any(m.shape != (len(probes), len(gallery)) for m in mats):
        raise FacescanError(f"fusion needs >= 2 score matrices of shape ({len(probes)}, {len(gallery)}), "
                            f"got {[m.shape for m in mats]}")
    if any(not np.isfinite(m).all() for m in mats):
        raise FacescanError("a score matrix given to fusion has non-finite entries: a matcher failed on some pair")
    return mats


def _fold_fusion(mats: list[np.ndarray], train_rows: np.ndarray, train_cols: np.ndarray, tp: np.ndarray,
                 tg: np.ndarray, candidates: np.ndarray, normalization: str) -> tuple:
    """One fold: weights chosen on its training block (rows `train_rows` x columns `train_cols`, subjects
    `tp` x `tg`), then every probe row fused with them.

    Returns (fused (P, G), weights, scales (None for 'probe'), (training rank-1 errors, training EER, -min weight)).
    """
    blocks = [m[np.ix_(train_rows, train_cols)] for m in mats]
    if normalization == "probe":
        scales = None
        train_z = [normalize_rows(b) for b in blocks]
        test_z = [normalize_rows(m) for m in mats]
    else:
        scales = [robust_impostor_scale(b, tp, tg) for b in blocks]
        train_z = [(b - mu) / sd for b, (mu, sd) in zip(blocks, scales)]
        test_z = [(m - mu) / sd for m, (mu, sd) in zip(mats, scales)]
    best, best_key = _best_weights(train_z, tp, tg, candidates, normalization)
    f = _weighted_sum(best, test_z)
    if normalization == "probe":
        f = normalize_rows(f)
    else:
        mu, sd = robust_impostor_scale(_weighted_sum(best, train_z), tp, tg)
        f = (f - mu) / sd
    return f, best, scales, best_key


def _best_weights(train_z: list[np.ndarray], tp: np.ndarray, tg: np.ndarray, candidates: np.ndarray,
                  normalization: str) -> tuple[np.ndarray, tuple]:
    """The candidate weights with the fewest training rank-1 errors, then the lowest training EER."""
    best, best_key = None, None
    for w in candidates:
        f = _weighted_sum(w, train_z)
        if normalization == "probe":
            f = normalize_rows(f)
        ranks = match_ranks(f, tp, tg)
        genuine, imp = genuine_impostor(f, tp, tg)
        # ties (common on small training sets) go to the most even mixture
        key = (int((ranks > 1).sum()), equal_error_rate(genuine, imp)[0], -float(np.min(w)))
        if best_key is None or key < best_key:
            best, best_key = w, key
    return best, best_key


def _weighted_sum(weights, matrices: list[np.ndarray]) -> np.ndarray:
    return sum(wi * zi for wi, zi in zip(weights, matrices))


def _simplex_grid(k: int, steps: int) -> np.ndarray:
    """(c, k) weight vectors >= 0 summing to 1 on a grid of `steps` values per weight (coarser for k >= 3)."""
    grid = np.linspace(0.0, 1.0, steps)
    if k == 2:
        return np.stack([grid, 1.0 - grid], 1)
    # a grid of 1/10 keeps the search to a few hundred mixtures for up to 5 matrices
    n = min(steps - 1, 10) if k <= 3 else min(steps - 1, 10 if k == 4 else 5)
    return np.array([np.array(c) / n for c in itertools.product(range(n + 1), repeat=k) if sum(c) == n])
