"""Geodesic distances: known answers (plane, sphere), exact MMP on a face crop, and bad meshes."""

import numpy as np
import pytest

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.recognition import geodesics


def _sheet(n=14, spacing=2.0):
    """A flat triangulated sheet with near-equilateral triangles (offset rows), mm."""
    rows = []
    for r in range(n):
        for c in range(n):
            rows.append(((c + 0.5 * (r % 2)) * spacing, r * spacing * np.sqrt(3) / 2, 0.0))
    V = np.array(rows)
    F = []
    for r in range(n - 1):
        for c in range(n - 1):
            a, b, d, e = r * n + c, r * n + c + 1, (r + 1) * n + c, (r + 1) * n + c + 1
            if r % 2 == 0:
                F += [(a, b, d), (b, e, d)]
            else:
                F += [(a, b, e), (a, e, d)]
    return V, np.array(F)


def _sphere_mesh(radius, level=3):
    import gpytoolbox as gp
    V, F = gp.icosphere(level)
    return V * radius, F.astype(np.int64)


def test_plane_distances_are_euclidean():
    V, F = _sheet()
    D = geodesics.all_pairs(Surface(V, F))
    E = np.linalg.norm(V[:, None] - V[None], axis=2)
    off = ~np.eye(len(V), dtype=bool)
    rel = np.abs(D - E)[off] / E[off]
    assert rel.mean() < 0.005, rel.mean()
    # Not the maximum: the offset rows give zig-zag sides, around which the true geodesic bends.
    assert np.percentile(rel, 99) < 0.02
    assert np.allclose(D, D.T) and np.all(np.diagonal(D) == 0)


def test_sphere_distances_are_great_circle_arcs():
    radius = 50.0
    V, F = _sphere_mesh(radius)
    sources = np.array([0, 17, 101])
    D = geodesics.distances_from(Surface(V, F), sources)
    U = V / np.linalg.norm(V, axis=1, keepdims=True)
    arc = radius * np.arccos(np.clip(U[sources] @ U.T, -1, 1))
    mask = arc > 1.0
    rel = np.abs(D - arc)[mask] / arc[mask]
    # The inscribed polyhedron's geodesics are shorter than the sphere's arcs by ~ (h/R)^2.
    assert rel.mean() < 0.02, rel.mean()


def _face_crop(face_model):
    """The ICT neutral face within 45 mm of the nose tip, isotropically remeshed (h = 5 mm): a Surface."""
    import gpytoolbox as gp

    V = face_model.neutral.astype(np.float64)
    F = face_model.triangles
    F = F[(F <= face_model.narrow_face_last_vertex).all(axis=1)]
    nose = V[face_model.nose_tip_vertex]
    keep = np.linalg.norm(V - nose, axis=1) < 45.0
    F = F[keep[F].all(axis=1)]
    # The largest connected piece (a Euclidean ball also catches bits of the eyelids).
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    graph = coo_matrix((np.ones(F.size), (F.ravel(), np.roll(F, 1, axis=1).ravel())), shape=(len(V), len(V)))
    _, label = connected_components(graph, directed=False)
    F = F[label[F[:, 0]] == np.bincount(label[F.ravel()]).argmax()]
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    V, F = V[used], remap[F]
    U, G = gp.remesh_botsch(V, F.astype(np.int32), i=10, h=5.0)
    return Surface(U, G.astype(np.int64))


