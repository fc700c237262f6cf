"""The radius sweep (paper Sec. IV-C, V-B, Figs. 7 and 10): embedding error and recognition against R.

    facescan sweep --dataset DIR --method s3|s2 --radii 50,60,...,200,inf [--json] [--plots DIR]

For every scan the crop and its geodesic distances are computed once (from the cached R^3
form, which carries the crop), then embedded at every radius; R = inf is the Euclidean
embedding (R^3 for s3, R^2 for s2). Per radius: the mean embedding error per subject with a
95 % confidence interval (Student t over that subject's scans), iterations and convergence,
and the EER and rank-1 error of the method's default matcher.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError

EUCLIDEAN_MAX_ITERATIONS = 2000  # SMACOF budget at R = inf when the sweep runs to convergence
EUCLIDEAN_TOL = 1e-6             # relative stress decrease per iteration that counts as converged


def register(tree) -> None:
    """Add `facescan sweep`."""
    p = tree.add("sweep", help="embedding error and recognition against the sphere radius (S^3 / S^2)")
    p.add_argument("--dataset", required=True)
    p.add_argument("--method", choices=("s3", "s2"), default="s3")
    p.add_argument("--radii", default="50,60,70,75,80,90,100,120,150,200,inf", help="radii in mm, comma separated; inf = Euclidean")
    p.add_argument("--matcher", help="matcher (default: the method's best; R = inf uses the Euclidean space's)")
    p.add_argument("--iterations", type=int, help="optimizer budget per embedding (default: to convergence)")
    p.add_argument("--tol", type=float, help="convergence tolerance")
    p.add_argument("--points", type=int, default=2500)
    p.add_argument("--cache", help="canonical-form cache (default DATASET/.forms)")
    p.add_argument("--limit-subjects", type=int)
    p.add_argument("--limit-expressions", type=int)
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--plots", help="folder for the sweep plots")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)


def parse_radii(text: str) -> list[float]:
    """'50,60,inf' -> [50.0, 60.0, inf]; every radius must be > 0."""
    radii = []
    for part in text.split(","):
        part = part.strip().lower()
        try:
            value = math.inf if part in ("inf", "infinity") else float(part)
        except ValueError:
            raise FacescanError(f"--radii: {part!r} is not a number (give mm values like 50,75,inf)") from None
        if not value > 0:
            raise FacescanError(f"--radii: a sphere radius must be > 0 mm, got {part}")
        radii.append(value)
    if not radii:
        raise FacescanError("--radii is empty")
    return radii


def _radius_tag(radius: float) -> str:
    return "inf" if math.isinf(radius) else f"{radius:g}"


def _sweep_job(job: tuple) -> tuple:
    """Worker: geodesics of one scan's crop once, then one embedding per radius (cached forms)."""
    index, r3_path, out_paths, method, radii, iterations, tol = job
    from acquisition.surface import Surface
    from recognition.canonical import CanonicalForm
    from recognition.canonize import StageTimer, embed_stage, geodesics_stage
    try:
        if all(Path(p).is_file() for p in out_paths):
            return index, out_paths, None
        base = CanonicalForm.load(r3_path)
        crop = Surface(base.surface_points, base.faces, base.albedo)
        timer = StageTimer()
        distances = timer.run("geodesics", geodesics_stage, crop)
        for radius, out in zip(radii, out_paths):
            if Path(out).is_file():
                continue
            t = StageTimer()
            its, stop = iterations, tol
            if math.isinf(radius) and iterations is None:
                # "to convergence" must hold at R = inf too: an unconverged R^3 baseline inflates the spheres' gain
                its, stop = EUCLIDEAN_MAX_ITERATIONS, (tol if tol is not None else EUCLIDEAN_TOL)
            embedding = t.run("embed", embed_stage, distances, space=method, radius=radius, iterations=its,
                              tol=stop, anchor=base.landmarks.get("nose_tip"))
            space = method if math.isfinite(radius) else ("r3" if method == "s3" else "r2")
            meta = dict(base.meta, method=space, converged=bool(embedding.converged),
                        stress_raw=float(embedding.raw_stress), stress_d=float(embedding.stress_d),
                        timings=dict(geodesics=timer.timings["geodesics"], embed=t.timings["embed"]))
            CanonicalForm(points=embedding.points, faces=base.faces, space=space, radius=radius,
                          surface_points=base.surface_points, albedo=base.albedo, landmarks=base.landmarks,
                          stress=float(embedding.stress), iterations=int(embedding.iterations), meta=meta).save(out)
        return index, out_paths, None
    except FacescanError as error:
        return index, None, str(error)


