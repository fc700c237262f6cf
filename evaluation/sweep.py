"""The radius sweep (paper Sec. IV-C, V-B, Figs. 7 and 10): embedding error and recognition against the sphere radius R.

For every scan the crop comes from its cached R^3 form (which carries the crop); its geodesic
distances and the R^3 (or R^2) SMACOF start point are computed once, then it is embedded at
every radius from that start point (the same start the embedders make by default, computed
once instead of once per radius). R = inf is the Euclidean embedding (R^3 for s3, R^2 for s2),
run to convergence unless `iterations` is given (then every radius gets that budget: the
paper's 40).

Per radius: the embedding error per subject (mean and Student-t 95 % interval over that
subject's scans) in both normalizations, ``stress`` = sum (d - delta)^2 / sum delta^2 and the
paper's eq. 12 ``stress_d`` = sum (d - delta)^2 / sum d^2; iterations, the scans that did not
converge (listed, not hidden); and the EER and rank-1 error of the method's matcher (S^3:
's3-moments'; S^2: 'sh-alm'; R = inf: `euclidean_matcher`, by default 'moments-mesh', the R^3
counterpart of 's3-moments'; the R^2 end of an S^2 sweep has no canonical image, so no
recognition there).

`texture_from` warps another dataset's albedo (same geometry, e.g. a copy whose scans share one
albedo) onto the crops: the S^2 canonical images then show how much of the texture result is
geometry. The command is `facescan sweep`; measured results, with the commands that reproduce
them, are in docs/recognition-results.md.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial import cKDTree
from tqdm import tqdm

from facescan.errors import FacescanError
from facescan.evaluation.datasets import (cached_form_is_current, canonize_dataset, form_cache_path, form_code_version,
                                          load_dataset_manifest, select_scans)
from facescan.evaluation.evaluate import evaluate_forms
from facescan.evaluation.metrics import ScanLabel
from facescan.evaluation.parallel import map_jobs
from facescan.evaluation.plots import pyplot, save_figure
from facescan.geometry.mesh_io import read_ply
from facescan.geometry.surface import Surface
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.canonize import StageTimer, embed_stage, geodesics_stage
from facescan.recognition.matchers import get_matcher
from facescan.recognition.spherical import default_init

EUCLIDEAN_MAX_ITERATIONS = 2000  # SMACOF budget at R = inf when the sweep runs to convergence
EUCLIDEAN_TOL = 1e-6             # relative stress decrease per iteration that counts as converged
SPHERE_MATCHER = {"s3": "s3-moments", "s2": "sh-alm"}   # recognition at finite radii
EUCLIDEAN_MATCHER = {"s3": "moments-mesh", "s2": None}  # recognition at R = inf (None: none)
TEXTURE_NEIGHBOURS = 4           # scan vertices averaged (inverse distance) per crop vertex by texture_from


def radius_tag(radius: float) -> str:
    """'inf' or the radius in mm as written ('75', '90.5')."""
    return "inf" if math.isinf(radius) else f"{radius:g}"


def sweep_form_path(cache, scan_file: str, *, method: str, radius: float, iterations: int | None,
                    n_points: int) -> Path:
    """Where the sweep caches one scan's form at one radius (one file per scan, method, R, budget, N)."""
    budget = "conv" if iterations is None else f"it{iterations}"
    return Path(cache) / f"{Path(scan_file).stem}.sweep-{method}_R{radius_tag(radius)}_{budget}_n{n_points}.npz"


def euclidean_space(method: str) -> str:
    """The R -> inf limit of a sphere method: 'r3' for 's3', 'r2' for 's2'."""
    return "r3" if method == "s3" else "r2"


