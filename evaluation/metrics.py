"""Recognition accuracy from a dissimilarity matrix: ROC, EER, ranks, CMC, twin errors, and their summary.

The protocol is the paper's: the neutral scan of each subject is the gallery, every
expressive scan is a probe. From a (P, G) matrix of probe-to-gallery dissimilarities
(lower = more alike) this module computes

* the ROC and its equal error rate (EER) from genuine (same subject) and impostor scores,
* the rank-1 error and the cumulative match characteristic (CMC),
* the same split by expression strength and by open/closed mouth,
* twin errors: probes whose nearest gallery subject is their twin, counted apart.

Everything here is numpy on given matrices. The matrices of a dataset come from
`facescan.evaluation.evaluate.evaluate_forms`; the pictures from `facescan.evaluation.plots`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.scores import genuine_impostor, normalize_rows

STRENGTHS = ("neutral", "mild", "moderate", "strong", "extreme")
SHORTLIST_K = 10   # the candidates a shortlist hands to the re-ranking (`recall_at_10` in a summary)


@dataclass(frozen=True)
class ScanLabel:
    """What the evaluation needs to know about one scan (from the dataset manifest)."""

    subject: int
    expression: str = "neutral"
    strength: str = "neutral"
    mouth_open: bool = False
    twin_of: int | None = None
    file: str = ""

    @classmethod
    def from_manifest(cls, entry: dict) -> "ScanLabel":
        return cls(subject=int(entry["subject"]), expression=str(entry.get("expression", "neutral")),
                   strength=str(entry.get("strength", "neutral")), mouth_open=bool(entry.get("mouth_open", False)),
                   twin_of=None if entry.get("twin_of") is None else int(entry["twin_of"]),
                   file=str(entry.get("file", "")))


# ---------------------------------------------------------------------------- verification
def roc_curve(genuine: np.ndarray, impostor: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """False accept and false reject rates over all decision thresholds.

    A pair is accepted when its dissimilarity is ``<= threshold``.

    Parameters
    ----------
    genuine, impostor : (a,), (b,) float64
        Dissimilarities of same-subject and of different-subject pairs.

    Returns
    -------
    far, frr, thresholds : (k,) float64
        ``thresholds`` ascending, starting at -inf (accept nothing: far 0, frr 1).
    """
    genuine, impostor = _scores(genuine, "genuine"), _scores(impostor, "impostor")
    thresholds = np.concatenate([[-np.inf], np.unique(np.concatenate([genuine, impostor]))])
    far = np.searchsorted(np.sort(impostor), thresholds, side="right") / impostor.size
    frr = 1.0 - np.searchsorted(np.sort(genuine), thresholds, side="right") / genuine.size
    return far, frr, thresholds


def equal_error_rate(genuine: np.ndarray, impostor: np.ndarray) -> tuple[float, float]:
    """The EER (where FAR = FRR, linearly interpolated along the ROC) and a threshold achieving it.

    Returns
    -------
    eer : float in [0, 1]
    threshold : float
        The first threshold at which FAR >= FRR (accept when dissimilarity <= threshold).
    """
    far, frr, thresholds = roc_curve(genuine, impostor)
    difference = far - frr  # -1 at -inf, +1 at the largest score: it crosses 0 once (monotone)
    i = int(np.argmax(difference >= 0))
    d0, d1 = difference[i - 1], difference[i]
    alpha = d0 / (d0 - d1) if d1 != d0 else 1.0
    eer = far[i - 1] + alpha * (far[i] - far[i - 1])
    return float(eer), float(thresholds[i])


# ---------------------------------------------------------------------------- identification
def subject_scores(scores: np.ndarray, gallery_subjects: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Collapse gallery columns to one per subject (the smallest dissimilarity).

    Returns
    -------
    per_subject : (P, S) float64
    subjects : (S,) int, the subject of each column
    """
    subjects, column_of = np.unique(np.asarray(gallery_subjects), return_inverse=True)
    per_subject = np.full((scores.shape[0], subjects.size), np.inf)
    np.minimum.at(per_subject.T, column_of, scores.T)
    return per_subject, subjects


def match_ranks(scores: np.ndarray, probe_subjects: np.ndarray, gallery_subjects: np.ndarray) -> np.ndarray:
    """Rank (1 = best) of each probe's true subject among the gallery subjects.

    Ties count against the probe (another subject at the same score ranks ahead), so a
    matcher that returns constants does not look good.

    Returns
    -------
    ranks : (P,) int; ``gallery size + 1`` for a probe whose subject is not enrolled.
    """
    per_subject, subjects = subject_scores(scores, gallery_subjects)
    probe_subjects = np.asarray(probe_subjects)
    has = np.isin(probe_subjects, subjects)
    column = np.searchsorted(subjects, probe_subjects).clip(0, subjects.size - 1)
    true_score = per_subject[np.arange(len(probe_subjects)), column]
    others = per_subject.copy()
    others[np.arange(len(probe_subjects)), column] = np.inf
    ranks = 1 + (others <= true_score[:, None]).sum(axis=1)
    ranks[~has] = subjects.size + 1
    return ranks


def cmc_curve(scores: np.ndarray, probe_subjects: np.ndarray, gallery_subjects: np.ndarray) -> np.ndarray:
    """(S,) float: fraction of probes whose subject is within the top k, k = 1..S."""
    ranks = match_ranks(scores, probe_subjects, gallery_subjects)
    n_subjects = np.unique(gallery_subjects).size
    return np.array([(ranks <= k).mean() for k in range(1, n_subjects + 1)])


def recall_at(scores: np.ndarray, probe_subjects, gallery_subjects, k: int) -> float:
    """Fraction of probes whose true subject is among the `k` best gallery subjects (a shortlist's recall)."""
    return float((match_ranks(scores, np.asarray(probe_subjects), np.asarray(gallery_subjects)) <= k).mean())


