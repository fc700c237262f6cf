"""The streaming pipeline: stages in their own threads or worker processes, bounded queues between them, a time budget per stage.

A scan flows capture -> decode -> surface -> ... -> match as a `ScanItem`;
each stage is a plain function of the previous stage's output. While stage k
works on scan n, stage k-1 already works on scan n+1, so capture of the next
scan overlaps processing of this one.

Where stages run. Every stage has a thread of this process that feeds it. A
stage marked ``isolate=True`` runs in a worker process of its own, and its
thread only hands scans over: measured on the station's stages, mesh cleaning,
landmarks, the mask and the signature are mostly Python and numpy holding the
GIL, so as threads they serialized with each other and with the capture's
serial protocol and rendering. Worker processes give each its own interpreter.
The stages that must stay here (the capture holds the rig) or are too short to
be worth a hand-over stay in threads. Scans travel between processes as a pickle
stream whose large arrays (>= 1 MiB) go out of band through shared memory
(`pack`/`unpack`): one copy in, one copy out, and a scan that moves between two
worker processes is forwarded by name without being unpacked here. Only this
pipeline's own processes ever read those pickles; user files are never unpickled.
Each shared block is owned by the stage that consumes it, which frees it once
that stage has answered, so a scan whose stage fails or whose worker dies still
has its last good value. Workers run at a lower scheduling priority than the
capture (`WORKER_NICENESS`, see `StageWorkers`), so the rig never waits for them.

Policy when a stage falls behind: back-pressure. Queues hold `queue_size`
scans; when one is full the stage before it waits instead of dropping scans, so
the rig simply pauses between captures and no scan is ever lost or reordered
(dropping or skipping would lose an enrollment or an identification the
operator asked for; the operator sees the pause). A stage that takes longer
than its budget is flagged (`overrun` in its timing record and on the console)
but not cut short: an identification is worth more than a deadline. A stage
that raises marks its scan failed; the scan's later stages are skipped (nothing
half-processed is enrolled) and the next scan goes on. A worker process that
dies fails its scan with a message saying so and is restarted for the next.

Every stage execution writes one timing record (JSON lines, monotonic clock):
`seconds` is the stage function's wall time where it ran, `cpu_s` its CPU time
(the worker process's, all its threads, for an isolated stage; the calling
thread's for a thread stage), `transfer_s` the time spent moving the scan in
and out of a worker. A scan's latency runs from the start of its first stage
(the capture) to the end of its last: the time the subject waits for the answer,
not the time its request queued behind earlier scans. `facescan.station.timing_report`
turns a log into tables and plots.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import pickle
import platform
import queue
import signal
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from multiprocessing import shared_memory
from pathlib import Path
from typing import Any, Callable, Iterable

_END = object()  # marks the end of the stream in a queue

SHARED_MIN_BYTES = 1 << 20  # arrays at least this big cross processes through shared memory
WORKER_NICENESS = 5  # worker processes yield the CPU to the capture (see StageWorkers)
WORKER_START_TIMEOUT_S = 120.0  # a worker imports numpy, scipy, numba caches...; slow when the cores are loaded
# Environment of the stage worker processes. OpenBLAS and GNU OpenMP (numba's threading layer here) may keep
# idle threads spinning after a call (OpenBLAS by default), free on an idle core and a loss when five
# workers and the capture share two. So workers run BLAS on one thread (their matrices are small) and
# OpenMP threads sleep when idle; numba still runs its loops on every core (geodesics: the same CPU
# seconds on one thread or two, measured, so two only shorten the stage).
WORKER_ENVIRONMENT = {"OPENBLAS_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE"}
_ENVIRONMENT_LOCK = threading.Lock()


@dataclass(frozen=True)
class Stage:
    """One pipeline stage: `func(value) -> value`, expected to finish within `budget_s` seconds.

    ``isolate=True`` runs it in a worker process of its own when the pipeline
    uses processes; `func` must then be picklable (a module-level function or a
    `functools.partial` of one) and so must the values it takes and gives.
    ``yield_steps`` lowers that worker's priority further, for a stage with time
    to spare under its budget, so stages close to theirs get the CPU first.
    """

    name: str
    func: Callable[[Any], Any]
    budget_s: float
    isolate: bool = False
    yield_steps: int = 0  # an isolated stage's worker runs this many nice steps below the other workers


@dataclass
class ScanItem:
    """A scan in flight: its number, the latest stage output and the records so far."""

    scan: int
    value: Any
    started: float
    records: list = field(default_factory=list)
    error: str | None = None


def machine_description() -> dict:
    """What the timing report prints about where the run happened."""
    return {"host": platform.node(), "python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
            "load_average": [round(v, 2) for v in os.getloadavg()]}


class TimingLog:
    """JSON-lines writer of run, stage and scan records (thread-safe, flushed per record)."""

    def __init__(self, path: str | Path | None, *, on_record: Callable[[dict], None] | None = None):
        self.path = Path(path) if path else None
        self.records: list[dict] = []
        self._lock = threading.Lock()
        self._on_record = on_record
        self._file = None
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "a", encoding="utf-8")

    def write(self, record: dict) -> None:
        with self._lock:
            self.records.append(record)
            if self._file is not None:
                self._file.write(json.dumps(record) + "\n")
                self._file.flush()
        if self._on_record is not None:
            self._on_record(record)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


# ------------------------------------------------------------------ moving values between processes

@dataclass
class Packed:
    """A value on its way to another process of this pipeline.

    Attributes
    ----------
    data : bytes
        Pickle stream (protocol 5) with the small parts in band.
    blocks : list of (str, int)
        Shared-memory block names and sizes holding the large arrays, in the
        order the pickle stream asks for them.
    """

    data: bytes
    blocks: list


def pack(value: Any, *, min_shared_bytes: int = SHARED_MIN_BYTES) -> Packed:
    """Serialize `value`; contiguous buffers of at least `min_shared_bytes` go to new shared-memory blocks."""
    blocks: list = []

    def out_of_band(buffer: pickle.PickleBuffer) -> bool:
        raw = buffer.raw()
        if raw.nbytes < min_shared_bytes:
            return True  # in band: small arrays are cheaper to copy with the stream
        block = shared_memory.SharedMemory(create=True, size=raw.nbytes)
        try:
            block.buf[:raw.nbytes] = raw
            blocks.append((block.name, raw.nbytes))
        finally:
            block.close()
        return False

    try:
        data = pickle.dumps(value, protocol=5, buffer_callback=out_of_band)
    except BaseException:
        release(Packed(b"", blocks))
        raise
    return Packed(data, blocks)


def unpack(packed: Packed) -> Any:
    """The value back, with its own copy of every array (the blocks stay until `release`)."""
    buffers = []
    for name, size in packed.blocks:
        block = shared_memory.SharedMemory(name=name)
        try:
            buffers.append(bytearray(block.buf[:size]))  # a private, writable copy
        finally:
            block.close()
    return pickle.loads(packed.data, buffers=buffers)


def release(packed: Packed) -> None:
    """Free the shared-memory blocks of `packed` (idempotent)."""
    for name, _ in packed.blocks:
        try:
            block = shared_memory.SharedMemory(name=name)
        except FileNotFoundError:
            continue
        block.close()
        block.unlink()
    packed.blocks = []


def _serve_stage(connection, func, niceness: int = 0) -> None:
    """Worker process main loop: a Packed value in, (status, Packed out, timings, message) back."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle; it stops us cleanly
    if niceness:
        os.nice(niceness)
    connection.send(("ready", os.getpid()))
    while True:
        try:
            packed = connection.recv()
        except EOFError:
            return
        if packed is None:
            return
        start = time.perf_counter()
        value = unpack(packed)
        transfer = time.perf_counter() - start
        wall, cpu = time.perf_counter(), time.process_time()
        try:
            value, status, message = func(value), "ok", None
        except Exception as error:  # the scan fails, the worker goes on
            status, message = "error", str(error) or type(error).__name__
        seconds, cpu_s = time.perf_counter() - wall, time.process_time() - cpu
        out = None
        if status == "ok":
            start = time.perf_counter()
            try:
                out = pack(value)
            except Exception as error:
                status, message = "error", f"its result cannot be passed on: {error}"
            transfer += time.perf_counter() - start
        connection.send((status, out, seconds, cpu_s, transfer, message))


