"""The Mitsuba rig: its calibration is exact (checked on real renders), its ground truth is right, bad input fails."""

import json

import numpy as np
import pytest

from facescan.geometry.surface import Surface
from facescan.errors import FacescanError
from facescan.sim.mitsuba_rig import GroundTruth, RigGeometry, SimulatedRig

# Small and fast: a 160x120 camera and a 256x192 projector with the default field of view.
CAMERA = (160, 120)
PROJECTOR = (256, 192)


def plane(z_mm: float, *, half_mm: float = 400.0, tilt_deg: float = 0.0, centre=(0.0, 0.0)) -> Surface:
    """A square facing the camera at depth `z_mm`, turned by `tilt_deg` about the vertical axis."""
    a = np.radians(tilt_deg)
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half_mm
    x = corners[:, 0] * np.cos(a)
    z = z_mm + corners[:, 0] * np.sin(a)
    vertices = np.stack([x + centre[0], corners[:, 1] + centre[1], z], axis=1)
    return Surface(vertices, np.array([[0, 1, 2], [0, 2, 3]]), np.full(4, 0.8, np.float32))


def camera_pixel(calib, X):
    K = calib.camera_matrix
    return K[0, 0] * X[0] / X[2] + K[0, 2], K[1, 1] * X[1] / X[2] + K[1, 2]


def projector_ray(calib, u, v):
    """Centre and unit direction (camera frame) of the projector ray through projector pixel (u, v)."""
    K = calib.projector_matrix
    d_proj = np.array([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], 1.0])
    d = calib.R.T @ d_proj
    return -calib.R.T @ calib.T, d / np.linalg.norm(d)


def projector_x(calib, points):
    """Projector column (OpenCV, px) of camera-frame points (..., 3)."""
    Xp = points @ calib.R.T + calib.T
    K = calib.projector_matrix
    return K[0, 0] * Xp[..., 0] / Xp[..., 2] + K[0, 2]


@pytest.fixture(scope="module")
def rig():
    # The default projector model (2x2 texels per pixel, 0.5 px lens blur).
    return SimulatedRig(RigGeometry(camera_size=CAMERA, projector_size=PROJECTOR), spp=4)