def _sweep_job(job: tuple) -> tuple:
    """Worker: geodesics and start point of one scan's crop once, then one embedding per radius.

    Returns (index, the form paths or None, error or None).
    """
    index, r3_path, out_paths, method, radii, iterations, tol = job
    try:
        fresh = [cached_form_is_current(p) for p in out_paths]
        if all(fresh):
            return index, out_paths, None
        base = CanonicalForm.load(r3_path)
        crop = Surface(base.surface_points, base.faces, base.albedo)
        timer = StageTimer()
        distances = timer.run("geodesics", geodesics_stage, crop)
        dim = 3 if method == "s3" else 2
        # the embedders' default start, made once for all radii
        start = timer.run("init", default_init, distances, dim=dim)
        for radius, out, done in zip(radii, out_paths, fresh):
            if not done:
                _embed_at(base, distances, start, timer, method=method, radius=radius, iterations=iterations,
                          tol=tol).save(out)
        return index, out_paths, None
    except FacescanError as error:
        return index, None, str(error)


def _embed_at(base: CanonicalForm, distances: np.ndarray, start: np.ndarray, timer: StageTimer, *, method: str,
              radius: float, iterations: int | None, tol: float | None) -> CanonicalForm:
    """The crop of `base` embedded at one radius from `start` (R = inf: from SMACOF's own start), as a form."""
    t = StageTimer()
    its, stop, init = iterations, tol, start
    if math.isinf(radius):
        init = None  # classical MDS, SMACOF's own default
        if iterations is None:
            # "to convergence" must hold at R = inf too: an unconverged R^3 baseline inflates the spheres' gain
            its, stop = EUCLIDEAN_MAX_ITERATIONS, (tol if tol is not None else EUCLIDEAN_TOL)
    embedding = t.run("embed", embed_stage, distances, space=method, radius=radius, iterations=its,
                      tol=stop, anchor=base.landmarks.get("nose_tip"), init=init)
    space = method if math.isfinite(radius) else euclidean_space(method)
    meta = dict(base.meta, method=space, code_version=form_code_version(), converged=bool(embedding.converged),
                stress_raw=float(embedding.raw_stress), stress_d=float(embedding.stress_d),
                evaluations=int(embedding.meta.get("evaluations", embedding.iterations)),
                timings=dict(geodesics=timer.timings["geodesics"], init=timer.timings["init"],
                             embed=t.timings["embed"]))
    return CanonicalForm(points=embedding.points, faces=base.faces, space=space, radius=radius,
                         surface_points=base.surface_points, albedo=base.albedo, landmarks=base.landmarks,
                         stress=float(embedding.stress), iterations=int(embedding.iterations), meta=meta)


