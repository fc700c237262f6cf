"""Benchmark of the rig firmware on simavr: size against the ATmega328P, trigger timing over a full scan, scan time at
115200 baud, and the line-fault table against the board and the Python emulation. Prints JSON.

    nice python3 benchmarks/bench_avr_board.py [--exposure-us 20000] [--faults-only | --no-faults]
"""

from __future__ import annotations

import argparse
import json
import time

from facescan.acquisition import framing as fr
from facescan.acquisition.patterns import default_spec
from facescan.acquisition.serial_rig import RigError, SerialRig
from facescan.sim import avr_board
from facescan.sim.avr_board import (AvrBoard, BoardObserver, CableFaults, FaultyCable, build_firmware,
                                    exposure_timing, read_pulses, write_raw)
from facescan.sim.firmware import FirmwareServer, FirmwareState

CABLE_FAULTS = ["garbage=0.5", "bad_crc=0.3", "truncate=0.3", "drop=0.3", "reply_drop=0.3", "reply_garbage=0.5",
                "reply_bad_crc=0.3", "reply_duplicate=0.5"]


def full_scan(build, exposure_us: int) -> dict:
    """The default 38-frame scan, protocol only (no renders): host and device times, exposure timing."""
    spec = default_spec()
    with AvrBoard(build=build) as board:
        with SerialRig(board.port) as rig:
            start = time.perf_counter()
            rig.hello()
            rig.load(spec.n_frames, spec.to_dict())
            for k in range(spec.n_frames):
                rig.show(k)
                rig.trigger(exposure_us)
            last_frame = time.perf_counter()
            rig.show(fr.BLANK_PATTERN)
            stats = dict(rig.stats)
        time.sleep(0.05)
        observer = BoardObserver(board.edges_path, board.uart_path)
        observer.update()
        pulses = read_pulses(board.edges_path)
        uart = [line.split(",") for line in board.uart_path.read_text().splitlines()[1:]]
        board.stop()
        summary = board.summary
    numbered = observer.numbered()
    rx = [int(c) for c, d, _ in uart if d == "rx"]
    tx = [int(c) for c, d, _ in uart if d == "tx"]
    last_ack = max(c for c in tx if c >= numbered[-1].fall)
    return {
        "frames": spec.n_frames, "exposure_us": exposure_us, "baud": 115200,
        "exposure": exposure_timing(pulses[avr_board.CAMERA_PIN], exposure_us),
        "patterns_in_order": [e.pattern for e in numbered] == list(range(spec.n_frames)),
        "handshake_to_last_frame_host_s": last_frame - start,
        "handshake_to_last_frame_device_s": (last_ack - rx[0]) / avr_board.CPU_HZ,
        "host_stats": stats, "rig_sim": summary,
    }


def sequence(port: str, *, count: int = 6, reply_timeout: float = 0.3, retries: int = 6) -> SerialRig:
    with SerialRig(port, reply_timeout=reply_timeout, retries=retries) as rig:
        rig.hello()
        rig.load(count, {"n_frames": count})
        for k in range(count):
            rig.show(k)
            rig.trigger(1000)
        rig.show(fr.BLANK_PATTERN)
    return rig


def raw_exchange(port: str, command: fr.Frame, timeout: float = 1.0):
    """The reply to one frame written straight to the port (for what SerialRig would never send)."""
    import serial

    decoder = fr.FrameDecoder()
    with serial.Serial(port, 115200, timeout=0.01) as line:
        line.write(fr.encode_frame(command))
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for frame in decoder.feed(line.read(64)):
                if frame.seq == command.seq:
                    return frame
    return None


def start_device(kind: str, build):
    if kind == "avr":
        board = AvrBoard(build=build)
        observer = BoardObserver(board.edges_path, board.uart_path)

        def exposed():
            time.sleep(0.02)
            observer.update()
            return [e.pattern for e in observer.numbered()]
        return board.port, exposed, board.stop
    patterns = []
    server = FirmwareServer(FirmwareState(on_expose=lambda spec, pattern, counter: patterns.append(pattern))).start()
    return server.port, lambda: list(patterns), server.stop


def fault_row(kind: str, build, fault: str) -> dict:
    port, exposed, stop = start_device(kind, build)
    start = time.perf_counter()
    row = {"device": kind, "fault": fault}
    try:
        if fault == "unknown_command":
            reply = raw_exchange(port, fr.Frame(0, 0x42, b"xyz"))  # a command no firmware knows (a newer host's)
            error = fr.parse_nak(reply.payload) if reply is not None and reply.code == fr.NAK else None
            row.update(outcome="failed clearly" if error and error[0] == 2 else "no clear answer",
                       message=f"NAK {fr.ERRORS[error[0]]}: {error[1]}" if error else str(reply))
        elif fault == "host_vanishes_mid_frame":
            with SerialRig(port, reply_timeout=0.3) as rig:
                rig.hello()
                rig.load(4, {"n_frames": 4})
                rig.show(2)
            write_raw(port, fr.encode_frame(fr.Frame(9, fr.SHOW, fr.show_payload(3)))[:4])
            time.sleep(avr_board.RX_TIMEOUT_S + avr_board.HOST_LOST_S + 0.5)
            with SerialRig(port, reply_timeout=0.3) as rig:
                rig.hello()
                status = rig.status()
                rig = sequence(port)
            row.update(outcome="recovered" if exposed()[-6:] == list(range(6)) else "wrong frames",
                       status_after=status, retries=rig.stats["retries"])
        elif fault == "line_cut":
            with FaultyCable(port, CableFaults(drop=1.0)) as cable, SerialRig(cable.port, reply_timeout=0.3,
                                                                              retries=3) as rig:
                try:
                    rig.hello()
                    row.update(outcome="no error")
                except RigError as error:
                    row.update(outcome="failed clearly", message=str(error))
        else:
            with FaultyCable(port, CableFaults.parse(fault + ",seed=1")) as cable:
                rig = sequence(cable.port)
            row.update(outcome="recovered" if exposed() == list(range(6)) else "wrong frames",
                       retries=rig.stats["retries"], injected=sum(cable.counts.values()))
    except RigError as error:
        row.update(outcome="failed clearly", message=str(error))
    finally:
        stop()
    row["seconds"] = round(time.perf_counter() - start, 3)
    return row


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--exposure-us", type=int, default=20000)
    parser.add_argument("--no-faults", action="store_true")
    parser.add_argument("--faults-only", action="store_true")
    args = parser.parse_args()
    build = build_firmware()
    out = {"firmware_size": avr_board.firmware_size(build.elf)}
    if not args.faults_only:
        out["full_scan"] = full_scan(build, args.exposure_us)
    if not args.no_faults:
        faults = CABLE_FAULTS + ["unknown_command", "line_cut", "host_vanishes_mid_frame"]
        out["faults"] = [fault_row(kind, build, fault) for fault in faults for kind in ("avr", "emulated")]
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
