"""Recognition accuracy from dissimilarity matrices: EER, rank-1 error, CMC, splits, twin errors, plots.

The protocol is the paper's: the neutral scan of each subject is the gallery, every
expressive scan is a probe. From a (P, G) matrix of probe-to-gallery dissimilarities
(lower = more alike) this module computes

* the ROC and its equal error rate (EER) from genuine (same subject) and impostor scores,
* the rank-1 error and the cumulative match characteristic (CMC),
* the same split by expression strength and by open/closed mouth,
* twin errors: probes whose nearest gallery subject is their twin, counted apart,

and draws the ROC, CMC and a 2-D MDS map of all-vs-all dissimilarities (the paper's Fig. 6).
The metrics are pure numpy on given matrices; `evaluate_dataset` at the end produces the
matrices for a dataset directory (canonize every scan once, with a cache, then match).
"""

from __future__ import annotations

import functools
import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.scores import genuine_impostor, normalize_rows, rerank, robust_impostor_scale, top_candidates  # noqa: F401  (re-exported)

STRENGTHS = ("neutral", "mild", "moderate", "strong", "extreme")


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
    `normalize_rows`, None for a gallery of < 3), rank1_error_open, rank1_error_closed, twin_errors (count of probes identified as their twin),
    rank1_error_without_twins, cmc (list), by_strength {strength: {n_probes, rank1_error, eer, twin_errors}},
    errors (list of {file, subject, identified_as, twin}).
    """
    scores = np.asarray(scores, dtype=np.float64)
    if scores.shape != (len(probes), len(gallery)):
        raise FacescanError(f"score matrix is {scores.shape} but there are {len(probes)} probes and {len(gallery)} gallery scans")
    if not np.isfinite(scores).all():
        raise FacescanError("the dissimilarity matrix has non-finite entries: a matcher failed on some pair")
    p_subj = np.array([p.subject for p in probes])
    g_subj = np.array([g.subject for g in gallery])
    twins = _twin_map(list(probes) + list(gallery))
    ranks = match_ranks(scores, p_subj, g_subj)
    wrong = ranks > 1
    impostor = nearest_impostor(scores, p_subj, g_subj)
    is_twin_error = wrong & np.array([twins.get(s) == i for s, i in zip(p_subj, impostor)])

    normalized = normalize_rows(scores) if scores.shape[1] >= 3 else None

    def block(rows: np.ndarray) -> dict:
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

    genuine, imp = genuine_impostor(scores, p_subj, g_subj)
    eer, threshold = equal_error_rate(genuine, imp)
    everything = np.ones(len(probes), dtype=bool)
    mouth = np.array([p.mouth_open for p in probes])
    strengths = np.array([p.strength for p in probes])
    not_twin = ~is_twin_error
    return dict(
        n_subjects=int(np.unique(g_subj).size),
        n_probes=len(probes),
        rank1_error=float(wrong.mean()),
        eer=eer,
        eer_threshold=threshold,
        eer_probe_normalized=block(everything)["eer_probe_normalized"],
        rank1_error_open=block(mouth)["rank1_error"],
        rank1_error_closed=block(~mouth)["rank1_error"],
        twin_errors=int(is_twin_error.sum()),
        rank1_error_without_twins=float((wrong & not_twin).mean()),
        cmc=cmc_curve(scores, p_subj, g_subj).tolist(),
        by_strength={s: block(strengths == s) for s in _ordered(set(strengths.tolist()))},
        by_mouth={"open": block(mouth), "closed": block(~mouth)},
        errors=[dict(file=probes[i].file, subject=int(p_subj[i]), identified_as=int(impostor[i]),
                     twin=bool(is_twin_error[i])) for i in np.flatnonzero(wrong)],
    )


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


# ---------------------------------------------------------------------------- pictures
def classical_mds(dissimilarity: np.ndarray, *, dim: int = 2) -> np.ndarray:
    """(n, dim) float64: Torgerson's classical MDS of a symmetric (n, n) dissimilarity matrix."""
    d = np.asarray(dissimilarity, dtype=np.float64)
    d = 0.5 * (d + d.T)
    n = len(d)
    centred = -0.5 * (d ** 2 - (d ** 2).mean(axis=0) - (d ** 2).mean(axis=1)[:, None] + (d ** 2).mean())
    values, vectors = np.linalg.eigh(centred)
    order = np.argsort(values)[::-1][:dim]
    return vectors[:, order] * np.sqrt(np.clip(values[order], 0, None))[None, :] if n else np.zeros((0, dim))


