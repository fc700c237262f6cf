"""SLStudio-style captures through the command line alone: Mitsuba-rendered frames as frameSeq_%d.bmp + calibration.xml."""

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from facescan.acquisition.patterns import parse_patterns
from facescan.calibration.formats import write_slstudio
from facescan.geometry.mesh_io import read_ply
from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, subject_surface
from facescan.station.cli import main

CAMERA = (336, 270)       # SLStudio's 1688x1352 camera at a fifth of its size
PROJECTOR = (912, 570)    # and its 1824x1140 projector at half (SLStudio's Gray code needs > 512 columns)


def write_slstudio_folder(folder: Path, frames: np.ndarray) -> Path:
    """Frames as SLStudio saves them: 8-bit BMP named frameSeq_<k>.bmp, no capture.json."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"frameSeq_{k}.bmp"), np.clip(np.rint(frame * 255.0), 0, 255).astype(np.uint8))
    return folder


@pytest.fixture(scope="module")
def rig():
    rig = SimulatedRig(RigGeometry(camera_size=CAMERA, projector_size=PROJECTOR), spp=1)
    surface, labels, info = subject_surface(1003, expression="smile_open_left")
    rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
    return rig


# At this reduced camera size SLStudio's finest Gray bits (1 projector px) fall below the camera's resolution
# (2.7 projector px per camera px), so its Gray codec keeps fewer pixels than the phase codec.
@pytest.mark.parametrize("preset, min_lit_valid", [("slstudio-gray", 0.5), ("slstudio-2x3", 0.9)])
def test_reconstruct_slstudio_folder_through_the_cli(rig, preset, min_lit_valid, tmp_path, capsys):
    from facescan.sim.camera_model import CameraModel

    name = f"{preset}:{PROJECTOR[0]}x{PROJECTOR[1]}"
    spec = parse_patterns(name)
    frames = rig.capture(spec, camera=CameraModel(), ambient=0.05, seed=1)
    folder = write_slstudio_folder(tmp_path / "scan", frames)
    calib_xml = write_slstudio(rig.calibration, tmp_path / "calibration.xml")
    assert not (folder / "capture.json").exists()
    out = tmp_path / "a.ply"
    assert main(["reconstruct", str(folder), "--patterns", name, "--calib", str(calib_xml), "--out", str(out),
                 "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["lit_valid_fraction"] > min_lit_valid, report
    # The points lie on the rendered face: compare with the ray-cast truth of the pixels they came from.
    truth = rig.ground_truth()
    surface = read_ply(out)
    face_depth = truth.depth[truth.lit]
    assert len(surface.vertices) > 0.5 * truth.lit.sum()
    z = np.asarray(surface.vertices)[:, 2]
    assert np.nanmin(face_depth) - 5 < np.median(z) < np.nanmax(face_depth) + 5
    # Each vertex is on some pixel's ray: its projection's truth is within a millimetre, median.
    K = rig.calibration.camera_matrix
    v = np.asarray(surface.vertices, np.float64)
    uv = np.rint((v[:, :2] / v[:, 2:3]) @ K[:2, :2].T + K[:2, 2]).astype(int)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < CAMERA[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < CAMERA[1])
    t = truth.points[uv[inside, 1], uv[inside, 0]]
    err = np.linalg.norm(v[inside] - t, axis=1)
    assert np.nanmedian(err) < 0.5, np.nanmedian(err)


def test_frame_count_mismatch_is_refused_naming_both(tmp_path, capsys):
    spec = parse_patterns("slstudio-gray:912x570")
    frames = np.zeros((spec.n_frames - 2, 40, 50), np.float32) + 0.5
    folder = write_slstudio_folder(tmp_path / "scan", frames)
    assert main(["reconstruct", str(folder), "--patterns", "slstudio-gray:912x570", "--out",
                 str(tmp_path / "a.ply")]) == 2
    err = capsys.readouterr().err
    assert "facescan: error:" in err and str(spec.n_frames) in err and str(spec.n_frames - 2) in err, err
