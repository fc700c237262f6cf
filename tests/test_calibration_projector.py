"""Projector corners by local homographies (Moreno & Taubin): a synthetic warp with a known answer."""

import numpy as np
import pytest

from facescan.calibration.projector import projector_corners
from facescan.errors import FacescanError

# Camera -> projector homography of a tilted plane: scale ~0.6 projector px per camera px, a rotation and
# some perspective, as a board seen by a camera beside the projector gives.
H_TRUE = np.array([[0.58, -0.07, 130.0], [0.05, 0.61, 90.0], [2.0e-4, -1.0e-4, 1.0]])


def warp(points, H=H_TRUE):
    p = np.c_[points, np.ones(len(points))] @ H.T
    return p[:, :2] / p[:, 2:]


def decoded_maps(shape=(240, 320), *, quantize=True, outlier_fraction=0.05, checker=24, seed=0):
    """Decoded projector maps of the warp: integer codes (a pixel-step Gray code), wrong codes on a few
    pixels and nothing decoded on the dark squares of a chessboard."""
    rng = np.random.default_rng(seed)
    H, W = shape
    yy, xx = np.mgrid[0:H, 0:W]
    proj = warp(np.stack([xx.ravel(), yy.ravel()], 1).astype(float)).reshape(H, W, 2)
    if quantize:
        proj = np.rint(proj)
    wrong = rng.random((H, W)) < outlier_fraction
    proj[wrong] += rng.integers(-40, 41, size=(int(wrong.sum()), 2))
    valid = ((xx // checker + yy // checker) % 2 == 0)
    return proj[..., 0].astype(np.float32), proj[..., 1].astype(np.float32), valid


def test_corner_lands_on_the_known_projector_position_to_a_fiftieth_of_a_pixel():
    px, py, valid = decoded_maps()
    corners = np.array([[48.0, 48.0], [96.3, 72.4], [143.7, 120.2], [191.9, 168.6], [240.25, 96.75]])
    # Put the corners where squares meet, as on a real board (off by a fraction of a pixel).
    result = projector_corners(px, py, valid, corners, half_window=20)
    assert result.ok.all(), result.reason
    error = np.linalg.norm(result.points - warp(corners), axis=1)
    assert error.max() < 0.02, error
    # Quantization to whole projector pixels leaves ~0.4 px RMS about the homography.
    assert 0.3 < np.nanmedian(result.fit_rms) < 0.5
    assert (result.n_pixels > 300).all()


def test_sub_pixel_codes_fit_exactly():
    px, py, valid = decoded_maps(quantize=False, outlier_fraction=0.0)
    corners = np.array([[120.4, 100.6]])
    result = projector_corners(px, py, valid, corners, half_window=15)
    assert np.linalg.norm(result.points[0] - warp(corners)[0]) < 1e-3
    assert result.fit_rms[0] < 1e-3


def test_corner_without_decoded_pixels_is_dropped_with_a_reason():
    px, py, valid = decoded_maps()
    valid[:, 200:] = False
    result = projector_corners(px, py, valid, np.array([[100.0, 100.0], [260.0, 100.0], [-50.0, 10.0]]),
                               half_window=20)
    assert result.ok.tolist() == [True, False, False]
    assert "decoded pixels" in result.reason[1]
    assert np.isnan(result.points[1]).all()


def test_one_sided_samples_do_not_count():
    # Decoded pixels on one side of the corner only: the homography would extrapolate, so it is refused.
    px, py, valid = decoded_maps(outlier_fraction=0.0)
    valid[:] = False
    valid[60:140, 100:160] = True
    result = projector_corners(px, py, valid, np.array([[100.0, 100.0]]), half_window=30)
    assert not result.ok[0]
    assert "surround" in result.reason[0]


def test_mismatched_maps_are_refused():
    px, py, valid = decoded_maps()
    with pytest.raises(FacescanError, match="shape"):
        projector_corners(px[:-1], py, valid, np.array([[10.0, 10.0]]))
