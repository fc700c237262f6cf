"""Regression tests of facescan.recognition.landmarks for defects measured on db30: each failed on an earlier version.

- a closed mouth whose lip groove lost its steep pixels (grazing-angle
  dropout of the virtual scanner) was read as an opening: short slit, short lip cut;
- the nose tip moved sideways with head yaw (it was the camera's nearest point);
- the sellion sat ~5 mm below the model's.
"""

import numpy as np
import pytest

from facescan.geometry.heightmap import view_frame
from facescan.recognition.clean import clean
from facescan.recognition.landmarks import face_frame, find_landmarks
from facescan.sim.range_scanner import ScannerConfig, make_pose


@pytest.fixture(scope="module")
def h9_scan(face_model):
    """Virtual scan of plan_subjects(5, 0, 0)[3] neutral (the regression case: groove dropout, lip cut 13 vs 30 vertices)."""
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import CAVITY_REGIONS, SPECULAR_REGIONS, ground_truth_landmarks, plan_subjects
    from facescan.sim.range_scanner import random_pose, scan_face

    plan = plan_subjects(5, 0, 0)[3]
    vertices = face_model.shape(plan.subject.identity, {})
    config = ScannerConfig()
    pose = random_pose(np.random.default_rng([0, 3, 0, 0x5CA]), config=config)
    grid = scan_face(vertices, face_model.triangles, subject_albedo(face_model, plan.subject.seed),
                     rng=np.random.default_rng([0, 3, 0, 0x5CA]), config=config, pose=pose, defects=True,
                     no_return=face_model.region_mask(*CAVITY_REGIONS),
                     specular=face_model.region_mask(*SPECULAR_REGIONS))
    truth = {k: np.asarray(v) for k, v in ground_truth_landmarks(face_model, vertices, pose).items()}
    cleaned = clean(grid.to_surface())
    return cleaned, find_landmarks(cleaned), truth


def test_groove_dropout_is_not_an_opening_and_the_slit_spans_the_mouth(h9_scan):
    cleaned, lm, truth = h9_scan
    assert not lm.mouth_open
    width = np.linalg.norm(truth["mouth_left"] - truth["mouth_right"])
    corners = lm.positions["mouth_corners"]
    # Old code: the slit was traced from the dropout hole and stopped after ~20 mm of a ~50 mm mouth.
    assert np.linalg.norm(corners[1] - corners[0]) > 0.8 * width
    true = np.stack([truth["mouth_right"], truth["mouth_left"]])
    assert np.linalg.norm(corners - true, axis=1).max() < 8.0


def test_groove_dropout_gives_a_full_width_lip_cut(h9_scan):
    from facescan.recognition.mask import crop_face

    cleaned, lm, truth = h9_scan
    crop = crop_face(cleaned, lm, n_points=1000)
    width = np.linalg.norm(truth["mouth_left"] - truth["mouth_right"])
    cut = crop.surface.vertices[crop.lip_cut]
    lateral = cut @ lm.frame[0]
    assert np.ptp(lateral) > 0.8 * width      # old: 13 vertices over ~20 mm


def test_small_hole_in_a_closed_mouth_is_not_open(prepared):
    cleaned, lm, truth, _ = prepared(expression="neutral")
    # Punch a 14 x 5 mm hole on the lip line at the middle of the mouth (what grazing dropout does).
    middle = 0.5 * (truth["mouth_left"] + truth["mouth_right"])
    d = cleaned.vertices - middle
    hole = (np.abs(d[:, 0]) < 7.0) & (np.abs(d[:, 1]) < 2.5)
    holed = cleaned.submesh(~hole)
    found = find_landmarks(holed)
    assert not found.mouth_open
    span = np.linalg.norm(found.positions["mouth_corners"][1] - found.positions["mouth_corners"][0])
    assert span > 0.8 * np.linalg.norm(truth["mouth_left"] - truth["mouth_right"])


def _model_error(prepared, yaw, name):
    _, lm, truth, _ = prepared(expression="neutral", pose=(yaw, 0.0, 0.0))
    pose = make_pose(yaw, 0.0, 0.0, config=ScannerConfig())
    return (lm.positions[name] - truth[name]) @ pose.R      # camera -> model axes (+x lateral, +y up)


def test_nose_tip_does_not_follow_head_yaw(prepared):
    left, right = _model_error(prepared, -10.0, "nose_tip"), _model_error(prepared, 10.0, "nose_tip")
    # Camera frame (old code): the lateral error changes by ~4.5 mm between the two yaws; face frame ~2 mm.
    assert abs(left[0] - right[0]) < 3.0


def test_face_frame_turns_with_the_head(prepared):
    cleaned, _, _, _ = prepared(expression="neutral", pose=(10.0, 0.0, 0.0))
    frame = face_frame(cleaned)
    pose = make_pose(10.0, 0.0, 0.0, config=ScannerConfig())
    head_out = pose.R @ np.array([0.0, 0.0, 1.0])              # the model's out axis in the camera frame
    view_angle = np.degrees(np.arccos(view_frame(cleaned)[2] @ head_out))
    frame_angle = np.degrees(np.arccos(np.clip(frame[2] @ head_out, -1, 1)))
    assert view_angle > 9.0 and frame_angle < 0.6 * view_angle
    assert np.allclose(frame @ frame.T, np.eye(3), atol=1e-9) and np.linalg.det(frame) > 0


@pytest.mark.parametrize("expression,pose", [("neutral", (0.0, 0.0, 0.0)), ("smile", (-4.0, 2.0, -3.0)),
                                             ("open", (4.0, -3.0, 3.0))])
def test_sellion_near_the_model_sellion(prepared, expression, pose):
    _, lm, truth, _ = prepared(expression=expression, pose=pose)
    # Old code: ~5 mm low on every scan (the first point of the bridge within 1 mm of its deepest).
    assert np.linalg.norm(lm.positions["sellion"] - truth["sellion"]) < 3.5
