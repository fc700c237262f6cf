"""The streaming pipeline: stages in their own threads, bounded queues between them, a time budget per stage.

A scan flows capture -> decode -> surface -> ... -> match as a `ScanItem`;
each stage is a plain function of the previous stage's output. While stage k
works on scan n, stage k-1 already works on scan n+1, so capture of the next
scan overlaps processing of this one. The heavy stages (rendering, numba
kernels, sparse solvers, BLAS) release the GIL, which is what lets threads
overlap on a 2-core machine.

Policy when a stage falls behind: queues hold `queue_size` scans; when one is
full the stage before it waits (back-pressure) instead of dropping scans, so
the rig simply pauses between captures and no scan is ever lost or reordered.
A stage that takes longer than its budget is flagged (`overrun` in its timing
record and on the console) but not cut short: an identification is worth more
than a deadline. A stage that raises marks its scan failed; the scan's later
stages are skipped (nothing half-processed is enrolled) and the next scan goes on.

Every stage execution writes one timing record (JSON lines, monotonic clock);
`acquisition.timing_report` turns a log into tables and plots.
"""

from __future__ import annotations

import json
import platform
import queue
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

import os

_END = object()  # marks the end of the stream in a queue


@dataclass(frozen=True)
class Stage:
    """One pipeline stage: `func(value) -> value`, expected to finish within `budget_s` seconds."""

    name: str
    func: Callable[[Any], Any]
    budget_s: float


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
            "processor": platform.processor() or platform.machine(), "cpus": os.cpu_count()}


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
        False runs the same stages one scan at a time (the sequential baseline
        the throughput is compared against).
    """

    def __init__(self, stages: Iterable[Stage], *, queue_size: int = 1, log: TimingLog | None = None,
                 streaming: bool = True, run_id: str | None = None):
        self.stages = list(stages)
        if not self.stages:
            raise ValueError("a pipeline needs at least one stage")
        if queue_size < 1:
            raise ValueError(f"queue_size must be >= 1, got {queue_size}")
        self.queue_size = queue_size
        self.log = log or TimingLog(None)
        self.streaming = streaming
        self.run_id = run_id or time.strftime("%Y%m%dT%H%M%S")

    def run(self, inputs: Iterable[Any]) -> list[ScanItem]:
        """Process every input; returns the finished `ScanItem`s in scan order."""
        t0 = time.monotonic()
        self.log.write({"type": "run", "run": self.run_id, "mode": "streaming" if self.streaming else "sequential",
                        "stages": [s.name for s in self.stages], "budgets_s": {s.name: s.budget_s for s in self.stages},
                        "queue_size": self.queue_size, "machine": machine_description(),
                        "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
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
                        "throughput_scans_per_s": len(done) / total if total > 0 else None})
        return sorted(done, key=lambda item: item.scan)

    def _run_streaming(self, items: list[ScanItem], t0: float) -> list[ScanItem]:
        queues = [queue.Queue(maxsize=self.queue_size) for _ in self.stages]
        finished: queue.Queue = queue.Queue()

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
                self._run_stage(stage, item, t0, queue_wait=time.monotonic() - waited)
                if outbox is None:
                    self._finish(item, t0)
                    finished.put(item)
                else:
                    outbox.put(item)  # blocks while the next stage is behind: back-pressure

        threads = [threading.Thread(target=worker, args=(i, s), name=f"stage-{s.name}", daemon=True)
                   for i, s in enumerate(self.stages)]
        for thread in threads:
            thread.start()
        for item in items:
            item.started = time.monotonic() - t0
            queues[0].put(item)
        queues[0].put(_END)
        for thread in threads:
            thread.join()
        return [finished.get() for _ in range(finished.qsize())]

    def _run_stage(self, stage: Stage, item: ScanItem, t0: float, *, queue_wait: float) -> None:
        if item.error is not None:
            return  # an earlier stage failed: skip, so nothing half-processed goes further
        start = time.monotonic()
        try:
            item.value = stage.func(item.value)
            status, message = "ok", None
        except Exception as error:  # the scan fails, the stream goes on
            item.error = f"{stage.name}: {error}"
            status, message = "error", str(error)
        end = time.monotonic()
        seconds = end - start
        record = {"type": "stage", "run": self.run_id, "scan": item.scan, "stage": stage.name,
                  "start_s": start - t0, "end_s": end - t0, "seconds": seconds, "budget_s": stage.budget_s,
                  "overrun": seconds > stage.budget_s, "queue_wait_s": queue_wait, "status": status}
        if message:
            record["error"] = message
        item.records.append(record)
        self.log.write(record)

    def _finish(self, item: ScanItem, t0: float) -> None:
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