def run_sweep(dataset, *, method: str = "s3", radii=(75.0, math.inf), matcher: str | None = None,
              euclidean_matcher: str | None = "default", iterations: int | None = None, tol: float | None = None,
              n_points: int = 2500, cache=None, limit_subjects=None, limit_expressions=None, expressions=None,
              texture_from=None, scores=None, processes: int = 2, plots=None, progress: bool = True) -> dict:
    """Embedding error and recognition for each radius; returns the JSON-ready result (see the module doc).

    `matcher` scores the finite radii (default `SPHERE_MATCHER`), `euclidean_matcher` R = inf
    ('default': `EUCLIDEAN_MATCHER`, None: no recognition there). `scores` names an .npz for each
    radius's (P, G) score matrix, `plots` a folder for `plot_sweep`'s picture.
    """
    radii = _checked_sweep_arguments(method, radii, iterations, texture_from)
    if euclidean_matcher == "default":
        euclidean_matcher = EUCLIDEAN_MATCHER[method]
    finite_matcher = matcher or SPHERE_MATCHER[method]
    manifest = load_dataset_manifest(dataset)
    scans = select_sweep_scans(manifest, limit_subjects=limit_subjects, limit_expressions=limit_expressions,
                               expressions=expressions)
    cache = Path(cache) if cache else Path(dataset) / ".forms"
    paths, failures = embed_at_radii(dataset, scans, method=method, radii=radii, iterations=iterations, tol=tol,
                                     n_points=n_points, cache=cache, processes=processes, progress=progress)
    labels = [ScanLabel.from_manifest(s) for s in scans]
    rows, matrices, texture_cache = [], {}, None
    for k, radius in enumerate(radii):
        forms = [CanonicalForm.load(paths[i][k]) if i in paths else None for i in range(len(scans))]
        space = method if math.isfinite(radius) else euclidean_space(method)
        name = finite_matcher if math.isfinite(radius) else euclidean_matcher
        row = embedding_row(radius, space, name, scans, forms)
        if name is not None:
            if texture_from is not None and space == "s2":
                if texture_cache is None:  # the crops are the same at every radius: transfer once
                    texture_cache = [None if f is None else f.albedo for f in retextured(forms, scans, texture_from)]
                forms = [None if f is None else with_albedo(f, a) for f, a in zip(forms, texture_cache)]
            summary, extra = evaluate_forms(forms, scans, get_matcher(name), plots_dir=None, processes=processes)
            matrices[radius_tag(radius)] = extra["scores"]
            row.update(rank1_error=summary["rank1_error"], eer=summary["eer"], twin_errors=summary["twin_errors"],
                       rank1_error_open=summary["rank1_error_open"], rank1_error_closed=summary["rank1_error_closed"],
                       by_strength={s: dict(rank1_error=b["rank1_error"], eer=b["eer"])
                                    for s, b in summary["by_strength"].items()})
        else:
            row.update(rank1_error=None, eer=None, note=f"no matcher for the {space} end")
        rows.append(row)
    ok_idx = [i for i in range(len(scans)) if i in paths]
    gallery = [scans[i]["file"] for i in ok_idx if labels[i].expression == "neutral" or labels[i].strength == "neutral"]
    probes = [scans[i]["file"] for i in ok_idx if scans[i]["file"] not in set(gallery)]
    if scores and matrices:
        Path(scores).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(scores, probe_files=np.array(probes), gallery_files=np.array(gallery),
                            **{f"R{tag}": m for tag, m in matrices.items()})
    result = dict(method=method, dataset=str(dataset), expression_model=manifest.get("expression_model"),
                  albedo=manifest.get("albedo"), texture_from=None if texture_from is None else str(texture_from),
                  n_scans=len(scans), n_probes=len(probes), n_gallery=len(gallery),
                  expressions=sorted({s.get("expression") for s in scans}), n_points=n_points,
                  iterations=iterations, tol=tol,
                  stress="normalized by the input: sum (d-delta)^2 / sum delta^2",
                  stress_d="paper eq. 12, normalized by the embedding: sum (d-delta)^2 / sum d^2",
                  radii=rows, failures=failures, scores=None if not scores else str(scores))
    if plots:
        plot_sweep(result, Path(plots))
    return result


def _checked_sweep_arguments(method: str, radii, iterations, texture_from) -> list[float]:
    """The radii as floats, once every argument a user can get wrong has been checked (FacescanError if not)."""
    if method not in ("s3", "s2"):
        raise FacescanError(f"the sweep embeds into 's3' or 's2', got {method!r}")
    radii = [float(r) for r in radii]
    if not radii or any(not r > 0 for r in radii):
        raise FacescanError(f"sphere radii must be > 0 mm (inf for the Euclidean end), got {radii}")
    if iterations is not None and (isinstance(iterations, bool) or int(iterations) != iterations or iterations < 1):
        raise FacescanError(f"--iterations must be a positive integer, got {iterations!r}")
    if texture_from is not None and not (Path(texture_from) / "manifest.json").is_file():
        raise FacescanError(f"--texture-from {texture_from}: not a dataset folder (no manifest.json)")
    return radii


def embed_at_radii(dataset, scans: list[dict], *, method: str, radii: list[float], iterations: int | None,
                   tol: float | None, n_points: int, cache: Path, processes: int,
                   progress: bool) -> tuple[dict[int, list[str]], list[dict]]:
    """Every scan's crop (from its cached R^3 form, made if missing) embedded at every radius, cached.

    Returns
    -------
    paths : {scan index: [form path per radius]} for the scans that embedded
    failures : list of {file, error} (canonization and embedding)
    """
    base_forms, failures = canonize_dataset(dataset, scans, method="r3", radius=math.inf, n_points=n_points,
                                            cache_dir=cache, processes=processes, progress=progress)
    jobs = []
    for i, scan in enumerate(scans):
        if base_forms[i] is None:
            continue
        r3_path = form_cache_path(cache, scan["file"], method="r3", radius=math.inf, n_points=n_points)
        outs = [str(sweep_form_path(cache, scan["file"], method=method, radius=r, iterations=iterations,
                                    n_points=n_points)) for r in radii]
        jobs.append((i, str(r3_path), outs, method, radii, iterations, tol))
    del base_forms
    bar = tqdm(total=len(jobs), desc=f"sweep {method} ({len(radii)} radii)", unit="scan") if progress else None
    outcomes = map_jobs(_sweep_job, jobs, processes=processes, bar=bar)
    if bar:
        bar.close()
    paths = {}
    for index, out_paths, error in outcomes:
        if error:
            failures.append(dict(file=scans[index]["file"], error=error))
        else:
            paths[index] = out_paths
    if not paths:
        raise FacescanError(f"no scan of {dataset} could be embedded: {failures[:3]}")
    return paths, failures


