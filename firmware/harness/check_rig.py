"""Checks the rig firmware from the host's side, running on simavr behind the rig-sim pty.

Starts `rig-sim`, talks to its pty with the project's own host code (the
SerialRig driver and the framing module), drives a full 38-frame scan, injects
line faults, and reads the trigger-pin edges rig-sim logged to measure the
exposures. Prints one line per check, the measured figures, and a closing
'N passed, N failed' line; exits non-zero if any check failed.

    python3 harness/check_rig.py --elf build/firmware.elf --harness build/rig-sim --out build/check
"""

from __future__ import annotations

import argparse
import csv
import json
import random
import re
import statistics
import struct
import subprocess
import sys
import time
from pathlib import Path

CPU_HZ = 16_000_000
REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

try:  # the host package has lived at both places
    from acquisition import framing as fr
    from acquisition.patterns import default_spec
    from acquisition.serial_rig import RigError, SerialRig
except ImportError:
    from facescan.acquisition import framing as fr
    from facescan.acquisition.patterns import default_spec
    from facescan.acquisition.serial_rig import RigError, SerialRig

import serial

RX_TIMEOUT_S = 0.050   # src/board.h RX_TIMEOUT_MS
HOST_LOST_S = 5.0      # src/board.h HOST_LOST_MS
PROJECTOR = "PB0"
CAMERA = "PB1"
FLAG_GARBAGE, FLAG_BAD_CRC, FLAG_RX_TIMEOUT, FLAG_HOST_LOST = 0x10, 0x20, 0x40, 0x80


class Results:
    def __init__(self):
        self.passed = 0
        self.failed = 0

    def check(self, name: str, ok: bool, detail: str = "") -> bool:
        if ok:
            self.passed += 1
        else:
            self.failed += 1
        print(f"{'PASS' if ok else 'FAIL'}  {name}{': ' + detail if detail else ''}", flush=True)
        return ok


class Line:
    """Raw frames on the pty, for what SerialRig would not send (faults, bad commands)."""

    def __init__(self, port: str):
        self.port = serial.Serial(port, 115200, timeout=0.01)
        self.decoder = fr.FrameDecoder()
        self.seq = 100

    def close(self):
        self.port.close()

    def send(self, data: bytes):
        self.port.write(data)

    def command(self, code: int, payload: bytes = b"", seq: int | None = None) -> tuple[int, bytes]:
        if seq is None:
            seq, self.seq = self.seq, (self.seq + 1) & 0xFF
        wire = fr.encode_frame(fr.Frame(seq, code, payload))
        self.send(wire)
        return seq, wire

    def frames(self, timeout: float) -> list:
        out, deadline = [], time.monotonic() + timeout
        while time.monotonic() < deadline:
            data = self.port.read(256)
            out += self.decoder.feed(data) if data else self.decoder.idle()
        return out

    def reply(self, seq: int, timeout: float = 1.0):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            data = self.port.read(256)
            for frame in (self.decoder.feed(data) if data else self.decoder.idle()):
                if frame.seq == seq:
                    return frame
        return None

    def ask(self, code: int, payload: bytes = b"", timeout: float = 1.0):
        seq, _ = self.command(code, payload)
        return self.reply(seq, timeout)

    def status(self) -> dict:
        frame = self.ask(fr.STATUS)
        return fr.parse_status_ok(frame.payload) if frame and frame.code == fr.STATUS_OK else {}


def describe(frame) -> str:
    if frame is None:
        return "no reply"
    if frame.code == fr.NAK:
        code, message = fr.parse_nak(frame.payload)
        return f"NAK {fr.ERRORS.get(code, code)} {message!r}"
    return f"{frame.name} {frame.payload.hex()}"


def is_nak(frame, error: int) -> bool:
    return frame is not None and frame.code == fr.NAK and frame.payload[:1] == bytes([error])


def read_pulses(edges: Path) -> dict[str, list[tuple[int, int]]]:
    """(rise, fall) cycles of every complete pulse per pin."""
    pulses, rose = {PROJECTOR: [], CAMERA: []}, {}
    with edges.open() as f:
        for row in csv.DictReader(f):
            cycle, pin, level = int(row["cycle"]), row["pin"], int(row["level"])
            if level:
                rose[pin] = cycle
            elif pin in rose:
                pulses[pin].append((rose.pop(pin), cycle))
    return pulses


