"""The `facescan demo` command: the whole scanner loop of `facescan.station.demo` on embedded defaults."""

from __future__ import annotations

import json
import sys
import tempfile


def register(tree) -> None:
    """Add `demo` to the command tree."""
    p = tree.add("demo", help="the whole scanner loop on embedded defaults: emulated firmware on a pty, simulated "
                 "camera, enroll neutral scans, identify expressive ones, timing report")
    p.add_argument("--out", help="working folder (default: a temporary one, removed afterwards)")
    p.add_argument("--force", action="store_true",
                   help="replace the gallery and run log of an earlier demo in --out (otherwise refused)")
    p.add_argument("--subjects", type=int, default=3, help="simulated subjects to enroll (default 3)")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout (scans, correct, budget_overruns, median_processing_s, "
                        "report); the progress and the table go to stderr")
    p.set_defaults(func=_demo)


def _demo(args) -> int:
    from facescan.station.commands.outputs import check_output_dir
    from facescan.station.demo import check_demo_folder, demo_subjects, run_demo

    subjects = demo_subjects(args.subjects)
    if args.out:
        check_output_dir(args.out, "--out")
        check_demo_folder(args.out, force=args.force)
    # With --json, stdout carries only the JSON summary.
    echo = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if args.json else print
    if args.out:
        result = run_demo(args.out, subjects=subjects, echo=echo, force=args.force)
    else:
        with tempfile.TemporaryDirectory(prefix="facescan-demo-") as tmp:
            result = run_demo(tmp, subjects=subjects, echo=echo)
        echo("(those files were in a temporary folder, now removed: pass --out DIR to keep the gallery, "
             "the run log and the timing report)")
    if args.json:
        print(json.dumps(result, indent=2, default=str))
    return 0
