"""Rigs: the one thing the pipeline asks of a scanner, `capture(spec) -> Capture`, and the two real kinds.

`Rig`
    The protocol every rig implements; the simulated rigs live in
    `facescan.sim.rigs`, the choice by name in `facescan.station.rigs`.
`SerialScanRig`
    Hardware-triggered: a projector/camera controller on a serial line
    (`facescan.acquisition.serial_rig`), real hardware or the emulated
    firmware, plus a trigger-input camera that delivers the frame of each
    exposure.
`SoftwareSyncRig`
    Software-synchronised: an HDMI projector (`facescan.acquisition.projectors`)
    and a free-running camera, no controller. Show pattern k, wait the display
    latency, grab a frame, next. `calibrate_display_latency` measures that
    latency with the rig's own camera.

Every rig returns the same `facescan.acquisition.capture.Capture` (frames in spec order,
the spec, the calibration), which `write_capture` stores in the directory format
`facescan reconstruct` reads. A capture is complete or it is not returned: a
failure mid-sequence aborts (the controller, or the projector goes black) and
raises, so no half scan is ever reconstructed or enrolled.

Camera backends live in `facescan.acquisition.cameras`; `FrameSpool`,
`SimulatedCamera` and `OpenCVCamera` are also importable from here.
"""

from __future__ import annotations

import itertools
import time
from typing import Callable, Protocol

import numpy as np

from facescan.acquisition.cameras import FrameSpool, OpenCVCamera, SimulatedCamera  # noqa: F401  (names kept here)
from facescan.acquisition.capture import Capture
from facescan.acquisition.patterns import PatternSpec, generate_patterns
from facescan.acquisition.serial_rig import RigError, SerialRig
from facescan.calibration.model import RigCalibration
from facescan.errors import FacescanError

Progress = Callable[[int, int], None] | None


class Rig(Protocol):
    """What the pipeline needs from a scanner."""

    name: str
    calibration: RigCalibration

    def capture(self, spec: PatternSpec, *, progress: Progress = None) -> Capture: ...

    def status(self) -> dict: ...

    def close(self) -> None: ...


class FrameStack:
    """The (n, H, W) float32 block a scan's frames go into, sized by the first frame; refuses a frame of another size."""

    def __init__(self, n_frames: int):
        self.n_frames = int(n_frames)
        self.frames = None

    def put(self, index: int, frame: np.ndarray) -> None:
        if self.frames is None:  # filled in place: no list to stack and convert (2 x 46 MB at 640x480)
            self.frames = np.empty((self.n_frames, *frame.shape), np.float32)
        elif frame.shape != self.frames.shape[1:]:
            raise RigError(f"the camera's frame {index} is {frame.shape[1]}x{frame.shape[0]} px, "
                           f"its first was {self.frames.shape[2]}x{self.frames.shape[1]}")
        self.frames[index] = frame


# ------------------------------------------------------------------ hardware-triggered

class SerialScanRig:
    """A rig controller on a serial port plus a camera: shows each pattern, triggers, collects the frame."""

    def __init__(self, port: str, camera, calibration: RigCalibration, *, exposure_us: int = 20000,
                 reply_timeout: float = 1.0, retries: int = 3):
        self.name = f"serial:{port}"
        self.device = SerialRig(port, reply_timeout=reply_timeout, retries=retries)
        self.camera = camera
        self.calibration = calibration
        self.exposure_us = int(exposure_us)
        self.info = self.device.hello()
        width, height = self.info["projector_width"], self.info["projector_height"]
        if (width, height) != calibration.projector_size:
            raise RigError(f"the rig's projector is {width}x{height} but the calibration is for "
                           f"{calibration.projector_size[0]}x{calibration.projector_size[1]}: use this rig's calibration")

    def capture(self, spec: PatternSpec, *, progress: Progress = None) -> Capture:
        """Run the whole pattern sequence; abort the controller and raise on any failure."""
        self.calibration.check_projector_size(*spec.projector_size)
        n = spec.n_frames
        stack = FrameStack(n)
        shown = -1
        try:
            self.device.load(n, spec.to_dict())
            for k in range(n):
                shown = k
                self.device.show(k)
                counter = self.device.trigger(self.exposure_us)
                stack.put(k, self.camera.read(counter - 1))
                if progress:
                    progress(k + 1, n)
            self.device.show(0xFFFF)
        except (RigError, FacescanError) as error:
            self._abort_quietly()
            raise RigError(f"scan aborted at pattern {shown + 1} of {n} on {self.name}; nothing was kept. {error}") from None
        return Capture(stack.frames, spec, calibration=self.calibration,
                       meta={"rig": self.name, "firmware": self.info.get("firmware"), "stats": dict(self.device.stats)})

    def _abort_quietly(self) -> None:
        try:
            self.device.abort()
        except RigError:
            pass  # the line is already gone; the error that brought us here says why

    def status(self) -> dict:
        stats = self.device.stats
        return {"rig": self.name, "connected": True, "firmware": self.info.get("firmware"),
                "retries": stats["retries"], "faults": ", ".join(f"{k} {v}" for k, v in stats.items() if v and k != "retries")}

    def close(self) -> None:
        self.device.close()
        self.camera.close()


# ------------------------------------------------------------------ software-synchronised

