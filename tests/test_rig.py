"""Rigs end to end on real renders: the serial rig over a pty with the emulated firmware's camera, and the in-process rig."""

import numpy as np
import pytest

from facescan.acquisition.capture import check_frames
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.reconstruct import reconstruct
from facescan.acquisition.rig import FrameSpool, OpenCVCamera, SerialScanRig, SimulatedCamera
from facescan.sim.rigs import SimRig
from facescan.acquisition.serial_rig import RigError
from facescan.errors import FacescanError
from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState
from facescan.sim.world import FirmwareCamera, SimWorld

PROJECTOR = (256, 192)


@pytest.fixture(scope="module")
def world(data_dir):
    world = SimWorld(resolution=(160, 120), projector=PROJECTOR, spp=1)
    world.place(11)
    return world


def serial_capture(world, spool_dir, *, faults=None, spec=None):
    spool = FrameSpool(spool_dir)
    state = FirmwareState(projector_width=PROJECTOR[0], projector_height=PROJECTOR[1],
                          on_expose=FirmwareCamera(world, spool))
    with FirmwareServer(state, faults) as fw:
        rig = SerialScanRig(fw.port, SimulatedCamera(spool, timeout=20), world.calibration, reply_timeout=3.0, retries=4)
        try:
            return rig.capture(spec or default_spec(*PROJECTOR)), state
        finally:
            rig.close()


def test_serial_scan_over_a_pty_reconstructs_the_face(world, tmp_path):
    capture, state = serial_capture(world, tmp_path / "spool")
    assert capture.frames.shape == (default_spec(*PROJECTOR).n_frames, 120, 160)
    assert [name for name, _ in state.log].count("TRIGGER") == capture.frames.shape[0]
    capture.ground_truth = world.ground_truth()
    _, report = reconstruct(capture)
    assert report["object_valid_fraction"] > 0.8
    assert report["median_error_mm"] < 1.0


def test_serial_scan_survives_a_babbling_line(world, tmp_path):
    capture, _ = serial_capture(world, tmp_path / "spool", faults=FaultPlan(garbage=0.3, duplicate=0.2, seed=5))
    check_frames(capture.frames, capture.spec)  # complete, in order, complementary pairs


def test_wrongly_driven_sequence_gives_wrong_frames(world, tmp_path):
    """A host that shows pattern k+1 while it believes it shows k gets frames that fail the capture checks."""
    spool = FrameSpool(tmp_path / "spool")
    spec = default_spec(*PROJECTOR)
    state = FirmwareState(projector_width=PROJECTOR[0], projector_height=PROJECTOR[1],
                          on_expose=FirmwareCamera(world, spool))
    with FirmwareServer(state) as fw:
        rig = SerialScanRig(fw.port, SimulatedCamera(spool), world.calibration, reply_timeout=3.0)
        rig.device.load(spec.n_frames, spec.to_dict())
        frames = []
        for k in range(spec.n_frames):
            rig.device.show((k + 1) % spec.n_frames)  # off by one
            frames.append(rig.camera.read(rig.device.trigger(1000) - 1))
        rig.close()
    with pytest.raises(FacescanError):
        check_frames(np.stack(frames), spec)


def test_disconnect_mid_scan_aborts_and_returns_nothing(world, tmp_path):
    with pytest.raises(RigError, match="scan aborted at pattern"):
        serial_capture(world, tmp_path / "spool", faults=FaultPlan(disconnect_at=8))


def test_projector_of_another_size_is_refused(world, tmp_path):
    with FirmwareServer(FirmwareState(projector_width=1024, projector_height=768)) as fw:
        with pytest.raises(RigError, match="calibration is for 256x192"):
            SerialScanRig(fw.port, SimulatedCamera(FrameSpool(tmp_path)), world.calibration)


def test_in_process_rig_gives_the_same_capture_format(world):
    spec = default_spec(*PROJECTOR)
    capture = SimRig(world).capture(spec)
    check_frames(capture.frames, spec)
    assert capture.ground_truth["mask"].any() and capture.calibration is world.calibration


def test_camera_without_firmware_times_out_clearly(tmp_path):
    with pytest.raises(RigError, match="no frame 0"):
        SimulatedCamera(FrameSpool(tmp_path), timeout=0.1).read(0)


def test_missing_real_camera_is_a_clear_error():
    with pytest.raises(RigError, match="could not be opened"):
        OpenCVCamera("/dev/facescan-no-camera")


class ShrinkingCamera(SimulatedCamera):
    """The simulated camera, but from its fifth frame on it delivers a cropped image (a camera reconfigured mid-scan)."""

    def read(self, frame_number):
        frame = super().read(frame_number)
        return frame[:-8] if frame_number >= 4 else frame


def test_a_frame_of_another_size_mid_scan_aborts_clearly(world, tmp_path):
    spool = FrameSpool(tmp_path / "spool")
    state = FirmwareState(projector_width=PROJECTOR[0], projector_height=PROJECTOR[1],
                          on_expose=FirmwareCamera(world, spool))
    with FirmwareServer(state) as fw:
        rig = SerialScanRig(fw.port, ShrinkingCamera(spool, timeout=20), world.calibration, reply_timeout=3.0)
        try:
            with pytest.raises(RigError, match=r"scan aborted at pattern 5 of .*frame 4 is 160x112 px, its first was 160x120"):
                rig.capture(default_spec(*PROJECTOR))
            assert state.log[-1][0] == "ABORT"
        finally:
            rig.close()
