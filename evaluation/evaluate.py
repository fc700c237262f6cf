"""Evaluate one matcher on the canonical forms of a dataset: signatures, probe-vs-gallery scores, summary, plots.

The protocol is the paper's: the neutral scan of each subject is the gallery, every other
scan a probe. The forms come from `facescan.evaluation.datasets.canonize_dataset`.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError
from facescan.evaluation.cross_validation import cross_validated_scores
from facescan.evaluation.metrics import ScanLabel, summarize
from facescan.evaluation.parallel import parallel_dissimilarity_matrix, parallel_signatures
from facescan.evaluation.plots import plot_cmc, plot_mds_map, plot_roc
from facescan.recognition.scores import genuine_impostor


def evaluate_forms(forms: list, scans: list[dict], matcher, *, plots_dir=None, mds_max_scans: int = 300,
                   title: str = "", folds: int = 3, processes: int = 2) -> tuple[dict, dict]:
    """Signatures, probe-vs-gallery dissimilarities and the summary for canonical forms of a dataset.

    The neutral scan of each subject is the gallery; every other scan is a probe.
    A probe whose canonization failed counts as a rank-1 error (it is listed in ``failed_probes``).
    A trainable matcher (``matcher.trainable``, e.g. 'lda:...') is scored by subject-disjoint
    cross-validation (`cross_validated_scores`), never fitted on the subjects it is tested on.

    Returns
    -------
    summary : dict (see `summarize`, plus failed_probes, training, seconds_per_signature, seconds_per_match,
        seconds_per_face, and plots when `plots_dir` is given)
    extra : dict with the arrays (scores, genuine, impostor, cmc) for plotting several systems together
    """
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok, gallery_idx, probe_idx = split_gallery_probes(forms, labels)
    failed_probes = [scans[i]["file"] for i, f in enumerate(forms) if f is None and labels[i].expression != "neutral"]
    start = time.perf_counter()
    signatures = dict(zip(ok, parallel_signatures(matcher, [forms[i] for i in ok], processes=processes)))
    t_signature = (time.perf_counter() - start) / len(ok)
    start = time.perf_counter()
    trained = bool(getattr(matcher, "trainable", False))
    if trained:
        scores = cross_validated_scores(matcher.name, signatures, labels, probe_idx, gallery_idx, folds=folds)
    else:
        scores = parallel_dissimilarity_matrix(matcher, [signatures[i] for i in probe_idx],
                                               [signatures[i] for i in gallery_idx], processes=processes)
    # per pair and per process: pairwise matchers ran on `processes` workers at once
    t_match = (time.perf_counter() - start) / scores.size * (processes if not hasattr(matcher, "matrix") else 1)
    probes, gallery = [labels[i] for i in probe_idx], [labels[i] for i in gallery_idx]
    summary = summarize(scores, probes, gallery)
    count_failed_probes(summary, failed_probes)
    summary["failed_probes"] = failed_probes
    summary["training"] = f"subject-disjoint {folds}-fold cross-validation" if trained else "none"
    summary["seconds_per_signature"] = t_signature
    summary["seconds_per_match"] = t_match
    canonize_seconds = [f.meta.get("timings", {}).get("total") for i, f in enumerate(forms) if f is not None]
    canonize_seconds = [s for s in canonize_seconds if s is not None]
    summary["seconds_per_face"] = (float(np.median(canonize_seconds)) if canonize_seconds else 0.0) + t_signature
    genuine, impostor = genuine_impostor(scores, np.array([p.subject for p in probes]),
                                         np.array([g.subject for g in gallery]))
    extra = dict(scores=scores, genuine=genuine, impostor=impostor, cmc=np.array(summary["cmc"]))
    if plots_dir is not None:
        name = title or getattr(matcher, "name", "matcher")
        summary["plots"] = plot_system(Path(plots_dir), name, matcher, summary, extra, signatures, labels,
                                       trained=trained, mds_max_scans=mds_max_scans, processes=processes)
    return summary, extra


def split_gallery_probes(forms: list, labels: list[ScanLabel]) -> tuple[list[int], list[int], list[int]]:
    """Indices of the canonized scans, of the gallery among them (neutral scans) and of the probes (the rest)."""
    ok = [i for i, f in enumerate(forms) if f is not None]
    gallery_idx = [i for i in ok if labels[i].strength == "neutral" or labels[i].expression == "neutral"]
    in_gallery = set(gallery_idx)
    probe_idx = [i for i in ok if i not in in_gallery]
    if not gallery_idx or not probe_idx:
        raise FacescanError("the dataset needs a neutral (gallery) scan and at least one expressive probe that canonize")
    return ok, gallery_idx, probe_idx


def count_failed_probes(summary: dict, failed_probes: list) -> None:
    """Count probes that could not be canonized as rank-1 errors of `summary` (in place), not out of the statistics."""
    if failed_probes:
        n = summary["n_probes"] + len(failed_probes)
        summary["rank1_error"] = (summary["rank1_error"] * summary["n_probes"] + len(failed_probes)) / n
        summary["n_probes"] = n


def plot_system(plots_dir: Path, name: str, matcher, summary: dict, extra: dict, signatures: dict,
                labels: list[ScanLabel], *, trained: bool, mds_max_scans: int, processes: int) -> list[str]:
    """ROC, CMC and MDS map of one evaluated system as roc_NAME.png, cmc_NAME.png, mds_NAME.png; their paths."""
    plot_roc({name: (extra["genuine"], extra["impostor"])}, plots_dir / f"roc_{name}.png", title=f"ROC: {name}")
    plot_cmc({name: summary["cmc"]}, plots_dir / f"cmc_{name}.png", title=f"CMC: {name}")
    ok = list(signatures)
    # Fig. 6 wants all-vs-all: keep whole subjects until a pairwise (ICP-style) matrix would
    # get too costly; vectorized signatures are cheap enough for every scan.
    cap = mds_max_scans if not hasattr(matcher, "matrix") else max(mds_max_scans, len(ok))
    chosen, n_subjects = whole_subjects(ok, labels, cap)
    chosen_signatures = [signatures[i] for i in chosen]
    if trained:  # the picture only: fitted on everything it shows (stated in its title)
        matcher.fit([signatures[i] for i in ok], [labels[i].subject for i in ok])
        name_note = " (metric fitted on these scans)"
    else:
        name_note = ""
    all_vs_all = parallel_dissimilarity_matrix(matcher, chosen_signatures, chosen_signatures, processes=processes)
    plot_mds_map(all_vs_all, [labels[i] for i in chosen], plots_dir / f"mds_{name}.png",
                 title=f"{name}: {n_subjects} subjects, {len(chosen)} scans{name_note}")
    return sorted(str(p) for p in plots_dir.glob(f"*_{name}.png"))


def whole_subjects(indices: list[int], labels: list[ScanLabel], cap: int) -> tuple[list[int], int]:
    """The scans (in order) of the subjects met first whose scans all fit within `cap`; and how many subjects."""
    chosen, subjects_seen = [], []
    for i in indices:
        if labels[i].subject not in subjects_seen:
            if len(chosen) + sum(1 for j in indices if labels[j].subject == labels[i].subject) > cap:
                continue
            subjects_seen.append(labels[i].subject)
        if labels[i].subject in subjects_seen:
            chosen.append(i)
    return chosen, len(subjects_seen)
