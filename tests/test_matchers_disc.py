"""Geodesic-disc matchers: the stable core around the nose tip, its re-embedding, and their errors."""

import math

import numpy as np
import pytest

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.recognition.alignment import random_isometry
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.geodesics import all_pairs
from facescan.recognition.matchers import get_matcher
from facescan.recognition.regions import disc_form, geodesic_disc
from facescan.recognition.smacof import embed_euclidean


def bump_surface(half_width=70.0, spacing=4.0, height=20.0, skew=0.0):
    """A nose-like Gaussian bump on a square grid (mm): vertices, faces, nose-tip and sellion indices."""
    ticks = np.arange(-half_width, half_width + 1e-9, spacing)
    x, y = np.meshgrid(ticks, ticks)
    z = height * np.exp(-(x ** 2 + (1 + skew) * y ** 2) / 800.0) + 0.002 * x * y
    vertices = np.stack([x.ravel(), y.ravel(), z.ravel()], 1)
    w = len(ticks)
    i, j = np.meshgrid(np.arange(w - 1), np.arange(w - 1))
    a = (j * w + i).ravel()
    faces = np.concatenate([np.stack([a, a + 1, a + w + 1], 1), np.stack([a, a + w + 1, a + w], 1)])
    nose = int(np.argmin(x.ravel() ** 2 + y.ravel() ** 2))
    sellion = int(np.argmin(x.ravel() ** 2 + (y.ravel() - 28.0) ** 2))
    return vertices, faces, nose, sellion


def bump_form(half_width=70.0, spacing=4.0, height=20.0, skew=0.0):
    """The bump embedded by SMACOF: a small face stand-in."""
    vertices, faces, nose, sellion = bump_surface(half_width, spacing, height, skew)
    D = all_pairs(Surface(vertices=vertices, faces=faces))
    points = embed_euclidean(D, iterations=40).points
    return CanonicalForm(points=points, faces=faces, space="r3", radius=math.inf, surface_points=vertices,
                         landmarks={"nose_tip": nose, "sellion": sellion})


def moved(form, seed, *, reflect):
    rng = np.random.default_rng(seed)
    q, t = random_isometry(3, rng, reflect=reflect)
    return CanonicalForm(points=form.points @ q.T + t, faces=form.faces, space="r3", radius=math.inf,
                         surface_points=form.surface_points @ q.T + t, landmarks=form.landmarks)


@pytest.fixture(scope="module")
def bumps():
    return dict(small=bump_form(half_width=62.0), large=bump_form(half_width=78.0), other=bump_form(skew=0.6))


def test_disc_holds_the_vertices_within_the_radius(bumps):
    form = bumps["small"]
    keep = geodesic_disc(form, 40.0)
    planar = np.linalg.norm(form.surface_points[:, :2] - form.surface_points[form.landmarks["nose_tip"], :2], axis=1)
    # geodesic >= planar distance on a height field, and the bump adds < 15 % to radial paths
    assert set(keep) <= set(np.flatnonzero(planar <= 40.0 + 1e-6))
    assert set(np.flatnonzero(planar <= 34.0)) <= set(keep)
    sub = disc_form(form, 40.0, reembed=False)
    assert len(sub.points) == len(keep) and sub.faces.max() < len(keep) and len(sub.faces) > len(keep)
    assert sub.landmarks["nose_tip"] == int(np.searchsorted(keep, form.landmarks["nose_tip"]))


def test_disc_keeps_a_far_sellion_for_the_frame(bumps):
    form = bumps["small"]
    keep = geodesic_disc(form, 20.0)  # the sellion is ~30 mm away
    assert form.landmarks["sellion"] in keep
    assert "sellion" in disc_form(form, 20.0, reembed=False).landmarks


@pytest.mark.parametrize("name", ["disc", "aligned-core", "disc-moments"])
def test_disc_signature_is_invariant_to_motion_and_mirroring(bumps, name):
    m = get_matcher(name, core_radius=45.0)
    form = bumps["small"]
    a = m.signature(form)
    same = [m.dissimilarity(a, m.signature(moved(form, seed, reflect=seed % 2 == 1))) for seed in range(2)]
    other = m.dissimilarity(a, m.signature(bumps["other"]))
    assert max(same) < 0.1 * other, (same, other)


def test_reembedded_disc_ignores_the_mask_border(bumps):
    """The same skin cropped with a wider border: the re-embedded disc barely moves; the whole form moves more."""
    disc = get_matcher("disc", core_radius=45.0)
    whole = get_matcher("aligned")
    d_disc = disc.dissimilarity(disc.signature(bumps["small"]), disc.signature(bumps["large"]))
    d_other = disc.dissimilarity(disc.signature(bumps["small"]), disc.signature(bumps["other"]))
    d_whole = whole.dissimilarity(whole.signature(bumps["small"]), whole.signature(bumps["large"]))
    assert d_disc < 0.25 * d_other, (d_disc, d_other)
    assert d_disc < d_whole, (d_disc, d_whole)


