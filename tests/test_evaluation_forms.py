"""Evaluating a matcher on a dataset's canonical forms: gallery and probes, failed probes, training, plots."""

import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.evaluation.evaluate import count_failed_probes, evaluate_forms, split_gallery_probes, whole_subjects
from facescan.evaluation.metrics import ScanLabel
from facescan.recognition.canonical import CanonicalForm

N_SUBJECTS = 6
EXPRESSIONS = ("smile", "frown")


def blob(rng, scale, n=240):
    """A flattened random point cloud with a strip of triangles and the two frame landmarks."""
    pts = rng.normal(size=(n, 3)) * scale
    pts[:, 2] += 0.01 * (pts[:, 0] ** 2 - pts[:, 1] ** 2)
    order = np.argsort(pts[:, 0])
    faces = np.stack([order[:-2], order[1:-1], order[2:]], 1)
    nose = int(np.argmax(pts[:, 2] - 0.01 * (pts ** 2).sum(1)))
    sellion = int(np.argmax(pts[:, 1]))
    return CanonicalForm(points=pts, faces=faces, space="r3", radius=math.inf, surface_points=pts,
                         landmarks={"nose_tip": nose, "sellion": sellion})


def dataset(seed=0):
    """Forms and manifest entries: each subject one shape (its own proportions), each expression a small jitter."""
    rng = np.random.default_rng(seed)
    forms, scans = [], []
    for s in range(N_SUBJECTS):
        shape = blob(np.random.default_rng(100 + s), (30.0 + 3 * s, 27.0 - 2 * s, 9.0 + s))
        for k, expression in enumerate(("neutral",) + EXPRESSIONS):
            points = shape.points + (0 if k == 0 else rng.normal(scale=0.05, size=shape.points.shape))
            forms.append(CanonicalForm(points=points, faces=shape.faces, space="r3", radius=math.inf,
                                       surface_points=points, landmarks=shape.landmarks))
            scans.append(dict(file=f"s{s:03d}_e{k:02d}.ply", subject=s, expression=expression,
                              strength="neutral" if k == 0 else "mild"))
    return forms, scans


def test_every_probe_found_and_the_arrays_line_up():
    from facescan.recognition.matchers import get_matcher
    forms, scans = dataset()
    summary, extra = evaluate_forms(forms, scans, get_matcher("moments-mesh"), processes=1)
    n_probes = N_SUBJECTS * len(EXPRESSIONS)
    assert summary["n_probes"] == n_probes and summary["n_subjects"] == N_SUBJECTS
    assert summary["rank1_error"] == 0 and summary["failed_probes"] == [] and summary["training"] == "none"
    assert extra["scores"].shape == (n_probes, N_SUBJECTS)
    assert extra["genuine"].size == n_probes and extra["impostor"].size == n_probes * (N_SUBJECTS - 1)
    assert extra["genuine"].max() < extra["impostor"].min()
    assert summary["seconds_per_signature"] > 0 and "plots" not in summary


def test_a_probe_that_did_not_canonize_counts_as_an_error():
    from facescan.recognition.matchers import get_matcher
    forms, scans = dataset()
    forms[1] = None                                   # s000's first expression
    summary, _ = evaluate_forms(forms, scans, get_matcher("moments-mesh"), processes=1)
    n_probes = N_SUBJECTS * len(EXPRESSIONS)
    assert summary["failed_probes"] == ["s000_e01.ply"]
    assert summary["n_probes"] == n_probes and summary["rank1_error"] == pytest.approx(1 / n_probes)


def test_trainable_matcher_is_cross_validated():
    from facescan.recognition.matchers import get_matcher
    forms, scans = dataset()
    summary, extra = evaluate_forms(forms, scans, get_matcher("lda:moments-mesh"), folds=3, processes=1)
    assert summary["training"] == "subject-disjoint 3-fold cross-validation"
    assert np.isfinite(extra["scores"]).all() and summary["n_probes"] == N_SUBJECTS * len(EXPRESSIONS)


def test_plots_are_written_per_system(tmp_path):
    from facescan.recognition.matchers import get_matcher
    forms, scans = dataset()
    summary, _ = evaluate_forms(forms, scans, get_matcher("moments-mesh"), plots_dir=tmp_path, title="blobs",
                                processes=1)
    assert [p.rsplit("/", 1)[-1] for p in summary["plots"]] == ["cmc_blobs.png", "mds_blobs.png", "roc_blobs.png"]
    for path in summary["plots"]:
        assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_whole_subjects_fill_the_cap_in_order():
    labels = [ScanLabel(0)] * 3 + [ScanLabel(1)] * 3 + [ScanLabel(2)] * 4 + [ScanLabel(3)]
    chosen, n = whole_subjects(list(range(len(labels))), labels, cap=7)
    assert chosen == [0, 1, 2, 3, 4, 5, 10] and n == 3   # subject 2 (4 scans) does not fit, subject 3 does
    assert whole_subjects(list(range(len(labels))), labels, cap=2) == ([10], 1)   # only the one-scan subject fits


def test_split_and_failed_probe_counting():
    forms, scans = dataset()
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok, gallery, probes = split_gallery_probes(forms, labels)
    assert len(ok) == len(forms) and len(gallery) == N_SUBJECTS and set(gallery) | set(probes) == set(ok)
    assert all(labels[i].expression == "neutral" for i in gallery)
    with pytest.raises(FacescanError, match="neutral"):
        split_gallery_probes([f if labels[i].expression != "neutral" else None for i, f in enumerate(forms)], labels)
    summary = dict(n_probes=9, rank1_error=1 / 9)
    count_failed_probes(summary, ["a.ply", "b.ply", "c.ply"])
    assert summary == dict(n_probes=12, rank1_error=pytest.approx(4 / 12))
