"""Emulated rig firmware: the device side of acquisition/PROTOCOL.md, served on a real pseudo-terminal.

`FirmwareState.handle` is the protocol as a pure state machine (a command frame
in, reply frames out), so it can be tested without a port. `FirmwareServer`
opens a pty with `os.openpty`, prints nothing itself, and answers whatever
arrives on it, applying the faults of a `FaultPlan` on the way out, the way a
flaky cable or a buggy controller would.

Exposures are delegated to `on_expose(spec, pattern_index, frame_counter)`: the
simulated camera renders the pattern the projector shows *at that moment*, so
a host that drives the sequence wrongly gets wrong frames, as on hardware.
"""

from __future__ import annotations

import json
import os
import random
import select
import struct
import threading
import time
import tty
from dataclasses import dataclass, field
from typing import Callable

from facescan.acquisition import framing as fr

FIRMWARE_NAME = "facescan-emu"
RX_TIMEOUT_S = 0.050  # a frame whose next byte is this late is dropped (PROTOCOL.md, "Receive timeout")


@dataclass
class FaultPlan:
    """Faults to inject, each with a probability per reply (or a count where noted).

    Attributes
    ----------
    garbage : float
        Probability of sending 1-16 random bytes before a reply.
    drop : float
        Probability of losing a reply altogether.
    duplicate : float
        Probability of sending a reply twice.
    bad_crc : float
        Probability of corrupting one byte of a reply.
    out_of_sequence : float
        Probability of answering with the previous reply's sequence number.
    stall_s : float
        Seconds to stall before answering the `stall_at`-th command (0: never).
    stall_at : int
    disconnect_at : int
        Close the port after this many commands (0: never).
    protocol_version : int
        Version the firmware claims in HELLO_OK (a wrong one tests the handshake).
    seed : int
    """

    garbage: float = 0.0
    drop: float = 0.0
    duplicate: float = 0.0
    bad_crc: float = 0.0
    out_of_sequence: float = 0.0
    stall_s: float = 0.0
    stall_at: int = 0
    disconnect_at: int = 0
    protocol_version: int = fr.PROTOCOL_VERSION
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> "FaultPlan":
        """From 'garbage=0.2,drop=0.1,stall_s=3,stall_at=5' (the CLI's --faults)."""
        plan = cls()
        for item in filter(None, (part.strip() for part in text.split(","))):
            key, _, value = item.partition("=")
            if not hasattr(plan, key) or not value:
                raise ValueError(f"unknown fault {item!r}; known: {', '.join(plan.__dataclass_fields__)}")
            setattr(plan, key, type(getattr(plan, key))(float(value)) if key != "seed" else int(value))
        return plan


@dataclass
class FirmwareState:
    """The controller's state and its answer to each command (PROTOCOL.md, "Commands")."""

    projector_width: int = 1024
    projector_height: int = 768
    protocol_version: int = fr.PROTOCOL_VERSION
    on_expose: Callable[[dict, int, int], None] | None = None
    pattern_count: int = 0
    spec: dict | None = None
    shown: int = fr.BLANK_PATTERN
    frame_counter: int = 0
    state: int = 0  # IDLE
    log: list = field(default_factory=list)
    _last: tuple | None = None  # (command, reply) of the last command executed

    def handle(self, command: fr.Frame) -> fr.Frame:
        """The reply to `command` (a NAK for anything the protocol refuses).

        A command identical to the last one (same SEQ, code and payload) is a
        host resend after a lost reply: the cached reply is sent again and the
        command is not executed twice (PROTOCOL.md, "Timing and retries").
        """
        if self._last is not None and self._last[0] == command:
            return self._last[1]
        self.log.append((command.name, command.payload))
        reply = self._execute(command)
        self._last = (command, reply)
        return reply

    def _execute(self, command: fr.Frame) -> fr.Frame:
        handler = {fr.HELLO: self._hello, fr.LOAD: self._load, fr.SHOW: self._show,
                   fr.TRIGGER: self._trigger, fr.STATUS: self._status, fr.ABORT: self._abort}.get(command.code)
        if handler is None:
            return self._nak(command, 2, f"unknown command 0x{command.code:02x}")
        try:
            return handler(command)
        except ValueError as error:
            return self._nak(command, 3, str(error))

    def _reply(self, command, code, payload=b""):
        return fr.Frame(command.seq, code, payload)

    def _nak(self, command, error, message):
        return self._reply(command, fr.NAK, fr.nak_payload(error, message))

    def _hello(self, command):
        if len(command.payload) != 1:
            raise ValueError("HELLO takes one byte, the host protocol version")
        if command.payload[0] != fr.PROTOCOL_VERSION:
            return self._nak(command, 7, f"host speaks protocol {command.payload[0]}, firmware {fr.PROTOCOL_VERSION}")
        return self._reply(command, fr.HELLO_OK, fr.hello_ok_payload(
            self.protocol_version, self.projector_width, self.projector_height, FIRMWARE_NAME))

    def _load(self, command):
        count, spec_json = fr.parse_load(command.payload)
        spec = json.loads(spec_json, parse_constant=_refuse_constant) if spec_json else {}
        if count == 0:
            raise ValueError("LOAD of an empty pattern set")
        if not isinstance(spec, dict):
            raise ValueError("the pattern spec is not a JSON object")
        # PROTOCOL.md, LOAD: the spec's own count and projector size must be this set's and this device's.
        for key, want in (("n_frames", count), ("projector_width", self.projector_width),
                          ("projector_height", self.projector_height)):
            if key in spec and (type(spec[key]) is not int or spec[key] != want):
                raise ValueError(f"spec {key} {spec[key]!r} does not match {want}")
        self.pattern_count, self.spec, self.shown, self.state = count, spec, fr.BLANK_PATTERN, 1
        return self._reply(command, fr.ACK, fr.ack_payload(self.frame_counter))

    def _show(self, command):
        if len(command.payload) != 2:
            raise ValueError("SHOW takes a u16 pattern index")
        (index,) = struct.unpack("<H", command.payload)
        if not self.pattern_count:
            return self._nak(command, 4, "no pattern set loaded")
        if index != fr.BLANK_PATTERN and index >= self.pattern_count:
            return self._nak(command, 5, f"pattern {index} of a set of {self.pattern_count}")
        self.shown, self.state = index, 2
        return self._reply(command, fr.ACK, fr.ack_payload(self.frame_counter))

    def _trigger(self, command):
        if len(command.payload) != 4:
            raise ValueError("TRIGGER takes a u32 exposure in microseconds")
        if not self.pattern_count:
            return self._nak(command, 4, "no pattern set loaded")
        (exposure_us,) = struct.unpack("<I", command.payload)
        if exposure_us == 0:
            raise ValueError("TRIGGER of a 0 us exposure")
        state_before, self.state = self.state, 3
        start = time.monotonic()
        if self.on_expose is not None:
            self.on_expose(self.spec, self.shown, self.frame_counter)
        # An exposure takes its time on hardware; a render faster than that waits the rest of it.
        remaining = exposure_us * 1e-6 - (time.monotonic() - start)
        if remaining > 0:
            time.sleep(remaining)
        self.frame_counter += 1
        self.state = state_before  # PROTOCOL.md: after TRIGGER the state is what it was
        return self._reply(command, fr.ACK, fr.ack_payload(self.frame_counter))

    def _status(self, command):
        if command.payload:
            raise ValueError("STATUS takes no payload")
        return self._reply(command, fr.STATUS_OK, fr.status_ok_payload(self.state, self.shown, self.frame_counter))

    def _abort(self, command):
        if command.payload:
            raise ValueError("ABORT takes no payload")
        # PROTOCOL.md: blank the projector and return to IDLE; the pattern set is forgotten.
        self.shown, self.state, self.pattern_count, self.spec = fr.BLANK_PATTERN, 0, 0, None
        return self._reply(command, fr.ACK, fr.ack_payload(self.frame_counter))


