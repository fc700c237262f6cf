"""Synthetic datasets: the CLI end to end, manifest round trip, reproducibility, and every bad input."""

import json

import numpy as np
import pytest

from facescan.geometry.mesh_io import read_ply
from facescan import settings
from facescan.station.cli import main
from facescan.errors import FacescanError
from facescan.sim.dataset import generate_dataset, load_manifest, plan_subjects, sellion_vertex
from facescan.sim.range_scanner import ScannerConfig

TINY = ScannerConfig().with_resolution(160, 120)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, data_dir):
    out = tmp_path_factory.mktemp("tiny") / "db"
    code = main(["sim", "dataset", "--subjects", "2", "--twins", "1", "--expressions", "2", "--seed", "5",
                 "--out", str(out), "--resolution", "160x120", "--quiet"])
    assert code == 0
    return out


def test_cli_writes_scans_and_a_valid_manifest(tiny):
    manifest = load_manifest(tiny)
    assert manifest["format"] == "facescan-dataset" and manifest["format_version"] == 1
    assert manifest["expression_model"] == "ict-linear" and manifest["albedo"] == "subject"
    scans = manifest["scans"]
    assert len(scans) == 2 * 3
    assert [s["expression"] for s in scans[:3]] == ["neutral", "smile_mild", "frown"]
    assert scans[0]["strength"] == "neutral" and scans[0]["weights"] == {}
    assert {s["twin_of"] for s in scans if s["subject"] == 0} == {1}
    assert {s["twin_of"] for s in scans if s["subject"] == 1} == {0}
    assert manifest["twin_pairs"] == [[0, 1]]
    assert manifest["scanner"]["width"] == 160 and manifest["scanner"]["depth_noise_mm"] == 0.2
    for scan in scans:
        surface = read_ply(tiny / scan["file"])
        assert surface.n_vertices == scan["n_vertices"] > 1000
        assert surface.albedo is not None and 0 < surface.albedo.mean() < 1
        nose = np.array(scan["landmarks"]["nose_tip"])
        assert np.linalg.norm(surface.vertices - nose, axis=1).min() < 4.0  # on the scanned surface (3.4 mm pixels)
        assert len(scan["landmarks"]["multipie68"]) == 68
        assert set(scan["pose"]) >= {"R", "t_mm", "yaw_deg"}


def test_manifest_round_trips_through_json(tiny):
    manifest = load_manifest(tiny)
    assert json.loads(json.dumps(manifest)) == manifest == json.loads((tiny / "manifest.json").read_text())


def test_dataset_is_reproducible_and_shared_albedo_keeps_the_geometry(tmp_path, tiny):
    again = generate_dataset(tmp_path / "again", subjects=2, twins=1, expressions=2, seed=5, config=TINY,
                             progress=False)
    assert again == load_manifest(tiny)
    assert (tmp_path / "again" / "s001_e02.ply").read_bytes() == (tiny / "s001_e02.ply").read_bytes()
    shared = generate_dataset(tmp_path / "shared", subjects=2, twins=1, expressions=2, seed=5, config=TINY,
                              albedo="shared", progress=False)
    assert shared["albedo"] == "shared"
    a, b = read_ply(tiny / "s000_e01.ply"), read_ply(tmp_path / "shared" / "s000_e01.ply")
    np.testing.assert_array_equal(a.vertices, b.vertices)
    assert not np.array_equal(a.albedo, b.albedo)


def test_twin_plan_and_sellion(face_model):
    plan = plan_subjects(30, 3, seed=1)
    assert [p.twin_of for p in plan[:4]] == [27, 28, 29, None]
    assert [p.derived_from for p in plan[27:]] == [0, 1, 2]
    assert len({p.subject.seed for p in plan}) == 30
    v = face_model.neutral[sellion_vertex(face_model)]
    lm = face_model.neutral[face_model.landmarks_68]
    assert abs(v[0]) < 0.5 and lm[30, 1] < v[1] < lm[21, 1] and v[2] < lm[27, 2]


@pytest.mark.parametrize("argv, message", [
    (["--subjects", "4", "--twins", "3"], "twin pair"),
    (["--subjects", "0"], "at least 1"),
    (["--subjects", "2", "--expressions", "27"], "26"),
    (["--subjects", "2", "--resolution", "640by480"], "640x480"),
])
def test_cli_refuses_bad_arguments(tmp_path, capsys, argv, message):
    out = tmp_path / "db"
    assert main(["sim", "dataset", *argv, "--out", str(out), "--quiet"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()  # nothing written


def test_non_empty_folder_needs_force(tmp_path, capsys):
    out = tmp_path / "db"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    argv = ["sim", "dataset", "--subjects", "1", "--expressions", "0", "--out", str(out), "--resolution", "160x120",
            "--quiet"]
    assert main(argv) == 2
    assert "--force" in capsys.readouterr().err
    assert sorted(p.name for p in out.iterdir()) == ["notes.txt"]
    assert main([*argv, "--force"]) == 0
    assert (out / "notes.txt").read_text() == "keep me"  # --force replaces only the dataset's own files
    assert len(load_manifest(out)["scans"]) == 1


def test_missing_model_file_names_the_setting(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv(settings.DATA_SETTING, str(tmp_path / "nowhere"))
    assert main(["sim", "dataset", "--subjects", "1", "--out", str(tmp_path / "db"), "--quiet"]) == 2
    assert settings.DATA_SETTING in capsys.readouterr().err


def test_load_manifest_refuses_what_is_not_a_dataset(tmp_path, tiny):
    with pytest.raises(FacescanError, match="does not exist"):
        load_manifest(tmp_path / "absent")
    with pytest.raises(FacescanError, match="did not finish"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(FacescanError, match="JSON"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(FacescanError, match="format"):
        load_manifest(tmp_path)
    manifest = load_manifest(tiny)
    (tmp_path / "manifest.json").write_text(json.dumps({**manifest, "format_version": 9}))
    with pytest.raises(FacescanError, match="version"):
        load_manifest(tmp_path)
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(FacescanError, match="s000_e00.ply"):
        load_manifest(tmp_path)  # the scans are not in this folder
    broken = {**manifest, "scans": [{k: v for k, v in manifest["scans"][0].items() if k != "landmarks"}]}
    (tmp_path / "manifest.json").write_text(json.dumps(broken))
    with pytest.raises(FacescanError, match="landmarks"):
        load_manifest(tmp_path)
