"""Every codec preset rendered by the Mitsuba rig and decoded: known projector coordinates and ranges come back."""

import numpy as np
import pytest

from facescan.acquisition.capture import read_capture
from facescan.acquisition.decoding import decode
from facescan.acquisition.patterns import parse_patterns
from facescan.acquisition.triangulation import triangulate
from facescan.errors import FacescanError
from facescan.sim.camera_model import CameraModel
from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, subject_surface

PROJECTOR = (1024, 768)


@pytest.fixture(scope="module")
def rig():
    rig = SimulatedRig(RigGeometry(camera_size=(320, 240), projector_size=PROJECTOR), spp=1)
    surface, labels, info = subject_surface(1004, expression="jaw_open_full")
    rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
    return rig


def projector_columns(rig, points):
    calib = rig.calibration
    p = points.reshape(-1, 3).astype(np.float64) @ calib.R.T + calib.T
    K = calib.projector_matrix
    return (K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2]).reshape(points.shape[:2])


# (preset, largest accepted coordinate error on 97 % of valid lit pixels, px): the phase codecs' sub-pixel
# decode, or half a stripe (+ 0.1 px) for Gray code alone, which gives the stripe centre.
CASES = [("facescan-default", 0.1), ("facescan-multifreq", 0.1), ("slstudio-2x3", 0.1),
         ("opencv-graycode", 0.6), ("slstudio-gray", 0.6)]


@pytest.mark.parametrize("preset, tolerance_px", CASES)
def test_codec_decodes_the_true_projector_column(rig, preset, tolerance_px):
    spec = parse_patterns(f"{preset}:{PROJECTOR[0]}x{PROJECTOR[1]}")
    camera = CameraModel(bit_depth=16, full_well_e=1e7, read_noise_e=0.0)   # the decoder's own error, not noise
    frames = rig.capture(spec, camera=camera, ambient=0.05, seed=0)
    dec = decode(frames, spec)
    truth = rig.ground_truth()
    face = truth.lit & (truth.label == 0)
    seen = face & dec.valid_x
    # Gray code alone at a camera this coarse cannot resolve the finest 1 px stripes everywhere.
    assert seen.sum() > (0.95 if spec.phase_steps else 0.5) * face.sum()
    error = np.abs(dec.proj_x[seen] - projector_columns(rig, truth.points)[seen])
    assert np.percentile(error, 97) < tolerance_px, np.percentile(error, [50, 90, 97, 99])
    grid = triangulate(dec, rig.calibration)
    both = grid.valid & face
    range_error = np.linalg.norm(grid.points[both] - truth.points[both], axis=1)
    assert np.median(range_error) < (0.05 if spec.phase_steps else 0.5)


def test_codec_whose_frame_count_does_not_match_the_folder(tmp_path):
    import cv2

    for k in range(10):
        cv2.imwrite(str(tmp_path / f"frameSeq_{k}.bmp"), np.full((30, 40), 100, np.uint8))
    with pytest.raises(FacescanError, match=r"12.*10|10.*12"):
        read_capture(tmp_path, patterns="slstudio-gray:1024x768")
    with pytest.raises(FacescanError, match=r"6.*10|10.*6"):
        read_capture(tmp_path, patterns="slstudio-2x3:1024x768")
