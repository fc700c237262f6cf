"""The OpenCV camera backend on recordings written through OpenCV itself: image sequences and a lossless video."""

import cv2
import numpy as np
import pytest

from facescan.acquisition.cameras import OpenCVCamera, as_intensity, read_xwd
from facescan.acquisition.capture import example_calibration, simulate_capture
from facescan.acquisition.decoding import decode
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.serial_rig import RigError
from facescan.errors import FacescanError

CAMERA = (160, 120)


@pytest.fixture(scope="module")
def recorded():
    """A coded-light capture of a plane and a sphere (the analytic scene), frames in [0, 1]."""
    calibration = example_calibration(CAMERA)
    return simulate_capture(calibration, default_spec(1024, 768), sphere=((0.0, 0.0, 600.0), 60.0), rng=3)


def write_sequence(folder, frames, dtype=np.uint16):
    """frames (K, H, W) in [0, 1] as folder/%04d.png at the dtype's full scale; returns the pattern and the stored frames."""
    folder.mkdir()
    full = np.iinfo(dtype).max
    stored = np.rint(frames * full).astype(dtype)
    for k, frame in enumerate(stored):
        assert cv2.imwrite(str(folder / f"{k:04d}.png"), frame)
    return str(folder / "%04d.png"), stored.astype(np.float32) / full


def read_all(camera, n):
    return np.stack([camera.read(k) for k in range(n)])


def test_a_16_bit_image_sequence_reads_back_exactly_and_decodes_the_same(recorded, tmp_path):
    pattern, stored = write_sequence(tmp_path / "frames", recorded.frames)
    camera = OpenCVCamera(pattern)
    try:
        frames = read_all(camera, len(stored))
        with pytest.raises(RigError, match="gave no image for exposure 38: the recording has no more frames"):
            camera.read(len(stored))
    finally:
        camera.close()
    assert np.array_equal(frames, stored)
    direct, replayed = decode(stored, recorded.spec), decode(frames, recorded.spec)
    assert replayed.valid.mean() > 0.5
    assert np.array_equal(direct.valid, replayed.valid)
    assert np.array_equal(direct.proj_x[direct.valid], replayed.proj_x[replayed.valid])


def test_an_8_bit_colour_sequence_is_turned_grey(recorded, tmp_path):
    folder = tmp_path / "colour"
    folder.mkdir()
    grey = np.rint(recorded.frames[:4] * 255).astype(np.uint8)
    for k, frame in enumerate(grey):
        cv2.imwrite(str(folder / f"{k + 1:03d}.png"), cv2.merge([frame, frame, frame]))  # numbering from 1
    camera = OpenCVCamera(str(folder / "%03d.png"))
    try:
        assert np.array_equal(read_all(camera, 4), grey.astype(np.float32) / 255)
    finally:
        camera.close()


def test_a_lossless_video_reads_back_exactly(recorded, tmp_path):
    path = tmp_path / "scan.avi"
    stored = np.rint(recorded.frames * 255).astype(np.uint8)
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"FFV1"), 10, CAMERA, isColor=False)
    assert writer.isOpened(), "OpenCV cannot write FFV1 video"
    for frame in stored:
        writer.write(frame)
    writer.release()
    camera = OpenCVCamera(str(path))
    try:
        assert np.array_equal(read_all(camera, len(stored)), stored.astype(np.float32) / 255)
    finally:
        camera.close()


def test_controls_a_recording_lacks_are_reported_as_refused(recorded, tmp_path):
    pattern, _ = write_sequence(tmp_path / "frames", recorded.frames[:2])
    camera = OpenCVCamera(pattern, exposure=50, gain=2, gamma=100)
    try:
        assert set(camera.refused) == {"auto_exposure", "exposure", "gain", "gamma"}
        assert camera.settings["gain"]["requested"] == 2.0 and not camera.settings["gain"]["accepted"]
        with pytest.raises(RigError, match="refused .*exposure 50 .*gain 2 .*gamma 100"):
            camera.require_settings()
        assert camera.read(0).shape == CAMERA[::-1]  # a refused control does not stop the camera
    finally:
        camera.close()
    plain = OpenCVCamera(pattern)
    try:
        assert plain.refused == [] and plain.settings == {}
        plain.require_settings()
    finally:
        plain.close()


def test_missing_sources_are_clear_errors(tmp_path):
    with pytest.raises(RigError, match="no such file"):
        OpenCVCamera(str(tmp_path / "scan.avi"))
    with pytest.raises(RigError, match="could not be opened"):
        OpenCVCamera(str(tmp_path / "none_%04d.png"))
    with pytest.raises(RigError, match="could not be opened"):
        OpenCVCamera("/dev/facescan-no-camera")


def test_intensity_conversion_scales_by_full_scale():
    assert as_intensity(np.array([[0, 65535]], np.uint16)).tolist() == [[0.0, 1.0]]
    assert as_intensity(np.array([[[0], [255]]], np.uint8)).tolist() == [[0.0, 1.0]]
    bgra = np.zeros((1, 1, 4), np.uint8)
    bgra[..., :3] = 51
    assert as_intensity(bgra).tolist() == [[np.float32(51 / 255)]]


def test_xwd_reader_refuses_other_files(tmp_path):
    with pytest.raises(FacescanError, match="not an X window dump"):
        read_xwd(b"P5 1 1 255\n\x00")
    header = np.zeros(25, ">u4")
    header[:3] = (100, 7, 1)  # an XYPixmap
    with pytest.raises(FacescanError, match="unsupported X window dump"):
        read_xwd(header.tobytes())
