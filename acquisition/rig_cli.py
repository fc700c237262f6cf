"""Subcommands for the scanner hardware and its run logs: `facescan rig probe`, `facescan report timing`."""

from __future__ import annotations

import json


def register(tree):
    probe = tree.add("probe", group="rig", help="handshake with a rig controller and print its status")
    probe.add_argument("--port", required=True, help="serial device, e.g. /dev/ttyACM0 or a pty from 'facescan sim firmware'")
    probe.add_argument("--timeout", type=float, default=1.0, help="seconds to wait per reply (default 1.0)")
    probe.add_argument("--retries", type=int, default=3, help="resends per command (default 3)")
    probe.add_argument("--json", action="store_true", help="print JSON instead of text")
    probe.set_defaults(func=_probe)

    timing = tree.add("timing", group="report", help="per-stage timing report (JSON, PNG, HTML) from a run log")
    timing.add_argument("log", help="RUN.jsonl written by 'facescan stream --log'")
    timing.add_argument("--out", required=True, help="folder for timing.json, timing.png, timing.html")
    timing.set_defaults(func=_timing)


def _probe(args) -> int:
    from acquisition.serial_rig import probe

    info = probe(args.port, reply_timeout=args.timeout, retries=args.retries)
    if args.json:
        print(json.dumps(info, indent=2))
    else:
        print(f"rig on {args.port}: firmware {info['firmware']!r}, protocol {info['protocol_version']}, "
              f"projector {info['projector_width']}x{info['projector_height']}")
        print(f"state {info['state']}, pattern shown {info['shown_pattern']}, frames exposed {info['frame_counter']}, "
              f"retries {info['stats']['retries']}, garbage bytes {info['stats']['garbage_bytes']}")
    return 0


def _timing(args) -> int:
    from acquisition.timing_report import write_report

    summary = write_report(args.log, args.out)
    width = max(len(name) for name in summary["stages"])
    print(f"{'stage':<{width}}  {'median':>8}  {'p95':>8}  {'budget':>8}  {'paper':>8}  overruns")
    for name, s in summary["stages"].items():
        paper = f"{s['paper_s']:.3f}" if s["paper_s"] else "-"
        budget = f"{s['budget_s']:.3f}" if s["budget_s"] is not None else "-"
        print(f"{name:<{width}}  {s['median_s']:8.3f}  {s['p95_s']:8.3f}  {budget:>8}  {paper:>8}  {s['overruns']}")
    print(f"report: {args.out}/timing.html")
    return 0
