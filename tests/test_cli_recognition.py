"""Recognition CLI end to end on a tiny simulated dataset, with real canonization, a real gallery, and bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facescan.geometry.mesh_io import read_ply, write_ply
from facescan.geometry.surface import Surface
from facescan.station.cli import main
from facescan.recognition.canonical import CanonicalForm

PROJECT = Path(__file__).resolve().parents[1]
POINTS = 1000  # a coarser crop than the default 2500 keeps the suite fast; the pipeline is the same


@pytest.fixture(scope="module")
def tiny(tmp_path_factory, data_dir):
    """2 subjects x (neutral + 1 expression), scanned by the virtual scanner, evaluated once (forms cached)."""
    from facescan.sim.dataset import generate_dataset
    root = tmp_path_factory.mktemp("tiny")
    dataset = root / "dataset"
    generate_dataset(dataset, subjects=2, twins=0, expressions=1, seed=3, progress=False)
    return root, dataset


def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def evaluated(tiny):
    root, dataset = tiny
    plots = root / "plots"
    from facescan.station.commands.evaluation import run_eval
    result = run_eval(dataset, method="r3", cache=root / "forms", processes=2, plots=plots, progress=False,
                      n_points=POINTS)
    return root, dataset, result


def test_eval_json_has_the_contract_keys_and_plots(evaluated):
    root, _, result = evaluated
    for key in ("method", "matcher", "n_subjects", "n_probes", "rank1_error", "eer", "rank1_error_open",
                "rank1_error_closed", "twin_errors", "seconds_per_face", "expression_model", "dataset", "by_strength"):
        assert key in result, key
    assert result["n_subjects"] == 2 and result["n_probes"] == 2 and result["method"] == "r3"
    assert 0.0 <= result["rank1_error"] <= 1.0 and 0.0 <= result["eer"] <= 1.0
    assert result["expression_model"] == "ict-linear"
    assert not result["canonization_failures"]
    pngs = sorted(p.name.split("_")[0] for p in (root / "plots").glob("*.png"))
    assert pngs == ["cmc", "mds", "roc"]
    forms = sorted((root / "forms").glob("*.npz"))
    assert len(forms) == 4
    form = CanonicalForm.load(forms[0])
    assert {"clean", "landmarks", "crop", "geodesics", "embed", "total"} <= set(form.meta["timings"])
    assert form.space == "r3" and 0.8 * POINTS < form.n_points < 1.3 * POINTS


def test_eval_cli_reuses_the_cache(evaluated, capsys):
    root, dataset, result = evaluated
    before = {p: p.stat().st_mtime_ns for p in (root / "forms").glob("*.npz")}
    code, out, _ = run(["eval", "--dataset", dataset, "--method", "r3", "--cache", root / "forms", "--json",
                      "--points", POINTS], capsys)
    assert code == 0
    again = json.loads(out)
    assert again["rank1_error"] == result["rank1_error"] and again["eer"] == result["eer"]
    assert {p: p.stat().st_mtime_ns for p in (root / "forms").glob("*.npz")} == before


def test_canonize_enroll_identify_verify(evaluated, capsys, tmp_path):
    root, dataset, _ = evaluated
    form_path = tmp_path / "s000_e00.npz"
    code, out, _ = run(["canonize", dataset / "s000_e00.ply", "--out", form_path, "--json", "--points", POINTS], capsys)
    assert code == 0 and form_path.is_file()
    summary = json.loads(out)
    assert summary["space"] == "r3" and summary["timings"]["total"] > 0
    gallery = tmp_path / "gallery.sqlite"
    neutral_1 = sorted((root / "forms").glob("s001_e00.*.npz"))[0]
    assert run(["enroll", "--gallery", gallery, "--name", "zero", form_path], capsys)[0] == 0
    assert run(["enroll", "--gallery", gallery, "--name", "one", neutral_1], capsys)[0] == 0
    code, _, err = run(["enroll", "--gallery", gallery, "--name", "one", neutral_1], capsys)
    assert code == 2 and "--replace" in err
    assert run(["enroll", "--gallery", gallery, "--name", "one", neutral_1, "--replace"], capsys)[0] == 0

    code, out, _ = run(["identify", "--gallery", gallery, dataset / "s000_e01.ply", "--json", "--points", POINTS],
                       capsys)  # the full pipeline from a PLY
    assert code == 0
    ranked = json.loads(out)["matches"]
    assert [m["name"] for m in ranked][0] == "zero" and len(ranked) == 2
    assert ranked[0]["score"] <= ranked[1]["score"]

    probe_1 = sorted((root / "forms").glob("s001_e01.*.npz"))[0]
    scores = {m["name"]: m["score"] for m in json.loads(run(["identify", "--gallery", gallery, probe_1, "--json"], capsys)[1])["matches"]}
    between = 0.5 * (scores["one"] + scores["zero"])
    code, out, _ = run(["verify", "--gallery", gallery, "--name", "one", probe_1, "--threshold", between, "--json"], capsys)
    assert code == 0 and json.loads(out)["accepted"] is True
    code, out, _ = run(["verify", "--gallery", gallery, "--name", "zero", probe_1, "--threshold", between, "--json"], capsys)
    assert code == 1 and json.loads(out)["accepted"] is False
    code, _, err = run(["verify", "--gallery", gallery, "--name", "zero", probe_1], capsys)
    assert code == 2 and "--threshold" in err


def test_cli_refuses_a_file_that_is_not_a_gallery(evaluated, capsys, tmp_path):
    root, _, _ = evaluated
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(os.urandom(2048))
    before = junk.read_bytes()
    form = sorted((root / "forms").glob("*.npz"))[0]
    for argv in (["identify", "--gallery", junk, form], ["enroll", "--gallery", junk, "--name", "x", form]):
        code, _, err = run(argv, capsys)
        assert code == 2 and "not a facescan gallery" in err
    assert junk.read_bytes() == before


def bad_scans(source: Surface):
    nan = source.copy()
    nan.vertices[::50] = np.nan
    metres = Surface(source.vertices / 1000.0, source.faces, source.albedo)
    keep = np.arange(40)
    few_faces = source.faces[(source.faces < 40).all(axis=1)]
    few = Surface(source.vertices[keep], few_faces if len(few_faces) else np.array([[0, 1, 2]]))
    flat = Surface(np.column_stack([np.mgrid[0:200:2, 0:200:2].reshape(2, -1).T, np.full(10000, 600.0)]),
                   source.faces[:0])
    return {"nan": (nan, "nan"), "metres": (metres, "metre|mm|millimet"), "few": (few, "point|vert"),
            "no-face": (flat, "face")}


@pytest.mark.parametrize("case", ["nan", "metres", "few", "no-face"])
def test_canonize_bad_scans_give_clear_errors_and_no_output(tiny, capsys, tmp_path, case):
    _, dataset = tiny
    surface, pattern = bad_scans(read_ply(dataset / "s000_e00.ply"))[case]
    path = write_ply(surface, tmp_path / f"{case}.ply")
    out = tmp_path / f"{case}.npz"
    code, _, err = run(["canonize", path, "--out", out], capsys)
    assert code == 2, err
    import re
    assert re.search(pattern, err, re.IGNORECASE), err
    assert not out.exists()


def test_missing_model_names_the_setting(tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    env = dict(os.environ, FACESCAN_DATA=str(empty))
    process = subprocess.run([sys.executable, "-m", "facescan", "demo", "--out", str(tmp_path / "demo")],
                             cwd=PROJECT, env=env, capture_output=True, text=True, timeout=120)
    assert process.returncode == 2
    assert "FACESCAN_DATA" in process.stderr and "Traceback" not in process.stderr


def test_fusion_rigid_identify_and_verify_on_the_normalized_scale(evaluated, capsys, tmp_path):
    """The best system by name: enrolled, identified and verified with the gallery as cohort (>= 3 signatures)."""
    root, _, _ = evaluated
    forms = {stem: sorted((root / "forms").glob(f"{stem}.*.npz"))[0] for stem in ("s000_e00", "s001_e00", "s000_e01", "s001_e01")}
    gallery = tmp_path / "fusion.sqlite"
    for name, stem in (("zero", "s000_e00"), ("one", "s001_e00"), ("decoy", "s000_e01")):
        assert run(["enroll", "--gallery", gallery, "--name", name, forms[stem], "--matcher", "fusion-rigid"], capsys)[0] == 0
    code, out, _ = run(["identify", "--gallery", gallery, forms["s001_e01"], "--matcher", "fusion-rigid", "--json"], capsys)
    assert code == 0
    ranked = json.loads(out)["matches"]
    assert ranked[0]["name"] == "one" and ranked[0]["score"] < 0 < ranked[-1]["score"] + 1e-9
    verify = ["verify", "--gallery", gallery, forms["s001_e01"], "--matcher", "fusion-rigid", "--threshold", "-0.5", "--json"]
    code, out, _ = run(verify[:3] + ["--name", "one"] + verify[3:], capsys)
    assert code == 0 and json.loads(out)["score"] == pytest.approx(ranked[0]["score"])
    code, out, _ = run(verify[:3] + ["--name", "zero"] + verify[3:], capsys)
    assert code == 1 and json.loads(out)["accepted"] is False


def test_batch_enroll_then_rebuild_through_the_command_line(evaluated, capsys, tmp_path):
    """`enroll --batch` of a manifest of forms, a restart that skips them, then `gallery rebuild` from the crops."""
    root, _, _ = evaluated
    forms = {stem: sorted((root / "forms").glob(f"{stem}.*.npz"))[0] for stem in ("s000_e00", "s001_e00")}
    manifest = tmp_path / "people.csv"
    manifest.write_text("name,file\n" + "".join(f"p{stem[1:4]},{path}\n" for stem, path in forms.items()))
    gallery = tmp_path / "batch.sqlite"
    code, out, _ = run(["enroll", "--batch", manifest, "--gallery", gallery], capsys)
    assert code == 0 and "2 enrolled, 0 already there" in out
    code, out, _ = run(["enroll", "--batch", manifest, "--gallery", gallery], capsys)
    assert code == 0 and "0 enrolled, 2 already there" in out
    code, out, _ = run(["gallery", "rebuild", "--gallery", gallery, "--matcher", "moments", "--json"], capsys)
    assert code == 0 and sorted(json.loads(out)["rebuilt"]) == ["p000", "p001"]
    code, out, err = run(["identify", "--gallery", gallery, forms["s001_e00"], "--matcher", "moments", "--json"], capsys)
    assert code == 0 and json.loads(out)["matches"][0]["name"] == "p001"


def test_batch_options_without_batch_are_refused(evaluated, capsys, tmp_path):
    root, _, _ = evaluated
    form = sorted((root / "forms").glob("s000_e00.*.npz"))[0]
    code, _, err = run(["enroll", "--gallery", tmp_path / "g.sqlite", "--name", "x", form, "--processes", "2"], capsys)
    assert code == 2 and "--batch" in err
    code, _, err = run(["enroll", "--gallery", tmp_path / "g.sqlite", "--batch", tmp_path, "--name", "x"], capsys)
    assert code == 2 and "drop the scan and --name" in err


def test_a_rotated_obj_in_centimetres_enrolls_and_identifies_with_no_option(tiny, capsys, tmp_path):
    """A mesh from another tool (OBJ, cm, arbitrary axes) goes through canonize, enroll and identify as it is."""
    import trimesh
    from scipy.spatial.transform import Rotation

    from facescan.geometry.mesh_io import read_ply
    _, dataset = tiny
    turn = Rotation.from_euler("xyz", [100, 30, -60], degrees=True).as_matrix()
    for stem in ("s000_e00", "s001_e00", "s001_e01"):
        scan = read_ply(dataset / f"{stem}.ply")
        trimesh.Trimesh(scan.vertices @ turn.T / 10.0, scan.faces, process=False).export(tmp_path / f"{stem}.obj")
    gallery = tmp_path / "obj.sqlite"
    for name, stem in (("zero", "s000_e00"), ("one", "s001_e00")):
        assert run(["enroll", "--gallery", gallery, "--name", name, tmp_path / f"{stem}.obj", "--space", "rigid",
                    "--points", POINTS], capsys)[0] == 0
    code, out, err = run(["identify", "--gallery", gallery, tmp_path / "s001_e01.obj", "--space", "rigid",
                          "--points", POINTS, "--json"], capsys)
    assert code == 0, err
    assert json.loads(out)["matches"][0]["name"] == "one"
    assert "orientation was estimated" in err
    code, out, _ = run(["canonize", tmp_path / "s001_e01.obj", "--out", tmp_path / "f.npz", "--space", "rigid",
                        "--points", POINTS, "--export", tmp_path / "f.glb", "--json"], capsys)
    summary = json.loads(out)
    assert code == 0 and summary["input_units"]["unit"] == "cm" and len(trimesh.load(tmp_path / "f.glb", force="mesh").vertices) > 0
