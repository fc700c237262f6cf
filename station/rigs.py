"""Choosing a rig and a camera by name ('sim', 'emulated', 'serial:PORT', 'hdmi:MONITOR'), for the command line, the console and the demo."""

from __future__ import annotations

from pathlib import Path

from facescan.acquisition.cameras import FrameSpool, OpenCVCamera, SimulatedCamera
from facescan.acquisition.rig import SerialScanRig, SoftwareSyncRig, calibrate_display_latency
from facescan.calibration.model import load_calibration
from facescan.errors import FacescanError
from facescan.sim.rigs import AvrSerialRig, EmulatedSerialRig, SimRig
from facescan.sim.world import SimWorld

RIG_NAMES = "sim, emulated, avr, serial:PORT or hdmi:MONITOR[@XDISPLAY]"
CAMERA_NAMES = "opencv:SOURCE (a device index, /dev/videoN, a video file or frames/%04d.png) or sim:SPOOL_DIR"


def open_camera(text: str | None, *, rig: str, exposure: float | None = None, gain: float | None = None,
                gamma: float | None = None, allow_sim: bool = True):
    """A camera backend from its name: 'opencv:SOURCE' or, for the emulator, 'sim:SPOOL_DIR'."""
    if not text:
        raise FacescanError(f"rig {rig} needs a camera: --camera {CAMERA_NAMES if allow_sim else 'opencv:SOURCE'}")
    kind, _, where = text.partition(":")
    if kind == "opencv" and where:
        return OpenCVCamera(where, exposure=exposure, gain=gain, gamma=gamma)
    if kind == "sim" and where and allow_sim:
        return SimulatedCamera(FrameSpool(where))
    raise FacescanError(f"unknown camera {text!r} for rig {rig}: use "
                        f"{CAMERA_NAMES if allow_sim else 'opencv:SOURCE (a device index, /dev/videoN, a video file or frames/%04d.png)'}")


def open_projector(text: str, *, gamma: float = 1.0):
    """The HDMI projector of a rig name 'hdmi:MONITOR[@XDISPLAY]' (needs pyglet: the `rig` extra)."""
    from facescan.acquisition.projectors import HdmiProjector, parse_monitor

    monitor, x_display = parse_monitor(text.split(":", 1)[1])
    return HdmiProjector(monitor, x_display=x_display, gamma=gamma)


def open_rig(text: str, *, camera: str | None = None, calib: str | None = None, resolution=(640, 480),
             projector=(1024, 768), spp: int = 4, faults=None, display_latency: float | None = None,
             exposure: float | None = None, gain: float | None = None, gamma: float | None = None,
             projector_gamma: float = 1.0):
    """A rig from its name: 'sim' (in process), 'emulated' (firmware on a pty here), 'avr' (the controller
    firmware on a simulated ATmega328P behind a pty), 'serial:PORT'
    (hardware-triggered: controller + trigger-input camera) or 'hdmi:MONITOR[@XDISPLAY]'
    (software-synchronised: HDMI projector + free-running camera, waiting `display_latency` s).

    `exposure`, `gain`, `gamma` go to an OpenCV camera (see `OpenCVCamera`);
    `projector_gamma` to the HDMI projector (see `display_levels`).
    Returns (rig, world): `world` is the `facescan.sim.world.SimWorld` of a simulated rig
    (place a subject in it before capturing), None for hardware.
    """
    if text in ("sim", "emulated", "avr"):
        world = SimWorld(resolution=resolution, projector=projector, spp=spp)
        if text == "sim":
            rig = SimRig(world)
        elif text == "emulated":
            rig = EmulatedSerialRig(world, faults=faults)
        else:
            rig = AvrSerialRig(world)
        return rig, world
    controls = dict(exposure=exposure, gain=gain, gamma=gamma)
    if text.startswith("serial:"):
        port = text.split(":", 1)[1]
        calibration = _calibration(calib, text, hint="'facescan sim firmware --calib-out FILE' for the emulator")
        new_spool = _new_spool_folder(camera)
        backend = open_camera(camera, rig=text, **controls)
        try:
            return SerialScanRig(port, backend, calibration), None
        except BaseException:
            backend.close()
            if new_spool is not None:  # a rig that failed to open leaves no folder behind
                _remove_if_empty(new_spool)
            raise
    if text.startswith("hdmi:"):
        calibration = _calibration(calib, text)
        if display_latency is None:
            raise FacescanError(f"rig {text} needs the display latency: --display-latency SECONDS, measured with "
                                f"'facescan rig latency --rig {text} --camera ...'")
        backend = open_camera(camera, rig=text, allow_sim=False, **controls)
        try:
            screen = open_projector(text, gamma=projector_gamma)
        except Exception:
            backend.close()
            raise
        try:
            return SoftwareSyncRig(screen, backend, calibration, display_latency_s=display_latency), None
        except Exception:
            screen.close()
            backend.close()
            raise
    raise FacescanError(f"unknown rig {text!r}: use {RIG_NAMES}")


def _new_spool_folder(camera: str | None) -> list[Path] | None:
    """The folders opening a 'sim:SPOOL_DIR' camera will create (SPOOL_DIR first, then its missing parents)."""
    kind, _, where = (camera or "").partition(":")
    if kind != "sim" or not where or Path(where).exists():
        return None
    folder = Path(where)
    return [folder, *(parent for parent in folder.parents if not parent.exists())]


def _remove_if_empty(folders: list[Path]) -> None:
    for folder in folders:
        try:
            folder.rmdir()
        except OSError:
            return  # not empty (frames arrived meanwhile) or already gone: leave it and its parents


def _calibration(path: str | None, rig: str, *, hint: str = ""):
    if not path:
        raise FacescanError(f"rig {rig} needs its calibration: --calib FILE (from 'facescan calibrate'"
                            f"{', or ' + hint if hint else ''})")
    return load_calibration(path)


def measure_display_latency(rig: str, camera: str, *, max_delay_s: float = 0.5, step_s: float = 0.01,
                            trials: int = 3, exposure: float | None = None, gain: float | None = None,
                            gamma: float | None = None) -> dict:
    """The display latency of an HDMI rig ('hdmi:MONITOR[@XDISPLAY]'), measured with its camera (see
    `facescan.acquisition.rig.calibrate_display_latency`); adds the projector and camera names."""
    if not rig.startswith("hdmi:"):
        raise FacescanError(f"the display latency is measured on an HDMI rig (hdmi:MONITOR), not {rig!r}")
    backend = open_camera(camera, rig=rig, allow_sim=False, exposure=exposure, gain=gain, gamma=gamma)
    try:
        with open_projector(rig) as screen:
            result = calibrate_display_latency(screen, backend, max_delay_s=max_delay_s, step_s=step_s, trials=trials)
    finally:
        backend.close()
    return dict(result, rig=rig, camera=backend.name)
