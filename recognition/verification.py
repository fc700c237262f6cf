"""Verification calibrated once: a face-code score whose thresholds are set on training subjects, never the gallery.

A claim "this probe is enrolled person E" is scored from the two face codes alone, so a score and a
threshold mean the same on any gallery of any size. Two scores (`NORMALIZATIONS`):

    'cosine'  a . b of the unit codes (the learned projection already whitens the within-person scatter)
    'snorm'   (z(a, b) + z(b, a)) / 2,  z(a, b) = (a . b - mean_c(a . c)) / std_c(a . c) over a fixed
              cohort c of training faces (the neutral codes of the training subjects, shipped with the model)

High score = same person. 'cosine' is the default: in subject-disjoint cross-validation on the training
subjects it rejected far fewer true claims at FAR 0.001 than 'snorm' (which has the lower EER but a
heavier impostor tail): `python3 benchmarks/bench_code.py --variants`, section calibration.

`calibrate_verifier` learns where the thresholds lie by cross-fitting on the training subjects: the
projection is learned on all but one fold of subjects, and the held-out fold's genuine and impostor
claims are scored (people the projection never saw, as in use). `threshold_for_far(far)` is the
empirical (1 - far) quantile of those impostor scores. Twins are the hardest impostors and a known
special case: their claims are kept apart (`twin_scores`) and not counted in the false-accept rate,
which is the rate for unrelated people. `DEFAULT_FAR` sets the default threshold. Saved as a
versioned JSON header + npz (no pickle) beside the face-code model.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError

VERIFIER_FORMAT = "facescan-code-verifier"
VERIFIER_VERSION = 1
DEFAULT_FAR = 0.001
NORMALIZATIONS = ("cosine", "snorm")


def score_claims(probes: np.ndarray, enrolled: np.ndarray, cohort: np.ndarray, normalization: str) -> np.ndarray:
    """(P, G) float64 scores of codes by a named normalization (`NORMALIZATIONS`)."""
    if normalization == "snorm":
        return snorm_scores(probes, enrolled, cohort)
    return (np.atleast_2d(np.asarray(probes, dtype=np.float32)) @ np.atleast_2d(np.asarray(enrolled, dtype=np.float32)).T
            ).astype(np.float64)


def cohort_statistics(codes: np.ndarray, cohort: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(mean (n,), std (n,)) of each code's dot products with the cohort codes."""
    sims = np.atleast_2d(np.asarray(codes, dtype=np.float32)) @ np.asarray(cohort, dtype=np.float32).T
    sims = sims.astype(np.float64)
    return sims.mean(1), np.maximum(sims.std(1), 1e-6)


def snorm_scores(probes: np.ndarray, enrolled: np.ndarray, cohort: np.ndarray, *,
                 enrolled_statistics: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """(P, G) float64 symmetric cohort-normalized scores (module docstring); high = same person.

    `enrolled_statistics` (mean, std) of the enrolled codes against the cohort may be given
    (computed once at enrollment) instead of being recomputed.
    """
    probes = np.atleast_2d(np.asarray(probes, dtype=np.float32))
    enrolled = np.atleast_2d(np.asarray(enrolled, dtype=np.float32))
    raw = (probes @ enrolled.T).astype(np.float64)
    pm, ps = cohort_statistics(probes, cohort)
    em, es = enrolled_statistics if enrolled_statistics is not None else cohort_statistics(enrolled, cohort)
    return 0.5 * ((raw - pm[:, None]) / ps[:, None] + (raw - np.asarray(em)[None, :]) / np.asarray(es)[None, :])


@dataclass
class Verifier:
    """How claims are scored, and the out-of-fold score distributions that place its thresholds.

    Attributes
    ----------
    cohort : (m, d) float32, unit codes of the training subjects' neutral scans (made by the model in use)
    impostor_scores : (a,) float64, sorted: out-of-fold scores of claims by an unrelated person
    genuine_scores : (b,) float64, sorted: out-of-fold scores of true claims
    normalization : one of `NORMALIZATIONS`
    twin_scores : (c,) float64, sorted: out-of-fold scores of claims by the enrolled person's twin
    meta : dict, JSON facts (folds, subjects, model meta)
    """

    cohort: np.ndarray
    impostor_scores: np.ndarray
    genuine_scores: np.ndarray
    normalization: str = "cosine"
    twin_scores: np.ndarray = field(default_factory=lambda: np.empty(0))
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.cohort = np.ascontiguousarray(np.atleast_2d(self.cohort), dtype=np.float32)
        self.impostor_scores = np.sort(np.asarray(self.impostor_scores, dtype=np.float64).ravel())
        self.genuine_scores = np.sort(np.asarray(self.genuine_scores, dtype=np.float64).ravel())
        self.twin_scores = np.sort(np.asarray(self.twin_scores, dtype=np.float64).ravel())
        if self.normalization not in NORMALIZATIONS:
            raise FacescanError(f"unknown verification score {self.normalization!r}; expected one of {NORMALIZATIONS}")
        if len(self.cohort) < 3 or self.impostor_scores.size == 0 or self.genuine_scores.size == 0:
            raise FacescanError("a verifier needs a cohort of >= 3 codes and calibration scores; calibrate it again")

    def scores(self, probes: np.ndarray, enrolled: np.ndarray) -> np.ndarray:
        """(P, G) calibrated scores of probe codes against enrolled codes (high = same person)."""
        probes, enrolled = np.atleast_2d(probes), np.atleast_2d(enrolled)
        if probes.shape[1] != self.cohort.shape[1] or enrolled.shape[1] != self.cohort.shape[1]:
            raise FacescanError(f"the verifier's cohort has {self.cohort.shape[1]}-dimensional codes, the claim "
                                f"{probes.shape[1]}: the model and its verifier differ; calibrate again")
        return score_claims(probes, enrolled, self.cohort, self.normalization)

    def threshold_for_far(self, far: float) -> float:
        """The score threshold (accept when score >= it) whose out-of-fold false-accept rate is `far`."""
        far = float(far)
        n = self.impostor_scores.size
        if not 0 < far < 1:
            raise FacescanError(f"a false-accept rate must be in (0, 1), got {far}")
        if far < 1.0 / n:
            raise FacescanError(f"the verifier was calibrated on {n} impostor claims, too few to place a threshold at "
                                f"FAR {far:g} (at least {1.0 / n:.2g}); give a larger --far")
        # the smallest score above which at most far * n impostors lie
        return float(self.impostor_scores[min(n - 1, int(np.ceil((1.0 - far) * n)))])

    @property
    def default_threshold(self) -> float:
        return self.threshold_for_far(DEFAULT_FAR)

    def expected_frr(self, threshold: float) -> float:
        """The out-of-fold false-reject rate at a threshold (what calibration predicts)."""
        return float(np.searchsorted(self.genuine_scores, threshold, side="left") / self.genuine_scores.size)

    def verify(self, probe: np.ndarray, enrolled: np.ndarray, *, far: float | None = None) -> tuple[bool, float, float]:
        """(accepted, score, threshold) for one claim: probe code (d,) against one enrolled code (d,)."""
        threshold = self.threshold_for_far(DEFAULT_FAR if far is None else far)
        score = float(self.scores(probe, enrolled)[0, 0])
        return score >= threshold, score, threshold

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        header = dict(format=VERIFIER_FORMAT, format_version=VERIFIER_VERSION, normalization=self.normalization,
                      meta=self.meta)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.name + ".partial.npz")
        np.savez(partial, cohort=self.cohort, impostor_scores=self.impostor_scores, genuine_scores=self.genuine_scores,
                 twin_scores=self.twin_scores, header=np.array(json.dumps(header)))
        partial.replace(path)
        return path