def test_face_crop_against_exact_mmp(face_model):
    import pygeodesic.geodesic as pyg

    surface = _face_crop(face_model)
    U, G = surface.vertices, surface.faces
    D = geodesics.all_pairs(surface)
    exact = pyg.PyGeodesicAlgorithmExact(U, G.astype(np.int32))
    sources = np.arange(0, len(U), max(1, len(U) // 25))
    E = np.array([exact.geodesicDistances(np.array([s]), None)[0] for s in sources])
    mask = E > 0
    rel = np.abs(D[sources] - E)[mask] / E[mask]
    assert 200 < len(U) < 800
    assert rel.mean() < 0.02, rel.mean()
    # The one-source rows agree with the symmetrised all-pairs rows to within the method's error.
    rows = geodesics.distances_from(surface, sources)
    assert rows.shape == (len(sources), len(U))
    assert np.abs(rows - D[sources])[mask].mean() / E[mask].mean() < 0.02


def test_disconnected_mesh_is_named():
    V, F = _sheet(6)
    V2 = V + np.array([100.0, 0, 0])
    surface = Surface(np.vstack([V, V2]), np.vstack([F, F + len(V)]))
    with pytest.raises(FacescanError, match="disconnected"):
        geodesics.all_pairs(surface)
    with pytest.raises(FacescanError, match="disconnected"):
        geodesics.distances_from(surface, [0])


def test_bad_sources_and_meshes():
    V, F = _sheet(5)
    surface = Surface(V, F)
    with pytest.raises(FacescanError, match="0..24"):
        geodesics.distances_from(surface, [25])
    with pytest.raises(FacescanError, match="non-empty"):
        geodesics.distances_from(surface, [])
    with pytest.raises(FacescanError, match="non-empty"):
        geodesics.distances_from(surface, [1.5])
    with pytest.raises(FacescanError, match="belong to no triangle"):
        geodesics.all_pairs(Surface(np.vstack([V, [[0, 0, 9.0]]]), F))
    bad = V.copy()
    bad[3, 0] = np.nan
    with pytest.raises(FacescanError, match="NaN"):
        geodesics.all_pairs(Surface(bad, F))
    with pytest.raises(FacescanError, match="zero-length"):
        geodesics.all_pairs(Surface(V, np.vstack([F, [[0, 0, 1]]])))


def test_fast_all_pairs_agrees_with_the_full_march(face_model):
    surface = _face_crop(face_model)
    fast = geodesics.all_pairs(surface, method="fast")
    full = geodesics.all_pairs(surface, method="full")
    n = len(full)
    assert np.array_equal(fast, fast.T) and np.all(np.diagonal(fast) == 0) and np.isfinite(fast).all()
    off = ~np.eye(n, dtype=bool)
    rel = np.abs(fast - full)[off] / full[off]
    # Measured 0.05 % mean on db30 crops (n ~ 2450): the fast method keeps one side of each
    # marched pair instead of the mean of both, and completes ~28 % of the rows.
    assert rel.mean() < 0.003, rel.mean()
    assert np.percentile(rel, 99) < 0.02
    # No pair is far off (an unset entry read by the completion once spoilt one column).
    assert np.abs(fast - full).max() < 0.05 * full.max(), np.abs(fast - full).max()


def test_completion_reproduces_the_march_at_independent_vertices(face_model):
    """A completed row (no march from it) matches the full march's row at the same vertex."""
    surface = _face_crop(face_model)
    V, F = surface.vertices, surface.faces
    stencils = geodesics.march_stencils(V, F)
    completed = geodesics.independent_set(stencils[0], stencils[1])
    rows = np.flatnonzero(completed)
    # Independent: no edge joins two completed vertices; maximal: every other vertex has a completed neighbour.
    v_ptr, e_x = stencils[0], stencils[1]
    owner = np.repeat(np.arange(len(V)), np.diff(v_ptr))
    assert not (completed[owner] & completed[e_x]).any()
    assert np.all(np.bincount(owner[completed[e_x]], minlength=len(V))[~completed] > 0)
    assert 0.2 < completed.mean() < 0.4
    D = np.empty((len(V), len(V)))
    geodesics.march_rows(stencils, np.arange(len(V), dtype=np.int64), D)
    reference = D[rows].copy()
    D[rows] = np.nan  # the completion must not read them
    geodesics.complete_rows(D, rows, rows, *geodesics.completion_triangles(V, F, completed))
    assert np.isfinite(D[rows]).all() and np.all(D[rows, rows] == 0)
    mask = reference > 0
    # The completed row is the march *to* i from each j (the march's transpose), so it differs
    # from the march *from* i by the one-sided error (~0.5 %), not more.
    rel = np.abs(D[rows] - reference)[mask] / reference[mask]
    assert rel.mean() < 0.01, rel.mean()


def test_stopped_march_is_exact_on_the_vertices_it_waited_for(face_model):
    surface = _face_crop(face_model)
    stencils = geodesics.march_stencils(surface.vertices, surface.faces)
    n = surface.n_vertices
    rng = np.random.default_rng(0)
    rank = np.full(n, -1, dtype=np.int64)
    targets = rng.choice(n, size=40, replace=False)
    rank[targets] = np.arange(40)
    full = np.empty((3, n))
    stopped = np.full((3, n), -1.0)
    sources = np.array([0, n // 2, n - 1], dtype=np.int64)
    geodesics.march_rows(stencils, sources, full)
    geodesics.march_rows(stencils, sources, stopped, needed=(np.array([10, 25, 40], dtype=np.int64), rank))
    for k, m in enumerate([10, 25, 40]):
        assert np.array_equal(stopped[k, targets[:m]], full[k, targets[:m]])
    # The first, shortest march stopped before the end: some vertex is left with an upper bound or inf.
    assert not np.array_equal(stopped[0], full[0])


def test_unknown_all_pairs_method_is_refused():
    V, F = _sheet(4)
    with pytest.raises(FacescanError, match="'fast' or 'full'"):
        geodesics.all_pairs(Surface(V, F), method="dijkstra")
