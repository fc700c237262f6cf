"""Benchmark: recognition systems side by side on a simulated dataset (neutral gallery, expressive probes).

Make a dataset first (30 subjects incl. 3 twin pairs, 26 expressions + neutral, virtual scanner):
    facescan sim dataset --subjects 30 --twins 3 --expressions 26 --seed 1 --out DATASET

Systems (one canonization per scan, cached; geometry only: no texture is used by any of them):
  rigid            ICP between the cropped surfaces (the paper's baseline)                 'rigid-icp'
  rigid-lts        the same ICP fitted and scored on the best-matching half of the crop    'rigid-lts'
  rigid-core       the same ICP on the 55 mm geodesic disc around the nose tip             'rigid-core'
  rigid-upper      the same ICP on the 45 mm geodesic disc around the sellion              'rigid-upper'
  r3-moments       R^3 canonical forms, the paper's point moments (eq. 5-6)                'moments'
  r3-moments-mesh  the paper's triangle-area-weighted moments (eq. 7)                      'moments-mesh'
  r3-moments-disc  the paper's moments of the re-embedded geodesic disc                    'disc-moments'
  r3-aligned       ICP between whole-crop canonical forms in the embedding space           'aligned'
  r3-best          ICP between canonical forms of the re-embedded geodesic disc            default_matcher('r3')
  r3-upper         the same for the sellion disc                                           'disc-upper'
  fusion-rigid     rigid-upper + rigid-lts                       score fusion (below), surfaces only
  fusion-all       rigid-upper + rigid-lts + r3-best             the same with the canonical form
  rerank-rigid     rigid-upper over the gallery, its top 3 re-ordered by rigid-lts + rigid-upper (raw mm): the
                   cheaper deployment of fusion-rigid (matcher 'rerank-rigid'; G + 3 pairs per probe, not 2 G)
  (fusion-core, fusion-upper, fusion-wide: other mixtures, see FUSIONS)
Fusion: every score matrix normalized per probe (median and MAD over the gallery), weights learned by
subject-disjoint 3-fold cross-validation (`facescan.evaluation.cross_validation.cross_validated_fusion`): no test subject is ever trained on.
Each system: rank-1 error, EER of the raw scores and of the per-probe normalized scores (what a verifier
with the gallery as cohort uses; identical for fusions, which are normalized already), splits by strength and
open/closed mouth, twin errors (probes taken for their twin) counted apart, ROC/CMC plots (--plots).
`canonical_forms_help` compares, per split, the canonical-form systems with the surface systems they extend.

Measured on db30 (30 subjects incl. 3 twin pairs, ict-linear, virtual scanner), neutral gallery and the 13
odd expressions 1, 3, ..., 25 = 390 probes, held out from the matcher tuning, forms canonized afresh at N = 1500
by the code of commit eec95a1, rank-1 / EER / EER-pn:
    python3 benchmarks/bench_recognition.py --dataset out/datasets/db30 --points 1500 --expressions 1,3,5,7,9,11,13,15,17,19,21,23,25
rigid 15.4 / 13.7 / 6.0 %, rigid-lts 2.6 / 2.1 / 2.2 %, rigid-core 14.9 / 12.3 / 7.4 %, rigid-upper 4.6 / 5.4 / 3.1 %,
r3-moments 81.8 / 35.6 / 31.3 %, r3-moments-mesh 73.6 / 32.4 / 30.8 %, r3-best ('disc') 32.6 / 15.9 / 13.5 %,
fusion-rigid 1.8 / 1.8 % (7 errors, all twins), fusion-all 2.1 / 2.2 % (8, all twins).

When every system asked for is rigid, only the crops are made (no geodesics, no embedding).
--pinned-cache DIR uses the forms in DIR whatever canonization code made them (recorded in the JSON's form_cache
with the code versions used), so matchers can be compared on one fixed set of crops while that code changes.

Measured on all 780 probes of db30, crops of N = 2500 made by the code of commit 172c7a4 (canonization code
version d596063bb0f7, pinned), rigid systems only, 1248 CPU-s, rank-1 / EER / EER-pn, twin errors of all errors:
    python3 benchmarks/bench_recognition.py --dataset out/datasets/db30 --points 2500 --pinned-cache DIR --systems rigid-lts,rigid-upper,fusion-rigid,rerank-rigid
rigid-lts 1.03 / 1.92 / 2.05 % (6 of 8), rigid-upper 2.69 / 4.09 / 2.82 % (11 of 21),
fusion-rigid 0.77 / 1.50 / 1.50 % (6 of 6; the matcher 'fusion-rigid', fixed equal weights, 0.64 / 1.50 %, 4 of 5),
rerank-rigid 0.77 / 2.85 % (6 of 6). The same systems on N = 1500 crops of earlier canonization code: fusion-rigid
1.15 / 1.54 %. The history of which matcher won is in docs/recognition-results.md.

Usage: python benchmarks/bench_recognition.py --dataset DIR [--plots DIR] [--cache DIR] [--points N]
       [--limit-subjects N] [--limit-expressions K | --expressions e01,e05,...] [--systems rigid,...]
       [--scores FILE.npz] > recognition.json       (progress and the table go to stderr)
"""

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from facescan.evaluation.cross_validation import cross_validated_fusion  # noqa: E402
from facescan.evaluation.datasets import (cache_code_versions, canonize_dataset, form_code_version,  # noqa: E402
                                          load_dataset_manifest, select_scans)
