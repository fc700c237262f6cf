"""The rig firmware on a simulated ATmega328P: build it, run it on simavr behind a pty, and read its trigger lines.

The firmware in the repository's `firmware/` folder (see firmware/README.md) is
built with avr-gcc and run, unchanged, by the `rig-sim` harness (libsimavr),
which bridges the board's UART to a pseudo-terminal and logs every edge of the
two trigger outputs (PB0 projector advance, PB1 camera exposure) and every
UART byte with its 16 MHz cycle. The host speaks to `AvrBoard.port` exactly as
to a board on /dev/ttyACM0.

`build_firmware`, `firmware_size`
    `make` in the firmware folder (into a build folder per projector size);
    avr-size's flash and RAM against the board's limits.
`AvrBoard`
    The harness as a subprocess: `.port`, `.edges_path`, `.uart_path`, `.stop()`.
`read_pulses`, `exposure_timing`
    The recorded edges as (rise, fall) cycles per pin; exposure length error
    and jitter in microseconds.
`BoardObserver`
    Follows both logs as the board runs and tells what the projector showed at
    each exposure and which frame number the board gave it: what a camera on
    the board's exposure line would have recorded (`SpoolFeeder` renders it).
`FaultyCable`
    A line with faults between a host and any device port, for devices whose
    own code cannot be changed to inject them.
"""

from __future__ import annotations

import collections
import csv
import fcntl
import json
import os
import random
import select
import shutil
import signal
import statistics
import subprocess
import tempfile
import threading
import time
import tty
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from facescan.acquisition import framing as fr
from facescan.errors import FacescanError

CPU_HZ = 16_000_000
PROJECTOR_PIN, CAMERA_PIN = "PB0", "PB1"
FLASH_LIMIT_BYTES, RAM_LIMIT_BYTES = 32768, 2048  # ATmega328P
DEFAULT_PROJECTOR = (1024, 768)  # firmware/src/board.h
RX_TIMEOUT_S, HOST_LOST_S = 0.050, 5.0  # firmware/src/board.h RX_TIMEOUT_MS, HOST_LOST_MS
INSTALL_HINT = "install them with 'sudo firmware/install-deps.sh' (Debian: gcc-avr avr-libc simavr libsimavr-dev libelf-dev)"


class AvrBoardError(FacescanError):
    """The simulated board cannot be built or started; the message says what is missing."""


# ------------------------------------------------------------------ building

def firmware_dir() -> Path:
    """The firmware sources: `firmware/` beside this package's folders in the repository (an editable install)."""
    folder = Path(__file__).resolve().parents[1] / "firmware"
    if not (folder / "Makefile").is_file() or not (folder / "harness" / "rig_sim.c").is_file():
        raise AvrBoardError(f"the firmware sources are not at {folder}: the simulated board is built from the "
                            "repository's firmware/ folder, so install facescan from a clone (pip install -e .) "
                            "rather than from a wheel")
    return folder


def missing_tools() -> list[str]:
    """What the build needs and this system lacks: compilers, binutils, simavr's headers."""
    missing = [tool for tool in ("make", "cc", "avr-gcc", "avr-objcopy", "avr-size") if shutil.which(tool) is None]
    headers = [Path("/usr/include/simavr/sim_avr.h"), Path("/usr/local/include/simavr/sim_avr.h")]
    has_pkg = shutil.which("pkg-config") and subprocess.run(["pkg-config", "--exists", "simavr"]).returncode == 0
    if not has_pkg and not any(h.is_file() for h in headers):
        missing.append("simavr headers (libsimavr-dev)")
    if shutil.which("avr-gcc") and not Path("/usr/lib/avr/include/avr/io.h").is_file():
        missing.append("avr-libc")
    return missing


@dataclass(frozen=True)
class BoardBuild:
    """A built firmware and harness: `elf` (what is flashed, as ELF), `harness` (rig-sim)."""

    elf: Path
    harness: Path
    projector: tuple[int, int]


