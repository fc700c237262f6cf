"""Matcher registry, signature checks, learned metrics (LDA/PCA), fusion and dissimilarity matrices."""

import math

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm, Signature
from facescan.recognition.composite_matchers import LearnedMatcher
from facescan.recognition.matchers import MATCHERS, default_matcher, dissimilarity_matrix, get_matcher


def blob_form(rng, scale=(30.0, 27.0, 9.0), n=300, space="r3"):
    pts = rng.normal(size=(n, 3)) * scale
    pts[:, 2] += 0.01 * (pts[:, 0] ** 2 - pts[:, 1] ** 2)
    order = np.argsort(pts[:, 0])
    faces = np.stack([order[:-2], order[1:-1], order[2:]], 1)
    nose = int(np.argmax(pts[:, 2] - 0.01 * (pts ** 2).sum(1)))
    sellion = int(np.argmax(pts[:, 1]))
    return CanonicalForm(points=pts, faces=faces, space=space, radius=math.inf, surface_points=pts,
                         landmarks={"nose_tip": nose, "sellion": sellion})


def test_registry_names_and_defaults():
    assert {"moments", "moments-mesh", "aligned", "rigid-icp", "s3-moments", "sh-alm", "sh-band"} <= set(MATCHERS)
    for name in MATCHERS:
        m = get_matcher(name)
        # the Matcher protocol (registered matchers from other modules may duck-type it rather than subclass)
        assert all(callable(getattr(m, a, None)) for a in ("signature", "dissimilarity", "fit")) and m.name == name
        assert m.space in ("r3", "s3", "s2", "rigid")
    for method in ("r3", "rigid", "s3", "s2"):
        assert get_matcher(default_matcher(method)).space == method
    assert get_matcher("lda:sh-alm").trainable and not get_matcher("moments").trainable
    fused = get_matcher("fusion:moments-mesh*2+aligned")
    assert fused.name == "fusion:moments-mesh*2+aligned" and fused.weights == [2.0, 1.0]


def test_registry_errors():
    with pytest.raises(FacescanError, match="unknown matcher 'best'"):
        get_matcher("best")
    with pytest.raises(FacescanError, match="at least two"):
        get_matcher("fusion:moments")
    with pytest.raises(FacescanError, match="bad fusion weight"):
        get_matcher("fusion:moments*x+aligned")
    with pytest.raises(FacescanError, match="share one space"):
        get_matcher("fusion:moments+sh-alm")
    with pytest.raises(FacescanError, match="unknown method"):
        default_matcher("r4")
    with pytest.raises(FacescanError, match="order"):
        get_matcher("moments", order=0)


def test_signature_mismatches_are_refused():
    rng = np.random.default_rng(0)
    form = blob_form(rng)
    a = get_matcher("moments").signature(form)
    b = get_matcher("moments", order=3).signature(form)
    with pytest.raises(FacescanError, match="different options"):
        get_matcher("moments").dissimilarity(a, b)
    with pytest.raises(FacescanError, match="made by matcher 'moments'"):
        get_matcher("moments-mesh").dissimilarity(a, a)
    with pytest.raises(FacescanError, match="compares s2 canonical forms"):
        get_matcher("sh-alm").signature(form)
    with pytest.raises(FacescanError, match="CanonicalForm"):
        get_matcher("moments").signature(np.zeros((3, 3)))


def test_signatures_survive_save_and_load(tmp_path):
    rng = np.random.default_rng(1)
    forms = [blob_form(rng), blob_form(rng)]
    for name in ("moments", "moments-mesh", "aligned", "rigid-icp"):
        m = get_matcher(name)
        a, b = (m.signature(f) for f in forms)
        a2 = Signature.load(a.save(tmp_path / f"{name}-a.npz"))
        b2 = Signature.load(b.save(tmp_path / f"{name}-b.npz"))
        assert m.dissimilarity(a2, b2) == pytest.approx(m.dissimilarity(a, b), rel=1e-9, abs=1e-12)
        assert m.dissimilarity(a2, a) == pytest.approx(0.0, abs=1e-9)


def test_moments_fall_back_to_the_48_frame_search_without_landmarks():
    rng = np.random.default_rng(2)
    form = blob_form(rng)
    bare = CanonicalForm(points=form.points, faces=form.faces, space="r3", radius=math.inf,
                         surface_points=form.surface_points)
    m = get_matcher("moments-mesh")
    s, s_bare = m.signature(form), m.signature(bare)
    assert s.meta["alignment"] == "landmarks" and s_bare.meta["alignment"] == "pca"
    with pytest.raises(FacescanError, match="aligned differently"):
        m.dissimilarity(s, s_bare)
    q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    moved = CanonicalForm(points=form.points @ q.T + 5, faces=form.faces, space="r3", radius=math.inf,
                          surface_points=form.surface_points)
    assert m.dissimilarity(s_bare, m.signature(moved)) < 1e-12


CENTRES = np.random.default_rng(42).normal(size=(6, 2)) * 3.0  # the subjects' identities


def synthetic_signatures(rng, name, per_subject=8, dim=20):
    """Vectors whose identity lives in 2 dims drowned by a large nuisance in the others."""
    centres = CENTRES
    sigs, labels = [], []
    for s in range(len(centres)):
        for _ in range(per_subject):
            v = rng.normal(size=dim) * 10.0
            v[:2] = centres[s] + rng.normal(size=2) * 0.1
            sigs.append(Signature(name, v, meta=dict(options={})))
            labels.append(s)
    return sigs, np.array(labels)


