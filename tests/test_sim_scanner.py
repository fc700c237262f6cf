"""The virtual range scanner: geometry against the ideal z-buffer, the defect model, landmarks in the scan frame."""

from dataclasses import replace

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.geometry.surface import Surface
from facescan.sim.dataset import CAVITY_REGIONS, SPECULAR_REGIONS, ground_truth_landmarks
from facescan.sim.range_scanner import NOSE_TIP_MODEL, ScannerConfig, make_pose, random_pose, scan_face

CONFIG = ScannerConfig().with_resolution(320, 240)


def _scan(model, vertices, seed, *, pose=None, defects=True, config=CONFIG):
    return scan_face(vertices, model.triangles, np.full(len(vertices), 0.5), rng=np.random.default_rng(seed),
                     config=config, pose=pose, no_return=model.region_mask(*CAVITY_REGIONS),
                     specular=model.region_mask(*SPECULAR_REGIONS), defects=defects)


@pytest.fixture(scope="module")
def mean_face(face_model):
    return face_model.shape(np.zeros(100))


def test_neutral_pose_puts_the_nose_tip_on_the_axis():
    pose = make_pose(config=CONFIG)
    np.testing.assert_allclose(pose.apply(NOSE_TIP_MODEL), [0.0, 0.0, CONFIG.distance_mm], atol=1e-9)
    # The face looks at the camera: model +z (out of the face) becomes camera -z, +y up becomes -y.
    np.testing.assert_allclose(pose.R @ [0, 0, 1], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(pose.R @ [0, 1, 0], [0, -1, 0], atol=1e-12)


def test_scan_is_reproducible_from_the_rng(face_model, mean_face):
    a, b = _scan(face_model, mean_face, 4), _scan(face_model, mean_face, 4)
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_array_equal(a.points[a.valid], b.points[b.valid])
    np.testing.assert_array_equal(a.texture, b.texture)
    assert a.meta["pose"] == b.meta["pose"]


def test_depth_noise_is_along_the_ray_with_the_configured_sigma(face_model, mean_face):
    pose = random_pose(np.random.default_rng(1), config=CONFIG)
    ideal = _scan(face_model, mean_face, 2, pose=pose, defects=False)
    noisy = _scan(face_model, mean_face, 2, pose=pose, config=replace(CONFIG, blob_rate=0.0))
    both = ideal.valid & noisy.valid
    p, q = ideal.points[both], noisy.points[both]
    ray = p / np.linalg.norm(p, axis=1, keepdims=True)
    along = np.einsum("ij,ij->i", q - p, ray)
    across = np.linalg.norm((q - p) - along[:, None] * ray, axis=1)
    assert across.max() < 1e-6  # noise moves points along their ray only
    spikes = np.abs(along) > 1.2  # 6 sigma: Gaussian noise alone never gets there
    counts = noisy.meta["defect_counts"]
    assert 1 <= spikes.sum() <= counts["spikes"] <= max(3, 1e-3 * both.sum())  # a few spikes, not many
    sigma = along[~spikes].std()
    assert 0.8 * CONFIG.depth_noise_mm < sigma < 1.2 * CONFIG.depth_noise_mm
    assert np.abs(along[~spikes]).max() < 6 * CONFIG.depth_noise_mm
    # Spikes stay connected in the mesh (they are what preprocessing must remove).
    surface = noisy.to_surface()
    spike_pixels = {tuple(rc) for rc in np.argwhere(both)[spikes]}
    meshed = {tuple(rc) for rc in surface.pixel} & spike_pixels
    assert len(meshed) >= 0.5 * len(spike_pixels)


def test_outlier_blobs_float_towards_the_camera(face_model, mean_face):
    pose = make_pose(config=CONFIG)
    config = replace(CONFIG, spike_rate=0.0, blob_rate=3.0)
    ideal = _scan(face_model, mean_face, 12, pose=pose, defects=False)
    noisy = _scan(face_model, mean_face, 12, pose=pose, config=config)
    both = ideal.valid & noisy.valid
    dz = noisy.points[both][:, 2] - ideal.points[both][:, 2]
    assert noisy.meta["defect_counts"]["blobs"] >= 1
    moved = dz < -4.0
    assert 1 <= moved.sum() <= 30 * noisy.meta["defect_counts"]["blobs"]
    assert dz[moved].min() > -config.blob_shift_mm[1] - 1.0


def test_grazing_pixels_are_dropped(face_model, mean_face):
    pose = make_pose(config=CONFIG)
    ideal = _scan(face_model, mean_face, 3, pose=pose, defects=False)
    noisy = _scan(face_model, mean_face, 3, pose=pose)
    assert ideal.valid.sum() > noisy.valid.sum()
    assert noisy.meta["defect_counts"]["grazing"] > 0.02 * ideal.valid.sum()
    assert noisy.valid.sum() > 0.8 * ideal.valid.sum()  # defects remove some data, not most


def test_open_mouth_leaves_a_hole_closed_mouth_does_not(face_model):
    identity = np.zeros(100)
    lips = face_model.landmarks_68[60:68]
    holes = {}
    for name, expression in (("closed", None), ("open", {"jawOpen": 0.7})):
        vertices = face_model.shape(identity, expression)
        pose = make_pose(config=CONFIG)
        grid = _scan(face_model, vertices, 5, pose=pose)
        # Pixels inside the inner lip contour's bounding box in the image.
        K = CONFIG.intrinsics
        p = pose.apply(vertices[lips])
        u, v = K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]
        box = grid.valid[int(v.min()) + 1:int(v.max()), int(u.min()) + 1:int(u.max())]
        holes[name] = (box.size, int((~box).sum()), grid.meta["defect_counts"]["cavity"])
    assert holes["open"][2] > 20 and holes["open"][1] > 0.3 * holes["open"][0]
    assert holes["closed"][2] < 5


