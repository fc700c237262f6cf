"""Framing of the rig's serial protocol as pure functions on bytes (see acquisition/PROTOCOL.md).

Nothing here touches a port: `encode_frame` turns a message into bytes and a
`FrameDecoder` turns any byte stream, garbage included, back into messages.
The rig device (`facescan.acquisition.serial_rig`) and the emulated firmware
(`facescan.sim.firmware`) both build on these, so the two sides cannot drift apart.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

SOF = 0xA5
MAX_PAYLOAD = 1024
HEADER = struct.Struct("<BBBH")  # SOF, SEQ, CODE, LEN
CRC = struct.Struct("<H")
PROTOCOL_VERSION = 1

# Command codes, host -> device.
HELLO, LOAD, SHOW, TRIGGER, STATUS, ABORT = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
# Reply codes, device -> host.
ACK, HELLO_OK, STATUS_OK, NAK = 0x80, 0x81, 0x85, 0x7F
BLANK_PATTERN = 0xFFFF

COMMAND_NAMES = {HELLO: "HELLO", LOAD: "LOAD", SHOW: "SHOW", TRIGGER: "TRIGGER", STATUS: "STATUS", ABORT: "ABORT"}
REPLY_NAMES = {ACK: "ACK", HELLO_OK: "HELLO_OK", STATUS_OK: "STATUS_OK", NAK: "NAK"}

# NAK error codes and their meaning (PROTOCOL.md, "Error codes").
ERRORS = {
    1: "BAD_CRC", 2: "UNKNOWN_COMMAND", 3: "BAD_PAYLOAD", 4: "NOT_LOADED",
    5: "OUT_OF_RANGE", 6: "BUSY", 7: "VERSION_MISMATCH", 8: "ABORTED",
}
RETRYABLE_ERRORS = {1, 6}  # BAD_CRC, BUSY: the same command may succeed when sent again
STATES = {0: "IDLE", 1: "LOADED", 2: "SHOWING", 3: "EXPOSING", 4: "FAULT"}


@dataclass(frozen=True)
class Frame:
    """One protocol message: sequence number, command or reply code, payload bytes."""

    seq: int
    code: int
    payload: bytes = b""

    @property
    def name(self) -> str:
        return COMMAND_NAMES.get(self.code) or REPLY_NAMES.get(self.code) or f"0x{self.code:02x}"


def crc16_ccitt(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE: polynomial 0x1021, initial 0xFFFF, MSB first, no final xor."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def encode_frame(frame: Frame) -> bytes:
    """The bytes of `frame` on the wire: SOF, SEQ, CODE, LEN, PAYLOAD, CRC."""
    if not 0 <= frame.seq <= 255:
        raise ValueError(f"sequence number must be 0..255, got {frame.seq}")
    if not 0 <= frame.code <= 255:
        raise ValueError(f"code must be one byte, got {frame.code}")
    if len(frame.payload) > MAX_PAYLOAD:
        raise ValueError(f"payload of {len(frame.payload)} bytes exceeds the protocol's {MAX_PAYLOAD}")
    body = HEADER.pack(SOF, frame.seq, frame.code, len(frame.payload))[1:] + bytes(frame.payload)
    return bytes([SOF]) + body + CRC.pack(crc16_ccitt(body))


class FrameDecoder:
    """Incremental decoder: feed it bytes as they arrive, get whole frames out.

    Garbage (bytes that do not start a frame, frames with a bad CRC or an
    impossible length) is skipped one byte at a time until the next SOF, and
    counted in `garbage_bytes` and `crc_errors` so a caller can report a
    babbling device instead of silently eating its noise.
    """

    def __init__(self):
        self._buffer = bytearray()
        self.garbage_bytes = 0
        self.crc_errors = 0

    def feed(self, data: bytes) -> list[Frame]:
        """Add `data` to the stream; return every frame completed by it, in order."""
        self._buffer.extend(data)
        frames = []
        while True:
            frame = self._next_frame()
            if frame is None:
                return frames
            frames.append(frame)

    def idle(self) -> list[Frame]:
        """The line has gone quiet: an incomplete frame at the front can never complete.

        A stray SOF followed by a plausible length would otherwise hold back
        the real frames behind it until enough bytes arrived; called when a
        read times out, this drops such stuck bytes one at a time and returns
        the frames found behind them.
        """
        frames = []
        while self._buffer:
            frames += self.feed(b"")
            if not self._buffer:
                break
            self._skip_one()
        return frames

    @property
    def pending(self) -> int:
        """Bytes held back waiting for the rest of a frame."""
        return len(self._buffer)

    def _next_frame(self) -> Frame | None:
        buf = self._buffer
        while buf:
            start = buf.find(SOF)
            if start < 0:
                self.garbage_bytes += len(buf)
                buf.clear()
                return None
            if start:
                self.garbage_bytes += start
                del buf[:start]
            if len(buf) < HEADER.size:
                return None
            _, seq, code, length = HEADER.unpack_from(buf)
            if length > MAX_PAYLOAD:
                self._skip_one()
                continue
            total = HEADER.size + length + CRC.size
            if len(buf) < total:
                return None
            body = bytes(buf[1:HEADER.size + length])
            (crc,) = CRC.unpack_from(buf, HEADER.size + length)
            if crc != crc16_ccitt(body):
                self.crc_errors += 1
                self._skip_one()
                continue
            del buf[:total]
            return Frame(seq, code, bytes(body[4:]))
        return None

    def _skip_one(self) -> None:
        self.garbage_bytes += 1
        del self._buffer[:1]


# ----------------------------------------------------------------- payloads

def hello_payload(version: int = PROTOCOL_VERSION) -> bytes:
    return struct.pack("<B", version)


def hello_ok_payload(version: int, projector_width: int, projector_height: int, firmware: str) -> bytes:
    return struct.pack("<BHH", version, projector_width, projector_height) + firmware.encode("utf-8")


def parse_hello_ok(payload: bytes) -> dict:
    if len(payload) < 5:
        raise ValueError(f"HELLO_OK payload of {len(payload)} bytes, expected at least 5")
    version, width, height = struct.unpack_from("<BHH", payload)
    return {"protocol_version": version, "projector_width": width, "projector_height": height,
            "firmware": payload[5:].decode("utf-8", errors="replace")}


def load_payload(pattern_count: int, spec_json: str) -> bytes:
    return struct.pack("<H", pattern_count) + spec_json.encode("utf-8")


def parse_load(payload: bytes) -> tuple[int, str]:
    if len(payload) < 2:
        raise ValueError("LOAD payload lacks the pattern count")
    (count,) = struct.unpack_from("<H", payload)
    return count, payload[2:].decode("utf-8")


def show_payload(index: int) -> bytes:
    return struct.pack("<H", index)


def trigger_payload(exposure_us: int) -> bytes:
    return struct.pack("<I", exposure_us)


def ack_payload(frame_counter: int) -> bytes:
    return struct.pack("<I", frame_counter)


def parse_ack(payload: bytes) -> int:
    if len(payload) != 4:
        raise ValueError(f"ACK payload of {len(payload)} bytes, expected 4")
    return struct.unpack("<I", payload)[0]


def status_ok_payload(state: int, shown: int, frame_counter: int, error_flags: int = 0) -> bytes:
    return struct.pack("<BHIH", state, shown, frame_counter, error_flags)


def parse_status_ok(payload: bytes) -> dict:
    if len(payload) != 9:
        raise ValueError(f"STATUS_OK payload of {len(payload)} bytes, expected 9")
    state, shown, counter, flags = struct.unpack("<BHIH", payload)
    return {"state": STATES.get(state, f"unknown({state})"), "shown_pattern": None if shown == BLANK_PATTERN else shown,
            "frame_counter": counter, "error_flags": flags}


def nak_payload(error: int, message: str) -> bytes:
    return struct.pack("<B", error) + message.encode("utf-8")


def parse_nak(payload: bytes) -> tuple[int, str]:
    if not payload:
        raise ValueError("NAK payload lacks the error code")
    return payload[0], payload[1:].decode("utf-8", errors="replace")
