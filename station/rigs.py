"""Choosing a rig by name: 'sim', 'emulated' or 'serial:PORT', for the command line, the console and the demo."""

from __future__ import annotations

from facescan.acquisition.rig import FrameSpool, OpenCVCamera, SerialScanRig, SimulatedCamera
from facescan.calibration.model import load_calibration
from facescan.errors import FacescanError
from facescan.sim.rigs import EmulatedSerialRig, SimRig
from facescan.sim.world import SimWorld


def open_rig(text: str, *, camera: str | None = None, calib: str | None = None, resolution=(640, 480),
             projector=(1024, 768), spp: int = 4, faults=None):
    """A rig from its name: 'sim' (in process), 'emulated' (firmware on a pty here) or 'serial:PORT'.

    Returns (rig, world): `world` is the `facescan.sim.world.SimWorld` of a simulated rig
    (place a subject in it before capturing), None for hardware.
    """
    if text in ("sim", "emulated"):
        world = SimWorld(resolution=resolution, projector=projector, spp=spp)
        rig = SimRig(world) if text == "sim" else EmulatedSerialRig(world, faults=faults)
        return rig, world
    if text.startswith("serial:"):
        port = text.split(":", 1)[1]
        if not calib:
            raise FacescanError("a serial rig needs its calibration: --calib FILE (from 'facescan calibrate', or "
                                "'facescan sim firmware --calib-out FILE' for the emulator)")
        if not camera:
            raise FacescanError("a serial rig needs a camera: --camera sim:SPOOL_DIR (the emulator's) or opencv:INDEX")
        kind, _, where = camera.partition(":")
        if kind == "sim":
            backend = SimulatedCamera(FrameSpool(where))
        elif kind == "opencv":
            backend = OpenCVCamera(int(where) if where.isdigit() else where)
        else:
            raise FacescanError(f"unknown camera {camera!r}: use sim:SPOOL_DIR or opencv:INDEX")
        return SerialScanRig(port, backend, load_calibration(calib)), None
    raise FacescanError(f"unknown rig {text!r}: use sim, emulated or serial:PORT")
