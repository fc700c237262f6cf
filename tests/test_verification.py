"""Verification calibrated once: cohort s-norm scores, thresholds at a stated FAR, cross-fitted calibration, files."""

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.face_code import fit_projection, project_codes
from facescan.recognition.verification import (DEFAULT_FAR, Verifier, calibrate_verifier, load_verifier, snorm_scores,
                                               verifier_path)


def clustered(rng, subjects, per_subject, dim=40, spread=0.6):
    """Raw vectors of `subjects` classes (per_subject each, the first of each marked neutral)."""
    centres = rng.normal(size=(subjects, dim))
    x = np.repeat(centres, per_subject, 0) + spread * rng.normal(size=(subjects * per_subject, dim))
    labels = np.repeat(np.arange(subjects), per_subject)
    neutral = np.tile(np.arange(per_subject) == 0, subjects)
    return x, labels, neutral


def encoder(x, labels):
    mean, projection, _ = fit_projection(x, labels, pca_dims=30)
    return lambda r: project_codes(r, mean, projection)


def test_snorm_is_symmetric_and_independent_of_the_other_enrolled():
    rng = np.random.default_rng(0)
    codes = project_codes(rng.normal(size=(12, 8)), np.zeros(8), np.eye(8))
    cohort = codes[6:]
    s = snorm_scores(codes[:3], codes[3:6], cohort)
    np.testing.assert_allclose(s, snorm_scores(codes[3:6], codes[:3], cohort).T)
    # a claim's score does not depend on who else is enrolled (the gallery is never the cohort)
    np.testing.assert_allclose(s[:, :1], snorm_scores(codes[:3], codes[3:4], cohort), rtol=1e-6)


def test_threshold_for_far_holds_on_new_people():
    rng = np.random.default_rng(1)
    x, labels, neutral = clustered(rng, 45, 12)
    fit = encoder
    deployed = fit(x, labels)
    verifier = calibrate_verifier(x, labels, neutral, fit, folds=3, cohort_codes=deployed(x[neutral]))
    threshold = verifier.threshold_for_far(0.01)
    assert (verifier.impostor_scores >= threshold).mean() <= 0.01
    assert verifier.default_threshold == verifier.threshold_for_far(DEFAULT_FAR) > threshold
    # new people from the same population: the false-accept rate stays near the stated one
    new_x, new_labels, new_neutral = clustered(np.random.default_rng(2), 40, 12)
    codes = deployed(new_x)
    s = verifier.scores(codes[~new_neutral], codes[new_neutral])
    same = new_labels[~new_neutral][:, None] == new_labels[new_neutral][None, :]
    far = (s[~same] >= threshold).mean()
    assert 0.01 / 3 <= far <= 0.01 * 3
    assert (s[same] >= threshold).mean() > 0.5  # and most true claims pass
    accepted, score, used = verifier.verify(codes[1], codes[0], far=0.01)
    assert used == threshold and accepted == (score >= threshold)


def test_threshold_errors():
    verifier = Verifier(np.eye(4, dtype=np.float32), np.linspace(-3, 3, 500), np.linspace(2, 6, 100))
    with pytest.raises(FacescanError, match="too few"):
        verifier.threshold_for_far(1e-4)
    with pytest.raises(FacescanError, match=r"in \(0, 1\)"):
        verifier.threshold_for_far(1.5)
    with pytest.raises(FacescanError, match="4-dimensional"):
        verifier.scores(np.ones((1, 5)), np.ones((1, 5)))


def test_saved_verifier_loads_the_same_and_bad_files_are_refused(tmp_path):
    rng = np.random.default_rng(3)
    verifier = Verifier(rng.normal(size=(5, 6)), rng.normal(size=2000), rng.normal(3, 1, size=300), meta=dict(folds=3))
    path = verifier.save(verifier_path(tmp_path / "model.npz"))
    assert path.name == "model.verifier.npz"
    again = load_verifier(path)
    np.testing.assert_array_equal(again.cohort, verifier.cohort)
    assert again.threshold_for_far(0.01) == verifier.threshold_for_far(0.01) and again.meta == dict(folds=3)
    with pytest.raises(FacescanError, match="no verifier calibration"):
        load_verifier(tmp_path / "absent.npz")
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(FacescanError, match="not a verifier calibration"):
        load_verifier(tmp_path / "junk.npz")
    np.savez(tmp_path / "other.npz", header=np.array('{"format": "something-else", "format_version": 1}'),
             cohort=np.eye(3), impostor_scores=np.ones(3), genuine_scores=np.ones(3))
    with pytest.raises(FacescanError, match="expected 'facescan-code-verifier'"):
        load_verifier(tmp_path / "other.npz")


def test_twin_claims_are_kept_apart_and_snorm_is_available():
    rng = np.random.default_rng(4)
    x, labels, neutral = clustered(rng, 30, 10)
    # subjects 27..29 are near copies of 0..2: twins
    for a, b in ((0, 27), (1, 28), (2, 29)):
        x[labels == b] = x[labels == a] + 0.3 * rng.normal(size=x[labels == a].shape)
    twins = {0: 27, 27: 0, 1: 28, 28: 1, 2: 29, 29: 2}
    deployed = encoder(x, labels)
    for normalization in ("cosine", "snorm"):
        verifier = calibrate_verifier(x, labels, neutral, encoder, cohort_codes=deployed(x[neutral]), twins=twins,
                                      normalization=normalization)
        assert verifier.normalization == normalization and verifier.twin_scores.size > 0
        # twins score like the same person, far above unrelated impostors, and do not set the FAR threshold
        assert np.median(verifier.twin_scores) > np.quantile(verifier.impostor_scores, 0.99)
        assert (verifier.impostor_scores >= verifier.threshold_for_far(0.01)).mean() <= 0.01
    with pytest.raises(FacescanError, match="unknown verification score"):
        Verifier(np.eye(4), np.ones(3), np.ones(3), normalization="tnorm")
