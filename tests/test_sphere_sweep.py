"""The radius sweep end to end on a tiny simulated dataset (real scans, crops, geodesics, S^3/S^2 embeddings), and `facescan sweep`.

The tests marked slow share one module fixture that simulates two 6-scan datasets and sweeps one.
"""

import json
import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.evaluation import sweep
from facescan.evaluation.datasets import cached_form_is_current
from facescan.station.cli import main
from facescan.station.commands.sweep import parse_radii

POINTS = 500  # a coarse crop keeps the test fast; the pipeline is the one the db30 sweep runs


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, data_dir):
    """3 subjects x (neutral + 1 expression), plus the same scans with one shared albedo."""
    from facescan.sim.dataset import generate_dataset
    root = tmp_path_factory.mktemp("sweep")
    generate_dataset(root / "own", subjects=3, twins=0, expressions=1, seed=5, progress=False)
    generate_dataset(root / "shared", subjects=3, twins=0, expressions=1, seed=5, albedo="shared", progress=False)
    return root


@pytest.fixture(scope="module")
def s3_result(tiny):
    return sweep.run_sweep(tiny / "own", method="s3", radii=[60.0, 150.0, math.inf], n_points=POINTS,
                           cache=tiny / "forms", processes=1, plots=tiny / "plots", scores=tiny / "s3.npz",
                           progress=False)


@pytest.mark.slow
def test_s3_sweep_rows_errors_and_recognition(s3_result, tiny):
    r = s3_result
    assert r["n_scans"] == 6 and r["n_probes"] == 3 and r["n_gallery"] == 3 and not r["failures"]
    assert [row["radius"] for row in r["radii"]] == [60.0, 150.0, None]
    assert [row["space"] for row in r["radii"]] == ["s3", "s3", "r3"]
    assert r["radii"][-1]["matcher"] == "moments-mesh" and r["radii"][0]["matcher"] == "s3-moments"
    for row in r["radii"]:
        assert set(row["embedding_error_by_subject"]) == {"0", "1", "2"}
        for s in row["embedding_error_by_subject"].values():
            assert 0 < s["mean"] < 0.2 and s["ci95"] >= 0        # two scans per subject: a finite interval
        assert 0 < row["embedding_error_d_mean"] < 0.2
        assert 0 <= row["rank1_error"] <= 1 and 0 <= row["eer"] <= 1
        assert row["not_converged"] == []                      # run to convergence from the default start
    # a sphere too small for the face distorts it more than a larger one
    assert r["radii"][0]["embedding_error_mean"] > r["radii"][1]["embedding_error_mean"]
    assert (tiny / "plots" / "sweep_s3.png").stat().st_size > 10_000
    z = np.load(tiny / "s3.npz", allow_pickle=False)
    assert z["R60"].shape == (3, 3) and z["Rinf"].shape == (3, 3) and len(z["probe_files"]) == 3
    assert list(z["gallery_files"]) == sorted(z["gallery_files"])     # manifest order: s000, s001, s002


@pytest.mark.slow
def test_sweep_cache_is_reused(s3_result, tiny):
    again = sweep.run_sweep(tiny / "own", method="s3", radii=[60.0, 150.0, math.inf], n_points=POINTS,
                            cache=tiny / "forms", processes=1, progress=False)
    assert [row["embedding_error_mean"] for row in again["radii"]] == \
        [row["embedding_error_mean"] for row in s3_result["radii"]]


@pytest.mark.slow
def test_forms_made_by_other_code_are_recomputed(s3_result, tiny):
    """Cached forms carry a hash of the canonization code: another hash (or a broken file) is not reused."""
    from facescan.recognition.canonical import CanonicalForm
    crops = sorted((tiny / "forms").glob(f"*.r3_n{POINTS}.npz"))
    sweeps = sorted((tiny / "forms").glob(f"*.sweep-s3_R60_conv_n{POINTS}.npz"))
    assert crops and sweeps
    assert all(cached_form_is_current(p) for p in crops + sweeps)
    for path in (crops[0], sweeps[0]):
        form = CanonicalForm.load(path)
        form.meta["code_version"] = "older-code"
        form.save(path)
        assert not cached_form_is_current(path)
    crops[1].write_bytes(b"not an npz file")
    assert not cached_form_is_current(crops[1])
    again = sweep.run_sweep(tiny / "own", method="s3", radii=[60.0, 150.0, math.inf], n_points=POINTS,
                            cache=tiny / "forms", processes=1, progress=False)
    assert all(cached_form_is_current(p) for p in (crops[0], crops[1], sweeps[0]))
    assert not again["failures"]
    assert [row["embedding_error_mean"] for row in again["radii"]] == \
        pytest.approx([row["embedding_error_mean"] for row in s3_result["radii"]], rel=1e-9)


