"""Calibration boards: parsing, printed textures, sub-pixel detection under a known warp and in the Mitsuba rig."""

import cv2
import numpy as np
import pytest

from facescan.calibration.boards import (BoardNotFoundError, board_origin_mm, detect_board, neighbour_pairs, parse_board,
                                render_board)
from facescan.errors import FacescanError


def test_board_text_round_trips_and_bad_text_is_explained():
    for text in ("chessboard:9x7:75", "charuco:7x9:30:18:DICT_4X4_50"):
        assert parse_board(text).to_text() == text
    assert parse_board("charuco:5x7:20:15").dictionary == "DICT_5X5_100"
    for bad, match in (("chess:9x7:75", "chessboard:ROWSxCOLS"), ("chessboard:1x7:75", "at least"),
                       ("charuco:7x9:30:35", "marker size"), ("charuco:7x9:30:18:DICT_NOPE", "dictionary")):
        with pytest.raises(FacescanError, match=match):
            parse_board(bad)


def warped_view(board, H, size=(800, 600), px_per_mm=4.0, blur=1.0):
    """The printed board seen through homography H (texture px -> image px), slightly blurred, 16-bit."""
    texture = render_board(board, px_per_mm=px_per_mm, margin_mm=10.0)
    # Map pixel centres exactly: texture pixel centre (i, j) sits at board mm ((i + 0.5) / s, ...).
    img = cv2.warpPerspective(texture.astype(np.float32) / 255.0, H, size, flags=cv2.INTER_LINEAR,
                              borderValue=1.0)
    img = cv2.GaussianBlur(img, (0, 0), blur)
    return (0.1 + 0.75 * img) * 65535.0


def expected_points(board, detection, H, px_per_mm=4.0):
    ox, oy = board_origin_mm(board, margin_mm=10.0)
    tex = (detection.object_points[:, :2] + [ox, oy]) * px_per_mm - 0.5   # texture pixel-centre coordinates
    p = np.c_[tex, np.ones(len(tex))] @ H.T
    return p[:, :2] / p[:, 2:]


H_VIEW = np.array([[0.92, 0.12, 60.0], [-0.08, 0.95, 50.0], [1.5e-4, 1.0e-4, 1.0]])