def nearest_impostor(scores: np.ndarray, probe_subjects: np.ndarray, gallery_subjects: np.ndarray) -> np.ndarray:
    """(P,) int: the closest gallery subject other than the probe's own."""
    per_subject, subjects = subject_scores(scores, gallery_subjects)
    others = np.where(subjects[None, :] == np.asarray(probe_subjects)[:, None], np.inf, per_subject)
    return subjects[np.argmin(others, axis=1)]


# ---------------------------------------------------------------------------- the summary
def summarize(scores: np.ndarray, probes: list[ScanLabel], gallery: list[ScanLabel]) -> dict:
    """All accuracy numbers of one (P, G) probe-to-gallery dissimilarity matrix.

    Returns
    -------
    dict with n_subjects, n_probes, rank1_error, eer, eer_threshold, eer_probe_normalized (the EER after
    `normalize_rows`, None for a gallery of < 3), rank1_error_open, rank1_error_closed, twin_errors (count of
    probes identified as their twin), rank1_error_without_twins, cmc (list),
    by_strength {strength: {n_probes, rank1_error, eer, eer_probe_normalized, twin_errors}}, by_mouth {open,
    closed: the same}, errors (list of {file, subject, identified_as, twin}).
    """
    scores = _checked_matrix(scores, probes, gallery)
    p_subj = np.array([p.subject for p in probes])
    g_subj = np.array([g.subject for g in gallery])
    twins = _twin_map(list(probes) + list(gallery))
    wrong = match_ranks(scores, p_subj, g_subj) > 1
    impostor = nearest_impostor(scores, p_subj, g_subj)
    is_twin_error = wrong & np.array([twins.get(s) == i for s, i in zip(p_subj, impostor)])
    normalized = normalize_rows(scores) if scores.shape[1] >= 3 else None

    def split(rows: np.ndarray) -> dict:
        return _split_summary(scores, normalized, rows, p_subj, g_subj, wrong, is_twin_error)

    genuine, imp = genuine_impostor(scores, p_subj, g_subj)
    eer, threshold = equal_error_rate(genuine, imp)
    mouth = np.array([p.mouth_open for p in probes])
    strengths = np.array([p.strength for p in probes])
    cmc = cmc_curve(scores, p_subj, g_subj)
    return dict(
        n_subjects=int(np.unique(g_subj).size),
        n_probes=len(probes),
        rank1_error=float(wrong.mean()),
        eer=eer,
        eer_threshold=threshold,
        eer_probe_normalized=split(np.ones(len(probes), dtype=bool))["eer_probe_normalized"],
        rank1_error_open=split(mouth)["rank1_error"],
        rank1_error_closed=split(~mouth)["rank1_error"],
        twin_errors=int(is_twin_error.sum()),
        rank1_error_without_twins=float((wrong & ~is_twin_error).mean()),
        cmc=cmc.tolist(),
        recall_at_10=float(cmc[min(SHORTLIST_K, len(cmc)) - 1]),  # a 10-candidate shortlist's recall
        by_strength={s: split(strengths == s) for s in _ordered(set(strengths.tolist()))},
        by_mouth={"open": split(mouth), "closed": split(~mouth)},
        errors=[dict(file=probes[i].file, subject=int(p_subj[i]), identified_as=int(impostor[i]),
                     twin=bool(is_twin_error[i])) for i in np.flatnonzero(wrong)],
    )


def _checked_matrix(scores: np.ndarray, probes: list, gallery: list) -> np.ndarray:
    """`scores` as float64, refused unless it is finite and (len(probes), len(gallery))."""
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (len(probes), len(gallery)):
        raise FacescanError(f"score matrix is {scores.shape} but there are {len(probes)} probes and {len(gallery)} gallery scans")
    if not np.isfinite(scores).all():
        raise FacescanError("the dissimilarity matrix has non-finite entries: a matcher failed on some pair")
    return scores


def _split_summary(scores: np.ndarray, normalized: np.ndarray | None, rows: np.ndarray, p_subj: np.ndarray,
                   g_subj: np.ndarray, wrong: np.ndarray, is_twin_error: np.ndarray) -> dict:
    """The accuracy numbers of the probe rows `rows` (a boolean mask) of a summary."""
    n = int(rows.sum())
    if n == 0:
        return dict(n_probes=0, rank1_error=None, eer=None, eer_probe_normalized=None, twin_errors=0)
    genuine, imp = genuine_impostor(scores[rows], p_subj[rows], g_subj)
    eer_pn = None
    if normalized is not None and imp.size:
        eer_pn = equal_error_rate(*genuine_impostor(normalized[rows], p_subj[rows], g_subj))[0]
    return dict(n_probes=n, rank1_error=float(wrong[rows].mean()),
                eer=equal_error_rate(genuine, imp)[0] if imp.size else None, eer_probe_normalized=eer_pn,
                twin_errors=int(is_twin_error[rows].sum()))


def _twin_map(labels: list[ScanLabel]) -> dict[int, int]:
    twins = {}
    for label in labels:
        if label.twin_of is not None:
            twins[label.subject] = label.twin_of
            twins[label.twin_of] = label.subject
    return twins


def _ordered(strengths: set) -> list[str]:
    return [s for s in STRENGTHS if s in strengths] + sorted(strengths - set(STRENGTHS))


def _scores(values: np.ndarray, what: str) -> np.ndarray:
    values = np.asarray(values, dtype=np.float64).reshape(-1)
    if values.size == 0:
        raise FacescanError(f"no {what} scores: an EER needs at least one {what} pair")
    if not np.isfinite(values).all():
        raise FacescanError(f"{what} scores contain non-finite values")
    return values