def build_firmware(projector: tuple[int, int] = DEFAULT_PROJECTOR, *, build_dir: str | Path | None = None) -> BoardBuild:
    """Build firmware.elf (for a projector of `projector` px) and rig-sim, if not up to date; returns their paths.

    The default projector builds into firmware/build; another size into
    firmware/build/projector-WxH, since make does not rebuild on changed flags.
    Concurrent builds of one folder wait for each other (a lock file).
    """
    source = firmware_dir()
    missing = missing_tools()
    if missing:
        raise AvrBoardError(f"the simulated board needs {', '.join(missing)}: {INSTALL_HINT}")
    width, height = (int(v) for v in projector)
    if build_dir is None:
        build_dir = source / "build" if (width, height) == DEFAULT_PROJECTOR else \
            source / "build" / f"projector-{width}x{height}"
    build_dir = Path(build_dir).resolve()
    build_dir.mkdir(parents=True, exist_ok=True)
    command = ["make", "-C", str(source), f"BUILD={build_dir}",
               f"CPPFLAGS_EXTRA=-DPROJECTOR_WIDTH={width} -DPROJECTOR_HEIGHT={height}",
               f"{build_dir}/firmware.hex", f"{build_dir}/rig-sim"]
    with open(build_dir / ".build-lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        done = subprocess.run(command, capture_output=True, text=True)
    if done.returncode != 0:
        tail = " | ".join((done.stderr or done.stdout).strip().splitlines()[-4:])
        raise AvrBoardError(f"building the firmware failed ({tail}); if a tool or header is missing, {INSTALL_HINT}")
    return BoardBuild(build_dir / "firmware.elf", build_dir / "rig-sim", (width, height))


def firmware_size(elf: str | Path) -> dict:
    """Flash (.text + .data) and static RAM (.data + .bss + .noinit) of `elf`, bytes, with the ATmega328P's limits."""
    done = subprocess.run(["avr-size", "-A", str(elf)], capture_output=True, text=True, check=True)
    sections = {}
    for line in done.stdout.splitlines():
        parts = line.split()
        if len(parts) >= 2 and parts[0].startswith(".") and parts[1].isdigit():
            sections[parts[0]] = int(parts[1])
    flash = sections.get(".text", 0) + sections.get(".data", 0)
    ram = sections.get(".data", 0) + sections.get(".bss", 0) + sections.get(".noinit", 0)
    return {"flash_bytes": flash, "flash_limit_bytes": FLASH_LIMIT_BYTES, "flash_fraction": flash / FLASH_LIMIT_BYTES,
            "ram_static_bytes": ram, "ram_limit_bytes": RAM_LIMIT_BYTES, "ram_fraction": ram / RAM_LIMIT_BYTES}


# ------------------------------------------------------------------ the running board

def _die_with_parent() -> None:
    """In the harness's process: ask Linux to end it when the process that started it ends, however that ends
    (a host killed by a signal runs no `stop`, and a board left running would hold its pty and a core)."""
    import ctypes

    PR_SET_PDEATHSIG = 1
    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass  # not Linux: `stop` is then the only way the board ends


class AvrBoard:
    """The firmware running on simavr behind a pty (`rig-sim`), logging its trigger edges and UART traffic.

    Parameters
    ----------
    projector : (int, int)
        The projector size the firmware is built for (HELLO_OK reports it).
    log_dir : path or None
        Where edges.csv, uart.csv and rig-sim.log go (default: a temporary
        folder removed by `stop`).
    build : BoardBuild or None
        An existing build (default: `build_firmware(projector)`).
    """

    def __init__(self, projector: tuple[int, int] = DEFAULT_PROJECTOR, *, log_dir: str | Path | None = None,
                 build: BoardBuild | None = None, start_timeout: float = 10.0):
        self.build = build or build_firmware(projector)
        self._tmp = None if log_dir is not None else tempfile.TemporaryDirectory(prefix="facescan-avr-")
        self.log_dir = Path(log_dir if log_dir is not None else self._tmp.name)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.edges_path = self.log_dir / "edges.csv"
        self.uart_path = self.log_dir / "uart.csv"
        self.stderr_path = self.log_dir / "rig-sim.log"
        self.summary = ""
        self.returncode: int | None = None
        with open(self.stderr_path, "w") as stderr:
            self.process = subprocess.Popen(
                [str(self.build.harness), "--uart-log", str(self.uart_path), str(self.build.elf), str(self.edges_path)],
                stdout=subprocess.PIPE, stderr=stderr, text=True, preexec_fn=_die_with_parent)
        self.port = self._read_port(start_timeout)

    def _read_port(self, timeout: float) -> str:
        ready, _, _ = select.select([self.process.stdout], [], [], timeout)
        line = self.process.stdout.readline().strip() if ready else ""
        if not line.startswith("/dev/"):
            self.stop()
            raise AvrBoardError(f"rig-sim did not print its pty path within {timeout:.0f} s (got {line!r}; "
                                f"{self.summary or 'no message'}): rebuild with 'make -C firmware harness'")
        return line

    @property
    def running(self) -> bool:
        return self.process.poll() is None

    def stop(self) -> str:
        """SIGTERM the harness and wait; returns its exit line (simulated vs wall time, stack peak)."""
        if self.returncode is None:
            if self.process.poll() is None:
                self.process.send_signal(signal.SIGTERM)
                try:
                    self.process.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.process.kill()
                    self.process.wait()
            self.process.stdout.close()
            self.returncode = self.process.returncode
            self.summary = self.stderr_path.read_text().strip() if self.stderr_path.exists() else ""
            if self._tmp is not None:
                self._tmp.cleanup()
        return self.summary

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.stop()


# ------------------------------------------------------------------ the recorded edges

def read_edges(path: str | Path) -> list[tuple[int, str, int]]:
    """(cycle, pin, level) rows of rig-sim's EDGES.csv, in order (complete lines only)."""
    with open(path, newline="") as f:
        return [(int(r["cycle"]), r["pin"], int(r["level"])) for r in csv.DictReader(f) if r.get("level") in ("0", "1")]


def read_pulses(path: str | Path) -> dict[str, list[tuple[int, int]]]:
    """(rise, fall) cycles of every complete high pulse, per pin ('PB0' projector, 'PB1' camera)."""
    pulses, rose = {PROJECTOR_PIN: [], CAMERA_PIN: []}, {}
    for cycle, pin, level in read_edges(path):
        if level:
            rose[pin] = cycle
        elif pin in rose:
            pulses.setdefault(pin, []).append((rose.pop(pin), cycle))
    return pulses


def cycles_to_us(cycles: int) -> float:
    return cycles * 1e6 / CPU_HZ


def exposure_timing(exposures: list[tuple[int, int]], expected_us: float) -> dict:
    """Length error (measured - expected) of each exposure pulse, us: count, mean, min, max, jitter (stdev)."""
    errors = [cycles_to_us(fall - rise) - expected_us for rise, fall in exposures]
    if not errors:
        raise FacescanError("no exposure pulses were recorded on the camera line (PB1)")
    return {"count": len(errors), "expected_us": expected_us, "error_mean_us": statistics.fmean(errors),
            "error_min_us": min(errors), "error_max_us": max(errors), "jitter_us": statistics.pstdev(errors)}


class _LogTail:
    """New complete lines of a CSV file another process appends to (rig-sim flushes once per simulated ms)."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._offset = 0
        self._partial = b""

    def lines(self) -> list[list[str]]:
        try:
            with open(self.path, "rb") as f:
                f.seek(self._offset)
                data = f.read()
        except FileNotFoundError:
            return []
        self._offset += len(data)
        data = self._partial + data
        *complete, self._partial = data.split(b"\n")
        rows = [line.decode().split(",") for line in complete if line and line[:1].isdigit()]
        return rows


@dataclass
class Exposure:
    """One pulse on the camera line: its cycles, the projector slot lit at its rise, and the board's frame number."""

    rise: int
    fall: int | None = None
    pattern: int | None = None  # index in the loaded set, fr.BLANK_PATTERN for the dark slot, None if no set loaded
    frame: int | None = None    # the board's frame counter before it (ACK counter - 1); None until its ACK
    spec: dict | None = None


@dataclass
class BoardObserver:
    """What a camera and a projector wired to the board would have seen, from rig-sim's edge and UART logs.

    The projector model is the firmware's (firmware/README.md): it holds the
    loaded set in spec order plus one dark slot, sits on the dark slot when
    the board ACKs a LOAD, and steps one slot per rising edge of PB0. The
    loaded set is read off the line (the LOAD the board acknowledged), as a
    projector whose patterns are uploaded with the same spec would hold it.
    Each camera pulse takes the frame number of the TRIGGER ACK that follows
    it; pulses cut short by ABORT get none.
    """

    edges_path: Path
    uart_path: Path
    exposures: list = field(default_factory=list)
    spec: dict | None = None
    count: int = 0
    slot: int | None = None

    def __post_init__(self):
        self._edges = _LogTail(self.edges_path)
        self._uart = _LogTail(self.uart_path)
        self._rx, self._tx = fr.FrameDecoder(), fr.FrameDecoder()
        self._commands: dict[int, fr.Frame] = {}
        self._last_rx = 0
        self._pending_edges: collections.deque = collections.deque()
        self._lock = threading.Lock()

    def update(self) -> None:
        """Read what the logs gained and apply it in cycle order."""
        with self._lock:
            # The UART log first: rig-sim flushes the edges before it, so every edge up to the last UART byte read
            # is in the edges read after it, and events up to that byte can be applied in order.
            uart_rows = self._uart.lines()
            self._pending_edges.extend((int(c), pin, int(level)) for c, pin, level in self._edges.lines())
            horizon = int(uart_rows[-1][0]) if uart_rows else None
            for cycle, direction, byte in uart_rows:
                self._apply_edges_before(int(cycle))
                self._apply_byte(int(cycle), direction, int(byte, 16))
            if horizon is not None:
                self._apply_edges_before(horizon + 1)

    def _apply_edges_before(self, cycle: int) -> None:
        while self._pending_edges and self._pending_edges[0][0] < cycle:
            edge_cycle, pin, level = self._pending_edges.popleft()
            if pin == PROJECTOR_PIN and level and self.slot is not None:
                self.slot = (self.slot + 1) % (self.count + 1)
            elif pin == CAMERA_PIN and level:
                pattern = None if self.slot is None else (fr.BLANK_PATTERN if self.slot == self.count else self.slot)
                self.exposures.append(Exposure(edge_cycle, pattern=pattern, spec=self.spec))
            elif pin == CAMERA_PIN and self.exposures and self.exposures[-1].fall is None:
                self.exposures[-1].fall = edge_cycle

    def _apply_byte(self, cycle: int, direction: str, byte: int) -> None:
        if direction == "rx":
            # The firmware's receive timeout: a frame whose next byte is late is given up and its bytes rescanned,
            # so a corrupted LEN does not swallow the commands after it here either.
            commands = self._rx.idle() if cycle - self._last_rx > RX_TIMEOUT_S * CPU_HZ else []
            self._last_rx = cycle
            for command in commands + self._rx.feed(bytes([byte])):
                self._commands[command.seq] = command
            return
        for reply in self._tx.feed(bytes([byte])):
            command = self._commands.get(reply.seq)
            if command is None or reply.code != fr.ACK:
                continue
            if command.code == fr.LOAD:
                count, text = fr.parse_load(command.payload)
                self.count, self.spec, self.slot = count, json.loads(text) if text else {}, count
            elif command.code == fr.TRIGGER:
                self._number_last_exposure(fr.parse_ack(reply.payload))

    def _number_last_exposure(self, counter_after: int) -> None:
        # A resent TRIGGER gets its cached ACK again: the pulse is numbered already, nothing new was exposed.
        done = [e for e in self.exposures if e.fall is not None]
        if done and done[-1].frame is None:
            done[-1].frame = counter_after - 1

    def numbered(self) -> list[Exposure]:
        """The exposures the board counted, in order (each with its frame number)."""
        with self._lock:
            return [e for e in self.exposures if e.frame is not None]


class SpoolFeeder:
    """Follows a `BoardObserver` in a thread and calls `on_expose(spec, pattern, frame)` once per counted exposure.

    `on_expose` has the emulated firmware's signature, so `facescan.sim.world.FirmwareCamera`
    renders each frame into the spool the host's `SimulatedCamera` reads.
    """

    def __init__(self, observer: BoardObserver, on_expose: Callable[[dict, int, int], None], *, poll_s: float = 0.002):
        self.observer = observer
        self.on_expose = on_expose
        self.poll_s = poll_s
        self.delivered = 0
        self.error: BaseException | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="avr-camera", daemon=True)

    def start(self) -> "SpoolFeeder":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                self.observer.update()
                for exposure in self.observer.numbered()[self.delivered:]:
                    if exposure.pattern is not None:  # no set loaded: no image to make (nothing to render)
                        self.on_expose(exposure.spec, exposure.pattern, exposure.frame)
                    self.delivered += 1
                self._stop.wait(self.poll_s)
        except Exception as error:  # the host's camera read times out; keep the cause for the message
            self.error = error


