"""Rigs end to end: the serial rig over a pty with the emulated firmware's camera or a recorded one, the in-process
rig, and the rigs chosen by name (`open_rig`), the HDMI rig on a real X server (Xvfb)."""

import cv2
import numpy as np
import pytest

from facescan.acquisition.capture import check_frames, example_calibration, simulate_capture
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.projectors import VirtualDisplay
from facescan.acquisition.reconstruct import reconstruct
from facescan.acquisition.rig import FrameSpool, OpenCVCamera, SerialScanRig, SimulatedCamera, SoftwareSyncRig
from facescan.calibration.model import save_calibration
from facescan.sim.rigs import SimRig
from facescan.acquisition.serial_rig import RigError
from facescan.errors import FacescanError
from facescan.sim.firmware import FaultPlan, FirmwareServer, FirmwareState
from facescan.sim.world import FirmwareCamera, SimWorld
from facescan.station.rigs import measure_display_latency, open_rig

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


# ------------------------------------------------------------------ a recorded camera, and rigs by name

@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """A capture of the analytic scene (plane + sphere) recorded as a 16-bit PNG sequence, with its calibration file."""
    folder = tmp_path_factory.mktemp("recording")
    calibration = example_calibration((160, 120))
    capture = simulate_capture(calibration, default_spec(1024, 768), sphere=((0.0, 0.0, 600.0), 60.0), rng=7)
    (folder / "frames").mkdir()
    for k, frame in enumerate(capture.frames):
        cv2.imwrite(str(folder / "frames" / f"{k:04d}.png"), np.rint(frame * 65535).astype(np.uint16))
    return {"frames": str(folder / "frames" / "%04d.png"), "calib": str(save_calibration(calibration, folder / "calib.yaml")),
            "capture": capture}


def reconstructs_like_the_recording(capture, recording):
    capture.ground_truth = recording["capture"].ground_truth
    _, report = reconstruct(capture)
    assert report["object_valid_fraction"] > 0.9
    assert report["median_error_mm"] < 0.5
    return report


def test_hardware_triggered_rig_with_an_opencv_camera_on_a_recording(recording):
    """Controller over a pty + an OpenCV camera replaying a recorded scan, one frame per TRIGGER."""
    state = FirmwareState()
    with FirmwareServer(state) as fw:
        rig, world = open_rig(f"serial:{fw.port}", camera=f"opencv:{recording['frames']}", calib=recording["calib"])
        try:
            assert world is None and isinstance(rig.camera, OpenCVCamera)
            capture = rig.capture(default_spec(1024, 768))
        finally:
            rig.close()
    assert [name for name, _ in state.log].count("TRIGGER") == capture.frames.shape[0]
    reconstructs_like_the_recording(capture, recording)


def test_software_synchronised_rig_by_name_on_a_virtual_display(recording):
    """`hdmi:0@DISPLAY`: the projector full screen on Xvfb at the calibrated 1024x768, the recording as its camera."""
    with VirtualDisplay(1024, 768) as screen:
        rig, world = open_rig(f"hdmi:0@{screen.name}", camera=f"opencv:{recording['frames']}",
                              calib=recording["calib"], display_latency=0.0)
        try:
            assert world is None and isinstance(rig, SoftwareSyncRig) and rig.name == f"hdmi:0@{screen.name}"
            capture = rig.capture(default_spec(1024, 768))
            assert rig.status()["connected"]
        finally:
            rig.close()
    assert capture.meta["camera"] == f"opencv:{recording['frames']}"
    reconstructs_like_the_recording(capture, recording)


def test_rig_names_that_cannot_work_are_clear_errors(recording):
    with pytest.raises(FacescanError, match="needs its calibration"):
        open_rig("hdmi:0", camera="opencv:0")
    with pytest.raises(FacescanError, match="needs the display latency: --display-latency"):
        open_rig("hdmi:0", camera="opencv:0", calib=recording["calib"])
    with pytest.raises(FacescanError, match="unknown camera 'sim:/tmp' for rig hdmi:0"):
        open_rig("hdmi:0", camera="sim:/tmp", calib=recording["calib"], display_latency=0.1)
    with pytest.raises(FacescanError, match="needs a camera"):
        open_rig("serial:/dev/null", calib=recording["calib"])
    with pytest.raises(FacescanError, match="unknown rig 'usb'.*hdmi:MONITOR"):
        open_rig("usb")
    with pytest.raises(FacescanError, match="measured on an HDMI rig"):
        measure_display_latency("serial:/dev/ttyACM0", "opencv:0")
    with pytest.raises(RigError, match="cannot open X display ':4095'"):
        open_rig("hdmi:0@:4095", camera=f"opencv:{recording['frames']}", calib=recording["calib"], display_latency=0.1)