def verifier_path(model_path: str | Path) -> Path:
    """Where the verifier of a face-code model lives: beside it, ``<model>.verifier.npz``."""
    model_path = Path(model_path)
    return model_path.with_name(model_path.stem + ".verifier.npz")


def load_verifier(path: str | Path) -> Verifier:
    """The verifier saved at `path` (never unpickles); FacescanError saying what to do if absent or unreadable."""
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no verifier calibration at {path}: train the face code again "
                            "(python3 -m facescan.evaluation.codes train ...), which calibrates it")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        header = json.loads(str(arrays.pop("header")))
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as error:
        raise FacescanError(f"{path} is not a verifier calibration ({error}); train the face code again") from None
    if header.get("format") != VERIFIER_FORMAT or header.get("format_version") != VERIFIER_VERSION:
        raise FacescanError(f"{path} holds {header.get('format')!r} version {header.get('format_version')}, expected "
                            f"{VERIFIER_FORMAT!r} version {VERIFIER_VERSION}: train the face code again")
    return Verifier(arrays["cohort"], arrays["impostor_scores"], arrays["genuine_scores"],
                    normalization=header.get("normalization", "cosine"),
                    twin_scores=arrays.get("twin_scores", np.empty(0)), meta=header.get("meta", {}))


def calibrate_verifier(residuals: np.ndarray, subjects, neutral, fit, *, folds: int = 3, cohort_codes: np.ndarray,
                       normalization: str = "cosine", twins: dict | None = None) -> Verifier:
    """A verifier from training vectors by subject-disjoint cross-fitting (module docstring).

    Parameters
    ----------
    residuals : (n, c) raw code vectors of the training scans
    subjects : (n,) subject labels; neutral : (n,) bool, the scans that enroll (one per subject)
    fit : callable(residuals, subjects) -> function mapping raw vectors (m, c) to unit codes (m, d)
    folds : subject folds (round robin over sorted subject ids)
    cohort_codes : (m, d) the deployed model's codes of all training subjects' neutral scans
    normalization : one of `NORMALIZATIONS`
    twins : subject -> twin subject (both ways); their claims go to `twin_scores`, not the impostors
    """
    x = np.asarray(residuals, dtype=np.float64)
    subjects = np.asarray(subjects)
    neutral = np.asarray(neutral, dtype=bool)
    twins = twins or {}
    ids = np.unique(subjects)
    if ids.size < 3 * folds:
        raise FacescanError(f"calibrating the verifier needs >= {3 * folds} training subjects, got {ids.size}")
    fold_of = {s: k % folds for k, s in enumerate(ids)}
    fold = np.array([fold_of[s] for s in subjects])
    genuine, impostor, twin = [], [], []
    for f in range(folds):
        train, test = fold != f, fold == f
        encode = fit(x[train], subjects[train])
        cohort = encode(x[train & neutral])
        enrolled_rows = np.flatnonzero(test & neutral)
        probe_rows = np.flatnonzero(test & ~neutral)
        s = score_claims(encode(x[probe_rows]), encode(x[enrolled_rows]), cohort, normalization)
        same = subjects[probe_rows][:, None] == subjects[enrolled_rows][None, :]
        related = np.array([[twins.get(a) == b for b in subjects[enrolled_rows]] for a in subjects[probe_rows]])
        genuine.append(s[same])
        impostor.append(s[~same & ~related])
        twin.append(s[related])
    return Verifier(cohort_codes, np.concatenate(impostor), np.concatenate(genuine), normalization=normalization,
                    twin_scores=np.concatenate(twin),
                    meta=dict(folds=folds, training_subjects=int(ids.size), normalization=normalization,
                              calibration="subject-disjoint cross-fitting; twin claims kept apart"))