def rank1_error(D, probe_labels, gallery_labels):
    return float(np.mean(gallery_labels[D.argmin(1)] != probe_labels))


def test_lda_learns_the_discriminative_directions():
    rng = np.random.default_rng(3)
    train, ytrain = synthetic_signatures(rng, "lda:sh-band", per_subject=40)
    test, ytest = synthetic_signatures(np.random.default_rng(4), "lda:sh-band")
    m = get_matcher("lda:sh-band")
    with pytest.raises(FacescanError, match="must be fitted"):
        m.dissimilarity(train[0], train[1])
    m.fit(train, ytrain)
    # on new vectors of the training subjects: half as gallery, half as probes
    gallery = [s for i, s in enumerate(test) if i % 8 == 0]
    probes = [s for i, s in enumerate(test) if i % 8 != 0]
    D = dissimilarity_matrix(m, probes, gallery)
    raw = get_matcher("sh-band")
    raw_D = np.array([[((p.values - g.values) ** 2).sum() for g in gallery] for p in probes])
    labels_p, labels_g = ytest[[i % 8 != 0 for i in range(len(test))]], ytest[::8]
    assert rank1_error(D, labels_p, labels_g) < 0.1 < rank1_error(raw_D, labels_p, labels_g)
    assert D[0, 0] == pytest.approx(m.dissimilarity(probes[0], gallery[0]))
    with pytest.raises(FacescanError, match="at least 2 subjects"):
        get_matcher("lda:sh-band").fit(train[:3], [0, 0, 0])
    with pytest.raises(FacescanError, match="labels"):
        get_matcher("lda:sh-band").fit(train[:3], [0, 1])
    pca = LearnedMatcher("pca", raw, variance=0.5)
    pca.fit([Signature("pca:sh-band", s.values, s.meta) for s in train], ytrain)
    assert pca.projection.shape[1] < 20


def test_fusion_z_normalizes_components():
    rng = np.random.default_rng(5)
    forms = [blob_form(rng, scale=(30 + 2 * (i // 3), 27, 9)) for i in range(9)]  # 3 subjects x 3 samples
    labels = np.repeat([0, 1, 2], 3)
    fused = get_matcher("fusion:moments-mesh+moments")
    sigs = [fused.signature(f) for f in forms]
    with pytest.raises(FacescanError, match="must be fitted"):
        fused.dissimilarity(sigs[0], sigs[1])
    unfitted = dissimilarity_matrix(fused, sigs, sigs)
    parts = fused.component_matrices(sigs, sigs)
    def robust(x, axis=None):
        med = np.median(x, axis=axis, keepdims=axis is not None)
        return med, 1.4826 * np.median(np.abs(x - med), axis=axis, keepdims=axis is not None)
    expected = sum((p - robust(p, 1)[0]) / robust(p, 1)[1] for p in parts)
    np.testing.assert_allclose(unfitted, expected)
    with pytest.raises(FacescanError, match=">= 3 gallery"):
        dissimilarity_matrix(fused, sigs, sigs[:2])
    fused.fit(sigs, labels)
    impostor = labels[:, None] != labels[None, :]
    fitted = dissimilarity_matrix(fused, sigs, sigs)
    expected = sum((p - robust(p[impostor])[0]) / robust(p[impostor])[1] for p in parts)
    np.testing.assert_allclose(fitted, expected)
    assert fused.dissimilarity(sigs[0], sigs[4]) == pytest.approx(fitted[0, 4])


def test_generic_dissimilarity_matrix_matches_pairwise_calls():
    rng = np.random.default_rng(6)
    forms = [blob_form(rng) for _ in range(3)]
    m = get_matcher("aligned", points=200)
    sigs = [m.signature(f) for f in forms]
    D = dissimilarity_matrix(m, sigs[:2], sigs)
    assert D.shape == (2, 3) and D[0, 0] == 0 and D[1, 1] == 0
    assert D[0, 2] == pytest.approx(m.dissimilarity(sigs[0], sigs[2]))


def test_worker_processes_score_with_the_matchers_options():
    """parallel_dissimilarity_matrix sends the matcher itself (not its name) to the workers: options survive."""
    import pickle

    from facescan.evaluation.parallel import parallel_dissimilarity_matrix
    rng = np.random.default_rng(8)
    forms = [blob_form(rng, n=120) for _ in range(20)]
    m = get_matcher("aligned", points=80, trim=0.5, iterations=4, coarse_iterations=2)
    sigs = [m.signature(f) for f in forms]
    serial = dissimilarity_matrix(m, sigs, sigs[:10])
    copy = pickle.loads(pickle.dumps(m))
    assert copy.options == m.options and "_cache" not in copy.__dict__  # caches stay behind
    assert dissimilarity_matrix(copy, sigs[:2], sigs[:3]) == pytest.approx(serial[:2, :3])
    parallel = parallel_dissimilarity_matrix(m, sigs, sigs[:10], processes=2)
    np.testing.assert_allclose(parallel, serial)
    default = dissimilarity_matrix(get_matcher("aligned", points=80, iterations=4, coarse_iterations=2), sigs[:5],
                                   [s for s in sigs[:10]])
    assert not np.allclose(default, serial[:5])  # the trim option matters, so the test can tell
