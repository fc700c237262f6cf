"""Batch enrollment: the same templates as ``facescan enroll`` on every engine, resume after a kill, sources, errors.

Real simulated scans (the virtual range scanner), real worker processes, a real Dask LocalCluster,
a real SQLite gallery (and PostgreSQL for the store-independent check).
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.gallery import Gallery
from facescan.station.batch import enroll_batch, read_batch
from facescan.station.cli import main as facescan

FORM = dict(space="rigid", n_points=800)  # rigid crops keep the tests quick; the path is the same for every space
CLI_FORM = ["--space", "rigid", "--points", "800"]


@pytest.fixture(scope="module")
def scans(tmp_path_factory):
    """Four simulated scans (two subjects, neutral and a mild smile) and a JSON manifest naming each."""
    from facescan.sim.dataset import generate_dataset
    folder = tmp_path_factory.mktemp("batch-scans")
    generate_dataset(folder, subjects=2, twins=0, expressions=1, seed=11, force=True)
    manifest = json.loads((folder / "manifest.json").read_text())
    named = {"scans": [{"file": s["file"], "name": f"p{s['subject']}-{s['expression']}"} for s in manifest["scans"]]}
    (folder / "named.json").write_text(json.dumps(named))
    return folder


@pytest.fixture(scope="module")
def single_scan_gallery(scans, tmp_path_factory):
    """The reference: every scan of the batch enrolled one by one with ``facescan enroll``."""
    path = tmp_path_factory.mktemp("reference") / "one-by-one.sqlite"
    for scan in read_batch(scans / "named.json"):
        assert facescan(["enroll", str(scan.path), "--gallery", str(path), "--name", scan.name, *CLI_FORM]) == 0
    return path


def templates(location) -> dict:
    """{name: {matcher: [signature values]}} of a gallery."""
    with Gallery.open(location) as g:
        return {name: {m: [s.values for s in sigs] for m, sigs in g.get(name).signatures.items()} for name in g.names()}


def assert_same_templates(location, reference):
    got, want = templates(location), templates(reference)
    assert sorted(got) == sorted(want)
    for name in want:
        assert sorted(got[name]) == sorted(want[name])
        for matcher in want[name]:
            for a, b in zip(got[name][matcher], want[name][matcher], strict=True):
                np.testing.assert_array_equal(a, b)


@pytest.mark.slow
@pytest.mark.parametrize("processes", [1, 2])
def test_batch_gives_the_templates_of_single_enrollments(scans, single_scan_gallery, tmp_path, processes):
    gallery = tmp_path / "batch.sqlite"
    result = enroll_batch(scans / "named.json", gallery, processes=processes, progress=False, **FORM)
    assert result["enrolled"] == 4 and result["skipped"] == 0 and result["failed"] == []
    assert result["engine"] == ("in-process" if processes == 1 else "processes")
    assert_same_templates(gallery, single_scan_gallery)
    with Gallery.open(gallery) as g:  # and the crops are kept for rebuild
        crop = g.crops("p0-neutral")[0]
        assert crop.vertices.dtype == np.float32 and len(crop.vertices) > 500 and "nose_tip" in crop.landmarks


@pytest.mark.slow
def test_batch_on_a_dask_local_cluster_gives_the_same_templates(scans, single_scan_gallery, tmp_path):
    gallery = tmp_path / "dask.sqlite"
    result = enroll_batch(scans / "named.json", gallery, processes=2, scheduler="local", progress=False, **FORM)
    assert result["engine"] == "dask" and result["enrolled"] == 4 and result["failed"] == []
    assert_same_templates(gallery, single_scan_gallery)


def test_batch_into_postgresql_gives_the_same_templates(scans, single_scan_gallery, postgres_url):
    result = enroll_batch(scans / "named.json", postgres_url, processes=1, progress=False, **FORM)
    assert result["enrolled"] == 4
    assert_same_templates(postgres_url, single_scan_gallery)


KILLABLE = textwrap.dedent("""
    import sys
    from facescan.station.batch import enroll_batch
    enroll_batch(sys.argv[1], sys.argv[2], processes=1, progress=False, space="rigid", n_points=800)
