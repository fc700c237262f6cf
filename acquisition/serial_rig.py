"""The rig device on a serial line: commands, timeouts, bounded retries and resynchronisation.

Three layers, each testable alone (the pymeasure/pyserial pattern):
transport (a pyserial port: bytes in and out), framing (`facescan.acquisition.framing`,
pure functions) and this device class, which turns protocol exchanges into
method calls and every failure into a `RigError` that says which command, on
which port, and what came back.
"""

from __future__ import annotations

import json
import logging
import termios
import time

import serial

from facescan.acquisition import framing as fr
from facescan.errors import FacescanError

log = logging.getLogger(__name__)

# What a vanished port raises: pyserial's own error, the OS's, or termios's on a hung-up pty.
LINE_ERRORS = (serial.SerialException, OSError, termios.error)


class RigError(FacescanError):
    """The rig did not do what it was asked; the message says what was seen on the line."""


class SerialRig:
    """A projector/camera controller speaking acquisition/PROTOCOL.md.

    Parameters
    ----------
    port : str
        Serial device (``/dev/ttyACM0``, a pty path from ``facescan sim firmware``).
    reply_timeout : float
        Seconds to wait for each reply (TRIGGER adds its exposure).
    retries : int
        Resends after a timeout, a corrupted reply or a BAD_CRC/BUSY NAK.
    """

    def __init__(self, port: str, *, baudrate: int = 115200, reply_timeout: float = 1.0, retries: int = 3):
        self.port_name = port
        self.reply_timeout = reply_timeout
        self.retries = retries
        self._seq = 0
        self._decoder = fr.FrameDecoder()
        self.stats = {"retries": 0, "stale_replies": 0, "garbage_bytes": 0, "crc_errors": 0, "naks": 0}
        self.info: dict = {}
        try:
            self._port = serial.Serial(port, baudrate=baudrate, timeout=0.02, write_timeout=reply_timeout)
        except serial.SerialException as error:
            raise RigError(f"cannot open rig port {port}: {error}. Is the rig plugged in and the path right "
                           "(try 'facescan rig probe --port PORT')?") from None

    def close(self) -> None:
        self._port.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # ------------------------------------------------------------------ commands

    def hello(self) -> dict:
        """Handshake: check the protocol version; returns firmware name and projector size."""
        reply = self._transact(fr.HELLO, fr.hello_payload(), expect=fr.HELLO_OK)
        info = fr.parse_hello_ok(reply.payload)
        if info["protocol_version"] != fr.PROTOCOL_VERSION:
            raise RigError(f"rig on {self.port_name} runs firmware {info['firmware']!r} speaking protocol "
                           f"{info['protocol_version']}; this host speaks {fr.PROTOCOL_VERSION}: update the firmware "
                           "or facescan")
        self.info = info
        return info

    def load(self, pattern_count: int, spec: dict) -> None:
        self._transact(fr.LOAD, fr.load_payload(pattern_count, json.dumps(spec, separators=(",", ":"))))

    def show(self, index: int) -> int:
        """Project pattern `index`; returns the device's frame counter."""
        return fr.parse_ack(self._transact(fr.SHOW, fr.show_payload(index)).payload)

    def trigger(self, exposure_us: int = 10000) -> int:
        """Expose one frame; returns the frame counter after it (the frame's number + 1)."""
        reply = self._transact(fr.TRIGGER, fr.trigger_payload(exposure_us), extra_wait=exposure_us * 1e-6)
        return fr.parse_ack(reply.payload)

    def status(self) -> dict:
        return fr.parse_status_ok(self._transact(fr.STATUS, b"", expect=fr.STATUS_OK).payload)

    def abort(self) -> None:
        self._transact(fr.ABORT, b"")

    # ------------------------------------------------------------------ exchange

    def _transact(self, code: int, payload: bytes, *, expect: int = fr.ACK, extra_wait: float = 0.0) -> fr.Frame:
        """Send one command and return its reply, retrying within the policy of PROTOCOL.md."""
        name = fr.COMMAND_NAMES[code]
        seq = self._seq
        self._seq = (self._seq + 1) & 0xFF
        wire = fr.encode_frame(fr.Frame(seq, code, payload))
        seen = []
        for attempt in range(self.retries + 1):
            if attempt:
                self.stats["retries"] += 1
                log.info("rig %s: retry %d of %s (%s)", self.port_name, attempt, name, seen[-1])
            try:
                self._port.reset_input_buffer()
                self._port.write(wire)
            except LINE_ERRORS as error:
                raise RigError(f"rig on {self.port_name} disconnected while sending {name}: {error}") from None
            reply = self._read_reply(seq, self.reply_timeout + extra_wait)
            if reply is None:
                seen.append("no reply")
                continue
            if reply.code == fr.NAK:
                error, message = fr.parse_nak(reply.payload)
                self.stats["naks"] += 1
                seen.append(f"NAK {fr.ERRORS.get(error, error)}: {message}")
                if error in fr.RETRYABLE_ERRORS:
                    continue
                raise RigError(f"rig on {self.port_name} refused {name}: {fr.ERRORS.get(error, error)} ({message})")
            if reply.code != expect:
                seen.append(f"unexpected {reply.name}")
                continue
            return reply
        raise RigError(f"rig on {self.port_name} gave no valid reply to {name} after {self.retries + 1} attempts "
                       f"({'; '.join(seen)}); garbage bytes so far: {self._decoder.garbage_bytes}. "
                       "Check the cable, the baud rate and that the controller runs facescan firmware.")

    def _read_reply(self, seq: int, timeout: float) -> fr.Frame | None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            try:
                # Whatever has arrived, at least one byte: read(256) would sit out the port timeout on every
                # reply shorter than 256 bytes (two per frame), 1.5 s of pure waiting per capture.
                data = self._port.read(max(1, self._port.in_waiting))
            except LINE_ERRORS as error:
                raise RigError(f"rig on {self.port_name} disconnected: {error}") from None
            frames = self._decoder.feed(data) if data else self._decoder.idle()
            self.stats["garbage_bytes"] = self._decoder.garbage_bytes
            self.stats["crc_errors"] = self._decoder.crc_errors
            for frame in frames:
                if frame.seq == seq:
                    return frame
                self.stats["stale_replies"] += 1
        return None


def probe(port: str, **kwargs) -> dict:
    """Open `port`, handshake and read the status: what `facescan rig probe` prints."""
    with SerialRig(port, **kwargs) as rig:
        info = rig.hello()
        info.update(rig.status())
        info["stats"] = dict(rig.stats)
        return info

