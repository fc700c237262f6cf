"""The recognition commands: canonize, enroll, identify, verify, eval and demo.

    facescan canonize SCAN.ply --out FORM.npz [--space r3|s3|s2|rigid] [--radius MM]
    facescan enroll   --gallery FILE --name NAME SCAN.ply|FORM.npz [--matcher M ...] [--replace]
    facescan identify --gallery FILE SCAN.ply|FORM.npz [--matcher M] [--top K] [--json]
    facescan verify   --gallery FILE --name NAME SCAN.ply|FORM.npz [--threshold T] [--json]
    facescan eval     --dataset DIR --method r3|rigid|s3|s2 [--matcher M] [--radius MM] [--json] [--plots DIR]
    facescan demo     [--out DIR]

Every handler returns an exit code; bad input raises `FacescanError` (printed as one line).
"""

from __future__ import annotations

import json
import math
import sys
import tempfile
from pathlib import Path

from facescan.errors import FacescanError

EVAL_METHODS = ("r3", "rigid", "s3", "s2")


def register(tree) -> None:
    """Add the recognition subcommands to the `facescan` command tree."""
    p = tree.add("canonize", help="canonical form of one face scan (PLY) -> FORM.npz")
    p.add_argument("scan", help="face scan, PLY in mm")
    p.add_argument("--out", required=True, help="output canonical form (.npz)")
    _add_form_options(p)
    p.add_argument("--json", action="store_true", help="print the form's summary as JSON")
    p.set_defaults(func=cmd_canonize)

    p = tree.add("enroll", help="add a person to a gallery (SQLite file)")
    p.add_argument("input", help="face scan (PLY) or canonical form (.npz)")
    p.add_argument("--gallery", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--matcher", action="append", help="matcher(s) to store signatures for (default: the method's best)")
    p.add_argument("--replace", action="store_true", help="replace a person already enrolled under NAME")
    _add_form_options(p)
    p.set_defaults(func=cmd_enroll)

    p = tree.add("identify", help="1:N: rank the gallery's people by similarity to a scan")
    p.add_argument("input", help="face scan (PLY) or canonical form (.npz)")
    p.add_argument("--gallery", required=True)
    p.add_argument("--matcher", help="matcher to compare with (default: the method's best)")
    p.add_argument("--top", type=int, default=5)
    p.add_argument("--json", action="store_true")
    _add_form_options(p)
    p.set_defaults(func=cmd_identify)

    p = tree.add("verify", help="1:1: accept or reject a claimed identity")
    p.add_argument("input", help="face scan (PLY) or canonical form (.npz)")
    p.add_argument("--gallery", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--matcher")
    p.add_argument("--threshold", type=float, help="accept when dissimilarity <= T (default: stored in the gallery)")
    p.add_argument("--json", action="store_true")
    _add_form_options(p)
    p.set_defaults(func=cmd_verify)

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

    p = tree.add("demo", help="the whole scanner loop on embedded defaults: emulated firmware on a pty, simulated "
                 "camera, enroll neutral scans, identify expressive ones, timing report")
    p.add_argument("--out", help="working folder (default: a temporary one, removed afterwards)")
    p.add_argument("--subjects", type=int, default=3, help="simulated subjects to enroll (default 3)")
    p.add_argument("--virtual", action="store_true",
                   help="skip the coded-light rig: scans from the fast virtual range scanner instead")
    p.add_argument("--json", action="store_true",
                   help="print a JSON summary on stdout (scans, correct, budget_overruns, median_processing_s, "
                        "report); the progress and the table go to stderr")
    p.set_defaults(func=cmd_demo)


def _add_form_options(p) -> None:
    p.add_argument("--space", "--method", dest="space", choices=("r3", "s3", "s2", "rigid"), default="r3",
                   help="embedding space of the canonical form (rigid: the crop itself)")
    p.add_argument("--radius", type=float, help="sphere radius, mm (s3/s2; default 100)")
    p.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    p.add_argument("--iterations", type=int, help="embedding iterations (default: SMACOF 40, spheres to convergence)")


# ----------------------------------------------------------------------------- helpers
def load_form(path: str | Path, *, space: str = "r3", radius: float | None = None, n_points: int = 2500,
              iterations: int | None = None):
    """A CanonicalForm from a .npz form file or by canonizing a .ply scan."""
    from facescan.recognition.canonical import CanonicalForm
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no file at {path}")
    if path.suffix.lower() == ".npz":
        return CanonicalForm.load(path)
    if path.suffix.lower() != ".ply":
        raise FacescanError(f"{path}: expected a face scan (.ply) or a canonical form (.npz)")
    from facescan.geometry.surface import read_ply
    from facescan.recognition.canonize import canonize
    return canonize(read_ply(path), space=space, radius=radius, n_points=n_points, iterations=iterations)


def _form_method(form) -> str:
    return form.meta.get("method", form.space)


def _matcher(name: str | None, form):
    from facescan.recognition.matchers import default_matcher, get_matcher
    return get_matcher(name or default_matcher(_form_method(form)))


def _matrix_of(matcher):
    """The matcher's batch scoring, (probes, gallery) -> (P, G)."""
    from facescan.recognition.matchers import dissimilarity_matrix
    return lambda probes, gallery: dissimilarity_matrix(matcher, probes, gallery)


def _form_args(args) -> dict:
    return dict(space=args.space, radius=args.radius, n_points=args.points, iterations=args.iterations)


def _print_json(payload) -> None:
    json.dump(payload, sys.stdout, indent=2, default=_json_default)
    print()


def _json_default(value):
    import numpy as np
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


def _form_summary(form) -> dict:
    return dict(space=form.space, radius=None if math.isinf(form.radius) else form.radius, n_points=form.n_points,
                stress=form.stress, iterations=form.iterations, converged=form.meta.get("converged"),
                mouth_open=form.meta.get("mouth_open"), timings=form.meta.get("timings", {}))


# ----------------------------------------------------------------------------- handlers
def cmd_canonize(args) -> int:
    form = load_form(args.scan, **_form_args(args))
    out = form.save(args.out)
    summary = dict(_form_summary(form), out=str(out))
    if args.json:
        _print_json(summary)
    else:
        timings = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in summary["timings"].items())
        print(f"{out}: {form.n_points} points in {form.space}, stress {form.stress:.4g}; {timings}")
    return 0


def cmd_enroll(args) -> int:
    from facescan.recognition.gallery import Gallery
    form = load_form(args.input, **_form_args(args))
    names = args.matcher or [None]
    matchers = [_matcher(name, form) for name in names]
    signatures = [m.signature(form) for m in matchers]
    meta = dict(_form_summary(form), source=str(args.input), method=_form_method(form))
    with Gallery.open(args.gallery, create=True) as gallery:
        gallery.enroll(args.name, signatures, form_meta=meta, replace=args.replace)
        total = len(gallery)
    print(f"enrolled {args.name!r} in {args.gallery} ({', '.join(m.name for m in matchers)}); {total} people enrolled")
    return 0


def cmd_identify(args) -> int:
    from facescan.recognition.gallery import Gallery
    with Gallery.open(args.gallery) as gallery:  # open first: a bad gallery fails before the slow part
        form = load_form(args.input, **_form_args(args))
        matcher = _matcher(args.matcher, form)
        ranked = gallery.identify(matcher.signature(form), matrix=_matrix_of(matcher), top=args.top)
    if args.json:
        _print_json(dict(matcher=matcher.name, matches=[dict(rank=i + 1, name=m.name, score=m.score)
                                                        for i, m in enumerate(ranked)]))
    else:
        print(f"{'rank':>4}  {'name':<24} {'dissimilarity':>13}   ({matcher.name})")
        for i, match in enumerate(ranked):
            print(f"{i + 1:>4}  {match.name:<24} {match.score:>13.5g}")
    return 0


def cmd_verify(args) -> int:
    from facescan.recognition.gallery import Gallery
    with Gallery.open(args.gallery) as gallery:
        if args.name not in gallery:
            raise FacescanError(f"{args.name!r} is not enrolled in {args.gallery}")
        form = load_form(args.input, **_form_args(args))
        matcher = _matcher(args.matcher, form)
        # a cohort-normalized matcher (fusion-rigid) scores the probe against the whole gallery
        cohort = getattr(matcher, "cohort_normalized", False)
        result = gallery.verify(args.name, matcher.signature(form), threshold=args.threshold,
                                dissimilarity=None if cohort else matcher.dissimilarity,
                                matrix=_matrix_of(matcher) if cohort else None)
    if args.json:
        _print_json(dict(name=result.name, matcher=matcher.name, score=result.score, threshold=result.threshold,
                         accepted=result.accepted))
    else:
        verdict = "ACCEPT" if result.accepted else "REJECT"
        print(f"{verdict} {result.name}: dissimilarity {result.score:.5g} vs threshold {result.threshold:.5g} ({matcher.name})")
    return 0 if result.accepted else 1


def run_eval(dataset: str | Path, *, method: str = "r3", matcher: str | None = None, radius: float | None = None,
             n_points: int = 2500, cache=None, limit_subjects=None, limit_expressions=None, processes: int = 2,
             plots=None, progress: bool = True) -> dict:
    """Evaluate one method/matcher on a dataset; returns the JSON-ready result dict."""
    from facescan.evaluation import metrics as evaluation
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
    summary, _ = evaluation.evaluate_forms(forms, scans, m, plots_dir=plots, title=f"{method}-{m.name}")
    result = dict(method=method, matcher=m.name, radius=None if math.isinf(radius) else radius,
                  dataset=str(dataset), expression_model=manifest.get("expression_model", "unknown"),
                  albedo=manifest.get("albedo"), n_points=n_points, canonization_failures=failures)
    result.update(summary)
    return result


def cmd_eval(args) -> int:
    result = run_eval(args.dataset, method=args.method, matcher=args.matcher, radius=args.radius, n_points=args.points,
                      cache=args.cache, limit_subjects=args.limit_subjects, limit_expressions=args.limit_expressions,
                      processes=args.processes, plots=args.plots)
    if args.set_threshold:
        from facescan.recognition.gallery import Gallery
        with Gallery.open(args.set_threshold) as gallery:
            gallery.set_threshold(result["matcher"], result["eer_threshold"])
    if args.json:
        _print_json(result)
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


# ----------------------------------------------------------------------------- demo
DEMO_EXPRESSIONS = 3  # the first three of the standard set: a mild smile, a frown, a slightly open jaw


def build_demo_dataset(out_dir: str | Path, *, n_subjects: int = 3, n_expressions: int = DEMO_EXPRESSIONS,
                       seed: int = 7) -> Path:
    """A tiny virtual-scanner dataset (neutral + `n_expressions` per subject), via `facescan.sim.dataset`."""
    from facescan.sim.dataset import generate_dataset
    generate_dataset(out_dir, subjects=n_subjects, twins=0, expressions=n_expressions, seed=seed, force=True)
    return Path(out_dir)


def run_demo(out_dir: str | Path, *, n_subjects: int = 3, method: str = "r3", matcher: str | None = None,
             echo=print) -> dict:
    """Simulate subjects, enroll each neutral scan into a gallery, identify every expressive scan.

    Returns {'gallery': path, 'rows': [{file, subject, expression, identified, correct, score}], 'rank1_error'}.
    """
    from facescan.recognition.gallery import Gallery
    out_dir = Path(out_dir)
    dataset = build_demo_dataset(out_dir / "dataset", n_subjects=n_subjects)
    echo(f"simulated {n_subjects} subjects x {1 + DEMO_EXPRESSIONS} scans in {dataset}")
    from facescan.evaluation import metrics as evaluation
    manifest = evaluation.load_dataset_manifest(dataset)
    forms, failures = evaluation.canonize_dataset(dataset, manifest["scans"], method=method, radius=math.inf,
                                                  cache_dir=out_dir / "forms", processes=2, progress=True)
    gallery_path = out_dir / "gallery.sqlite"
    gallery_path.unlink(missing_ok=True)
    rows = []
    with Gallery.open(gallery_path, create=True) as gallery:
        for scan, form in zip(manifest["scans"], forms):
            if scan["expression"] == "neutral" and form is not None:
                m = _matcher(matcher, form)
                gallery.enroll(f"subject{scan['subject']}", [m.signature(form)], form_meta=_form_summary(form))
        for scan, form in zip(manifest["scans"], forms):
            if scan["expression"] == "neutral":
                continue
            row = dict(file=scan["file"], subject=f"subject{scan['subject']}", expression=scan["expression"])
            if form is None:
                row.update(identified="(canonization failed)", correct=False, score=float("nan"))
            else:
                m = _matcher(matcher, form)
                best = gallery.identify(m.signature(form), matrix=_matrix_of(m), top=1)[0]
                row.update(identified=best.name, correct=best.name == row["subject"], score=best.score)
            rows.append(row)
    echo(f"\n{'probe':<16} {'expression':<16} {'identified as':<14} {'score':>10}")
    for row in rows:
        mark = "ok" if row["correct"] else "WRONG"
        echo(f"{row['file']:<16} {row['expression']:<16} {row['identified']:<14} {row['score']:>10.4g}  {mark}")
    error = sum(not r["correct"] for r in rows) / max(len(rows), 1)
    echo(f"\nrank-1 error {error * 100:.1f} % on {len(rows)} probes; gallery {gallery_path}")
    for failure in failures:
        echo(f"failed: {failure['file']}: {failure['error']}")
    return dict(gallery=str(gallery_path), rows=rows, rank1_error=error, failures=failures)


def cmd_demo(args) -> int:
    as_json = getattr(args, "json", False)
    echo = (lambda *a, **k: print(*a, file=sys.stderr, **k)) if as_json else print
    if args.virtual:
        demo = lambda out: run_demo(out, n_subjects=args.subjects, echo=echo)  # noqa: E731
    else:
        from facescan.station.demo import SUBJECTS, run_demo as run_scanner_demo
        seeds = (SUBJECTS + tuple(range(40, 40 + max(args.subjects - len(SUBJECTS), 0))))[: args.subjects]
        demo = lambda out: run_scanner_demo(out, subjects=seeds, echo=echo)  # noqa: E731
    if args.out:
        result = demo(args.out)
    else:
        with tempfile.TemporaryDirectory(prefix="facescan-demo-") as tmp:
            result = demo(tmp)
        echo("(those files were in a temporary folder, now removed: pass --out DIR to keep the gallery, "
             "the run log and the timing report)")
    if as_json:
        print(json.dumps(result, indent=2, default=str))
    return 0
