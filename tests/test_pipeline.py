"""The streaming pipeline: overlap, order, back-pressure, budgets, failures, worker processes and the timing log."""

import json
import time
from pathlib import Path

import pytest

from facescan.station.pipeline import Stage, StreamingPipeline, TimingLog


def sleeper(seconds, tag):
    def run(value):
        time.sleep(seconds)  # sleeping releases the GIL, like the real heavy stages
        return value + [tag]
    return run


def test_streaming_overlaps_stages_and_keeps_scan_order(tmp_path):
    stages = [Stage("capture", sleeper(0.05, "c"), 1.0), Stage("process", sleeper(0.05, "p"), 1.0)]
    log = TimingLog(tmp_path / "run.jsonl")
    done = StreamingPipeline(stages, log=log).run([[k] for k in range(6)])
    log.close()
    assert [item.value for item in done] == [[k, "c", "p"] for k in range(6)]
    records = [json.loads(line) for line in (tmp_path / "run.jsonl").read_text().splitlines()]
    stage = [r for r in records if r["type"] == "stage"]
    # Capture of scan k+1 starts before processing of scan k ends: the stages overlap.
    capture = {r["scan"]: r for r in stage if r["stage"] == "capture"}
    process = {r["scan"]: r for r in stage if r["stage"] == "process"}
    assert any(capture[k + 1]["start_s"] < process[k]["end_s"] for k in range(5))
    assert records[0]["type"] == "run" and records[-1]["type"] == "summary"
    assert sum(r["type"] == "scan" for r in records) == 6


def test_sequential_mode_never_overlaps():
    stages = [Stage("a", sleeper(0.01, "a"), 1.0), Stage("b", sleeper(0.01, "b"), 1.0)]
    log = TimingLog(None)
    StreamingPipeline(stages, log=log, streaming=False).run([[k] for k in range(4)])
    stage = [r for r in log.records if r["type"] == "stage"]
    for earlier, later in zip(stage, stage[1:]):
        assert later["start_s"] >= earlier["end_s"]


def test_overrun_is_flagged_not_cut_short():
    log = TimingLog(None)
    done = StreamingPipeline([Stage("slow", sleeper(0.05, "s"), 0.01)], log=log).run([[0]])
    assert done[0].value == [0, "s"]
    record = next(r for r in log.records if r["type"] == "stage")
    assert record["overrun"] is True and record["seconds"] >= 0.05


def test_failed_scan_skips_its_later_stages_and_the_stream_goes_on():
    calls = []

    def flaky(value):
        if value == 1:
            raise ValueError("no face in view")
        return value

    def record(value):
        calls.append(value)
        return value

    log = TimingLog(None)
    done = StreamingPipeline([Stage("decode", flaky, 1.0), Stage("enroll", record, 1.0)], log=log).run([0, 1, 2])
    assert calls == [0, 2]
    assert done[1].error == "decode: no face in view"
    scans = [r for r in log.records if r["type"] == "scan"]
    assert [s["status"] for s in sorted(scans, key=lambda s: s["scan"])] == ["ok", "error", "ok"]


def test_back_pressure_bounds_work_in_flight():
    in_flight, peak = [0], [0]

    def fast(value):
        in_flight[0] += 1
        peak[0] = max(peak[0], in_flight[0])
        return value

    def slow(value):
        time.sleep(0.02)
        in_flight[0] -= 1
        return value

    StreamingPipeline([Stage("fast", fast, 1.0), Stage("slow", slow, 1.0)], queue_size=1).run(range(10))
    assert peak[0] <= 3  # one in the slow stage, one queued, one held by the blocked fast stage


def test_bad_configuration_is_refused():
    with pytest.raises(ValueError):
        StreamingPipeline([])
    with pytest.raises(ValueError):
        StreamingPipeline([Stage("a", lambda v: v, 1.0)], queue_size=0)


# ------------------------------------------------------------------ stages in worker processes
# Module-level, so the worker processes (spawned) can import them by name.