def _refuse_constant(name: str):
    raise ValueError(f"the pattern spec holds {name}, which is not JSON")


def open_pty() -> tuple[int, str]:
    """A pseudo-terminal in raw mode: (master fd the firmware speaks on, slave device path for the host)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    # Keep the slave open here too: closing it would hang up the line whenever the host closes its end.
    return master, path


class FirmwareServer:
    """Serves a `FirmwareState` on a pty, with faults from a `FaultPlan`; runs in a thread or the foreground."""

    def __init__(self, state: FirmwareState | None = None, faults: FaultPlan | None = None):
        self.state = state or FirmwareState()
        self.faults = faults or FaultPlan()
        self.state.protocol_version = self.faults.protocol_version
        self.master, self.port = open_pty()
        self._random = random.Random(self.faults.seed)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._last_seq = 0
        self.commands_seen = 0

    def start(self) -> "FirmwareServer":
        self._thread = threading.Thread(target=self.serve_forever, name="firmware", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        try:
            os.close(self.master)
        except OSError:
            pass

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def serve_forever(self) -> None:
        decoder = fr.FrameDecoder()
        while not self._stop.is_set():
            # `stop` may close the pty under a select, read or write: the device is gone, so serving ends.
            try:
                ready, _, _ = select.select([self.master], [], [], RX_TIMEOUT_S)
                # PROTOCOL.md, receive timeout: a frame whose next byte is late is given up and its bytes rescanned,
                # or a corrupted LEN would swallow every resend after it.
                data = os.read(self.master, 4096) if ready else b""
                for command in decoder.feed(data) if ready else decoder.idle():
                    if not self._answer(command):
                        return
            except OSError:
                return

    def _answer(self, command: fr.Frame) -> bool:
        """Reply to one command through the fault plan; False once the firmware 'disconnects'."""
        plan, rnd = self.faults, self._random
        self.commands_seen += 1
        if plan.disconnect_at and self.commands_seen >= plan.disconnect_at:
            os.close(self.master)
            return False
        if plan.stall_s and self.commands_seen == plan.stall_at and self._stop.wait(plan.stall_s):
            return False  # stopped during the stall
        reply = self.state.handle(command)
        if rnd.random() < plan.out_of_sequence:
            reply = fr.Frame((self._last_seq) & 0xFF, reply.code, reply.payload)
        self._last_seq = command.seq
        wire = bytearray(fr.encode_frame(reply))
        if rnd.random() < plan.bad_crc:
            wire[rnd.randrange(1, len(wire))] ^= 0x5A
        out = b""
        if rnd.random() < plan.garbage:
            out += bytes(rnd.randrange(256) for _ in range(rnd.randint(1, 16)))
        if rnd.random() >= plan.drop:
            out += bytes(wire) * (2 if rnd.random() < plan.duplicate else 1)
        if out:
            os.write(self.master, out)
        return True
