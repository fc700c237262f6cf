"""The timing report: where a streamed run's time went, per stage, against budget and against the paper.

`summarize(records)` turns the JSON-lines records of `facescan.station.pipeline`
into numbers (per-stage median and p95, overruns, throughput, latency);
`write_report(log_path, out_dir)` adds a bar chart (PNG), an HTML page and a
JSON file. `facescan report timing RUN.jsonl --out DIR` calls it.
"""

from __future__ import annotations

import html
import json
import math
from pathlib import Path
from typing import Iterable

import numpy as np

from facescan.errors import FacescanError

# The paper's end-to-end figures (Sec. VI), seconds, mapped onto our stage names.
PAPER_STAGE_SECONDS = {
    "capture": None,           # the paper reports acquisition and reconstruction together
    "decode": 0.90,            # "3D surface acquisition and reconstruction"
    "surface": 0.33,           # smoothing
    "mask": 0.08 + 0.10 + 0.08,  # subsampling (our remesh to ~2500 points is in the mask stage) + geodesic mask + cropping
    "geodesics": 1.60,         # parallel parametric FMM
    "embedding": 2.08,         # 40 SMACOF iterations
    "signature": None,
    "match": 0.005,            # canonical form comparison
}
PAPER_TOTAL_SECONDS = 5.0


# The fields `summarize` reads from each record type: name -> accepted JSON types (None: null allowed).
_NUMBER = (int, float)
RECORD_FIELDS = {
    "run": {"run": (str,), "mode": (str,)},
    "summary": {"run": (str,), "scans": (int,), "ok": (int,), "seconds": _NUMBER,
                "throughput_scans_per_s": (*_NUMBER, None)},
    "stage": {"run": (str,), "scan": (int,), "stage": (str,), "status": (str,), "seconds": _NUMBER,
              "overrun": (bool,), "budget_s": (*_NUMBER, None)},
    "scan": {"run": (str,), "scan": (int,), "status": (str,), "latency_s": _NUMBER},
}
OPTIONAL_FIELDS = {
    "run": {"machine": (dict,), "budgets_s": (dict,), "stages": (list,), "worker_processes": (list,)},
    "stage": {"cpu_s": (*_NUMBER, None), "transfer_s": (*_NUMBER, None), "where": (str,)},
}


