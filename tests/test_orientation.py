"""Orientation from the mesh alone: rotated, re-framed, rescaled, exported, damaged and head-turned scans; no face."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facescan.errors import FacescanError
from facescan.geometry.surface import Surface
from facescan.recognition.orientation import (CONVENTION_AXES, convention_orientation, estimate_orientation,
                                              fibonacci_directions, orient)

TOLERANCE_MM = 3.0


def _landmarks(surface):
    from facescan.recognition.clean import clean
    from facescan.recognition.landmarks import find_landmarks

    found = find_landmarks(clean(surface))
    return {name: np.asarray(found.positions[name]) for name in ("nose_tip", "sellion")}


def _moved(surface, rotation, shift):
    return Surface(surface.vertices @ rotation.T + shift, surface.faces, surface.albedo, {})


def _landmarks_back(moved, rotation, shift):
    """Landmarks found after estimating the orientation of `moved`, in the unmoved scan's frame."""
    estimate = estimate_orientation(moved)
    found = _landmarks(estimate.apply(moved))
    return {k: (estimate.to_input(v) - shift) @ rotation for k, v in found.items()}, estimate


@pytest.fixture(scope="module")
def scan(model_scan):
    surface, truth, _ = model_scan(seed=11, expression="smile", pose=(3.0, -2.0, 2.0))
    return surface, truth


@pytest.fixture(scope="module")
def reference(scan):
    return _landmarks(scan[0])


def _close(found, reference):
    return {k: float(np.linalg.norm(found[k] - reference[k])) for k in reference}


def test_random_rotation_found_and_landmarks_match(scan, reference):
    rotation = Rotation.random(random_state=7).as_matrix()
    found, estimate = _landmarks_back(_moved(scan[0], rotation, np.array([120.0, -40.0, 300.0])), rotation,
                                      np.array([120.0, -40.0, 300.0]))
    errors = _close(found, reference)
    assert max(errors.values()) <= TOLERANCE_MM, errors
    assert 0.0 < estimate.confidence <= 1.0
    # The rotation into the camera frame is nearly the inverse of the one applied.
    angle = np.degrees(Rotation.from_matrix(estimate.rotation @ rotation).magnitude())
    assert angle < 8.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_more_random_rotations(scan, reference, seed):
    rng = np.random.default_rng(seed)
    rotation = Rotation.random(random_state=seed + 100).as_matrix()
    shift = rng.uniform(-400, 400, 3)
    found, _ = _landmarks_back(_moved(scan[0], rotation, shift), rotation, shift)
    errors = _close(found, reference)
    assert max(errors.values()) <= TOLERANCE_MM, errors


def test_fixed_conventions_map_exactly_into_the_camera_frame(scan):
    surface = scan[0]
    camera_to = {"y-up": CONVENTION_AXES["y-up"].T @ CONVENTION_AXES["camera"],
                 "z-up": CONVENTION_AXES["z-up"].T @ CONVENTION_AXES["camera"]}
    for frame, to_convention in camera_to.items():
        converted = Surface(surface.vertices @ to_convention.T, surface.faces, surface.albedo, {})
        back = convention_orientation(converted, frame).apply(converted)
        offset = back.vertices - surface.vertices
        np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-9)   # a pure shift
    with pytest.raises(FacescanError, match="unknown frame"):
        orient(surface, frame="x-left")


def test_y_up_convention_is_also_found_automatically(scan, reference):
    surface = scan[0]
    to_y_up = CONVENTION_AXES["y-up"].T @ CONVENTION_AXES["camera"]     # the modelling tools' frame, face toward +z
    converted = Surface(surface.vertices @ to_y_up.T, surface.faces, surface.albedo, {})
    estimate = estimate_orientation(converted)
    assert estimate.up @ np.array([0.0, 1.0, 0.0]) > np.cos(np.radians(15))
    assert estimate.out @ np.array([0.0, 0.0, 1.0]) > np.cos(np.radians(15))
    assert orient(scan[0]) is scan[0]                                   # a camera-frame scan stays as it is


