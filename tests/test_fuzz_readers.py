"""Fuzzing the file readers: damaged copies of real files written by the project give a clear error or a correct read.

Each reader gets truncations, byte flips, edits of its header or fields and random
splices of one file the project wrote (a canonical form, a timing log, a PLY scan,
a capture's capture.json, a rig calibration). Every damaged file must either raise
`FacescanError` or read into a consistent object: any other exception, or a read
that runs past `HANG_S`, fails the test. The examples are derandomized, so a run
is repeatable; `FUZZ_EXAMPLES` sets how many each reader gets.
"""

from __future__ import annotations

import json
import math
import signal
from contextlib import contextmanager
from datetime import timedelta
from io import BytesIO
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from scipy.spatial import Delaunay

from facescan.errors import FacescanError

HANG_S = 5.0  # a read of these small files that takes longer is a hang
FUZZ_EXAMPLES = {"form": 300, "timing log": 300, "ply": 300, "capture.json": 80, "calibration": 200}


def fuzz_settings(reader: str):
    # No shrinking: a failure reports its damage as generated; shrinking an expensive reader could take minutes.
    return settings(max_examples=FUZZ_EXAMPLES[reader], deadline=timedelta(seconds=HANG_S), derandomize=True,
                    database=None, phases=(Phase.explicit, Phase.generate), print_blob=False,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


class Hang(Exception):
    """A reader ran past HANG_S."""


@contextmanager
def hang_guard(seconds: float = HANG_S):
    def alarm(signum, frame):
        raise Hang(f"the read took more than {seconds} s")
    previous = signal.signal(signal.SIGALRM, alarm)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def read_or_refuse(read, path: Path, damage: str, check) -> str:
    """'refused' or 'read' (checked by `check`); anything else fails, naming the damage."""
    try:
        with hang_guard():
            result = read(path)
    except FacescanError as error:
        assert str(error).strip() and "\n" not in str(error).strip(), f"{damage}: a multi-line message"
        return "refused"
    except Exception as error:  # noqa: BLE001 - the point of the test
        raise AssertionError(f"{damage}: {type(error).__name__}: {error}") from error
    check(result)
    return "read"


# ----------------------------------------------------------------------------- byte-level damage
TOKENS = [b"", b"-1", b"0", b"abc", b"1e309", b"nan", b"\n", b" ", b"99999999999", b"4294967296", b"double",
          b"list", b"uchar", b"\x00", b"\xff\xfe", b"{", b"]", b'"', b"null", b"true", b"-0.5", b"[]", b"{}"]


@st.composite
def damaged_bytes(draw, original: bytes, header_end: int):
    """(bytes, description) of one damage of `original`; header edits land in original[:header_end]."""
    kind = draw(st.sampled_from(["truncate", "flip", "header", "splice"]))
    data = bytearray(original)
    if kind == "truncate":
        cut = draw(st.integers(0, len(data) - 1))
        return bytes(data[:cut]), f"truncated to {cut} of {len(data)} bytes"
    if kind == "flip":
        where = draw(st.lists(st.integers(0, len(data) - 1), min_size=1, max_size=8))
        for index in where:
            data[index] ^= draw(st.integers(1, 255))
        return bytes(data), f"bytes flipped at {where}"
    if kind == "header":
        start = draw(st.integers(0, max(header_end - 1, 0)))
        stop = draw(st.integers(start, min(header_end, start + 12)))
        token = draw(st.sampled_from(TOKENS))
        data[start:stop] = token
        return bytes(data), f"header bytes {start}:{stop} replaced by {token!r}"
    start = draw(st.integers(0, len(data)))
    junk = draw(st.binary(min_size=1, max_size=64))
    drop = draw(st.integers(0, 64))
    data[start:start + drop] = junk
    return bytes(data), f"{drop} bytes at {start} replaced by {junk!r}"


JSON_VALUES = st.recursive(st.none() | st.booleans() | st.integers(-2 ** 70, 2 ** 70) | st.floats()
                           | st.text(max_size=8),
                           lambda inner: st.lists(inner, max_size=3) | st.dictionaries(st.text(max_size=5), inner,
                                                                                     max_size=3),
                           max_leaves=6)


@st.composite
def edited_json(draw, doc):
    """(doc, description): one field somewhere in `doc` deleted or replaced by another JSON value."""
    doc = json.loads(json.dumps(doc))
    paths = list(_json_paths(doc))
    path = draw(st.sampled_from(paths))
    parent, key = doc, None
    for step in path[:-1]:
        parent = parent[step]
    key = path[-1]
    if isinstance(parent, dict) and draw(st.booleans()):
        del parent[key]
        return doc, f"deleted {'/'.join(map(str, path))}"
    value = draw(JSON_VALUES)
    parent[key] = value
    return doc, f"{'/'.join(map(str, path))} = {value!r:.60}"


def _json_paths(doc, prefix=()):
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for key, value in items:
        yield (*prefix, key)
        if len(prefix) < 3:
            yield from _json_paths(value, (*prefix, key))


# ----------------------------------------------------------------------------- canonical forms (npz)
@pytest.fixture(scope="module")
def form_file(tmp_path_factory):
    from facescan.recognition.canonical import CanonicalForm
    rng = np.random.default_rng(0)
    uv = rng.uniform(-50.0, 50.0, (120, 2))
    points = np.c_[uv, 10.0 * np.exp(-(uv ** 2).sum(1) / 800.0)]
    form = CanonicalForm(points=points, faces=Delaunay(uv).simplices, space="r3", radius=math.inf,
                         surface_points=points, albedo=np.full(len(uv), 0.5, np.float32),
                         landmarks={"nose_tip": 3, "sellion": 7}, stress=0.12, iterations=9,
                         meta={"method": "r3", "timings": {"total": 1.0}})
    return form.save(tmp_path_factory.mktemp("form") / "form.npz")


def check_form(form):
    n = form.n_points
    assert form.points.shape[0] == n and np.isfinite(form.points).all()
    assert form.surface_points.shape == (n, 3)
    assert form.faces.ndim == 2 and form.faces.shape[1] == 3
    assert form.faces.size == 0 or (form.faces.min() >= 0 and form.faces.max() < n)
    assert all(0 <= i < n for i in form.landmarks.values())


DTYPES = ["<f8", ">f8", "<f4", "<i8", "<i4", "<u1", "<U4", "|b1", "<c16", "|S3"]


@st.composite
def damaged_form(draw, original: bytes):
    """(bytes, description): byte-level damage, or a rewritten archive with one member or header field changed."""
    if draw(st.booleans()):
        return draw(damaged_bytes(original, header_end=len(original)))
    with np.load(BytesIO(original), allow_pickle=False) as data:
        arrays = {key: data[key] for key in data.files}
    header = json.loads(str(arrays["header"]))
    kind = draw(st.sampled_from(["drop", "dtype", "shape", "header-field", "rename"]))
    name = draw(st.sampled_from(sorted(arrays)))
    if kind == "drop":
        del arrays[name]
        what = f"member {name} dropped"
    elif kind == "dtype":
        dtype = draw(st.sampled_from(DTYPES))
        arrays[name] = arrays[name].astype(dtype) if name != "header" else np.zeros(3, dtype)
        what = f"member {name} as {dtype}"
    elif kind == "shape":
        array = arrays[name]
        change = draw(st.sampled_from(["fewer rows", "flat", "transposed", "3d", "empty"]))
        arrays[name] = {"fewer rows": lambda a: a[: max(len(a) - 5, 0)] if a.ndim else a.reshape(1),
                        "flat": lambda a: a.reshape(-1), "transposed": lambda a: a.T,
                        "3d": lambda a: a.reshape(1, 1, -1), "empty": lambda a: a[:0] if a.ndim else a.reshape(1)[:0],
                        }[change](array)
        what = f"member {name} {change}"
    elif kind == "header-field":
        header, what = draw(edited_json(header))
        arrays["header"] = np.array(json.dumps(header))
    else:
        arrays["renamed_" + name] = arrays.pop(name)
        what = f"member {name} renamed"
    buffer = BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue(), what


def test_fuzz_canonical_form_reader(form_file, tmp_path_factory):
    from facescan.recognition.canonical import CanonicalForm
    original = form_file.read_bytes()
    assert read_or_refuse(CanonicalForm.load, form_file, "the original", check_form) == "read"
    target = tmp_path_factory.mktemp("fuzz-form") / "form.npz"
    outcomes = []

    @fuzz_settings("form")
    @given(damaged_form(original))
    def fuzz(case):
        data, damage = case
        target.write_bytes(data)
        outcomes.append(read_or_refuse(CanonicalForm.load, target, damage, check_form))

    fuzz()
    assert len(outcomes) == FUZZ_EXAMPLES["form"] and "refused" in outcomes


# ----------------------------------------------------------------------------- timing logs
@pytest.fixture(scope="module")
def timing_log(tmp_path_factory):
    from facescan.station.pipeline import Stage, StreamingPipeline, TimingLog
    path = tmp_path_factory.mktemp("log") / "run.jsonl"
    log = TimingLog(path)
    stages = [Stage("capture", lambda v: v, 0.5), Stage("geodesics", lambda v: v, 0.5)]
    StreamingPipeline(stages, log=log, run_id="r1").run(range(3))
    log.close()
    return path


def read_and_summarize(path):
    from facescan.station.timing_report import read_log, summarize
    return summarize(read_log(path))


def check_summary(summary):
    assert isinstance(summary["stages"], dict) and summary["scans"] >= 0
    json.dumps(summary)  # the report writes it as JSON


@st.composite
def damaged_log(draw, original: bytes):
    if draw(st.booleans()):
        return draw(damaged_bytes(original, header_end=len(original)))
    lines = original.decode().splitlines()
    index = draw(st.integers(0, len(lines) - 1))
    record, what = draw(edited_json(json.loads(lines[index])))
    lines[index] = json.dumps(record)
    return ("\n".join(lines) + "\n").encode(), f"line {index + 1}: {what}"


def test_fuzz_timing_log_reader(timing_log, tmp_path_factory):
    original = timing_log.read_bytes()
    assert read_or_refuse(read_and_summarize, timing_log, "the original", check_summary) == "read"
    target = tmp_path_factory.mktemp("fuzz-log") / "run.jsonl"
    outcomes = []

    @fuzz_settings("timing log")
    @given(damaged_log(original))
    def fuzz(case):
        data, damage = case
        target.write_bytes(data)
        outcomes.append(read_or_refuse(read_and_summarize, target, damage, check_summary))

    fuzz()
    assert len(outcomes) == FUZZ_EXAMPLES["timing log"] and "refused" in outcomes


# ----------------------------------------------------------------------------- PLY scans (another floor's reader)
@pytest.fixture(scope="module")
def ply_file(tmp_path_factory):
    from facescan.geometry.mesh_io import write_ply
    from facescan.geometry.surface import Surface
    rng = np.random.default_rng(1)
    uv = rng.uniform(-50.0, 50.0, (80, 2))
    vertices = np.c_[uv, 600.0 + 10.0 * np.exp(-(uv ** 2).sum(1) / 800.0)]
    surface = Surface(vertices, Delaunay(uv).simplices, albedo=np.linspace(0.2, 0.8, len(uv)).astype(np.float32))
    return write_ply(surface, tmp_path_factory.mktemp("ply") / "scan.ply")


def check_surface(surface):
    n = len(surface.vertices)
    assert surface.vertices.shape == (n, 3)
    assert surface.faces.ndim == 2 and surface.faces.shape[1] == 3
    assert surface.faces.size == 0 or (surface.faces.min() >= 0 and surface.faces.max() < n)


def _ply_readers():
    from facescan.geometry import mesh_formats, mesh_io
    readers = [pytest.param(mesh_io.read_ply, id="read_ply")]
    if hasattr(mesh_formats, "read_mesh"):
        readers.append(pytest.param(lambda path: mesh_formats.read_mesh(path, units="mm"), id="read_mesh"))
    return readers


@pytest.mark.parametrize("read", _ply_readers())
def test_fuzz_ply_reader(read, ply_file, tmp_path_factory):
    original = ply_file.read_bytes()
    header_end = original.index(b"end_header") + len(b"end_header\n")
    assert read_or_refuse(read, ply_file, "the original", check_surface) == "read"
    target = tmp_path_factory.mktemp("fuzz-ply") / "scan.ply"
    outcomes = []

    @fuzz_settings("ply")
    @given(damaged_bytes(original, header_end=header_end))
    def fuzz(case):
        data, damage = case
        target.write_bytes(data)
        outcomes.append(read_or_refuse(read, target, damage, check_surface))

    fuzz()
    assert len(outcomes) == FUZZ_EXAMPLES["ply"] and "refused" in outcomes


# ----------------------------------------------------------------------------- capture.json and calibrations
@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    from facescan.acquisition.capture import example_calibration, simulate_capture, write_capture
    from facescan.acquisition.patterns import default_spec
    calib = example_calibration((64, 48))
    spec = default_spec(*calib.projector_size)
    shot = simulate_capture(calib, spec, sphere=((0.0, 0.0, 700.0), 100.0), supersample=1,
                            rng=np.random.default_rng(0))
    return write_capture(tmp_path_factory.mktemp("capture") / "capture", shot.frames, spec,
                         calibration=shot.calibration)


def check_capture(capture):
    assert capture.frames.ndim == 3 and len(capture.frames) == capture.spec.n_frames
    assert np.isfinite(capture.frames).all()


def check_calibration(calib):
    assert calib.camera_matrix.shape == (3, 3) and calib.projector_matrix.shape == (3, 3)
    assert calib.R.shape == (3, 3) and calib.T.shape == (3,)


@st.composite
def damaged_capture_json(draw, original: bytes):
    if draw(st.booleans()):
        return draw(damaged_bytes(original, header_end=len(original)))
    doc, what = draw(edited_json(json.loads(original)))
    return json.dumps(doc).encode(), what


def test_fuzz_capture_json_reader(capture_dir, tmp_path_factory):
    import shutil

    from facescan.acquisition.capture import read_capture
    work = Path(shutil.copytree(capture_dir, tmp_path_factory.mktemp("fuzz-capture") / "capture"))
    original = (work / "capture.json").read_bytes()
    assert read_or_refuse(read_capture, work, "the original", check_capture) == "read"
    outcomes = []

    @fuzz_settings("capture.json")
    @given(damaged_capture_json(original))
    def fuzz(case):
        data, damage = case
        (work / "capture.json").write_bytes(data)
        outcomes.append(read_or_refuse(read_capture, work, damage, check_capture))

    fuzz()
    assert len(outcomes) == FUZZ_EXAMPLES["capture.json"] and "refused" in outcomes


def test_fuzz_calibration_reader(capture_dir, tmp_path_factory):
    from facescan.calibration.model import load_calibration
    original = (capture_dir / "calibration.yaml").read_bytes()
    assert read_or_refuse(load_calibration, capture_dir / "calibration.yaml", "the original",
                          check_calibration) == "read"
    work = tmp_path_factory.mktemp("fuzz-calibration")
    target = work / "calibration.yaml"
    outcomes = []

    @fuzz_settings("calibration")
    @given(damaged_bytes(original, header_end=len(original)))
    def fuzz(case):
        data, damage = case
        target.write_bytes(data)
        (work / "damage.txt").write_text(damage)
        outcomes.append(read_or_refuse(load_calibration, target, damage, check_calibration))

    # OpenCV parses the file in C++: a damaged file has been seen to corrupt its heap ("malloc(): invalid size"),
    # which would end the whole test run; in a child process it fails this test instead.
    outcomes = run_in_child(fuzz, lambda: outcomes, work)
    assert len(outcomes) == FUZZ_EXAMPLES["calibration"] and "refused" in outcomes


def run_in_child(fuzz, results, work: Path) -> list:
    """Run `fuzz` in a forked child and return its `results()`; a crash of the child fails with the last damage."""
    import os
    import traceback
    report, done = work / "failure.txt", work / "outcomes.json"
    pid = os.fork()
    if pid == 0:
        code = 0
        try:
            fuzz()
            done.write_text(json.dumps(results()))
        except BaseException:  # noqa: BLE001 - everything goes back to the parent
            report.write_text(traceback.format_exc())
            code = 1
        os._exit(code)
    _, status = os.waitpid(pid, 0)
    if os.WIFSIGNALED(status):
        damage = (work / "damage.txt").read_text() if (work / "damage.txt").exists() else "?"
        raise AssertionError(f"the reader crashed the process (signal {os.WTERMSIG(status)}) on: {damage}")
    if os.WEXITSTATUS(status) != 0:
        raise AssertionError(report.read_text())
    return json.loads(done.read_text())