def pulse_count(edges: Path, pin: str) -> int:
    time.sleep(0.01)  # rig-sim flushes its log every simulated millisecond
    return len(read_pulses(edges)[pin])


def width_us(pulse: tuple[int, int]) -> float:
    return (pulse[1] - pulse[0]) * 1e6 / CPU_HZ


def start_harness(harness: Path, elf: Path, out: Path):
    out.mkdir(parents=True, exist_ok=True)
    edges, uart = out / "edges.csv", out / "uart.csv"
    process = subprocess.Popen([str(harness), "--uart-log", str(uart), str(elf), str(edges)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    port = process.stdout.readline().strip()
    if not port.startswith("/dev/"):
        process.kill()
        raise SystemExit(f"rig-sim did not print a pty path: {port!r} {process.stderr.read()}")
    return process, port, edges, uart


# ----------------------------------------------------------------- the checks

def check_commands(port: str, edges: Path, results: Results):
    line = Line(port)
    try:
        reply = line.ask(fr.SHOW, fr.show_payload(3), timeout=1.0)
        # PROTOCOL.md, replayed exchange 3, byte for byte (with our SEQ).
        expected = fr.encode_frame(fr.Frame(reply.seq if reply else 0, fr.NAK, fr.nak_payload(4, "no pattern set loaded")))
        results.check("SHOW before LOAD: NAK NOT_LOADED as in PROTOCOL.md exchange 3",
                      reply is not None and fr.encode_frame(reply) == expected, describe(reply))
        reply = line.ask(fr.TRIGGER, fr.trigger_payload(1000))
        results.check("TRIGGER before LOAD: NAK NOT_LOADED", is_nak(reply, 4), describe(reply))
        reply = line.ask(fr.HELLO, bytes([2]))
        results.check("HELLO version 2: NAK VERSION_MISMATCH", is_nak(reply, 7), describe(reply))
        reply = line.ask(fr.HELLO, b"")
        results.check("HELLO without version: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        reply = line.ask(0x42, b"xyz")
        results.check("unknown command 0x42: NAK UNKNOWN_COMMAND", is_nak(reply, 2), describe(reply))
        reply = line.ask(fr.LOAD, fr.load_payload(0, "{}"))
        results.check("LOAD of 0 patterns: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        reply = line.ask(fr.LOAD, fr.load_payload(5, '{"n_frames": 5,'))
        results.check("LOAD with truncated JSON: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        reply = line.ask(fr.LOAD, fr.load_payload(5, '{"n_frames": 6}'))
        results.check("LOAD whose n_frames disagrees: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        reply = line.ask(fr.LOAD, fr.load_payload(5, '{"projector_width": 800, "projector_height": 600}'))
        results.check("LOAD for another projector: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        reply = line.ask(fr.LOAD, fr.load_payload(5, '{"name": "caf\u00e9", "n_frames": 5, "x": [1, {"y": null}]}'))
        results.check("LOAD of a small UTF-8 spec: ACK", reply is not None and reply.code == fr.ACK, describe(reply))
        reply = line.ask(fr.SHOW, fr.show_payload(5))
        results.check("SHOW 5 of 5: NAK OUT_OF_RANGE", is_nak(reply, 5), describe(reply))
        reply = line.ask(fr.SHOW, b"\x01")
        results.check("SHOW with 1-byte payload: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))
        before = pulse_count(edges, PROJECTOR)
        reply = line.ask(fr.SHOW, fr.show_payload(2))
        steps = pulse_count(edges, PROJECTOR) - before
        results.check("SHOW 2 from dark: ACK after 3 advance pulses (dark -> 0 -> 1 -> 2)",
                      reply is not None and reply.code == fr.ACK and steps == 3, f"{describe(reply)}, {steps} pulses")
        before = pulse_count(edges, PROJECTOR)
        reply = line.ask(fr.SHOW, fr.show_payload(1))
        steps = pulse_count(edges, PROJECTOR) - before
        results.check("SHOW 1 after 2: ACK after 5 pulses, once around the loop (2 -> 3 -> 4 -> dark -> 0 -> 1)",
                      reply is not None and reply.code == fr.ACK and steps == 5, f"{describe(reply)}, {steps} pulses")
        before = pulse_count(edges, PROJECTOR)
        reply = line.ask(fr.LOAD, fr.load_payload(5, '{"n_frames": 5}'))
        steps = pulse_count(edges, PROJECTOR) - before
        status = line.status()
        results.check("LOAD while pattern 1 is lit: blanked first (4 pulses), then ACK, LOADED",
                      reply is not None and reply.code == fr.ACK and steps == 4 and status.get("state") == "LOADED",
                      f"{describe(reply)}, {steps} pulses, {status}")
        line.ask(fr.SHOW, fr.show_payload(2))
        reply = line.ask(fr.TRIGGER, fr.trigger_payload(0))
        results.check("TRIGGER of 0 us: NAK BAD_PAYLOAD", is_nak(reply, 3), describe(reply))

        # Commands while an exposure runs.
        seq, wire = line.command(fr.TRIGGER, fr.trigger_payload(300_000))
        time.sleep(0.05)
        status = line.status()
        results.check("STATUS during an exposure: state EXPOSING", status.get("state") == "EXPOSING", str(status))
        reply = line.ask(fr.SHOW, fr.show_payload(1))
        results.check("SHOW during an exposure: NAK BUSY", is_nak(reply, 6), describe(reply))
        reply = line.ask(fr.HELLO, fr.hello_payload())
        results.check("HELLO during an exposure: answered", reply is not None and reply.code == fr.HELLO_OK,
                      describe(reply))
        line.send(wire)  # the running TRIGGER again: no second exposure, one ACK when done
        ack = line.reply(seq, timeout=1.0)
        results.check("TRIGGER resent during its exposure: one ACK, counter 1",
                      ack is not None and ack.code == fr.ACK and fr.parse_ack(ack.payload) == 1, describe(ack))
        extra = [f for f in line.frames(0.1) if f.seq == seq]
        results.check("... and no second reply", not extra, f"{len(extra)} extra")

        # ABORT cuts an exposure short.
        before = pulse_count(edges, PROJECTOR)
        seq, _ = line.command(fr.TRIGGER, fr.trigger_payload(2_000_000))
        time.sleep(0.1)
        abort_seq, _ = line.command(fr.ABORT)
        frames = line.frames(0.3)
        aborted = next((f for f in frames if f.seq == seq), None)
        abort_ack = next((f for f in frames if f.seq == abort_seq), None)
        results.check("ABORT during a 2 s exposure: NAK ABORTED for the TRIGGER", is_nak(aborted, 8), describe(aborted))
        results.check("... then ACK for the ABORT", abort_ack is not None and abort_ack.code == fr.ACK,
                      describe(abort_ack))
        last = read_pulses(edges)[CAMERA][-1]
        results.check("... the exposure line fell early", width_us(last) < 300_000, f"{width_us(last) / 1e3:.1f} ms")
        blanking = pulse_count(edges, PROJECTOR) - before
        results.check("... the projector was stepped to dark (2 -> 3 -> 4 -> dark)", blanking == 3, f"{blanking} pulses")
        status = line.status()
        results.check("... and the device is IDLE", status.get("state") == "IDLE" and status.get("shown_pattern") is None,
                      str(status))
        reply = line.ask(fr.SHOW, fr.show_payload(0))
        results.check("SHOW after ABORT: NAK NOT_LOADED (the set is gone)", is_nak(reply, 4), describe(reply))
    finally:
        line.close()


def check_exposure_widths(port: str, edges: Path, results: Results) -> list[tuple[int, float]]:
    widths = [1, 2, 3, 5, 10, 100, 1000, 16383, 16384, 32767, 32768, 32769, 32832, 65536, 98304, 100_000, 250_000]
    measured = []
    with SerialRig(port) as rig:
        rig.hello()
        rig.load(1, {"n_frames": 1})
        rig.show(0)
        for us in widths:
            before = pulse_count(edges, CAMERA)
            rig.trigger(us)
            pulses = read_pulses(edges)[CAMERA]
            got = width_us(pulses[-1]) if len(pulses) == before + 1 else float("nan")
            measured.append((us, got))
        rig.show(0xFFFF)
    worst = max(abs(got - us) for us, got in measured if us >= 5)
    results.check("exposures of 5 us .. 250 ms: width exact to 0.1 us",
                  worst < 0.1, ", ".join(f"{us}:{got - us:+.3f}" for us, got in measured))
    return measured


def full_scan(port: str, edges: Path, uart: Path, results: Results, exposure_us: int = 20_000) -> dict:
    spec = default_spec()
    n = spec.n_frames
    before_cam, before_prj = pulse_count(edges, CAMERA), pulse_count(edges, PROJECTOR)
    with SerialRig(port) as rig:
        start = time.monotonic()
        info = rig.hello()
        rig.load(n, spec.to_dict())
        counters = []
        for k in range(n):
            rig.show(k)
            counters.append(rig.trigger(exposure_us))
        last_trigger = time.monotonic()
        rig.show(0xFFFF)
        stats = dict(rig.stats)
    pulses = read_pulses(edges)
    exposures = pulses[CAMERA][before_cam:]
    advances = pulses[PROJECTOR][before_prj:]
    errors = [width_us(p) - exposure_us for p in exposures]
    results.check(f"full scan: {n} frames, counters consecutive",
                  len(counters) == n and all(b - a == 1 for a, b in zip(counters, counters[1:])),
                  f"firmware {info['firmware']!r}, counters {counters[0]}..{counters[-1]}, host stats {stats}")
    results.check(f"full scan: {n} exposure pulses", len(exposures) == n, str(len(exposures)))
    results.check(f"full scan: {n + 1} projector advances (dark -> 0 .. {n - 1} -> dark)",
                  len(advances) == n + 1, str(len(advances)))
    # Each exposure starts only after its pattern's advance pulse ended.
    ordered = all(adv[1] < exp[0] for adv, exp in zip(advances, exposures))
    results.check("full scan: every exposure starts after its projector step", ordered)
    ack_delays = ack_latency_us(uart, exposures)
    return {
        "frames": n,
        "exposure_us": exposure_us,
        "handshake_to_last_trigger_s": last_trigger - start,
        "device_first_rx_to_last_fall_s": device_span_s(uart, exposures),
        "width_error_mean_us": statistics.fmean(errors),
        "width_error_min_us": min(errors),
        "width_error_max_us": max(errors),
        "width_jitter_stdev_us": statistics.pstdev(errors),
        "ack_after_fall_us": (min(ack_delays), max(ack_delays)) if ack_delays else None,
        "advance_width_us": sorted({round(width_us(p), 3) for p in advances}),
    }


def uart_rows(uart: Path) -> list[tuple[int, str]]:
    with uart.open() as f:
        return [(int(r["cycle"]), r["dir"]) for r in csv.DictReader(f)]


def device_span_s(uart: Path, exposures) -> float:
    """From the first byte the device was given in this scan to the end of its last exposure."""
    first_rise = exposures[0][0]
    rx = [c for c, d in uart_rows(uart) if d == "rx" and c < first_rise]
    # The scan's HELLO is the last burst of host bytes more than 10 ms before the first exposure's block.
    start = rx[-1]
    for c in reversed(rx):
        if start - c > CPU_HZ // 100:
            break
        start = c
    return (exposures[-1][1] - start) / CPU_HZ


def ack_latency_us(uart: Path, exposures) -> list[float]:
    tx = [c for c, d in uart_rows(uart) if d == "tx"]
    out = []
    for _, fall in exposures:
        after = next((c for c in tx if c >= fall), None)
        if after is not None:
            out.append((after - fall) * 1e6 / CPU_HZ)
    return out


FIELDS = {"projector_width": 1024, "projector_height": 768}


def python_accepts(count: int, text: bytes) -> bool:
    """What the device should answer to LOAD(count, text), judged with Python's json (the host's reader)."""
    try:
        spec = json.loads(text.decode("utf-8")) if text else {}
    except ValueError:
        return False
    if not isinstance(spec, dict) or count == 0:
        return False
    for key, want in {"n_frames": count, **FIELDS}.items():
        if key in spec:
            value = spec[key]
            if type(value) is not int or not 0 <= value < 2**32 or value != want:
                return False
    return True


def random_value(rnd: random.Random, depth: int, count: int):
    kind = rnd.choice(["int", "float", "str", "bool", "null", "list", "dict"] if depth < 4 else ["int", "str", "null"])
    if kind == "int":
        return rnd.choice([0, 1, count, 38, 1024, 768, -5, 2**32, 10**20, rnd.randrange(10**6)])
    if kind == "float":
        return rnd.choice([0.5, -1e-7, 38.0, 1e300])
    if kind == "str":
        return "".join(rnd.choice("az\"\\/\n\t\u00e9\u20ac\U0001f600\x7f") for _ in range(rnd.randrange(8)))
    if kind == "bool":
        return rnd.random() < 0.5
    if kind == "null":
        return None
    if kind == "list":
        return [random_value(rnd, depth + 1, count) for _ in range(rnd.randrange(4))]
    return random_object(rnd, depth + 1, count)


def random_object(rnd: random.Random, depth: int, count: int) -> dict:
    keys = ["n_frames", "projector_width", "projector_height", "name", "stripe", "order", "n", "\u00fcber"]
    out = {}
    for key in rnd.sample(keys, rnd.randrange(len(keys))):
        if depth == 0 and key in FIELDS and rnd.random() < 0.7:
            out[key] = FIELDS[key]
        elif depth == 0 and key == "n_frames" and rnd.random() < 0.7:
            out[key] = count
        else:
            out[key] = random_value(rnd, depth, count)
    return out


def random_spec_text(rnd: random.Random, count: int) -> bytes:
    value = random_object(rnd, 0, count) if rnd.random() < 0.9 else random_value(rnd, 0, count)
    text = json.dumps(value, ensure_ascii=rnd.random() < 0.5, indent=rnd.choice([None, 1]),
                      separators=rnd.choice([(",", ":"), (", ", ": ")])).encode("utf-8")
    data = bytearray(text)
    for _ in range(rnd.choice([0, 0, 1, 2])):
        if not data:
            break
        at = rnd.randrange(len(data))
        action = rnd.choice(["flip", "delete", "insert", "truncate"])
        if action == "flip":
            data[at] ^= 1 << rnd.randrange(8)
        elif action == "delete":
            del data[at]
        elif action == "insert":
            data.insert(at, rnd.choice(b'{}[]:,"\\ 0-e.\x00\xc3\xa9\xff'))
        else:
            del data[at:]
    return bytes(data[:1022])


def check_spec_parser(port: str, results: Results, cases: int = 1000, seed: int = 1):
    """LOAD verdicts of the device's streaming JSON check against Python's json on random and mangled specs."""
    rnd = random.Random(seed)
    line = Line(port)
    disagreements, accepted = [], 0
    try:
        for _ in range(cases):
            count = rnd.choice([0, 1, 5, 38])
            text = random_spec_text(rnd, count)
            if re.search(rb"NaN|Infinity", text):
                continue  # Python's json takes these; JSON and the device do not
            reply = line.ask(fr.LOAD, struct.pack("<H", count) + text, timeout=2.0)
            device = reply is not None and reply.code == fr.ACK
            accepted += device
            if reply is None or device != python_accepts(count, text):
                disagreements.append((count, text, describe(reply)))
        line.ask(fr.ABORT)
    finally:
        line.close()
    results.check(f"streaming spec check agrees with Python's json on {cases} random/mangled specs",
                  not disagreements, f"{accepted} accepted; " + "; ".join(
                      f"LOAD({c}, {t[:60]!r}) -> {d}" for c, t, d in disagreements[:3]))


def check_resync(port: str, results: Results, frames: int = 200, seed: int = 2):
    """STATUS frames among garbage and corrupted frames, one in flight at a time: the device must answer
    only frames the host's own decoder finds in the same bytes, and nearly all of them."""
    rnd = random.Random(seed)
    stream, chunks = bytearray(), []
    for i in range(frames):
        seq = i % 256
        garbage = bytes(rnd.choice([0xA5] + list(range(256))) if rnd.random() < 0.05 else rnd.randrange(256)
                        for _ in range(rnd.choice([0, 0, 1, 3, 8])))
        wire = bytearray(fr.encode_frame(fr.Frame(seq, fr.STATUS)))
        if rnd.random() < 0.1:
            wire[rnd.randrange(1, len(wire))] ^= 1 << rnd.randrange(8)
        stream += garbage + wire
        chunks.append(garbage + wire)
    expected_decoder = fr.FrameDecoder()
    found = expected_decoder.feed(bytes(stream)) + expected_decoder.idle()
    expected = {f.seq for f in found if f.code == fr.STATUS}
    line = Line(port)
    try:
        replies = []
        for seq, chunk in enumerate(chunks):  # one command in flight, as the host keeps it
            line.send(chunk)
            deadline = time.monotonic() + 0.15
            while time.monotonic() < deadline:
                got = line.frames(0.002)
                replies += got
                if any(f.seq == seq % 256 and f.code == fr.STATUS_OK for f in got):
                    break
        replies += line.frames(0.2)
    finally:
        line.close()
    answered = {f.seq for f in replies if f.code == fr.STATUS_OK}
    bad_crc = sum(1 for f in replies if f.code == fr.NAK and f.payload[:1] == b"\x01")
    results.check("resync: answers only frames the host's decoder also finds, and at least 95 % of them",
                  answered <= expected and len(answered) >= 0.95 * len(expected),
                  f"{len(answered)} of {len(expected)} valid frames answered ({frames} sent, "
                  f"{frames - len(expected)} corrupted), {bad_crc} BAD_CRC NAKs, "
                  f"acted on non-frames: {sorted(answered - expected)}")


def check_faults(port: str, edges: Path, results: Results):
    line = Line(port)
    try:
        reply = line.ask(fr.HELLO, fr.hello_payload())
        results.check("HELLO on a raw line", reply is not None and reply.code == fr.HELLO_OK, describe(reply))
        flags0 = line.status().get("error_flags", 0)

        line.send(bytes(range(0x30, 0x50)) + b"\xa5\x00")
        reply = line.ask(fr.STATUS, timeout=1.0)
        results.check("garbage (34 bytes, one stray SOF) before STATUS: answered",
                      reply is not None and reply.code == fr.STATUS_OK, describe(reply))
        flags = fr.parse_status_ok(reply.payload)["error_flags"] if reply else 0
        results.check("... error flags show garbage", bool(flags & FLAG_GARBAGE), f"0x{flags:04x} (before 0x{flags0:04x})")

        wire = bytearray(fr.encode_frame(fr.Frame(7, fr.HELLO, fr.hello_payload())))
        wire[-1] ^= 0xFF
        line.send(bytes(wire))
        reply = line.reply(7, timeout=1.0)
        results.check("HELLO with a corrupted CRC: NAK BAD_CRC with its SEQ", is_nak(reply, 1), describe(reply))
        line.send(fr.encode_frame(fr.Frame(7, fr.HELLO, fr.hello_payload())))
        reply = line.reply(7, timeout=1.0)
        results.check("... the host's resend (same SEQ) is answered", reply is not None and reply.code == fr.HELLO_OK,
                      describe(reply))

        reply = line.ask(fr.LOAD, fr.load_payload(4, json.dumps({"n_frames": 4})))
        results.check("LOAD 4", reply is not None and reply.code == fr.ACK, describe(reply))
        line.ask(fr.SHOW, fr.show_payload(0))
        before = pulse_count(edges, CAMERA)
        seq, wire = line.command(fr.TRIGGER, fr.trigger_payload(5000))
        first = line.reply(seq, timeout=1.0)  # this ACK is "lost": the host does not see it and resends
        line.send(wire)
        second = line.reply(seq, timeout=1.0)
        exposed = pulse_count(edges, CAMERA) - before
        results.check("TRIGGER whose ACK was lost, resent: same ACK, one exposure",
                      first is not None and second is not None and first.payload == second.payload and exposed == 1,
                      f"{describe(first)} / {describe(second)}, {exposed} exposure(s)")

        line.send(wire[:6])  # a frame cut off mid-way, then the next command
        time.sleep(0.2)
        reply = line.ask(fr.STATUS, timeout=1.0)
        status = fr.parse_status_ok(reply.payload) if reply and reply.code == fr.STATUS_OK else {}
        results.check("frame cut off mid-way: dropped after the receive timeout, next command answered",
                      bool(status) and status["error_flags"] & FLAG_RX_TIMEOUT and status["state"] == "SHOWING",
                      str(status))

        # A false header claiming a long payload swallows the next command; the
        # receive timeout rescans what it swallowed.
        line.send(bytes([0xA5, 0x00, 0x02, 0xFF, 0x03]))
        t0 = time.monotonic()
        reply = line.ask(fr.STATUS, timeout=1.0)
        took = time.monotonic() - t0
        results.check("false long header then STATUS: STATUS recovered by the timeout rescan",
                      reply is not None and reply.code == fr.STATUS_OK and took < 0.5, f"{took * 1e3:.0f} ms")

        # The host vanishes mid-frame while a pattern is lit.
        line.ask(fr.SHOW, fr.show_payload(2))
        before = pulse_count(edges, PROJECTOR)
        wire = fr.encode_frame(fr.Frame(line.seq, fr.SHOW, fr.show_payload(3)))
    finally:
        line.close()
    # Reopen with a fresh port object after the host is gone (the half frame went before the close).
    with serial.Serial(port, 115200, timeout=0.01) as raw:
        raw.write(wire[:4])
    time.sleep(RX_TIMEOUT_S + HOST_LOST_S + 0.5)
    line = Line(port)
    try:
        status = line.status()
        blanked = pulse_count(edges, PROJECTOR) - before
        results.check(f"host gone mid-frame for {HOST_LOST_S:.0f} s: device back to IDLE, projector dark",
                      status.get("state") == "IDLE" and bool(status.get("error_flags", 0) & FLAG_HOST_LOST)
                      and blanked == 2, f"{status}, {blanked} blanking pulses (2 -> 3 -> dark)")
    finally:
        line.close()

    with SerialRig(port) as rig:
        rig.hello()
        rig.load(3, {"n_frames": 3})
        try:
            rig.show(7)
            ok, detail = False, "no error"
        except RigError as error:
            ok, detail = "OUT_OF_RANGE" in str(error), str(error)
        results.check("SerialRig on SHOW 7 of 3: RigError naming OUT_OF_RANGE, not retried",
                      ok and rig.stats["retries"] == 0, detail)
        rig.abort()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--elf", type=Path, default=Path("build/firmware.elf"))
    parser.add_argument("--harness", type=Path, default=Path("build/rig-sim"))
    parser.add_argument("--out", type=Path, default=Path("build/check"))
    args = parser.parse_args()

    process, port, edges, uart = start_harness(args.harness, args.elf, args.out)
    results = Results()
    figures = {}
    try:
        print(f"rig-sim on {port}", flush=True)
        check_commands(port, edges, results)
        widths = check_exposure_widths(port, edges, results)
        figures = full_scan(port, edges, uart, results)
        figures["exposure_width_error_us"] = {us: round(got - us, 4) for us, got in widths}
        check_faults(port, edges, results)  # first of the line-fault checks: its garbage flag starts clear
        check_spec_parser(port, results)
        check_resync(port, results)
    finally:
        process.terminate()
        try:
            _, stderr = process.communicate(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            _, stderr = process.communicate()
        results.check("rig-sim stops cleanly on SIGTERM", process.returncode == 0,
                      f"exit {process.returncode}; {stderr.strip()}")
    print(json.dumps(figures, indent=2))
    (args.out / "figures.json").write_text(json.dumps(figures, indent=2) + "\n")
    print(f"{results.passed} passed, {results.failed} failed")
    return 1 if results.failed else 0


if __name__ == "__main__":
    sys.exit(main())
