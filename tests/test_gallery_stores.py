"""The two gallery stores: crops and rebuild, the audit log, the signature matrix, busy and concurrent stations
(both stores); paths, owner-only files, read-only files and folders, migration of version-1 files (SQLite);
owner-only access by grants (PostgreSQL). Real files, a real PostgreSQL server (see gallery_fixtures)."""

import os
import sqlite3
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery import GALLERY_VERSION, Gallery, StoredCrop
from gallery_fixtures import admin_execute, execute_raw, gallery_rows, is_postgres, new_role, unique_role, with_role

NOBODY = 65534

# A version-1 gallery exactly as the version-1 code wrote it (sqlite3 .dump of a file it made: two people,
# three 'test' signatures and one 'other', a stored threshold).
VERSION_1_DUMP = """
CREATE TABLE facescan_gallery (key TEXT PRIMARY KEY, value TEXT NOT NULL);
INSERT INTO "facescan_gallery" VALUES('format','facescan-gallery');
INSERT INTO "facescan_gallery" VALUES('format_version','1');
INSERT INTO "facescan_gallery" VALUES('created','1797633167.8727057');
INSERT INTO "facescan_gallery" VALUES('threshold:test','2.0');
CREATE TABLE signatures (
    subject_id INTEGER NOT NULL REFERENCES subjects(id) ON DELETE CASCADE,
    matcher TEXT NOT NULL,
    idx INTEGER NOT NULL,
    shape TEXT NOT NULL,
    data BLOB NOT NULL,
    meta TEXT NOT NULL,
    PRIMARY KEY (subject_id, matcher, idx)
);
INSERT INTO "signatures" VALUES(1,'test',0,'[3]',X'000000000000000000000000000000000000000000000000','{}');
INSERT INTO "signatures" VALUES(1,'test',1,'[3]',X'9A9999999999B93F00000000000000000000000000000000','{}');
INSERT INTO "signatures" VALUES(2,'test',0,'[3]',X'000000000000144000000000000000000000000000000000','{}');
INSERT INTO "signatures" VALUES(2,'other',0,'[2]',X'000000000000F03F0000000000000040','{}');
CREATE TABLE subjects (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    created REAL NOT NULL,
    form_meta TEXT NOT NULL
);
INSERT INTO "subjects" VALUES(1,'alice',1700000000.0,'{"space": "r3"}');
INSERT INTO "subjects" VALUES(2,'bob',1700000001.0,'{}');
CREATE INDEX signatures_by_matcher ON signatures(matcher);
"""


def euclidean(a, b):
    return float(np.linalg.norm(a.values - b.values))


def sig(values, matcher="test"):
    return Signature(matcher, np.asarray(values, dtype=float))