def embedding_row(radius: float, space: str, matcher: str | None, scans: list[dict], forms: list) -> dict:
    """One radius's embedding error (mean and per subject, both normalizations), iterations and convergence."""
    ok = [(scan, f) for scan, f in zip(scans, forms) if f is not None]
    return dict(radius=None if math.isinf(radius) else radius, space=space, matcher=matcher, n_forms=len(ok),
                embedding_error_mean=float(np.mean([f.stress for _, f in ok])),
                embedding_error_d_mean=float(np.mean([f.meta["stress_d"] for _, f in ok])),
                embedding_error_by_subject=_per_subject(scans, forms, lambda f: f.stress),
                embedding_error_d_by_subject=_per_subject(scans, forms, lambda f: f.meta["stress_d"]),
                iterations_median=float(np.median([f.iterations for _, f in ok])),
                iterations_max=int(max(f.iterations for _, f in ok)),
                not_converged=[s["file"] for s, f in ok if not f.meta.get("converged", False)],
                embed_seconds_median=float(np.median([f.meta["timings"]["embed"] for _, f in ok])))


def confidence_interval_95(values) -> tuple[float, float]:
    """(mean, half-width) of a Student-t 95 % interval; half-width nan for a single value."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        raise FacescanError("a confidence interval needs at least one value")
    mean = float(values.mean())
    if values.size < 2:
        return mean, math.nan
    return mean, float(stats.t.ppf(0.975, values.size - 1) * values.std(ddof=1) / math.sqrt(values.size))


def select_sweep_scans(manifest: dict, *, limit_subjects=None, limit_expressions=None, expressions=None) -> list[dict]:
    """The scans of a sweep: first subjects / first expressions, or named expression ids (neutral always).

    The order is the manifest's, as in benchmarks/bench_recognition.py, so score matrices line up.
    """
    scans = select_scans(manifest, max_subjects=limit_subjects, max_expressions=None if expressions else limit_expressions)
    if expressions:
        try:
            wanted = {int(str(e).strip().lstrip("e")) for e in (expressions.split(",") if isinstance(expressions, str)
                                                                else expressions)}
        except ValueError:
            raise FacescanError(f"--expressions must be expression ids like 1,5,9 (or e01,e05), got {expressions!r}") from None
        scans = [s for s in scans if s.get("expression") == "neutral" or _expression_index(s) in wanted]
    return scans


def _expression_index(scan: dict) -> int:
    if "expression_index" in scan:
        return int(scan["expression_index"])
    return int(Path(scan["file"]).stem.split("_e")[-1])


def transfer_albedo(scan_surface, crop_points: np.ndarray, *, neighbours: int = TEXTURE_NEIGHBOURS) -> np.ndarray:
    """Albedo of a scan at crop vertices: inverse-distance mean of the nearest scan vertices.

    Parameters
    ----------
    scan_surface : Surface with albedo (the raw scan, same geometry as the crop's source)
    crop_points : (n, 3) float64, mm, the crop's surface points

    Returns
    -------
    (n,) float64
    """
    if scan_surface.albedo is None:
        raise FacescanError("--texture-from: the scan has no albedo to warp")
    k = min(int(neighbours), scan_surface.n_vertices)
    dist, idx = cKDTree(scan_surface.vertices).query(np.asarray(crop_points, dtype=np.float64), k=k)
    dist, idx = dist.reshape(len(crop_points), k), idx.reshape(len(crop_points), k)
    if float(np.median(dist[:, 0])) > 2.0:
        raise FacescanError(f"--texture-from: the scan does not match the crop (median nearest vertex "
                            f"{np.median(dist[:, 0]):.1f} mm away); give a dataset with the same scans")
    w = 1.0 / np.maximum(dist, 1e-6)
    albedo = np.asarray(scan_surface.albedo, dtype=np.float64)
    return (w * albedo[idx]).sum(1) / w.sum(1)


def retextured(forms: list, scans: list[dict], texture_from) -> list:
    """The forms with albedo warped from `texture_from`'s copy of each scan (one transfer per scan)."""
    out = []
    for scan, form in zip(scans, forms):
        if form is None:
            out.append(None)
            continue
        path = Path(texture_from) / scan["file"]
        if not path.is_file():
            raise FacescanError(f"--texture-from: {path} is missing; the dataset must hold the same scans")
        out.append(with_albedo(form, transfer_albedo(read_ply(path), form.surface_points)))
    return out


def _per_subject(scans, forms, key) -> dict:
    by_subject: dict[int, list[float]] = {}
    for scan, form in zip(scans, forms):
        if form is not None:
            by_subject.setdefault(int(scan["subject"]), []).append(key(form))
    return {str(s): dict(zip(("mean", "ci95"), confidence_interval_95(v))) for s, v in sorted(by_subject.items())}


def with_albedo(form: CanonicalForm, albedo) -> CanonicalForm:
    """A copy of `form` with another albedo."""
    return replace(form, albedo=albedo)


def plot_sweep(result: dict, folder: Path) -> Path:
    """The paper's two rows: embedding error vs R per subject (both normalizations); EER and rank-1 error vs R."""
    plt = pyplot()
    rows = result["radii"]
    finite = [r for r in rows if r["radius"] is not None]
    euclid = [r for r in rows if r["radius"] is None]
    x = [r["radius"] for r in finite]
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    for ax, key, label in ((axes[0], "embedding_error", "sum (d-delta)^2 / sum delta^2"),
                           (axes[1], "embedding_error_d", "eq. 12: sum (d-delta)^2 / sum d^2")):
        per = f"{key}_by_subject"
        subjects = sorted({s for r in finite for s in r[per]}, key=int)
        for s in subjects:
            means = [r[per].get(s, {}).get("mean", np.nan) for r in finite]
            half = [r[per].get(s, {}).get("ci95", np.nan) for r in finite]
            ax.errorbar(x, means, yerr=np.nan_to_num(half), lw=0.7, capsize=2, alpha=0.6)
        ax.plot(x, [r[f"{key}_mean"] for r in finite], "k-o", lw=2, ms=3, label="mean over scans")
        for r in euclid:
            ax.axhline(r[f"{key}_mean"], color="k", ls="--", lw=1, label=f"R = inf ({r['space']})")
        ax.set_yscale("log")  # small radii distort by orders of magnitude more than the minimum
        ax.set_xlabel("sphere radius R (mm)")
        ax.set_ylabel(label)
        ax.set_title(f"embedding error, {result['method']} ({len(subjects)} subjects, 95 % CI)")
        ax.legend(fontsize=8)
    ax = axes[2]
    for key, label in (("eer", "EER"), ("rank1_error", "rank-1 error")):
        ys = [np.nan if r[key] is None else r[key] * 100 for r in finite]
        line, = ax.plot(x, ys, "o-", label=label)
        for r in euclid:
            if r[key] is not None:
                ax.axhline(r[key] * 100, color=line.get_color(), ls="--", lw=1)
    ax.set_xlabel("sphere radius R (mm)")
    ax.set_ylabel("%")
    ax.set_title(f"recognition, {finite[0]['matcher'] if finite else ''} (dashed: R = inf)")
    ax.legend(fontsize=8)
    suffix = "" if result.get("iterations") is None else f"_it{result['iterations']}"
    texture = "" if not result.get("texture_from") else "_" + Path(result["texture_from"]).name
    return save_figure(fig, folder / f"sweep_{result['method']}{suffix}{texture}.png")
