"""The timing report from a real pipeline run log: numbers, plot, HTML, and bad logs."""

import json
import time

import pytest

from facescan.station.pipeline import Stage, StreamingPipeline, TimingLog
from facescan.station.timing_report import read_log, summarize, write_report
from facescan.errors import FacescanError


def make_log(path):
    log = TimingLog(path)
    stages = [Stage("capture", lambda v: (time.sleep(0.01), v)[1], 0.5),
              Stage("geodesics", lambda v: (time.sleep(0.03), v)[1], 0.02)]
    StreamingPipeline(stages, log=log, run_id="r1").run(range(4))
    StreamingPipeline(stages, log=log, run_id="r2", streaming=False).run(range(2))
    log.close()
    return path


def test_report_numbers_match_the_log(tmp_path):
    path = make_log(tmp_path / "run.jsonl")
    summary = write_report(path, tmp_path / "report")
    geo = summary["stages"]["geodesics"]
    assert geo["n"] == 6 and geo["overruns"] == 6 and not geo["within_budget_on_median"]
    assert 0.03 <= geo["median_s"] < 0.5 and geo["paper_s"] == pytest.approx(1.6)
    assert summary["stages"]["capture"]["within_budget_on_median"]
    assert set(summary["runs"]) == {"r1", "r2"} and summary["runs"]["r2"]["mode"] == "sequential"
    assert (tmp_path / "report" / "timing.png").stat().st_size > 5000
    html = (tmp_path / "report" / "timing.html").read_text()
    assert "geodesics" in html and "timing.png" in html
    assert json.loads((tmp_path / "report" / "timing.json").read_text())["scans"] == 6


def test_torn_last_line_is_ignored_but_corruption_inside_is_not(tmp_path):
    path = make_log(tmp_path / "run.jsonl")
    text = path.read_text()
    path.write_text(text + '{"type": "stage", "sc')
    assert summarize(read_log(path))["scans"] == 6
    lines = text.splitlines()
    lines[2] = "garbage"
    path.write_text("\n".join(lines))
    with pytest.raises(FacescanError, match="corrupt"):
        read_log(path)


def test_log_without_stage_records_is_refused(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_text('{"type": "run", "run": "r1", "mode": "streaming"}\n')
    with pytest.raises(FacescanError, match="no stage timing"):
        read_log(path)