""")


@pytest.mark.slow
def test_a_killed_batch_resumes_where_it_stopped(scans, single_scan_gallery, tmp_path):
    gallery = tmp_path / "resumed.sqlite"
    batch = subprocess.Popen([sys.executable, "-c", KILLABLE, str(scans / "named.json"), str(gallery)])
    enrolled_at_kill = 0
    try:
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline and batch.poll() is None:
            if gallery.exists():
                with Gallery.open(gallery) as g:
                    enrolled_at_kill = len(g)
                if enrolled_at_kill >= 2:
                    break
            time.sleep(0.05)
        os.kill(batch.pid, signal.SIGKILL)
    finally:
        batch.wait(timeout=60)
    assert batch.returncode == -signal.SIGKILL, "the batch ended before it could be killed halfway"
    assert 2 <= enrolled_at_kill < 4
    with Gallery.open(gallery) as g:
        before_restart = len(g)
    result = enroll_batch(scans / "named.json", gallery, processes=1, progress=False, **FORM)
    assert result["skipped"] == before_restart and result["enrolled"] == 4 - before_restart
    assert_same_templates(gallery, single_scan_gallery)
    with Gallery.open(gallery) as g:  # nothing was enrolled twice
        actions = [(e.action, e.name) for e in g.audit() if e.action != "create"]
    assert sorted(actions) == sorted(("enroll", n) for n in templates(single_scan_gallery))


def test_sources_folder_csv_and_dataset_manifest(scans, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    for name in ("s000_e00.ply", "s001_e00.ply"):
        shutil.copy(scans / name, folder / f"{name[:4]}.ply")
    (folder / "notes.txt").write_text("not a scan")
    assert [(s.name, s.path.name) for s in read_batch(folder)] == [("s000", "s000.ply"), ("s001", "s001.ply")]
    (tmp_path / "list.csv").write_text("name,file\nann,scans/a.ply\nbo,scans/b.ply\n")
    assert [(s.name, s.path) for s in read_batch(tmp_path / "list.csv")] == [
        ("ann", tmp_path / "scans" / "a.ply"), ("bo", tmp_path / "scans" / "b.ply")]
    # a facescan dataset manifest enrolls its neutral scans as subject<N>, like the demo
    assert [(s.name, s.path.name) for s in read_batch(scans / "manifest.json")] == [
        ("subject0", "s000_e00.ply"), ("subject1", "s001_e00.ply")]


@pytest.mark.parametrize("content, message", [
    ("{", "not a JSON manifest"),
    ('{"scans": []}', "non-empty 'scans' list"),
    ('{"scans": [{"name": "x"}]}', r"scans\[0\] has no 'file'"),
    ('{"scans": [{"file": "a.ply", "name": "x"}, {"file": "b.ply", "name": "x"}]}', "given to two scans"),
], ids=["broken-json", "no-scans", "no-file", "duplicate-name"])
def test_bad_manifests_are_one_line_errors(tmp_path, content, message):
    (tmp_path / "m.json").write_text(content)
    with pytest.raises(FacescanError, match=message):
        read_batch(tmp_path / "m.json")


def test_a_bad_scan_is_reported_and_retried_on_restart(scans, tmp_path):
    folder = tmp_path / "folder"
    folder.mkdir()
    shutil.copy(scans / "s000_e00.ply", folder / "good.ply")
    (folder / "broken.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 3\n")
    gallery = tmp_path / "g.sqlite"
    first = enroll_batch(folder, gallery, progress=False, **FORM)
    assert first["enrolled"] == 1 and [f["name"] for f in first["failed"]] == ["broken"]
    assert "broken.ply" in first["failed"][0]["file"] and first["failed"][0]["error"]
    second = enroll_batch(folder, gallery, progress=False, **FORM)
    assert second["skipped"] == 1 and second["enrolled"] == 0 and [f["name"] for f in second["failed"]] == ["broken"]


def test_names_enrolled_from_other_scans_need_replace(scans, tmp_path):
    gallery = tmp_path / "g.sqlite"
    folder = tmp_path / "folder"
    folder.mkdir()
    shutil.copy(scans / "s000_e00.ply", folder / "ann.ply")
    with Gallery.open(gallery, create=True) as g:
        from facescan.recognition.canonical import Signature
        g.enroll("ann", [Signature("rigid-lts", np.zeros(3))])
    with pytest.raises(FacescanError, match="already enrolled.*--replace"):
        enroll_batch(folder, gallery, progress=False, **FORM)
    result = enroll_batch(folder, gallery, replace=True, progress=False, **FORM)
    assert result["enrolled"] == 1
    with Gallery.open(gallery) as g:
        assert g.get("ann").signatures["rigid-lts"][0].values.size > 3
        assert [e.action for e in g.audit("ann")] == ["enroll", "replace"]


def test_bad_engine_settings_fail_before_any_work(scans, tmp_path):
    with pytest.raises(FacescanError, match="at least 1"):
        enroll_batch(scans / "named.json", tmp_path / "g.sqlite", processes=0, progress=False)
    with pytest.raises(FacescanError, match="no folder or manifest"):
        enroll_batch(tmp_path / "missing", tmp_path / "g.sqlite", progress=False)
    assert not (tmp_path / "g.sqlite").exists()


@pytest.mark.slow
def test_rebuild_from_stored_crops_matches_a_fresh_canonization(scans, tmp_path):
    """Crops enrolled for a rigid matcher give an R^3 matcher's signatures later, without the scans."""
    from facescan.recognition.matchers import get_matcher
    from facescan.station.templates import load_form
    gallery = tmp_path / "g.sqlite"
    enroll_batch(scans / "named.json", gallery, progress=False, **FORM)
    disc = get_matcher("disc")
    with Gallery.open(gallery) as g:
        assert g.rebuild(["disc"])["rebuilt"] == sorted(s.name for s in read_batch(scans / "named.json"))
        rebuilt = {name: g.get(name).signatures["disc"][0] for name in g.names()}
        assert "rigid-lts" in g.get("p0-neutral").signatures  # the enrolled matcher's signatures stay
    fresh = {s.name: disc.signature(load_form(s.path, space="r3", n_points=FORM["n_points"]))
             for s in read_batch(scans / "named.json")}
    for name in fresh:  # the crop is stored as float32: a rebuilt signature is that close to a fresh one
        same = disc.dissimilarity(rebuilt[name], fresh[name])
        others = min(disc.dissimilarity(rebuilt[name], fresh[o]) for o in fresh if o[:2] != name[:2])
        assert same < 1e-3 * others