def confidence_interval_95(values: np.ndarray) -> tuple[float, float]:
    """(mean, half-width) of a Student-t 95 % interval; half-width nan for a single value."""
    from scipy import stats
    values = np.asarray(values, dtype=np.float64)
    mean = float(values.mean())
    if values.size < 2:
        return mean, math.nan
    return mean, float(stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size))


def run_sweep(dataset, *, method: str = "s3", radii=(75.0, math.inf), matcher: str | None = None,
              iterations: int | None = None, tol: float | None = None, n_points: int = 2500, cache=None,
              limit_subjects=None, limit_expressions=None, processes: int = 2, plots=None, progress: bool = True) -> dict:
    """Embedding error and recognition for each radius; returns the JSON-ready result."""
    from recognition import evaluation
    from recognition.canonical import CanonicalForm
    from recognition.matchers import default_matcher, get_matcher
    manifest = evaluation.load_dataset_manifest(dataset)
    scans = evaluation.select_scans(manifest, max_subjects=limit_subjects, max_expressions=limit_expressions)
    cache = Path(cache) if cache else Path(dataset) / ".forms"
    base_forms, failures = evaluation.canonize_dataset(dataset, scans, method="r3", radius=math.inf, n_points=n_points,
                                                       cache_dir=cache, processes=processes, progress=progress)
    budget = "conv" if iterations is None else f"it{iterations}"
    jobs = []
    for i, scan in enumerate(scans):
        if base_forms[i] is None:
            continue
        r3_path = evaluation.form_cache_path(cache, scan["file"], method="r3", radius=math.inf, n_points=n_points)
        outs = [str(cache / f"{Path(scan['file']).stem}.sweep-{method}_R{_radius_tag(r)}_{budget}_n{n_points}.npz") for r in radii]
        jobs.append((i, str(r3_path), outs, method, list(radii), iterations, tol))
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(jobs), desc=f"sweep {method} ({len(radii)} radii)", unit="scan")
    outcomes = evaluation.map_jobs(_sweep_job, jobs, processes=processes, bar=bar)
    if bar:
        bar.close()
    paths = {}
    for index, out_paths, error in outcomes:
        if error:
            failures.append(dict(file=scans[index]["file"], error=error))
        else:
            paths[index] = out_paths
    rows = []
    for k, radius in enumerate(radii):
        forms = [CanonicalForm.load(paths[i][k]) if i in paths else None for i in range(len(scans))]
        space = method if math.isfinite(radius) else ("r3" if method == "s3" else "r2")
        name = matcher if (matcher and math.isfinite(radius)) else default_matcher(space)
        by_subject: dict[int, list[float]] = {}
        for scan, form in zip(scans, forms):
            if form is not None:
                by_subject.setdefault(int(scan["subject"]), []).append(form.stress)
        errors = {s: confidence_interval_95(v) for s, v in by_subject.items()}
        ok = [f for f in forms if f is not None]
        summary, _ = evaluation.evaluate_forms(forms, scans, get_matcher(name), plots_dir=None)
        rows.append(dict(radius=None if math.isinf(radius) else radius, space=space, matcher=name,
                         embedding_error_mean=float(np.mean([f.stress for f in ok])),
                         embedding_error_by_subject={str(s): dict(mean=m, ci95=h) for s, (m, h) in errors.items()},
                         iterations_median=float(np.median([f.iterations for f in ok])),
                         iterations_max=int(max(f.iterations for f in ok)),
                         not_converged=int(sum(not f.meta.get("converged", False) for f in ok)),
                         embed_seconds_median=float(np.median([f.meta["timings"]["embed"] for f in ok])),
                         rank1_error=summary["rank1_error"], eer=summary["eer"], twin_errors=summary["twin_errors"],
                         rank1_error_open=summary["rank1_error_open"], rank1_error_closed=summary["rank1_error_closed"]))
    result = dict(method=method, dataset=str(dataset), expression_model=manifest.get("expression_model"),
                  n_scans=len(scans), iterations=iterations, tol=tol, stress="normalized (sum (d-delta)^2 / sum delta^2)",
                  radii=rows, failures=failures)
    if plots:
        plot_sweep(result, Path(plots))
    return result


