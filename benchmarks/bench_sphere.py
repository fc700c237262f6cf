"""Benchmark: S^3 / S^2 embedding speed and convergence, and sphere systems beside R^3 and rigid ones; prints JSON.

Two parts (either or both):

--timing   S^3 (and S^2) embeddings of real db30 crops (the project's pipeline, ``crop_scan`` with
           --timing-points, default 2500) from the default start: wall and CPU seconds, L-BFGS iterations
           and evaluations, final stresses, run to convergence and with the paper's budget of 40
           iterations, beside R^3 SMACOF (converged and 40 iterations). Each embedding is repeated
           --repeat times after a warm-up (numba compile); the best wall time is reported with its CPU
           time; numba threads = --threads.
--systems  recognition systems on the same probes and gallery (neutral gallery, every other scan a
           probe, in manifest order as benchmarks/bench_recognition.py): S^3 ('s3-moments' and the sphere
           matchers of facescan.recognition.sphere_matchers) and S^2 ('sh-alm', 'sh-band', 'pca:sh-alm') at the
           radii given, from the forms `facescan sweep` cached; R^3 ('moments-mesh', 'disc') and rigid
           ('rigid-icp', 'rigid-upper') from the R^3 forms. S^2 systems run twice: with the dataset's own
           albedo and with --shared's (one albedo for all subjects; same geometry), so the share of
           geometry in the texture result is visible. --scores saves every (P, G) score matrix (with
           probe_files and gallery_files) for score fusion.

Measured on db30, 30 subjects, neutral gallery, expressions 1,2,3,5,9,13,15 = 210 probes, crops of N = 1500,
S^3 and S^2 at R = 100 mm, the radius of least embedding error (forms from `facescan sweep --dataset DATASET
--cache DIR --points 1500 --expressions 1,2,3,5,9,13,15`), rank-1 / EER:
    python3 benchmarks/bench_sphere.py --systems --dataset DATASET --cache DIR --points 1500 --s3-radius 100 --s2-radius 100 --shared DIR2
rigid 24.29 / 19.52 %, rigid-upper 4.29 / 0.66 %, r3-moments-mesh 82.38 / 38.83 %, r3-best ('disc') 26.19 / 15.24 %,
s3-moments 79.05 / 35.71 %, s3-aligned 78.10 / 38.92 %, s3-disc 26.67 / 15.24 %, s2-alm 80.00 / 35.71 %,
s2-band 84.76 / 39.05 %, s2-pca-alm 79.52 / 33.99 %; with the shared albedo s2-alm 83.81 / 40.20 %,
s2-band 90.00 / 42.92 %, s2-pca-alm 83.33 / 38.10 %; CV fusion rigid-upper + s3-disc 1.90 / 1.90 %,
rigid-upper + r3-best + s2-alm 2.38 / 2.45 %.

Timing, N = 2418-2436, the 3 default db30 crops, 2 numba threads, measured under load, so compare CPU seconds:
    python3 benchmarks/bench_sphere.py --timing --timing-radii 100
S^3 to convergence 0.50-0.88 CPU-s (18-34 L-BFGS iterations, 19-37 evaluations);
one evaluation 20 ms CPU = 3.4 ns per ordered pair per thread; around it, matrix checks 0.03, classical-MDS start
0.05, float32 scaled copy 0.007 and the float64 reported stress 0.025 CPU-s. S^2 0.23-0.25 CPU-s (6-7 iterations).
R^3 SMACOF converged 0.7-1.7 CPU-s (98-269 iterations), at 40 iterations within 0.5 %.

Usage: nice -n 5 python benchmarks/bench_sphere.py --timing [--timing-scans s000_e06,s007_e13] > timing.json
       nice -n 5 python benchmarks/bench_sphere.py --systems --dataset DIR --cache DIR --points 1500
           --expressions 1,2,3 --s3-radius 90 --s2-radius 90 [--shared DIR2] [--scores FILE.npz] > systems.json
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.defaults import output_dir, require_dataset, standard_dataset  # noqa: E402

from facescan.evaluation.cross_validation import cross_validated_fusion  # noqa: E402
from facescan.evaluation.datasets import form_cache_path, load_dataset_manifest  # noqa: E402
from facescan.evaluation.evaluate import evaluate_forms  # noqa: E402
from facescan.evaluation.metrics import ScanLabel, summarize  # noqa: E402
from facescan.evaluation.sweep import retextured, select_sweep_scans, sweep_form_path  # noqa: E402


def _timed(function, repeat: int):
    best = None
    for _ in range(repeat):
        wall, cpu = time.perf_counter(), time.process_time()
        result = function()
        wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
        if best is None or wall < best[0]:
            best = (wall, cpu, result)
    return best


def _split(D, radius: float, space: str, embedding, repeat: int) -> dict:
    """Where one embedding's time goes: matrix checks, default start, one kernel evaluation, the rest.

    Each part is timed alone (best wall of `repeat`, with its CPU time); 'kernel_ns_per_pair_thread'
    is one objective+gradient evaluation's CPU time per ordered pair (the kernel runs over the full
    n x n square), i.e. the cost of a pair on one thread.
    """
    import numba as nb

    from facescan.recognition import spherical
    from facescan.recognition.smacof import check_distance_matrix
    n = len(D)
    dim = 3 if space == "s3" else 2
    check = _timed(lambda: check_distance_matrix(D), repeat)
    init = _timed(lambda: spherical.default_init(D, dim=dim), repeat)
    prep = _timed(lambda: spherical.scaled_single(D, 1.0 / radius), repeat)
    Dn32 = prep[2][0]
    X = np.ascontiguousarray(embedding.points.T / radius, dtype=np.float32)
    grad_a, grad_b = np.empty(X.shape), np.empty(X.shape)
    kernel = _timed(lambda: spherical._sphere_value_grad32(X, Dn32, grad_a, grad_b), max(repeat, 5))
    final = _timed(lambda: spherical.sphere_value(np.ascontiguousarray(embedding.points.T / radius), D, 1.0 / radius),
                   repeat)
    return dict(split=dict(check_wall_s=check[0], check_cpu_s=check[1], init_wall_s=init[0], init_cpu_s=init[1],
                           prep_wall_s=prep[0], prep_cpu_s=prep[1], kernel_wall_s=kernel[0], kernel_cpu_s=kernel[1],
                           kernel_ns_per_pair_thread=kernel[1] / n ** 2 * 1e9, final_stress_wall_s=final[0],
                           final_stress_cpu_s=final[1], threads=nb.get_num_threads(),
                           evaluations_cpu_s=embedding.meta["evaluations"] * kernel[1]))


def timing(args) -> dict:
    """Embedding speed and convergence on real crops (see the module docstring)."""
    import numba as nb

    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import crop_scan, geodesics_stage
    from facescan.recognition.smacof import embed_euclidean
    from facescan.recognition.spherical import embed_s2, embed_s3
    nb.set_num_threads(min(args.threads, nb.config.NUMBA_NUM_THREADS))
    rows = []
    warm = np.abs(np.subtract.outer(np.arange(60.0), np.arange(60.0)))
    embed_s3(warm, radius=90.0), embed_s2(warm, radius=90.0, anchor=0)   # compile
    for name in args.timing_scans.split(","):
        crop, _ = crop_scan(read_ply(Path(args.dataset) / f"{name}.ply"), n_points=args.timing_points)
        D = geodesics_stage(crop.surface)
        nose = int(crop.landmarks["nose_tip"])
        n = len(D)
        for radius in [float(r) for r in args.timing_radii.split(",")]:
            for budget, its, tol in (("converged", 1000, 1e-5), ("40 iterations", 40, None)):
                cases = [("s3", lambda: embed_s3(D, radius=radius, iterations=its, tol=tol)),
                         ("s2", lambda: embed_s2(D, radius=radius, anchor=nose, iterations=its, tol=tol))]
                for space, run in cases:
                    wall, cpu, e = _timed(run, args.repeat)
                    rows.append(dict(scan=name, n=n, space=space, radius=radius, budget=budget, wall_s=wall, cpu_s=cpu,
                                     iterations=e.iterations, evaluations=e.meta["evaluations"], converged=e.converged,
                                     stress=e.stress, stress_d=e.stress_d, message=e.meta["optimizer_message"],
                                     **(_split(D, radius, space, e, args.repeat) if budget == "converged" else {})))
                    print(f"{name} n={n} {space} R={radius:g} {budget}: {wall:.2f} s wall, {cpu:.2f} s CPU, "
                          f"{e.iterations} it, stress {e.stress:.6f}", file=sys.stderr, flush=True)
        for budget, its, tol in (("converged", 2000, 1e-6), ("40 iterations", 40, None)):
            wall, cpu, e = _timed(lambda: embed_euclidean(D, dim=3, iterations=its, tol=tol), args.repeat)
            rows.append(dict(scan=name, n=n, space="r3", radius=None, budget=budget, wall_s=wall, cpu_s=cpu,
                             iterations=e.iterations, converged=e.converged, stress=e.stress, stress_d=e.stress_d))
    return dict(threads=nb.get_num_threads(), repeat=args.repeat, load_average=os.getloadavg(), rows=rows,
                target=dict(s3_wall_s=0.5, n=2500))


SYSTEMS = {  # name: (space of the forms, matcher, albedo source: None | 'own' | 'shared')
    "rigid": ("r3", "rigid-icp", None),
    "rigid-upper": ("r3", "rigid-upper", None),
    "r3-moments-mesh": ("r3", "moments-mesh", None),
    "r3-best": ("r3", "disc", None),
    "s3-moments": ("s3", "s3-moments", None),
    "s3-aligned": ("s3", "s3-aligned", None),
    "s3-disc": ("s3", "s3-disc", None),
    "s2-alm": ("s2", "sh-alm", "own"),
    "s2-band": ("s2", "sh-band", "own"),
    "s2-pca-alm": ("s2", "pca:sh-alm", "own"),
    "s2-alm-shared": ("s2", "sh-alm", "shared"),
    "s2-band-shared": ("s2", "sh-band", "shared"),
    "s2-pca-alm-shared": ("s2", "pca:sh-alm", "shared"),
}


def cached_forms(scans: list[dict], space: str, args) -> list:
    """The cached forms of `space` ('r3': the canonization cache; 's3', 's2': the sweep's at the chosen radius), None where absent."""
    from facescan.recognition.canonical import CanonicalForm
    cache = Path(args.cache)
    forms = []
    for scan in scans:
        if space == "r3":
            path = form_cache_path(cache, scan["file"], method="r3", radius=math.inf, n_points=args.points)
        else:
            radius = args.s3_radius if space == "s3" else args.s2_radius
            path = sweep_form_path(cache, scan["file"], method=space, radius=radius, iterations=None,
                                   n_points=args.points)
        forms.append(CanonicalForm.load(path) if Path(path).is_file() else None)
    return forms


def system_result(system: str, forms: list, scans: list[dict], args) -> tuple[dict, np.ndarray]:
    """One system evaluated on its forms: its JSON entry and its (P, G) score matrix."""
    from facescan.recognition.matchers import get_matcher
    space, name, albedo = SYSTEMS[system]
    start = time.perf_counter()
    summary, extra = evaluate_forms(forms, scans, get_matcher(name), plots_dir=None, processes=args.processes)
    summary["matching_wall_s"] = time.perf_counter() - start
    radius = {"s3": args.s3_radius, "s2": args.s2_radius}.get(space)
    result = dict(space=space, radius=radius, matcher=name, texture=albedo,
                  **{k: summary[k] for k in ("n_probes", "rank1_error", "eer", "twin_errors",
                                             "rank1_error_open", "rank1_error_closed", "failed_probes",
                                             "training", "seconds_per_signature")},
                  by_strength={s: dict(rank1_error=b["rank1_error"], eer=b["eer"])
                               for s, b in summary["by_strength"].items()})
    print(f"{system}: rank-1 {summary['rank1_error'] * 100:.2f} %, EER {summary['eer'] * 100:.2f} % "
          f"({summary['matching_wall_s']:.0f} s)", file=sys.stderr, flush=True)
    return result, extra["scores"]


def fused_systems(specs: list[str], matrices: dict, labels: list, scans: list[dict], probes: list[str],
                  gallery: list[str]) -> dict:
    """Cross-validated fusions of the systems named by each '+'-joined spec; their matrices join `matrices`."""
    fused = {}
    for spec in specs:
        parts = spec.split("+")
        if not all(p in matrices for p in parts) or len({matrices[p].shape for p in parts}) != 1:
            continue
        probe_labels = [labels[i] for i in range(len(scans)) if scans[i]["file"] in set(probes)]
        gallery_labels = [labels[i] for i in range(len(scans)) if scans[i]["file"] in set(gallery)]
        if matrices[parts[0]].shape != (len(probe_labels), len(gallery_labels)):
            continue
        f, folds = cross_validated_fusion([matrices[p] for p in parts], probe_labels, gallery_labels)
        s = summarize(f, probe_labels, gallery_labels)
        fused[spec] = dict(rank1_error=s["rank1_error"], eer=s["eer"], twin_errors=s["twin_errors"],
                           weights=[fold["weights"] for fold in folds],
                           training="subject-disjoint 3-fold cross-validation (weights and z-norm)")
        matrices["fusion:" + spec] = f
        print(f"fusion {spec}: rank-1 {s['rank1_error'] * 100:.2f} %, EER {s['eer'] * 100:.2f} %", file=sys.stderr)
    return fused


def systems(args) -> dict:
    """Sphere systems beside R^3 and rigid ones on the same probes (see the module docstring)."""
    manifest = load_dataset_manifest(args.dataset)
    scans = select_sweep_scans(manifest, limit_subjects=args.limit_subjects, expressions=args.expressions)
    forms = {space: cached_forms(scans, space, args) for space in ("r3", "s3", "s2")}
    shared = None
    results, matrices = {}, {}
    for system in args.systems.split(","):
        space, _, albedo = SYSTEMS[system]
        chosen = forms[space]
        if albedo == "shared":
            if not args.shared:
                continue
            if shared is None:
                shared = retextured(forms["s2"], scans, args.shared)
            chosen = shared
        if all(f is None for f in chosen):
            print(f"{system}: no {space} forms in {Path(args.cache)}, skipped (run `facescan sweep` first)",
                  file=sys.stderr)
            continue
        results[system], matrices[system] = system_result(system, chosen, scans, args)
    labels = [ScanLabel.from_manifest(s) for s in scans]
    ok = [i for i in range(len(scans)) if all(forms[s][i] is not None for s in ("r3", "s3", "s2"))]
    gallery = [scans[i]["file"] for i in range(len(scans)) if forms["r3"][i] is not None and labels[i].expression == "neutral"]
    probes = [scans[i]["file"] for i in range(len(scans)) if forms["r3"][i] is not None and labels[i].expression != "neutral"]
    fused = fused_systems(args.fusions.split(";") if args.fusions else [], matrices, labels, scans, probes, gallery)
    if args.scores:
        shapes = {m.shape for m in matrices.values()}
        np.savez_compressed(args.scores, probe_files=np.array(probes), gallery_files=np.array(gallery),
                            **{k.replace("-", "_").replace(":", "__").replace("+", "_plus_"): v
                               for k, v in matrices.items()})
        print(f"scores: {args.scores} ({len(matrices)} matrices, shapes {sorted(shapes)})", file=sys.stderr)
    return dict(dataset=args.dataset, shared=args.shared, n_scans=len(scans), n_complete=len(ok),
                n_probes=len(probes), n_gallery=len(gallery), n_points=args.points,
                expressions=sorted({s.get("expression") for s in scans}), s3_radius=args.s3_radius,
                s2_radius=args.s2_radius, systems=results, fusions=fused, scores=args.scores,
                score_order="rows: probe_files (manifest order, non-neutral), columns: gallery_files (neutral)",
                paper=dict(s3_rank1_error=0.0548, s3_eer=0.0709, s2_rank1_error=0.0196, s2_eer=0.1239))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--timing", action="store_true")
    parser.add_argument("--systems-run", dest="run_systems", action="store_true", help="alias of --systems")
    parser.add_argument("--dataset", default=str(standard_dataset()))
    parser.add_argument("--timing-scans", default="s000_e06,s007_e13,s021_e15")
    parser.add_argument("--timing-points", type=int, default=2500)
    parser.add_argument("--timing-radii", default="75,90")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--cache", default=str(output_dir("sphere") / "cache"))
    parser.add_argument("--points", type=int, default=1500)
    parser.add_argument("--expressions", default="1,2,3,5,9,13,15")
    parser.add_argument("--limit-subjects", type=int)
    parser.add_argument("--s3-radius", type=float, default=90.0)
    parser.add_argument("--s2-radius", type=float, default=90.0)
    parser.add_argument("--shared", help="the same dataset with one albedo shared by all subjects")
    parser.add_argument("--systems", nargs="?", const=",".join(SYSTEMS), default=None,
                        help=f"run the side-by-side systems (default all: {','.join(SYSTEMS)})")
    parser.add_argument("--fusions", default="rigid-upper+s2-alm;rigid-upper+r3-best+s2-alm;rigid-upper+s3-disc",
                        help="';'-separated '+'-joined system names to fuse by cross-validation")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--scores", help="save every (P, G) score matrix to this .npz")
    args = parser.parse_args()
    require_dataset(args.dataset)
    if args.run_systems and args.systems is None:
        args.systems = ",".join(SYSTEMS)
    out = {}
    if args.timing:
        out["timing"] = timing(args)
    if args.systems:
        out["systems"] = systems(args)
    if not out:
        parser.error("give --timing and/or --systems")
    json.dump(out, sys.stdout, indent=2, default=float)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