from facescan.evaluation.evaluate import count_failed_probes, evaluate_forms  # noqa: E402
from facescan.evaluation.metrics import ScanLabel, summarize  # noqa: E402
from facescan.evaluation.plots import plot_cmc, plot_roc  # noqa: E402
from facescan.recognition.matchers import default_matcher, get_matcher  # noqa: E402
from facescan.recognition.scores import genuine_impostor, normalize_rows, rerank, top_candidates  # noqa: E402


SYSTEM_MATCHERS = {"rigid": "rigid-icp", "rigid-lts": "rigid-lts", "rigid-core": "rigid-core",
                   "rigid-upper": "rigid-upper", "r3-moments": "moments", "r3-moments-mesh": "moments-mesh",
                   "r3-moments-disc": "disc-moments", "r3-aligned": "aligned", "r3-best": default_matcher("r3"),
                   "r3-upper": "disc-upper"}
FUSIONS = {"fusion-rigid": ("rigid-upper", "rigid-lts"), "fusion-all": ("rigid-upper", "rigid-lts", "r3-best"),
           "fusion-core": ("rigid-core", "r3-best"), "fusion-upper": ("rigid-upper", "r3-upper"),
           "fusion-wide": ("rigid-upper", "rigid-lts", "rigid-core", "r3-best", "r3-upper")}
# Re-ranking: a cheap first stage over the whole gallery, then only its `top` candidates matched again by the
# sum of the `refine` systems' raw dissimilarities (all are RMS residuals in mm, so they add without weights).
# Scored here from the full matrices' candidate entries (the same numbers a deployment computes for those pairs).
RERANKS = {"rerank-rigid": dict(first="rigid-upper", refine=("rigid-lts", "rigid-upper"), top=3)}
DEFAULT_SYSTEMS = "rigid,rigid-lts,rigid-core,rigid-upper,r3-moments,r3-moments-mesh,r3-best,fusion-rigid,fusion-all"
# which canonical-form system extends which surface system (for `canonical_forms_help`)
# (the same patch of skin both ways: the nose disc, the whole crop, the sellion disc; and the fusions)
CANONICAL_VS_SURFACE = (("r3-best", "rigid-core"), ("r3-aligned", "rigid"), ("r3-upper", "rigid-upper"),
                        ("fusion-all", "fusion-rigid"))
STRENGTHS = ("mild", "moderate", "strong", "extreme")


def pick_scans(manifest: dict, args) -> list[dict]:
    """The scans to run: first subjects / first expressions, or a named list of expression ids (e01,...)."""
    scans = select_scans(manifest, max_subjects=args.limit_subjects,
                         max_expressions=None if args.expressions else args.limit_expressions)
    if args.expressions:
        wanted = {f"e{int(e.strip().lstrip('e')):02d}" for e in args.expressions.split(",")} | {"e00"}
        scans = [s for s in scans if Path(s["file"]).stem.split("_")[-1] in wanted or s.get("expression") == "neutral"]
    return scans


def _is_rigid(system: str) -> bool:
    """True if a system (single, fusion or re-ranking) matches cropped surfaces only."""
    if system in FUSIONS:
        return all(_is_rigid(p) for p in FUSIONS[system])
    if system in RERANKS:
        spec = RERANKS[system]
        return all(_is_rigid(p) for p in (spec["first"], *spec["refine"]))
    return system.startswith("rigid")


