"""The shared data types: construction checks, PLY, FileStorage and npz round trips, and range-grid meshing."""

import math

import numpy as np
import pytest

from facescan.calibration.model import RigCalibration, load_calibration, save_calibration
from facescan.errors import FacescanError
from facescan.geometry.mesh_io import read_ply, write_ply
from facescan.geometry.surface import RangeGrid, Surface
from facescan.recognition.canonical import CanonicalForm, Signature


def plane_grid(h=20, w=30, z=500.0, spacing=0.5):
    rows, cols = np.mgrid[0:h, 0:w]
    points = np.stack([cols * spacing, rows * spacing, np.full((h, w), z)], axis=2)
    return RangeGrid(points, np.ones((h, w), bool), texture=np.full((h, w), 0.5, np.float32))


def test_range_grid_plane_meshes_every_cell_facing_the_camera():
    surface = plane_grid().to_surface()
    assert surface.n_vertices == 20 * 30
    assert surface.n_faces == 2 * 19 * 29
    v = surface.vertices[surface.faces]
    normals = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert (normals[:, 2] < 0).all()  # toward the camera at the origin
    assert (surface.pixel[:, 0] < 20).all()


def test_range_grid_drops_depth_jumps_and_nans():
    grid = plane_grid()
    grid.points[:, 15:, 2] += 50.0  # a 50 mm step between columns 14 and 15
    grid.points[3, 3] = np.nan
    surface = RangeGrid(grid.points, grid.valid).to_surface()
    xs = surface.vertices[surface.faces][..., 0]
    assert not ((xs.min(1) < 7.25) & (xs.max(1) > 7.25)).any()
    assert np.isfinite(surface.vertices).all()


def test_empty_range_grid_is_a_clear_error():
    grid = plane_grid()
    with pytest.raises(FacescanError, match="valid pixels"):
        RangeGrid(grid.points, np.zeros_like(grid.valid)).to_surface()


def test_ply_round_trip(tmp_path):
    surface = plane_grid().to_surface()
    surface.meta["subject"] = 7
    back = read_ply(write_ply(surface, tmp_path / "s.ply"))
    np.testing.assert_allclose(back.vertices, surface.vertices, atol=1e-3)
    np.testing.assert_array_equal(back.faces, surface.faces)
    np.testing.assert_allclose(back.albedo, surface.albedo, atol=1e-6)
    assert back.meta["subject"] == 7


def test_truncated_ply_is_a_clear_error(tmp_path):
    path = write_ply(plane_grid().to_surface(), tmp_path / "s.ply")
    path.write_bytes(path.read_bytes()[:-100])
    with pytest.raises(FacescanError, match="truncated"):
        read_ply(path)


def test_surface_rejects_faces_of_another_mesh():
    with pytest.raises(FacescanError, match="does not belong"):
        Surface(np.zeros((3, 3)), np.array([[0, 1, 5]]))


def test_submesh_keeps_the_triangles_with_three_kept_corners():
    surface = plane_grid().to_surface()
    surface.meta["frame"] = "camera"
    keep = np.random.default_rng(4).random(surface.n_vertices) < 0.7
    sub = surface.submesh(keep)
    kept_faces = surface.faces[keep[surface.faces].all(axis=1)]
    np.testing.assert_array_equal(sub.vertices[sub.faces], surface.vertices[kept_faces])
    np.testing.assert_array_equal(sub.vertices, surface.vertices[keep])
    np.testing.assert_array_equal(sub.albedo, surface.albedo[keep])
    np.testing.assert_array_equal(sub.pixel, surface.pixel[keep])
    assert sub.meta == surface.meta and sub.meta is not surface.meta
    with pytest.raises(FacescanError, match="one entry per vertex"):
        surface.submesh(keep[:-1])


def make_calibration():
    K = np.array([[1000.0, 0, 319.5], [0, 1000.0, 239.5], [0, 0, 1]])
    Kp = np.array([[1500.0, 0, 511.5], [0, 1500.0, 383.5], [0, 0, 1]])
    angle = math.radians(-15)
    R = np.array([[math.cos(angle), 0, math.sin(angle)], [0, 1, 0], [-math.sin(angle), 0, math.cos(angle)]])
    return RigCalibration(K, np.zeros(5), (640, 480), Kp, np.zeros(5), (1024, 768), R, [-200.0, 0, 20.0],
                          meta={"camera_rms_px": 0.2})


def test_calibration_round_trip(tmp_path):
    calib = make_calibration()
    back = load_calibration(save_calibration(calib, tmp_path / "c.yaml"))
    np.testing.assert_allclose(back.R, calib.R)
    np.testing.assert_allclose(back.T, calib.T)
    assert back.camera_size == (640, 480) and back.projector_size == (1024, 768)
    assert back.meta["camera_rms_px"] == pytest.approx(0.2)


@pytest.mark.parametrize("damage", ["truncate", "version", "foreign"])
def test_bad_calibration_files_are_refused(tmp_path, damage):
    path = save_calibration(make_calibration(), tmp_path / "c.yaml")
    text = path.read_text()
    if damage == "truncate":
        path.write_text(text[: len(text) // 2])
    elif damage == "version":
        path.write_text(text.replace("format_version: 1", "format_version: 9"))
    else:
        path.write_text("%YAML:1.0\n---\nfoo: 1\n")
    with pytest.raises(FacescanError):
        load_calibration(path)


def test_canonical_form_and_signature_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    form = CanonicalForm(rng.normal(size=(10, 3)), [[0, 1, 2]], "r3", math.inf, rng.normal(size=(10, 3)),
                         landmarks={"nose_tip": 3}, stress=0.01, iterations=40, meta={"n": 10})
    back = CanonicalForm.load(form.save(tmp_path / "f.npz"))
    np.testing.assert_array_equal(back.points, form.points)
    assert back.radius == math.inf and back.landmarks == {"nose_tip": 3}
    sig = Signature("moments", rng.normal(size=5), {"order": 5})
    assert Signature.load(sig.save(tmp_path / "s.npz")).meta == {"order": 5}
    with pytest.raises(FacescanError):
        Signature.load(tmp_path / "f.npz")
