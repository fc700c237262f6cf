"""Recognition metrics on synthetic score matrices whose EER, rank-1 error, CMC and twin errors are known."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from recognition import evaluation as ev
from recognition.evaluation import ScanLabel


def test_eer_discrete_known_answer():
    eer, threshold = ev.equal_error_rate([1, 2, 3, 4], [3.5, 5, 6, 7])
    assert eer == pytest.approx(0.25)
    far, frr, t = ev.roc_curve([1, 2, 3, 4], [3.5, 5, 6, 7])
    i = list(t).index(threshold)
    assert far[i] == pytest.approx(0.25) and frr[i] == pytest.approx(0.25)


def test_eer_separable_is_zero_and_swapped_is_one():
    assert ev.equal_error_rate([0.1, 0.2], [0.5, 0.9])[0] == pytest.approx(0.0)
    assert ev.equal_error_rate([0.5, 0.9], [0.1, 0.2])[0] == pytest.approx(1.0)


def test_eer_continuous_known_answer():
    rng = np.random.default_rng(0)
    genuine = rng.uniform(0.0, 1.0, 40000)   # FRR(t) = 1 - t
    impostor = rng.uniform(0.8, 1.8, 40000)  # FAR(t) = t - 0.8  -> equal at t = 0.9, EER 0.1
    eer, threshold = ev.equal_error_rate(genuine, impostor)
    assert eer == pytest.approx(0.10, abs=0.005)
    assert threshold == pytest.approx(0.9, abs=0.01)


def test_eer_rejects_empty_and_nan():
    with pytest.raises(FacescanError, match="impostor"):
        ev.equal_error_rate([1.0], [])
    with pytest.raises(FacescanError, match="non-finite"):
        ev.equal_error_rate([1.0, np.nan], [2.0])


def make_labels():
    # subjects 0..3, subjects 2 and 3 twins; one neutral each in the gallery, two probes each
    gallery = [ScanLabel(s, twin_of=(3 if s == 2 else 2 if s == 3 else None)) for s in range(4)]
    probes = []
    for s in range(4):
        probes.append(ScanLabel(s, "smile", "mild", False, gallery[s].twin_of, f"s{s}_mild"))
        probes.append(ScanLabel(s, "jaw", "extreme", True, gallery[s].twin_of, f"s{s}_open"))
    return probes, gallery


def test_rank1_cmc_twins_and_splits_known_answer():
    probes, gallery = make_labels()
    scores = np.full((8, 4), 5.0) + np.arange(4)[None, :] * 0.1  # impostor baseline, no ties
    for i, p in enumerate(probes):
        scores[i, p.subject] = 1.0  # correct
    scores[3, 2] = 0.5   # probe s1_open -> identified as subject 2 (not its twin): error, rank 2
    scores[5, 3] = 0.5   # probe s2_open -> identified as its twin 3
    scores[6, 2] = 0.4   # probe s3_mild -> identified as its twin 2
    scores[6, 0] = 0.9   # ... and subject 0 also ahead: true subject at rank 3
    summary = ev.summarize(scores, probes, gallery)
    assert summary["n_subjects"] == 4 and summary["n_probes"] == 8
    assert summary["rank1_error"] == pytest.approx(3 / 8)
    assert summary["twin_errors"] == 2
    assert summary["rank1_error_without_twins"] == pytest.approx(1 / 8)
    assert summary["rank1_error_open"] == pytest.approx(2 / 4)
    assert summary["rank1_error_closed"] == pytest.approx(1 / 4)
    assert summary["by_strength"]["extreme"]["rank1_error"] == pytest.approx(0.5)
    assert summary["by_strength"]["mild"]["twin_errors"] == 1
    assert summary["cmc"] == pytest.approx([5 / 8, 7 / 8, 1.0, 1.0])
    assert {e["file"]: e["twin"] for e in summary["errors"]} == {"s1_open": False, "s2_open": True, "s3_mild": True}
    assert list(summary["by_strength"]) == ["mild", "extreme"]


def test_ties_count_against_the_probe():
    probes, gallery = make_labels()
    constant = np.ones((8, 4))
    summary = ev.summarize(constant, probes, gallery)
    assert summary["rank1_error"] == 1.0
    assert summary["eer"] == pytest.approx(0.5)  # chance


def test_multiple_gallery_scans_per_subject_use_the_closest():
    scores = np.array([[3.0, 0.5, 2.0], [3.0, 4.0, 0.2]])
    ranks = ev.match_ranks(scores, np.array([0, 1]), np.array([0, 0, 1]))
    assert ranks.tolist() == [1, 1]


def test_summary_shape_mismatch_and_nan():
    probes, gallery = make_labels()
    with pytest.raises(FacescanError, match="probes"):
        ev.summarize(np.zeros((3, 4)), probes, gallery)
    bad = np.ones((8, 4))
    bad[0, 0] = np.nan
    with pytest.raises(FacescanError, match="non-finite"):
        ev.summarize(bad, probes, gallery)


def test_classical_mds_recovers_planar_distances():
    rng = np.random.default_rng(1)
    points = rng.normal(size=(30, 2)) * 10
    d = np.linalg.norm(points[:, None] - points[None], axis=-1)
    xy = ev.classical_mds(d)
    d2 = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    assert np.abs(d2 - d).max() < 1e-8


def test_plots_are_written(tmp_path):
    probes, gallery = make_labels()
    rng = np.random.default_rng(2)
    genuine, impostor = rng.normal(1, 0.3, 50), rng.normal(2, 0.3, 200)
    roc = ev.plot_roc({"a": (genuine, impostor)}, tmp_path / "roc.png")
    cmc = ev.plot_cmc({"a": np.array([0.5, 0.9, 1.0])}, tmp_path / "cmc.png")
    labels = gallery + probes
    d = rng.uniform(1, 2, (12, 12))
    mds = ev.plot_mds_map(d + d.T, labels, tmp_path / "mds.png")
    for path in (roc, cmc, mds):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000