# ------------------------------------------------------------------ a line with faults

@dataclass
class CableFaults:
    """Faults of a line between host and device, each a probability per frame.

    Host to device: `garbage` (1-16 random bytes before a command), `bad_crc`
    (one byte of the command flipped), `truncate` (the command cut after
    its first half, the rest lost), `drop` (the command lost). Device to host:
    `reply_drop`, `reply_garbage`, `reply_bad_crc`, `reply_duplicate`.
    """

    garbage: float = 0.0
    bad_crc: float = 0.0
    truncate: float = 0.0
    drop: float = 0.0
    reply_drop: float = 0.0
    reply_garbage: float = 0.0
    reply_bad_crc: float = 0.0
    reply_duplicate: float = 0.0
    seed: int = 0

    @classmethod
    def parse(cls, text: str) -> "CableFaults":
        """From 'garbage=0.2,truncate=0.1,seed=3'."""
        faults = cls()
        for item in filter(None, (part.strip() for part in text.split(","))):
            key, _, value = item.partition("=")
            if key not in cls.__dataclass_fields__ or not value:
                raise ValueError(f"unknown cable fault {item!r}; known: {', '.join(cls.__dataclass_fields__)}")
            setattr(faults, key, int(value) if key == "seed" else float(value))
        return faults


class FaultyCable:
    """A pty for the host (`.port`), relayed frame by frame to `device_port` through `CableFaults`.

    Both directions are decoded with the protocol's own `FrameDecoder`, so
    every fault is applied to one whole frame; `.counts` says how many of
    each were applied.
    """

    def __init__(self, device_port: str, faults: CableFaults | None = None):
        from facescan.sim.firmware import open_pty

        self.faults = faults or CableFaults()
        self._random = random.Random(self.faults.seed)
        self.master, self.port = open_pty()
        self.device = os.open(device_port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.device)
        self.counts = {name: 0 for name in CableFaults.__dataclass_fields__ if name != "seed"}
        self._to_device, self._to_host = fr.FrameDecoder(), fr.FrameDecoder()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="faulty-cable", daemon=True)
        self._thread.start()

    def _hit(self, name: str) -> bool:
        if self._random.random() < getattr(self.faults, name):
            self.counts[name] += 1
            return True
        return False

    def _command_bytes(self, frame: fr.Frame) -> bytes:
        wire = bytearray(fr.encode_frame(frame))
        if self._hit("drop"):
            return b""
        if self._hit("bad_crc"):
            wire[self._random.randrange(1, len(wire))] ^= 1 << self._random.randrange(8)
        elif self._hit("truncate"):
            wire = wire[:len(wire) // 2]
        prefix = bytes(self._random.randrange(256) for _ in range(self._random.randint(1, 16))) \
            if self._hit("garbage") else b""
        return prefix + bytes(wire)

    def _reply_bytes(self, frame: fr.Frame) -> bytes:
        wire = bytearray(fr.encode_frame(frame))
        if self._hit("reply_drop"):
            return b""
        if self._hit("reply_bad_crc"):
            wire[self._random.randrange(1, len(wire))] ^= 0x5A
        prefix = bytes(self._random.randrange(256) for _ in range(self._random.randint(1, 16))) \
            if self._hit("reply_garbage") else b""
        return prefix + bytes(wire) * (2 if self._hit("reply_duplicate") else 1)

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                ready, _, _ = select.select([self.master, self.device], [], [], 0.02)
                if self.master in ready:
                    data = os.read(self.master, 4096)
                    out = b"".join(self._command_bytes(f) for f in self._to_device.feed(data))
                    if out:
                        os.write(self.device, out)
                if self.device in ready:
                    data = os.read(self.device, 4096)
                    out = b"".join(self._reply_bytes(f) for f in self._to_host.feed(data))
                    if out:
                        os.write(self.master, out)
        except OSError:
            pass  # either end closed: the cable is unplugged

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        for fd in (self.master, self.device):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_raw(port: str, data: bytes) -> None:
    """Write `data` to `port` and close it: a host that sends some bytes and vanishes."""
    fd = os.open(port, os.O_RDWR | os.O_NOCTTY)
    try:
        tty.setraw(fd)
        os.write(fd, data)
        time.sleep(0.01)  # let the bytes leave before the line closes
    finally:
        os.close(fd)
