"""Rigs: the one thing the pipeline asks of a scanner, `capture(spec) -> Capture`, and the hardware rig.

`Rig`
    The protocol every rig implements; the simulated rigs live in
    `facescan.sim.rigs`, the choice by name in `facescan.station.rigs`.
`SerialScanRig`
    A projector/camera controller on a serial line (`facescan.acquisition.serial_rig`),
    real hardware or the emulated firmware (`facescan sim firmware`), plus a
    camera backend that delivers the frame of each exposure.

Every rig returns the same `facescan.acquisition.capture.Capture` (frames in spec order,
the spec, the calibration), which `write_capture` stores in the directory format
`facescan reconstruct` reads. A capture is complete or it is not returned: a
failure mid-sequence aborts the controller and raises, so no half scan is
ever reconstructed or enrolled.

Camera backends: `SimulatedCamera` reads the frames the emulated firmware
exposed from a `FrameSpool`; `OpenCVCamera` wraps `cv2.VideoCapture` for a
real camera (only its error path is tested until a camera is attached).
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from facescan.acquisition.capture import Capture
from facescan.acquisition.patterns import PatternSpec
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


# ------------------------------------------------------------------ frames between firmware and camera

class FrameSpool:
    """A folder where an exposure's frame appears as `frame_<n>.npy` (float32, atomic rename).

    The emulated firmware `put`s frame n when it exposes; the simulated camera
    `get`s it. A folder works within one process and across processes alike.
    """

    def __init__(self, directory: str | Path):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, number: int) -> Path:
        return self.directory / f"frame_{number:06d}.npy"

    def put(self, number: int, frame: np.ndarray) -> None:
        tmp = self.directory / f".frame_{number:06d}.partial.npy"
        np.save(tmp, np.asarray(frame, dtype=np.float32))
        os.replace(tmp, self.path(number))

    def get(self, number: int, *, timeout: float = 10.0) -> np.ndarray:
        path = self.path(number)
        deadline = time.monotonic() + timeout
        while not path.exists():
            if time.monotonic() > deadline:
                raise RigError(f"the simulated camera got no frame {number} within {timeout:.1f} s "
                               f"(spool {self.directory}): is the emulated firmware running with this spool?")
            time.sleep(0.005)
        frame = np.load(path, allow_pickle=False)
        path.unlink(missing_ok=True)  # each frame is read once; the spool does not grow
        return frame


class SimulatedCamera:
    """Camera backend of the simulated rig: the frame the emulated firmware exposed, by frame number."""

    name = "simulated"

    def __init__(self, spool: FrameSpool, *, timeout: float = 30.0):
        self.spool = spool
        self.timeout = timeout

    def read(self, frame_number: int) -> np.ndarray:
        return self.spool.get(frame_number, timeout=self.timeout)

    def close(self) -> None:
        pass


class OpenCVCamera:
    """A real camera through `cv2.VideoCapture`, read once per exposure (grayscale, linear-ish, 0..1).

    With a hardware trigger the camera delivers one frame per TRIGGER; without,
    the next frame after the trigger is taken. Not testable on this machine
    (no camera attached): only opening a missing device is.
    """

    name = "opencv"

    def __init__(self, device: int | str = 0, *, width: int | None = None, height: int | None = None):
        import cv2

        self._cv2 = cv2
        self.capture = cv2.VideoCapture(device)
        if not self.capture.isOpened():
            raise RigError(f"camera {device!r} could not be opened by OpenCV: check the device index or path "
                           "and that no other program holds the camera")
        if width and height:
            self.capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self.capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)

    def read(self, frame_number: int) -> np.ndarray:
        ok, image = self.capture.read()
        if not ok:
            raise RigError(f"camera gave no image for exposure {frame_number}")
        if image.ndim == 3:
            image = self._cv2.cvtColor(image, self._cv2.COLOR_BGR2GRAY)
        return image.astype(np.float32) / float(np.iinfo(image.dtype).max)

    def close(self) -> None:
        self.capture.release()


# ------------------------------------------------------------------ the two rigs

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
        stack = None
        shown = -1
        try:
            self.device.load(n, spec.to_dict())
            for k in range(n):
                shown = k
                self.device.show(k)
                counter = self.device.trigger(self.exposure_us)
                frame = self.camera.read(counter - 1)
                if stack is None:  # one (n, H, W) block filled in place: no list to stack and convert (2 x 46 MB)
                    stack = np.empty((n, *frame.shape), np.float32)
                elif frame.shape != stack.shape[1:]:
                    raise RigError(f"the camera's frame {k} is {frame.shape[1]}x{frame.shape[0]} px, "
                                   f"its first was {stack.shape[2]}x{stack.shape[1]}")
                stack[k] = frame
                if progress:
                    progress(k + 1, n)
            self.device.show(0xFFFF)
        except (RigError, FacescanError) as error:
            self._abort_quietly()
            raise RigError(f"scan aborted at pattern {shown + 1} of {n} on {self.name}; nothing was kept. {error}") from None
        return Capture(stack, spec, calibration=self.calibration,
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