@pytest.mark.slow
def test_s2_sweep_with_shared_texture(tiny):
    own = sweep.run_sweep(tiny / "own", method="s2", radii=[90.0, math.inf], n_points=POINTS,
                          cache=tiny / "forms", processes=1, progress=False)
    shared = sweep.run_sweep(tiny / "own", method="s2", radii=[90.0, math.inf], n_points=POINTS,
                             cache=tiny / "forms", processes=1, progress=False, texture_from=tiny / "shared")
    for r in (own, shared):
        assert r["radii"][0]["space"] == "s2" and r["radii"][1]["space"] == "r2"
        assert r["radii"][1]["rank1_error"] is None and 0 <= r["radii"][0]["eer"] <= 1
    # same embeddings, different texture
    assert own["radii"][0]["embedding_error_mean"] == shared["radii"][0]["embedding_error_mean"]
    assert shared["texture_from"].endswith("shared")


@pytest.mark.slow
def test_sweep_cli_json(tiny, capsys):
    code = main(["sweep", "--dataset", str(tiny / "own"), "--method", "s3", "--radii", "60,inf", "--points",
                 str(POINTS), "--cache", str(tiny / "forms"), "--processes", "1", "--json"])
    out = capsys.readouterr().out
    assert code == 0
    data = json.loads(out[out.index("{"):])
    assert data["method"] == "s3" and len(data["radii"]) == 2


def test_parse_radii():
    assert parse_radii("50, 75.5,inf") == [50.0, 75.5, math.inf]
    with pytest.raises(FacescanError, match="> 0 mm"):
        parse_radii("50,-3,inf")
    with pytest.raises(FacescanError, match="not a number"):
        parse_radii("50,abc")
    with pytest.raises(FacescanError, match="empty"):
        parse_radii(" , ")


@pytest.mark.slow
def test_sweep_bad_input(tiny):
    with pytest.raises(FacescanError, match="> 0 mm"):
        sweep.run_sweep(tiny / "own", radii=[0.0], cache=tiny / "forms", progress=False)
    with pytest.raises(FacescanError, match="iterations"):
        sweep.run_sweep(tiny / "own", radii=[60.0], iterations=0, cache=tiny / "forms", progress=False)
    with pytest.raises(FacescanError, match="texture-from"):
        sweep.run_sweep(tiny / "own", radii=[60.0], texture_from=tiny / "nowhere", cache=tiny / "forms",
                        progress=False)
    with pytest.raises(FacescanError, match="expressions"):
        sweep.select_sweep_scans({"scans": []}, expressions="x,y")


def test_confidence_interval():
    mean, half = sweep.confidence_interval_95([1.0, 2.0, 3.0])
    assert mean == 2.0 and half == pytest.approx(4.302653 * 1.0 / math.sqrt(3), rel=1e-5)
    assert math.isnan(sweep.confidence_interval_95([4.0])[1])


def _sweep_forms(tiny, radius):
    from facescan.recognition.canonical import CanonicalForm
    files = sorted((tiny / "forms").glob(f"*.sweep-s3_R{radius}_conv_n{POINTS}.npz"))
    return [CanonicalForm.load(f) for f in files]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["s3-aligned", "s3-disc"])
def test_s3_tangent_matchers_see_through_sphere_isometries(s3_result, tiny, name):
    """An O(4) rotation-reflection of an S^3 form is the same face; another subject's form is not."""
    from dataclasses import replace

    from facescan.recognition.matchers import get_matcher
    forms = _sweep_forms(tiny, 60)
    assert len(forms) == 6
    a, other = forms[0], forms[2]                      # s000_e00, s001_e00
    q, _ = np.linalg.qr(np.random.default_rng(3).normal(size=(4, 4)))
    moved = replace(a, points=a.points @ q.T)
    m = get_matcher(name)
    sa, sm, so = m.signature(a), m.signature(moved), m.signature(other)
    same, different = m.dissimilarity(sa, sm), m.dissimilarity(sa, so)
    assert same < 0.05 * different, (same, different)
    with pytest.raises(FacescanError, match="s3"):
        m.signature(_r3_form(tiny))


def _r3_form(tiny):
    from facescan.recognition.canonical import CanonicalForm
    return CanonicalForm.load(sorted((tiny / "forms").glob(f"*.r3_n{POINTS}.npz"))[0])


def test_log_map_keeps_arcs_from_the_anchor():
    from facescan.recognition.sphere_matchers import log_map
    rng = np.random.default_rng(4)
    U = rng.normal(size=(50, 4)) * 0.3 + np.array([0, 0, 0, 1.0])
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    V = log_map(U * 80.0, 0, radius=80.0)
    arcs = 80.0 * np.arccos(np.clip(U @ U[0], -1, 1))
    assert V.shape == (50, 3) and np.allclose(np.linalg.norm(V, axis=1), arcs, atol=1e-9)
    with pytest.raises(FacescanError, match="radius"):
        log_map(U, 0, radius=math.inf)
