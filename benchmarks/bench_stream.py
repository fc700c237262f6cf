"""Streaming benchmark: scans over a real pty with the emulated firmware, streamed vs sequential.

Enrolls `--subjects` simulated subjects from neutral scans, then identifies
`--runs` expressive scans in each of `--modes`, over the same emulated serial
rig (Mitsuba camera):

streaming   capture of scan k+1 overlaps the processing of scan k; surface,
            mask, geodesics, embedding and signature in worker processes
threads     the same pipeline with every stage in a thread of one process
            (the previous design, for comparison)
sequential  one scan at a time through every stage, in one thread: the baseline

Prints JSON: per mode the identification rate, throughput, latency,
per-stage median/p95 (wall and CPU) against budget and the CPU seconds per
scan of this process and of each stage worker process (all threads: the
figure to compare on a loaded machine); the streaming/sequential
throughput ratio; whether every processing stage (all but capture, i.e.
excluding rendering) is within budget on the median; load averages before and
after. Writes the run log and one timing report per mode to --out.

The first enrollment scan runs sequentially and the others streamed, so this
process and the worker processes have paid their imports and kernel loads
before anything is measured.

    python benchmarks/bench_stream.py --spp 1 --subjects 4 --runs 12 --out out/bench/stream

Measured (640x480, spp 1, 12 scans per mode, 12/12 identified in every run; the
machine shared with other work): CPU per scan, all processes, 5.1 (streaming) / 4.9 (sequential)
CPU-s before the renderer's thin textures and lookup shading, 2.5-2.7 after (the main process,
which captures and renders, 3.2 -> 1.0). Throughput ratio streaming/sequential 1.52 at load 3.4-4
(2.05 vs 3.13 s per scan), 1.35 at load 1.4-4, 1.03 at load 5-8: wall figures follow the load.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facescan.station.pipeline import WORKER_NICENESS, TimingLog  # noqa: E402
from facescan.station.rigs import open_rig  # noqa: E402
from facescan.station.station import stream_jobs  # noqa: E402
from facescan.station.station import PER_SCAN_TARGET_S, ScanStation  # noqa: E402
from facescan.station.timing_report import summarize, write_report  # noqa: E402

EXPRESSIONS = ["smile_mild", "jaw_open_half", "frown", "smile_open", "surprise", "jaw_open_full"]
MODES = ("streaming", "threads", "sequential")


def process_cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of a live process, all its threads (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_now(station) -> dict:
    """CPU seconds so far of this process (capture, firmware, render, decode, match threads) and of each stage worker."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    workers = station._workers.processes if station._workers is not None else {}
    return {"main": usage.ru_utime + usage.ru_stime,
            **{name: process_cpu_seconds(worker.process.pid) for name, worker in workers.items()}}


