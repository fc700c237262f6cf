"""Capture directories: atomic write/read round trip and a clear error for each broken capture."""

import json
import shutil

import cv2
import numpy as np
import pytest

from facescan.acquisition.capture import (CAPTURE_JSON, example_calibration, read_capture, simulate_capture,
                                 write_capture)
from facescan.acquisition.patterns import default_spec, generate_patterns, opencv_graycode_spec
from facescan.calibration.model import save_calibration
from facescan.errors import FacescanError

SPEC = default_spec(1024, 768, stripe=8, phase_steps=4)


@pytest.fixture(scope="module")
def small_capture():
    calib = example_calibration((160, 120))
    return simulate_capture(calib, SPEC, sphere=((0.0, 0.0, 600.0), 80.0), supersample=1, rng=0)


@pytest.fixture()
def capture_dir(tmp_path, small_capture):
    return write_capture(tmp_path / "cap", small_capture.frames, SPEC, calibration=small_capture.calibration,
                         ground_truth=small_capture.ground_truth, meta={"subject": "sphere"})


def test_round_trip(capture_dir, small_capture):
    cap = read_capture(capture_dir)
    assert cap.spec == SPEC and cap.meta == {"subject": "sphere"}
    assert cap.frames.dtype == np.float32 and cap.frames.shape == small_capture.frames.shape
    np.testing.assert_allclose(cap.frames, small_capture.frames, atol=0.6 / 65535)
    np.testing.assert_allclose(cap.calibration.camera_matrix, small_capture.calibration.camera_matrix)
    np.testing.assert_array_equal(cap.ground_truth["mask"], small_capture.ground_truth["mask"])
    img = cv2.imread(str(capture_dir / "frame_000.png"), cv2.IMREAD_UNCHANGED)
    assert img.dtype == np.uint16
    assert not [p for p in capture_dir.parent.iterdir() if "partial" in p.name]


def test_write_refuses_to_overwrite(capture_dir, small_capture):
    with pytest.raises(FacescanError, match="not empty"):
        write_capture(capture_dir, small_capture.frames, SPEC)
    assert (capture_dir / "frame_000.png").is_file()


def test_missing_frame(capture_dir):
    (capture_dir / "frame_005.png").unlink()
    with pytest.raises(FacescanError, match="frame_005.png is missing"):
        read_capture(capture_dir)


def test_out_of_order_frames(capture_dir):
    a, b = capture_dir / "frame_002.png", capture_dir / "frame_004.png"
    tmp = capture_dir / "swap.png"
    a.rename(tmp), b.rename(a), tmp.rename(b)
    with pytest.raises(FacescanError, match="not complementary"):
        read_capture(capture_dir)


def test_white_and_black_swapped(capture_dir):
    a, b = capture_dir / f"frame_{SPEC.white_index:03d}.png", capture_dir / f"frame_{SPEC.black_index:03d}.png"
    tmp = capture_dir / "swap.png"
    a.rename(tmp), b.rename(a), tmp.rename(b)
    with pytest.raises(FacescanError, match="not brighter than the black"):
        read_capture(capture_dir)


def test_frame_of_wrong_size(capture_dir):
    img = cv2.imread(str(capture_dir / "frame_007.png"), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(capture_dir / "frame_007.png"), img[:-2])
    with pytest.raises(FacescanError, match="different sizes"):
        read_capture(capture_dir)


def test_saturated_capture(tmp_path, small_capture):
    frames = np.clip(small_capture.frames * 20.0, 0, 1)
    write_capture(tmp_path / "c", frames, SPEC)
    with pytest.raises(FacescanError, match="saturated"):
        read_capture(tmp_path / "c")


def test_black_capture(tmp_path, small_capture):
    write_capture(tmp_path / "c", small_capture.frames * 0.005, SPEC)
    with pytest.raises(FacescanError, match="capture is black"):
        read_capture(tmp_path / "c")


def test_spec_that_does_not_match_the_frames(capture_dir):
    doc = json.loads((capture_dir / CAPTURE_JSON).read_text())
    doc["patterns"] = opencv_graycode_spec(1024, 768).to_dict()
    (capture_dir / CAPTURE_JSON).write_text(json.dumps(doc))
    with pytest.raises(FacescanError, match="does not match the frames"):
        read_capture(capture_dir)


def test_calibration_of_another_resolution(capture_dir):
    save_calibration(example_calibration((320, 240)), capture_dir / "calibration.yaml")
    with pytest.raises(FacescanError, match="320x240 camera"):
        read_capture(capture_dir)


def test_folder_without_index_needs_patterns(capture_dir):
    (capture_dir / CAPTURE_JSON).unlink()
    with pytest.raises(FacescanError, match="--patterns opencv-graycode"):
        read_capture(capture_dir)


def test_opencv_folder(tmp_path):
    """A folder laid out like procam-graycode: graycode_00.png.., 8-bit, no spec file."""
    spec = opencv_graycode_spec(64, 48)
    frames = 0.1 + 0.7 * generate_patterns(spec)
    folder = tmp_path / "ocv"
    folder.mkdir()
    for k, f in enumerate(frames):
        cv2.imwrite(str(folder / f"graycode_{k:02d}.png"), np.rint(f * 255).astype(np.uint8))
    cap = read_capture(folder, patterns="opencv-graycode:64x48")
    assert cap.spec == spec and cap.frames.shape == (spec.n_frames, 48, 64)
    np.testing.assert_allclose(cap.frames, frames, atol=0.5 / 255 + 1e-6)
    (folder / "graycode_13.png").unlink()
    with pytest.raises(FacescanError, match="25 PNG frames but pattern set opencv-graycode:64x48 has 26"):
        read_capture(folder, patterns="opencv-graycode:64x48")
    shutil.rmtree(folder)