def wait_until(deadline: float) -> None:
    """Sleep until `time.perf_counter()` reaches `deadline` (returns at once if it has)."""
    remaining = deadline - time.perf_counter()
    if remaining > 0:
        time.sleep(remaining)


class SoftwareSyncRig:
    """An HDMI projector and a free-running camera, no controller: show k, wait the display latency, grab, next.

    Parameters
    ----------
    projector
        `facescan.acquisition.projectors.HdmiProjector` (or anything with its
        `name`, `size`, `load`, `show`, `blank`, `close`).
    camera
        A camera backend (`facescan.acquisition.cameras`).
    calibration : RigCalibration
        Its projector size must be the projector's monitor size.
    display_latency_s : float
        From `show` returning to the first frame `camera.read` delivers of
        the new pattern: measure it with `calibrate_display_latency`.
    """

    def __init__(self, projector, camera, calibration: RigCalibration, *, display_latency_s: float):
        self.name = f"hdmi:{projector.name}"
        self.projector = projector
        self.camera = camera
        self.calibration = calibration
        self.display_latency_s = float(display_latency_s)
        if self.display_latency_s < 0:
            raise RigError(f"the display latency must be >= 0 s, got {self.display_latency_s}")
        if tuple(projector.size) != tuple(calibration.projector_size):
            raise RigError(f"the projector's monitor is {projector.size[0]}x{projector.size[1]} but the calibration "
                           f"is for {calibration.projector_size[0]}x{calibration.projector_size[1]}: set the "
                           "monitor's mode to the calibrated size or use this rig's calibration")

    def capture(self, spec: PatternSpec, *, progress: Progress = None) -> Capture:
        """Run the whole pattern sequence; black screen and raise on any failure."""
        self.calibration.check_projector_size(*spec.projector_size)
        n = spec.n_frames
        stack = FrameStack(n)
        shown = -1
        try:
            self.projector.load(generate_patterns(spec))
            for k in range(n):
                shown = k
                presented = self.projector.show(k)
                wait_until(presented + self.display_latency_s)
                stack.put(k, self.camera.read(k))
                if progress:
                    progress(k + 1, n)
        except (RigError, FacescanError) as error:
            raise RigError(f"scan aborted at pattern {shown + 1} of {n} on {self.name}; nothing was kept. {error}") from None
        finally:
            self.projector.blank()
        return Capture(stack.frames, spec, calibration=self.calibration,
                       meta={"rig": self.name, "camera": self.camera.name, "display_latency_s": self.display_latency_s,
                             "camera_settings": dict(getattr(self.camera, "settings", {}))})

    def status(self) -> dict:
        return {"rig": self.name, "connected": True, "firmware": "none (software-synchronised)", "retries": 0,
                "faults": ""}

    def close(self) -> None:
        self.projector.close()
        self.camera.close()


def _frame_level(frame: np.ndarray, region: np.ndarray) -> float:
    return float(np.mean(frame[region]))


def calibrate_display_latency(projector, camera, *, max_delay_s: float = 0.5, step_s: float = 0.01,
                              trials: int = 3, tolerance: float = 0.1) -> dict:
    """The shortest wait after `projector.show` at which `camera.read` always sees the new screen.

    The camera looks at the projected screen (a white card or wall). First the
    black and white screens are taken after a long wait (`max_delay_s`) as
    references; the camera's pixels whose white - black swing is at least half
    the largest are the lit region, and a frame's level is its mean there.
    Then for each delay d = 0, step_s, 2 step_s, ...: settle on black, and
    alternate white and black `trials` times each, grabbing one frame d after
    each switch. The first d at which every frame is within `tolerance` of the
    swing from its own screen's reference is the latency; a frame that mixes
    the old and the new screen (exposed across the switch) fails it.

    Returns {'latency_s', 'black', 'white', 'delays_s', 'passed'} (the last two
    per delay tried). Raises RigError if the camera does not see the screen
    change or no delay up to `max_delay_s` works.
    """
    grabbed = itertools.count()

    def grab_after(level: int, delay: float) -> np.ndarray:
        wait_until(projector.show_level(level) + delay)
        return camera.read(next(grabbed))

    black_frame, white_frame = grab_after(0, max_delay_s), grab_after(255, max_delay_s)
    swing_map = white_frame - black_frame
    if swing_map.max() <= 0.05:
        raise RigError(f"the camera does not see the projector change (white - black at most {swing_map.max():.3f}): "
                       "aim the camera at the projected screen and check its exposure")
    region = swing_map >= 0.5 * swing_map.max()
    black, white = _frame_level(black_frame, region), _frame_level(white_frame, region)
    slack = tolerance * (white - black)
    delays, passed = [], []
    for step in range(int(round(max_delay_s / step_s)) + 1):
        delay = step * step_s
        grab_after(0, max_delay_s)
        ok = True
        for _ in range(trials):
            for level, reference in ((255, white), (0, black)):
                if abs(_frame_level(grab_after(level, delay), region) - reference) > slack:
                    ok = False
                    break
            if not ok:
                break
        delays.append(delay)
        passed.append(ok)
        if ok:
            projector.blank()
            return {"latency_s": delay, "black": black, "white": white, "delays_s": delays, "passed": passed}
    projector.blank()
    raise RigError(f"the camera never saw the new screen within {max_delay_s:.3f} s of showing it: try a longer "
                   "--max-delay, or a camera with a shorter frame queue")
