"""End to end: a synthetic capture directory -> reconstruct / `facescan reconstruct` -> PLY + report."""

import json

import numpy as np
import pytest

from facescan.acquisition.capture import Capture, example_calibration, simulate_capture, write_capture
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.reconstruct import reconstruct
from facescan.geometry.mesh_io import read_ply
from facescan.calibration.model import save_calibration
from facescan.station.cli import main
from facescan.errors import FacescanError

SPEC = default_spec(1024, 768, stripe=8, phase_steps=4)


@pytest.fixture(scope="module")
def sphere_capture():
    calib = example_calibration((200, 150))
    return simulate_capture(calib, SPEC, sphere=((0.0, 0.0, 600.0), 80.0), supersample=2, noise=0.004, rng=7)


def test_reconstruct_capture_dir_against_ground_truth(tmp_path, sphere_capture):
    directory = write_capture(tmp_path / "cap", sphere_capture.frames, SPEC,
                              calibration=sphere_capture.calibration, ground_truth=sphere_capture.ground_truth)
    surface, report = reconstruct(directory)
    assert report["object_valid_fraction"] > 0.9
    assert report["median_error_mm"] < 0.1
    assert report["rms_error_mm"] < 0.25
    assert abs(report["bias_mm"]) < 0.05
    assert 0.5 < report["valid_fraction"] <= 1.0 and report["seconds"] > 0
    # The mesh: vertices on the sphere or the background plane, albedo from the white frame.
    v = surface.vertices
    on_sphere = np.abs(np.linalg.norm(v - [0, 0, 600.0], axis=1) - 80.0) < 1.0
    on_plane = np.abs(v[:, 2] - 700.0) < 1.0
    assert (on_sphere | on_plane).mean() > 0.99
    assert surface.albedo is not None and surface.n_faces > surface.n_vertices


def test_reconstruct_ray_ray_and_external_calibration(tmp_path, sphere_capture):
    directory = write_capture(tmp_path / "cap", sphere_capture.frames, SPEC, ground_truth=sphere_capture.ground_truth)
    with pytest.raises(FacescanError, match="--calib"):
        reconstruct(directory)
    calib_file = save_calibration(sphere_capture.calibration, tmp_path / "rig.yaml")
    _, report = reconstruct(directory, calib_file, method="ray-ray")
    assert report["median_error_mm"] < 0.1


def test_cli_writes_ply_and_json(tmp_path, sphere_capture, capsys):
    directory = write_capture(tmp_path / "cap", sphere_capture.frames, SPEC,
                              calibration=sphere_capture.calibration, ground_truth=sphere_capture.ground_truth)
    out = tmp_path / "scan.ply"
    assert main(["reconstruct", str(directory), "--out", str(out), "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    for key in ("valid_fraction", "seconds", "median_error_mm", "rms_error_mm", "bias_mm"):
        assert isinstance(report[key], float), key
    assert read_ply(out).n_vertices == report["n_vertices"]


def test_cli_reports_a_bad_capture_in_one_line(tmp_path, capsys):
    assert main(["reconstruct", str(tmp_path), "--out", str(tmp_path / "x.ply")]) == 2
    err = capsys.readouterr().err
    assert "no capture.json" in err and "Traceback" not in err
    assert not (tmp_path / "x.ply").exists()


def test_too_few_valid_pixels(sphere_capture):
    frames = sphere_capture.frames.copy()
    frames[SPEC.white_index] = frames[SPEC.black_index]          # nothing is lit...
    frames[SPEC.white_index, 70:72, 100:102] += 0.5              # ...but four pixels
    cap = Capture(frames, SPEC, sphere_capture.calibration)
    with pytest.raises(FacescanError, match="only .* pixels decoded"):
        reconstruct(cap)


def test_gray_code_only_capture_keeps_its_quantized_surface():
    """Gray code alone quantizes depth by whole stripes; the flying-pixel test must not take those steps for edges."""
    from facescan.acquisition.patterns import opencv_graycode_spec

    from dataclasses import replace

    # A long lens (as on the real procam rig): one projector column spans many camera pixels of depth.
    calib = replace(example_calibration((200, 150), distortion=False),
                    camera_matrix=np.array([[20000.0, 0, 99.5], [0, 20000.0, 74.5], [0, 0, 1]]))
    spec = opencv_graycode_spec(1024, 768)
    cap = simulate_capture(calib, spec, plane=((0.0, 0.0, 1.0), 650.0), supersample=1, noise=0.003, rng=2)
    _, report = reconstruct(cap)
    assert report["object_valid_fraction"] > 0.95   # without the quantization allowance: 0.86
    assert report["median_error_mm"] < 1.0
