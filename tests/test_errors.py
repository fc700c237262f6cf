"""Every command fails in one clear line: the cases of issue 15, through the command line, with real files.

Each case runs `facescan.station.cli.main` (or the CLI in a subprocess, for an exit status,
a signal or a permission a root test process would bypass) on a real file made by the
project and then damaged, and checks the one `facescan: error:` line and exit status 2.
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import signal
import sqlite3
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import Delaunay

from facescan.errors import FacescanError
from facescan.station import cli
from facescan.station.cli import expected_failure, main

ERROR = "facescan: error: "




# ----------------------------------------------------------------------------- shared pieces
def run(argv, capsys):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def one_line(argv, capsys) -> str:
    """The one error line of a command that must fail with exit status 2 and no traceback."""
    code, _, err = run(argv, capsys)
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert code == 2, err
    assert len(lines) == 1 and lines[0].startswith(ERROR), err
    return lines[0]


def _drop_file_permission_override():
    """In the child: give up the capabilities that let root ignore file permissions (0444 then means read-only)."""
    libc = ctypes.CDLL(None, use_errno=True)
    for capability in (1, 2):  # CAP_DAC_OVERRIDE, CAP_DAC_READ_SEARCH
        if libc.prctl(24, capability, 0, 0, 0) != 0:  # PR_CAPBSET_DROP: gone from the next exec on
            raise OSError(ctypes.get_errno(), "prctl(PR_CAPBSET_DROP)")


def cli_process(argv, *, permissions_apply=False, timeout=120) -> subprocess.CompletedProcess:
    """The CLI as a separate process; with `permissions_apply`, file permissions bind even when running as root."""
    preexec = _drop_file_permission_override if permissions_apply and os.geteuid() == 0 else None
    return subprocess.run([sys.executable, "-m", "facescan.station.cli", *map(str, argv)], capture_output=True,
                          text=True, timeout=timeout, preexec_fn=preexec)


def process_one_line(result: subprocess.CompletedProcess) -> str:
    lines = [line for line in result.stderr.strip().splitlines() if line.strip()]
    assert result.returncode == 2, result.stderr
    assert len(lines) == 1 and lines[0].startswith(ERROR), result.stderr
    return lines[0]


@pytest.fixture
def read_only_folder(tmp_path):
    folder = tmp_path / "read-only"
    folder.mkdir()
    folder.chmod(0o555)
    yield folder
    folder.chmod(0o755)


# ----------------------------------------------------------------------------- real files of the project
def write_form(path: Path, *, seed: int = 0) -> Path:
    """A small r3 canonical form saved by `CanonicalForm.save` (a bump over a jittered disc of points)."""
    from facescan.recognition.canonical import CanonicalForm
    rng = np.random.default_rng(seed)
    uv = rng.uniform(-50.0, 50.0, (300, 2))
    points = np.c_[uv, 10.0 * np.exp(-(uv ** 2).sum(1) / 800.0) + seed]
    form = CanonicalForm(points=points, faces=Delaunay(uv).simplices, space="r3", radius=np.inf,
                         surface_points=points, landmarks={"nose_tip": 0}, stress=0.1, iterations=3,
                         meta={"method": "r3"})
    return form.save(path)


def write_scan(path: Path) -> Path:
    """A small binary PLY written by `write_ply`."""
    from facescan.geometry.mesh_io import write_ply
    from facescan.geometry.surface import Surface
    rng = np.random.default_rng(1)
    uv = rng.uniform(-50.0, 50.0, (200, 2))
    vertices = np.c_[uv, 600.0 + 10.0 * np.exp(-(uv ** 2).sum(1) / 800.0)]
    return write_ply(Surface(vertices, Delaunay(uv).simplices, albedo=np.full(len(uv), 0.5, np.float32)), path)


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    """A small capture directory (64x48 camera, calibration and ground truth) written by `write_capture`."""
    from facescan.acquisition.capture import example_calibration, simulate_capture, write_capture
    from facescan.acquisition.patterns import default_spec
    calib = example_calibration((64, 48))
    spec = default_spec(*calib.projector_size)
    shot = simulate_capture(calib, spec, sphere=((0.0, 0.0, 700.0), 100.0), supersample=1,
                            rng=np.random.default_rng(0))
    return write_capture(tmp_path_factory.mktemp("capture") / "capture", shot.frames, spec,
                         calibration=shot.calibration, ground_truth=shot.ground_truth)


def copy_capture(capture: Path, to: Path) -> Path:
    import shutil
    return Path(shutil.copytree(capture, to))


@pytest.fixture
def gallery_with_two(tmp_path, capsys):
    gallery = tmp_path / "gallery.sqlite"
    for seed, name in ((0, "ada"), (1, "bob")):
        form = write_form(tmp_path / f"{name}.npz", seed=seed)
        assert run(["enroll", "--gallery", gallery, "--name", name, form], capsys)[0] == 0
    return gallery


# ============================================================================= the failure path
class _BuggyCommands:
    """Test double of command modules: commands whose failure is a bug or a raw error of the system."""

    @staticmethod
    def register(tree):
        for name, func in (("crash", _crash), ("fill-disk", _fill_disk), ("interrupt", _interrupt)):
            tree.add(name, help="test double").set_defaults(func=func)


def _crash(args):
    return {}["a key nobody stored"]  # a real KeyError: what a bug looks like


def _fill_disk(args):
    with open("/dev/full", "w") as full:  # a real ENOSPC from the kernel
        full.write("x")
        full.flush()


def _interrupt(args):
    raise KeyboardInterrupt


@pytest.fixture
def with_buggy_commands(monkeypatch):
    monkeypatch.setattr(cli, "COMMAND_MODULES", (*cli.COMMAND_MODULES, _BuggyCommands))


def test_an_unexpected_exception_keeps_its_traceback_and_asks_for_a_bug_report(with_buggy_commands, capsys):
    code, out, err = run(["crash"], capsys)
    assert code == 1 and out == ""
    assert "Traceback (most recent call last)" in err and "KeyError" in err
    assert "bug" in err.strip().splitlines()[-1] and "report" in err.strip().splitlines()[-1]


def test_a_full_disk_is_one_line(with_buggy_commands, capsys):
    line = one_line(["fill-disk"], capsys)
    assert "no space left" in line and "free some disk space" in line


def test_ctrl_c_is_one_line(with_buggy_commands, capsys):
    assert "interrupted" in one_line(["interrupt"], capsys)


def test_ctrl_c_of_a_running_command_is_one_line_and_status_2():
    process = subprocess.Popen([sys.executable, "-m", "facescan.station.cli", "sim", "firmware", "--no-camera"],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert process.stdout.readline().startswith("/dev/")  # the pty: the firmware is up
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=30)
    finally:
        process.kill()
    assert process.returncode == 2
    assert err.strip().splitlines()[-1].startswith(ERROR + "interrupted")
    assert "Traceback" not in err


def _real_os_error(action) -> OSError:
    try:
        action()
    except OSError as error:
        return error
    raise AssertionError("no OSError")


@pytest.mark.parametrize("kind", ["missing", "folder", "not-a-folder", "full", "denied", "read-only-fs"])
def test_each_user_os_error_becomes_what_wrong_path_and_what_to_do(kind, tmp_path):
    (tmp_path / "file").write_text("x")
    errors = {
        "missing": lambda: _real_os_error(lambda: open(tmp_path / "nothing")),
        "folder": lambda: _real_os_error(lambda: open(tmp_path, "w")),
        "not-a-folder": lambda: _real_os_error(lambda: open(tmp_path / "file" / "child", "w")),
        "full": lambda: _real_os_error(lambda: open("/dev/full", "w", buffering=1).write("x\n")),
        # Permission and read-only mounts cannot be produced by a root test process here: the errors as the
        # kernel words them (the subprocess tests below meet a real denied permission).
        "denied": lambda: PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(tmp_path / "file")),
        "read-only-fs": lambda: OSError(errno.EROFS, os.strerror(errno.EROFS), str(tmp_path / "file")),
    }
    error = errors[kind]()
    line = expected_failure(error)
    assert line is not None and os.strerror(error.errno).lower() in line
    if error.filename is not None:
        assert f"({error.filename})" in line
    assert line.count(":") >= 1 and len(line.splitlines()) == 1


def test_an_os_error_that_is_not_the_users_stays_a_bug():
    assert expected_failure(OSError(errno.EBADF, os.strerror(errno.EBADF))) is None
    assert expected_failure(RuntimeError("boom")) is None


def test_a_locked_and_a_read_only_sqlite_file_are_expected_failures(tmp_path):
    path = tmp_path / "g.sqlite"
    holder = sqlite3.connect(path, isolation_level=None)
    holder.execute("CREATE TABLE t (x)")
    holder.execute("BEGIN EXCLUSIVE")
    try:
        other = sqlite3.connect(path, timeout=0, isolation_level=None)
        with pytest.raises(sqlite3.OperationalError) as locked:
            other.execute("INSERT INTO t VALUES (1)")
        other.close()
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    line = expected_failure(locked.value, gallery=path)
    assert line is not None and "locked by another writer" in line and f"({path})" in line
    reader = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    with pytest.raises(sqlite3.OperationalError) as read_only:
        reader.execute("INSERT INTO t VALUES (1)")
    reader.close()
    assert "read-only" in expected_failure(read_only.value, gallery=path)
    with pytest.raises(sqlite3.OperationalError) as unopenable:
        sqlite3.connect(f"file:{tmp_path / 'no' / 'g.sqlite'}?mode=rw", uri=True)
    assert "could not be opened" in expected_failure(unopenable.value, gallery=path)
    assert expected_failure(sqlite3.OperationalError("no such table: x")) is None  # a bug, not the user's


# ============================================================================= silent wrong results
@pytest.mark.parametrize("name", ["staff#2.sqlite", "who?.sqlite", "%41.sqlite"])
def test_a_gallery_path_means_that_file(name, tmp_path, capsys):
    form = write_form(tmp_path / "f.npz")
    gallery = tmp_path / name
    assert run(["enroll", "--gallery", gallery, "--name", "ada", form], capsys)[0] == 0
    entries = sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("f."))
    assert entries == [name], entries
    code, out, _ = run(["identify", "--gallery", gallery, form, "--json"], capsys)
    assert code == 0 and [m["name"] for m in json.loads(out)["matches"]] == ["ada"]


@pytest.mark.parametrize("existing", ["gallery.sqlite", "run.jsonl"])
def test_demo_refuses_to_overwrite_a_gallery_or_log(existing, tmp_path, capsys):
    kept = tmp_path / existing
    kept.write_bytes(b"earlier results")
    line = one_line(["demo", "--out", tmp_path], capsys)
    assert existing in line and "--force" in line
    assert kept.read_bytes() == b"earlier results"


def test_demo_force_allows_the_folder(tmp_path):
    from facescan.station.demo import check_demo_folder
    (tmp_path / "gallery.sqlite").write_bytes(b"earlier")
    check_demo_folder(tmp_path, force=True)
    with pytest.raises(FacescanError, match="--force"):
        check_demo_folder(tmp_path)


# ============================================================================= calibration files
def _calibration_text(capture: Path) -> bytes:
    return (capture / "calibration.yaml").read_bytes()


@pytest.mark.parametrize("fraction", [0.0, 0.05, 0.2, 0.35, 0.5, 0.65, 0.8, 0.95])
def test_a_truncated_calibration_given_with_calib_is_one_line(fraction, capture, tmp_path, capsys):
    text = _calibration_text(capture)
    calib = tmp_path / "calib.yaml"
    calib.write_bytes(text[:int(len(text) * fraction)])
    line = one_line(["reconstruct", capture, "--calib", calib, "--out", tmp_path / "scan.ply"], capsys)
    assert str(calib) in line
    assert not (tmp_path / "scan.ply").exists()


def test_a_truncated_calibration_inside_a_capture_is_one_line(capture, tmp_path, capsys):
    damaged = copy_capture(capture, tmp_path / "capture")
    text = _calibration_text(capture)
    (damaged / "calibration.yaml").write_bytes(text[:len(text) // 3])
    line = one_line(["reconstruct", damaged, "--out", tmp_path / "scan.ply"], capsys)
    assert "calibration.yaml" in line


# ============================================================================= meshes
def _edited_ply(tmp_path: Path, old: bytes, new: bytes) -> Path:
    path = write_scan(tmp_path / "scan.ply")
    data = path.read_bytes()
    assert old in data
    path.write_bytes(data.replace(old, new, 1))
    return path


@pytest.mark.parametrize("case", [
    pytest.param("vertex-count-abc"),
    "vertex-count-negative", "no-x", "end-header-no-newline"])
def test_a_damaged_ply_header_is_one_line(case, tmp_path, capsys):
    edits = {
        "vertex-count-abc": (b"element vertex 200", b"element vertex abc"),
        "vertex-count-negative": (b"element vertex 200", b"element vertex -1"),
        "no-x": (b"property float x\n", b""),
        "end-header-no-newline": (b"end_header\n", b"end_header"),
    }
    path = _edited_ply(tmp_path, *edits[case])
    line = one_line(["canonize", path, "--out", tmp_path / "form.npz"], capsys)
    assert str(path) in line
    assert not (tmp_path / "form.npz").exists()


def test_an_ascii_ply_with_coloured_faces_reads():
    import tempfile
    from facescan.geometry.mesh_io import read_ply
    text = ("ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 2\nproperty list uchar int vertex_indices\nproperty uchar red\nproperty uchar green\n"
            "property uchar blue\nend_header\n0 0 600\n10 0 600\n0 10 600\n10 10 601\n3 0 1 2 255 0 0\n"
            "3 1 3 2 0 255 0\n")
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "coloured.ply"
        path.write_text(text)
        surface = read_ply(path)
    assert surface.n_vertices == 4 and surface.faces.tolist() == [[0, 1, 2], [1, 3, 2]]


# ============================================================================= canonical forms
def _form_without(tmp_path: Path, member: str | None = None, header_key: str | None = None) -> Path:
    source = write_form(tmp_path / "good.npz")
    target = tmp_path / "form.npz"
    with zipfile.ZipFile(source) as zin, zipfile.ZipFile(target, "w") as zout:
        for item in zin.infolist():
            if item.filename == f"{member}.npy":
                continue
            data = zin.read(item)
            if item.filename == "header.npy" and header_key:
                from io import BytesIO
                header = json.loads(str(np.load(BytesIO(data))[()]))
                del header[header_key]
                buffer = BytesIO()
                np.save(buffer, np.array(json.dumps(header)))
                data = buffer.getvalue()
            zout.writestr(item.filename, data)
    return target


@pytest.mark.parametrize("case", ["truncated", "empty", "renamed-npy", "no-points", "no-radius", "text-points"])
def test_a_damaged_form_is_one_line_naming_the_file_and_field(case, tmp_path, capsys):
    gallery = tmp_path / "gallery.sqlite"
    if case in ("truncated", "empty"):
        form = write_form(tmp_path / "form.npz")
        data = form.read_bytes()
        form.write_bytes(data[:len(data) // 2] if case == "truncated" else b"")
        field = None
    elif case == "renamed-npy":
        form = tmp_path / "form.npz"
        with open(form, "wb") as fh:
            np.save(fh, np.zeros((10, 3)))
        field = None
    elif case == "text-points":
        from facescan.recognition.canonical import CanonicalForm
        good = CanonicalForm.load(write_form(tmp_path / "good.npz"))
        form = tmp_path / "form.npz"
        np.savez(form, points=good.points.astype(str), faces=good.faces, surface_points=good.surface_points,
                 header=np.array(json.dumps(dict(format="facescan-canonical-form", format_version=1, space="r3",
                                                 radius=None, landmarks={}, stress=0.0, iterations=1, meta={}))))
        field = "points"
    else:
        field = "points" if case == "no-points" else "radius"
        form = _form_without(tmp_path, member="points" if case == "no-points" else None,
                             header_key="radius" if case == "no-radius" else None)
    line = one_line(["enroll", "--gallery", gallery, "--name", "ada", form], capsys)
    assert str(form) in line
    if field:
        assert f"'{field}'" in line
    line = one_line(["identify", "--gallery", gallery, form], capsys)  # the gallery enroll made, still empty
    assert str(form) in line


# ============================================================================= captures
@pytest.mark.parametrize("case", [
    pytest.param("list"),
    pytest.param("gamma-text"),
    pytest.param("ground-truth"),
])
def test_a_damaged_capture_is_one_line(case, capture, tmp_path, capsys):
    damaged = copy_capture(capture, tmp_path / "capture")
    doc_path = damaged / "capture.json"
    if case == "list":
        doc_path.write_text(json.dumps([1, 2, 3]))
    elif case == "gamma-text":
        doc = json.loads(doc_path.read_text())
        doc["camera"]["gamma"] = "bright"
        doc_path.write_text(json.dumps(doc))
    else:
        data = (damaged / "ground_truth.npz").read_bytes()
        (damaged / "ground_truth.npz").write_bytes(data[: len(data) // 2])
    line = one_line(["reconstruct", damaged, "--out", tmp_path / "scan.ply"], capsys)
    assert str(damaged) in line


# ============================================================================= galleries
def test_hand_edited_gallery_rows_are_one_line_on_identify(gallery_with_two, tmp_path, capsys):
    with sqlite3.connect(gallery_with_two) as db:
        db.execute("UPDATE signatures SET data = X'00ff00' WHERE subject_id = (SELECT id FROM subjects "
                   "WHERE name = 'bob')")
    code, out, err = run(["identify", "--gallery", gallery_with_two, tmp_path / "ada.npz"], capsys)
    assert "Traceback" not in err
    if code == 2:
        assert len(err.strip().splitlines()) == 1 and err.startswith(ERROR) and str(gallery_with_two) in err
    else:
        assert code == 0 and "ada" in out


def test_a_new_gallery_is_owner_only(tmp_path, capsys):
    gallery = tmp_path / "gallery.sqlite"
    assert run(["enroll", "--gallery", gallery, "--name", "ada", write_form(tmp_path / "f.npz")], capsys)[0] == 0
    assert gallery.stat().st_mode & 0o777 == 0o600


@pytest.mark.parametrize("what", ["file", "folder"])
def test_a_read_only_gallery_is_one_line(what, gallery_with_two, tmp_path):
    form = write_form(tmp_path / "carol.npz", seed=2)
    before = gallery_with_two.read_bytes()
    locked = gallery_with_two if what == "file" else gallery_with_two.parent
    mode = locked.stat().st_mode & 0o777
    locked.chmod(0o444 if what == "file" else 0o555)
    try:
        result = cli_process(["enroll", "--gallery", gallery_with_two, "--name", "carol", form],
                             permissions_apply=True)
    finally:
        locked.chmod(mode)
    line = process_one_line(result)
    assert str(gallery_with_two) in line
    assert gallery_with_two.read_bytes() == before


@pytest.mark.slow
def test_a_gallery_locked_by_another_writer_is_one_line(gallery_with_two, tmp_path, capsys):
    form = write_form(tmp_path / "carol.npz", seed=2)
    holder = sqlite3.connect(gallery_with_two, isolation_level=None)
    holder.execute("BEGIN EXCLUSIVE")
    try:
        line = one_line(["enroll", "--gallery", gallery_with_two, "--name", "carol", form], capsys)
    finally:
        holder.execute("ROLLBACK")
        holder.close()
    assert "lock" in line and str(gallery_with_two) in line


# ============================================================================= output paths
def test_reconstruct_into_an_existing_folder_is_one_line_and_leaves_nothing(capture, tmp_path, capsys):
    folder = tmp_path / "out"
    folder.mkdir()
    line = one_line(["reconstruct", capture, "--out", folder], capsys)
    assert str(folder) in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"] and not any(folder.iterdir())


def test_scan_into_an_existing_file_is_one_line(tmp_path, capsys):
    target = tmp_path / "capture"
    target.write_text("not a folder")
    line = one_line(["scan", "--out", target], capsys)
    assert str(target) in line and "not a folder" in line
    assert target.read_text() == "not a folder"


@pytest.mark.parametrize("argv", [
    ["scan", "--out", "{ro}/capture"],
    ["canonize", "{scan}", "--out", "{ro}/form.npz"],
    ["report", "timing", "{log}", "--out", "{ro}/report"],
    ["sim", "dataset", "--subjects", "1", "--out", "{ro}/db"],
], ids=lambda argv: " ".join(argv[:2]))
def test_an_unwritable_out_is_one_line(argv, read_only_folder, tmp_path):
    scan = write_scan(tmp_path / "scan.ply")
    log = tmp_path / "run.jsonl"
    log.write_text(json.dumps(dict(type="stage", run="r", scan=0, stage="capture", status="ok", seconds=0.1,
                                   overrun=False, budget_s=1.0)) + "\n")
    argv = [a.format(ro=read_only_folder, scan=scan, log=log) for a in argv]
    line = process_one_line(cli_process(argv, permissions_apply=True))
    assert "permission denied" in line and str(read_only_folder) in line
    assert list(read_only_folder.iterdir()) == []


def test_an_unreadable_input_is_one_line(tmp_path):
    log = tmp_path / "run.jsonl"
    log.write_text("{}\n")
    log.chmod(0)
    line = process_one_line(cli_process(["report", "timing", log, "--out", tmp_path / "r"], permissions_apply=True))
    assert "permission denied" in line and f"({log})" in line


def test_leftovers_of_a_killed_write_are_cleaned_on_the_next_write(tmp_path):
    from facescan.station.commands.outputs import clean_partials
    target = tmp_path / "capture"
    (tmp_path / ".capture.partial-k3x9").mkdir()
    (tmp_path / ".capture.partial-k3x9" / "frame_000.png").write_bytes(b"half")
    (tmp_path / "scan.ply.partial").write_bytes(b"half a mesh")
    (tmp_path / "form.partial.npz").write_bytes(b"half a form")
    (tmp_path / ".other.partial-abc").mkdir()  # another target's: kept
    assert len(clean_partials(target)) == 1
    assert len(clean_partials(tmp_path / "scan.ply")) == 1
    assert len(clean_partials(tmp_path / "form.npz")) == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == [".other.partial-abc"]


def test_sim_scan_cleans_the_leftover_of_a_killed_run(tmp_path, capsys):
    leftover = tmp_path / ".capture.partial-killed"
    leftover.mkdir()
    (leftover / "frame_000.png").write_bytes(b"half")
    code, _, err = run(["sim", "scan", "--subject-seed", "1", "--out", tmp_path / "capture", "--resolution", "32x24",
                        "--projector", "64x48", "--spp", "1"], capsys)
    assert code == 0, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["capture"]


def test_a_sim_camera_folder_is_not_created_when_the_port_fails(capture, tmp_path, capsys):
    spool = tmp_path / "spool" / "frames"
    line = one_line(["scan", "--rig", f"serial:{tmp_path / 'no-such-port'}", "--camera", f"sim:{spool}",
                     "--calib", capture / "calibration.yaml", "--out", tmp_path / "capture"], capsys)
    assert "no-such-port" in line
    assert sorted(p.name for p in tmp_path.iterdir()) == []


# ============================================================================= values
@pytest.mark.parametrize("threshold", ["inf", "nan", "-inf"])
def test_verify_refuses_a_threshold_that_is_not_finite(threshold, gallery_with_two, tmp_path, capsys):
    line = one_line(["verify", "--gallery", gallery_with_two, "--name", "ada", tmp_path / "ada.npz",
                     f"--threshold={threshold}"], capsys)
    assert "--threshold" in line


@pytest.mark.parametrize("top", ["-1", "0"])
def test_identify_refuses_a_top_below_one(top, gallery_with_two, tmp_path, capsys):
    line = one_line(["identify", "--gallery", gallery_with_two, tmp_path / "ada.npz", "--top", top], capsys)
    assert "--top" in line


def test_enroll_checks_the_name_before_it_reads_the_scan(gallery_with_two, tmp_path, capsys):
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a mesh")  # canonizing it would fail with another message
    assert "already enrolled" in one_line(["enroll", "--gallery", gallery_with_two, "--name", "ada", junk], capsys)
    assert "empty" in one_line(["enroll", "--gallery", gallery_with_two, "--name", "  ", junk], capsys)


def test_enroll_checks_the_gallery_before_it_reads_the_scan(tmp_path, capsys):
    junk_gallery = tmp_path / "junk.sqlite"
    junk_gallery.write_bytes(os.urandom(4096))
    junk = tmp_path / "junk.ply"
    junk.write_bytes(b"this is not a mesh")
    assert "not a facescan gallery" in one_line(["enroll", "--gallery", junk_gallery, "--name", "x", junk], capsys)


# ============================================================================= timing logs
@pytest.mark.parametrize("case", ["no-stage", "not-json-inside", "empty", "binary", "a-list", "text-seconds"])
def test_a_bad_timing_log_is_one_line(case, tmp_path, capsys):
    good = dict(type="stage", run="r", scan=0, stage="capture", status="ok", seconds=0.1, overrun=False, budget_s=1.0)
    lines = {
        "no-stage": [{k: v for k, v in good.items() if k != "stage"}],
        "not-json-inside": [good, "{not json", good],
        "empty": [],
        "binary": None,
        "a-list": [[1, 2], good],
        "text-seconds": [dict(good, seconds="fast")],
    }[case]
    log = tmp_path / "run.jsonl"
    if lines is None:
        log.write_bytes(os.urandom(512) + b"\n" + json.dumps(good).encode() + b"\n")
    else:
        log.write_text("".join((line if isinstance(line, str) else json.dumps(line)) + "\n" for line in lines))
    line = one_line(["report", "timing", log, "--out", tmp_path / "report"], capsys)
    assert str(log) in line


@pytest.mark.parametrize("out", [".", "folder", "folder.npz"])
def test_canonize_into_a_folder_is_one_line(out, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    scan = write_scan(tmp_path / "scan.ply")
    (tmp_path / "folder").mkdir()
    (tmp_path / "folder.npz").mkdir()
    assert "is a folder" in one_line(["canonize", scan, "--out", out], capsys)
