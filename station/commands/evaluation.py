"""The `facescan eval` command: recognition accuracy of one method and matcher on a simulated dataset.

    facescan eval --dataset DIR --method r3|rigid|s3|s2 [--matcher M] [--radius MM] [--json] [--plots DIR]

The gallery holds every subject's neutral scan; the probes are the expressive ones. `facescan sweep`
(`sweep.py`) evaluates the spherical embeddings across sphere radii.
"""

from __future__ import annotations

import math
from pathlib import Path

from facescan.errors import FacescanError
from facescan.station.commands.recognition import print_json

EVAL_METHODS = ("r3", "rigid", "s3", "s2")


def register(tree) -> None:
    """Add `eval` to the command tree."""
    p = tree.add("eval", help="recognition accuracy on a dataset (neutral gallery, expressive probes)")
    p.add_argument("--dataset", required=True, help="dataset folder with manifest.json (facescan sim dataset)")
    p.add_argument("--method", choices=EVAL_METHODS, default="r3")
    p.add_argument("--matcher", help="matcher name (default: the method's best; 'moments' is the paper's)")
    p.add_argument("--radius", type=float, help="sphere radius in mm for s3/s2 (default 100)")
    p.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    p.add_argument("--cache", help="folder for cached canonical forms (default DATASET/.forms)")
    p.add_argument("--limit-subjects", type=int)
    p.add_argument("--limit-expressions", type=int, help="first K expressions per subject")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--plots", help="folder for ROC, CMC and MDS PNGs")
    p.add_argument("--set-threshold", metavar="GALLERY", help="store the EER threshold in this gallery for verify")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_eval)


def run_eval(dataset: str | Path, *, method: str = "r3", matcher: str | None = None, radius: float | None = None,
             n_points: int = 2500, cache=None, limit_subjects=None, limit_expressions=None, processes: int = 2,
             plots=None, progress: bool = True) -> dict:
    """Evaluate one method/matcher on a dataset; returns the JSON-ready result dict."""
    from facescan.evaluation import datasets as evaluation
    from facescan.evaluation.evaluate import evaluate_forms
    from facescan.recognition.canonize import DEFAULT_RADIUS
    from facescan.recognition.matchers import default_matcher, get_matcher
    if method not in EVAL_METHODS:
        raise FacescanError(f"unknown method {method!r}; expected one of {', '.join(EVAL_METHODS)}")
    if radius is None:
        radius = DEFAULT_RADIUS.get(method, math.inf)
    if not radius > 0:
        raise FacescanError(f"the sphere radius must be > 0 mm, got {radius}")
    manifest = evaluation.load_dataset_manifest(dataset)
    scans = evaluation.select_scans(manifest, max_subjects=limit_subjects, max_expressions=limit_expressions)
    forms, failures = evaluation.canonize_dataset(dataset, scans, method=method, radius=radius, n_points=n_points,
                                                  cache_dir=cache, processes=processes, progress=progress)
    m = get_matcher(matcher or default_matcher(method))
    summary, _ = evaluate_forms(forms, scans, m, plots_dir=plots, title=f"{method}-{m.name}")
    result = dict(method=method, matcher=m.name, radius=None if math.isinf(radius) else radius,
                  dataset=str(dataset), expression_model=manifest.get("expression_model", "unknown"),
                  albedo=manifest.get("albedo"), n_points=n_points, canonization_failures=failures)
    result.update(summary)
    return result


def cmd_eval(args) -> int:
    from facescan.station.commands.outputs import check_output_dir
    for option, folder in (("--plots", args.plots), ("--cache", args.cache)):
        if folder:
            check_output_dir(folder, option)
    if args.processes < 1:
        raise FacescanError(f"--processes must be at least 1, got {args.processes}")
    result = run_eval(args.dataset, method=args.method, matcher=args.matcher, radius=args.radius, n_points=args.points,
                      cache=args.cache, limit_subjects=args.limit_subjects, limit_expressions=args.limit_expressions,
                      processes=args.processes, plots=args.plots)
    if args.set_threshold:
        from facescan.recognition.gallery import Gallery
        with Gallery.open(args.set_threshold) as gallery:
            gallery.set_threshold(result["matcher"], result["eer_threshold"])
    if args.json:
        print_json(result)
    else:
        print(format_result(result))
    return 0


def format_result(result: dict) -> str:
    """A short human-readable table of one evaluation."""
    pct = lambda v: "  n/a" if v is None else f"{v * 100:5.2f} %"  # noqa: E731
    lines = [f"{result['method']} / {result['matcher']}: {result['n_subjects']} subjects, {result['n_probes']} probes "
             f"({result['expression_model']})",
             f"  rank-1 error {pct(result['rank1_error'])}   EER {pct(result['eer'])} "
             f"(per-probe normalized {pct(result.get('eer_probe_normalized'))})   "
             f"twin errors {result['twin_errors']}   {result['seconds_per_face']:.2f} s/face",
             f"  open mouth {pct(result['rank1_error_open'])}   closed mouth {pct(result['rank1_error_closed'])}"]
    for strength, block in result["by_strength"].items():
        lines.append(f"  {strength:<9} n={block['n_probes']:<4} rank-1 error {pct(block['rank1_error'])}  EER {pct(block['eer'])}")
    if result.get("canonization_failures"):
        lines.append(f"  {len(result['canonization_failures'])} scans failed to canonize (probes counted as errors)")
    return "\n".join(lines)