def test_calibration_is_the_geometry():
    g = RigGeometry()
    c = g.calibration()
    np.testing.assert_allclose(c.R @ c.R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(-c.R.T @ c.T, [g.baseline_mm, 0, 0], atol=1e-9)
    assert c.baseline_mm == pytest.approx(g.baseline_mm)
    # The projector's optical axis passes through the convergence point: it projects to the principal point.
    Xp = c.R @ g.target + c.T
    K = c.projector_matrix
    assert K[0, 0] * Xp[0] / Xp[2] + K[0, 2] == pytest.approx(K[0, 2], abs=1e-9)
    assert K[1, 1] * Xp[1] / Xp[2] + K[1, 2] == pytest.approx(K[1, 2], abs=1e-9)
    assert K[0, 2] == g.projector_size[0] / 2 - 0.5 and c.camera_matrix[1, 2] == g.camera_size[1] / 2 - 0.5


@pytest.mark.parametrize("texel", [(40, 50), (200, 150)])
def test_projected_point_lands_on_the_predicted_camera_pixel(rig, texel):
    """A 3x3 texel spot around projector pixel (u, v) lights the plane where the calibration says."""
    u, v = texel
    rig.set_mesh(plane(650.0))
    image = np.zeros(PROJECTOR[::-1], np.float32)
    image[v - 1:v + 2, u - 1:u + 2] = 1.0
    shot = rig.render_pattern(image, spp=16)
    ys, xs = np.mgrid[:CAMERA[1], :CAMERA[0]]
    weight = shot / shot.sum()
    seen = (float((xs * weight).sum()), float((ys * weight).sum()))
    origin, d = projector_ray(rig.calibration, u, v)
    X = origin + d * (650.0 - origin[2]) / d[2]
    expected = camera_pixel(rig.calibration, X)
    assert abs(seen[0] - expected[0]) < 0.5 and abs(seen[1] - expected[1]) < 0.5, (seen, expected)


def test_projector_column_seen_where_expected(rig):
    """Phase of a 4-step column sinusoid, decoded per camera pixel, equals the calibrated projector column.

    A half-texel convention slip would show as a 0.5 px mean offset (about 0.9 mm of depth).
    """
    rig.set_mesh(plane(700.0, tilt_deg=25.0))
    truth = rig.ground_truth()
    P, N = 16, 4
    x = np.arange(PROJECTOR[0])
    patterns = np.stack([np.tile(0.5 + 0.5 * np.cos(2 * np.pi * x / P - 2 * np.pi * n / N), (PROJECTOR[1], 1))
                         for n in range(N)])
    shots = rig.render(patterns)
    n = np.arange(N)[:, None, None]
    phase = np.arctan2((shots * np.sin(2 * np.pi * n / N)).sum(0), (shots * np.cos(2 * np.pi * n / N)).sum(0))
    decoded = np.mod(phase, 2 * np.pi) / (2 * np.pi) * P
    expected = projector_x(rig.calibration, truth.points.astype(np.float64))
    error = np.mod(decoded - expected + P / 2, P) - P / 2
    inner = truth.lit.copy()
    inner[:2] = inner[-2:] = False
    inner[:, :2] = inner[:, -2:] = False
    assert inner.sum() > 1000
    assert abs(float(np.mean(error[inner]))) < 0.02
    assert float(np.median(np.abs(error[inner]))) < 0.05


def test_left_half_of_projector_lights_left_columns(rig):
    """Column 0 is the projector's left: lighting columns < Wp/2 lights points whose column is < Wp/2."""
    rig.set_mesh(plane(650.0, tilt_deg=-15.0))
    truth = rig.ground_truth()
    image = np.zeros(PROJECTOR[::-1], np.float32)
    image[:, : PROJECTOR[0] // 2] = 1.0
    shot = rig.render_pattern(image)
    column = projector_x(rig.calibration, truth.points.astype(np.float64))
    lit = truth.lit
    # The lens blur (0.5 px) softens the edge at column Wp/2 - 0.5; 2.5 px away it is gone.
    left = lit & (column < PROJECTOR[0] / 2 - 3)
    right = lit & (column > PROJECTOR[0] / 2 + 2)
    assert left.sum() > 500 and right.sum() > 500
    assert shot[left].min() > 0.3 and shot[right].max() < 1e-4


def test_ground_truth_depth_and_shadow(rig):
    """Ray-cast truth: exact depth of a frontal plane, and no projector light in an occluder's shadow."""
    back = plane(800.0)
    blocker = plane(500.0, half_mm=30.0, centre=(60.0, 0.0))
    mesh = Surface(np.vstack([back.vertices, blocker.vertices]), np.vstack([back.faces, blocker.faces + 4]),
                   np.full(8, 0.8, np.float32))
    rig.set_mesh(mesh, labels=np.array([0, 0, 1, 1]), label_names=("back", "blocker"))
    truth = rig.ground_truth()
    assert truth.mask.all()
    on_back = truth.label == 0
    np.testing.assert_allclose(truth.depth[on_back], 800.0, atol=1e-3)
    np.testing.assert_allclose(truth.depth[truth.label == 1], 500.0, atol=1e-3)
    # Shadow: the segment from a back-plane point to the projector centre crosses the blocker's square.
    P = truth.points[on_back].astype(np.float64)
    C = rig.geometry.projector_center
    s = (500.0 - P[:, 2]) / (C[2] - P[:, 2])
    crossing = P + s[:, None] * (C - P)
    shadowed = (np.abs(crossing[:, 0] - 60.0) < 30.0) & (np.abs(crossing[:, 1]) < 30.0)
    assert 50 < shadowed.sum() < len(P) / 2
    near_edge = (np.abs(np.abs(crossing[:, 0] - 60.0) - 30.0) < 0.5) | (np.abs(np.abs(crossing[:, 1]) - 30.0) < 0.5)
    lit = truth.lit[on_back]
    column = projector_x(rig.calibration, P)
    Xp = P @ rig.calibration.R.T + rig.calibration.T
    row = rig.calibration.projector_matrix[1, 1] * Xp[:, 1] / Xp[:, 2] + rig.calibration.projector_matrix[1, 2]
    in_view = (column > 0.5) & (column < PROJECTOR[0] - 1.5) & (row > 0.5) & (row < PROJECTOR[1] - 1.5)
    assert not lit[shadowed & ~near_edge].any()
    assert lit[~shadowed & ~near_edge & in_view].all()
    assert not lit[~in_view & (np.abs(column - PROJECTOR[0] / 2) > PROJECTOR[0] / 2 + 1)].any()
    # And the render agrees: shadowed pixels get no projector light.
    shot = rig.render_pattern(np.ones(PROJECTOR[::-1], np.float32), spp=1)
    assert shot[on_back][shadowed & ~near_edge].max() == 0.0
    assert shot[on_back][~shadowed & ~near_edge & in_view].min() > 0.2


def test_radiance_scale_white_plane_at_convergence(rig):
    """Radiance 1.0 = white projector on albedo 1 facing it at the convergence distance (module docstring)."""
    g = rig.geometry
    # A plane through the convergence point, facing the projector.
    d = g.target - g.projector_center
    d /= np.linalg.norm(d)
    u = np.cross(d, [0, 1, 0]);
    u /= np.linalg.norm(u)
    w = np.cross(d, u)
    corners = g.target + 60.0 * np.array([-u - w, u - w, u + w, -u + w])
    rig.set_mesh(Surface(corners, np.array([[0, 1, 2], [0, 2, 3]]), np.ones(4, np.float32)))
    shot = rig.render_pattern(np.ones(PROJECTOR[::-1], np.float32), spp=1)
    centre = shot[CAMERA[1] // 2 - 2:CAMERA[1] // 2 + 2, CAMERA[0] // 2 - 2:CAMERA[0] // 2 + 2]
    np.testing.assert_allclose(centre, 1.0, rtol=0.02)


def test_single_frames_equal_the_batch(rig):
    """Frames captured one at a time (streaming) equal the batch render of the same sequence."""
    from facescan.sim.camera_model import CameraModel

    rig.set_mesh(plane(650.0, tilt_deg=10.0))
    rng = np.random.default_rng(5)
    images = rng.random((4, PROJECTOR[1], PROJECTOR[0])).astype(np.float32)
    camera = CameraModel()
    batch = rig.capture(images, camera=camera, ambient=0.05, seed=3)
    singles = np.stack([rig.capture(images[k], camera=camera, ambient=0.05, seed=3, first_index=k)[0]
                        for k in range(4)])
    np.testing.assert_allclose(singles, batch, atol=1.5 / camera.max_code)
    assert not np.array_equal(batch[0], batch[1])
    # The same through a pattern spec, frame by frame.
    from facescan.acquisition.patterns import PatternSpec
    spec = PatternSpec(*PROJECTOR, stripe=8, rows=False, phase_steps=4)
    full = rig.capture(spec, camera=camera, seed=4)
    for k in (0, spec.white_index, spec.n_frames - 1):
        np.testing.assert_allclose(rig.capture_frame(spec, k, camera=camera, seed=4), full[k],
                                   atol=1.5 / camera.max_code)
    with pytest.raises(FacescanError, match="outside the pattern set"):
        rig.capture_frame(spec, spec.n_frames, camera=camera)


def test_gray_code_plane_decodes_to_the_right_depth(rig):
    """A real render of a tilted plane under Gray code, through H6's decoder and triangulation."""
    from facescan.acquisition.decoding import decode
    from facescan.acquisition.patterns import PatternSpec
    from facescan.acquisition.triangulation import triangulate
    from facescan.sim.camera_model import CameraModel

    spec = PatternSpec(*PROJECTOR, stripe=1, phase_steps=0)
    rig.set_mesh(plane(680.0, tilt_deg=20.0))
    truth = rig.ground_truth()
    frames = rig.capture(spec, camera=CameraModel(), seed=1)
    grid = triangulate(decode(frames, spec), rig.calibration)
    both = grid.valid & truth.lit
    assert both.sum() > 0.8 * truth.lit.sum()
    error = grid.points[..., 2][both] - truth.depth[both]
    # One projector column is about 5 mm of depth here; Gray code alone gets to within a column.
    assert np.median(np.abs(error)) < 2.0
    assert abs(np.mean(error)) < 1.0


def test_glossy_skin_renders_a_sheen(rig):
    """The glossy skin model differs from Lambertian and stays finite and non-negative."""
    glossy = SimulatedRig(rig.geometry, spp=1, skin="glossy")
    mesh = plane(650.0, tilt_deg=8.0)
    glossy.set_mesh(mesh)
    rig.set_mesh(mesh)
    white = np.ones(PROJECTOR[::-1], np.float32)
    a, b = glossy.render_pattern(white), rig.render_pattern(white, spp=1)
    assert np.isfinite(a).all() and a.min() >= 0 and (a > 0).mean() > 0.5
    assert np.abs(a - b).max() > 0.01


def test_printed_texture_lands_where_its_uv_says(rig):
    """A textured board (as the calibration target uses): uv (0, 0) is the texture's top-left corner."""
    corners = np.array([[-100, -100, 600], [100, -100, 600], [100, 100, 600], [-100, 100, 600]], float)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], float)
    texture = np.ones((64, 64), np.float32)
    texture[:16, :16] = 0.0  # dark top-left block: board x, y in [-100, -50) mm
    rig.set_mesh(Surface(corners, np.array([[0, 1, 2], [0, 2, 3]]), np.ones(4, np.float32)),
                 texture=texture, uv=uv)
    shot = rig.render_pattern(np.ones(PROJECTOR[::-1], np.float32))

    def value_at(x, y):
        u, v = camera_pixel(rig.calibration, np.array([x, y, 600.0]))
        return shot[int(round(v)), int(round(u))]

    assert value_at(-75, -75) == 0.0
    assert min(value_at(75, -75), value_at(-75, 75), value_at(75, 75), value_at(-40, -40)) > 0.5
    with pytest.raises(FacescanError, match="uv"):
        rig.set_mesh(Surface(corners, np.array([[0, 1, 2]]), None), texture=texture)


def test_bad_input_is_refused(rig):
    with pytest.raises(FacescanError, match="no mesh"):
        SimulatedRig(RigGeometry(camera_size=CAMERA, projector_size=PROJECTOR)).render_pattern(
            np.zeros(PROJECTOR[::-1]))
    behind = plane(-100.0)
    with pytest.raises(FacescanError, match="behind the camera"):
        rig.set_mesh(behind)
    with pytest.raises(FacescanError, match="one value per triangle"):
        rig.set_mesh(plane(600.0), labels=np.zeros(5))
    with pytest.raises(FacescanError, match="Surface"):
        rig.set_mesh(np.zeros((3, 3)))
    rig.set_mesh(plane(600.0))
    with pytest.raises(FacescanError, match="another projector"):
        rig.render_pattern(np.zeros((768, 1024)))
    with pytest.raises(FacescanError, match="NaN"):
        rig.render_pattern(np.full(PROJECTOR[::-1], np.nan))
    from facescan.acquisition.patterns import default_spec
    with pytest.raises(FacescanError, match="the pattern spec is for a 1024x768 projector"):
        rig.render_frames(None, default_spec(1024, 768))
    for spp in (0, 3, 8, 2.5):
        with pytest.raises(FacescanError, match="spp"):
            SimulatedRig(spp=spp)
    with pytest.raises(FacescanError, match="skin"):
        SimulatedRig(skin="velvet")
    with pytest.raises(FacescanError, match="baseline"):
        RigGeometry(baseline_mm=0.0)
    with pytest.raises(FacescanError, match="camera_size"):
        RigGeometry(camera_size=(2, 2))


def test_scalar_fallback_renders_and_casts_the_same():
    """The scalar_rgb fallback (used without libllvm) gives the same image and truth as llvm_ad_rgb."""
    geometry = RigGeometry(camera_size=(32, 24), projector_size=(64, 48))
    mesh = plane(650.0, tilt_deg=10.0)
    fast, slow = SimulatedRig(geometry), SimulatedRig(geometry, variant="scalar_rgb")
    assert fast.variant == "llvm_ad_rgb" and slow.variant == "scalar_rgb"
    fast.set_mesh(mesh)
    slow.set_mesh(mesh)
    image = np.random.default_rng(0).random((48, 64)).astype(np.float32)
    np.testing.assert_allclose(slow.render_pattern(image), fast.render_pattern(image), atol=1e-4)
    a, b = fast.ground_truth(), slow.ground_truth()
    assert np.array_equal(a.mask, b.mask) and np.array_equal(a.lit, b.lit)
    np.testing.assert_allclose(a.depth, b.depth, atol=1e-3)


def test_ground_truth_saves_loadable_arrays(rig, tmp_path):
    rig.set_mesh(plane(600.0), labels=np.array([2, 2]), label_names=("a", "b", "c"))
    truth = rig.ground_truth()
    assert isinstance(truth, GroundTruth)
    path = truth.save(tmp_path / "gt.npz")
    with np.load(path, allow_pickle=False) as z:
        assert z["points"].shape == (CAMERA[1], CAMERA[0], 3) and z["mask"].dtype == bool
        assert list(z["label_names"]) == ["a", "b", "c"] and set(np.unique(z["label"])) == {2}
    json.dumps(rig.describe())


def test_thin_projector_textures_render_as_the_full_bitmap(rig):
    """Column/row patterns go through 2-texel-thin textures: the same image as the full bitmap, mixed chunks too."""
    from facescan.acquisition.patterns import PatternSpec, generate_patterns

    rig.set_mesh(plane(650.0, tilt_deg=20.0))
    spec = PatternSpec(*PROJECTOR, stripe=8, phase_steps=4)
    patterns = generate_patterns(spec)
    # Chunks of three: columns only, rows only, and one mixing both (the last column and first row patterns).
    first_row = spec.to_dict()["order"].index("gray_row_00")
    for start in (0, first_row, first_row - 1):
        chunk = patterns[start:start + 3]
        emitted = [rig.projector_response.emit(p) for p in chunk]
        layouts = {rig._layout_of(e) for e in emitted}
        assert layouts <= {"columns", "rows"}
        full = rig.render_triplet(np.stack(emitted, axis=-1), layout="full")
        thin = rig.render(chunk)
        assert full.max() > 0.3  # the plane is lit
        # Within an eighth of a 10-bit code step of the camera (radiance 1 = 1.2 x full well).
        np.testing.assert_allclose(thin, np.moveaxis(full, -1, 0), atol=1e-4)
    assert set(rig._scenes) == {"main", "full"}  # columns and rows share the mesh's one scene
    # A 2-D pattern is neither: its chunk renders through the full bitmap.
    checker = (np.indices(PROJECTOR[::-1]).sum(axis=0) // 16 % 2).astype(np.float32)
    assert rig._layout_of(rig.projector_response.emit(checker)) == "full"
    np.testing.assert_allclose(rig.render(np.stack([checker, patterns[0]])),
                               np.moveaxis(rig.render_triplet(np.stack(
                                   [rig.projector_response.emit(checker), rig.projector_response.emit(patterns[0]),
                                    np.zeros(rig._bitmap_shape()[:2], np.float32)], axis=-1), layout="full")[..., :2],
                                   -1, 0), atol=1e-6)


def test_lights_sharing_one_scene_render_as_alone(rig):
    """The main scene holds both thin projectors and the ambient light; each renders as in a scene of its own."""
    import mitsuba as mi

    rig.set_mesh(plane(650.0, tilt_deg=20.0))
    ambient = rig.render_ambient(seed=2)
    alone = mi.load_dict({"type": "scene", "integrator": {"type": "direct", "hide_emitters": True},
                          "sensor": rig._sensor_dict(rig.spp),
                          "ambient": {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]}},
                          "subject": rig._subject})
    reference = np.array(mi.render(alone, seed=2), dtype=np.float32)[..., 0]
    assert reference.min() > 0.5  # the plane (albedo 0.8) fills the view
    np.testing.assert_allclose(ambient, reference, atol=1e-6)
    # A projector render right after the ambient one gets no ambient light, and vice versa.
    white = np.ones(PROJECTOR[::-1], np.float32)
    before = rig.render_pattern(white)
    rig.render_ambient(seed=2)
    np.testing.assert_array_equal(rig.render_pattern(white), before)
    np.testing.assert_allclose(rig.render_ambient(seed=2), ambient, atol=1e-6)
    dark = rig.render_pattern(np.zeros_like(white))
    assert dark.max() == 0.0


