"""Gallery: enroll / identify / verify, atomicity under failure and kill, bad files: on a real SQLite file and a real
PostgreSQL server (the same tests, parametrized by store; see gallery_fixtures)."""

import os
import signal
import sqlite3
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery import Gallery
from gallery_fixtures import execute_raw, gallery_rows, is_postgres


def euclidean(a, b):
    return float(np.linalg.norm(a.values - b.values))


def sig(values, matcher="test"):
    return Signature(matcher, np.asarray(values, dtype=float))


@pytest.fixture
def gallery_path(gallery_location):
    """A gallery of three people, once in each store (a file path or a postgresql:// URL)."""
    path = gallery_location
    with Gallery.open(path, create=True) as g:
        g.enroll("alice", [sig([0, 0, 0]), sig([0.1, 0, 0])], form_meta={"space": "r3", "stress": 0.01})
        g.enroll("bob", [sig([5, 0, 0])])
        g.enroll("carol", [sig([0, 9, 0]), sig([1, 2], matcher="other")])
    return path


def snapshot(path):
    """The bytes of an SQLite gallery, every row of a PostgreSQL one."""
    return gallery_rows(path) if is_postgres(path) else path.read_bytes()


def test_enroll_roundtrip_keeps_values_shape_and_meta(gallery_path):
    with Gallery.open(gallery_path) as g:
        assert g.names() == ["alice", "bob", "carol"]
        assert len(g) == 3 and "bob" in g and "dave" not in g
        alice = g.get("alice")
        assert alice.form_meta == {"space": "r3", "stress": 0.01}
        assert [s.values.tolist() for s in alice.signatures["test"]] == [[0, 0, 0], [0.1, 0, 0]]
        assert g.matchers() == ["other", "test"]
    # blobs are raw little-endian float64 with a JSON shape, not pickles
    [(shape, blob)] = execute_raw(gallery_path, "SELECT shape, data FROM signatures WHERE matcher = 'other'")
    assert shape == "[2]" and np.frombuffer(blob, "<f8").tolist() == [1.0, 2.0]


def test_identify_ranks_by_smallest_dissimilarity(gallery_path):
    with Gallery.open(gallery_path) as g:
        ranked = g.identify(sig([0.12, 0, 0]), dissimilarity=euclidean)
        assert [m.name for m in ranked] == ["alice", "bob", "carol"]
        assert ranked[0].score == pytest.approx(0.02)  # the closer of alice's two signatures
        assert [m.name for m in g.identify(sig([4, 1, 0]), dissimilarity=euclidean, top=1)] == ["bob"]
        with pytest.raises(FacescanError, match="no signatures for matcher 'nope'"):
            g.identify(sig([0], matcher="nope"), dissimilarity=euclidean)


def test_verify_threshold_and_stored_threshold(gallery_path):
    with Gallery.open(gallery_path) as g:
        assert g.verify("bob", sig([5, 0.5, 0]), threshold=1.0, dissimilarity=euclidean).accepted
        result = g.verify("bob", sig([0, 0, 0]), threshold=1.0, dissimilarity=euclidean)
        assert not result.accepted and result.score == pytest.approx(5.0)
        with pytest.raises(FacescanError, match="--threshold"):
            g.verify("bob", sig([5, 0, 0]), dissimilarity=euclidean)
        g.set_threshold("test", 2.0)
    with Gallery.open(gallery_path) as g:
        assert g.threshold("test") == 2.0
        assert g.verify("alice", sig([1.5, 0, 0]), dissimilarity=euclidean).accepted
        with pytest.raises(FacescanError, match="not enrolled"):
            g.verify("dave", sig([0, 0, 0]), dissimilarity=euclidean)


def test_duplicate_name_is_an_error_unless_replace(gallery_path):
    with Gallery.open(gallery_path) as g:
        with pytest.raises(FacescanError, match="already enrolled.*--replace"):
            g.enroll("bob", [sig([7, 7, 7])])
        assert g.get("bob").signatures["test"][0].values.tolist() == [5, 0, 0]
        g.enroll("bob", [sig([7, 7, 7])], replace=True)
        assert g.get("bob").signatures["test"][0].values.tolist() == [7, 7, 7]
        assert len(g) == 3


def test_failure_inside_enroll_leaves_gallery_as_it_was(gallery_path):
    def signatures_then_failure():
        yield sig([1, 1, 1])
        yield sig([2, 2, 2])
        raise RuntimeError("canonization crashed half-way")

    before = snapshot(gallery_path)
    with Gallery.open(gallery_path) as g:
        with pytest.raises(RuntimeError):
            g.enroll("dave", signatures_then_failure())
        with pytest.raises(FacescanError):  # a bad replace must not delete the old bob either
            g.enroll("bob", [sig([1, 1, 1]), "not a signature"], replace=True)
        assert g.names() == ["alice", "bob", "carol"]
        assert g.get("bob").signatures["test"][0].values.tolist() == [5, 0, 0]
        assert g.signatures("test")[-1][0] == "carol"
    assert snapshot(gallery_path) == before