def fused_system(parts: tuple, extras: dict, results: dict, scans: list[dict], forms: list) -> tuple[dict, dict]:
    """Cross-validated score fusion of several systems' score matrices, summarized like a system."""
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i, f in enumerate(forms) if f is not None]
    gallery = [labels[i] for i in ok if labels[i].expression == "neutral"]
    probes = [labels[i] for i in ok if labels[i].expression != "neutral"]
    fused, per_fold = cross_validated_fusion([extras[s]["scores"] for s in parts], probes, gallery)
    summary = summarize(fused, probes, gallery)
    failed = results[parts[0]]["failed_probes"]
    count_failed_probes(summary, failed)  # as evaluate_forms does: a probe that could not be canonized is an error
    summary.update(failed_probes=failed, folds=per_fold,
                   training="subject-disjoint 3-fold cross-validation of the weights; per-probe normalization",
                   seconds_per_face=sum(results[s]["seconds_per_face"] for s in parts),
                   seconds_per_match=sum(results[s]["seconds_per_match"] for s in parts))
    return dict(method="fusion", matcher="+".join(results[s]["matcher"] for s in parts), **summary), \
        _curves(fused, probes, gallery, summary)


def reranked_system(spec: dict, extras: dict, results: dict, scans: list[dict], forms: list) -> tuple[dict, dict]:
    """A first-stage system whose `top` candidates per probe are re-ordered by finer matchers (`facescan.recognition.scores.rerank`)."""
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i, f in enumerate(forms) if f is not None]
    gallery = [labels[i] for i in ok if labels[i].expression == "neutral"]
    probes = [labels[i] for i in ok if labels[i].expression != "neutral"]
    first = normalize_rows(extras[spec["first"]]["scores"])
    candidates = top_candidates(first, spec["top"])
    rows = np.arange(len(first))[:, None]
    refined = sum(extras[s]["scores"][rows, candidates] for s in spec["refine"])
    scores = rerank(first, refined, candidates)
    summary = summarize(scores, probes, gallery)
    g = len(gallery)
    summary.update(failed_probes=results[spec["first"]]["failed_probes"], top=spec["top"],
                   training="none (fixed: first stage per-probe normalized, refined = sum of raw RMS in mm)",
                   seconds_per_face=results[spec["first"]]["seconds_per_face"],
                   # per probe: the first stage against the whole gallery, the refiners on `top` pairs
                   seconds_per_probe=g * results[spec["first"]]["seconds_per_match"]
                   + spec["top"] * sum(results[s]["seconds_per_match"] for s in spec["refine"]),
                   seconds_per_match=results[spec["first"]]["seconds_per_match"])
    name = f"{spec['first']} -> top {spec['top']} by {'+'.join(spec['refine'])}"
    return dict(method="rerank", matcher=name, **summary), _curves(scores, probes, gallery, summary)


def _curves(scores: np.ndarray, probes: list, gallery: list, summary: dict) -> dict:
    """Genuine/impostor scores (raw and per-probe normalized) and the CMC, for the plots."""
    p = np.array([l.subject for l in probes])
    g = np.array([l.subject for l in gallery])
    genuine, impostor = genuine_impostor(scores, p, g)
    normalized = genuine_impostor(normalize_rows(scores), p, g)
    return dict(scores=scores, genuine=genuine, impostor=impostor, normalized=normalized, cmc=np.array(summary["cmc"]))


def canonical_forms_help(results: dict) -> list[dict]:
    """Per split (all, open, closed, each strength): rank-1 errors and twin errors of each canonical-form
    system beside the surface system it extends; gain > 0 means the canonical form did better."""
    rows = []
    for canonical, surface in CANONICAL_VS_SURFACE:
        if canonical not in results or surface not in results:
            continue
        a, b = results[canonical], results[surface]
        splits = {"all": (a, b), "open": (a["by_mouth"]["open"], b["by_mouth"]["open"]),
                  "closed": (a["by_mouth"]["closed"], b["by_mouth"]["closed"])}
        splits.update({s: (a["by_strength"][s], b["by_strength"][s]) for s in STRENGTHS if s in a["by_strength"]})
        for split, (x, y) in splits.items():
            if x.get("rank1_error") is None:
                continue
            rows.append(dict(canonical=canonical, surface=surface, split=split, n_probes=x["n_probes"],
                             rank1_error_canonical=x["rank1_error"], rank1_error_surface=y["rank1_error"],
                             gain=y["rank1_error"] - x["rank1_error"],
                             eer_probe_normalized_canonical=x.get("eer_probe_normalized"),
                             eer_probe_normalized_surface=y.get("eer_probe_normalized")))
    return rows


