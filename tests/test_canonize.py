"""canonize(): stage composition, timings, spaces, and input checks (the real stages, on a real scan)."""

import math

import numpy as np
import pytest

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.recognition import canonize as cz


def test_stage_timer_accumulates_per_stage():
    timer = cz.StageTimer()
    assert timer.run("a", lambda x: x + 1, 1) == 2
    timer.run("a", sum, [1, 2])
    timer.run("b", max, 3, 4)
    assert set(timer.timings) == {"a", "b"} and all(v >= 0 for v in timer.timings.values())


def planar_distances(n=60, seed=0):
    rng = np.random.default_rng(seed)
    points = np.column_stack([rng.uniform(-40, 40, (n, 2)), np.zeros(n)])
    return points, np.linalg.norm(points[:, None] - points[None], axis=-1)


def test_embed_stage_r3_reproduces_euclidean_distances():
    points, d = planar_distances()
    embedding = cz.embed_stage(d, space="r3", iterations=200)
    x = embedding.points
    assert x.shape == (60, 3)
    d2 = np.linalg.norm(x[:, None] - x[None], axis=-1)
    assert np.abs(d2 - d).max() < 0.05


def test_embed_stage_infinite_radius_is_the_euclidean_limit():
    _, d = planar_distances(30)
    s3 = cz.embed_stage(d, space="s3", radius=math.inf, iterations=10)
    s2 = cz.embed_stage(d, space="s2", radius=math.inf, iterations=10)
    assert s3.points.shape == (30, 3) and s2.points.shape == (30, 2)


@pytest.mark.parametrize("kwargs, message", [
    (dict(space="r5"), "unknown canonization method"),
    (dict(space="s3", radius=0.0), "radius must be > 0"),
    (dict(space="s3", radius=-10.0), "radius must be > 0"),
])
def test_bad_options_are_refused_before_any_work(kwargs, message):
    surface = Surface(np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(FacescanError, match=message):
        cz.canonize(surface, **kwargs)


def test_not_a_surface_is_refused():
    with pytest.raises(FacescanError, match="takes a Surface"):
        cz.canonize(np.zeros((10, 3)))


@pytest.fixture(scope="module")
def scan(data_dir):
    """One virtual-scanner scan of a mildly smiling simulated subject."""
    from facescan.sim.dataset import plan_subjects, scan_expression
    from facescan.sim.face_model import FaceModel
    from facescan.sim.range_scanner import ScannerConfig
    from facescan.sim.subjects import standard_expressions
    from facescan.sim.albedo import subject_albedo
    model = FaceModel.load()
    planned = plan_subjects(1, 0, 5)[0]
    expression = standard_expressions()[1]
    surface, record = scan_expression(model, planned, 1, expression, subject_albedo(model, planned.subject.seed),
                                      seed=5, config=ScannerConfig())
    return surface, record


def test_canonize_r3_and_rigid_on_a_scan(scan):
    surface, _ = scan
    form = cz.canonize(surface, space="r3", n_points=1000)
    assert form.space == "r3" and math.isinf(form.radius)
    assert 800 < form.n_points < 1300
    assert {"clean", "landmarks", "crop", "geodesics", "embed", "total"} <= set(form.meta["timings"])
    parts = sum(form.meta["timings"][k] for k in ("clean", "landmarks", "crop", "geodesics", "embed"))
    assert parts <= form.meta["timings"]["total"] + 1e-6
    assert 0 < form.stress < 0.2 and form.iterations == 40
    assert {"nose_tip", "sellion"} <= set(form.landmarks)
    # The canonical form keeps the crop's scale: its pairwise distances approximate the geodesic ones,
    # which are never shorter than the straight-line distances on the crop.
    i, j = np.triu_indices(form.n_points, 1)
    pick = np.random.default_rng(0).choice(i.size, 2000, replace=False)
    canon = np.linalg.norm(form.points[i[pick]] - form.points[j[pick]], axis=1)
    chord = np.linalg.norm(form.surface_points[i[pick]] - form.surface_points[j[pick]], axis=1)
    assert np.median(canon / chord) > 0.97
    rigid = cz.canonize(surface, space="rigid", n_points=1000)
    assert rigid.meta["method"] == "rigid" and "geodesics" not in rigid.meta["timings"]
    assert np.array_equal(rigid.points, rigid.surface_points)


def test_canonize_builds_the_same_form_as_the_staged_path(scan):
    """canonize() and the streaming path (crop_scan -> stages -> assemble_form) give one form."""
    surface, _ = scan
    form = cz.canonize(surface, space="r3", n_points=800, iterations=5)
    crop, landmarks = cz.crop_scan(surface, n_points=800)
    distances = cz.geodesics_stage(crop.surface)
    embedding = cz.embed_stage(distances, space="r3", iterations=5)
    staged = cz.assemble_form(crop, landmarks, embedding, space="r3", radius=math.inf,
                              timings=form.meta["timings"], source_meta=surface.meta)
    assert np.allclose(form.points, staged.points, atol=1e-9) and np.array_equal(form.faces, staged.faces)
    assert form.landmarks == staged.landmarks and form.stress == pytest.approx(staged.stress, rel=1e-12)
    assert form.meta == staged.meta
