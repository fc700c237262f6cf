"""Calibration files of other tools: each layout read back equal, unknown layouts and truncations refused clearly."""

import argparse
import json

import cv2
import numpy as np
import pytest

from facescan.acquisition.capture import example_calibration
from facescan.calibration.formats import LAYOUTS, detect_layout, load_any_calibration, write_slstudio
from facescan.calibration.model import save_calibration
from facescan.errors import FacescanError
from facescan.station.cli import main
from facescan.station.commands import calibration_files


@pytest.fixture
def calib():
    return example_calibration((640, 480))


def write_opencv_stereo(calib, path, *, extrinsics_beside=False):
    """OpenCV's stereo_calib sample layout: M1 D1 M2 D2 (+ R T, or R T in extrinsics.yml beside it)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", calib.camera_matrix)
    fs.write("D1", calib.camera_dist.reshape(1, -1))
    fs.write("M2", calib.projector_matrix)
    fs.write("D2", calib.projector_dist.reshape(1, -1))
    fs.write("image_width", int(calib.camera_size[0]))
    fs.write("image_height", int(calib.camera_size[1]))
    if not extrinsics_beside:
        fs.write("R", calib.R)
        fs.write("T", calib.T.reshape(3, 1))
    fs.release()
    if extrinsics_beside:
        ext = cv2.FileStorage(str(path.with_name("extrinsics.yml")), cv2.FILE_STORAGE_WRITE)
        ext.write("R", calib.R)
        ext.write("T", calib.T.reshape(3, 1))
        ext.release()
    return path


def assert_same(a, b, rtol=1e-6):
    for name in ("camera_matrix", "projector_matrix", "R", "T"):
        np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=rtol, atol=1e-6 * 1000, err_msg=name)
    n = min(len(a.camera_dist), len(b.camera_dist))
    np.testing.assert_allclose(a.camera_dist[:n], b.camera_dist[:n], rtol=rtol, atol=1e-7)
    assert tuple(a.camera_size) == tuple(b.camera_size)
    assert tuple(a.projector_size) == tuple(b.projector_size)


def test_facescan_layout_read_back_equal(calib, tmp_path):
    path = save_calibration(calib, tmp_path / "calib.yaml")
    assert detect_layout(path) == "facescan"
    assert_same(load_any_calibration(path), calib)


def test_slstudio_layout_read_back_equal(calib, tmp_path):
    path = write_slstudio(calib, tmp_path / "calibration.xml")
    assert detect_layout(path) == "slstudio"
    # SLStudio stores float32 matrices: equal to float32 precision.
    assert_same(load_any_calibration(path), calib, rtol=1e-6)


@pytest.mark.parametrize("beside", [False, True])
def test_opencv_stereo_layout_read_back_equal(calib, tmp_path, beside):
    path = write_opencv_stereo(calib, tmp_path / "intrinsics.yml", extrinsics_beside=beside)
    assert detect_layout(path) == "opencv-stereo"
    assert_same(load_any_calibration(path, projector_size=calib.projector_size), calib)


def test_opencv_stereo_without_projector_size_asks_for_it(calib, tmp_path):
    path = write_opencv_stereo(calib, tmp_path / "intrinsics.yml")
    with pytest.raises(FacescanError, match="projector size"):
        load_any_calibration(path)


def test_unknown_layout_is_refused_naming_the_layouts_tried(tmp_path):
    path = tmp_path / "other.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("cameraMatrix", np.eye(3))
    fs.write("distCoeffs", np.zeros((1, 5)))
    fs.release()
    with pytest.raises(FacescanError) as caught:
        load_any_calibration(path)
    message = str(caught.value)
    assert "matches no calibration layout" in message and "cameraMatrix" in message
    for key in ("facescan", "SLStudio", "OpenCV", "Kc", "M1"):
        assert key in message


def test_not_a_calibration_at_all_is_refused(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("just some notes\n")
    with pytest.raises(FacescanError):
        load_any_calibration(path)
    with pytest.raises(FacescanError, match="no calibration file"):
        load_any_calibration(tmp_path / "missing.xml")


@pytest.mark.parametrize("layout", LAYOUTS)
def test_fuzzed_truncations_give_a_clear_error(calib, tmp_path, layout):
    if layout == "facescan":
        full = save_calibration(calib, tmp_path / "full.yaml").read_bytes()
    elif layout == "slstudio":
        full = write_slstudio(calib, tmp_path / "full.xml").read_bytes()
    else:
        full = write_opencv_stereo(calib, tmp_path / "full.yml").read_bytes()
    suffix = {"facescan": ".yaml", "slstudio": ".xml", "opencv-stereo": ".yml"}[layout]
    rng = np.random.default_rng(1)
    cuts = sorted(set(rng.integers(1, len(full) - 1, 40).tolist()) | {1, len(full) // 2, len(full) - 2})
    refused = 0
    for cut in cuts:
        path = tmp_path / f"cut{suffix}"
        path.write_bytes(full[:cut])
        try:
            got = load_any_calibration(path, projector_size=calib.projector_size)
        except FacescanError as error:
            assert "\n" not in str(error).strip(), str(error)
            refused += 1
            continue
        # A cut that kept every key (trailing whitespace or closing tags) must read back the same calibration.
        assert_same(got, calib, rtol=1e-5)
    assert refused >= len(cuts) // 2


def test_convert_command_writes_facescan_yaml(calib, tmp_path, capsys):
    xml = write_slstudio(calib, tmp_path / "calibration.xml")
    out = tmp_path / "calib.yaml"
    assert main(["calibration", "convert", str(xml), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["layout"] == "slstudio" and summary["camera_size"] == [640, 480]
    assert detect_layout(out) == "facescan"
    assert_same(load_any_calibration(out), calib, rtol=1e-6)


def test_convert_command_refuses_an_unknown_layout(tmp_path, capsys):
    path = tmp_path / "other.xml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("K", np.eye(3))
    fs.release()
    assert main(["calibration", "convert", str(path), "--out", str(tmp_path / "c.yaml")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("facescan: error:") and "matches no calibration layout" in err
    assert not (tmp_path / "c.yaml").exists()


class _OneCommandTree:
    """Holds the one parser `register` adds, as `facescan.station.cli.CommandTree` would under its group."""

    def add(self, name, *, group=None, **kwargs):
        assert (name, group) == ("convert", "calibration")
        self.parser = argparse.ArgumentParser(prog=f"facescan {group} {name}", description=kwargs.get("help"))
        return self.parser


def test_convert_command_module_converts_an_opencv_stereo_file(calib, tmp_path, capsys):
    tree = _OneCommandTree()
    calibration_files.register(tree)
    src = write_opencv_stereo(calib, tmp_path / "intrinsics.yml", extrinsics_beside=True)
    out = tmp_path / "calib.yaml"
    args = tree.parser.parse_args([str(src), "--out", str(out), "--projector", "1024x768", "--json"])
    assert args.func(args) == 0
    assert json.loads(capsys.readouterr().out)["layout"] == "opencv-stereo"
    assert_same(load_any_calibration(out), calib)