@contextmanager
def _worker_environment(extra: dict = WORKER_ENVIRONMENT):
    """`extra` in os.environ while a worker process starts (a spawned child takes the environment at exec).

    The variables must be set before the child imports numpy, and a spawned
    child re-imports the parent's main module (with its numpy) before any of
    our code runs there, so they are set here, in the parent, for the moment of
    the start. Variables the user set stay as the user set them.
    """
    with _ENVIRONMENT_LOCK:
        added = {k: v for k, v in extra.items() if k not in os.environ}
        os.environ.update(added)
        try:
            yield
        finally:
            for key in added:
                os.environ.pop(key, None)


class StageProcess:
    """The worker process of one isolated stage, and the pipe to it (used by that stage's thread only)."""

    def __init__(self, stage: Stage, context, *, niceness: int = 0):
        self.stage = stage
        self.niceness = int(niceness)
        self._context = context
        self._start()

    def _start(self) -> None:
        self._connection, child = self._context.Pipe()
        self.process = self._context.Process(target=_serve_stage, args=(child, self.stage.func, self.niceness),
                                             name=f"facescan-stage-{self.stage.name}", daemon=True)
        with _worker_environment():
            self.process.start()
        child.close()
        self._ready = False

    def run(self, packed: Packed):
        """(status, Packed or None, seconds, cpu_s, transfer_s, message) of the stage on `packed`."""
        try:
            if not self._ready:
                if not self._connection.poll(WORKER_START_TIMEOUT_S):
                    raise TimeoutError(f"not ready within {WORKER_START_TIMEOUT_S:.0f} s")
                self._connection.recv()
                self._ready = True
            self._connection.send(packed)
            return self._connection.recv()
        except (EOFError, OSError, TimeoutError) as error:
            self.process.join(timeout=1.0)
            code = self.process.exitcode
            self.close()
            self._start()  # a fresh worker for the next scan
            return ("error", None, 0.0, 0.0, 0.0,
                    f"the worker process of stage {self.stage.name!r} died (exit code {code}; {error}); "
                    "it was restarted for the next scan")

    def close(self) -> None:
        try:
            self._connection.send(None)
        except (OSError, ValueError):
            pass
        self.process.join(timeout=5.0)
        if self.process.is_alive():
            self.process.terminate()
            self.process.join(timeout=5.0)
        self._connection.close()