def bumpy_crop(seed=0, n=12):
    """A small real mesh: a height field with a nose-like bump, triangulated, with two landmarks."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    x, y = (cols - n / 2) * 4.0, (rows - n / 2) * 4.0
    z = 30.0 * np.exp(-(x ** 2 + y ** 2) / 200.0) + rng.normal(0, 0.3, x.shape)
    vertices = np.stack([x, y, z], -1).reshape(-1, 3)
    index = np.arange(n * n).reshape(n, n)
    a, b, c, d = index[:-1, :-1].ravel(), index[:-1, 1:].ravel(), index[1:, :-1].ravel(), index[1:, 1:].ravel()
    faces = np.concatenate([np.stack([a, b, d], 1), np.stack([a, d, c], 1)])
    nose = int(np.argmax(vertices[:, 2]))
    return StoredCrop(vertices=vertices, faces=faces, landmarks={"nose_tip": nose, "sellion": nose - 2 * n},
                      albedo=np.linspace(0, 1, n * n), meta={"mouth_open": False, "lip_cut": []})


def version_1_file(path: Path) -> Path:
    db = sqlite3.connect(path)
    db.executescript(VERSION_1_DUMP)
    db.close()
    os.chmod(path, 0o644)
    return path


def as_user(uid: int, function):
    """Run `function()` in a forked child with this uid (root can write anything; the OS's checks need a user)."""
    if os.geteuid() != 0:
        return function()
    read_end, write_end = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: drop to the user, run, report one line, exit without cleanup
        try:
            os.setgid(uid)
            os.setuid(uid)
            message = str(function())
        except BaseException as error:  # noqa: BLE001  (the parent checks what came back)
            message = f"{type(error).__name__}: {error}"
        os.write(write_end, message.encode())
        os._exit(0)
    os.close(write_end)
    with os.fdopen(read_end, "rb") as reader:
        message = reader.read().decode()
    os.waitpid(pid, 0)
    return message


@pytest.fixture
def open_folder():
    """A folder anyone may enter (pytest's own tmp folders are root-only), removed afterwards."""
    folder = Path(tempfile.mkdtemp(prefix="facescan-gallery-"))
    os.chmod(folder, 0o755)
    yield folder
    subprocess.run(["rm", "-rf", str(folder)], check=False)


# ----------------------------------------------------------------------------- both stores
def test_crops_are_kept_as_float32_and_int32_and_rebuild_makes_signatures_from_them(gallery_location):
    from facescan.recognition.matchers import get_matcher
    crops = [bumpy_crop(0), bumpy_crop(1)]
    matcher = get_matcher("rigid-icp")
    with Gallery.open(gallery_location, create=True, station="desk-1") as g:
        g.enroll("alice", [sig([1, 2, 3])], crop=crops[0])
        g.enroll("bob", [sig([4, 5, 6])], crop=crops[1])
        g.enroll("nocrop", [sig([7, 8, 9])])
        stored = g.crops("alice")[0]
        assert stored.vertices.dtype == np.float32 and stored.faces.dtype == np.int32
        np.testing.assert_array_equal(stored.vertices, crops[0].vertices)
        np.testing.assert_array_equal(stored.faces, crops[0].faces)
        np.testing.assert_array_equal(stored.albedo, crops[0].albedo)
        assert stored.landmarks == crops[0].landmarks and stored.meta == crops[0].meta
        result = g.rebuild(["rigid-icp"])
        assert result == {"rebuilt": ["alice", "bob"], "skipped": ["nocrop"], "matchers": ["rigid-icp"]}
        for name, crop in zip(["alice", "bob"], crops):
            rebuilt = g.get(name).signatures
            assert rebuilt["test"][0].values.size == 3  # the other matcher's signature is kept
            np.testing.assert_array_equal(rebuilt["rigid-icp"][0].values, matcher.signature(crop.to_form()).values)
        # blobs on disk: little-endian float32 (n, 3) vertices, int32 (m, 3) faces
        [(n_vertices, n_faces, vertices, faces)] = execute_raw(
            gallery_location, "SELECT n_vertices, n_faces, vertices, faces FROM crops c JOIN subjects s "
            "ON s.id = c.subject_id WHERE s.name = 'bob'")
        assert len(vertices) == n_vertices * 3 * 4 and len(faces) == n_faces * 3 * 4
        np.testing.assert_array_equal(np.frombuffer(faces, "<i4").reshape(-1, 3), crops[1].faces)
        assert g.identify(matcher.signature(crops[1].to_form()))[0].name == "bob"


def test_audit_logs_enroll_replace_delete_with_time_and_station(gallery_location):
    with Gallery.open(gallery_location, create=True, station="desk-1") as g:
        g.enroll("alice", [sig([1, 2, 3])])
    with Gallery.open(gallery_location, station="desk-2") as g:
        start = g.revision()
        g.enroll("alice", [sig([1, 2, 4])], replace=True)
        g.remove("alice")
        g.set_threshold("test", 1.5)
        assert g.revision() == start + 3
        log = g.audit()
    assert [(e.action, e.name, e.station) for e in log] == [
        ("create", "", "desk-1"), ("enroll", "alice", "desk-1"), ("replace", "alice", "desk-2"),
        ("delete", "alice", "desk-2"), ("threshold", "", "desk-2")]
    assert all(log[i].at <= log[i + 1].at for i in range(len(log) - 1)) and all(e.actor for e in log)
    assert log[1].detail == {"signatures": {"test": 1}, "crops": 0}


def test_audit_log_is_append_only(gallery_location, request):
    with Gallery.open(gallery_location, create=True, station="desk-1") as g:
        g.enroll("alice", [sig([1, 2, 3])])
    if is_postgres(gallery_location):  # stations get no UPDATE or DELETE on it
        import psycopg
        role = unique_role()
        new_role(request.getfixturevalue("postgres_server"), role)
        with Gallery.open(gallery_location) as g:
            g.grant_station(role)
        before = gallery_rows(gallery_location)["audit"]
        with psycopg.connect(with_role(gallery_location, role), autocommit=True) as connection:
            for statement in ("DELETE FROM facescan.audit", "UPDATE facescan.audit SET station = 'x'"):
                with pytest.raises(psycopg.errors.InsufficientPrivilege):
                    connection.execute(statement)
        drop_role(request.getfixturevalue("postgres_server"), gallery_location, role)
    else:  # a trigger refuses it to everyone, the owner included
        before = gallery_rows(gallery_location)["audit"]
        for statement in ("DELETE FROM audit", "UPDATE audit SET station = 'x'"):
            with pytest.raises(sqlite3.IntegrityError, match="append-only"):
                execute_raw(gallery_location, statement)
    assert gallery_rows(gallery_location)["audit"] == before


def drop_role(server, gallery_url, role):
    """Drop a test role: first its grants in the gallery database, then the role itself."""
    admin_execute(gallery_url, f'DROP OWNED BY "{role}"')
    admin_execute(server, f'DROP ROLE IF EXISTS "{role}"')


def test_signature_matrix_reads_one_matcher_as_float32_rows(gallery_location):
    rng = np.random.default_rng(3)
    values = {f"p{i:03d}": rng.normal(size=(2 if i % 5 == 0 else 1, 16)) for i in range(40)}
    with Gallery.open(gallery_location, create=True) as g:
        for name, rows in values.items():
            g.enroll(name, [sig(r, "code") for r in rows] + [sig([0, 1], "other")])
        names, matrix = g.signature_matrix("code")
        assert g.signature_matrix("nothing")[1].shape == (0, 0)
        g.enroll("odd", [sig(np.zeros(3), "code")])
        with pytest.raises(FacescanError, match="different shapes"):
            g.signature_matrix("code")
    expected_names = [n for n in sorted(values) for _ in values[n]]
    assert names == expected_names and matrix.dtype == np.float32 and matrix.shape == (len(expected_names), 16)
    np.testing.assert_array_equal(matrix, np.concatenate([values[n] for n in sorted(values)]).astype(np.float32))


HOLDER = """
import sys, time
import numpy as np
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery import Gallery
def slow():
    yield Signature("test", np.zeros(3))
    print("inside", flush=True)
    time.sleep(120)
with Gallery.open(sys.argv[1], station="holder-station") as g:
    g.enroll("eve", slow())
"""


def test_busy_gallery_waits_then_names_the_holder(gallery_location):
    with Gallery.open(gallery_location, create=True) as g:
        g.enroll("alice", [sig([0, 0, 0])])
    holder = subprocess.Popen([sys.executable, "-c", HOLDER, str(gallery_location)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "inside"
        with Gallery.open(gallery_location, busy_timeout=0.5) as g:
            assert g.identify(sig([0, 0, 0]), dissimilarity=euclidean)[0].name == "alice"  # readers go on
            with pytest.raises(FacescanError, match=r"busy: .* more than 0.5 s; try again") as caught:
                g.enroll("eve", [sig([1, 1, 1])])
            assert g.names() == ["alice"]
    finally:
        holder.kill()
        holder.wait(timeout=30)
    message = str(caught.value)
    assert ("holder-station" in message) if is_postgres(gallery_location) else (f"process {holder.pid}" in message)
    with Gallery.open(gallery_location) as g:  # the holder's death released it
        g.enroll("eve", [sig([1, 1, 1])])
        assert g.names() == ["alice", "eve"]


STATION = """
import sys
import numpy as np
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery import Gallery
location, station, k, count = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
distance = lambda a, b: float(np.linalg.norm(a.values - b.values))
found = 0
with Gallery.open(location, station=station, busy_timeout=60) as g:
    for i in range(count):
        mine = Signature("test", np.array([1000.0 * k + i, 0.0, 0.0]))
        g.enroll(f"{station}-{i:03d}", [mine])
        found += g.identify(mine, dissimilarity=distance, top=1)[0].name == f"{station}-{i:03d}"
        g.names()
print(found, flush=True)
"""


def test_two_stations_enrolling_and_identifying_at_once_lose_nothing(gallery_location):
    Gallery.open(gallery_location, create=True).close()
    count = 25
    stations = [subprocess.Popen([sys.executable, "-c", STATION, str(gallery_location), f"st{k}", str(k), str(count)],
                                 stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in (1, 2)]
    outputs = [p.communicate(timeout=300) for p in stations]
    for process, (out, err) in zip(stations, outputs):
        assert process.returncode == 0, err[-2000:]
        assert out.strip() == str(count)  # every station found each of its own enrollments at once
    with Gallery.open(gallery_location) as g:
        assert g.names() == sorted(f"st{k}-{i:03d}" for k in (1, 2) for i in range(count))
        enrolled = [e for e in g.audit() if e.action == "enroll"]
    assert sorted((e.station, e.name) for e in enrolled) == sorted(
        (f"st{k}", f"st{k}-{i:03d}") for k in (1, 2) for i in range(count))


# ----------------------------------------------------------------------------- SQLite: paths and files
@pytest.mark.parametrize("name", ["staff#2.sqlite", "staff?mode=ro.sqlite", "%41.sqlite", "sp ace&x=1.sqlite"])
def test_a_gallery_path_means_that_file(tmp_path, name):
    decoys = [tmp_path / "staff", tmp_path / "A.sqlite", tmp_path / "sp ace"]
    for decoy in decoys:
        with Gallery.open(decoy, create=True) as g:
            g.enroll("decoy", [sig([9, 9, 9])])
    before = {d: d.read_bytes() for d in decoys}
    target = tmp_path / name
    with Gallery.open(target, create=True) as g:
        g.enroll("carol", [sig([1, 2, 3])])
    with Gallery.open(target) as g:
        assert g.names() == ["carol"]
    assert {d: d.read_bytes() for d in decoys} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([d.name for d in decoys] + [name])


def test_new_gallery_and_its_journal_are_owner_only(tmp_path):
    old_umask = os.umask(0o022)
    try:
        path = tmp_path / "private.sqlite"
        with Gallery.open(path, create=True) as g:
            assert stat.S_IMODE(path.stat().st_mode) == 0o600
            with g._store.transaction():
                g._store.insert_subject("x", 0.0, "{}")
                journal = path.with_name(path.name + "-journal")
                assert journal.exists() and stat.S_IMODE(journal.stat().st_mode) == 0o600
    finally:
        os.umask(old_umask)


def test_two_processes_opening_a_version_1_file_migrate_it_once(tmp_path):
    path = version_1_file(tmp_path / "old.sqlite")
    script = "import sys; from facescan.recognition.gallery import Gallery; Gallery.open(sys.argv[1]).close()"
    openers = [subprocess.Popen([sys.executable, "-c", script, str(path)]) for _ in range(2)]
    assert [p.wait(timeout=120) for p in openers] == [0, 0]
    with Gallery.open(path) as g:
        assert g.version == GALLERY_VERSION and [e.action for e in g.audit()] == ["migrate"]


def test_version_1_file_is_migrated_on_open_and_keeps_everything(tmp_path):
    path = version_1_file(tmp_path / "old.sqlite")
    with Gallery.open(path, station="desk-1") as g:
        assert g.version == GALLERY_VERSION
        assert g.names() == ["alice", "bob"] and g.threshold("test") == 2.0
        alice = g.get("alice")
        assert [s.values.tolist() for s in alice.signatures["test"]] == [[0, 0, 0], [0.1, 0, 0]]
        assert alice.form_meta == {"space": "r3"} and alice.created == 1700000000.0 and alice.crops == []
        assert g.identify(sig([5, 0.1, 0]), dissimilarity=euclidean)[0].name == "bob"
        assert [(e.action, e.detail) for e in g.audit()] == [("migrate", {"from_version": 1, "to_version": 2})]
        g.enroll("carol", [sig([1, 1, 1])], crop=bumpy_crop())
        assert g.rebuild(["rigid-icp"])["skipped"] == ["alice", "bob"]
    assert stat.S_IMODE(path.stat().st_mode) == 0o600  # templates of old files become owner-only too
    with Gallery.open(path) as g:  # opened again: nothing more to migrate
        assert [e.action for e in g.audit()] == ["migrate", "enroll", "rebuild"]
        assert g.get("carol").crops[0].landmarks == bumpy_crop().landmarks


def test_read_only_file_reads_and_refuses_writes_in_one_line(open_folder):
    path = version_1_file(open_folder / "old.sqlite")
    with Gallery.open(path) as g:  # a writable copy to compare with, migrated
        g.enroll("dave", [sig([2, 2, 2])])
    os.chown(path, NOBODY, NOBODY)
    os.chmod(path, 0o400)
    before = path.read_bytes()

    def try_it():
        with Gallery.open(path, create=True) as g:
            best = g.identify(sig([2, 2, 2.1]), dissimilarity=euclidean)[0].name
            try:
                g.enroll("eve", [sig([3, 3, 3])])
            except FacescanError as error:
                return f"{best} | {error}"
            return f"{best} | enrolled?!"

    reply = as_user(NOBODY, try_it)
    assert reply.startswith("dave | the gallery ") and "is read-only: the file is not writable" in reply
    assert path.read_bytes() == before


def test_read_only_folder_refuses_writes_in_one_line(open_folder):
    folder = open_folder / "locked"
    folder.mkdir()
    path = folder / "g.sqlite"
    with Gallery.open(path, create=True) as g:
        g.enroll("alice", [sig([0, 0, 0])])
    os.chown(path, NOBODY, NOBODY)  # the file is theirs, its folder is not: no journal can be written
    os.chmod(folder, 0o755)
    os.chmod(open_folder, 0o755)

    def try_it():
        with Gallery.open(path) as g:
            assert g.names() == ["alice"]
            try:
                g.remove("alice")
            except FacescanError as error:
                removing = str(error)
        try:
            Gallery.open(folder / "new.sqlite", create=True)
        except FacescanError as error:
            return f"{removing} | {error}"
        return "created?!"

    removing, creating = as_user(NOBODY, try_it).split(" | ")
    assert "is read-only: its folder" in removing and "journal" in removing
    assert creating == f"cannot create the gallery {folder / 'new.sqlite'}: its folder {folder} is not writable; " \
                       "choose another --gallery path"
    assert sorted(p.name for p in folder.iterdir()) == ["g.sqlite"]
    with Gallery.open(path) as g:
        assert g.names() == ["alice"]


def test_read_only_version_1_file_still_identifies(open_folder):
    path = version_1_file(open_folder / "old.sqlite")
    os.chown(path, NOBODY, NOBODY)
    os.chmod(path, 0o400)

    def try_it():
        with Gallery.open(path) as g:
            best = g.identify(sig([5, 0, 0]), dissimilarity=euclidean)[0].name
            try:
                g.audit()
            except FacescanError as error:
                return f"{g.version} {best} | {error}"
        return "audit?!"

    reply = as_user(NOBODY, try_it)
    assert reply.startswith("1 bob | ") and "version 1" in reply and "upgrade" in reply


def test_unreadable_gallery_says_so(open_folder):
    path = open_folder / "g.sqlite"
    Gallery.open(path, create=True).close()  # 0600, owned by root

    def try_it():
        try:
            Gallery.open(path)
        except FacescanError as error:
            return str(error)
        return "opened?!"

    if os.geteuid() != 0:
        pytest.fail("this check needs a second user: run the tests as root")
    assert "not readable by this user" in as_user(NOBODY, try_it)


# ----------------------------------------------------------------------------- PostgreSQL: access by grants
def test_postgres_templates_are_readable_only_by_the_owner_and_granted_stations(postgres_server, postgres_url):
    import psycopg
    with Gallery.open(postgres_url, create=True, station="owner-desk") as g:
        g.enroll("alice", [sig([1, 2, 3])])
    outsider, station = unique_role("outsider"), unique_role("station")
    new_role(postgres_server, outsider)
    new_role(postgres_server, station)
    try:
        with pytest.raises(FacescanError, match=f"the role {outsider} may not use the gallery.*grant"):
            Gallery.open(with_role(postgres_url, outsider))
        with psycopg.connect(with_role(postgres_url, outsider), autocommit=True) as connection:
            for table in ("signatures", "crops", "subjects", "audit"):
                with pytest.raises(psycopg.errors.InsufficientPrivilege):
                    connection.execute(f"SELECT * FROM facescan.{table}")
        with Gallery.open(postgres_url) as g:
            g.grant_station(station)
        with Gallery.open(with_role(postgres_url, station), station="desk-2") as g:
            assert g.identify(sig([1, 2, 3]), dissimilarity=euclidean)[0].name == "alice"
            g.enroll("bob", [sig([0, 0, 0])])
            assert g.audit()[-1].actor == station and g.audit()[-1].station == "desk-2"
        with psycopg.connect(with_role(postgres_url, station), autocommit=True) as connection:
            connection.execute("SET search_path = facescan")
            # the server, not the client, says who wrote an audit row; a station cannot rewrite the log
            connection.execute("INSERT INTO audit (at, station, actor, action, name, detail) "
                               "VALUES (0, 'x', 'someone-else', 'enroll', 'z', '{}')")
            assert connection.execute("SELECT actor FROM audit WHERE name = 'z'").fetchone()[0] == station
            for statement in ("DELETE FROM audit", "UPDATE audit SET station = 'x'"):
                with pytest.raises(psycopg.errors.InsufficientPrivilege):
                    connection.execute(statement)
    finally:
        for role in (outsider, station):
            drop_role(postgres_server, postgres_url, role)


def test_sqlite_access_is_its_file_permissions(tmp_path):
    with Gallery.open(tmp_path / "g.sqlite", create=True) as g:
        with pytest.raises(FacescanError, match="SQLite file.*0600"):
            g.grant_station("someone")


def test_postgres_unreachable_server_is_one_line(tmp_path):
    url = f"postgresql://nobody@/facescan?host={tmp_path}&port=1"
    with pytest.raises(FacescanError, match="cannot connect to the gallery"):
        Gallery.open(url, busy_timeout=1)


def test_postgres_database_with_another_facescan_schema_is_refused(postgres_url):
    execute_raw(postgres_url, "CREATE SCHEMA facescan")
    execute_raw(postgres_url, "CREATE TABLE facescan.customers (id INT)")
    with pytest.raises(FacescanError, match="not a facescan gallery"):
        Gallery.open(postgres_url, create=True)
    assert execute_raw(postgres_url, "SELECT to_regclass('facescan.facescan_gallery')") == [(None,)]


def test_postgres_read_only_database_reads_and_refuses_writes_in_one_line(postgres_url):
    with Gallery.open(postgres_url, create=True) as g:
        g.enroll("alice", [sig([1, 2, 3])])
    database = postgres_url.split("?")[0].rsplit("/", 1)[1]
    execute_raw(postgres_url, f'ALTER DATABASE "{database}" SET default_transaction_read_only = on')
    with Gallery.open(postgres_url) as g:
        assert g.identify(sig([1, 2, 3]), dissimilarity=euclidean)[0].name == "alice"
        with pytest.raises(FacescanError, match="is read-only .*write on the primary server"):
            g.enroll("bob", [sig([0, 0, 0])])
        assert g.names() == ["alice"]
