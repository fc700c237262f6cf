"""The two devices that speak acquisition/PROTOCOL.md, as one pytest fixture: the Python emulation and the AVR board.

``device`` is parametrized over "emulated" (`facescan.sim.firmware.FirmwareServer`
on a pty) and "avr" (the firmware on simavr, `facescan.sim.avr_board.AvrBoard`).
Both give `.port`, `.firmware` (the name in HELLO_OK) and `.exposed()` (the
pattern index lit at each counted exposure, in order), so one test runs against
both. The AVR tools missing fails the tests (the build's error names
firmware/install-deps.sh); it never skips them.

Import the fixtures into a test module: ``from rig_devices import avr_build, device, RawLine``.
"""

from __future__ import annotations

import time

import pytest
import serial

from facescan.acquisition import framing as fr
from facescan.sim.avr_board import AvrBoard, BoardObserver, build_firmware
from facescan.sim.firmware import FirmwareServer, FirmwareState


class EmulatedDevice:
    firmware = "facescan-emu"

    def __init__(self):
        self._exposed = []
        state = FirmwareState(on_expose=lambda spec, pattern, counter: self._exposed.append(pattern))
        self.server = FirmwareServer(state).start()
        self.port = self.server.port

    def exposed(self) -> list[int]:
        return list(self._exposed)

    def vanish(self) -> None:
        """The device end of the line goes away (unplugged)."""
        self.server.stop()

    def close(self) -> None:
        self.server.stop()


class AvrDevice:
    firmware = "facescan-avr"

    def __init__(self, build):
        self.board = AvrBoard(build=build)
        self.port = self.board.port
        self.observer = BoardObserver(self.board.edges_path, self.board.uart_path)

    def exposed(self) -> list[int]:
        time.sleep(0.01)  # the harness flushes its logs once per simulated millisecond
        self.observer.update()
        return [e.pattern for e in self.observer.numbered()]

    def camera_pulses(self) -> int:
        time.sleep(0.01)
        self.observer.update()
        return len(self.observer.exposures)

    def vanish(self) -> None:
        self.board.stop()

    def close(self) -> None:
        self.board.stop()


@pytest.fixture(scope="session")
def avr_build():
    """The firmware and rig-sim, built once (make is a no-op when they are up to date)."""
    return build_firmware()


@pytest.fixture(params=["emulated", "avr"])
def device(request):
    """A fresh device of each kind, just powered up."""
    made = EmulatedDevice() if request.param == "emulated" else AvrDevice(request.getfixturevalue("avr_build"))
    made.kind = request.param
    yield made
    made.close()


class RawLine:
    """Frames written straight to a port, for what `SerialRig` would never send (bad payloads, resends)."""

    def __init__(self, port: str):
        self.port = serial.Serial(port, 115200, timeout=0.01)
        self.decoder = fr.FrameDecoder()

    def close(self):
        self.port.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def send(self, data: bytes) -> None:
        self.port.write(data)

    def reply(self, seq: int, timeout: float = 1.0) -> fr.Frame | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            data = self.port.read(max(1, self.port.in_waiting))
            for frame in (self.decoder.feed(data) if data else self.decoder.idle()):
                if frame.seq == seq:
                    return frame
        return None

    def ask(self, seq: int, code: int, payload: bytes = b"", timeout: float = 3.0) -> fr.Frame | None:
        self.send(fr.encode_frame(fr.Frame(seq, code, payload)))
        return self.reply(seq, timeout)


def nak_code(frame: fr.Frame | None) -> str | None:
    """The NAK's error name, or the reply's name ('ACK', ...), or None for no reply."""
    if frame is None:
        return None
    if frame.code != fr.NAK:
        return frame.name
    return fr.ERRORS.get(frame.payload[0], str(frame.payload[0]))
