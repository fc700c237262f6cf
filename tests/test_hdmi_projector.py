"""The HDMI projector on a real X server (Xvfb): the screen read back bit for bit, and whole software-synchronised scans.

The tests start their own Xvfb on a free display number and fail (not skip) when it is
missing. The camera that looks at the screen is `FramebufferCameraDouble`, a test double
reading Xvfb's framebuffer file: one camera pixel is one projector pixel.
"""

import subprocess
import sys

import numpy as np
import pytest

from facescan.acquisition.cameras import FramebufferCameraDouble, read_xwd
from facescan.acquisition.decoding import decode
from facescan.acquisition.patterns import default_spec, generate_patterns, opencv_graycode_spec
from facescan.acquisition.projectors import HdmiProjector, VirtualDisplay, display_levels, parse_monitor
from facescan.acquisition.rig import SoftwareSyncRig, calibrate_display_latency
from facescan.acquisition.serial_rig import RigError
from facescan.calibration.model import RigCalibration
from facescan.errors import FacescanError

# Not a multiple of 4 wide: texture rows of any width must reach the screen unpadded.
SCREEN = (250, 150)


@pytest.fixture(scope="module")
def screen():
    with VirtualDisplay(*SCREEN) as display:
        yield display


@pytest.fixture
def projector(screen):
    with HdmiProjector(0, x_display=screen.name) as projector:
        yield projector


def on_screen(screen) -> np.ndarray:
    """What the X server shows, (H, W, 3) uint8."""
    return read_xwd(screen.framebuffer)


def assert_grey_screen_is(screen, levels: np.ndarray, what: str) -> None:
    shown = on_screen(screen)
    for channel in range(3):
        wrong = shown[:, :, channel] != levels
        assert not wrong.any(), f"{what}: {wrong.sum()} pixels differ in channel {channel}, first at {np.argwhere(wrong)[0]}"


@pytest.mark.parametrize("spec", [default_spec(*SCREEN), opencv_graycode_spec(*SCREEN)],
                         ids=["facescan-default", "opencv-graycode"])
def test_every_pattern_reaches_the_screen_bit_for_bit(screen, projector, spec):
    assert projector.size == SCREEN
    patterns = generate_patterns(spec)
    projector.load(patterns)
    for k in range(spec.n_frames):
        projector.show(k)
        expected = np.rint(patterns[k].astype(np.float64) * 255).astype(np.uint8)  # the 8-bit pattern, nothing else
        assert_grey_screen_is(screen, expected, f"pattern {k} ({spec.frame_names()[k]})")


def test_levels_follow_the_projector_gamma(screen):
    ramp = np.tile(np.linspace(0.0, 1.0, SCREEN[0], dtype=np.float32), (SCREEN[1], 1))
    expected = np.rint(255 * ramp.astype(np.float64) ** (1 / 2.2)).astype(np.uint8)
    with HdmiProjector(0, x_display=screen.name, gamma=2.2) as projector:
        projector.load(ramp[None])
        projector.show(0)
        assert_grey_screen_is(screen, expected, "gamma 2.2 ramp")
    assert (expected[:, 1:-1] > np.rint(255 * ramp[:, 1:-1])).all()  # the correction brightens mid-tones


def test_uniform_levels_and_blank(screen, projector):
    for level in (255, 128, 0):
        projector.show_level(level)
        assert_grey_screen_is(screen, np.full(SCREEN[::-1], level, np.uint8), f"level {level}")
    projector.show_level(200)
    projector.blank()
    assert_grey_screen_is(screen, np.zeros(SCREEN[::-1], np.uint8), "blank")


def test_xwd_reader_agrees_with_the_x_servers_own_dump(screen, projector):
    """`xwd -root` (x11-apps) asks the server for its screen; the framebuffer file must read the same."""
    patterns = generate_patterns(default_spec(*SCREEN))
    projector.load(patterns)
    projector.show(3)
    dump = subprocess.run(["xwd", "-root", "-silent", "-display", screen.name], check=True, capture_output=True).stdout
    assert np.array_equal(read_xwd(dump), on_screen(screen))
    assert np.array_equal(read_xwd(dump)[:, :, 0], display_levels(patterns[3]))


def test_wrong_patterns_and_monitors_are_refused_clearly(screen, projector):
    with pytest.raises(RigError, match="do not fit the 250x150 monitor"):
        projector.load(generate_patterns(default_spec(256, 192)))
    with pytest.raises(RigError, match="pattern 0 was not loaded"):
        projector.show(0)
    with pytest.raises(RigError, match="monitor 3 does not exist"):
        HdmiProjector(3, x_display=screen.name)
    with pytest.raises(RigError, match="cannot open X display"):
        HdmiProjector(0, x_display=":4095")
    with pytest.raises(FacescanError, match="give the monitor number"):
        parse_monitor("left")
    assert parse_monitor("1@:7") == (1, ":7") and parse_monitor("0") == (0, None)


def test_missing_xvfb_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    with pytest.raises(FacescanError, match="apt-get install xvfb"):
        VirtualDisplay().start()