def add_pid(value):
    import os
    return value + [os.getpid()]


def scale_big(value):
    return value * 2.0  # a > 1 MiB array: it crosses the processes through shared memory


def fail_on_one(value):
    if value[0] == 1:
        raise ValueError("no face in view")
    return value + ["ok"]


def niceness(value):
    import os
    return value + [os.nice(0)]


def thread_environment(value):
    import os
    return value + [os.environ.get("OPENBLAS_NUM_THREADS"), os.environ.get("OMP_WAIT_POLICY")]


def die_on_one(value):
    import os
    if value[0] == 1:
        os._exit(3)  # a crash the worker cannot report: its stage thread must notice
    return value + ["ok"]


def test_isolated_stages_run_in_their_own_processes_in_order():
    import os
    stages = [Stage("capture", sleeper(0.01, "c"), 1.0), Stage("a", add_pid, 1.0, isolate=True),
              Stage("b", add_pid, 1.0, isolate=True), Stage("match", sleeper(0.0, "m"), 1.0)]
    log = TimingLog(None)
    done = StreamingPipeline(stages, log=log).run([[k] for k in range(5)])
    values = [item.value for item in done]
    assert [v[0] for v in values] == list(range(5)) and all(v[1] == "c" and v[4] == "m" for v in values)
    pids_a, pids_b = {v[2] for v in values}, {v[3] for v in values}
    assert len(pids_a) == 1 and len(pids_b) == 1 and pids_a != pids_b and os.getpid() not in pids_a | pids_b
    where = {r["stage"]: r["where"] for r in log.records if r["type"] == "stage"}
    assert where == {"capture": "thread", "a": "process", "b": "process", "match": "thread"}


def test_big_arrays_cross_through_shared_memory_and_are_freed():
    import numpy as np
    from facescan.station.pipeline import pack, release, unpack

    big = np.arange(400_000, dtype=np.float64).reshape(-1, 4)  # 3.2 MB
    packed = pack({"big": big, "small": np.ones(3)})
    assert len(packed.blocks) == 1 and packed.blocks[0][1] == big.nbytes
    name = packed.blocks[0][0]
    assert (Path("/dev/shm") / name).exists()
    back = unpack(packed)
    np.testing.assert_array_equal(back["big"], big)
    back["big"][0, 0] = -1.0  # a private, writable copy
    np.testing.assert_array_equal(unpack(packed)["big"], big)
    release(packed)
    assert not (Path("/dev/shm") / name).exists()
    release(packed)  # idempotent

    stages = [Stage("src", lambda v: v, 1.0), Stage("x2", scale_big, 1.0, isolate=True),
              Stage("x2 again", scale_big, 1.0, isolate=True)]
    done = StreamingPipeline(stages).run([big, big + 1.0])
    np.testing.assert_array_equal(done[0].value, big * 4.0)
    np.testing.assert_array_equal(done[1].value, (big + 1.0) * 4.0)


def test_a_failing_isolated_stage_fails_its_scan_keeps_its_last_value_and_the_stream_goes_on():
    log = TimingLog(None)
    stages = [Stage("decode", sleeper(0.0, "d"), 1.0), Stage("mask", fail_on_one, 1.0, isolate=True),
              Stage("match", sleeper(0.0, "m"), 1.0)]
    done = StreamingPipeline(stages, log=log).run([[0], [1], [2]])
    assert done[1].error == "mask: no face in view" and done[1].value == [1, "d"]
    assert done[0].value == [0, "d", "ok", "m"] and done[2].value == [2, "d", "ok", "m"]
    assert not any(r["stage"] == "match" and r["scan"] == 1 for r in log.records if r["type"] == "stage")


def test_a_worker_that_dies_fails_its_scan_clearly_and_is_restarted():
    stages = [Stage("decode", sleeper(0.0, "d"), 1.0), Stage("geodesics", die_on_one, 1.0, isolate=True)]
    done = StreamingPipeline(stages).run([[0], [1], [2]])
    assert "worker process of stage 'geodesics' died (exit code 3" in done[1].error
    assert done[1].value == [1, "d"]  # nothing half-processed, the input is intact
    assert done[0].value == [0, "d", "ok"] and done[2].value == [2, "d", "ok"]


