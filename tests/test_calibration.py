"""Rig calibration: the real procam photographs end to end through the CLI, and every bad-input case."""

import contextlib
import io
import json

import cv2
import numpy as np
import pytest

from facescan.calibration.boards import parse_board
from facescan.acquisition.rig_calibration import observe_capture, run_calibration
from facescan.calibration.calibrate import ViewObservation, calibrate_rig
from facescan.calibration.model import load_calibration, save_calibration
from facescan.calibration.projector import ProjectorCorners
from facescan.station.cli import main
from facescan.errors import FacescanError

PATTERNS = "opencv-graycode:1024x768"
BOARD = "chessboard:9x7:75"


@pytest.fixture(scope="module")
def procam(data_dir):
    return data_dir / "procam-graycode"


@pytest.fixture(scope="module")
def real_run(procam, tmp_path_factory):
    """`facescan calibrate` on the three real poses, once: (JSON summary, output folder)."""
    out = tmp_path_factory.mktemp("real_calibration")
    argv = ["calibrate", *(str(procam / f"capture_{k}") for k in range(3)), "--board", BOARD, "--projector",
            "1024x768", "--patterns", PATTERNS, "--out", str(out / "calib.yaml"), "--plots", str(out), "--json"]
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(argv)
    assert code == 0
    return json.loads(stdout.getvalue()), out


def test_real_photographs_meet_the_reprojection_thresholds(real_run):
    summary, _ = real_run
    for key in ("camera_rms_px", "projector_rms_px", "stereo_rms_px", "views_used", "views_rejected"):
        assert key in summary
    assert summary["views_used"] == 3 and summary["views_rejected"] == 0
    assert summary["camera_rms_px"] <= 0.40
    assert summary["projector_rms_px"] <= 0.40
    assert summary["stereo_rms_px"] <= 0.45
    # Outlier rejection may drop a few corners (the printed sheet lifts at one edge), not the board.
    assert summary["corners_used"] >= 0.8 * 3 * 63
    # The camera: about 3450 px focal length (reference 3452 from five poses).
    assert 3350 < summary["camera_fx_px"] < 3550


def test_real_board_triangulates_to_its_true_size_and_shape_in_every_pose(real_run):
    summary, _ = real_run
    assert len(summary["board_geometry"]) == 3
    for pose in summary["board_geometry"]:
        assert abs(pose["spacing_error_pct"]) <= 0.3, pose
        assert pose["planarity_rms_mm"] <= 0.5, pose
        assert 3000 < pose["distance_mm"] < 3800, pose   # reference: 3.2-3.6 thousand units