def test_one_sample_direct_light_frames_are_lookups_equal_to_real_renders():
    """At spp 1 with direct light, thin-layout frames come from one render per layout plus texture lookups."""
    from facescan.acquisition.patterns import PatternSpec, generate_patterns

    fast = SimulatedRig(RigGeometry(camera_size=CAMERA, projector_size=PROJECTOR), spp=1)
    fast.set_mesh(plane(650.0, tilt_deg=25.0, half_mm=150.0))  # lit plane, unlit background
    spec = PatternSpec(*PROJECTOR, stripe=8, phase_steps=4)
    patterns = generate_patterns(spec)
    frames = fast.render(patterns)
    assert set(fast._shading) == {"columns", "rows"}
    for k in range(len(patterns)):
        emitted = fast.projector_response.emit(patterns[k])
        layout = fast._layout_of(emitted)
        th, tw, _ = fast._texture_shape(layout)
        bitmap = np.zeros((th, tw, 3), np.float32)
        bitmap[..., 0] = emitted[:th, :tw]
        real = fast.render_triplet(bitmap, layout=layout, seed=k)[..., 0]
        np.testing.assert_allclose(frames[k], real, atol=1e-4)
    assert frames[spec.white_index].max() > 0.3 and (frames[spec.white_index] == 0).mean() > 0.2
    # A new mesh gets new lookups; more samples per pixel, or interreflections, render every frame for real.
    fast.set_mesh(plane(700.0, tilt_deg=-10.0, half_mm=150.0))
    assert fast._shading == {}
    assert not fast._shades_by_lookup(4)
    bounce = SimulatedRig(fast.geometry, spp=1, max_depth=3)
    assert not bounce._shades_by_lookup(None)
