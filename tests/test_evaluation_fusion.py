"""Cross-validated score fusion: learns weights without seeing the subjects it scores, and helps when matchers err apart."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.evaluation.cross_validation import cross_validated_fusion
from facescan.evaluation.metrics import ScanLabel, summarize
from facescan.recognition.scores import normalize_rows


def synthetic(n_subjects=12, per_subject=4, seed=0):
    """Two matchers whose mistakes fall on different probes; a fusion of both should make none."""
    rng = np.random.default_rng(seed)
    gallery = [ScanLabel(subject=s) for s in range(n_subjects)]
    probes = [ScanLabel(subject=s, expression=f"e{k}", strength="mild", file=f"s{s}_e{k}")
              for s in range(n_subjects) for k in range(per_subject)]
    truth = np.array([[p.subject == g.subject for g in gallery] for p in probes])
    mats = []
    for which in range(2):
        m = 1.0 + 0.1 * rng.normal(size=truth.shape)
        m[truth] -= 0.5
        bad = np.arange(len(probes)) % 4 == which  # a quarter of the probes, different ones per matcher
        m[bad] += truth[bad] * 0.6  # the genuine score becomes worse than most impostors
        mats.append(m)
    return mats, probes, gallery


def test_fusion_beats_each_matcher():
    mats, probes, gallery = synthetic()
    alone = [summarize(m, probes, gallery)["rank1_error"] for m in mats]
    fused, folds = cross_validated_fusion(mats, probes, gallery, folds=3)
    together = summarize(fused, probes, gallery)
    assert min(alone) >= 0.15
    assert together["rank1_error"] < 0.5 * min(alone), (alone, together["rank1_error"])
    assert len(folds) == 3 and all(abs(sum(f["weights"]) - 1) < 1e-9 for f in folds)
    assert sorted(s for f in folds for s in f["test_subjects"]) == list(range(12))


def test_fusion_never_looks_at_test_subjects():
    mats, probes, gallery = synthetic()
    _, folds = cross_validated_fusion(mats, probes, gallery, folds=3)
    spoiled = [m.copy() for m in mats]
    test0 = set(folds[0]["test_subjects"])
    rows = np.array([p.subject in test0 for p in probes])
    cols = np.array([g.subject in test0 for g in gallery])
    spoiled[0][rows] = 1e3 * np.random.default_rng(1).random(spoiled[0][rows].shape)
    spoiled[0][:, cols] += 50.0
    _, again = cross_validated_fusion(spoiled, probes, gallery, folds=3)
    assert again[0]["weights"] == folds[0]["weights"]
    _, folds = cross_validated_fusion(mats, probes, gallery, folds=3, normalization="training")
    _, again = cross_validated_fusion(spoiled, probes, gallery, folds=3, normalization="training")
    assert again[0]["weights"] == folds[0]["weights"] and again[0]["scales"] == folds[0]["scales"]


def test_fusion_errors():
    mats, probes, gallery = synthetic()
    with pytest.raises(FacescanError, match=">= 2 score matrices"):
        cross_validated_fusion(mats[:1], probes, gallery)
    with pytest.raises(FacescanError, match=">= 2 score matrices"):
        cross_validated_fusion([mats[0], mats[1][:, :3]], probes, gallery)
    small, p, g = synthetic(n_subjects=4)
    with pytest.raises(FacescanError, match="at least 6 subjects"):
        cross_validated_fusion(small, p, g, folds=3)
    with pytest.raises(FacescanError, match="normalization"):
        cross_validated_fusion(mats, probes, gallery, normalization="global")
    spoiled = [m.copy() for m in mats]
    spoiled[1][0, 0] = np.nan
    with pytest.raises(FacescanError, match="non-finite"):
        cross_validated_fusion(spoiled, probes, gallery)


def scaled_rows(n_subjects=12, per_subject=4, seed=3):
    """Two matchers that rank every probe right, on scales that differ from probe to probe (x1 .. x10).

    That is what real matchers do (a puffed-cheek probe is far from everybody); pooled under one
    threshold the raw scores overlap, so only a per-probe normalization gives an EER of 0.
    """
    mats, probes, gallery = synthetic(n_subjects, per_subject, seed)
    truth = np.array([[p.subject == g.subject for g in gallery] for p in probes])
    factor = np.geomspace(1.0, 10.0, len(probes))[np.random.default_rng(seed).permutation(len(probes))]
    rng = np.random.default_rng(seed + 1)
    clean = [factor[:, None] * (2.0 + 0.1 * rng.random(truth.shape) - 1.0 * truth) for _ in range(2)]
    return clean, probes, gallery


def test_probe_normalized_fusion_puts_every_fold_on_one_scale():
    mats, probes, gallery = scaled_rows()
    assert all(summarize(m, probes, gallery)["eer"] > 0.1 for m in mats)  # raw: the scales overlap
    fused, _ = cross_validated_fusion(mats, probes, gallery, folds=3)
    result = summarize(fused, probes, gallery)
    assert result["rank1_error"] == 0 and result["eer"] == 0


def test_training_normalized_fusion_is_not_thrown_by_outliers_in_one_fold():
    """A z-norm by mean and std learned per fold gives each fold its own scale when a few diverged
    matches (huge impostor scores) sit in some folds' training subjects only; median and MAD do not."""
    mats, probes, gallery = synthetic()
    truth = np.array([[p.subject == g.subject for g in gallery] for p in probes])
    rng = np.random.default_rng(4)
    clean = [2.0 + 0.1 * rng.random(truth.shape) - 1.0 * truth for _ in range(2)]
    _, folds = cross_validated_fusion(clean, probes, gallery, folds=3)
    fold0 = set(folds[0]["test_subjects"])
    rows = np.flatnonzero([p.subject in fold0 for p in probes])
    for m in clean:  # diverged matches of fold 0's probes: the other folds train on them, fold 0 does not
        for r in rows[:3]:
            m[r, (probes[r].subject + 1) % len(gallery)] = 1e4
    fused, folds = cross_validated_fusion(clean, probes, gallery, folds=3, normalization="training")
    result = summarize(fused, probes, gallery)
    assert result["rank1_error"] == 0 and result["eer"] == 0, [f["scales"] for f in folds]


def test_normalize_rows():
    scores = np.array([[1.0, 2.0, 3.0, 4.0, 100.0], [10.0, 20.0, 30.0, 40.0, 1000.0], [5.0, 5.0, 5.0, 5.0, 5.0]])
    z = normalize_rows(scores)
    np.testing.assert_allclose(z[0], z[1])               # scale-free per probe
    assert z[0, 2] == 0 and z[0, 4] > 30                 # the median maps to 0; an outlier stays an outlier
    np.testing.assert_allclose(z[0, :4], (scores[0, :4] - 3.0) / 1.4826)  # MAD of row 0 is 1 (robust)
    np.testing.assert_array_equal(z[2], 0.0)             # a constant row does not divide by zero
    with pytest.raises(FacescanError, match="G >= 3"):
        normalize_rows(scores[:, :2])
