"""Known-answer checks of the signatures on real canonical forms: ICT faces and isometrically bent sheets.

The same face under rigid motion (rotation + translation + reflection), resampling (a remesh to a
different N) and scan-like noise (0.2 mm) must give nearly the same signature, compared with the
distance to other subjects; a flat sheet rolled onto cylinders of several radii must give nearly
the same canonical form. Forms are built here from the ICT model with a small pipeline
(geodesic crop, isotropic remesh, heat-method geodesics, facescan.recognition.smacof), at N ~ 500 for speed.

Measured on these forms (dissimilarity to face A: resampled = remeshed to another N, noisy =
0.2 mm noise, vs other subjects B / C): moments (order 3) 18 / 0.11 vs 264 / 310 (at order 4 point
moments follow the border sampling about as much as B differs); moments-mesh 62 / 2.3 vs 420 / 6300;
aligned (RMS mm) 1.02 / 0.15 vs 3.6 / 1.6 (heat-method geodesic errors of ~1 mm move the canonical
form itself); rigid-icp 0.25 / 0.16 vs 1.3 / 2.7. Rigid motion and mirroring: 0 for all.
The thresholds below encode those margins.
"""

import math

import gpytoolbox as gpy
import numpy as np
import potpourri3d as pp
import pytest
from scipy.spatial import cKDTree

from facescan.recognition.alignment import random_isometry
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.matchers import get_matcher
from facescan.recognition.smacof import embed_euclidean

CROP_RADIUS = 80.0   # mm, geodesic from the nose tip
NOISE = 0.2          # mm, scan-like depth noise


def all_pairs_heat(vertices, faces):
    solver = pp.MeshHeatMethodDistanceSolver(vertices, faces)
    D = np.stack([solver.compute_distance(i) for i in range(len(vertices))])
    return 0.5 * (D + D.T)


def smacof(D, *, iterations=120):
    """(n, 3) SMACOF canonical form of distances D (n, n), classical MDS start."""
    return embed_euclidean(D, dim=3, iterations=iterations).points


def make_form(vertices, faces, landmarks, *, iterations=120):
    D = all_pairs_heat(vertices, faces)
    X = smacof(D, iterations=iterations)
    return CanonicalForm(points=X, faces=faces, space="r3", radius=math.inf, surface_points=vertices,
                         landmarks=landmarks)


def face_crop(model, identity, n_points, *, noise=0.0, seed=0):
    """Cropped, remeshed ICT face (vertices, faces, landmarks) with optional Gaussian noise (mm)."""
    last = model.narrow_face_last_vertex
    tri = model.triangles[(model.triangles <= last).all(1)]
    V = model.shape(identity)[: last + 1]
    nose, sellion = model.nose_tip_vertex, int(model.landmarks_68[27])
    d = pp.MeshHeatMethodDistanceSolver(V, tri).compute_distance(nose)
    keep = d < CROP_RADIUS
    F = tri[keep[tri].all(1)]
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    Vc, Fc = V[used], remap[F]
    area = 0.5 * np.linalg.norm(np.cross(Vc[Fc[:, 1]] - Vc[Fc[:, 0]], Vc[Fc[:, 2]] - Vc[Fc[:, 0]]), axis=1).sum()
    h = math.sqrt(area * 4 / math.sqrt(3) / (2 * n_points))
    Vr, Fr = gpy.remesh_botsch(Vc.copy(), Fc.astype(np.int32), i=10, h=h)
    if noise:
        Vr = Vr + np.random.default_rng(seed).normal(scale=noise, size=Vr.shape)
    tree = cKDTree(Vr)
    lm = {"nose_tip": int(tree.query(V[nose])[1]), "sellion": int(tree.query(V[sellion])[1])}
    return Vr, Fr.astype(np.int64), lm


