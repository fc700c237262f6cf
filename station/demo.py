"""The demo: the whole scanner loop on embedded defaults, from a pattern on a pseudo-terminal to an identity.

The emulated rig firmware runs on a real pty; the host drives it over the
serial protocol (LOAD, SHOW k, TRIGGER) and the simulated camera delivers the
Mitsuba render of whatever pattern is shown. A few simulated subjects are
enrolled from neutral scans, then identified from expressive ones (open mouth
included), all streamed through the pipeline with a budget per stage. It
prints a results table and writes the timing report.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from facescan.errors import FacescanError

SUBJECTS = (3, 8, 21)
EXTRA_SUBJECTS_FROM = 40  # seeds of the subjects a larger demo adds after SUBJECTS: 40, 41, ...
PROBE_EXPRESSIONS = ("smile_broad", "jaw_open_half")


def demo_subjects(count: int) -> tuple[int, ...]:
    """The subject seeds of a demo with `count` subjects: SUBJECTS first, then EXTRA_SUBJECTS_FROM onwards."""
    if count < 1:
        raise FacescanError(f"the demo needs at least 1 subject, got {count}")
    extra = tuple(range(EXTRA_SUBJECTS_FROM, EXTRA_SUBJECTS_FROM + max(count - len(SUBJECTS), 0)))
    return (SUBJECTS + extra)[:count]


GALLERY_FILE = "gallery.sqlite"
LOG_FILE = "run.jsonl"


def check_demo_folder(out_dir: str | Path, *, force: bool = False) -> None:
    """Refuse a folder holding an earlier gallery or run log, unless `force` (the demo starts both afresh)."""
    out_dir = Path(out_dir)
    found = [out_dir / name for name in (GALLERY_FILE, LOG_FILE) if (out_dir / name).exists()]
    if found and not force:
        one = len(found) == 1
        raise FacescanError(f"{' and '.join(str(p) for p in found)} already exist{'s' if one else ''} "
                            f"({out_dir}): the demo would replace {'it' if one else 'them'}; choose another --out "
                            "folder or pass --force to replace")


def run_demo(out_dir: str | Path, *, subjects=SUBJECTS, expressions=PROBE_EXPRESSIONS, resolution=(640, 480),
             spp: int = 4, echo=print, force: bool = False) -> dict:
    """Enroll `subjects` from neutral scans, identify them in `expressions`; returns the results and paths.

    A gallery or run log already in `out_dir` is refused (FacescanError) unless `force`, which replaces them.
    """
    from facescan.station.pipeline import TimingLog
    from facescan.station.rigs import open_rig
    from facescan.station.station import stream_jobs
    from facescan.station.station import ScanStation
    from facescan.station.timing_report import write_report
    from facescan.sim.face_model import FaceModel

    check_demo_folder(out_dir, force=force)
    FaceModel.load()  # fail now, naming FACESCAN_DATA, rather than inside every scan
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    gallery = out_dir / GALLERY_FILE
    for stale in (gallery, *(gallery.with_name(gallery.name + end) for end in ("-wal", "-shm", "-journal"))):
        stale.unlink(missing_ok=True)  # SQLite's side files of the replaced gallery must go with it
    log_path = out_dir / LOG_FILE
    log_path.unlink(missing_ok=True)
    start = time.monotonic()
    rig, world = open_rig("emulated", resolution=resolution, spp=spp)
    echo(f"rig: emulated firmware {rig.info['firmware']!r} on {rig.device.port_name}, "
         f"projector {rig.info['projector_width']}x{rig.info['projector_height']}, camera {resolution[0]}x{resolution[1]} "
         f"(Mitsuba {world.rig.variant}, spp {spp})")

    def report(record):
        if record.get("type") == "scan":
            state = "ok" if record["status"] == "ok" else f"FAILED: {record['error']}"
            over = f", over budget: {', '.join(record['overruns'])}" if record["overruns"] else ""
            echo(f"  scan {record['scan']} {state} in {record['latency_s']:.1f} s{over}")

    log = TimingLog(log_path, on_record=report)
    rows = []
    station = None
    try:
        station = ScanStation(rig, gallery)
        echo(f"\nenrolling {len(subjects)} subjects from neutral scans")
        enroll = stream_jobs(world, runs=len(subjects), action="enroll", name="subject", subject_seeds=list(subjects),
                             expressions=["neutral"])
        station.stream(enroll, log=log, run_id="enroll")
        echo(f"\nidentifying {len(subjects) * len(expressions)} expressive scans")
        probes = stream_jobs(world, runs=len(subjects) * len(expressions), action="identify", name=None,
                             subject_seeds=list(subjects), expressions=list(expressions))
        for item in station.stream(probes, log=log, run_id="identify"):
            job, decision = item.value, item.value.decision or {}
            truth = f"subject-{job.label['subject_seed']}"
            rows.append({"probe": item.scan, "subject": truth, "expression": job.label["expression"],
                         "identified": decision.get("name", f"(failed: {item.error})"),
                         "score": decision.get("score"), "correct": decision.get("name") == truth,
                         "runner_up": ranked[1] if len(ranked := decision.get("ranked") or []) > 1 else None})
    finally:
        if station is not None:
            station.close()
        log.close()
        rig.close()
    # The report is about the identification stream; enrollment also makes the canonical-form signature
    # enrolled beside the decision one, which the signature budget does not cover (see station.DEFAULT_BUDGETS).
    summary = write_report(log_path, out_dir / "timing-report", runs=["identify"])
    echo(f"\n{'probe':>5}  {'subject':<11} {'expression':<15} {'identified as':<14} {'score':>8}")
    for row in rows:
        score = "-" if row["score"] is None else f"{row['score']:.4f}"
        echo(f"{row['probe']:>5}  {row['subject']:<11} {row['expression']:<15} {row['identified']:<14} {score:>8}"
             f"  {'ok' if row['correct'] else 'WRONG'}")
    correct = sum(r["correct"] for r in rows)
    median_processing = summary["processing_per_scan_median_s"]
    echo(f"\n{correct}/{len(rows)} identified correctly; processing median "
         f"{median_processing if median_processing is not None else float('nan'):.2f} s per scan "
         f"(all stages but capture; the paper: ~5 s end to end); {summary['budget_overruns']} stage budget overruns")
    echo(f"gallery: {gallery}\ntiming report: {out_dir / 'timing-report' / 'timing.html'}")
    echo(f"demo took {time.monotonic() - start:.0f} s")
    report_path = str(out_dir / "timing-report" / "timing.html")
    result = {"scans": len(rows), "correct": correct, "budget_overruns": summary["budget_overruns"],
              "budget_overruns_by_stage": {k: v["overruns"] for k, v in summary["stages"].items() if v["overruns"]},
              "median_processing_s": median_processing, "report": report_path, "rows": rows, "probes": len(rows),
              "gallery": str(gallery), "timing_report": report_path, "log": str(log_path)}
    (out_dir / "demo.json").write_text(json.dumps(result, indent=2, default=str))
    return result
