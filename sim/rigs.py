"""The simulated rigs: the Mitsuba rig in process, and the emulated firmware driven over a real pty.

Both implement the `facescan.acquisition.rig.Rig` protocol and return the same
`Capture` a hardware rig returns, so everything downstream runs unchanged.

`SimRig`
    The Mitsuba rig in process (`facescan.sim.world.SimWorld`), no serial line.
`EmulatedSerialRig`
    The emulated firmware (`facescan.sim.firmware`) on a pseudo-terminal, driven
    by the host's `SerialScanRig` exactly as a real controller would be.
"""

from __future__ import annotations

import tempfile

import numpy as np

from facescan.acquisition.capture import Capture
from facescan.acquisition.patterns import PatternSpec, generate_patterns
from facescan.acquisition.rig import FrameSpool, Progress, SerialScanRig, SimulatedCamera
from facescan.sim.firmware import FirmwareServer, FirmwareState
from facescan.sim.world import FirmwareCamera


class SimRig:
    """The Mitsuba rig in process: renders every pattern on the subject the world holds."""

    def __init__(self, world):
        self.name = "sim"
        self.world = world
        self.calibration = world.calibration

    def capture(self, spec: PatternSpec, *, progress: Progress = None) -> Capture:
        patterns = generate_patterns(spec)
        frames = []
        for k in range(len(patterns)):
            frames.append(self.world.expose(patterns, k, key=repr(spec.to_dict())))
            if progress:
                progress(k + 1, len(patterns))
        frames = np.stack(frames)
        return Capture(frames, spec, calibration=self.calibration, ground_truth=self.world.ground_truth(),
                       meta={"rig": self.name, "subject": self.world.subject_info})

    def status(self) -> dict:
        return {"rig": self.name, "connected": True, "firmware": "in-process Mitsuba rig", "retries": 0, "faults": ""}

    def close(self) -> None:
        pass


class EmulatedSerialRig(SerialScanRig):
    """The emulated firmware on a real pty in this process, driven over the serial line like hardware.

    The simulated world is shared: the host may change who stands in front of
    the rig (`world.place`), but every frame still travels the protocol:
    LOAD, SHOW k, TRIGGER, the camera's frame from the firmware's spool.
    """

    def __init__(self, world, *, faults=None, reply_timeout: float = 5.0, retries: int = 3, exposure_us: int = 20000):
        self._spool_dir = tempfile.TemporaryDirectory(prefix="facescan-spool-")
        spool = FrameSpool(self._spool_dir.name)
        width, height = world.calibration.projector_size
        state = FirmwareState(projector_width=width, projector_height=height, on_expose=FirmwareCamera(world, spool))
        self.server = FirmwareServer(state, faults).start()
        self.world = world
        try:
            super().__init__(self.server.port, SimulatedCamera(spool), world.calibration, exposure_us=exposure_us,
                             reply_timeout=reply_timeout, retries=retries)
        except Exception:
            self.server.stop()
            raise
        self.name = f"emulated:{self.server.port}"

    def close(self) -> None:
        super().close()
        self.server.stop()
        self._spool_dir.cleanup()
