"""Camera and projector models: the noise, quantization and response they claim, reproducibly."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.sim.camera_model import CameraModel, ProjectorResponse, gaussian_blur


@pytest.mark.parametrize("level", [0.05, 0.3, 0.7])
def test_noise_std_and_mean_match_the_model(level):
    camera = CameraModel(bit_depth=12, exposure=1.0, full_well_e=8000.0, read_noise_e=10.0)
    radiance = np.full((400, 400), level, np.float32)
    codes = camera.capture(radiance, rng=np.random.default_rng(0)).astype(np.float64)
    expected_mean = level * camera.max_code
    assert codes.mean() == pytest.approx(expected_mean, rel=2e-3, abs=0.05)
    predicted = float(camera.noise_std_dn(np.float32(level)))
    assert codes.std() == pytest.approx(predicted, rel=0.03)
    # Shot noise dominates and scales as sqrt(signal): not a constant.
    assert predicted > camera.read_noise_e * camera.dn_per_electron * 2


def test_exact_poisson_has_poisson_variance():
    camera = CameraModel(bit_depth=16, exposure=1.0, full_well_e=1000.0, read_noise_e=0.0, exact_poisson=True)
    codes = camera.capture(np.full((300, 300), 0.02, np.float32), rng=np.random.default_rng(1))
    electrons = codes.astype(np.float64) / camera.dn_per_electron
    assert electrons.mean() == pytest.approx(20.0, rel=0.02)
    assert electrons.var() == pytest.approx(20.0, rel=0.05)
    assert np.allclose(electrons, np.round(electrons), atol=0.02)  # whole electrons


@pytest.mark.parametrize("bits", [8, 10, 12])
def test_bit_depth_and_clipping(bits):
    camera = CameraModel(bit_depth=bits, read_noise_e=0.0)
    ramp = np.linspace(0.0, 2.0, 1000, dtype=np.float32).reshape(10, 100)
    codes = camera.capture(ramp, rng=np.random.default_rng(2))
    assert codes.dtype == np.uint16
    assert codes.max() == 2 ** bits - 1 and codes.min() == 0
    assert (codes[ramp * camera.exposure >= 1.05] == 2 ** bits - 1).all()


def test_gamma_is_undone_by_to_linear():
    camera = CameraModel(gamma=2.2, bit_depth=12, read_noise_e=0.0, full_well_e=1e6, exposure=1.0)
    radiance = np.linspace(0.05, 0.9, 500, dtype=np.float32)
    codes = camera.capture(radiance, rng=np.random.default_rng(3))
    linear = camera.to_linear(codes)
    np.testing.assert_allclose(linear, radiance, rtol=0.01, atol=1e-3)
    # And the output really is non-linear: mid-gray codes sit above half scale.
    mid = camera.capture(np.float32(0.25), rng=np.random.default_rng(4))
    assert mid > 0.5 * camera.max_code


def test_reproducible_from_the_seed():
    camera = CameraModel()
    radiance = np.random.default_rng(5).random((60, 80)).astype(np.float32)
    a = camera.capture(radiance, rng=np.random.default_rng(42))
    b = camera.capture(radiance, rng=np.random.default_rng(42))
    c = camera.capture(radiance, rng=np.random.default_rng(43))
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_black_offset_lifts_dark_pixels():
    camera = CameraModel(black_offset_dn=16.0, read_noise_e=0.0)
    assert camera.capture(np.zeros((4, 4), np.float32), rng=np.random.default_rng(0)).min() == 16
    np.testing.assert_allclose(camera.to_linear(np.array([16, camera.max_code])), [0.0, 1.0])


def test_projector_response_black_level_gamma():
    response = ProjectorResponse(black_level=0.02, gamma=2.0)
    out = response.emit(np.array([[0.0, 0.5, 1.0, 1.5]], np.float32).repeat(3, axis=0))
    np.testing.assert_allclose(out[0], [0.02, 0.02 + 0.98 * 0.25, 1.0, 1.0], rtol=1e-6)


def test_projector_blur_keeps_the_mean_and_softens_edges():
    response = ProjectorResponse(blur_px=1.0, supersample=2)
    rng = np.random.default_rng(6)
    image = (rng.random((40, 50)) > 0.5).astype(np.float32)
    out = response.emit(image)
    assert out.shape == (80, 100)
    assert out.mean() == pytest.approx(image.mean(), abs=0.01)
    assert 0.0 < out.min() and out.max() < 1.0  # no crisp texel survives a 1 px blur


def test_separable_patterns_take_the_same_values_as_the_general_path():
    response = ProjectorResponse(blur_px=0.5, supersample=2, gamma=1.5, black_level=0.01)
    x = np.arange(64)
    stripes = np.tile(0.5 + 0.5 * np.cos(2 * np.pi * x / 16), (48, 1)).astype(np.float32)
    for pattern in (stripes, np.ascontiguousarray(stripes[:, :48].T)):
        fast = response.emit(pattern)
        slow = gaussian_blur(np.repeat(np.repeat(response._response(pattern), 2, 0), 2, 1), 1.0)
        np.testing.assert_allclose(fast, slow, atol=1e-6)


@pytest.mark.parametrize("kwargs, match", [
    ({"bit_depth": 7}, "bit depth"), ({"bit_depth": 17}, "bit depth"), ({"exposure": 0.0}, "exposure"),
    ({"full_well_e": 1.0}, "full well"), ({"read_noise_e": -1.0}, "read noise"), ({"gamma": 0.0}, "gamma"),
    ({"black_offset_dn": 1000.0}, "black offset"),
])
def test_bad_camera_settings(kwargs, match):
    with pytest.raises(FacescanError, match=match):
        CameraModel(**kwargs)


@pytest.mark.parametrize("kwargs, match", [
    ({"black_level": 0.6}, "black level"), ({"gamma": 9.0}, "gamma"), ({"blur_px": -1.0}, "blur"),
    ({"supersample": 0}, "supersample"), ({"supersample": 1.5}, "supersample"),
])
def test_bad_projector_settings(kwargs, match):
    with pytest.raises(FacescanError, match=match):
        ProjectorResponse(**kwargs)


def test_bad_frames_are_refused():
    with pytest.raises(FacescanError, match="NaN"):
        CameraModel().capture(np.array([[np.nan]], np.float32), rng=np.random.default_rng(0))
    with pytest.raises(FacescanError, match="2-D"):
        ProjectorResponse().emit(np.zeros((2, 3, 4)))