def test_real_calibration_file_is_plain_opencv_yaml(real_run):
    summary, out = real_run
    calib = load_calibration(out / "calib.yaml")
    assert calib.camera_size == (1280, 1024) and calib.projector_size == (1024, 768)
    assert calib.meta["views_used"] == 3
    assert abs(calib.meta["stereo_rms_px"] - summary["stereo_rms_px"]) < 1e-3
    fs = cv2.FileStorage(str(out / "calib.yaml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(fs.getNode("camera_matrix").mat(), calib.camera_matrix)
    assert fs.getNode("units").string() == "mm"
    fs.release()
    picture = cv2.imread(str(out / "residuals.png"))
    assert picture is not None and picture.shape[0] > 300
    assert json.loads((out / "calibration_summary.json").read_text())["views_used"] == 3


def test_projector_size_that_does_not_match_the_codes_is_refused(procam):
    with pytest.raises(FacescanError, match="--projector is 800x600"):
        observe_capture(procam / "capture_1", parse_board(BOARD), patterns=PATTERNS, projector_size=(800, 600))
    # A pattern set claiming fewer projector rows than were projected: the codes run past its edge.
    with pytest.raises(FacescanError, match="outside 1024x600"):
        observe_capture(procam / "capture_1", parse_board(BOARD), patterns="opencv-graycode:1024x600")


def _plane_captures(root, n, camera_size=(192, 144)):
    """Captures of a bare wall (no board) from H6's analytic test double, written as capture directories."""
    from facescan.acquisition.capture import example_calibration, simulate_capture, write_capture
    from facescan.acquisition.patterns import default_spec

    dirs = []
    for k in range(n):
        cap = simulate_capture(example_calibration(camera_size), default_spec(1024, 768), supersample=1, rng=k)
        dirs.append(write_capture(root / f"wall_{k}", cap.frames, cap.spec))
    return dirs


def test_no_board_in_any_view_is_a_clear_error_and_keeps_the_old_file(tmp_path, capsys):
    dirs = _plane_captures(tmp_path, 3)
    out = tmp_path / "calib.yaml"
    out.write_text("previous calibration\n")
    code = main(["calibrate", *map(str, dirs), "--board", "chessboard:6x8:20", "--projector", "1024x768",
                 "--out", str(out)])
    assert code == 2
    message = capsys.readouterr().err
    assert "too few usable board views: 0" in message and "wall_0: board not found" in message
    assert out.read_text() == "previous calibration\n"


def test_too_few_views_is_a_clear_error():
    views = [_synthetic_observation("a", (640, 480)), _synthetic_observation("b", (640, 480))]
    with pytest.raises(FacescanError, match="too few usable board views: 2 \\(need at least 3\\)"):
        calibrate_rig(views)
    with pytest.raises(FacescanError, match="too few usable board views: 0"):
        run_calibration([], parse_board(BOARD))


def _synthetic_observation(name, camera_size, projector_size=(1024, 768)):
    from facescan.calibration.boards import BoardDetection, chessboard_object_points

    obj = chessboard_object_points((4, 3), 20.0)
    pts = obj[:, :2] * 2.0 + 50.0
    det = BoardDetection(pts, obj, np.arange(len(obj)), (3, 4), camera_size)
    corners = ProjectorCorners(pts.copy(), np.ones(len(obj), bool), np.full(len(obj), 100), np.zeros(len(obj)),
                               [""] * len(obj))
    return ViewObservation(name, det, corners, camera_size, projector_size)


def test_views_of_different_sizes_are_refused():
    views = [_synthetic_observation("a", (640, 480)), _synthetic_observation("b", (640, 480)),
             _synthetic_observation("c", (1280, 960))]
    with pytest.raises(FacescanError, match="different camera image sizes.*c 1280x960"):
        calibrate_rig(views)
    views[2] = _synthetic_observation("c", (640, 480), projector_size=(800, 600))
    with pytest.raises(FacescanError, match="different projector sizes"):
        calibrate_rig(views)


def test_truncated_or_foreign_calibration_files_are_refused(tmp_path):
    from facescan.acquisition.capture import example_calibration

    good = save_calibration(example_calibration(), tmp_path / "good.yaml")
    text = good.read_text()
    truncated = tmp_path / "truncated.yaml"
    truncated.write_text(text[: len(text) // 2])
    with pytest.raises(FacescanError, match="truncated|lacks"):
        load_calibration(truncated)
    newer = tmp_path / "newer.yaml"
    newer.write_text(text.replace("format_version: 1", "format_version: 2"))
    with pytest.raises(FacescanError, match="format version 2"):
        load_calibration(newer)
    foreign = tmp_path / "foreign.yaml"
    foreign.write_text(text.replace("facescan-rig-calibration", "some-other-tool"))
    with pytest.raises(FacescanError, match="not a facescan rig calibration"):
        load_calibration(foreign)


def test_bad_command_line_values_are_explained(tmp_path):
    from facescan.station.commands.calibrate import parse_size

    with pytest.raises(FacescanError, match="WIDTHxHEIGHT"):
        parse_size("1024by768")
    with pytest.raises(FacescanError, match="unknown distortion model"):
        run_calibration([tmp_path], parse_board(BOARD), camera_model="k9")


@pytest.mark.parametrize("tangential", [0.0, 2e-3])
def test_auto_model_keeps_tangential_terms_only_when_the_corners_ask_for_them(tangential):
    from facescan.calibration.calibrate import choose_model

    rng = np.random.default_rng(7)
    K = np.array([[960.0, 0, 319.5], [0, 960.0, 239.5], [0, 0, 1]])
    dist = np.array([-0.05, 0.1, tangential, -tangential, 0.0])
    grid = np.mgrid[0:8, 0:6].T.reshape(-1, 2) * 30.0
    obj = np.hstack([grid - grid.mean(axis=0), np.zeros((len(grid), 1))])
    objects, images = [], []
    for v in range(8):
        rvec = rng.normal(0, 0.4, 3)
        tvec = np.array([rng.normal(0, 40), rng.normal(0, 30), rng.uniform(550, 800)])
        p, _ = cv2.projectPoints(obj, rvec, tvec, K, dist)
        objects.append(obj)
        images.append(p.reshape(-1, 2) + rng.normal(0, 0.02, (len(obj), 2)))
    name, scores = choose_model(objects, images, (640, 480))
    # 2e-3 decentering moves edge corners by ~0.5 px: worth two terms; without it they only fit the noise.
    assert name == ("k1k2p" if tangential else "k1k2"), scores
    assert set(scores) == {"k1k2", "k1k2p"}
