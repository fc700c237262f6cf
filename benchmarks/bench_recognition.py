"""Benchmark: recognition systems side by side on a dataset (default db30: 30 subjects, 3 twin pairs, 26 expressions).

Systems (neutral gallery, every expressive scan a probe; one canonization per scan, cached; geometry only:
no texture is used by any of them, so there is no texture-free/texture split to report):
  rigid            ICP between the cropped surfaces (the paper's baseline)            matcher 'rigid-icp'
  rigid-core       the same ICP on the 55 mm geodesic disc around the nose tip       'rigid-core' (beyond the paper)
  rigid-upper      the same ICP on the 45 mm geodesic disc around the sellion        'rigid-upper' (beyond the paper)
  r3-moments       R^3 canonical forms, the paper's point moments (eq. 5-6)           'moments'
  r3-moments-disc  the paper's moments of the re-embedded geodesic disc               'disc-moments'
  r3-aligned       ICP between whole-crop canonical forms in the embedding space     'aligned'
  r3-best          ICP between canonical forms of the re-embedded geodesic disc      'disc' (default_matcher('r3'))
  r3-upper         the same for the sellion disc                                     'disc-upper'
  fusion-upper, fusion-all  rigid-upper + r3-upper; rigid-upper + rigid-core + r3-best + r3-upper
  fusion, fusion-core  score fusion of rigid (resp. rigid-core) with r3-best, z-normalization and weights
                   learned by subject-disjoint 3-fold cross-validation (evaluation.cross_validated_fusion)
Each with rank-1 error, EER, splits by strength and open/closed mouth, twin errors.

Usage: python benchmarks/bench_recognition.py [--dataset DIR] [--plots DIR] [--cache DIR] [--points N]
       [--limit-subjects N] [--limit-expressions K | --expressions e01,e05,...] [--systems rigid,...] > recognition.json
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


SYSTEM_MATCHERS = {"rigid": "rigid-icp", "rigid-core": "rigid-core", "r3-moments": "moments",
                   "rigid-upper": "rigid-upper", "r3-moments-disc": "disc-moments", "r3-aligned": "aligned",
                   "r3-best": default_matcher("r3"), "r3-upper": "disc-upper"}
FUSIONS = {"fusion": ("rigid", "r3-best"), "fusion-core": ("rigid-core", "r3-best"),
           "fusion-upper": ("rigid-upper", "r3-upper"), "fusion-all": ("rigid-upper", "rigid-core", "r3-best", "r3-upper")}


def pick_scans(manifest: dict, args) -> list[dict]:
    """The scans to run: first subjects / first expressions, or a named list of expression ids (e01,...)."""
    scans = evaluation.select_scans(manifest, max_subjects=args.limit_subjects,
                                    max_expressions=None if args.expressions else args.limit_expressions)
    if args.expressions:
        wanted = {f"e{int(e.strip().lstrip('e')):02d}" for e in args.expressions.split(",")} | {"e00"}
        scans = [s for s in scans if Path(s["file"]).stem.split("_")[-1] in wanted or s.get("expression") == "neutral"]
    return scans


def fused_system(parts: tuple, extras: dict, results: dict, scans: list[dict], forms: list) -> tuple[dict, dict]:
    """Cross-validated score fusion of two systems' score matrices, summarized like a system."""
    labels = [evaluation.ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i, f in enumerate(forms) if f is not None]
    gallery = [labels[i] for i in ok if labels[i].expression == "neutral"]
    probes = [labels[i] for i in ok if labels[i].expression != "neutral"]
    fused, per_fold = evaluation.cross_validated_fusion([extras[s]["scores"] for s in parts], probes, gallery)
    summary = evaluation.summarize(fused, probes, gallery)
    failed = results[parts[0]]["failed_probes"]
    if failed:  # as in evaluate_forms: a probe that could not be canonized is a rank-1 error
        n = summary["n_probes"] + len(failed)
        summary["rank1_error"] = (summary["rank1_error"] * summary["n_probes"] + len(failed)) / n
        summary["n_probes"] = n
    summary.update(failed_probes=failed, training="subject-disjoint 3-fold cross-validation (weights and z-norm)",
                   folds=per_fold, seconds_per_face=sum(results[s]["seconds_per_face"] for s in parts))
    p = np.array([l.subject for l in probes])
    g = np.array([l.subject for l in gallery])
    extra = dict(zip(("genuine", "impostor"), evaluation.genuine_impostor(fused, p, g)), cmc=np.array(summary["cmc"]),
                 scores=fused)
    return dict(method="fusion", matcher="+".join(results[s]["matcher"] for s in parts), **summary), extra


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="/work/out/datasets/db30")
    parser.add_argument("--plots", default="/work/out/H12/recognition_plots")
    parser.add_argument("--cache", help="canonical-form cache (default DATASET/.forms)")
    parser.add_argument("--limit-subjects", type=int)
    parser.add_argument("--limit-expressions", type=int)
    parser.add_argument("--expressions", help="comma-separated expression ids to probe with (e.g. 1,5,6); neutral always")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    parser.add_argument("--mds-max-scans", type=int, default=60, help="all-vs-all size for the MDS picture")
    parser.add_argument("--systems", default="rigid,rigid-core,rigid-upper,r3-moments,r3-moments-disc,r3-aligned,r3-best,"
                                              "r3-upper,fusion,fusion-core,fusion-upper,fusion-all")
    parser.add_argument("--scores", help="also save every system's (P, G) score matrix to this .npz")
    parser.add_argument("--plot-systems", default="rigid,r3-moments,r3-best",
                        help="systems that also get their own ROC/CMC/MDS plots (MDS of ICP matchers is costly)")
    args = parser.parse_args()
    manifest = evaluation.load_dataset_manifest(args.dataset)
    scans = pick_scans(manifest, args)
    start = time.perf_counter()
    forms, failures = evaluation.canonize_dataset(args.dataset, scans, method="r3", radius=math.inf,
                                                  n_points=args.points, cache_dir=args.cache, processes=args.processes)
    canonize_wall = time.perf_counter() - start
    wanted = args.systems.split(",")
    own_plots = set(args.plot_systems.split(","))
    results, extras = {}, {}
    for system in wanted:
        if system in FUSIONS:
            continue
        matcher = get_matcher(SYSTEM_MATCHERS[system])
        start = time.perf_counter()
        summary, extra = evaluation.evaluate_forms(forms, scans, matcher, title=system,
                                                  plots_dir=args.plots if system in own_plots else None,
                                                  mds_max_scans=args.mds_max_scans, processes=args.processes)
        summary["matching_wall_s"] = time.perf_counter() - start
        results[system] = dict(method="rigid" if system.startswith("rigid") else "r3", matcher=matcher.name, **summary)
        extras[system] = extra
        print(f"{system}: rank-1 {summary['rank1_error'] * 100:.2f} %, EER {summary['eer'] * 100:.2f} %, "
              f"twins {summary['twin_errors']} ({summary['matching_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    for system in wanted:
        if system in FUSIONS and all(p in extras for p in FUSIONS[system]):
            results[system], extras[system] = fused_system(FUSIONS[system], extras, results, scans, forms)
    if args.scores:
        np.savez_compressed(args.scores, **{s.replace("-", "_"): e["scores"] for s, e in extras.items()})
    plots = Path(args.plots)
    evaluation.plot_roc({s: (e["genuine"], e["impostor"]) for s, e in extras.items()}, plots / "roc_all.png",
                        title=f"ROC, {Path(args.dataset).name}")
    evaluation.plot_cmc({s: e["cmc"] for s, e in extras.items()}, plots / "cmc_all.png", title=f"CMC, {Path(args.dataset).name}")
    strengths = ["mild", "moderate", "strong", "extreme"]
    header = (f"{'system':<16} {'matcher':<26} {'rank-1':>7} {'EER':>7} {'open':>7} {'closed':>7} "
              + " ".join(f"{s[:6]:>7}" for s in strengths) + f" {'twins':>5}")
    print(header, file=sys.stderr)
    f = lambda v: "    n/a" if v is None else f"{v * 100:6.2f}%"  # noqa: E731
    for system, r in results.items():
        by = r.get("by_strength", {})
        print(f"{system:<16} {r['matcher'][:26]:<26} {f(r['rank1_error'])} {f(r['eer'])} {f(r['rank1_error_open'])} "
              f"{f(r['rank1_error_closed'])} " + " ".join(f(by.get(s, {}).get("rank1_error")) for s in strengths)
              + f" {r['twin_errors']:>5}", file=sys.stderr)
    best = min((s for s in results), key=lambda s: (results[s]["rank1_error"], results[s]["eer"]))
    for r in results.values():
        r["errors"] = r["errors"][:50]
    out = dict(dataset=args.dataset, expression_model=manifest.get("expression_model"), albedo=manifest.get("albedo"),
               texture_used=False, n_scans=len(scans), n_points=args.points,
               expressions=sorted({s.get("expression") for s in scans}), canonization_failures=failures,
               canonize_wall_s=canonize_wall, best_system=best,
               targets=dict(best_rank1_error=0.02, best_eer=0.03,
                            met=bool(results[best]["rank1_error"] <= 0.02 and results[best]["eer"] <= 0.03)),
               paper=dict(s3_rank1_error=0.0548, s3_eer=0.0709), systems=results, plots=str(plots))
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
