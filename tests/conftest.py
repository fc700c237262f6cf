"""Shared test fixtures: the data folder (from FACESCAN_DATA, default ../shared/data), the face model, scans of
model faces through the virtual range scanner (raw and cleaned with their landmarks) and small test meshes."""

import numpy as np
import pytest
from scipy.spatial import Delaunay

from facescan import settings

# Fixtures of their own modules, shared by several test modules: a throwaway PostgreSQL server and the
# gallery stores (gallery_fixtures), the emulated and the simulated AVR rig devices (rig_devices).
pytest_plugins = ("gallery_fixtures", "rig_devices")

# Expression weights of the model-face scans, by name.
EXPRESSIONS = {
    "neutral": {},
    "open": {"jawOpen": 0.7},
    "smile": {"mouthSmile_L": 0.8, "mouthSmile_R": 0.8},
}
# The head pose (yaw, pitch, roll), degrees, each expression is scanned in unless a test asks for another.
STANDARD_POSES = {"neutral": (0.0, 0.0, 0.0), "open": (4.0, -3.0, 3.0), "smile": (-4.0, 2.0, -3.0)}


def pytest_configure(config):
    config.addinivalue_line("markers", "slow: takes more than 10 s (deselect with -m 'not slow')")


@pytest.fixture(scope="session")
def data_dir():
    """The data folder; fails (not skips) with the setting's name when it is absent."""
    path = settings.data_dir()
    if not (path / "ict-facekit").is_dir():
        pytest.fail(f"test data not found at {path}: set {settings.DATA_SETTING} to the folder holding ict-facekit/ "
                    "and procam-graycode/ (default ../shared/data beside the project)")
    return path


@pytest.fixture(scope="session")
def face_model(data_dir):
    from facescan.sim.face_model import FaceModel
    return FaceModel.load()


def _scan_model_face(model, *, seed=0, expression="neutral", pose=(0.0, 0.0, 0.0), defects=True, scan_seed=1):
    """(Surface, ground-truth landmarks dict (mm, scan frame), camera-frame model vertices (V, 3)) of one
    virtual scan (camera frame, head pose, depth noise, spikes, holes, no return from the mouth cavity)."""
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import CAVITY_REGIONS, SPECULAR_REGIONS, ground_truth_landmarks
    from facescan.sim.range_scanner import ScannerConfig, make_pose, scan_face

    identity = np.random.default_rng(seed).normal(0.0, 1.0, 40)
    weights = EXPRESSIONS[expression] if isinstance(expression, str) else expression
    vertices = model.shape(identity, weights)
    config = ScannerConfig()
    pose_obj = make_pose(*pose, config=config)
    grid = scan_face(vertices, model.triangles, subject_albedo(model, seed), rng=np.random.default_rng(scan_seed),
                     config=config, pose=pose_obj, no_return=model.region_mask(*CAVITY_REGIONS),
                     specular=model.region_mask(*SPECULAR_REGIONS), defects=defects)
    truth = {k: np.asarray(v) for k, v in ground_truth_landmarks(model, vertices, pose_obj).items()}
    return grid.to_surface(), truth, pose_obj.apply(vertices)


@pytest.fixture(scope="session")
def model_scan(face_model):
    """``model_scan(seed=0, expression="neutral", pose=(0, 0, 0), defects=True, scan_seed=1)``: (Surface,
    ground-truth landmarks dict (mm, scan frame), camera-frame model vertices (V, 3)) of an ICT face (identity
    from `seed`, `expression` a name of EXPRESSIONS or a weights dict, `pose` (yaw, pitch, roll) degrees)
    scanned by `facescan.sim.range_scanner.scan_face`."""
    def scan(**options):
        return _scan_model_face(face_model, **options)
    return scan


@pytest.fixture(scope="session")
def prepared(face_model):
    """``prepared(expression="neutral", pose=None, seed=5)``: (cleaned Surface, Landmarks, truth, camera-frame
    model vertices) of a model-face scan; `pose` None is the expression's STANDARD_POSES entry. Each scan is
    made once per test run (tests share them)."""
    from facescan.recognition.clean import clean
    from facescan.recognition.landmarks import find_landmarks

    made = {}

    def prepare(*, expression="neutral", pose=None, seed=5):
        pose = STANDARD_POSES[expression] if pose is None else tuple(pose)
        key = (seed, expression, pose)
        if key not in made:
            surface, truth, cam = _scan_model_face(face_model, seed=seed, expression=expression, pose=pose)
            cleaned = clean(surface)
            made[key] = (cleaned, find_landmarks(cleaned), truth, cam)
        return made[key]
    return prepare


@pytest.fixture(scope="session")
def bumpy_patch():
    """``bumpy_patch(n=18, seed=0, holes=True)``: (V (n*n, 3) mm, F (m, 3) int64) of a jittered grid patch
    (Delaunay in the plane, a Gaussian bump as height), with two round holes if `holes`."""
    def patch(n=18, seed=0, holes=True):
        rng = np.random.default_rng(seed)
        u, v = np.meshgrid(np.arange(n, dtype=float), np.arange(n, dtype=float))
        uv = np.c_[u.ravel(), v.ravel()] * 2.0 + rng.uniform(-0.6, 0.6, (n * n, 2))
        F = Delaunay(uv).simplices.astype(np.int64)
        if holes:
            for c in ((10.0, 10.0), (24.0, 20.0)):
                F = F[np.linalg.norm(uv[F].mean(1) - c, axis=1) > 3.0]
        z = 8.0 * np.exp(-((uv - uv.mean(0)) ** 2).sum(1) / 200.0)
        return np.c_[uv, z], F
    return patch


@pytest.fixture(scope="session")
def noisy_patch(bumpy_patch):
    """``noisy_patch(seed=0, steep=1.0, holes=True)``: a 16 x 16 `bumpy_patch` with the bump `steep` times higher
    and 0.05 mm Gaussian noise on the heights."""
    def patch(seed=0, steep=1.0, holes=True):
        V, F = bumpy_patch(n=16, seed=seed, holes=holes)
        V[:, 2] = steep * V[:, 2] + np.random.default_rng(seed).normal(scale=0.05, size=len(V))
        return V, F
    return patch