def plot_roc(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, title: str = "ROC") -> Path:
    """Plot FRR against FAR (log FAR) for each named (genuine, impostor) pair; PNG at `path`."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, (genuine, impostor) in curves.items():
        far, frr, _ = roc_curve(genuine, impostor)
        eer, _ = equal_error_rate(genuine, impostor)
        ax.plot(np.maximum(far, 1e-4) * 100, frr * 100, label=f"{name} (EER {eer * 100:.2f} %)")
    ax.plot([0.01, 100], [0.01, 100], color="0.7", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlim(0.01, 100)
    ax.set_ylim(0, 100)
    ax.set_xlabel("false accept rate (%)")
    ax.set_ylabel("false reject rate (%)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return _save(fig, path)


def plot_cmc(curves: dict[str, np.ndarray], path: str | Path, *, title: str = "CMC") -> Path:
    """Plot recognition rate against rank for each named CMC curve; PNG at `path`."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, cmc in curves.items():
        cmc = np.asarray(cmc)
        ax.step(np.arange(1, cmc.size + 1), cmc * 100, where="post", label=f"{name} (rank-1 {cmc[0] * 100:.1f} %)")
    ax.set_xlabel("rank")
    ax.set_ylabel("recognition rate (%)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    return _save(fig, path)


def plot_mds_map(dissimilarity: np.ndarray, labels: list[ScanLabel], path: str | Path, *,
                 title: str = "dissimilarities (classical MDS)") -> Path:
    """The paper's Fig. 6: all-vs-all dissimilarities drawn in 2-D, one colour per subject.

    Marker: circle closed mouth, triangle open mouth, star the neutral (gallery) scan;
    marker size grows with expression strength.
    """
    plt = _pyplot()
    xy = classical_mds(dissimilarity)
    subjects = np.array([l.subject for l in labels])
    palette = plt.get_cmap("tab20")
    sizes = {s: 14 + 12 * i for i, s in enumerate(STRENGTHS)}
    fig, ax = plt.subplots(figsize=(7, 6))
    for k, subject in enumerate(np.unique(subjects)):
        colour = palette(k % 20)
        for label, (x, y) in zip(labels, xy):
            if label.subject != subject:
                continue
            marker = "*" if label.strength == "neutral" else ("^" if label.mouth_open else "o")
            ax.scatter(x, y, s=sizes.get(label.strength, 30) * (3 if marker == "*" else 1), marker=marker,
                       color=colour, edgecolors="k" if marker == "*" else "none", linewidths=0.5, alpha=0.85)
        centre = xy[subjects == subject].mean(axis=0)
        ax.annotate(str(subject), centre, fontsize=7, ha="center", va="center")
    ax.set_title(title + "\ncolour: subject; o closed, ^ open mouth, * neutral; size: strength", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    return _save(fig, path)


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _save(fig, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    _pyplot().close(fig)
    return path


def finite_or_none(value: float) -> float | None:
    """JSON has no inf/nan: map them to null."""
    return None if value is None or not math.isfinite(value) else float(value)


# ---------------------------------------------------------------------------- a whole dataset
def load_dataset_manifest(dataset_dir) -> dict:
    """The dataset's manifest.json, validated by `facescan.sim.dataset.load_manifest` (FacescanError if it is not one)."""
    from facescan.sim.dataset import load_manifest
    return load_manifest(dataset_dir)


def select_scans(manifest: dict, *, max_subjects: int | None = None, max_expressions: int | None = None) -> list[dict]:
    """Manifest scan entries, limited to the first subjects and the first expressions of each (neutral kept)."""
    scans = manifest["scans"]
    subjects = sorted({int(s["subject"]) for s in scans})
    if max_subjects is not None:
        subjects = subjects[:max_subjects]
    keep, per_subject = [], {}
    for scan in scans:
        subject = int(scan["subject"])
        if subject not in subjects:
            continue
        if scan.get("expression", "neutral") != "neutral":
            per_subject[subject] = per_subject.get(subject, 0) + 1
            if max_expressions is not None and per_subject[subject] > max_expressions:
                continue
        keep.append(scan)
    return keep


def form_cache_path(cache_dir, scan_file: str, *, method: str, radius: float, n_points: int) -> Path:
    """Where the canonical form of one scan is cached: one file per (scan, method, radius, N)."""
    space = "crop" if method == "rigid" else method
    r = "" if method in ("r3", "rigid", "r2") else f"_R{'inf' if math.isinf(radius) else f'{radius:g}'}"
    return Path(cache_dir) / f"{Path(scan_file).stem}.{space}{r}_n{n_points}.npz"


# The modules whose code decides a canonical form. A cached form made by other code is stale:
# its file name (scan, method, R, N) cannot tell, so each form carries a hash of this code.
FORM_CODE_MODULES = ("preprocess", "landmarks", "mask", "geodesics", "smacof", "spherical", "canonize")


@functools.lru_cache(maxsize=1)
def form_code_version() -> str:
    """12 hex digits of SHA-1 over the source of `FORM_CODE_MODULES` (stored as ``meta['code_version']``)."""
    digest = hashlib.sha1()
    import facescan.recognition

    folder = Path(facescan.recognition.__file__).resolve().parent
    for name in FORM_CODE_MODULES:
        digest.update((folder / f"{name}.py").read_bytes())
    return digest.hexdigest()[:12]


def load_current_form(path, *, check_code_version: bool = True):
    """The CanonicalForm cached at `path` if it is readable and made by the current code, else None.

    ``check_code_version=False`` accepts a readable form made by any code (a pinned cache: forms of
    one fixed code snapshot, kept while the canonization code changes; its version is in
    ``form.meta['code_version']`` for the caller to report).
    """
    from facescan.recognition.canonical import CanonicalForm
    path = Path(path)
    if not path.is_file():
        return None
    try:
        form = CanonicalForm.load(path)
    except FacescanError:
        return None
    if not check_code_version:
        return form
    return form if form.meta.get("code_version") == form_code_version() else None


def cached_form_is_current(path) -> bool:
    """True if `path` holds a readable form made by the current canonization code."""
    return load_current_form(path) is not None


def cache_code_versions(forms: list) -> dict[str, int]:
    """How many of `forms` (None entries skipped) each canonization code version made ('unknown' if unrecorded)."""
    counts: dict[str, int] = {}
    for form in forms:
        if form is not None:
            key = str(form.meta.get("code_version", "unknown"))
            counts[key] = counts.get(key, 0) + 1
    return counts


def _canonize_job(job: tuple) -> tuple:
    """Worker: canonize one scan (or load its cached form). Returns (index, cache path or None, error or None)."""
    index, scan_path, cache_path, method, radius, n_points = job
    cache_path = Path(cache_path)
    if cached_form_is_current(cache_path):
        return index, str(cache_path), None
    cache_path.unlink(missing_ok=True)  # a stale, broken or older-code entry is recomputed
    try:
        from facescan.geometry.surface import read_ply
        from facescan.recognition.canonize import canonize
        form = canonize(read_ply(scan_path), space=method, radius=radius, n_points=n_points)
        form.meta["scan_file"] = Path(scan_path).name
        form.meta["code_version"] = form_code_version()
        form.save(cache_path)
        return index, str(cache_path), None
    except FacescanError as error:
        return index, None, str(error)
    except Exception as error:  # a bug in a stage: report it with the scan instead of losing the whole run
        import traceback
        frames = traceback.extract_tb(error.__traceback__)
        ours = [f for f in frames if "/site-packages/" not in f.filename and "/lib/python" not in f.filename]
        where = (ours or frames)[-1]
        return index, None, (f"unexpected {type(error).__name__} in {Path(where.filename).name}:{where.lineno} "
                             f"({where.name}): {error}")


def canonize_dataset(dataset_dir, scans: list[dict], *, method: str, radius: float, n_points: int = 2500,
                     cache_dir=None, processes: int = 2, progress: bool = True,
                     check_code_version: bool = True) -> tuple[list, list]:
    """Canonize every scan once (cached under `cache_dir`, default DATASET/.forms), in parallel.

    ``check_code_version=False`` uses every readable cached form as it is, whatever code made it
    (a pinned cache, see `load_current_form`; `cache_code_versions` says which code that was);
    scans missing from the cache are still canonized with the current code.

    Returns
    -------
    forms : list of CanonicalForm or None (None where canonization failed)
    failures : list of {file, error}
    """
    from facescan.recognition.canonical import CanonicalForm
    dataset_dir = Path(dataset_dir)
    cache_dir = Path(cache_dir) if cache_dir else dataset_dir / ".forms"
    cache_dir.mkdir(parents=True, exist_ok=True)
    results, todo = [None] * len(scans), []
    for i, scan in enumerate(scans):
        cached = form_cache_path(cache_dir, scan["file"], method=method, radius=radius, n_points=n_points)
        if method == "rigid":  # an R^3 form carries its crop: reuse it rather than cropping again
            r3 = form_cache_path(cache_dir, scan["file"], method="r3", radius=math.inf, n_points=n_points)
            results[i] = load_current_form(r3, check_code_version=check_code_version)
        if results[i] is None:
            results[i] = load_current_form(cached, check_code_version=check_code_version)
        if results[i] is None:
            todo.append((i, str(dataset_dir / scan["file"]), str(cached), method, radius, n_points))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(scans), initial=len(scans) - len(todo), desc=f"canonize ({method})", unit="scan")
    outcomes = map_jobs(_canonize_job, todo, processes=processes, bar=bar)
    if bar:
        bar.close()
    failures = []
    for index, path, error in outcomes:
        if error is None:
            results[index] = CanonicalForm.load(path)
        else:
            failures.append(dict(file=scans[index]["file"], error=error))
    return results, failures


def cross_validated_scores(matcher_name: str, signatures: dict, labels: list[ScanLabel], probe_idx: list[int],
                           gallery_idx: list[int], *, folds: int = 3) -> np.ndarray:
    """(P, G) scores of a trainable matcher, never trained on the subjects it scores.

    Subjects are split into `folds` groups; for each group a fresh matcher is fitted on every scan
    of the other groups' subjects, then scores that group's probes against the whole gallery.
    """
    from facescan.recognition.matchers import dissimilarity_matrix, get_matcher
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


FUSION_NORMALIZATIONS = ("probe", "training")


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
    if normalization not in FUSION_NORMALIZATIONS:
        raise FacescanError(f"unknown fusion normalization {normalization!r}; expected one of {FUSION_NORMALIZATIONS}")
    mats = [np.asarray(m, dtype=np.float64) for m in score_matrices]
    if len(mats) < 2 or any(m.shape != (len(probes), len(gallery)) for m in mats):
        raise FacescanError(f"fusion needs >= 2 score matrices of shape ({len(probes)}, {len(gallery)}), "
                            f"got {[m.shape for m in mats]}")
    if any(not np.isfinite(m).all() for m in mats):
        raise FacescanError("a score matrix given to fusion has non-finite entries: a matcher failed on some pair")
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
        tp, tg = p_subj[train_rows], g_subj[train_cols]
        blocks = [m[np.ix_(train_rows, train_cols)] for m in mats]
        if normalization == "probe":
            scales = None
            train_z = [normalize_rows(b) for b in blocks]
            test_z = [normalize_rows(m) for m in mats]
        else:
            scales = [robust_impostor_scale(b, tp, tg) for b in blocks]
            train_z = [(b - mu) / sd for b, (mu, sd) in zip(blocks, scales)]
            test_z = [(m - mu) / sd for m, (mu, sd) in zip(mats, scales)]
        best, best_key = None, None
        for w in candidates:
            f = sum(wi * zi for wi, zi in zip(w, train_z))
            if normalization == "probe":
                f = normalize_rows(f)
            ranks = match_ranks(f, tp, tg)
            genuine, imp = genuine_impostor(f, tp, tg)
            # ties (common on small training sets) go to the most even mixture
            key = (int((ranks > 1).sum()), equal_error_rate(genuine, imp)[0], -float(np.min(w)))
            if best_key is None or key < best_key:
                best, best_key = w, key
        f = sum(wi * zi for wi, zi in zip(best, test_z))
        if normalization == "probe":
            f = normalize_rows(f)
        else:
            mu, sd = robust_impostor_scale(sum(wi * zi for wi, zi in zip(best, train_z)), tp, tg)
            f = (f - mu) / sd
        fused[test_rows] = f[test_rows]
        per_fold.append(dict(fold=fold, test_subjects=sorted(int(s) for s in subjects if fold_of[int(s)] == fold),
                             weights=[float(w) for w in best], scales=scales, normalization=normalization,
                             train_rank1_error=best_key[0] / max(int(train_rows.sum()), 1), train_eer=best_key[1]))
    return fused, per_fold


def _simplex_grid(k: int, steps: int) -> np.ndarray:
    """(c, k) weight vectors >= 0 summing to 1 on a grid of `steps` values per weight (coarser for k >= 3)."""
    import itertools
    grid = np.linspace(0.0, 1.0, steps)
    if k == 2:
        return np.stack([grid, 1.0 - grid], 1)
    # a grid of 1/10 keeps the search to a few hundred mixtures for up to 5 matrices
    n = min(steps - 1, 10) if k <= 3 else min(steps - 1, 10 if k == 4 else 5)
    return np.array([np.array(c) / n for c in itertools.product(range(n + 1), repeat=k) if sum(c) == n])


def _signature_chunk(matcher, forms: list) -> list:
    return [matcher.signature(f) for f in forms]


def parallel_signatures(matcher, forms: list, *, processes: int = 2) -> list:
    """Signatures of `forms`, split over `processes` workers when the matcher says its signature is costly.

    (A re-embedded geodesic disc costs ~1 s per form; moments and ICP subsamples cost milliseconds,
    less than starting workers.) The matcher object itself is sent to the workers, options included.
    """
    if processes <= 1 or not getattr(matcher, "costly_signature", False) or len(forms) < 8:
        return [matcher.signature(f) for f in forms]
    from multiprocessing import get_context
    chunks = [list(c) for c in np.array_split(np.arange(len(forms)), processes * 4) if len(c)]
    with get_context("spawn").Pool(processes) as pool:
        parts = pool.starmap(_signature_chunk, [(matcher, [forms[i] for i in c]) for c in chunks])
    return [s for part in parts for s in part]


def _matrix_chunk(matcher, probes: list, gallery: list) -> np.ndarray:
    from facescan.recognition.matchers import dissimilarity_matrix
    return dissimilarity_matrix(matcher, probes, gallery)


def parallel_dissimilarity_matrix(matcher, probes: list, gallery: list, *, processes: int = 2) -> np.ndarray:
    """(P, G) dissimilarities, probe rows split over `processes` workers for pairwise (ICP-style) matchers.

    The workers get `matcher` itself, so a matcher made with options (``get_matcher(name, trim=0.6)``)
    scores with those options there too.

    Vectorized matchers (those with a ``matrix`` method) and small matrices run in this process, except
    matchers marked ``parallel_rows`` (a costly matrix whose rows are independent, e.g. a cohort fusion of ICPs).
    """
    from facescan.recognition.matchers import dissimilarity_matrix
    vectorized = hasattr(matcher, "matrix") and not getattr(matcher, "parallel_rows", False)
    if processes <= 1 or vectorized or len(probes) * len(gallery) < 200 or len(probes) < 2:
        return dissimilarity_matrix(matcher, probes, gallery)
    from multiprocessing import get_context
    chunks = [list(c) for c in np.array_split(np.arange(len(probes)), processes * 4) if len(c)]
    with get_context("spawn").Pool(processes) as pool:
        # the matcher itself travels (options included; its per-signature caches do not, see Matcher.__getstate__)
        parts = pool.starmap(_matrix_chunk, [(matcher, [probes[i] for i in c], gallery) for c in chunks])
    return np.vstack(parts)


def evaluate_forms(forms: list, scans: list[dict], matcher, *, plots_dir=None, mds_max_scans: int = 300,
                   title: str = "", folds: int = 3, processes: int = 2) -> tuple[dict, dict]:
    """Signatures, probe-vs-gallery dissimilarities and the summary for canonical forms of a dataset.

    The neutral scan of each subject is the gallery; every other scan is a probe.
    A probe whose canonization failed counts as a rank-1 error (it is listed in ``failed_probes``).
    A trainable matcher (``matcher.trainable``, e.g. 'lda:...') is scored by subject-disjoint
    cross-validation (`cross_validated_scores`), never fitted on the subjects it is tested on.

    Returns
    -------
    summary : dict (see `summarize`, plus failed_probes, seconds_per_signature, seconds_per_match)
    extra : dict with the arrays (scores, genuine, impostor) for plotting several systems together
    """
    import time
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i, f in enumerate(forms) if f is not None]
    gallery_idx = [i for i in ok if labels[i].strength == "neutral" or labels[i].expression == "neutral"]
    in_gallery = set(gallery_idx)
    probe_idx = [i for i in ok if i not in in_gallery]
    failed_probes = [scans[i]["file"] for i, f in enumerate(forms) if f is None and labels[i].expression != "neutral"]
    if not gallery_idx or not probe_idx:
        raise FacescanError("the dataset needs a neutral (gallery) scan and at least one expressive probe that canonize")
    start = time.perf_counter()
    signatures = dict(zip(ok, parallel_signatures(matcher, [forms[i] for i in ok], processes=processes)))
    t_signature = (time.perf_counter() - start) / len(ok)
    gallery_signatures = [signatures[i] for i in gallery_idx]
    probe_signatures = [signatures[i] for i in probe_idx]
    start = time.perf_counter()
    trained = bool(getattr(matcher, "trainable", False))
    if trained:
        scores = cross_validated_scores(matcher.name, signatures, labels, probe_idx, gallery_idx, folds=folds)
    else:
        scores = parallel_dissimilarity_matrix(matcher, probe_signatures, gallery_signatures, processes=processes)
    t_match = (time.perf_counter() - start) / scores.size * (processes if not hasattr(matcher, "matrix") else 1)
    probes, gallery = [labels[i] for i in probe_idx], [labels[i] for i in gallery_idx]
    summary = summarize(scores, probes, gallery)
    if failed_probes:  # count unrecognisable probes against the system, not out of the statistics
        n = summary["n_probes"] + len(failed_probes)
        summary["rank1_error"] = (summary["rank1_error"] * summary["n_probes"] + len(failed_probes)) / n
        summary["n_probes"] = n
    summary["failed_probes"] = failed_probes
    summary["training"] = f"subject-disjoint {folds}-fold cross-validation" if trained else "none"
    summary["seconds_per_signature"] = t_signature
    summary["seconds_per_match"] = t_match
    canonize_seconds = [f.meta.get("timings", {}).get("total") for i, f in enumerate(forms) if f is not None]
    canonize_seconds = [s for s in canonize_seconds if s is not None]
    summary["seconds_per_face"] = (float(np.median(canonize_seconds)) if canonize_seconds else 0.0) + t_signature
    p_subj = np.array([p.subject for p in probes])
    g_subj = np.array([g.subject for g in gallery])
    genuine, impostor = genuine_impostor(scores, p_subj, g_subj)
    extra = dict(scores=scores, genuine=genuine, impostor=impostor, cmc=np.array(summary["cmc"]))
    if plots_dir is not None:
        plots_dir = Path(plots_dir)
        name = title or getattr(matcher, "name", "matcher")
        plot_roc({name: (genuine, impostor)}, plots_dir / f"roc_{name}.png", title=f"ROC: {name}")
        plot_cmc({name: summary["cmc"]}, plots_dir / f"cmc_{name}.png", title=f"CMC: {name}")
        # Fig. 6 wants all-vs-all: keep whole subjects until a pairwise (ICP-style) matrix would
        # get too costly; vectorized signatures are cheap enough for every scan.
        cap = mds_max_scans if not hasattr(matcher, "matrix") else max(mds_max_scans, len(ok))
        chosen, subjects_seen = [], []
        for i in ok:
            if labels[i].subject not in subjects_seen:
                if len(chosen) + sum(1 for j in ok if labels[j].subject == labels[i].subject) > cap:
                    continue
                subjects_seen.append(labels[i].subject)
            if labels[i].subject in subjects_seen:
                chosen.append(i)
        chosen_signatures = [signatures[i] for i in chosen]
        if trained:  # the picture only: fitted on everything it shows (stated in its title)
            matcher.fit([signatures[i] for i in ok], [labels[i].subject for i in ok])
            name_note = " (metric fitted on these scans)"
        else:
            name_note = ""
        all_vs_all = parallel_dissimilarity_matrix(matcher, chosen_signatures, chosen_signatures, processes=processes)
        plot_mds_map(all_vs_all, [labels[i] for i in chosen], plots_dir / f"mds_{name}.png",
                     title=f"{name}: {len(subjects_seen)} subjects, {len(chosen)} scans{name_note}")
        summary["plots"] = sorted(str(p) for p in plots_dir.glob(f"*_{name}.png"))
    return summary, extra


def map_jobs(function, jobs: list, *, processes: int = 1, bar=None) -> list:
    """`function` over `jobs` in a spawn pool of `processes` (in order of completion), ticking `bar`."""
    from multiprocessing import get_context

    outcomes = []
    if processes > 1 and len(jobs) > 1:
        with get_context("spawn").Pool(processes) as pool:
            for outcome in pool.imap_unordered(function, jobs):
                outcomes.append(outcome)
                if bar:
                    bar.update()
    else:
        for job in jobs:
            outcomes.append(function(job))
            if bar:
                bar.update()
    return outcomes
