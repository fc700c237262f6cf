"""The scanner demo end to end over the pty, small: its summary keys, the timing report, and the log it leaves."""

import json

from facescan.station.demo import SUBJECTS, demo_subjects, run_demo
from facescan.station.timing_report import read_log


def test_demo_summary_report_and_log(data_dir, tmp_path):
    lines = []
    result = run_demo(tmp_path / "demo", subjects=(3,), expressions=("smile_broad",), resolution=(320, 240), spp=1,
                      echo=lines.append)
    for key in ("scans", "correct", "budget_overruns", "median_processing_s", "report"):
        assert key in result, key
    assert result["scans"] == 1 and result["correct"] == 1  # one enrolled subject, identified from a smile
    assert result["budget_overruns"] == sum(result["budget_overruns_by_stage"].values())
    assert result["median_processing_s"] > 0
    report = tmp_path / "demo" / "timing-report"
    assert result["report"] == str(report / "timing.html") and (report / "timing.png").stat().st_size > 5000
    summary = json.loads((report / "timing.json").read_text())
    assert set(summary["runs"]) == {"identify"}  # the report is about the identification stream
    records = read_log(tmp_path / "demo" / "run.jsonl")
    runs = [r for r in records if r["type"] == "run"]
    assert [r["run"] for r in runs] == ["enroll", "identify"]
    isolated = {"surface", "mask", "geodesics", "embedding", "signature"}
    assert set(runs[1]["worker_processes"]) == isolated
    where = {r["stage"]: r["where"] for r in records if r["type"] == "stage"}
    assert where == {s: "process" if s in isolated else "thread" for s in where} and len(where) == 8
    assert any("identified correctly" in line for line in lines)
    assert json.loads((tmp_path / "demo" / "demo.json").read_text())["correct"] == 1


def test_demo_subjects_start_with_the_standard_ones_and_never_repeat():
    assert demo_subjects(2) == SUBJECTS[:2]
    more = demo_subjects(len(SUBJECTS) + 2)
    assert more[:len(SUBJECTS)] == SUBJECTS and len(set(more)) == len(SUBJECTS) + 2