def test_rescaled_export_read_back_and_oriented(scan, reference, tmp_path):
    from facescan.geometry.mesh_formats import read_mesh, write_mesh

    rotation = Rotation.random(random_state=21).as_matrix()
    moved = _moved(scan[0], rotation, np.zeros(3))
    path = write_mesh(moved, tmp_path / "scan.stl", units="cm")
    read = read_mesh(path)
    assert read.meta["input_units"]["unit"] == "cm"
    found, _ = _landmarks_back(read, rotation, np.zeros(3))
    errors = _close(found, reference)
    assert max(errors.values()) <= TOLERANCE_MM, errors


def _damaged(surface, rng):
    """Holes punched, spikes added, and a 'hair' cap and 'shoulder' slab of clutter."""
    v = surface.vertices
    keep = np.ones(len(v), bool)
    for centre in v[rng.choice(len(v), 6, replace=False)]:
        keep &= np.linalg.norm(v - centre, axis=1) > 6.0
    holed = surface.submesh(keep)
    vertices = holed.vertices.copy()
    spikes = rng.choice(len(vertices), 40, replace=False)
    vertices[spikes, 2] += rng.choice([-1, 1], 40) * rng.uniform(5, 15, 40)
    top = vertices[np.argmin(vertices[:, 1])]
    # A bumpy cap above the forehead and a wide slab below the chin, both meshes of their own.
    u, w = np.meshgrid(np.linspace(-1, 1, 50), np.linspace(-1, 1, 50))
    cap = np.stack([90 * u, top[1] - 25 + 15 * w * w + 2 * np.sin(9 * u), top[2] + 30 + 30 * u * u], -1).reshape(-1, 3)
    chin = vertices[np.argmax(vertices[:, 1])]
    slab = np.stack([220 * u, chin[1] + 60 + 40 * w, chin[2] + 60 + 10 * u * u], -1).reshape(-1, 3)
    grid_faces = np.array([[r * 50 + c, (r + 1) * 50 + c, r * 50 + c + 1] for r in range(49) for c in range(49)]
                          + [[r * 50 + c + 1, (r + 1) * 50 + c, (r + 1) * 50 + c + 1] for r in range(49) for c in range(49)])
    n = len(vertices)
    all_vertices = np.concatenate([vertices, cap, slab])
    faces = np.concatenate([holed.faces, grid_faces + n, grid_faces + n + 2500])
    return Surface(all_vertices, faces, None, {})


def test_holes_spikes_and_clutter(scan):
    rng = np.random.default_rng(5)
    damaged = _damaged(scan[0], rng)
    rotation = Rotation.random(random_state=9).as_matrix()
    estimate = estimate_orientation(_moved(damaged, rotation, np.zeros(3)))
    truth_nose = scan[1]["nose_tip"]
    assert np.linalg.norm((estimate.nose @ rotation) - truth_nose) < 10.0
    assert (rotation.T @ estimate.up) @ np.array([0.0, -1.0, 0.0]) > np.cos(np.radians(15))


@pytest.mark.parametrize("yaw, pitch", [(15.0, 0.0), (-30.0, 0.0), (0.0, 20.0)])
def test_turned_heads_are_found(model_scan, yaw, pitch):
    surface, truth, _ = model_scan(seed=12, pose=(yaw, pitch, 0.0))
    rotation = Rotation.random(random_state=int(yaw + 3 * pitch + 50)).as_matrix()
    estimate = estimate_orientation(_moved(surface, rotation, np.zeros(3)))
    assert np.linalg.norm(estimate.nose @ rotation - truth["nose_tip"]) < 8.0
    up_camera = rotation.T @ estimate.up
    head_up = truth["sellion"] - truth["chin"]
    head_up /= np.linalg.norm(head_up)
    assert up_camera @ head_up > np.cos(np.radians(20))