def test_killed_enroll_leaves_gallery_as_it_was(gallery_path):
    script = textwrap.dedent(f"""
        import sys, time
        import numpy as np
        from facescan.recognition.canonical import Signature
        from facescan.recognition.gallery import Gallery
        def slow():
            for i in range(1000):
                yield Signature("test", np.full(3, float(i)))
                if i == 5:
                    print("inside", flush=True)
                    time.sleep(60)
        with Gallery.open({str(gallery_path)!r}) as g:
            g.enroll("eve", slow())
    """)
    before = snapshot(gallery_path)
    process = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().strip() == "inside"
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL
    # SQLite rolls the hot journal back on open; the PostgreSQL server aborts the dead session's transaction
    if is_postgres(gallery_path):
        assert snapshot(gallery_path) == before
    with Gallery.open(gallery_path) as g:
        assert g.names() == ["alice", "bob", "carol"]
        g.enroll("eve", [sig([3, 3, 3])])
        assert g.identify(sig([3, 3, 3]), dissimilarity=euclidean)[0].name == "eve"
    assert before  # the pre-kill gallery was a readable gallery too
    if not is_postgres(gallery_path):
        db = sqlite3.connect(gallery_path)
        assert db.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        db.close()


@pytest.mark.parametrize("content", [b"", os.urandom(4096), b"SQLite format 3\x00" + b"\x00" * 20],
                         ids=["empty", "random-bytes", "truncated-header"])
def test_not_a_gallery_is_refused_and_untouched(tmp_path, content):
    path = tmp_path / "thing.db"
    path.write_bytes(content)
    for create in (False, True):
        with pytest.raises(FacescanError, match="gallery|SQLite"):
            Gallery.open(path, create=create)
    assert path.read_bytes() == content


def test_sqlite_of_another_schema_is_refused_and_untouched(tmp_path):
    path = tmp_path / "other.sqlite"
    db = sqlite3.connect(path)
    db.execute("CREATE TABLE customers (id INTEGER, name TEXT)")
    db.execute("INSERT INTO customers VALUES (1, 'x')")
    db.commit()
    db.close()
    before = path.read_bytes()
    with pytest.raises(FacescanError, match="not a facescan gallery.*customers"):
        Gallery.open(path, create=True)
    assert path.read_bytes() == before


def test_half_written_gallery_is_refused(tmp_path):
    gallery_path = tmp_path / "g.sqlite"
    with Gallery.open(gallery_path, create=True) as g:  # make it a few pages long
        g.enroll("big", [sig(np.arange(4000.0))])
    data = gallery_path.read_bytes()
    half = tmp_path / "half.sqlite"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(FacescanError, match="damaged|half-written|integrity"):
        with Gallery.open(half) as g:
            g.names()
    assert half.read_bytes() == data[: len(data) // 2]


def test_newer_format_version_is_refused(gallery_path):
    execute_raw(gallery_path, "UPDATE facescan_gallery SET value = '99' WHERE key = 'format_version'")
    before = snapshot(gallery_path)
    with pytest.raises(FacescanError, match="version 99"):
        Gallery.open(gallery_path)
    assert snapshot(gallery_path) == before


def test_missing_gallery_without_create(gallery_location):
    with pytest.raises(FacescanError, match="no gallery"):
        Gallery.open(gallery_location)
    if is_postgres(gallery_location):
        assert execute_raw(gallery_location, "SELECT to_regnamespace('facescan')") == [(None,)]
    else:
        assert not gallery_location.exists()


def test_verify_against_the_gallery_as_cohort(gallery_path):
    """With matrix=, the claimed person's score is their entry of the probe's row over every enrolled signature."""
    from facescan.recognition.scores import normalize_rows
    seen = []

    def normalized(probes, gallery):
        seen.append(len(gallery))
        raw = np.array([[euclidean(p, g) for g in gallery] for p in probes])
        return normalize_rows(raw)

    with Gallery.open(gallery_path) as g:
        near_bob = g.verify("bob", sig([5, 0.5, 0]), threshold=-0.5, matrix=normalized)
        assert seen == [4]                                  # alice's two, bob's, carol's 'test' signatures
        row = normalized([sig([5, 0.5, 0])], [s for _, s in g.signatures("test")])[0]
        assert near_bob.accepted and near_bob.score == pytest.approx(row[2])
        # alice's closer signature counts; a far claim is rejected on the same normalized scale
        assert not g.verify("carol", sig([5, 0.5, 0]), threshold=-0.5, matrix=normalized).accepted