def print_tables(results: dict, helps: list[dict]) -> None:
    """The side-by-side table and the canonical-vs-surface table, on stderr."""
    f = lambda v: "    n/a" if v is None else f"{v * 100:6.2f}%"  # noqa: E731
    header = (f"{'system':<16} {'matcher':<30} {'rank-1':>7} {'EER':>7} {'EER-pn':>7} {'open':>7} {'closed':>7} "
              + " ".join(f"{s[:6]:>7}" for s in STRENGTHS) + f" {'twins':>5} {'no-twin':>7}")
    print(header, file=sys.stderr)
    for system, r in results.items():
        by = r.get("by_strength", {})
        print(f"{system:<16} {r['matcher'][:30]:<30} {f(r['rank1_error'])} {f(r['eer'])} {f(r['eer_probe_normalized'])} "
              f"{f(r['rank1_error_open'])} {f(r['rank1_error_closed'])} "
              + " ".join(f(by.get(s, {}).get("rank1_error")) for s in STRENGTHS)
              + f" {r['twin_errors']:>5} {f(r['rank1_error_without_twins'])}", file=sys.stderr)
    if helps:
        print("\ncanonical form vs the surface system it extends (rank-1 error; gain > 0: canonical better)", file=sys.stderr)
        for h in helps:
            print(f"  {h['canonical']:<12} vs {h['surface']:<12} {h['split']:<9} n={h['n_probes']:<4} "
                  f"{f(h['rank1_error_canonical'])} vs {f(h['rank1_error_surface'])}  gain {h['gain'] * 100:+6.2f}",
                  file=sys.stderr)


def parse_args() -> tuple[argparse.ArgumentParser, argparse.Namespace]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", required=True,
                        help="dataset folder with manifest.json (make one with `facescan sim dataset ... --out DIR`)")
    parser.add_argument("--plots", help="folder for ROC/CMC/MDS PNGs (none without it)")
    parser.add_argument("--cache", help="canonical-form cache (default DATASET/.forms)")
    parser.add_argument("--pinned-cache", metavar="DIR",
                        help="use the forms cached in DIR as they are, WITHOUT the canonization-code check "
                             "(forms of a fixed code snapshot while that code changes); the JSON's form_cache "
                             "says so and counts the code versions used; missing forms are made by the current code")
    parser.add_argument("--limit-subjects", type=int)
    parser.add_argument("--limit-expressions", type=int)
    parser.add_argument("--expressions", help="comma-separated expression ids to probe with (e.g. 1,5,6); neutral always")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    parser.add_argument("--mds-max-scans", type=int, default=60, help="all-vs-all size for the MDS picture")
    parser.add_argument("--systems", default=DEFAULT_SYSTEMS,
                        help=f"comma-separated, from {', '.join(list(SYSTEM_MATCHERS) + list(FUSIONS) + list(RERANKS))}")
    parser.add_argument("--scores", help="also save every system's (P, G) score matrix to this .npz")
    parser.add_argument("--plot-systems", default="rigid,r3-moments,r3-best",
                        help="systems that also get their own ROC/CMC/MDS plots (MDS of ICP matchers is costly)")
    return parser, parser.parse_args()


def systems_to_run(parser: argparse.ArgumentParser, text: str) -> list[str]:
    """The systems named in `text`, preceded by the parts their fusions and re-rankings need."""
    wanted = [s.strip() for s in text.split(",") if s.strip()]
    unknown = [s for s in wanted if s not in SYSTEM_MATCHERS and s not in FUSIONS and s not in RERANKS]
    if unknown:
        parser.error(f"unknown systems {unknown}; known: {', '.join(list(SYSTEM_MATCHERS) + list(FUSIONS) + list(RERANKS))}")
    for system in [s for s in wanted if s in FUSIONS]:  # a fusion needs its parts
        wanted[:0] = [p for p in FUSIONS[system] if p not in wanted]
    for system in [s for s in wanted if s in RERANKS]:  # so does a re-ranking
        spec = RERANKS[system]
        wanted[:0] = [p for p in (spec["first"], *spec["refine"]) if p not in wanted]
    return wanted