class StageWorkers:
    """The worker processes of a list of stages' isolated ones, started at once, reusable across runs.

    A worker pays its imports and its first kernel loads once; a station keeps
    its workers for all its streams (`close` them when done; they are daemons,
    so they also end with this process).

    Workers run `niceness` steps below this process's scheduling priority. The
    capture is a chain of short waits (a serial reply, a camera frame, about 200
    per scan), light on CPU but delayed by every wake-up that has to wait for a
    busy core; processing is throughput work. So the rig never waits for
    processing, and processing takes whatever CPU the capture leaves. A stage's
    ``yield_steps`` put its worker further below, behind the stages with less
    time to spare under their budgets.
    """

    def __init__(self, stages: Iterable[Stage], *, niceness: int = WORKER_NICENESS):
        context = multiprocessing.get_context("spawn")  # fork would copy the rig's threads and locks
        self.processes = {s.name: StageProcess(s, context, niceness=niceness + max(0, int(s.yield_steps)))
                          for s in stages if s.isolate}

    def get(self, name: str) -> StageProcess | None:
        return self.processes.get(name)

    def close(self) -> None:
        for process in self.processes.values():
            process.close()
        self.processes = {}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class StreamingPipeline:
    """Run `stages` over a stream of inputs, one thread per stage, bounded queues between.

    Parameters
    ----------
    stages : sequence of Stage
        The first stage receives the source's items (e.g. a scan request) and
        is usually the capture.
    queue_size : int
        Scans that may wait between two stages (>= 1).
    log : TimingLog or None
    streaming : bool
        False runs the same stages one scan at a time in this thread, no worker
        processes (the sequential baseline the throughput is compared against).
    processes : bool
        Run ``isolate`` stages in worker processes (default); False keeps every
        stage in a thread of this process.
    workers : StageWorkers, optional
        Already running workers for these stages (kept open after the run);
        by default the run starts its own and stops them at the end.
    """

    def __init__(self, stages: Iterable[Stage], *, queue_size: int = 1, log: TimingLog | None = None,
                 streaming: bool = True, run_id: str | None = None, processes: bool = True,
                 workers: StageWorkers | None = None):
        self.stages = list(stages)
        if not self.stages:
            raise ValueError("a pipeline needs at least one stage")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.queue_size = queue_size
        self.log = log or TimingLog(None)
        self.streaming = streaming
        self.processes = processes and streaming
        self.workers = workers
        self.run_id = run_id or time.strftime("%Y%m%dT%H%M%S")

    def run(self, inputs: Iterable[Any]) -> list[ScanItem]:
        """Process every input; returns the finished `ScanItem`s in scan order."""
        t0 = time.monotonic()
        isolated = [s.name for s in self.stages if s.isolate] if self.processes else []
        self.log.write({"type": "run", "run": self.run_id, "mode": "streaming" if self.streaming else "sequential",
                        "stages": [s.name for s in self.stages], "budgets_s": {s.name: s.budget_s for s in self.stages},
                        "worker_processes": isolated, "queue_size": self.queue_size,
                        "machine": machine_description(), "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        items = [ScanItem(k, value, 0.0) for k, value in enumerate(inputs)]
        if self.streaming:
            done = self._run_streaming(items, t0)
        else:
            done = []
            for item in items:
                item.started = time.monotonic() - t0
                for stage in self.stages:
                    self._run_stage(stage, item, t0, queue_wait=0.0)
                self._finish(item, t0)
                done.append(item)
        total = time.monotonic() - t0
        ok = sum(item.error is None for item in done)
        self.log.write({"type": "summary", "run": self.run_id, "scans": len(done), "ok": ok, "seconds": total,
                        "throughput_scans_per_s": len(done) / total if total > 0 else None,
                        "load_average": [round(v, 2) for v in os.getloadavg()]})
        return sorted(done, key=lambda item: item.scan)

    def _run_streaming(self, items: list[ScanItem], t0: float) -> list[ScanItem]:
        queues = [queue.Queue(maxsize=self.queue_size) for _ in self.stages]
        finished: queue.Queue = queue.Queue()
        # Own workers start now, while the first capture runs; each stage's thread waits for its own.
        own = self.workers is None and self.processes
        workers = self.workers if self.workers is not None else StageWorkers(self.stages if self.processes else [])

        def worker(index: int, stage: Stage):
            inbox = queues[index]
            outbox = queues[index + 1] if index + 1 < len(queues) else None
            while True:
                waited = time.monotonic()
                item = inbox.get()
                if item is _END:
                    if outbox is not None:
                        outbox.put(_END)
                    return
                self._run_stage(stage, item, t0, queue_wait=time.monotonic() - waited,
                                process=workers.get(stage.name) if self.processes else None)
                if outbox is None:
                    self._finish(item, t0)
                    finished.put(item)
                else:
                    outbox.put(item)  # blocks while the next stage is behind: back-pressure

        threads = [threading.Thread(target=worker, args=(i, s), name=f"stage-{s.name}", daemon=True)
                   for i, s in enumerate(self.stages)]
        try:
            for thread in threads:
                thread.start()
            for item in items:
                item.started = time.monotonic() - t0
                queues[0].put(item)
            queues[0].put(_END)
            for thread in threads:
                thread.join()
        finally:
            if own:
                workers.close()
        return [finished.get() for _ in range(finished.qsize())]

    def _run_stage(self, stage: Stage, item: ScanItem, t0: float, *, queue_wait: float,
                   process: StageProcess | None = None) -> None:
        if item.error is not None:
            return  # an earlier stage failed: skip, so nothing half-processed goes further
        start = time.monotonic()
        if not item.records:
            item.started = start - t0  # latency runs from the start of the scan's first stage (its capture)
        if process is not None:
            status, seconds, cpu_s, transfer, message = self._in_process(process, item)
        else:
            status, seconds, cpu_s, transfer, message = self._in_thread(stage, item)
        end = time.monotonic()
        if status != "ok":
            item.error = f"{stage.name}: {message}"
        record = {"type": "stage", "run": self.run_id, "scan": item.scan, "stage": stage.name,
                  "start_s": start - t0, "end_s": end - t0, "seconds": seconds, "cpu_s": cpu_s,
                  "transfer_s": transfer, "budget_s": stage.budget_s, "overrun": seconds > stage.budget_s,
                  "queue_wait_s": queue_wait, "where": "process" if process is not None else "thread",
                  "status": status}
        if message:
            record["error"] = message
        item.records.append(record)
        self.log.write(record)

    @staticmethod
    def _in_thread(stage: Stage, item: ScanItem):
        transfer = 0.0
        if isinstance(item.value, Packed):  # coming back from a worker process
            start = time.perf_counter()
            packed = item.value
            item.value = unpack(packed)
            release(packed)
            transfer = time.perf_counter() - start
        wall, cpu = time.perf_counter(), time.thread_time()
        try:
            item.value = stage.func(item.value)
            status, message = "ok", None
        except Exception as error:  # the scan fails, the stream goes on
            status, message = "error", str(error) or type(error).__name__
        return status, time.perf_counter() - wall, time.thread_time() - cpu, transfer, message

    @staticmethod
    def _in_process(process: StageProcess, item: ScanItem):
        start = time.perf_counter()
        try:
            packed = item.value if isinstance(item.value, Packed) else pack(item.value)
        except Exception as error:  # e.g. a lambda in the scan: fail the scan, not the pipeline's thread
            return "error", 0.0, 0.0, time.perf_counter() - start, f"the scan cannot be passed to its worker process: {error}"
        here = time.perf_counter() - start
        status, out, seconds, cpu_s, transfer, message = process.run(packed)
        if status == "ok":
            release(packed)  # the input's blocks are this stage's to free, once it has answered
            item.value = out
        else:
            item.value = packed  # the last good value stays with the failed scan
        return status, seconds, cpu_s, here + transfer, message

    def _finish(self, item: ScanItem, t0: float) -> None:
        if isinstance(item.value, Packed):  # the scan failed in, or ended with, a worker process
            packed = item.value
            item.value = unpack(packed)
            release(packed)
        end = time.monotonic() - t0
        result = item.value if isinstance(item.value, dict) and item.error is None else None
        self.log.write({"type": "scan", "run": self.run_id, "scan": item.scan, "latency_s": end - item.started,
                        "started_s": item.started, "finished_s": end, "status": "error" if item.error else "ok",
                        "error": item.error, "overruns": [r["stage"] for r in item.records if r["overrun"]],
                        "result": _jsonable(result)})


def _jsonable(value):
    try:
        json.dumps(value)
        return value
    except (TypeError, ValueError):
        return None
