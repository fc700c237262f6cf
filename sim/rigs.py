"""The simulated rigs: the Mitsuba rig in process, and the emulated firmware or the simulated board over a real pty.

Both implement the `facescan.acquisition.rig.Rig` protocol and return the same
`Capture` a hardware rig returns, so everything downstream runs unchanged.

`SimRig`
    The Mitsuba rig in process (`facescan.sim.world.SimWorld`), no serial line.
`EmulatedSerialRig`
    The emulated firmware (`facescan.sim.firmware`) on a pseudo-terminal, driven
    by the host's `SerialScanRig` exactly as a real controller would be.
`AvrSerialRig`
    The ATmega328P firmware on simavr (`facescan.sim.avr_board.AvrBoard`),
    driven the same way; its camera renders the pattern the board's projector
    line had stepped to when the board's exposure line rose.
"""

from __future__ import annotations

import tempfile

import numpy as np

from facescan.acquisition.capture import Capture
from facescan.acquisition.patterns import PatternSpec, generate_patterns
from facescan.acquisition.rig import FrameSpool, Progress, SerialScanRig, SimulatedCamera
from facescan.sim.avr_board import AvrBoard, BoardObserver, SpoolFeeder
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


class AvrSerialRig(SerialScanRig):
    """The rig firmware on a simulated ATmega328P behind a pty, driven over the serial line like the board.

    The board has no camera: a `BoardObserver` follows its trigger lines and
    UART (rig-sim's logs), and for every exposure the board counted renders
    what the camera saw, the pattern the projector had been stepped to when
    the exposure line rose, into the spool the host's `SimulatedCamera` reads
    by the board's frame number. The firmware is built for the calibration's
    projector size.
    """

    def __init__(self, world, *, reply_timeout: float = 5.0, retries: int = 3, exposure_us: int = 20000, build=None):
        self._spool_dir = tempfile.TemporaryDirectory(prefix="facescan-spool-")
        spool = FrameSpool(self._spool_dir.name)
        self.world = world
        self.board = AvrBoard(world.calibration.projector_size, build=build)
        self.observer = BoardObserver(self.board.edges_path, self.board.uart_path)
        self.feeder = SpoolFeeder(self.observer, FirmwareCamera(world, spool)).start()
        try:
            super().__init__(self.board.port, SimulatedCamera(spool), world.calibration, exposure_us=exposure_us,
                             reply_timeout=reply_timeout, retries=retries)
        except Exception:
            self._shut_down()
            raise
        self.name = f"avr:{self.board.port}"

    def _shut_down(self) -> None:
        self.feeder.stop()
        self.board.stop()
        self._spool_dir.cleanup()

    def close(self) -> None:
        super().close()
        self._shut_down()
