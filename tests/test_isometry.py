"""Isometric-model check: mesh helpers on known shapes, and the check's known answers on the ICT model."""

import numpy as np
import pytest

from facescan.evaluation import isometry as ic
from facescan.sim.subjects import Expression


def grid_with_hole(n=6):
    """An n x n vertex grid, triangulated, with the centre quad's two triangles removed."""
    ij = np.stack(np.meshgrid(np.arange(n), np.arange(n), indexing="ij"), -1).reshape(-1, 2)
    vertices = np.column_stack([ij, np.zeros(len(ij))]).astype(float)
    faces = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, (i + 1) * n + j, (i + 1) * n + j + 1, i * n + j + 1
            if (i, j) == (n // 2 - 1, n // 2 - 1):
                continue
            faces += [[a, b, c], [a, c, d]]
    return vertices, np.array(faces)


def test_boundary_loops_finds_outer_and_hole():
    _, faces = grid_with_hole()
    loops = sorted(ic.boundary_loops(faces), key=len)
    assert [len(loop) for loop in loops] == [4, 20]
    hole = loops[0]
    assert set(hole.tolist()) == {14, 20, 21, 15}


def test_farthest_point_sampling_spreads_points():
    rng = np.random.default_rng(0)
    points = rng.uniform(0, 100, (2000, 3))
    chosen = ic.farthest_point_sampling(points, 20, start=0)
    assert len(set(chosen.tolist())) == 20 and chosen[0] == 0
    gaps = np.linalg.norm(points[chosen][:, None] - points[chosen][None], axis=-1)
    np.fill_diagonal(gaps, np.inf)
    random_pick = points[rng.choice(2000, 20, replace=False)]
    random_gaps = np.linalg.norm(random_pick[:, None] - random_pick[None], axis=-1)
    np.fill_diagonal(random_gaps, np.inf)
    assert gaps.min() > random_gaps.min()


def test_fan_fill_closes_the_hole_and_shortens_geodesics_across_it():
    vertices, faces = grid_with_hole()
    area = ic.FaceArea(n_vertices=len(vertices), faces=faces, mouth_loop=ic.boundary_loops(faces)[0]
                       if len(ic.boundary_loops(faces)[0]) == 4 else ic.boundary_loops(faces)[1],
                       samples=np.array([14, 21]))
    filled = ic.area_surface(vertices, area, cut=False)
    assert [len(loop) for loop in ic.boundary_loops(filled.faces)] == [20]
    cut = ic.area_surface(vertices, area, cut=True)
    across_filled = ic.pair_distances(filled, area.samples, geodesic=True)[0]
    across_cut = ic.pair_distances(cut, area.samples, geodesic=True)[0]
    assert across_filled == pytest.approx(np.sqrt(2), rel=0.03)  # straight over the fan
    assert across_cut > across_filled + 0.3                      # around the hole's rim


def test_check_on_the_model_neutral_is_zero_and_the_cut_blocks_the_mouth(face_model):
    neutral = Expression("neutral_again", {}, False, "neutral")
    jaw = Expression("jaw_open_full", {"jawOpen": 1.0}, True, "extreme")
    result = ic.run_check(face_model, subject_seeds=(0,), n_samples=40, expressions=[neutral, jaw])
    a, _ = result["changes"]["cut", "geodesic"]
    half = a.size // 2
    assert np.abs(a[:half]).max() < 1e-9  # the unchanged face changes nothing
    assert np.abs(result["changes"]["cut", "euclidean"][0][half:]).max() > 5.0  # the jaw really moved (mm)
    assert not np.allclose(a[half:], result["changes"]["no_cut", "geodesic"][0][half:])
    # Without the cut, lip-to-lip geodesics take the short way over the closed mouth.
    area = ic.face_area(face_model, n_samples=10)
    lips = face_model.landmarks_68[[62, 66]]
    lip_pair = {cut: ic.pair_distances(ic.area_surface(face_model.neutral, area, cut=cut), lips, geodesic=True)[0]
                for cut in (True, False)}
    assert lip_pair[False] < 0.8 * lip_pair[True]
    assert set(result["table"]) == {"cut", "no_cut"}
    assert "ratio g/e" in ic.format_table(result)