def test_a_scan_that_cannot_travel_to_a_worker_fails_clearly():
    stages = [Stage("capture", lambda v: v, 1.0), Stage("surface", add_pid, 1.0, isolate=True)]
    done = StreamingPipeline(stages).run([[0], [lambda: None], [2]])
    assert done[1].error.startswith("surface: the scan cannot be passed to its worker process")
    assert done[0].error is None and done[2].error is None


def test_workers_can_be_kept_across_runs_and_threads_mode_uses_none():
    from facescan.station.pipeline import StageWorkers
    stages = [Stage("src", lambda v: v, 1.0), Stage("a", add_pid, 1.0, isolate=True)]
    with StageWorkers(stages) as workers:
        first = StreamingPipeline(stages, workers=workers).run([[0]])
        second = StreamingPipeline(stages, workers=workers).run([[1]])
        assert first[0].value[1] == second[0].value[1]  # the same worker process served both runs
        assert workers.get("a").process.is_alive()
    assert not workers.processes
    import os
    threads = StreamingPipeline(stages, processes=False).run([[0]])
    assert threads[0].value[1] == os.getpid()


def test_workers_yield_the_cpu_to_the_capture():
    import os
    from facescan.station.pipeline import WORKER_NICENESS
    done = StreamingPipeline([Stage("capture", lambda v: v, 1.0), Stage("mask", niceness, 1.0, isolate=True)]).run([[0]])
    assert WORKER_NICENESS > 0 and done[0].value[1] == min(os.nice(0) + WORKER_NICENESS, 19)


def test_a_stage_with_time_to_spare_yields_to_the_other_workers():
    import os
    from facescan.station.pipeline import StageWorkers
    stages = [Stage("capture", lambda v: v, 1.0), Stage("mask", niceness, 1.0, isolate=True),
              Stage("geodesics", niceness, 1.0, isolate=True, yield_steps=3)]
    with StageWorkers(stages, niceness=2) as workers:
        done = StreamingPipeline(stages, workers=workers).run([[0]])
    base = os.nice(0)
    assert done[0].value[1:] == [min(base + 2, 19), min(base + 5, 19)]


def test_latency_runs_from_the_start_of_the_capture_not_from_the_queue():
    log = TimingLog(None)
    StreamingPipeline([Stage("capture", sleeper(0.05, "c"), 1.0), Stage("match", sleeper(0.0, "m"), 1.0)],
                      log=log, processes=False).run([[k] for k in range(4)])
    captures = {r["scan"]: r for r in log.records if r["type"] == "stage" and r["stage"] == "capture"}
    for scan in (r for r in log.records if r["type"] == "scan"):
        assert scan["started_s"] == captures[scan["scan"]]["start_s"]
        assert scan["latency_s"] == pytest.approx(scan["finished_s"] - scan["started_s"])


def test_workers_run_blas_on_one_thread_and_let_idle_openmp_threads_sleep(monkeypatch):
    """Workers get WORKER_ENVIRONMENT (no spinning BLAS/OpenMP threads); a user's own setting wins; ours is not left behind."""
    import os
    from facescan.station.pipeline import WORKER_ENVIRONMENT
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")  # the user asked for spinning: kept
    stages = [Stage("capture", lambda v: v, 1.0), Stage("mask", thread_environment, 1.0, isolate=True)]
    done = StreamingPipeline(stages).run([[0]])
    assert WORKER_ENVIRONMENT["OPENBLAS_NUM_THREADS"] == "1"
    assert done[0].value[1:] == ["1", "ACTIVE"]
    assert "OPENBLAS_NUM_THREADS" not in os.environ  # set for the worker's start only
    threads = StreamingPipeline(stages, processes=False).run([[0]])
    assert threads[0].value[1:] == [None, "ACTIVE"]  # stages in this process run as they are
