"""`facescan sim scan` and `scan_subject`: a simulated face scan is a valid capture that reconstructs to its truth."""

import json

import numpy as np
import pytest

from facescan.station.cli import main
from facescan.errors import FacescanError

SMALL = ["--resolution", "160x120", "--projector", "256x192", "--spp", "1"]


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory, data_dir):
    out = tmp_path_factory.mktemp("scan") / "capture"
    code = main(["sim", "scan", "--subject-seed", "7", "--expression", "jaw_open_full", *SMALL, "--seed", "3",
                 "--out", str(out)])
    assert code == 0
    return out


def test_cli_writes_a_capture_that_reads_back(capture_dir):
    from facescan.acquisition.capture import read_capture
    from facescan.acquisition.patterns import default_spec
    from facescan.sim.mitsuba_rig import RigGeometry

    capture = read_capture(capture_dir)
    spec = default_spec(256, 192)
    assert capture.spec == spec
    assert capture.frames.shape == (spec.n_frames, 120, 160)
    exact = RigGeometry(camera_size=(160, 120), projector_size=(256, 192)).calibration()
    np.testing.assert_allclose(capture.calibration.camera_matrix, exact.camera_matrix)
    np.testing.assert_allclose(capture.calibration.R, exact.R, atol=1e-12)
    np.testing.assert_allclose(capture.calibration.T, exact.T, atol=1e-9)
    with np.load(capture_dir / "ground_truth.npz", allow_pickle=False) as truth:
        mask, lit, label = truth["mask"], truth["lit"], truth["label"]
        assert 0.1 < mask.mean() < 0.9 and not (lit & ~mask).any()
        assert np.isfinite(truth["depth"][mask]).all() and np.isnan(truth["depth"][~mask]).all()
        names = list(truth["label_names"])
        # The open mouth shows its inside: the mouth socket is in view.
        inside = [names.index(n) for n in ("mouth_socket", "gums_tongue", "teeth")]
        assert np.isin(label, inside).sum() > 20
        depth = truth["depth"][mask]
        assert 550 < depth.min() < 660 and depth.max() < 900
    meta = json.loads((capture_dir / "capture.json").read_text())["meta"]
    assert meta["subject"]["subject_seed"] == 7 and meta["subject"]["mouth_open"]
    assert meta["subject"]["weights"] == {"jawOpen": 1.0}


def test_capture_reconstructs_to_its_ground_truth(capture_dir):
    from facescan.acquisition.reconstruct import reconstruct

    surface, report = reconstruct(capture_dir)
    # A coarse check at 160x120 and 1 spp (the accuracy targets are measured by benchmarks/bench_sim_scan.py).
    # At 2.5 mm per pixel the triangulator's depth-edge rule drops the steep sides of the face, hence 0.6.
    assert report["object_valid_fraction"] > 0.6
    assert report["median_error_mm"] < 0.3
    assert abs(report["bias_mm"]) < 0.1


def test_same_seed_same_frames(tmp_path, data_dir):
    from facescan.acquisition.capture import read_capture
    from facescan.acquisition.patterns import PatternSpec
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, scan_subject

    spec = PatternSpec(256, 192, stripe=8, rows=False, phase_steps=4)
    rig = SimulatedRig(RigGeometry(camera_size=(160, 120), projector_size=(256, 192)), spp=1)
    kw = dict(subject_seed=2, resolution=(160, 120), projector=(256, 192), patterns=spec, rig=rig)
    a = read_capture(scan_subject(tmp_path / "a", seed=5, **kw)).frames
    b = read_capture(scan_subject(tmp_path / "b", seed=5, **kw)).frames
    c = read_capture(scan_subject(tmp_path / "c", seed=6, **kw)).frames
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # A gamma-encoding camera is recorded in capture.json, so the reader gets the same linear frames back.
    from facescan.sim.camera_model import CameraModel
    d = read_capture(scan_subject(tmp_path / "d", seed=5, camera=CameraModel(gamma=2.2), **kw)).frames
    assert json.loads((tmp_path / "d" / "capture.json").read_text())["camera"]["gamma"] == 2.2
    assert np.abs(d - a).max() < 0.01 and np.abs(d - a).mean() < 1e-3


@pytest.mark.parametrize("argv, match", [
    (["--resolution", "640by480"], "WIDTHxHEIGHT"),
    (["--projector", "0x768"], "--projector"),
    (["--expression", "jawOpen=big"], "number"),
    (["--expression", "jawOpen=1.5"], r"\[0, 1\]"),
    (["--expression", "noSuchShape=0.5"], "unknown blendshape"),
    (["--expression", "grimace"], "unknown expression"),
    (["--expression", "smile_mild", "--expression", "frown"], "at most one"),
    (["--pose", "10,20"], "YAW,PITCH,ROLL"),
    (["--spp", "0"], "spp"),
    (["--spp", "8"], "spp"),
    (["--bit-depth", "20"], "bit depth"),
    (["--subject-seed", "-3"], "seed"),
    (["--distance", "50"], "distance"),
])
def test_bad_arguments_are_refused(argv, match, tmp_path, capsys, data_dir):
    args = ["sim", "scan", "--subject-seed", "1", *SMALL, "--out", str(tmp_path / "x"), *argv]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "facescan: error:" in err
    import re
    assert re.search(match, err), err
    assert not (tmp_path / "x").exists()


def test_existing_capture_is_not_overwritten(capture_dir, capsys):
    before = sorted(p.name for p in capture_dir.iterdir())
    assert main(["sim", "scan", "--subject-seed", "1", *SMALL, "--out", str(capture_dir)]) == 2
    assert "not empty" in capsys.readouterr().err
    assert sorted(p.name for p in capture_dir.iterdir()) == before


def test_scan_subject_checks_its_rig(tmp_path, data_dir):
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, scan_subject

    rig = SimulatedRig(RigGeometry(camera_size=(160, 120), projector_size=(256, 192)), spp=1)
    with pytest.raises(FacescanError, match="the rig given"):
        scan_subject(tmp_path / "x", subject_seed=1, resolution=(320, 240), projector=(256, 192), rig=rig)
    from facescan.acquisition.patterns import default_spec
    with pytest.raises(FacescanError, match="pattern spec"):
        scan_subject(tmp_path / "x", subject_seed=1, resolution=(160, 120), projector=(256, 192), rig=rig,
                     patterns=default_spec(1024, 768))
