"""The streaming pipeline: overlap, order, back-pressure, budgets, failures and the timing log."""

import json
import time

import pytest

from acquisition.pipeline import Stage, StreamingPipeline, TimingLog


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
