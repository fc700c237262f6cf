"""Triangulation known answers: points projected through a calibration come back to 1e-6 mm."""

import cv2
import numpy as np
import pytest

from facescan.acquisition.capture import example_calibration
from facescan.acquisition.decoding import Decoded
from facescan.acquisition.patterns import default_spec, PatternSpec
from facescan.acquisition.triangulation import (camera_rays, intersect_column, intersect_rays, normalize_pixels,
                                       reject_depth_edges, triangulate)
from facescan.errors import FacescanError


def project(points, calib):
    """OpenCV's own projection into the camera and the projector: (n, 2), (n, 2) px."""
    cam, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), calib.camera_matrix, calib.camera_dist)
    proj, _ = cv2.projectPoints(points, cv2.Rodrigues(calib.R)[0], calib.T, calib.projector_matrix,
                                calib.projector_dist)
    return cam.reshape(-1, 2), proj.reshape(-1, 2)


def sphere_points(n=3000, seed=0):
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])        # the half facing the camera
    return np.array([15.0, -10.0, 620.0]) + 90.0 * d


def plane_points(n=3000, seed=1):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-200, 200, (n, 2))
    return np.column_stack([xy, 650.0 + 0.3 * xy[:, 0] - 0.1 * xy[:, 1]])


@pytest.mark.parametrize("distortion", [False, True], ids=["pinhole", "distorted"])
@pytest.mark.parametrize("scene", [sphere_points, plane_points], ids=["sphere", "plane"])
def test_known_answer_column_and_ray_ray(distortion, scene):
    calib = example_calibration(distortion=distortion)
    X = scene()
    cam, proj = project(X, calib)
    rays = camera_rays(calib, cam)
    assert np.abs(intersect_column(rays, proj[:, 0], calib).reshape(-1, 3) - X).max() < 1e-6
    assert np.abs(intersect_rays(rays, proj, calib) - X).max() < 1e-6


def test_column_result_does_not_depend_on_the_row_hint():
    calib = example_calibration(distortion=True)
    X = sphere_points()
    cam, proj = project(X, calib)
    rays = camera_rays(calib, cam)
    a = intersect_column(rays, proj[:, 0], calib, proj[:, 1])
    b = intersect_column(rays, proj[:, 0], calib, np.full(len(X), 100.0))
    assert np.abs(a - b).max() < 1e-6


def test_undistortion_inverts_opencv():
    calib = example_calibration(distortion=True)
    rng = np.random.default_rng(2)
    xy = rng.uniform(-0.35, 0.35, (2000, 2))
    pix, _ = cv2.projectPoints(np.column_stack([xy, np.ones(len(xy))]), np.zeros(3), np.zeros(3),
                               calib.camera_matrix, calib.camera_dist)
    assert np.abs(normalize_pixels(pix.reshape(-1, 2), calib.camera_matrix, calib.camera_dist) - xy).max() < 1e-12


def grid_decoded(calib, spec, plane_z=650.0):
    """Decoded coordinates of a tilted plane seen at every camera pixel, from OpenCV's projection."""
    W, H = calib.camera_size
    rays = camera_rays(calib)
    n = np.array([0.2, -0.1, 1.0])
    X = rays * (plane_z / (rays @ n))[..., None]
    _, proj = project(X.reshape(-1, 3), calib)
    px, py = proj[:, 0].reshape(H, W).astype(np.float32), proj[:, 1].reshape(H, W).astype(np.float32)
    valid = (px > 0) & (px < 1023) & (py > 0) & (py < 767)
    dec = Decoded(np.where(valid, px, np.nan), np.where(valid, py, np.nan), valid, valid, valid,
                  np.ones((H, W), np.float32), spec)
    return dec, X, n, plane_z


def test_triangulate_grid_lands_on_the_plane_and_reprojects():
    calib = example_calibration((200, 150), distortion=True)
    spec = default_spec()
    dec, X, n, d = grid_decoded(calib, spec)
    for method in ("column", "ray-ray"):
        grid = triangulate(dec, calib, method=method, max_slope=None)
        assert grid.valid.sum() == dec.valid.sum() > 20000
        P = grid.points[grid.valid]
        # float32 projector coordinates (as decoded) limit the agreement to ~1e-4 px, ~1e-3 mm here.
        assert np.abs(P @ n - d).max() < 5e-3
        cam, _ = project(P, calib)
        rr, cc = np.nonzero(grid.valid)
        # The column method stays on the camera ray exactly; ray-ray's midpoint moves off it by the float32 slack.
        assert np.abs(cam - np.column_stack([cc, rr])).max() < (1e-6 if method == "column" else 1e-4)
    # Precomputed rays give the same points.
    same = triangulate(dec, calib, rays=camera_rays(calib), max_slope=None)
    np.testing.assert_allclose(same.points[same.valid], triangulate(dec, calib, max_slope=None).points[same.valid])


