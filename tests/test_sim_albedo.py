"""Per-vertex albedo: reproducible, darker lips and brows, modest per-subject variation, one shared albedo."""

import numpy as np

from facescan.sim.albedo import brow_weight, lip_weight, shared_albedo, subject_albedo


def _cheek(model):
    v = model.neutral
    return model.region_mask("face") & (np.abs(v[:, 0] - 45) < 8) & (np.abs(v[:, 1] + 5) < 8) & (v[:, 2] > 60)


def test_albedo_is_reproducible_and_in_range(face_model):
    a, b = subject_albedo(face_model, 11), subject_albedo(face_model, 11)
    assert a.shape == (len(face_model.neutral),) and a.dtype == np.float32
    np.testing.assert_array_equal(a, b)
    assert 0.0 <= a.min() and a.max() <= 1.0
    assert not np.array_equal(a, subject_albedo(face_model, 12))


def test_lips_and_brows_are_darker_than_cheeks(face_model):
    albedo = subject_albedo(face_model, 5)
    lips, brows = lip_weight(face_model) > 0.9, brow_weight(face_model, 8.0) > 0.9
    assert lips.sum() > 200 and brows.sum() > 50
    cheek = albedo[_cheek(face_model)].mean()
    assert albedo[lips].mean() < 0.85 * cheek
    assert albedo[brows].mean() < 0.75 * cheek


def test_subject_variation_is_modest_and_shared_albedo_is_one(face_model):
    cheeks = [subject_albedo(face_model, s)[_cheek(face_model)].mean() for s in range(8)]
    assert 0.02 < np.ptp(cheeks) < 0.2  # tones differ, but not as an identity code
    np.testing.assert_array_equal(shared_albedo(face_model), shared_albedo(face_model))


def test_twins_share_tone_but_not_marks(face_model):
    original = subject_albedo(face_model, 1)
    twin = subject_albedo(face_model, 2, tone_seed=1)
    face = face_model.region_mask("face")
    # Same tone up to the +-3 % blotches and the marks, which are the twin's own.
    assert abs(np.median(original[face]) - np.median(twin[face])) < 0.015
    assert not np.array_equal(original, twin)
