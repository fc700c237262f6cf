"""Recognition metrics on synthetic score matrices whose EER, rank-1 error, CMC and twin errors are known."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.evaluation import metrics as ev
from facescan.evaluation.datasets import cache_code_versions, canonize_dataset, form_cache_path
from facescan.evaluation.metrics import ScanLabel
from facescan.evaluation.plots import classical_mds, plot_cmc, plot_mds_map, plot_roc
from facescan.recognition.scores import rerank, top_candidates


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
    xy = classical_mds(d)
    d2 = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    assert np.abs(d2 - d).max() < 1e-8


def test_plots_are_written(tmp_path):
    probes, gallery = make_labels()
    rng = np.random.default_rng(2)
    genuine, impostor = rng.normal(1, 0.3, 50), rng.normal(2, 0.3, 200)
    roc = plot_roc({"a": (genuine, impostor)}, tmp_path / "roc.png")
    cmc = plot_cmc({"a": np.array([0.5, 0.9, 1.0])}, tmp_path / "cmc.png")
    labels = gallery + probes
    d = rng.uniform(1, 2, (12, 12))
    mds = plot_mds_map(d + d.T, labels, tmp_path / "mds.png")
    for path in (roc, cmc, mds):
        assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 5000


def test_pinned_cache_uses_forms_of_other_code_only_when_asked(tmp_path):
    """check_code_version=False (a pinned cache) takes a readable form of older code as it is; the default remakes it."""
    from facescan.recognition.canonical import CanonicalForm
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(10, 3)) * 20
    form = CanonicalForm(points=pts, faces=np.array([[0, 1, 2], [2, 3, 4]]), space="r3", radius=np.inf,
                         surface_points=pts.copy(), meta=dict(code_version="older-code"))
    scans = [dict(file="s000_e00.ply", subject=0, expression="neutral")]
    form.save(form_cache_path(tmp_path, "s000_e00.ply", method="r3", radius=np.inf, n_points=10))
    pinned, failures = canonize_dataset(tmp_path, scans, method="r3", radius=np.inf, n_points=10,
                                        cache_dir=tmp_path, processes=1, progress=False, check_code_version=False)
    assert not failures and np.array_equal(pinned[0].points, pts)
    assert cache_code_versions(pinned + [None]) == {"older-code": 1}
    # the checked default does not reuse it: it tries to remake the form (the PLY is absent here, so it fails)
    checked, failures = canonize_dataset(tmp_path, scans, method="r3", radius=np.inf, n_points=10,
                                         cache_dir=tmp_path, processes=1, progress=False)
    assert checked[0] is None and len(failures) == 1 and failures[0]["file"] == "s000_e00.ply"


def test_rerank_reorders_only_the_short_list_and_keeps_the_values():
    scores = np.array([[0.0, 1.0, 2.0, 9.0],      # probe 0: first stage prefers column 0
                       [5.0, 4.0, 3.0, 0.5]])     # probe 1: prefers column 3, then 2
    candidates = top_candidates(scores, 2)
    assert candidates.tolist() == [[0, 1], [3, 2]]
    refined = np.array([[7.0, 2.0],               # the finer matcher says column 1 for probe 0
                        [1.0, 8.0]])              # and agrees with the first stage for probe 1
    out = rerank(scores, refined, candidates)
    assert out[0].tolist() == [1.0, 0.0, 2.0, 9.0]
    assert out[1].tolist() == scores[1].tolist()
    assert sorted(out.ravel()) == sorted(scores.ravel())   # same values: a threshold keeps its meaning
    ranks = ev.match_ranks(out, np.array([1, 3]), np.arange(4))
    assert ranks.tolist() == [1, 1]


def test_rerank_bad_input():
    scores = np.zeros((2, 3))
    with pytest.raises(FacescanError, match="top >= 1"):
        top_candidates(scores, 0)
    with pytest.raises(FacescanError, match="shape"):
        rerank(scores, np.zeros((2, 2)), np.zeros((2, 3), dtype=int))
    with pytest.raises(FacescanError, match="not finite"):
        rerank(scores, np.array([[0.0, np.nan], [0.0, 1.0]]), np.array([[0, 1], [0, 1]]))
