"""The simulated calibration target: per-view exposure, and corners found where the true pose puts them."""

import numpy as np
import pytest

from facescan.calibration.boards import detect_board, parse_board
from facescan.sim.calibration_target import (DEFAULT_BOARD, WHITE_LEVEL, board_mesh, board_texture, exposed_for_white,
                                    target_poses)
from facescan.sim.camera_model import CameraModel
from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig

BOARD = parse_board(DEFAULT_BOARD)


@pytest.fixture(scope="module")
def rig():
    return SimulatedRig(RigGeometry(), spp=16)


def _place(rig, index):
    pose = target_poses(BOARD, index + 1, distance_mm=rig.geometry.convergence_mm, seed=0)[index]
    surface, uv = board_mesh(BOARD, pose)
    rig.set_mesh(surface, texture=board_texture(BOARD), uv=uv)
    return pose


def test_exposure_is_lowered_until_the_white_paper_no_longer_clips(rig):
    _place(rig, 5)  # the closest standard view (500-680 mm), facing the projector
    bright = CameraModel(exposure=2.0)
    camera = exposed_for_white(rig, bright, ambient=0.03, seed=1)
    assert camera.exposure < bright.exposure
    white = rig.capture(np.ones((768, 1024), np.float32), camera=camera, ambient=0.03, seed=1)[0]
    assert np.count_nonzero(white >= 0.999) == 0
    assert 0.8 * WHITE_LEVEL < np.percentile(white[white > 0.1], 99.9) < WHITE_LEVEL + 0.03
    # A camera already dark enough is left alone.
    dim = CameraModel(exposure=0.2)
    assert exposed_for_white(rig, dim, ambient=0.03, seed=1) is dim


@pytest.mark.parametrize("index", [7, 8])
def test_corners_of_a_steeply_tilted_board_land_on_the_true_corners(rig, index):
    # Views 7 and 8 are tilted 35 degrees on both axes near the image's edge: a single refinement window
    # sized for the whole board reaches into markers there and missed corners by up to 1 px; per-corner
    # windows on the marker-cleared image measure 0.02 px RMS, 0.05 px at worst.
    pose = _place(rig, index)
    camera = exposed_for_white(rig, CameraModel(exposure=0.8), ambient=0.03, seed=index)
    white = rig.capture(np.ones((768, 1024), np.float32), camera=camera, ambient=0.03, seed=index)[0]
    detection = detect_board(white, BOARD)
    assert detection.n >= 0.9 * BOARD.n_corners
    K = rig.calibration.camera_matrix
    p = (detection.object_points @ pose.R.T + pose.t) @ K.T
    error = np.linalg.norm(detection.image_points - p[:, :2] / p[:, 2:], axis=1)
    assert np.sqrt(np.mean(error ** 2)) < 0.04 and error.max() < 0.12, error