def test_calibration_of_another_resolution_is_refused():
    calib = example_calibration((200, 150))
    dec, *_ = grid_decoded(calib, default_spec())
    with pytest.raises(FacescanError, match="frames are 200x150 but the calibration is for a 320x240 camera"):
        triangulate(dec, example_calibration((320, 240)))
    with pytest.raises(FacescanError, match="projector"):
        triangulate(Decoded(dec.proj_x, dec.proj_y, dec.valid, dec.valid_x, dec.valid_y, dec.texture,
                            PatternSpec(800, 600, stripe=8, phase_steps=4)), calib)


def test_ray_ray_needs_rows():
    calib = example_calibration((200, 150))
    dec, *_ = grid_decoded(calib, PatternSpec(1024, 768, rows=False))
    with pytest.raises(FacescanError, match="codes columns only"):
        triangulate(dec, calib, method="ray-ray")


def test_depth_edges_drop_flying_pixels():
    points = np.zeros((20, 20, 3))
    points[..., 2] = 600.0
    points[:, 10:, 2] = 800.0
    points[5, 9, 2] = 700.0          # a blend of both surfaces
    valid = np.ones((20, 20), bool)
    kept = reject_depth_edges(points, valid, pixel_angle=1e-3)
    assert not kept[:, 9:11].any() and kept[:, :8].all() and kept[:, 12:].all()


def _range_grid(ranges):
    """(H, W, 3) points whose range is `ranges` (on the optical axis: only the range matters here)."""
    points = np.zeros((*ranges.shape, 3))
    points[..., 2] = ranges
    return points, np.isfinite(ranges)


def test_reject_unsupported_keeps_a_steep_smooth_surface():
    from facescan.acquisition.triangulation import reject_unsupported

    r = 600.0 + 1.5 * np.arange(40)[None, :] + 0.01 * np.arange(30)[:, None] ** 2 + np.zeros((30, 40))
    points, valid = _range_grid(r)
    kept = reject_unsupported(points, valid, pixel_angle=1 / 1000.0)
    assert kept.all()


def test_reject_unsupported_drops_both_sides_of_a_small_discontinuity():
    from facescan.acquisition.triangulation import reject_unsupported

    r = 600.0 + 0.2 * np.arange(40)[None, :] + np.zeros((30, 40))
    r[:, 20:] += 4.0        # a 4 mm step: below a flying-pixel jump, far above the surface's slope
    points, valid = _range_grid(r)
    kept = reject_unsupported(points, valid, pixel_angle=1 / 1000.0)
    assert not kept[:, 19].any() and not kept[:, 20].any()
    assert kept[:, :18].all() and kept[:, 22:].all()


def test_reject_unsupported_drops_dim_and_off_line_border_pixels():
    from facescan.acquisition.triangulation import reject_unsupported

    r = 600.0 + 0.5 * np.arange(40)[None, :] + np.zeros((30, 40))
    r[:, 30:] = np.nan      # the surface ends at column 29
    r[5, 29] += 3.0         # a border pixel off the line of its neighbours
    shadow = np.full(r.shape, 0.4, np.float32)
    shadow[20, 29] = 0.15   # a border pixel with well under half its inner neighbour's contrast
    points, valid = _range_grid(r)
    kept = reject_unsupported(points, valid, pixel_angle=1 / 1000.0, shadow=shadow)
    assert not kept[5, 29] and not kept[20, 29]
    # The off-line pixel's step also takes the neighbours beside it; everything else stays.
    kept[4:7, 28:30] = kept[20, 29] = True
    assert kept[valid].all()
    # Without the shadow the dim pixel is no outlier by its range.
    assert reject_unsupported(points, valid, pixel_angle=1 / 1000.0)[20, 29]


def test_reject_unsupported_limits_grow_with_the_noise():
    from facescan.acquisition.triangulation import range_noise, reject_unsupported

    rng = np.random.default_rng(0)
    r = 600.0 + 0.5 * np.arange(60)[None, :] + rng.normal(0, 0.4, (50, 60))
    points, valid = _range_grid(r)
    sigma = range_noise(points, valid)
    assert 0.3 < sigma < 0.5
    assert reject_unsupported(points, valid, pixel_angle=1 / 3000.0, noise_mm=sigma).mean() > 0.99
    assert reject_unsupported(points, valid, pixel_angle=1 / 3000.0, noise_mm=None).mean() > 0.99
    assert reject_unsupported(points, valid, pixel_angle=1 / 3000.0, noise_mm=0.0).mean() < 0.99