def single_system(system: str, forms: list, scans: list[dict], args, own_plots: set) -> tuple[dict, dict]:
    """One matcher's system evaluated on the forms: its result (as in the JSON) and its curves."""
    matcher = get_matcher(SYSTEM_MATCHERS[system])
    start = time.perf_counter()
    summary, extra = evaluate_forms(forms, scans, matcher, title=system,
                                    plots_dir=args.plots if args.plots and system in own_plots else None,
                                    mds_max_scans=args.mds_max_scans, processes=args.processes)
    summary["matching_wall_s"] = time.perf_counter() - start
    result = dict(method="rigid" if system.startswith("rigid") else "r3", matcher=matcher.name, **summary)
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i, f in enumerate(forms) if f is not None]
    curves = _curves(extra["scores"], [labels[i] for i in ok if labels[i].expression != "neutral"],
                     [labels[i] for i in ok if labels[i].expression == "neutral"], summary)
    print(f"{system}: rank-1 {summary['rank1_error'] * 100:.2f} %, EER {summary['eer'] * 100:.2f} % "
          f"(per-probe normalized {summary['eer_probe_normalized'] * 100:.2f} %), twins {summary['twin_errors']} "
          f"({summary['matching_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    return result, curves


def plot_all(extras: dict, plots: Path, name: str) -> None:
    """ROC (raw and per-probe normalized) and CMC of every system in one picture each."""
    plot_roc({s: (e["genuine"], e["impostor"]) for s, e in extras.items()}, plots / "roc_all.png",
             title=f"ROC, {name}: raw scores")
    plot_roc({s: e["normalized"] for s, e in extras.items()}, plots / "roc_all_probe_normalized.png",
             title=f"ROC, {name}: per-probe normalized scores")
    plot_cmc({s: e["cmc"] for s, e in extras.items()}, plots / "cmc_all.png", title=f"CMC, {name}")


def main() -> int:
    parser, args = parse_args()
    wanted = systems_to_run(parser, args.systems)
    # rigid systems match the crops only: without a canonical-form system no geodesics or embedding are made
    crops_only = all(_is_rigid(s) for s in wanted)
    manifest = load_dataset_manifest(args.dataset)
    scans = pick_scans(manifest, args)
    start = time.perf_counter()
    if args.pinned_cache and args.cache:
        parser.error("give --cache or --pinned-cache, not both")
    forms, failures = canonize_dataset(args.dataset, scans, method="rigid" if crops_only else "r3",
                                       radius=math.inf,
                                       n_points=args.points, cache_dir=args.pinned_cache or args.cache,
                                       processes=args.processes, check_code_version=not args.pinned_cache)
    canonize_wall = time.perf_counter() - start
    form_cache = dict(dir=args.pinned_cache or args.cache or str(Path(args.dataset) / ".forms"),
                      code_version_checked=not args.pinned_cache, current_code_version=form_code_version(),
                      code_versions_used=cache_code_versions(forms))
    own_plots = set(args.plot_systems.split(","))
    results, extras = {}, {}
    for system in [s for s in SYSTEM_MATCHERS if s in wanted]:
        results[system], extras[system] = single_system(system, forms, scans, args, own_plots)
    for system in [s for s in FUSIONS if s in wanted]:
        results[system], extras[system] = fused_system(FUSIONS[system], extras, results, scans, forms)
    for system in [s for s in RERANKS if s in wanted]:
        results[system], extras[system] = reranked_system(RERANKS[system], extras, results, scans, forms)
    if args.scores:
        np.savez_compressed(args.scores, **{s.replace("-", "_"): e["scores"] for s, e in extras.items()})
    if args.plots:
        plot_all(extras, Path(args.plots), Path(args.dataset).name)
    helps = canonical_forms_help(results)
    print_tables(results, helps)
    # the best system is judged on what it would deploy: rank-1, then the per-probe normalized EER
    best = min(results, key=lambda s: (results[s]["rank1_error"], results[s]["eer_probe_normalized"]))
    for r in results.values():
        r["errors"] = r["errors"][:80]
    out = dict(dataset=args.dataset, expression_model=manifest.get("expression_model"), albedo=manifest.get("albedo"),
               texture_used=False, n_scans=len(scans), n_points=args.points,
               forms="crops only (rigid systems)" if crops_only else "R^3 canonical forms (with their crops)",
               expressions=sorted({s.get("expression") for s in scans}), canonization_failures=failures,
               canonize_wall_s=canonize_wall, form_cache=form_cache, best_system=best,
               targets={issue: dict(best_rank1_error=r1, best_eer=e, eer_used="eer_probe_normalized",
                                    met=bool(results[best]["rank1_error"] <= r1 and results[best]["eer_probe_normalized"] <= e))
                        for issue, r1, e in (("issue 2", 0.02, 0.03), ("issue 5", 0.01, 0.02))},
               paper=dict(s3_rank1_error=0.0548, s3_eer=0.0709), systems=results, canonical_forms_help=helps,
               plots=args.plots)
    json.dump(out, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