def test_flipped_winding_is_found(scan):
    surface = scan[0]
    flipped = Surface(surface.vertices, surface.faces[:, [0, 2, 1]], surface.albedo, {})
    estimate = estimate_orientation(flipped)
    assert np.linalg.norm(estimate.nose - scan[1]["nose_tip"]) < 8.0


def test_no_face_in_any_orientation_is_refused():
    # A lumpy sphere of head size: nothing on it stands out like a nose with a symmetric face around it.
    directions = fibonacci_directions(6000)
    rng = np.random.default_rng(0)
    radius = 100.0 + 3.0 * np.sin(5 * directions[:, 0]) * np.cos(4 * directions[:, 1]) + rng.normal(0, 0.2, 6000)
    from scipy.spatial import ConvexHull

    hull = ConvexHull(directions)
    faces = hull.simplices
    centres = directions[faces].mean(1)
    normals = np.cross(directions[faces[:, 1]] - directions[faces[:, 0]], directions[faces[:, 2]] - directions[faces[:, 0]])
    faces = np.where(((normals * centres).sum(1) < 0)[:, None], faces[:, [0, 2, 1]], faces)
    sphere = Surface(directions * radius[:, None], faces, None, {})
    with pytest.raises(FacescanError, match="no face found in any orientation"):
        estimate_orientation(sphere)
    with pytest.raises(FacescanError, match="no triangles"):
        estimate_orientation(Surface(directions * 100.0, np.zeros((0, 3)), None, {}))


def test_canonize_orients_a_mesh_from_another_tool(scan, tmp_path):
    from facescan.geometry.mesh_formats import read_mesh, write_mesh
    from facescan.recognition.canonize import canonize

    rotation = Rotation.random(random_state=33).as_matrix()
    path = write_mesh(_moved(scan[0], rotation, np.array([0.0, 0.0, 50.0])), tmp_path / "scan.wrl", units="m")
    form = canonize(read_mesh(path), space="rigid", n_points=800)
    assert form.meta["orientation"]["method"] in ("scanner direction", "face plane")
    assert "orient" in form.meta["timings"]
    nose = form.surface_points[form.landmarks["nose_tip"]]        # camera frame: back to the input, then unmoved
    input_nose = (np.asarray(form.meta["orientation"]["rotation"]).T
                  @ (nose - np.asarray(form.meta["orientation"]["translation_mm"])))
    assert np.linalg.norm(input_nose - (scan[1]["nose_tip"] @ rotation.T + [0.0, 0.0, 50.0])) < 5.0


def test_a_crop_that_loses_hidden_surface_says_so(scan):
    from facescan.recognition.clean import clean
    from facescan.recognition.landmarks import find_landmarks
    from facescan.recognition.mask import crop_face

    cleaned = clean(scan[0])
    landmarks = find_landmarks(cleaned)
    whole = crop_face(cleaned, landmarks, n_points=800)
    assert whole.meta["area_kept"] >= 0.98 and "area_note" not in whole.meta
    # A layer folded behind the cheek (as a full head or hair over the face gives): the height map sees the front.
    cheek = cleaned.vertices[np.argmin(np.linalg.norm(cleaned.vertices - (scan[1]["nose_tip"] + [35.0, 5.0, 20.0]),
                                                      axis=1))]
    patch = cleaned.submesh(np.linalg.norm(cleaned.vertices - cheek, axis=1) < 30.0)
    folded = Surface(np.concatenate([cleaned.vertices, patch.vertices + [0.0, 0.0, 12.0]]),
                     np.concatenate([cleaned.faces, patch.faces + cleaned.n_vertices]), None, dict(cleaned.meta))
    crop = crop_face(folded, landmarks, n_points=800)
    assert crop.meta["area_kept"] < 0.98
    assert "folds over itself" in crop.meta["area_note"]
