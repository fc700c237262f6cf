"""Cross-validated score fusion: learns weights without seeing the subjects it scores, and helps when matchers err apart."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from recognition.evaluation import ScanLabel, cross_validated_fusion, summarize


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