def plot_sweep(result: dict, folder: Path) -> None:
    """The paper's two rows: embedding error vs R per subject; EER and rank-1 error vs R."""
    from recognition.evaluation import _pyplot, _save
    plt = _pyplot()
    rows = result["radii"]
    finite = [r for r in rows if r["radius"] is not None]
    euclid = [r for r in rows if r["radius"] is None]
    x = [r["radius"] for r in finite]
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    subjects = sorted({s for r in finite for s in r["embedding_error_by_subject"]}, key=int)
    for s in subjects:
        means = [r["embedding_error_by_subject"].get(s, {}).get("mean", np.nan) for r in finite]
        half = [r["embedding_error_by_subject"].get(s, {}).get("ci95", np.nan) for r in finite]
        axes[0].errorbar(x, means, yerr=np.nan_to_num(half), lw=0.8, capsize=2, alpha=0.7)
    for r in euclid:
        axes[0].axhline(r["embedding_error_mean"], color="k", ls="--", lw=1, label=f"R = inf ({r['space']})")
    axes[0].set_xlabel("sphere radius R (mm)")
    axes[0].set_ylabel("normalized stress (per subject, 95 % CI)")
    axes[0].set_title(f"embedding error, {result['method']}")
    if euclid:
        axes[0].legend(fontsize=8)
    for key, label in (("eer", "EER"), ("rank1_error", "rank-1 error")):
        line, = axes[1].plot(x, [r[key] * 100 for r in finite], "o-", label=label)
        for r in euclid:
            axes[1].axhline(r[key] * 100, color=line.get_color(), ls="--", lw=1)
    axes[1].set_xlabel("sphere radius R (mm)")
    axes[1].set_ylabel("%")
    axes[1].set_title("recognition (dashed: R = inf)")
    axes[1].legend(fontsize=8)
    _save(fig, folder / f"sweep_{result['method']}.png")


def cmd_sweep(args) -> int:
    result = run_sweep(args.dataset, method=args.method, radii=parse_radii(args.radii), matcher=args.matcher,
                       iterations=args.iterations, tol=args.tol, n_points=args.points, cache=args.cache,
                       limit_subjects=args.limit_subjects, limit_expressions=args.limit_expressions,
                       processes=args.processes, plots=args.plots)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        print(f"{'R (mm)':>7} {'stress':>8} {'iters':>6} {'unconv':>6} {'rank-1':>7} {'EER':>7}  matcher")
        for r in result["radii"]:
            radius = "inf" if r["radius"] is None else f"{r['radius']:g}"
            print(f"{radius:>7} {r['embedding_error_mean']:>8.4f} {r['iterations_median']:>6.0f} {r['not_converged']:>6} "
                  f"{r['rank1_error'] * 100:>6.2f}% {r['eer'] * 100:>6.2f}%  {r['matcher']}")
    return 0
