"""Camera backends: the one call a rig makes, `read(frame_number) -> (H, W) float32 in [0, 1]`, and its sources.

`OpenCVCamera`
    `cv2.VideoCapture`: a V4L2 device (index or /dev/videoN), a video file or an
    image sequence (``frames/%04d.png``), with exposure, gain and gamma set
    where the source offers them; `settings` says what was accepted, read back
    and refused.
`SimulatedCamera`
    The frames the emulated firmware exposed, from a `FrameSpool`.
`FramebufferCameraDouble`
    A test double for a physical camera that looks at the projector's screen:
    it reads a virtual display's framebuffer (`read_xwd`), optionally as it was
    some time ago, to play a camera with a delay.

A camera returns frames as linear-ish intensities in [0, 1], grey: colour frames
are converted with OpenCV's BGR-to-grey weights, 8- and 16-bit frames scaled
by their full scale.
"""

from __future__ import annotations

import collections
import os
import struct
import threading
import time
from pathlib import Path

import numpy as np

from facescan.acquisition.serial_rig import RigError
from facescan.errors import FacescanError


def as_intensity(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 in [0, 1] from an OpenCV image: grey or BGR(A), 8 or 16 bit (or float in [0, 1])."""
    import cv2

    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY)
    if np.issubdtype(image.dtype, np.integer):
        return image.astype(np.float32) / float(np.iinfo(image.dtype).max)
    return image.astype(np.float32, copy=False)


# ------------------------------------------------------------------ OpenCV VideoCapture

# The controls a rig sets, by the name the command line and `settings` use.
CONTROLS = {"exposure": "CAP_PROP_EXPOSURE", "gain": "CAP_PROP_GAIN", "gamma": "CAP_PROP_GAMMA"}
# V4L2's CAP_PROP_AUTO_EXPOSURE values: 1 = manual exposure, 3 = aperture priority (automatic).
V4L2_MANUAL_EXPOSURE = 1
IMAGE_SUFFIXES = (".png", ".tif", ".tiff", ".jpg", ".jpeg", ".bmp", ".pgm", ".ppm")


def parse_source(text: str | int) -> int | str:
    """A VideoCapture source: a device index ('0' -> 0) or a path / pattern, unchanged."""
    return int(text) if isinstance(text, int) or str(text).strip().isdigit() else str(text)


def is_device(source: int | str) -> bool:
    """Whether `source` is a live camera (an index or /dev/...), not a recording."""
    return isinstance(source, int) or str(source).startswith("/dev/")


def is_image_sequence(source: int | str) -> bool:
    """Whether `source` names numbered image files, e.g. 'frames/%04d.png'."""
    return isinstance(source, str) and "%" in source and source.lower().endswith(IMAGE_SUFFIXES)


class OpenCVCamera:
    """A camera, video file or image sequence through `cv2.VideoCapture`, one frame per `read`.

    Parameters
    ----------
    source : int or str
        Device index, '/dev/videoN', a video file, or an image sequence pattern
        such as 'frames/%04d.png' (OpenCV's printf-style numbering).
    width, height : int or None
        Requested frame size (devices only; checked against what is delivered).
    exposure, gain, gamma : float or None
        Values for the device, in its own units (V4L2 exposure: 100 us steps;
        gamma: 100 is unity on most UVC cameras). Exposure turns automatic
        exposure off first. A value the source refuses, or reads back
        differently, is recorded in `settings` and `refused`, not raised: call
        `require_settings()` to make it an error.
    flush : int
        Frames grabbed and dropped before each read: a free-running camera's
        queue holds frames exposed before the pattern changed.
    """

    name = "opencv"

    def __init__(self, source: int | str = 0, *, width: int | None = None, height: int | None = None,
                 exposure: float | None = None, gain: float | None = None, gamma: float | None = None,
                 flush: int = 0):
        import cv2

        self._cv2 = cv2
        self.source = parse_source(source)
        self.flush = int(flush)
        if isinstance(self.source, str) and not is_image_sequence(self.source) and not is_device(self.source) \
                and not os.path.exists(self.source):
            raise RigError(f"camera {self.source!r} could not be opened by OpenCV: no such file; give a device "
                           "index, /dev/videoN, a video file or an image sequence such as frames/%04d.png")
        # OpenCV's own image reader keeps 16-bit frames; left to choose, FFmpeg would open a sequence as 8-bit BGR.
        api = cv2.CAP_IMAGES if is_image_sequence(self.source) else cv2.CAP_ANY
        self.capture = cv2.VideoCapture(self.source, api)
        if not self.capture.isOpened():
            raise RigError(f"camera {self.source!r} could not be opened by OpenCV: check the device index or path "
                           "and that no other program holds the camera")
        self.name = f"opencv:{self.source}"
        self.settings: dict[str, dict] = {}
        if is_device(self.source):
            self._set("buffer_size", cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer stale frames between pattern and grab
            if width and height:
                self._set("width", cv2.CAP_PROP_FRAME_WIDTH, width)
                self._set("height", cv2.CAP_PROP_FRAME_HEIGHT, height)
        if exposure is not None:
            self._set("auto_exposure", cv2.CAP_PROP_AUTO_EXPOSURE, V4L2_MANUAL_EXPOSURE)
        for control, value in (("exposure", exposure), ("gain", gain), ("gamma", gamma)):
            if value is not None:
                self._set(control, getattr(cv2, CONTROLS[control]), value)

    def _set(self, control: str, prop: int, value: float) -> None:
        """Ask for `value`, read it back, and record whether the source took it."""
        accepted = bool(self.capture.set(prop, float(value)))
        read_back = float(self.capture.get(prop))
        self.settings[control] = {"requested": float(value), "read_back": read_back,
                                  "accepted": accepted and abs(read_back - float(value)) <= 1e-6 * max(1.0, abs(value))}

    @property
    def refused(self) -> list[str]:
        """The controls asked for that the source refused or reads back differently."""
        return [name for name, s in self.settings.items() if not s["accepted"]]

    def require_settings(self) -> None:
        """Raise RigError naming every control the source did not take."""
        if self.refused:
            detail = ", ".join(f"{name} {self.settings[name]['requested']:g} (reads {self.settings[name]['read_back']:g})"
                               for name in self.refused)
            raise RigError(f"camera {self.source!r} refused {detail}: set it with the camera's own tool "
                           "(e.g. v4l2-ctl) or drop the option")

    def read(self, frame_number: int) -> np.ndarray:
        for _ in range(self.flush):
            self.capture.grab()
        ok, image = self.capture.read()
        if not ok or image is None:
            what = "the recording has no more frames" if not is_device(self.source) else "the device delivered nothing"
            raise RigError(f"camera {self.source!r} gave no image for exposure {frame_number}: {what}")
        return as_intensity(image)

    def close(self) -> None:
        self.capture.release()


# ------------------------------------------------------------------ the emulated firmware's camera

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


# ------------------------------------------------------------------ a camera looking at a virtual screen

_XWD_FIELDS = ("header_size", "file_version", "pixmap_format", "pixmap_depth", "pixmap_width", "pixmap_height",
               "xoffset", "byte_order", "bitmap_unit", "bitmap_bit_order", "bitmap_pad", "bits_per_pixel",
               "bytes_per_line", "visual_class", "red_mask", "green_mask", "blue_mask", "bits_per_rgb",
               "colormap_entries", "ncolors", "window_width", "window_height", "window_x", "window_y",
               "window_bdrwidth")
XWD_ZPIXMAP = 2
XWD_COLOR_BYTES = 12  # one XWDColor: pixel (4), red, green, blue (2 each), flags, pad


def read_xwd(source: str | Path | bytes | np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an X window dump: `xwd -root` output, or Xvfb's -fbdir framebuffer file.

    Reads the true-colour, 32-bit-per-pixel ZPixmap X servers use at depth 24;
    anything else raises FacescanError.
    """
    raw = np.fromfile(source, dtype=np.uint8) if isinstance(source, (str, Path)) else np.frombuffer(source, np.uint8)
    if raw.size < 100:
        raise FacescanError("not an X window dump: shorter than its header")
    header = dict(zip(_XWD_FIELDS, struct.unpack(">25I", raw[:100].tobytes())))
    if header["file_version"] != 7 or header["pixmap_format"] != XWD_ZPIXMAP or header["bits_per_pixel"] != 32:
        raise FacescanError(f"unsupported X window dump (version {header['file_version']}, format "
                            f"{header['pixmap_format']}, {header['bits_per_pixel']} bits per pixel): facescan "
                            "reads version 7, ZPixmap, 32 bits per pixel")
    width, height, pitch = header["pixmap_width"], header["pixmap_height"], header["bytes_per_line"]
    start = header["header_size"] + header["ncolors"] * XWD_COLOR_BYTES
    if raw.size < start + pitch * height:
        raise FacescanError(f"X window dump is truncated: {raw.size} bytes for {width}x{height} px")
    words = raw[start:start + pitch * height].reshape(height, pitch)[:, :4 * width].copy().view(
        ">u4" if header["byte_order"] else "<u4").reshape(height, width)
    channels = []
    for mask in (header["red_mask"], header["green_mask"], header["blue_mask"]):
        shift = (mask & -mask).bit_length() - 1
        channels.append(((words & mask) >> shift).astype(np.uint8))
    return np.stack(channels, axis=-1)


class FramebufferCameraDouble:
    """Test double for a physical camera that looks at the screen: each frame is the virtual display's framebuffer.

    One camera pixel is one screen pixel (no optics), grey = the green channel.
    With `lag_s` > 0 a sampler thread keeps the screen's recent past and `read`
    returns the screen as it was `lag_s` seconds before the call, which is how
    a camera with a delay (a queued frame, a slow display) looks to the host.
    """

    name = "framebuffer-double"

    def __init__(self, framebuffer: str | Path, *, lag_s: float = 0.0, sample_interval_s: float = 0.002):
        self.framebuffer = Path(framebuffer)
        self.lag_s = float(lag_s)
        self.sample_interval_s = float(sample_interval_s)
        self._history: collections.deque = collections.deque()
        self._stop = threading.Event()
        self._sampler = None
        if self.lag_s > 0:
            self._sample()
            self._sampler = threading.Thread(target=self._run_sampler, name="framebuffer-sampler", daemon=True)
            self._sampler.start()

    def grab_screen(self) -> np.ndarray:
        """The screen now, (H, W) float32 in [0, 1]."""
        return read_xwd(self.framebuffer)[:, :, 1].astype(np.float32) / 255.0

    def _sample(self) -> None:
        self._history.append((time.perf_counter(), self.grab_screen()))
        keep_after = time.perf_counter() - self.lag_s - 1.0  # the screen's last second before the lag is enough
        while len(self._history) > 2 and self._history[1][0] < keep_after:
            self._history.popleft()

    def _run_sampler(self) -> None:
        while not self._stop.wait(self.sample_interval_s):
            self._sample()

    def read(self, frame_number: int) -> np.ndarray:
        if self.lag_s <= 0:
            return self.grab_screen()
        wanted = time.perf_counter() - self.lag_s
        frame = self._history[0][1]
        for stamp, screen in list(self._history):
            if stamp > wanted:
                break
            frame = screen
        return frame

    def close(self) -> None:
        self._stop.set()
        if self._sampler is not None:
            self._sampler.join()
