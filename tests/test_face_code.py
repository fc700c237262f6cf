"""The face code on real simulated crops: depth images, registration, training, the model file, the matchers.

Crops come from the virtual range scanner (`facescan.sim.dataset`) through the real canonization
(`canonize(surface, space='rigid')`): 4 subjects, neutral + 2 expressions each.
"""

import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.geometry.measures import vertex_normals
from facescan.recognition import face_code as fc
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.icp import rotation_from_vector

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def crops(tmp_path_factory, face_model):
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import canonize
    from facescan.sim.dataset import generate_dataset
    folder = tmp_path_factory.mktemp("codes")
    manifest = generate_dataset(folder, subjects=4, twins=0, expressions=2, seed=77, progress=False)
    forms = [canonize(read_ply(folder / s["file"]), space="rigid", n_points=1500) for s in manifest["scans"]]
    subjects = np.array([s["subject"] for s in manifest["scans"]])
    neutral = np.array([s["expression"] == "neutral" for s in manifest["scans"]])
    return forms, subjects, neutral


@pytest.fixture(scope="module")
def model(crops):
    forms, subjects, neutral = crops
    return fc.train_code(forms, subjects, neutral=neutral, pca_dims=8)


def test_depth_image_of_a_known_surface():
    rng = np.random.default_rng(0)
    grid = fc.CodeGrid(spacing=2.0, x_min=-20, x_max=20, y_min=-20, y_max=20)
    xy = rng.uniform(-15, 15, size=(3000, 2))
    z = 50.0 - (xy ** 2).sum(1) / 100.0
    points = np.column_stack([xy, z])
    normals = np.column_stack([xy / 50.0, np.ones(len(xy))])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    depth = fc.depth_image(points, normals, grid)
    cells = grid.cells()
    inside = (np.abs(cells) <= 14).all(1)
    expected = 50.0 - (cells ** 2).sum(1) / 100.0
    assert np.abs(depth[inside] - expected[inside]).max() < 0.05
    assert np.isnan(depth[(np.abs(cells) >= 19).any(1)]).all()  # beyond the surface: absent


def test_a_moved_crop_gives_the_same_code(crops, model):
    form = crops[0][1]
    rotation = rotation_from_vector(np.deg2rad([4.0, -3.0, 6.0]))
    moved = CanonicalForm(points=form.points @ rotation.T + [3.0, -2.0, 5.0], faces=form.faces, space="r3",
                          radius=math.inf, surface_points=form.surface_points @ rotation.T + [3.0, -2.0, 5.0],
                          landmarks=form.landmarks)
    a, reg_a = model.residual(form)
    b, reg_b = model.residual(moved)
    assert np.median(np.abs(a - b)) < 0.05 and abs(reg_a.rms - reg_b.rms) < 0.02
    assert float(model.code(form) @ model.code(moved)) > 0.999


def test_the_registration_lands_the_crop_on_the_reference(crops, model):
    form = crops[0][0]
    registration = fc.register_to_reference(form, model.target)
    moved = registration.apply(form.surface_points)
    sellion = moved[form.landmarks["sellion"]]
    assert registration.rms < 2.0 and abs(sellion[0]) < 5.0 and 30.0 < sellion[1] < 55.0
    normals = vertex_normals(form.surface_points, form.faces) @ registration.rotation.T
    assert np.median(normals[:, 2]) > 0.6   # facing +z, as the reference does (a turned face: far less)


def test_codes_are_unit_float32_and_learn_who_is_who(crops, model):
    forms, subjects, _ = crops
    codes = np.stack([model.code(f) for f in forms])
    assert codes.dtype == np.float32 and codes.shape == (len(forms), 3)   # LDA: subjects - 1 axes
    np.testing.assert_allclose(np.linalg.norm(codes, axis=1), 1.0, atol=1e-5)
    distances = fc.code_distances(codes, codes)
    np.fill_diagonal(distances, np.inf)
    assert (subjects[np.argmin(distances, 1)] == subjects).all()  # on its own training scans


def test_saved_model_gives_the_same_codes_and_bad_files_are_refused(crops, model, tmp_path, monkeypatch):
    path = model.save(tmp_path / "code.npz")
    again = fc.load_model(path)
    form = crops[0][2]
    np.testing.assert_array_equal(again.code(form), model.code(form))
    assert again.meta["training_subjects"] == 4 and again.region == model.region
    monkeypatch.setenv(fc.MODEL_SETTING, str(tmp_path / "absent.npz"))
    assert fc.default_model_path() == tmp_path / "absent.npz"
    with pytest.raises(FacescanError, match=fc.MODEL_SETTING):
        fc.load_model()
    np.savez(tmp_path / "old.npz", reference=model.reference, mean=model.mean, projection=model.projection,
             header=np.array('{"format": "facescan-face-code", "format_version": 0, "grid": {}, "region": "upper"}'))
    with pytest.raises(FacescanError, match="version 0"):
        fc.load_model(tmp_path / "old.npz")


def test_code_and_shortlist_matchers(crops, model, tmp_path):
    from facescan.recognition.matchers import dissimilarity_matrix, get_matcher
    forms, subjects, neutral = crops
    path = model.save(tmp_path / "code.npz")
    code = get_matcher("code", model=path)
    probes = [f for f, n in zip(forms, neutral) if not n]
    gallery = [f for f, n in zip(forms, neutral) if n]
    p_subj, g_subj = subjects[~neutral], subjects[neutral]
    d = dissimilarity_matrix(code, [code.signature(f) for f in probes], [code.signature(f) for f in gallery])
    assert d.shape == (len(probes), len(gallery)) and (d >= 0).all() and (d <= 2).all()
    shortlist = get_matcher("shortlist", model=path, k=2, top=1)
    ps, gs = [shortlist.signature(f) for f in probes], [shortlist.signature(f) for f in gallery]
    s = dissimilarity_matrix(shortlist, ps, gs)
    # the row keeps the code stage's values, and its best is rigid-upper's choice among the code's 2 nearest
    np.testing.assert_allclose(np.sort(s, 1), np.sort(d, 1))
    upper = get_matcher("rigid-upper")
    for i, probe in enumerate(probes):
        near = np.argsort(d[i], kind="stable")[:2]
        choice = near[np.argmin([upper.dissimilarity(upper.signature(probe), upper.signature(gallery[j])) for j in near])]
        assert np.argmin(s[i]) == choice
    assert (g_subj[np.argmin(s, 1)] == p_subj).mean() >= 0.75