def run_mode(station, world, log, mode: str, *, runs: int, seeds: list[int]) -> dict:
    """Identify `runs` expressive scans in `mode`; returns counts and the mode's timing summary."""
    jobs = stream_jobs(world, runs=runs, action="identify", name=None, subject_seeds=seeds, expressions=EXPRESSIONS)
    load_before = os.getloadavg()
    cpu_before = cpu_now(station)
    done = station.stream(jobs, log=log, streaming=mode != "sequential", processes=mode == "streaming", run_id=mode)
    cpu_after = cpu_now(station)
    # Process CPU per scan, every thread counted (a stage record's cpu_s counts only its own thread where it
    # ran in this process): the figure that survives a loaded machine.
    cpu = {name: (cpu_after[name] - cpu_before.get(name, 0.0)) / len(done) for name in cpu_after}
    cpu_per_scan = {"main_process": cpu.pop("main"), "worker_processes": cpu}
    cpu_per_scan["total"] = cpu_per_scan["main_process"] + sum(cpu.values())
    correct = sum((item.value.decision or {}).get("name") == f"subject-{item.value.label['subject_seed']}"
                  for item in done)
    summary = summarize(log.records, runs=[mode])
    run = summary["runs"][mode]
    stages = {name: {k: s[k] for k in ("n", "median_s", "p95_s", "cpu_median_s", "transfer_median_s", "budget_s",
                                       "within_budget_on_median", "overruns", "where")}
              for name, s in summary["stages"].items()}
    return {"scans": len(done), "failed": sum(item.error is not None for item in done), "correct": correct,
            "identification_rate": correct / len(done), "seconds": run["seconds"],
            "throughput_scans_per_s": run["throughput_scans_per_s"], "latency_median_s": run["latency_median_s"],
            "latency_p95_s": run["latency_p95_s"], "processing_per_scan_median_s": summary["processing_per_scan_median_s"],
            "processing_stages_within_budget_on_median": all(
                s["within_budget_on_median"] for name, s in stages.items() if name != "capture"),
            "stages": stages, "cpu_per_scan_s": cpu_per_scan, "load_average_before": [round(v, 2) for v in load_before],
            "load_average_after": [round(v, 2) for v in os.getloadavg()]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--runs", type=int, default=12, help="identification scans per mode (default 12)")
    parser.add_argument("--resolution", default="640x480")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--modes", default="streaming,sequential", help=f"comma-separated, of {', '.join(MODES)}")
    parser.add_argument("--worker-niceness", type=int, default=WORKER_NICENESS,
                        help=f"nice steps of the stage worker processes below the capture (default {WORKER_NICENESS})")
    parser.add_argument("--out", default="bench-results/stream")
    args = parser.parse_args()
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = set(modes) - set(MODES)
    if unknown or not modes:
        parser.error(f"unknown modes {sorted(unknown)}; choose from {', '.join(MODES)}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    for name in ("gallery.sqlite", "run.jsonl"):
        (out / name).unlink(missing_ok=True)
    width, height = (int(v) for v in args.resolution.split("x"))
    seeds = list(range(100, 100 + args.subjects))
    load_start = os.getloadavg()
    started = time.monotonic()
    rig, world = open_rig("emulated", resolution=(width, height), spp=args.spp)
    log = TimingLog(out / "run.jsonl")
    results = {}
    station = None
    try:
        station = ScanStation(rig, out / "gallery.sqlite", worker_niceness=args.worker_niceness)
        enroll = stream_jobs(world, runs=len(seeds), action="enroll", name="subject", subject_seeds=seeds,
                             expressions=["neutral"])
        station.stream(enroll[:1], log=log, streaming=False, run_id="enroll-warm-up")
        station.stream(enroll[1:], log=log, run_id="enroll")
        for mode in modes:
            results[mode] = run_mode(station, world, log, mode, runs=args.runs, seeds=seeds)
    finally:
        if station is not None:
            station.close()
        log.close()
        rig.close()
    reports = {}
    for mode in modes:
        write_report(out / "run.jsonl", out / f"timing-report-{mode}", runs=[mode])
        reports[mode] = str(out / f"timing-report-{mode}" / "timing.html")
    report = {
        "rig": "emulated firmware on a pty, Mitsuba camera", "resolution": args.resolution, "spp": args.spp,
        "subjects": len(seeds), "runs_per_mode": args.runs, "per_scan_target_s": PER_SCAN_TARGET_S,
        "worker_niceness": args.worker_niceness, "modes_order": modes,
        "cpus": os.cpu_count(), "modes": results,
        "load_average_start": [round(v, 2) for v in load_start], "load_average_end": [round(v, 2) for v in os.getloadavg()],
        "seconds": time.monotonic() - started, "timing_reports": reports,
    }
    if "streaming" in results and "sequential" in results:
        report["throughput_ratio_streaming_over_sequential"] = (
            results["streaming"]["throughput_scans_per_s"] / results["sequential"]["throughput_scans_per_s"])
    if "threads" in results and "sequential" in results:
        report["throughput_ratio_threads_over_sequential"] = (
            results["threads"]["throughput_scans_per_s"] / results["sequential"]["throughput_scans_per_s"])
    print(json.dumps(report, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