def read_log(path: str | Path) -> list[dict]:
    """The records of a JSON-lines run log, each checked for the fields the report reads.

    A torn last line (a run killed mid-write) is ignored; anything else that is not a
    record of 'facescan stream --log' raises FacescanError naming the line and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no run log at {path}" + (" (it is a folder)" if path.is_dir() else "")
                            + ": give the file written by 'facescan stream --log'")
    records = []
    lines = path.read_bytes().split(b"\n")
    while lines and not lines[-1].strip():
        lines.pop()
    for number, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            record = json.loads(line.decode("utf-8"))
        except (UnicodeDecodeError, ValueError, RecursionError):
            if number == len(lines):
                break
            raise FacescanError(f"{path}:{number} is not a JSON record: the log is corrupt; "
                                "give the file written by 'facescan stream --log'") from None
        records.append(_check_record(path, number, record))
    if not any(r.get("type") == "stage" for r in records):
        raise FacescanError(f"{path} holds no stage timing records: is it a 'facescan stream --log' file?")
    return records


def _check_record(path: Path, number: int, record) -> dict:
    """`record` if it is a JSON object whose known fields have the types the report reads."""
    where = f"{path}:{number}"
    if not isinstance(record, dict):
        raise FacescanError(f"{where} is a JSON {type(record).__name__}, not a timing record: the log is corrupt "
                            "or not from 'facescan stream --log'")
    kind = record.get("type")
    if not isinstance(kind, str):
        raise FacescanError(f"{where}: a record whose 'type' is {kind!r:.40}, expected a name such as 'stage': "
                            "the log was edited or is not from 'facescan stream --log'")
    required = RECORD_FIELDS.get(kind, {})
    for name, types in [*required.items(), *OPTIONAL_FIELDS.get(kind, {}).items()]:
        if name not in record:
            if name in required:
                raise FacescanError(f"{where}: a '{kind}' record without '{name}': the log was edited or is not "
                                    "from 'facescan stream --log'")
            continue
        if not _has_type(record[name], types):
            raise FacescanError(f"{where}: '{name}' of a '{kind}' record is {record[name]!r:.40}, expected "
                                f"{' or '.join('null' if t is None else t.__name__ for t in types)}: the log was edited "
                                "or is corrupt")
    for name in ("stages", "worker_processes"):
        if kind == "run" and not all(isinstance(item, str) for item in record.get(name, [])):
            raise FacescanError(f"{where}: '{name}' of a 'run' record must list stage names: the log was edited "
                                "or is corrupt")
    for name in ("seconds", "latency_s", "budget_s", "cpu_s", "transfer_s"):
        value = record.get(name) if name in required or name in OPTIONAL_FIELDS.get(kind, {}) else None
        if value is not None and not (math.isfinite(value) and value >= 0):
            raise FacescanError(f"{where}: '{name}' of a '{kind}' record is {value}, expected seconds >= 0: "
                                "the log is corrupt")
    return record


def _has_type(value, types) -> bool:
    if value is None:
        return None in types
    if isinstance(value, bool):  # JSON true/false is not a number
        return bool in types
    return isinstance(value, tuple(t for t in types if t is not None))


def summarize(records: list[dict], *, runs: Iterable[str] | None = None) -> dict:
    """Per-stage and per-run statistics of the runs in `records` (all of them, or those named in `runs`)."""
    if runs is not None:
        keep = set(runs)
        records = [r for r in records if r.get("run") in keep]
    run_stats = {}
    for record in records:
        if record.get("type") == "run":
            run_stats[record["run"]] = {"mode": record["mode"], "machine": record.get("machine", {}),
                                        "budgets_s": record.get("budgets_s", {}), "stages": record.get("stages", []),
                                        "worker_processes": record.get("worker_processes", [])}
    for record in records:
        if record.get("type") == "summary" and record["run"] in run_stats:
            run_stats[record["run"]].update(scans=record["scans"], ok=record["ok"], seconds=record["seconds"],
                                            throughput_scans_per_s=record["throughput_scans_per_s"],
                                            load_average_end=record.get("load_average"))
    stage_order = []
    for run in run_stats.values():
        stage_order += [s for s in run["stages"] if s not in stage_order]
    stage_records = [r for r in records if r.get("type") == "stage"]
    stages = {}
    for name in stage_order or sorted({r["stage"] for r in stage_records}):
        rows = [r for r in stage_records if r["stage"] == name and r["status"] == "ok"]
        seconds = np.array([r["seconds"] for r in rows]) if rows else np.array([np.nan])
        cpu = [r["cpu_s"] for r in rows if r.get("cpu_s") is not None]
        transfer = [r["transfer_s"] for r in rows if r.get("transfer_s") is not None]
        budget = next((r["budget_s"] for r in rows), None)
        stages[name] = {"n": len(rows), "median_s": float(np.median(seconds)), "p95_s": float(np.percentile(seconds, 95)),
                        "max_s": float(np.max(seconds)), "budget_s": budget,
                        "cpu_median_s": float(np.median(cpu)) if cpu else None,
                        "transfer_median_s": float(np.median(transfer)) if transfer else None,
                        "where": sorted({r.get("where", "thread") for r in rows}),
                        "overruns": int(sum(r["overrun"] for r in rows)),
                        "within_budget_on_median": bool(budget is not None and np.median(seconds) <= budget),
                        "paper_s": PAPER_STAGE_SECONDS.get(name)}
    scans = [r for r in records if r.get("type") == "scan"]
    ok_scans = [s for s in scans if s["status"] == "ok"]
    for name, run in run_stats.items():
        latency = [s["latency_s"] for s in ok_scans if s["run"] == name]
        run["latency_median_s"] = float(np.median(latency)) if latency else None
        run["latency_p95_s"] = float(np.percentile(latency, 95)) if latency else None
    latency = np.array([s["latency_s"] for s in ok_scans])
    # Processing per scan: the sum of its stages but the capture, for scans that went through every stage.
    per_scan: dict = {}
    for r in stage_records:
        if r["stage"] != "capture":
            per_scan.setdefault((r["run"], r["scan"]), []).append(r)
    processing = [sum(r["seconds"] for r in rows) for rows in per_scan.values()
                  if all(r["status"] == "ok" for r in rows) and len(rows) == len(stages) - ("capture" in stages)]
    return {
        "runs": run_stats, "stages": stages,
        "scans": len(scans), "failed_scans": len(scans) - len(ok_scans),
        "latency_median_s": float(np.median(latency)) if latency.size else None,
        "latency_p95_s": float(np.percentile(latency, 95)) if latency.size else None,
        "processing_median_s": float(sum(v["median_s"] for k, v in stages.items() if k != "capture")),
        "processing_per_scan_median_s": float(np.median(processing)) if processing else None,
        "budget_overruns": int(sum(r["overrun"] for r in stage_records if r["status"] == "ok")),
        "paper_total_s": PAPER_TOTAL_SECONDS,
    }


def plot_stage_bars(summary: dict, path: Path) -> Path:
    """Horizontal bars: median and p95 per stage, budget ticks, CPU medians, the paper's time where it has one."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(summary["stages"])
    stats = [summary["stages"][n] for n in names]
    y = np.arange(len(names))
    fig, ax = plt.subplots(figsize=(8, 0.55 * len(names) + 1.5))
    ax.barh(y - 0.2, [s["median_s"] for s in stats], 0.4, label="median", color="#3b7dd8")
    ax.barh(y + 0.2, [s["p95_s"] for s in stats], 0.4, label="p95", color="#9cc0ee")
    for i, s in enumerate(stats):
        if s["budget_s"] is not None:
            ax.plot([s["budget_s"]] * 2, [i - 0.45, i + 0.45], color="#d62728", lw=2,
                    label="budget" if i == 0 else None)
        if s["paper_s"]:
            ax.plot(s["paper_s"], i, marker="D", color="#444", ls="none",
                    label="paper (2007)" if not any(t["paper_s"] for t in stats[:i]) else None)
        if s.get("cpu_median_s"):
            ax.plot(s["cpu_median_s"], i - 0.2, marker="x", color="#111", ls="none",
                    label="CPU median" if not any(t.get("cpu_median_s") for t in stats[:i]) else None)
    ax.set_yticks(y, names)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("seconds per scan (log scale)")
    ax.set_title("Stage times against budget")
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def write_report(log_path: str | Path, out_dir: str | Path, *, runs: Iterable[str] | None = None) -> dict:
    """Write timing.json, timing.png and timing.html for the run log at `log_path` (all runs, or `runs`).

    Returns the summary.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    summary = summarize(read_log(log_path), runs=runs)
    summary["log"] = str(log_path)
    (out_dir / "timing.json").write_text(json.dumps(summary, indent=2))
    plot_stage_bars(summary, out_dir / "timing.png")
    (out_dir / "timing.html").write_text(_html(summary))
    return summary


def _html(summary: dict) -> str:
    def fmt(value, unit=" s"):
        return "&ndash;" if value is None else f"{value:.3f}{unit}"

    rows = "".join(
        f"<tr class='{'over' if not s['within_budget_on_median'] else ''}'><td>{html.escape(n)}</td><td>{s['n']}</td>"
        f"<td>{fmt(s['median_s'])}</td><td>{fmt(s['p95_s'])}</td><td>{fmt(s['budget_s'])}</td>"
        f"<td>{s['overruns']}</td><td>{fmt(s['paper_s'])}</td><td>{fmt(s.get('cpu_median_s'))}</td>"
        f"<td>{fmt(s.get('transfer_median_s'))}</td><td>{html.escape(', '.join(s.get('where', [])))}</td></tr>"
        for n, s in summary["stages"].items())
    runs = "".join(
        f"<tr><td>{html.escape(k)}</td><td>{r['mode']}</td><td>{r.get('scans', '?')}</td><td>{r.get('ok', '?')}</td>"
        f"<td>{fmt(r.get('seconds'))}</td><td>{fmt(r.get('throughput_scans_per_s'), ' scans/s')}</td>"
        f"<td>{fmt(r.get('latency_median_s'))}</td><td>{fmt(r.get('latency_p95_s'))}</td>"
        f"<td>{html.escape(str(r.get('load_average_end', '')))}</td></tr>"
        for k, r in summary["runs"].items())
    machine = next(iter(summary["runs"].values()), {}).get("machine", {})
    machine_rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>" for k, v in machine.items())
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>facescan timing report</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:60em}} table{{border-collapse:collapse;margin:1em 0}}
td,th{{border:1px solid #ccc;padding:.3em .7em;text-align:right}} td:first-child{{text-align:left}}
tr.over td{{background:#fde2e2}}</style></head><body>
<h1>facescan timing report</h1>
<p>Log: <code>{html.escape(summary.get('log', ''))}</code>. {summary['scans']} scans, {summary['failed_scans']} failed.
Latency median {fmt(summary['latency_median_s'])}, p95 {fmt(summary['latency_p95_s'])};
processing (all stages but capture) {fmt(summary['processing_median_s'])} on the median, against the paper's
about {summary['paper_total_s']:.0f} s end to end.</p>
<h2>Stages</h2><p>Seconds of each stage's function where it ran (a worker process or a thread of the
station); CPU is that worker's CPU time (all its threads), or the calling thread's for a thread stage;
transfer is the time spent moving the scan into and out of a worker process. Budgets come from the paper's
stage times for a 5 s scan (see <code>acquisition/station.py</code>).</p>
<table><tr><th>stage</th><th>n</th><th>median</th><th>p95</th><th>budget</th><th>overruns</th><th>paper</th>
<th>CPU median</th><th>transfer median</th><th>where</th></tr>{rows}</table>
<img src="timing.png" alt="stage times against budget">
<h2>Runs</h2><table><tr><th>run</th><th>mode</th><th>scans</th><th>ok</th><th>wall time</th><th>throughput</th>
<th>latency median</th><th>latency p95</th><th>load average at the end</th></tr>{runs}</table>
<h2>Machine</h2><table>{machine_rows}</table></body></html>
"""