@pytest.mark.parametrize("text", ["chessboard:6x8:20", "charuco:7x9:20:14:DICT_4X4_50"])
def test_corners_are_found_to_a_tenth_of_a_pixel_under_a_known_warp(text):
    board = parse_board(text)
    image = warped_view(board, H_VIEW).astype(np.uint16)
    detection = detect_board(image, board)
    assert detection.n == board.n_corners
    truth = expected_points(board, detection, H_VIEW)
    if board.kind == "chessboard":
        # A chessboard's corner order is only defined up to the board's symmetry: match by position.
        nearest = np.linalg.norm(detection.image_points[:, None] - truth[None], axis=2).argmin(1)
        assert len(set(nearest.tolist())) == detection.n
        truth = truth[nearest]
    error = np.linalg.norm(detection.image_points - truth, axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 0.1, error.max()
    # Neighbour pairs are one square apart on the board, every row and column step.
    r, c = detection.grid
    assert len(neighbour_pairs(detection, board.square_mm)) == r * (c - 1) + c * (r - 1)


def test_partial_charuco_view_keeps_corner_identities():
    board = parse_board("charuco:7x9:20:14:DICT_4X4_50")
    image = warped_view(board, H_VIEW)
    image[:, 420:] = 0.1 * 65535.0   # the right half of the board out of view
    detection = detect_board(image.astype(np.uint16), board)
    assert 8 <= detection.n < board.n_corners
    error = np.linalg.norm(detection.image_points - expected_points(board, detection, H_VIEW), axis=1)
    assert error.max() < 0.5


def test_no_board_is_a_clear_error():
    board = parse_board("chessboard:9x7:75")
    rng = np.random.default_rng(1)
    with pytest.raises(BoardNotFoundError, match="no 9x7 chessboard"):
        detect_board((rng.random((300, 400)) * 255).astype(np.uint8), board)
    with pytest.raises(BoardNotFoundError, match="blank"):
        detect_board(np.full((300, 400), 1000, np.uint16), board)
    with pytest.raises(BoardNotFoundError, match="ChArUco"):
        detect_board(np.full((300, 400), 128, np.uint8), parse_board("charuco:7x9:20:14:DICT_4X4_50"))


def test_real_board_is_found_in_either_order(data_dir):
    image = cv2.imread(str(data_dir / "procam-graycode" / "capture_0" / "graycode_40.png"), cv2.IMREAD_UNCHANGED)
    detection = detect_board(image, parse_board("chessboard:7x9:75"))
    assert detection.n == 63 and sorted(detection.grid) == [7, 9]
    assert (np.abs(np.diff(detection.image_points.reshape(*detection.grid, 2), axis=1)).max() < 100)


def test_board_printed_on_the_simulated_rig_is_detected_where_it_projects():
    from facescan.sim.calibration_target import BoardPose, DEFAULT_BOARD, _rotation, board_mesh, board_texture
    from facescan.sim.camera_model import CameraModel
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig

    board = parse_board(DEFAULT_BOARD)
    rig = SimulatedRig(RigGeometry(), spp=16)
    R = _rotation(25.0, -15.0, 5.0)
    width, height = board.size_mm
    centre = np.array([width / 2, height / 2, 0.0])
    pose = BoardPose(R, np.array([0.0, 0.0, 690.0]) - R @ centre)
    surface, uv = board_mesh(board, pose)
    rig.set_mesh(surface, texture=board_texture(board), uv=uv)
    white = rig.capture(np.ones((768, 1024), np.float32), camera=CameraModel(exposure=0.8), seed=3)[0]
    detection = detect_board(white, board)
    assert detection.n >= 0.9 * board.n_corners
    K = rig.calibration.camera_matrix
    p = (detection.object_points @ pose.R.T + pose.t) @ K.T
    error = np.linalg.norm(detection.image_points - p[:, :2] / p[:, 2:], axis=1)
    # 0.020 px measured; cornerSubPix on the unsmoothed, unflattened image gives 0.057 px here (a bias of
    # about +-0.07 px alternating with the checker parity on some views, enough to move the principal point).
    assert np.sqrt(np.mean(error ** 2)) < 0.035, error


def test_uneven_light_is_flattened_to_the_printed_contrast():
    from facescan.calibration.boards import flatten_illumination

    yy, xx = np.mgrid[0:240, 0:320].astype(np.float32)
    printed = np.where(((xx // 40) + (yy // 40)) % 2 == 0, 0.06, 0.85).astype(np.float32)
    light = 0.5 + 0.004 * xx + 0.002 * yy          # a 2.5x brightness slope across the board
    flat = flatten_illumination(printed * light, 40.0)
    white = printed > 0.5
    inner = np.zeros_like(white)
    inner[40:-40, 40:-40] = True  # a square in from the image border, where corners are
    # White paper comes out near 1 everywhere (it spans 0.5-0.99 of its brightest before), so a corner
    # window sees no brightness slope.
    assert np.percentile(flat[white & inner], 1) > 0.98 and np.percentile(flat[white & inner], 99) < 1.05


@pytest.mark.parametrize("text", ["circles:7x9:20", "circles:6x6:15:6", "acircles:11x4:20"])
def test_circle_grid_rendered_in_perspective_is_found_at_its_centres(text):
    import cv2

    from facescan.calibration.boards import board_origin_mm, detect_board, parse_board, render_board

    board = parse_board(text)
    assert parse_board(board.to_text()) == board
    px_per_mm, margin = 4.0, 10.0
    printed = render_board(board, px_per_mm=px_per_mm, margin_mm=margin)
    h, w = printed.shape
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]])
    seen = np.float32([[40, 30], [0.8 * w + 60, 10], [0.85 * w + 40, 0.9 * h + 50], [20, 0.8 * h + 40]])
    H = cv2.getPerspectiveTransform(corners, seen)
    view = cv2.warpPerspective(printed, H, (int(1.1 * w) + 100, int(1.1 * h) + 100), flags=cv2.INTER_AREA,
                               borderValue=255)
    found = detect_board(view, board)
    assert found.n == board.n_corners
    origin = np.array(board_origin_mm(board, margin_mm=margin))
    texels = (found.object_points[:, :2] + origin) * px_per_mm - 0.5        # texel centres at integers
    truth = cv2.perspectiveTransform(texels.reshape(-1, 1, 2), H).reshape(-1, 2)
    # A projected circle's centroid is off its projected centre by a little under perspective.
    assert np.abs(found.image_points - truth).max() < 0.2


def test_circle_grid_not_in_view_is_refused_clearly():
    from facescan.calibration.boards import BoardNotFoundError, detect_board, parse_board

    with pytest.raises(BoardNotFoundError, match="asymmetric circle grid"):
        detect_board(np.full((200, 300), 200, np.uint8) + np.eye(200, 300, dtype=np.uint8), parse_board("acircles:11x4:20"))


def test_circle_diameter_must_leave_the_circles_apart():
    from facescan.calibration.boards import parse_board

    with pytest.raises(FacescanError, match="circle diameter"):
        parse_board("circles:7x9:20:25")