def test_the_package_imports_without_pyglet():
    """pyglet is the `rig` extra: without it everything imports, and the projector says what to install."""
    code = ("import sys; sys.modules['pyglet'] = None\n"
            "import facescan.acquisition.projectors as p, facescan.station.rigs\n"
            "try:\n    p.HdmiProjector(0, x_display=':0')\n"
            "except p.FacescanError as e:\n    print(e)\n")
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True).stdout
    assert "pip install 'facescan[rig]'" in out


# ------------------------------------------------------------------ software-synchronised scans

def screen_calibration() -> RigCalibration:
    """A calibration whose camera is the screen itself (the double has no optics): only the sizes matter here."""
    width, height = SCREEN
    matrix = np.array([[300.0, 0, width / 2], [0, 300.0, height / 2], [0, 0, 1]])
    return RigCalibration(matrix, np.zeros(5), SCREEN, matrix, np.zeros(5), SCREEN, np.eye(3), np.array([100.0, 0, 0]))


def assert_decodes_to_the_projector_pixels(capture) -> None:
    decoded = decode(capture.frames, capture.spec)
    rows, columns = np.mgrid[0:SCREEN[1], 0:SCREEN[0]]
    assert decoded.valid.all(), f"{(~decoded.valid).sum()} camera pixels did not decode"
    assert np.array_equal(np.rint(decoded.proj_x), columns) and np.array_equal(np.rint(decoded.proj_y), rows)
    assert np.abs(decoded.proj_x - columns).max() < 0.05 and np.abs(decoded.proj_y - rows).max() < 0.05


def test_software_synchronised_scan_decodes_to_the_projector_pixels(screen, projector):
    camera = FramebufferCameraDouble(screen.framebuffer)
    rig = SoftwareSyncRig(projector, camera, screen_calibration(), display_latency_s=0.0)
    spec = default_spec(*SCREEN)
    done = []
    capture = rig.capture(spec, progress=lambda k, n: done.append(k))
    assert capture.frames.shape == (spec.n_frames, SCREEN[1], SCREEN[0]) and done == list(range(1, spec.n_frames + 1))
    assert capture.meta["rig"] == f"hdmi:0@{screen.name}" and capture.meta["display_latency_s"] == 0.0
    assert_decodes_to_the_projector_pixels(capture)
    assert_grey_screen_is(screen, np.zeros(SCREEN[::-1], np.uint8), "after the scan")  # the rig left it black


def test_latency_calibration_finds_a_lagging_camera_and_the_scan_then_decodes(screen, projector):
    """A camera that sees the screen 50 ms late: no wait gives stale frames; the calibrated wait gives exact ones."""
    lag = 0.05
    camera = FramebufferCameraDouble(screen.framebuffer, lag_s=lag)
    try:
        spec = default_spec(*SCREEN)
        stale = SoftwareSyncRig(projector, camera, screen_calibration(), display_latency_s=0.0).capture(spec)
        decoded = decode(stale.frames, spec)
        columns = np.mgrid[0:SCREEN[1], 0:SCREEN[0]][1]
        assert not (decoded.valid & (np.rint(decoded.proj_x) == columns)).mean() > 0.5

        result = calibrate_display_latency(projector, camera, max_delay_s=0.3, step_s=0.01, trials=2)
        assert lag <= result["latency_s"] <= 0.3
        assert result["passed"][-1] and not any(result["passed"][:-1])
        assert (result["black"], result["white"]) == (0.0, 1.0)
        # One step of margin, and more, as a rig would use it: the frame must be the new one, never stale.
        rig = SoftwareSyncRig(projector, camera, screen_calibration(), display_latency_s=result["latency_s"] + 0.05)
        assert_decodes_to_the_projector_pixels(rig.capture(spec))
    finally:
        camera.close()


def test_latency_calibration_refuses_a_camera_that_sees_no_change(screen, projector):
    class DarkCameraDouble:
        """Test double for a camera with its lens cap on."""
        name = "dark"

        def read(self, frame_number):
            return np.zeros(SCREEN[::-1], np.float32)

    with pytest.raises(RigError, match="does not see the projector change"):
        calibrate_display_latency(projector, DarkCameraDouble(), max_delay_s=0.01)


def test_software_rig_refuses_a_calibration_of_another_projector(screen, projector):
    other = screen_calibration()
    other = RigCalibration(other.camera_matrix, other.camera_dist, other.camera_size, other.projector_matrix,
                           other.projector_dist, (1024, 768), other.R, other.T)
    with pytest.raises(RigError, match="monitor is 250x150 but the calibration is for 1024x768"):
        SoftwareSyncRig(projector, FramebufferCameraDouble(screen.framebuffer), other, display_latency_s=0.0)


def test_a_camera_failing_mid_scan_aborts_and_blanks(screen, projector):
    class FailingCameraDouble(FramebufferCameraDouble):
        """The screen camera, unplugged after its fifth frame."""

        def read(self, frame_number):
            if frame_number >= 5:
                raise RigError("camera unplugged")
            return super().read(frame_number)

    rig = SoftwareSyncRig(projector, FailingCameraDouble(screen.framebuffer), screen_calibration(), display_latency_s=0.0)
    with pytest.raises(RigError, match=r"scan aborted at pattern 6 of \d+ on hdmi:.*camera unplugged"):
        rig.capture(default_spec(*SCREEN))
    assert_grey_screen_is(screen, np.zeros(SCREEN[::-1], np.uint8), "after the aborted scan")
