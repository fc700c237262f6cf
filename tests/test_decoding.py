"""Decoder: round trips through an identity camera, each rejection test, engines agree, OpenCV agreement."""

import cv2
import numpy as np
import pytest

from facescan.acquisition.capture import read_capture
from facescan.acquisition.decoding import (REASON_CONTRAST, REASON_MODULATION, REASON_OUTLIER, REASON_SHADOW, decode)
from facescan.acquisition.patterns import PatternSpec, default_spec, generate_patterns, opencv_graycode_spec
from facescan.errors import FacescanError


def identity_camera(spec, *, noise=0.01, gain=0.8, offset=0.05, seed=0):
    """Frames seen by a camera whose pixel (r, c) sees projector pixel (r, c) exactly, plus noise."""
    rng = np.random.default_rng(seed)
    pats = generate_patterns(spec)
    return (offset + gain * pats + rng.normal(0, noise, pats.shape)).astype(np.float32)


def projector_grid(spec):
    return np.meshgrid(np.arange(spec.projector_width), np.arange(spec.projector_height))


@pytest.mark.parametrize("spec", [opencv_graycode_spec(160, 96), PatternSpec(160, 96, stripe=2)],
                         ids=["opencv", "stripe2"])
def test_gray_round_trip_every_pixel_decodes_to_itself(spec):
    d = decode(identity_camera(spec), spec)
    X, Y = projector_grid(spec)
    assert d.valid.all()
    s = spec.stripe
    np.testing.assert_array_equal(d.proj_x, (X // s) * s + (s - 1) / 2)
    np.testing.assert_array_equal(d.proj_y, (Y // s) * s + (s - 1) / 2)


@pytest.mark.parametrize("steps", [4, 6])
def test_phase_round_trip_subpixel(steps):
    spec = default_spec(160, 96, stripe=4, phase_steps=steps)
    d = decode(identity_camera(spec, noise=0.005), spec)
    X, Y = projector_grid(spec)
    assert d.valid.all()
    assert np.abs(d.proj_x - X).max() < 0.1
    assert np.abs(d.proj_y - Y).max() < 0.1


def test_phase_fixes_gray_border_errors():
    """Blurred patterns put Gray borders in the wrong stripe; the phase must bring every pixel back."""
    spec = default_spec(256, 64, stripe=8, phase_steps=4)
    pats = generate_patterns(spec)
    rng = np.random.default_rng(3)
    # Blur plus a shift of the Gray images only: their borders land 2 px late, the phase is unshifted.
    gray = np.arange(spec.white_index)
    blurred = pats.copy()
    blurred[gray] = np.roll(np.stack([cv2.GaussianBlur(p, (0, 0), 1.5) for p in pats[gray]]), 2, axis=2)
    frames = 0.05 + 0.8 * blurred + rng.normal(0, 0.003, pats.shape).astype(np.float32)
    d = decode(frames, spec, min_neighbours=0)
    X, _ = projector_grid(spec)
    inside = (X >= 8) & (X < 248)
    assert d.diagnostics["gray_fixed_x"][inside].any()
    assert d.valid_x[inside].all()
    assert np.abs(d.proj_x - X)[inside].max() < 0.1


def test_numba_and_numpy_engines_agree():
    spec = default_spec(128, 64, stripe=4, phase_steps=4)
    frames = identity_camera(spec, noise=0.03, seed=5)
    a, b = decode(frames, spec), decode(frames, spec, engine="numpy")
    np.testing.assert_array_equal(a.valid, b.valid)
    np.testing.assert_allclose(a.proj_x[a.valid], b.proj_x[b.valid], atol=1e-3)
    np.testing.assert_array_equal(a.diagnostics["reason"], b.diagnostics["reason"])


def test_shadow_contrast_and_modulation_rejection():
    spec = default_spec(128, 64, stripe=4, phase_steps=4)
    frames = identity_camera(spec, noise=0.003)
    frames[:, 0:10, 0:20] = 0.05                          # shadow: no projector light at all
    pairs = spec.gray_pairs("columns")
    i, j = pairs[2]
    frames[i, 20:30, 30:50] = frames[j, 20:30, 30:50] = 0.45   # Gray bits 2 and 3 unreadable: two weak bits
    i, j = pairs[3]
    frames[i, 20:30, 30:50] = frames[j, 20:30, 30:50] = 0.45
    frames[spec.phase_indices("columns"), 40:50, 60:80] = 0.45  # flat phase images: no modulation
    d = decode(frames, spec)
    reason = d.diagnostics["reason"]
    assert (reason[0:10, 0:20] & REASON_SHADOW).all() and not d.valid[0:10, 0:20].any()
    assert (reason[20:30, 30:50] & REASON_CONTRAST).all() and not d.valid_x[20:30, 30:50].any()
    assert (reason[40:50, 60:80] & REASON_MODULATION).all() and not d.valid_x[40:50, 60:80].any()
    rest = np.ones_like(d.valid)
    rest[0:12, 0:22] = rest[18:32, 28:52] = rest[38:52, 58:82] = False
    assert d.valid[rest].all()
    counts = d.diagnostics["counts"]
    assert counts["shadow"] == 200 and counts["modulation"] >= 200


def test_isolated_outlier_is_rejected():
    spec = opencv_graycode_spec(128, 64)
    frames = identity_camera(spec, noise=0.003)
    i, j = spec.gray_pairs("columns")[0]
    frames[[i, j], 30, 40] = frames[[j, i], 30, 40]      # flip the MSB of one pixel: 64+ columns off
    d = decode(frames, spec)
    assert not d.valid[30, 40] and d.diagnostics["reason"][30, 40] & REASON_OUTLIER
    assert d.valid.sum() == d.valid.size - 1
    assert not decode(frames, spec, min_neighbours=0).diagnostics["reason"][30, 40]


def test_wrong_frame_count_is_refused():
    spec = opencv_graycode_spec(64, 32)
    with pytest.raises(FacescanError, match="K = 24"):
        decode(np.zeros((25, 10, 10), np.float32), spec)


def test_agrees_with_opencv_getprojpixel_on_real_photographs(data_dir):
    cap = read_capture(data_dir / "procam-graycode" / "capture_1", patterns="opencv-graycode:1024x768")
    d = decode(cap.frames, cap.spec)
    images = [np.rint(f * 255).astype(np.uint8) for f in cap.frames[:40]]
    pattern = cv2.structured_light.GrayCodePattern.create(1024, 768)
    rng = np.random.default_rng(0)
    H, W = d.valid.shape
    ys, xs = rng.integers(0, H, 4000), rng.integers(0, W, 4000)
    both = agree = 0
    for x, y in zip(xs, ys):
        error, (px, py) = pattern.getProjPixel(images, int(x), int(y))
        if not error and d.valid[y, x]:
            both += 1
            agree += (d.proj_x[y, x] == px) and (d.proj_y[y, x] == py)
    assert both > 1000, "too few pixels decoded by both to compare"
    assert agree / both >= 0.999
    assert d.valid.mean() > 0.3   # OpenCV itself calls ~44 % of this capture valid
