"""Score normalization for deciding: per-probe robust z-scores, impostor scales, top-k re-ranking.

The matchers and the station decide with these; evaluation uses the same
functions, so a figure measured there is the figure the product gives.
"""

from __future__ import annotations

import numpy as np

from facescan.errors import FacescanError


def genuine_impostor(scores: np.ndarray, probe_subjects: np.ndarray, gallery_subjects: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """Split a (P, G) dissimilarity matrix into genuine and impostor score vectors."""
    same = np.asarray(probe_subjects)[:, None] == np.asarray(gallery_subjects)[None, :]
    return scores[same], scores[~same]


def normalize_rows(scores: np.ndarray, *, eps: float = 1e-12) -> np.ndarray:
    """Per-probe score normalization: each row minus its median, divided by its scaled MAD.

    Label-free and training-free (the gallery is the cohort), and robust: a few failed matches
    (an ICP that diverged, a misplaced landmark) do not move a probe's median or MAD, whereas
    they blow up a mean and a standard deviation. It removes what differs between probes, not
    between subjects (a puffed-cheek probe is far from everybody), so one threshold serves every
    probe: verification (EER) improves while each row's ranking, hence rank-1, is unchanged.

    Parameters
    ----------
    scores : (P, G) float64 dissimilarities (G >= 3 to be meaningful)

    Returns
    -------
    (P, G) float64, dimensionless; about 0 for a typical impostor, negative = closer than usual
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[1] < 3:
        raise FacescanError(f"per-probe normalization needs a (P, G >= 3) score matrix, got {scores.shape}")
    median = np.median(scores, axis=1, keepdims=True)
    mad = 1.4826 * np.median(np.abs(scores - median), axis=1, keepdims=True)
    # a row of near-constant scores falls back to its mean absolute deviation, then to 1
    fallback = np.abs(scores - median).mean(axis=1, keepdims=True)
    scale = np.where(mad > eps, mad, np.where(fallback > eps, fallback, 1.0))
    return (scores - median) / scale


def robust_impostor_scale(scores: np.ndarray, probe_subjects, gallery_subjects) -> tuple[float, float]:
    """(median, scaled MAD) of a score block's impostor entries: a z-normalization learned on training subjects."""
    _, impostor = genuine_impostor(scores, np.asarray(probe_subjects), np.asarray(gallery_subjects))
    if impostor.size == 0:
        raise FacescanError("no impostor pairs in the training block: fusion needs training scans of >= 2 subjects")
    median = float(np.median(impostor))
    mad = 1.4826 * float(np.median(np.abs(impostor - median)))
    return median, (mad if mad > 0 else float(impostor.std()) or 1.0)


def top_candidates(scores: np.ndarray, top: int) -> np.ndarray:
    """(P, min(top, G)) int64 gallery columns of each probe's `top` lowest scores, best first."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.ndim != 2 or scores.shape[1] < 1:
        raise FacescanError(f"re-ranking needs a (P, G >= 1) score matrix, got {scores.shape}")
    if int(top) < 1:
        raise FacescanError(f"re-ranking needs top >= 1 candidates, got {top}")
    top = min(int(top), scores.shape[1])
    return np.argsort(scores, axis=1, kind="stable")[:, :top]


def rerank(scores: np.ndarray, refined: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """Re-rank each probe's candidates by a finer (costlier) dissimilarity, keeping the score scale.

    The first stage (`scores`, e.g. per-probe normalized fused scores) picks `candidates` per probe;
    only those pairs are scored again (`refined`). The candidates' first-stage scores, sorted, are
    handed out in the refined order: the candidate the finer matcher finds closest gets the best
    first-stage score, and so on. So the order within the short list is the refined one while the
    set of score values, and everything outside the list, stays as it was: a verification threshold
    set on the first stage's scale still applies, and the EER moves only through which candidate gets
    which value.

    Parameters
    ----------
    scores : (P, G) float64, first-stage dissimilarities (small = same face)
    refined : (P, k) float64, finer dissimilarities of the candidate pairs (any scale; small = same face)
    candidates : (P, k) int64, gallery columns (from `top_candidates`)

    Returns
    -------
    (P, G) float64
    """
    scores = np.asarray(scores, dtype=np.float64)
    refined = np.asarray(refined, dtype=np.float64)
    candidates = np.asarray(candidates)
    if candidates.ndim != 2 or candidates.shape[0] != scores.shape[0] or refined.shape != candidates.shape:
        raise FacescanError(f"re-ranking needs candidates and refined scores of shape (P={scores.shape[0]}, k), "
                            f"got {candidates.shape} and {refined.shape}")
    if not np.isfinite(refined).all():
        raise FacescanError("a refined score is not finite: the finer matcher failed on a candidate pair")
    rows = np.arange(len(scores))[:, None]
    values = np.sort(scores[rows, candidates], axis=1)
    order = np.argsort(refined, axis=1, kind="stable")
    out = scores.copy()
    out[rows, candidates[rows, order]] = values
    return out