def moved(form, rng, *, reflect):
    q, t = random_isometry(3, rng, reflect=reflect, translation_scale=50)
    rq, rt = random_isometry(3, rng, translation_scale=50)  # the surface moves rigidly, never mirrored
    return CanonicalForm(points=form.points @ q.T + t, faces=form.faces, space="r3", radius=math.inf,
                         surface_points=form.surface_points @ rq.T + rt, landmarks=form.landmarks)


@pytest.fixture(scope="module")
def faces(face_model):
    ids = [np.random.default_rng(s).normal(size=40) for s in (11, 12, 13)]
    forms = {}
    forms["A"] = make_form(*face_crop(face_model, ids[0], 300))
    forms["A resampled"] = make_form(*face_crop(face_model, ids[0], 390))
    forms["A noisy"] = make_form(*face_crop(face_model, ids[0], 300, noise=NOISE, seed=5))
    forms["B"] = make_form(*face_crop(face_model, ids[1], 300))
    forms["C"] = make_form(*face_crop(face_model, ids[2], 300))
    rng = np.random.default_rng(7)
    forms["A moved"] = moved(forms["A"], rng, reflect=False)
    forms["A mirrored"] = moved(forms["A"], rng, reflect=True)
    return forms


def distances(name, forms, **options):
    m = get_matcher(name, **options)
    sig = {k: m.signature(f) for k, f in forms.items()}
    return {k: m.dissimilarity(sig["A"], s) for k, s in sig.items()}


@pytest.mark.parametrize("name, options, resampling_margin", [
    ("moments", dict(order=3), 0.5),   # at order 4 point moments move with the border sampling as much as B differs
    ("moments-mesh", {}, 0.25),
    ("aligned", {}, 1.0),              # geodesic errors move the form itself by ~0.7 mm RMS
])
def test_canonical_signatures_are_invariant_and_discriminative(faces, name, options, resampling_margin):
    d = distances(name, faces, **options)
    between = min(d["B"], d["C"])
    print(name, {k: round(v, 6) for k, v in d.items()})
    assert d["A"] == 0
    if name == "aligned":  # an RMS in mm: rigid motion is recovered to numerical precision
        assert d["A moved"] < 1e-3 and d["A mirrored"] < 1e-3
    else:
        assert d["A moved"] < 1e-9 * between and d["A mirrored"] < 1e-9 * between
    assert d["A resampled"] < resampling_margin * between
    assert d["A noisy"] < 0.25 * between


@pytest.mark.parametrize("name", ["rigid-icp", "rigid-lts"])
def test_rigid_icp_on_the_surfaces(faces, name):
    d = distances(name, faces)
    print(name, {k: round(v, 4) for k, v in d.items()})
    assert d["A moved"] < 1e-3
    assert d["A resampled"] < 0.5 * min(d["B"], d["C"])
    assert d["A noisy"] < 0.25 * min(d["B"], d["C"])  # the residual is the noise itself
    # the mirror image of a face is another face for a rigid matcher (ICP never reflects)
    assert d["A mirrored"] == pytest.approx(d["A moved"], abs=1e-3)  # surfaces were moved without mirroring


def test_s3_moments_invariant_under_o4(faces):
    from facescan.recognition.spherical import exp_map_at_pole
    R = 90.0
    forms = {k: CanonicalForm(points=R * exp_map_at_pole(f.points, radius=R), faces=f.faces, space="s3", radius=R,
                              surface_points=f.surface_points, landmarks=f.landmarks)
             for k, f in faces.items() if k in ("A", "A resampled", "B", "C")}
    rng = np.random.default_rng(8)
    for reflect in (False, True):
        q, _ = random_isometry(4, rng, reflect=reflect)
        a = forms["A"]
        forms[f"A O4 {reflect}"] = CanonicalForm(points=a.points @ q.T, faces=a.faces, space="s3", radius=R,
                                                 surface_points=a.surface_points, landmarks=a.landmarks)
    d = distances("s3-moments", forms)
    between = min(d["B"], d["C"])
    assert d["A O4 False"] < 1e-9 * between and d["A O4 True"] < 1e-9 * between
    assert d["A resampled"] < 0.5 * between


