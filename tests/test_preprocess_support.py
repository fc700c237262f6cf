"""Test support for the preprocessing tests: scans of model faces through H1's virtual range scanner.

`model_scan` shapes an ICT face (identity + expression), scans it with
`facescan.sim.range_scanner.scan_face` (camera frame, head pose, depth noise, spikes,
holes, no return from the mouth cavity) and gives the surface with its
ground-truth landmarks from `facescan.sim.dataset.ground_truth_landmarks`. The single
test here checks that the support itself gives what the other tests assume.
"""

from __future__ import annotations

import numpy as np

from facescan.geometry.surface import Surface
from facescan.sim.albedo import subject_albedo
from facescan.sim.dataset import CAVITY_REGIONS, SPECULAR_REGIONS, ground_truth_landmarks
from facescan.sim.range_scanner import ScannerConfig, make_pose, scan_face

EXPRESSIONS = {
    "neutral": {},
    "open": {"jawOpen": 0.7},
    "smile": {"mouthSmile_L": 0.8, "mouthSmile_R": 0.8},
    "open_smile": {"jawOpen": 0.45, "mouthSmile_L": 0.6, "mouthSmile_R": 0.6},
}


def model_scan(model, *, seed=0, expression="neutral", pose=(0.0, 0.0, 0.0), defects=True, scan_seed=1):
    """(Surface, ground-truth landmarks dict (mm, scan frame), camera-frame model vertices (V, 3)).

    `pose` is (yaw, pitch, roll) in degrees; `expression` a key of EXPRESSIONS or a weights dict.
    """
    identity = np.random.default_rng(seed).normal(0.0, 1.0, 40)
    weights = EXPRESSIONS[expression] if isinstance(expression, str) else expression
    vertices = model.shape(identity, weights)
    config = ScannerConfig()
    pose_obj = make_pose(*pose, config=config)
    grid = scan_face(vertices, model.triangles, subject_albedo(model, seed), rng=np.random.default_rng(scan_seed),
                     config=config, pose=pose_obj, no_return=model.region_mask(*CAVITY_REGIONS),
                     specular=model.region_mask(*SPECULAR_REGIONS), defects=defects)
    truth = {k: np.asarray(v) for k, v in ground_truth_landmarks(model, vertices, pose_obj).items()}
    return grid.to_surface(), truth, pose_obj.apply(vertices)


def test_model_scan_sees_the_face(face_model):
    surface, truth, cam = model_scan(face_model, defects=False)
    assert isinstance(surface, Surface) and surface.n_vertices > 20000
    assert surface.meta["frame"] == "camera"
    # Without defects the scan passes within a pixel of the true nose tip, ~600 mm in front of the camera.
    assert np.linalg.norm(surface.vertices - truth["nose_tip"], axis=1).min() < 1.0
    assert 590 < truth["nose_tip"][2] < 610


_PREPARED = {}


def prepared(model, *, seed=5, expression="neutral", pose=(0.0, 0.0, 0.0)):
    """(cleaned Surface, Landmarks, truth, camera-frame model vertices), cached per session (tests share scans)."""
    from facescan.recognition.landmarks import find_landmarks
    from facescan.recognition.preprocess import clean

    key = (seed, expression, tuple(pose))
    if key not in _PREPARED:
        surface, truth, cam = model_scan(model, seed=seed, expression=expression, pose=pose)
        cleaned = clean(surface)
        _PREPARED[key] = (cleaned, find_landmarks(cleaned), truth, cam)
    return _PREPARED[key]
