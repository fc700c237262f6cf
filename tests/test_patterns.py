"""Pattern specs: OpenCV layout, binary-reflected Gray code, phase profiles, dict round trip and validation."""

import cv2
import numpy as np
import pytest

from facescan.acquisition.patterns import (PatternSpec, default_spec, generate_patterns, gray_decode, gray_encode,
                                  opencv_graycode_spec, parse_patterns)
from facescan.errors import FacescanError


def test_opencv_preset_matches_graycodepattern_generate():
    spec = opencv_graycode_spec(200, 120)
    ours = generate_patterns(spec)
    ok, theirs = cv2.structured_light.GrayCodePattern.create(200, 120).generate()
    theirs = np.array(theirs, dtype=np.float32) / 255.0
    assert spec.n_frames == len(theirs) + 2
    np.testing.assert_array_equal(ours[:len(theirs)], theirs)
    assert spec.white_index == len(theirs) and (ours[spec.white_index] == 1).all()
    assert spec.black_index == len(theirs) + 1 and (ours[spec.black_index] == 0).all()


def test_opencv_preset_1024x768_has_42_frames():
    spec = parse_patterns("opencv-graycode:1024x768")
    assert (spec.n_frames, spec.column_bits, spec.row_bits) == (42, 10, 10)


def test_gray_code_is_binary_reflected_and_invertible():
    n = np.arange(5000)
    g = gray_encode(n)
    assert (np.bitwise_count(g[1:] ^ g[:-1]) == 1).all()   # neighbours differ in exactly one bit
    np.testing.assert_array_equal(gray_decode(g), n)


def test_phase_frames_follow_the_documented_formula():
    spec = default_spec(64, 32, phase_steps=5, stripe=4)
    pats = generate_patterns(spec)
    x = np.arange(64)
    for n, k in enumerate(spec.phase_indices("columns")):
        np.testing.assert_allclose(pats[k, 3], 0.5 + 0.5 * np.cos(2 * np.pi * x / 8 - 2 * np.pi * n / 5), atol=1e-6)
    for n, k in enumerate(spec.phase_indices("rows")):
        np.testing.assert_allclose(pats[k, :, 7], 0.5 + 0.5 * np.cos(2 * np.pi * np.arange(32) / 8 - 2 * np.pi * n / 5),
                                   atol=1e-6)
    assert pats.dtype == np.float32 and pats.min() >= 0 and pats.max() <= 1
    assert len(spec.frame_names()) == spec.n_frames == len(pats)


def test_gray_stripes_of_phase_spec_are_stripe_wide():
    spec = default_spec(64, 32, stripe=8)
    pats = generate_patterns(spec)
    finest = pats[spec.gray_pairs("columns")[-1][0], 0]
    edges = np.flatnonzero(np.diff(finest)) + 1
    # Gray code's least significant bit runs 1, 2, 2, 2, ... codes wide: edges at 8, 24, 40, 56.
    np.testing.assert_array_equal(edges, [8, 24, 40, 56])
    index = gray_decode(sum(pats[i, 0].astype(np.int64) << (spec.column_bits - 1 - k)
                            for k, (i, _) in enumerate(spec.gray_pairs("columns"))))
    np.testing.assert_array_equal(index, np.arange(64) // 8)


def test_dict_round_trip_and_validation():
    spec = default_spec(640, 480, phase_steps=6)
    assert PatternSpec.from_dict(spec.to_dict()) == spec
    d = spec.to_dict()
    d["n_frames"] += 1
    with pytest.raises(FacescanError, match="inconsistent"):
        PatternSpec.from_dict(d)
    d = spec.to_dict()
    d["format_version"] = 99
    with pytest.raises(FacescanError, match="format_version"):
        PatternSpec.from_dict(d)
    with pytest.raises(FacescanError, match=">= 3"):
        PatternSpec(640, 480, stripe=8, phase_steps=2)
    with pytest.raises(FacescanError, match="power of two"):
        PatternSpec(640, 480, stripe=6)
    with pytest.raises(FacescanError, match="at least 4 px"):
        PatternSpec(640, 480, stripe=1, phase_steps=4)
    with pytest.raises(FacescanError, match="unknown pattern set"):
        parse_patterns("graycode-1024")
