"""HDMI projector: coded-light patterns shown full screen on one monitor, pixel for pixel, through pyglet (OpenGL).

A home-built rig's projector is a monitor to the computer: it is driven like
one, by an X display. `HdmiProjector` opens a full-screen window on the chosen
monitor, uploads every pattern of a sequence once (`load`) and then shows
pattern k (`show`) in a few milliseconds:

- exact pixels: one 8-bit texture per pattern, the window's size, drawn 1:1
  with nearest sampling, so each projector pixel gets exactly the level
  `display_levels` gives (no scaling, no filtering, no dithering);
- no tearing: the window is double buffered with vsync on; `show` returns only
  after the buffer swap is done (glFinish) and the X server has taken the
  frame (XSync), so the time it returns is when the frame went out.

What happens after that (the projector's own processing, a compositor) is the
display latency: `facescan.acquisition.rig.calibrate_display_latency` measures
it with the rig's camera, and a software-synchronised rig waits that long
after `show` before it grabs a frame.

pyglet is imported inside `HdmiProjector` only: the package imports without it
(install it with the `rig` extra). `VirtualDisplay` starts Xvfb, a virtual X
display whose framebuffer is a file, to run the projector without a screen
(tests, benchmarks, a dry run of a rig).
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from facescan.acquisition.serial_rig import RigError
from facescan.errors import FacescanError


def display_levels(pattern: np.ndarray, gamma: float = 1.0) -> np.ndarray:
    """The 8-bit level (H, W) uint8 each projector pixel is sent for a linear intensity pattern in [0, 1].

    ``round(255 * p ** (1 / gamma))``: with gamma 1 (the default) the levels are the
    pattern itself; a projector whose light follows level ** gamma can be
    linearised by giving its gamma here.
    """
    intensity = np.clip(np.asarray(pattern, dtype=np.float64), 0.0, 1.0)
    if gamma != 1.0:
        intensity = intensity ** (1.0 / gamma)
    return np.rint(intensity * 255.0).astype(np.uint8)


def parse_monitor(text: str) -> tuple[int, str | None]:
    """(monitor index, X display name or None) from 'MONITOR' or 'MONITOR@XDISPLAY', e.g. '1' or '0@:1'."""
    monitor, _, x_display = str(text).partition("@")
    if not monitor.strip().isdigit():
        raise FacescanError(f"HDMI projector {text!r}: give the monitor number, optionally with the X display, "
                            "e.g. hdmi:1 (second monitor of $DISPLAY) or hdmi:0@:1")
    return int(monitor), (x_display.strip() or None)


def _import_pyglet():
    """pyglet, configured for a projector (no hidden shadow window on $DISPLAY), or a clear error."""
    try:
        import pyglet
    except ImportError:
        raise FacescanError("the HDMI projector needs pyglet: pip install 'facescan[rig]' (or pip install pyglet)") from None
    pyglet.options["shadow_window"] = False  # it would open $DISPLAY even when another display is chosen
    return pyglet


class HdmiProjector:
    """A monitor output used as the rig's projector: full screen, exact pixels, one pattern at a time.

    Parameters
    ----------
    monitor : int
        Index of the monitor on the X display (0 = first, in the order the
        X server lists them through RandR/Xinerama).
    x_display : str or None
        X display name (e.g. ':1'); default $DISPLAY.
    gamma : float
        See `display_levels`.
    """

    def __init__(self, monitor: int = 0, *, x_display: str | None = None, gamma: float = 1.0):
        pyglet = _import_pyglet()
        from pyglet import gl
        from pyglet.libs.x11 import xlib

        self._gl, self._xlib = gl, xlib
        self.gamma = float(gamma)
        where = x_display or os.environ.get("DISPLAY")
        if not where:
            raise RigError("no X display for the HDMI projector: set DISPLAY or give one, e.g. hdmi:0@:0")
        try:
            self._display = pyglet.display.Display(name=where)
        except Exception as error:  # pyglet's NoSuchDisplayException and ctypes failures alike
            raise RigError(f"cannot open X display {where!r} for the HDMI projector ({error}): is the X server "
                           "running and DISPLAY right?") from None
        screens = self._display.get_screens()
        if not 0 <= monitor < len(screens):
            self._close_display()
            raise RigError(f"X display {where!r} has {len(screens)} monitor(s); monitor {monitor} does not exist: "
                           f"use hdmi:0 to hdmi:{len(screens) - 1}")
        self.screen = screens[monitor]
        self._textures: list = []
        self.name = f"{monitor}@{where}"
        self.window = pyglet.window.Window(fullscreen=True, screen=self.screen, display=self._display, vsync=True,
                                           caption="facescan projector")
        self.window.set_mouse_visible(False)  # a cursor in the pattern would be decoded as a stripe
        width, height = self.window.get_framebuffer_size()
        if (width, height) != (self.screen.width, self.screen.height):
            self.close()
            raise RigError(f"the projector window is {width}x{height} px but monitor {monitor} is "
                           f"{self.screen.width}x{self.screen.height}: the window manager or display scaling "
                           "resized it; turn scaling off for that output")
        self.size = (width, height)

    # ------------------------------------------------------------------ patterns
    def load(self, patterns: np.ndarray) -> None:
        """Upload a sequence (K, H, W) of linear intensities in [0, 1], H x W = the monitor's size."""
        patterns = np.asarray(patterns)
        if patterns.ndim != 3 or (patterns.shape[2], patterns.shape[1]) != self.size:
            raise RigError(f"patterns of shape {patterns.shape} do not fit the {self.size[0]}x{self.size[1]} "
                           f"monitor: generate them for {self.size[0]}x{self.size[1]}")
        self._delete_textures()
        self._textures = [self._texture(display_levels(p, self.gamma)) for p in patterns]

    def show(self, index: int) -> float:
        """Show loaded pattern `index`; returns `time.perf_counter()` once the frame went out."""
        if not 0 <= index < len(self._textures):
            raise RigError(f"pattern {index} was not loaded ({len(self._textures)} loaded)")
        return self._present(lambda: self._textures[index].blit(0, 0))

    def show_level(self, level: int) -> float:
        """Fill the screen with one 8-bit level (0 black .. 255 white); returns when it went out."""
        value = int(level) / 255.0
        return self._present(lambda: (self._gl.glClearColor(value, value, value, 1.0), self.window.clear()))

    def blank(self) -> float:
        """Black screen: between scans the projector lights nothing."""
        return self.show_level(0)

    def _texture(self, levels: np.ndarray):
        """A one-channel texture of `levels` (top row first), read as grey (R, R, R, 1) and sampled nearest."""
        gl = self._gl
        self.window.switch_to()
        height, width = levels.shape
        from pyglet.image import Texture

        texture = Texture.create(width, height, internalformat=gl.GL_R8, fmt=gl.GL_RED,
                                 min_filter=gl.GL_NEAREST, mag_filter=gl.GL_NEAREST, blank_data=False)
        gl.glBindTexture(texture.target, texture.id)
        swizzle = (gl.GLint * 4)(gl.GL_RED, gl.GL_RED, gl.GL_RED, gl.GL_ONE)
        gl.glTexParameteriv(texture.target, gl.GL_TEXTURE_SWIZZLE_RGBA, swizzle)
        gl.glPixelStorei(gl.GL_UNPACK_ALIGNMENT, 1)  # rows of any width, no 4-byte padding
        rows = np.ascontiguousarray(levels[::-1])  # OpenGL's row 0 is the bottom of the screen
        gl.glTexImage2D(texture.target, 0, gl.GL_R8, width, height, 0, gl.GL_RED, gl.GL_UNSIGNED_BYTE,
                        rows.ctypes.data_as(ctypes.POINTER(gl.GLubyte)))
        return texture

    def _present(self, draw) -> float:
        """Draw into the back buffer, swap, and return once the X server holds the new frame."""
        window = self.window
        window.switch_to()
        window.dispatch_events()  # keeps the window mapped and answering the X server
        draw()
        window.flip()
        self._gl.glFinish()  # with vsync the swap completes here, not in a later draw
        self._xlib.XSync(self._display._display, False)  # every request, the swap included, processed
        return time.perf_counter()

    # ------------------------------------------------------------------ closing
    def _delete_textures(self) -> None:
        for texture in self._textures:
            texture.delete()
        self._textures = []

    def _close_display(self) -> None:
        """Close pyglet's X connection: pyglet keeps it otherwise, and a display that later goes away ends the process."""
        import pyglet.display

        connection, self._display._display = self._display._display, None
        pyglet.display._displays.discard(self._display)
        if connection:
            self._xlib.XCloseDisplay(connection)

    def close(self) -> None:
        if getattr(self, "window", None) is None:
            return
        self.window.switch_to()
        self._delete_textures()
        self.window.close()
        self.window = None
        self._close_display()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class VirtualDisplay:
    """Xvfb on a free display number, its screen kept in a file (`framebuffer`, X window dump format).

    Use as a context manager. Raises FacescanError if Xvfb is not installed.
    """

    def __init__(self, width: int = 640, height: int = 480, *, depth: int = 24, start_timeout: float = 20.0):
        self.size = (int(width), int(height))
        self.depth = int(depth)
        self.start_timeout = float(start_timeout)
        self.process = None
        self.name = None

    @property
    def framebuffer(self) -> Path:
        """The file Xvfb keeps screen 0 in (`facescan.acquisition.cameras.read_xwd` reads it)."""
        return Path(self._dir.name) / "Xvfb_screen0"

    def start(self) -> "VirtualDisplay":
        xvfb = shutil.which("Xvfb")
        if not xvfb:
            raise FacescanError("Xvfb is not installed: apt-get install xvfb (Debian), needed to run the HDMI "
                                "projector without a screen")
        self._dir = tempfile.TemporaryDirectory(prefix="facescan-xvfb-")
        read_end, write_end = os.pipe()
        try:
            # -displayfd: Xvfb picks a free display number itself and writes it here once it accepts clients.
            self.process = subprocess.Popen(
                [xvfb, "-displayfd", str(write_end), "-screen", "0", f"{self.size[0]}x{self.size[1]}x{self.depth}",
                 "-fbdir", self._dir.name, "-nolisten", "tcp", "-noreset"],
                pass_fds=(write_end,), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            os.close(write_end)
            write_end = None
            number = self._read_display_number(read_end)
        except BaseException:
            if write_end is not None:
                os.close(write_end)
            self.stop()
            raise
        finally:
            os.close(read_end)
        self.name = f":{number}"
        return self

    def _read_display_number(self, read_end: int) -> int:
        import select

        text = b""
        deadline = time.monotonic() + self.start_timeout
        while not text.endswith(b"\n"):
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([read_end], [], [], max(remaining, 0))
            chunk = os.read(read_end, 64) if ready else b""
            if not chunk:
                error = self.process.stderr.read().decode(errors="replace")[-500:] if self.process.poll() is not None else ""
                raise FacescanError(f"Xvfb did not start within {self.start_timeout:.0f} s: {error.strip() or 'no output'}")
            text += chunk
        return int(text)

    def stop(self) -> None:
        if self.process is not None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()
                self.process.wait()
            self.process.stderr.close()
            self.process = None
        if getattr(self, "_dir", None) is not None:
            self._dir.cleanup()
            self._dir = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()
