"""The `facescan report` commands: reports from run logs (`report timing`)."""

from __future__ import annotations


def register(tree) -> None:
    """Add `report timing` to the command tree."""
    timing = tree.add("timing", group="report", help="per-stage timing report (JSON, PNG, HTML) from a run log")
    timing.add_argument("log", help="RUN.jsonl written by 'facescan stream --log'")
    timing.add_argument("--out", required=True, help="folder for timing.json, timing.png, timing.html")
    timing.set_defaults(func=_timing)


def _timing(args) -> int:
    from facescan.station.commands.outputs import check_output_dir
    from facescan.station.timing_report import write_report

    check_output_dir(args.out, "--out")
    summary = write_report(args.log, args.out)
    width = max(len(name) for name in summary["stages"])
    print(f"{'stage':<{width}}  {'median':>8}  {'p95':>8}  {'budget':>8}  {'paper':>8}  overruns")
    for name, s in summary["stages"].items():
        paper = f"{s['paper_s']:.3f}" if s["paper_s"] else "-"
        budget = f"{s['budget_s']:.3f}" if s["budget_s"] is not None else "-"
        print(f"{name:<{width}}  {s['median_s']:8.3f}  {s['p95_s']:8.3f}  {budget:>8}  {paper:>8}  {s['overruns']}")
    print(f"report: {args.out}/timing.html")
    return 0
