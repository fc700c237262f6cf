"""Frames out of order: each kind of swap, a duplicate and a one-frame lag are refused naming the frames; sound captures pass."""

import numpy as np
import pytest

from facescan.acquisition.capture import example_calibration, read_capture, simulate_capture
from facescan.acquisition.frame_order import check_frame_order, order_problems
from facescan.acquisition.patterns import default_spec, opencv_graycode_spec, parse_patterns
from facescan.errors import FacescanError

SPEC = default_spec(1024, 768)


def sphere(spec, seed=0):
    return simulate_capture(example_calibration((200, 150)), spec, sphere=((0.0, 0.0, 600.0), 80.0),
                            supersample=1, rng=seed).frames


@pytest.fixture(scope="module")
def frames():
    return sphere(SPEC)


def swapped(frames, a, b):
    out = frames.copy()
    out[[a, b]] = out[[b, a]]
    return out


def test_sound_capture_passes(frames):
    assert order_problems(frames, SPEC) == []
    check_frame_order(frames, SPEC)


def test_pattern_swapped_with_its_inverse(frames):
    i, j = SPEC.gray_pairs("columns")[2]
    with pytest.raises(FacescanError, match=rf"#{i} \(gray_col_02\) and #{j} \(gray_col_02_inv\).*swapped"):
        check_frame_order(swapped(frames, i, j), SPEC)


def test_two_gray_bit_pairs_swapped(frames):
    (a, ai), (b, bi) = SPEC.gray_pairs("columns")[1], SPEC.gray_pairs("columns")[4]
    bad = swapped(swapped(frames, a, b), ai, bi)
    with pytest.raises(FacescanError, match=r"bit planes are out of order.*gray_col_01.*gray_col_04"):
        check_frame_order(bad, SPEC)


def test_two_phase_frames_swapped(frames):
    a, b = SPEC.phase_indices("columns")[1], SPEC.phase_indices("columns")[2]
    with pytest.raises(FacescanError, match=rf"#{a} \(phase_col_01\) and #{b} \(phase_col_02\).*swapped"):
        check_frame_order(swapped(frames, a, b), SPEC)


def test_duplicated_frame(frames):
    bad = frames.copy()
    k = SPEC.phase_indices("rows")[2]
    bad[k] = bad[k - 1]
    with pytest.raises(FacescanError, match=rf"#{k - 1} .* and #{k} .* the same image"):
        check_frame_order(bad, SPEC)



@pytest.mark.parametrize("preset", ["facescan-default:1024x768", "opencv-graycode:1024x768", "slstudio-gray:1024x768",
                                    "slstudio-2x3:1024x768", "facescan-multifreq:1024x768"])
def test_one_frame_lag_over_the_whole_sequence(preset):
    spec = parse_patterns(preset)
    good = sphere(spec, seed=3)
    assert order_problems(good, spec) == []
    # The camera delivers the previous exposure: slot k holds pattern k - 1, slot 0 the projector's idle black.
    lagged = np.concatenate([good[:1] * 0 + good.min(), good[:-1]])
    with pytest.raises(FacescanError, match="lag the patterns by one exposure"):
        check_frame_order(lagged, spec)


def test_slstudio_phase_frames_swapped():
    spec = parse_patterns("slstudio-2x3:1024x768")
    good = sphere(spec, seed=4)
    assert order_problems(good, spec) == []
    with pytest.raises(FacescanError, match=r"#0 \(phase_col_00\) and #2 \(phase_col_02\)"):
        check_frame_order(swapped(good, 0, 2), spec)


def test_slstudio_cue_frames_swapped():
    spec = parse_patterns("slstudio-2x3:1024x768")
    good = sphere(spec, seed=4)
    with pytest.raises(FacescanError, match=r"#3 \(cue_col_00\) and #4 \(cue_col_01\)"):
        check_frame_order(swapped(good, 3, 4), spec)


def test_slstudio_gray_bit_inverted():
    spec = parse_patterns("slstudio-gray:1024x768")
    good = sphere(spec, seed=5)
    bad = good.copy()
    k = spec.gray_pairs("columns")[3][0]
    bad[k] = good[spec.white_index] + good[spec.black_index] - good[k]   # the bit shown inverted
    with pytest.raises(FacescanError, match=rf"#{k} \(gray_col_03\) .* inverted"):
        check_frame_order(bad, spec)


def test_no_false_alarm_on_real_photographs(data_dir):
    for name in ("capture_0", "capture_1", "capture_2"):
        cap = read_capture(data_dir / "procam-graycode" / name, patterns="opencv-graycode:1024x768")
        assert order_problems(cap.frames, cap.spec) == [], name


def test_opencv_swap_is_caught_through_read_capture(tmp_path):
    import cv2

    spec = opencv_graycode_spec(1024, 768)
    good = sphere(spec, seed=6)
    i, j = spec.gray_pairs("rows")[3]
    bad = swapped(good, i, j)
    for k, f in enumerate(bad):
        cv2.imwrite(str(tmp_path / f"graycode_{k:02d}.png"), np.rint(f * 255).astype(np.uint8))
    with pytest.raises(FacescanError, match=rf"#{i} \(gray_row_03\) and #{j} \(gray_row_03_inv\)"):
        read_capture(tmp_path, patterns="opencv-graycode:1024x768")


@pytest.mark.parametrize("pair", [(1, 2), (4, 5)])
def test_slstudio_swap_in_either_set_is_not_called_a_lag(pair):
    spec = parse_patterns("slstudio-2x3:1024x768")
    good = sphere(spec, seed=4)
    with pytest.raises(FacescanError, match=rf"#{pair[0]} \(\w+\) and #{pair[1]} \(\w+\).*swapped") as caught:
        check_frame_order(swapped(good, *pair), spec)
    assert "lag" not in str(caught.value)


def test_multifreq_swap_in_the_middle_period_named():
    spec = parse_patterns("facescan-multifreq:1024x768")
    good = sphere(spec, seed=7)
    assert order_problems(good, spec) == []
    idx = spec.phase_sets("columns")[2][1]
    with pytest.raises(FacescanError, match=rf"#{idx[0]} \(\w+\) and #{idx[2]} \(\w+\).*swapped"):
        check_frame_order(swapped(good, idx[0], idx[2]), spec)