def test_disc_errors(bumps):
    form = bumps["small"]
    with pytest.raises(FacescanError, match="core radius must be > 0"):
        geodesic_disc(form, 0.0)
    with pytest.raises(FacescanError, match="within 1 mm of the nose tip"):
        geodesic_disc(form, 1.0)
    bare = CanonicalForm(points=form.points, faces=form.faces, space="r3", radius=math.inf,
                         surface_points=form.surface_points, landmarks={})
    with pytest.raises(FacescanError, match="nose tip"):
        get_matcher("disc").signature(bare)
    with pytest.raises(FacescanError, match="made by matcher 'aligned-core'"):
        get_matcher("disc").dissimilarity(get_matcher("aligned-core").signature(form), get_matcher("disc").signature(form))


def test_sellion_centred_disc(bumps):
    form = bumps["small"]
    keep = geodesic_disc(form, 30.0, centre="sellion")
    sellion = form.surface_points[form.landmarks["sellion"]]
    planar = np.linalg.norm(form.surface_points[:, :2] - sellion[:2], axis=1)
    assert form.landmarks["sellion"] in keep and set(np.flatnonzero(planar <= 20.0)) <= set(keep)
    m = get_matcher("rigid-upper")
    assert m.centre == "sellion" and m.core_radius == 45.0 and m.space == "rigid"
    a = m.signature(form)
    assert m.dissimilarity(a, m.signature(moved(form, 3, reflect=False))) < 0.05
    with pytest.raises(FacescanError, match="needs the form's upper lip landmark"):
        geodesic_disc(form, 30.0, centre="upper_lip")


def test_rigid_matchers_use_every_point_of_a_dense_crop():
    """'rigid-lts' and 'rigid-upper' keep all points of a crop denser than the old 1500 / 600 caps."""
    # 61 x 61 = 3721 vertices; rigid matchers read the surface only, so no embedding is needed
    vertices, faces, nose, sellion = bump_surface(half_width=90.0, spacing=3.0)
    form = CanonicalForm(points=vertices, faces=faces, space="r3", radius=math.inf, surface_points=vertices,
                         landmarks={"nose_tip": nose, "sellion": sellion})
    assert len(form.surface_points) > 1500
    lts = get_matcher("rigid-lts").signature(form)
    assert lts.meta["n"] == len(form.surface_points)
    upper = get_matcher("rigid-upper").signature(form)
    assert upper.meta["n"] == len(geodesic_disc(form, 45.0, centre="sellion")) > 600
    capped = get_matcher("rigid-lts", points=1500).signature(form)
    assert capped.meta["n"] == 1500


def test_fusion_rigid_normalizes_each_probe_over_the_gallery(bumps):
    from facescan.recognition.scores import normalize_rows
    from facescan.recognition.matchers import dissimilarity_matrix
    forms = [bumps["small"], moved(bumps["small"], 5, reflect=False), bumps["other"], bumps["large"]]
    fusion = get_matcher("fusion-rigid", points=300)
    assert not fusion.trainable and fusion.name == "fusion-rigid"
    sigs = [fusion.signature(f) for f in forms]
    scores = dissimilarity_matrix(fusion, sigs[1:2], sigs[0:1] + sigs[2:])
    parts = []
    for name in ("rigid-upper", "rigid-lts"):
        m = get_matcher(name, points=300)
        parts.append(dissimilarity_matrix(m, [m.signature(forms[1])], [m.signature(forms[i]) for i in (0, 2, 3)]))
    assert scores == pytest.approx(normalize_rows(normalize_rows(parts[0]) + normalize_rows(parts[1])))
    assert int(np.argmin(scores[0])) == 0                  # the moved copy finds its original
    with pytest.raises(FacescanError, match="no score"):
        fusion.dissimilarity(sigs[0], sigs[1])
    with pytest.raises(FacescanError, match=">= 3 gallery"):
        dissimilarity_matrix(fusion, sigs[:1], sigs[1:3])


def test_rerank_rigid_reorders_the_first_stage_candidates(bumps):
    from facescan.recognition.scores import normalize_rows, rerank, top_candidates
    from facescan.recognition.matchers import dissimilarity_matrix
    forms = [bumps["small"], moved(bumps["small"], 5, reflect=False), bumps["other"], bumps["large"]]
    m = get_matcher("rerank-rigid", points=300, top=2)
    sigs = [m.signature(f) for f in forms]
    scores = dissimilarity_matrix(m, sigs[1:2], sigs[0:1] + sigs[2:])
    upper, lts = get_matcher("rigid-upper", points=300), get_matcher("rigid-lts", points=300)
    coarse = dissimilarity_matrix(upper, [upper.signature(forms[1])], [upper.signature(forms[i]) for i in (0, 2, 3)])
    first = normalize_rows(coarse)
    candidates = top_candidates(first, 2)
    refined = np.array([[lts.dissimilarity(lts.signature(forms[1]), lts.signature(forms[(0, 2, 3)[j]])) + coarse[0, j]
                         for j in candidates[0]]])
    assert scores == pytest.approx(rerank(first, refined, candidates))
    assert sorted(scores[0]) == pytest.approx(sorted(first[0]))       # the first stage's scale
    assert int(np.argmin(scores[0])) == 0
    with pytest.raises(FacescanError, match="top >= 1"):
        get_matcher("rerank-rigid", top=0)
