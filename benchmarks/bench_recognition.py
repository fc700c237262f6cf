"""Benchmark: recognition systems side by side on a dataset (default db30: 30 subjects, 3 twin pairs, 26 expressions).

Systems (neutral gallery, every expressive scan a probe; one canonization per scan, cached):
  rigid          ICP between the cropped surfaces (the paper's baseline)
  r3-moments     R^3 canonical forms, the paper's point moments (eq. 5-6)
  r3-best        R^3 canonical forms, the best R^3 matcher (recognition.matchers.default_matcher('r3'))
  fusion         score-level fusion of the above (each probe's row scaled by its median, then summed;
                 unsupervised, no labels used)
Each with rank-1 error, EER, splits by strength and open/closed mouth, twin errors.

Usage: python benchmarks/bench_recognition.py [--dataset DIR] [--plots DIR] [--cache DIR]
       [--limit-subjects N] [--limit-expressions K] [--systems rigid,r3-moments,...] > recognition.json
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recognition import evaluation  # noqa: E402
from recognition.matchers import default_matcher, get_matcher  # noqa: E402


def row_normalized(scores: np.ndarray) -> np.ndarray:
    """Each probe's scores divided by that probe's median score: puts matchers on one scale without labels."""
    return scores / np.maximum(np.median(scores, axis=1, keepdims=True), 1e-12)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="/work/out/datasets/db30")
    parser.add_argument("--plots", default="/work/out/H5/recognition_plots")
    parser.add_argument("--cache", help="canonical-form cache (default DATASET/.forms)")
    parser.add_argument("--limit-subjects", type=int)
    parser.add_argument("--limit-expressions", type=int)
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    parser.add_argument("--mds-max-scans", type=int, default=120, help="all-vs-all size for the MDS picture")
    parser.add_argument("--systems", default="rigid,r3-moments,r3-best,fusion")
    parser.add_argument("--fuse", default="rigid,r3-best", help="systems whose scores the fusion sums")
    args = parser.parse_args()
    manifest = evaluation.load_dataset_manifest(args.dataset)
    scans = evaluation.select_scans(manifest, max_subjects=args.limit_subjects, max_expressions=args.limit_expressions)
    start = time.perf_counter()
    forms, failures = evaluation.canonize_dataset(args.dataset, scans, method="r3", radius=math.inf,
                                                  n_points=args.points, cache_dir=args.cache, processes=args.processes)
    canonize_wall = time.perf_counter() - start
    matcher_of = {"rigid": default_matcher("rigid"), "r3-moments": "moments", "r3-best": default_matcher("r3")}
    wanted = args.systems.split(",")
    results, extras = {}, {}
    for system in wanted:
        if system == "fusion":
            continue
        matcher = get_matcher(matcher_of[system])
        start = time.perf_counter()
        summary, extra = evaluation.evaluate_forms(forms, scans, matcher, plots_dir=args.plots, title=system,
                                                  mds_max_scans=args.mds_max_scans, processes=args.processes)
        summary["matching_wall_s"] = time.perf_counter() - start
        results[system] = dict(method="rigid" if system == "rigid" else "r3", matcher=matcher.name, **summary)
        extras[system] = extra
        print(f"{system}: rank-1 {summary['rank1_error'] * 100:.2f} %, EER {summary['eer'] * 100:.2f} %, "
              f"twins {summary['twin_errors']}", file=sys.stderr)
    if "fusion" in wanted:
        parts = [s for s in args.fuse.split(",") if s in extras]
        fused = sum(row_normalized(extras[s]["scores"]) for s in parts)
        labels = [evaluation.ScanLabel.from_manifest(s) for s in scans]
        ok = [i for i, f in enumerate(forms) if f is not None]
        gallery = [labels[i] for i in ok if labels[i].expression == "neutral"]
        probes = [labels[i] for i in ok if labels[i].expression != "neutral"]
        summary = evaluation.summarize(fused, probes, gallery)
        failed = results[parts[0]]["failed_probes"]
        if failed:  # as in evaluate_forms: a probe that could not be canonized is a rank-1 error
            n = summary["n_probes"] + len(failed)
            summary["rank1_error"] = (summary["rank1_error"] * summary["n_probes"] + len(failed)) / n
            summary["n_probes"] = n
        summary["failed_probes"] = failed
        summary["seconds_per_face"] = max(results[s]["seconds_per_face"] for s in parts)
        results["fusion"] = dict(method="fusion", matcher="+".join(results[s]["matcher"] for s in parts), **summary)
        p = np.array([l.subject for l in probes])
        g = np.array([l.subject for l in gallery])
        extras["fusion"] = dict(zip(("genuine", "impostor"), evaluation.genuine_impostor(fused, p, g)),
                                cmc=np.array(summary["cmc"]))
    plots = Path(args.plots)
    evaluation.plot_roc({s: (e["genuine"], e["impostor"]) for s, e in extras.items()}, plots / "roc_all.png",
                        title=f"ROC, {Path(args.dataset).name}")
    evaluation.plot_cmc({s: e["cmc"] for s, e in extras.items()}, plots / "cmc_all.png", title=f"CMC, {Path(args.dataset).name}")
    header = f"{'system':<11} {'matcher':<22} {'rank-1':>7} {'EER':>7} {'open':>7} {'closed':>7} {'twins':>5}"
    print(header, file=sys.stderr)
    for system, r in results.items():
        f = lambda v: "  n/a" if v is None else f"{v * 100:6.2f}%"  # noqa: E731
        print(f"{system:<11} {r['matcher']:<22} {f(r['rank1_error'])} {f(r['eer'])} {f(r['rank1_error_open'])} "
              f"{f(r['rank1_error_closed'])} {r['twin_errors']:>5}", file=sys.stderr)
    for r in results.values():
        r["errors"] = r["errors"][:50]
    out = dict(dataset=args.dataset, expression_model=manifest.get("expression_model"), albedo=manifest.get("albedo"),
               n_scans=len(scans), n_points=args.points, canonization_failures=failures, canonize_wall_s=canonize_wall,
               targets=dict(best_rank1_error=0.02, best_eer=0.03),
               paper=dict(s3_rank1_error=0.0548, s3_eer=0.0709), systems=results, plots=str(plots))
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