def test_ground_truth_nose_tip_is_the_most_camera_facing_point(face_model, mean_face):
    pose = make_pose(config=CONFIG)
    grid = _scan(face_model, mean_face, 6, pose=pose, defects=False)
    landmarks = ground_truth_landmarks(face_model, mean_face, pose)
    nearest = grid.points[grid.valid][np.argmin(grid.points[grid.valid][:, 2])]
    assert np.linalg.norm(nearest - landmarks["nose_tip"]) < 4.0
    # Under a random pose the landmarks stay on the scanned surface.
    pose = random_pose(np.random.default_rng(9), config=CONFIG)
    grid = _scan(face_model, mean_face, 7, pose=pose, defects=False)
    landmarks = ground_truth_landmarks(face_model, mean_face, pose)
    points = grid.points[grid.valid]
    for name in ("nose_tip", "sellion", "chin"):
        assert np.linalg.norm(points - landmarks[name], axis=1).min() < 2.5, name  # ~1.7 mm pixels
    assert len(landmarks["lip_contour"]) == 12 and len(landmarks["lip_inner"]) == 8
    assert landmarks["sellion"][2] > landmarks["nose_tip"][2] + 10  # the sellion lies deeper than the tip


def test_scan_gives_a_textured_surface(face_model, mean_face):
    grid = _scan(face_model, mean_face, 8)
    surface = grid.to_surface()
    assert surface.n_vertices > 5000 and surface.albedo is not None
    assert 0.05 < surface.albedo.mean() < 0.8


def test_bad_scanner_input_is_refused(face_model, mean_face):
    rng = np.random.default_rng(0)
    with pytest.raises(FacescanError, match="albedo"):
        scan_face(mean_face, face_model.triangles, np.ones(10), rng=rng, config=CONFIG)
    bad = mean_face.copy()
    bad[0, 0] = np.nan
    with pytest.raises(FacescanError, match="finite"):
        scan_face(bad, face_model.triangles, np.ones(len(bad)), rng=rng, config=CONFIG)
    with pytest.raises(FacescanError, match="faces"):
        scan_face(mean_face, face_model.triangles + len(mean_face), np.ones(len(mean_face)), rng=rng, config=CONFIG)
    with pytest.raises(FacescanError, match="resolution"):
        ScannerConfig(width=8, height=8)


def test_model_scan_fixture_sees_the_face(model_scan):
    surface, truth, cam = model_scan(defects=False)
    assert isinstance(surface, Surface) and surface.n_vertices > 20000
    assert surface.meta["frame"] == "camera"
    # Without defects the scan passes within a pixel of the true nose tip, ~600 mm in front of the camera.
    assert np.linalg.norm(surface.vertices - truth["nose_tip"], axis=1).min() < 1.0
    assert 590 < truth["nose_tip"][2] < 610