# ---------------------------------------------------------------------------------------------
# a flat sheet bent isometrically
# ---------------------------------------------------------------------------------------------
def sheet(width, height, spacing, seed):
    """A jittered planar grid triangulation (x in [-w/2, w/2], y in [-h/2, h/2]) in mm."""
    nx, ny = int(round(width / spacing)) + 1, int(round(height / spacing)) + 1
    x, y = np.meshgrid(np.linspace(-width / 2, width / 2, nx), np.linspace(-height / 2, height / 2, ny))
    jitter = np.random.default_rng(seed).uniform(-0.25, 0.25, size=(2,) + x.shape) * spacing
    interior = np.zeros(x.shape, dtype=bool)
    interior[1:-1, 1:-1] = True
    x, y = x + jitter[0] * interior, y + jitter[1] * interior
    faces = []
    for i in range(ny - 1):
        for j in range(nx - 1):
            a = i * nx + j
            faces += [[a, a + 1, a + nx + 1], [a, a + nx + 1, a + nx]]
    return np.column_stack([x.ravel(), y.ravel()]), np.array(faces)


def roll(plane, radius):
    """Wrap the plane onto a cylinder of `radius` (mm) about the y axis: an isometry."""
    if math.isinf(radius):
        return np.column_stack([plane, np.zeros(len(plane))])
    angle = plane[:, 0] / radius
    return np.column_stack([radius * np.sin(angle), plane[:, 1], radius * (1 - np.cos(angle))])


def test_rolled_sheets_give_the_same_canonical_form():
    radii = (math.inf, 40.0, 25.0, 15.0)
    forms, extrinsic = {}, {}
    for k, r in enumerate(radii):
        plane, tri = sheet(60.0, 40.0, 3.0, seed=k)  # a different sampling for every radius
        surface = roll(plane, r)
        D = all_pairs_heat(surface, tri)
        exact = np.linalg.norm(plane[:, None] - plane[None], axis=2)  # geodesics on a cylinder: unrolled plane
        off = exact > 5
        assert np.mean(np.abs(D[off] - exact[off]) / exact[off]) < 0.03
        X = smacof(D, iterations=100)
        forms[r] = CanonicalForm(points=X, faces=tri, space="r3", radius=math.inf, surface_points=surface)
        extrinsic[r] = CanonicalForm(points=surface, faces=tri, space="r3", radius=math.inf, surface_points=surface)
    plane, tri = sheet(69.0, 36.0, 3.0, seed=9)  # another sheet of about the same area
    other = roll(plane, 30.0)
    forms["other"] = CanonicalForm(points=smacof(all_pairs_heat(other, tri), iterations=100),
                                   faces=tri, space="r3", radius=math.inf, surface_points=other)
    for name in ("moments", "moments-mesh", "aligned"):  # the paper's point moments (eq. 5-6), mesh moments (eq. 7)
        m = get_matcher(name, alignment="pca") if name.startswith("moments") else get_matcher(name)
        sig = {r: m.signature(f) for r, f in forms.items()}
        ext = {r: m.signature(f) for r, f in extrinsic.items()}
        flat = sig[math.inf]
        bent = max(m.dissimilarity(flat, sig[r]) for r in radii[1:])
        between = m.dissimilarity(flat, sig["other"])
        bent_extrinsic = max(m.dissimilarity(ext[math.inf], ext[r]) for r in radii[1:])
        print(name, "canonical across radii", bent, "other sheet", between, "surfaces across radii", bent_extrinsic)
        assert bent < 0.1 * bent_extrinsic  # bending changes the surface a lot, its canonical form hardly
        if name == "aligned":
            # point-to-plane RMS between two flat forms ignores their outlines, so no 'other sheet' margin here
            assert bent < 0.25  # mm
        else:
            assert bent < 0.2 * between
