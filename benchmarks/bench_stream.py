"""Streaming benchmark: scans over a real pty with the emulated firmware, streamed vs sequential.

Enrolls `--subjects` simulated subjects from neutral scans, then identifies
`--runs` expressive scans twice: streamed (capture of scan k+1 overlaps the
processing of scan k) and sequentially, over the same emulated serial rig.
Prints JSON: identification rate, per-stage median/p95 against budget (all
stages but capture, i.e. processing excluding rendering), throughput of both
modes and their ratio. Writes the run log and the timing report to --out.

    python benchmarks/bench_stream.py --subjects 4 --runs 12 --out /tmp/stream
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acquisition.pipeline import TimingLog  # noqa: E402
from acquisition.rig import open_rig  # noqa: E402
from acquisition.rig_cli import stream_jobs  # noqa: E402
from acquisition.station import ScanStation  # noqa: E402
from acquisition.timing_report import summarize, write_report  # noqa: E402

EXPRESSIONS = ["smile_mild", "jaw_open_half", "frown", "smile_open", "surprise", "jaw_open_full"]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--runs", type=int, default=12)
    parser.add_argument("--resolution", default="640x480")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--out", default="bench-results/stream")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("gallery.sqlite", "run.jsonl"):
        (out / name).unlink(missing_ok=True)
    width, height = (int(v) for v in args.resolution.split("x"))
    seeds = list(range(100, 100 + args.subjects))
    rig, world = open_rig("emulated", resolution=(width, height), spp=args.spp)
    log = TimingLog(out / "run.jsonl")
    results = {}
    try:
        station = ScanStation(rig, out / "gallery.sqlite")
        station.stream(stream_jobs(world, runs=len(seeds), action="enroll", name="subject", subject_seeds=seeds,
                                   expressions=["neutral"]), log=log, run_id="enroll")
        for mode in ("streaming", "sequential"):
            jobs = stream_jobs(world, runs=args.runs, action="identify", name=None, subject_seeds=seeds,
                               expressions=EXPRESSIONS)
            done = station.stream(jobs, log=log, streaming=mode == "streaming", run_id=mode)
            correct = sum((item.value.decision or {}).get("name") == f"subject-{item.value.label['subject_seed']}"
                          for item in done)
            results[mode] = {"scans": len(done), "failed": sum(item.error is not None for item in done),
                             "correct": correct, "identification_rate": correct / len(done)}
    finally:
        log.close()
        rig.close()
    summary = summarize(log.records)
    for mode in results:
        results[mode].update(seconds=summary["runs"][mode]["seconds"],
                             throughput_scans_per_s=summary["runs"][mode]["throughput_scans_per_s"])
    write_report(out / "run.jsonl", out / "timing-report")
    report = {
        "rig": "emulated firmware on a pty, Mitsuba camera", "resolution": args.resolution, "spp": args.spp,
        "subjects": len(seeds), "runs_per_mode": args.runs, "modes": results,
        "throughput_ratio_streaming_over_sequential":
            results["streaming"]["throughput_scans_per_s"] / results["sequential"]["throughput_scans_per_s"],
        "stages": summary["stages"],
        "processing_stages_within_budget_on_median": all(
            s["within_budget_on_median"] for name, s in summary["stages"].items() if name != "capture"),
        "load_average": os.getloadavg(), "timing_report": str(out / "timing-report" / "timing.html"),
    }
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
