"""Benchmark: per-stage canonization timings for one face at N = 2500, beside the paper's; prints JSON.

Usage: python benchmarks/bench_canonize.py [--dataset out/datasets/db30] [--faces 6] [--repeats 3]
       [--points 2500] [--space r3] [--baseline-rev REV] [--baseline-files F1,F2] [--plot timings.png]
       [--profile-crop] [--accuracy K] > canonize.json

Each of --faces scans (spread over subjects and expressions of --dataset) is canonized --repeats
times after one warm-up canonization (numba compiles on first use; its cache makes later
processes start warm). Per stage the median over all faces x repeats is reported, wall-clock
(``time.perf_counter``, what `canonize` records), with the process CPU time of the whole
canonization and of each stage function run alone once per face (``time.process_time``, all
threads: the work done, the figure to compare on a shared machine). The load average is recorded before and after: on 2 cores a load
above ~1 means other jobs took part of the cores and the wall times are inflated.

--baseline-rev REV runs the same measurement, in a subprocess, with the canonization stages
owned by this benchmark (recognition/preprocess.py, geodesics.py, smacof.py, canonize.py) as
they were at git revision REV and every other module as it is now (the landmarks and the mask
are another owner's and change independently): the before/after table; --baseline-files narrows
the modules taken from REV (e.g. only geodesics.py, smacof.py, canonize.py). --plot writes a
timing-bar PNG (stages stacked, one bar per version, the paper's beside them). --profile-crop
adds where the crop stage (``facescan.recognition.mask.crop_face``) spends its time on the first face
(cProfile, cumulative seconds of its heaviest calls). --accuracy K checks, on the first K faces,
the geodesics against exact MMP geodesics (pygeodesic, 20 sources) for both all-pairs methods and
the 40-iteration SMACOF in single against double precision.
"""

from __future__ import annotations

import argparse
import cProfile
import inspect
import io
import json
import os
import pstats
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from benchmarks.defaults import require_dataset, standard_dataset  # noqa: E402

# Paper (Sec. V, ~2500 points, 2.0 GHz Pentium 4): seconds per stage.
PAPER = {"smoothing": 0.33, "subsampling": 0.08, "mask": 0.10, "cropping": 0.08, "geodesics": 1.6,
         "smacof_40_iterations": 2.08, "matching": 0.005}
# Our stage -> the paper's stages it covers.
MAPPING = {"clean": ["smoothing"], "landmarks": ["mask"], "crop": ["subsampling", "cropping"],
           "geodesics": ["geodesics"], "embed": ["smacof_40_iterations"]}
STAGES = ("clean", "landmarks", "crop", "geodesics", "embed")
OWNED = ("recognition/preprocess.py", "recognition/geodesics.py", "recognition/smacof.py", "recognition/canonize.py")
PACKAGES = ("facescan", "acquisition", "calibration", "recognition", "sim")
TARGET_TOTAL_S = 1.0


def choose_scans(dataset: Path, count: int) -> list[str]:
    """`count` scan files spread over the dataset's subjects and expressions (every k-th, offset per pick)."""
    from facescan.evaluation.datasets import load_dataset_manifest

    scans = load_dataset_manifest(dataset)["scans"]
    step = max(1, len(scans) // count)
    # An odd stride mixes expressions (consecutive scans are one subject's expressions).
    return [scans[(i * step + 7 * i) % len(scans)]["file"] for i in range(count)]


def measure(dataset: Path, files: list[str], *, repeats: int, points: int, space: str) -> dict:
    """Per-stage wall times of `canonize` (all faces x repeats) and CPU seconds per canonization."""
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition import canonize as canonize_module
    from facescan.recognition.canonize import canonize

    surfaces = [read_ply(dataset / f) for f in files]
    canonize(surfaces[0], space=space, n_points=points)  # warm-up (numba compilation or cache load)
    runs, cpu, faces = [], [], []
    for name, surface in zip(files, surfaces):
        for _ in range(repeats):
            start = time.process_time()
            form = canonize(surface, space=space, n_points=points)
            cpu.append(time.process_time() - start)
            runs.append(form.meta["timings"])
        faces.append(dict(file=name, n_points=form.n_points, stress=form.stress, iterations=form.iterations,
                          quality={k: form.meta["crop"]["quality"][k]
                                   for k in ("obtuse_percent", "min_angle_p5_deg", "edge_cv")}))
    stages = [s for s in (*STAGES, "total") if s in runs[0]]
    cpu_stages = [stage_cpu_seconds(surface, points=points, space=space) for surface in surfaces]
    return dict(median_seconds={s: statistics.median(r[s] for r in runs) for s in stages},
                cpu_stage_seconds_median={s: statistics.median(c[s] for c in cpu_stages) for s in cpu_stages[0]},
                min_seconds={s: min(r[s] for r in runs) for s in stages},
                cpu_seconds_median=statistics.median(cpu), runs=len(runs), faces=faces,
                stage_modules=str(Path(canonize_module.__file__).parent))


def stage_cpu_seconds(surface, *, points: int, space: str) -> dict:
    """Process CPU seconds (all threads) of each stage function run alone: less load-sensitive than wall time."""
    import math

    from facescan.recognition import canonize as cz

    out = {}

    def timed(name, function, *args, **kwargs):
        start = time.process_time()
        result = function(*args, **kwargs)
        out[name] = time.process_time() - start
        return result

    cleaned = timed("clean", cz.clean_stage, surface)
    landmarks = timed("landmarks", cz.landmarks_stage, cleaned)
    crop = timed("crop", cz.crop_stage, cleaned, landmarks, n_points=points)
    distances = timed("geodesics", cz.geodesics_stage, crop.surface)
    # As canonize calls it: the matrix just built by all_pairs is not re-checked (older revisions
    # of the stage have no such option and always check).
    unchecked = {"check": False} if "check" in inspect.signature(cz.embed_stage).parameters else {}
    timed("embed", cz.embed_stage, distances, space=space, radius=math.inf if space == "r3" else 75.0,
          anchor=dict(crop.landmarks).get("nose_tip"), **unchecked)
    out["total"] = sum(out.values())
    return out


def measure_matching(dataset: Path, files: list[str], *, points: int, space: str, names: list[str]) -> dict:
    """Signature time per face and time per comparison for each matcher (paper: matching < 5 ms)."""
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import canonize
    from facescan.recognition.matchers import default_matcher, get_matcher

    forms = [canonize(read_ply(dataset / f), space=space, n_points=points) for f in files[:3]]
    out = {}
    for name in names:
        matcher = get_matcher(default_matcher(space) if name == "default" else name)
        start = time.perf_counter()
        signatures = [matcher.signature(f) for f in forms]
        t_sig = (time.perf_counter() - start) / len(forms)
        start = time.perf_counter()
        pairs = 0
        for a in signatures:
            for b in signatures:
                matcher.dissimilarity(a, b)
                pairs += 1
        out[matcher.name] = dict(signature_s=t_sig, comparison_s=(time.perf_counter() - start) / pairs)
    return out


def measure_accuracy(dataset: Path, files: list[str], *, points: int, sources: int = 20) -> dict:
    """Geodesic error of all_pairs ('fast' and 'full') against exact MMP, and SMACOF single vs double precision.

    Per face: the crop of `points`, pygeodesic's exact distances from `sources` evenly spaced
    vertices, the mean / 99th-percentile / max relative error of both methods over those rows
    (pairs at distance 0 left out), the mean relative difference fast vs full over all pairs,
    and the 40-iteration R^3 embedding's final raw stress and points in both precisions.
    """
    import numpy as np
    import pygeodesic.geodesic as pyg

    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import crop_scan
    from facescan.recognition.geodesics import all_pairs
    from facescan.recognition.smacof import embed_euclidean

    out = []
    for name in files:
        crop, _ = crop_scan(read_ply(dataset / name), n_points=points)
        V, F = crop.surface.vertices, crop.surface.faces
        fast, full = all_pairs(crop.surface, method="fast"), all_pairs(crop.surface, method="full")
        rows = np.linspace(0, len(V) - 1, sources).astype(int)
        exact = pyg.PyGeodesicAlgorithmExact(V, F.astype(np.int32))
        E = np.array([exact.geodesicDistances(np.array([r]), None)[0] for r in rows])
        keep = E > 0
        face = dict(file=name, n_points=len(V))
        for method, D in (("fast", fast), ("full", full)):
            rel = np.abs(D[rows] - E)[keep] / E[keep]
            face[f"geodesic_{method}_vs_exact"] = dict(mean=float(rel.mean()), p99=float(np.percentile(rel, 99)),
                                                      max=float(rel.max()))
        off = ~np.eye(len(V), dtype=bool)
        face["geodesic_fast_vs_full_mean"] = float((np.abs(fast - full)[off] / full[off]).mean())
        single, double = embed_euclidean(fast, precision="single"), embed_euclidean(fast, precision="double")
        face["smacof_raw_stress"] = dict(single=single.raw_stress, double=double.raw_stress,
                                         relative_difference=(single.raw_stress - double.raw_stress) / double.raw_stress,
                                         max_point_difference_mm=float(np.abs(single.points - double.points).max()))
        out.append(face)
    return dict(faces=out, mean_fast_vs_exact=float(np.mean([f["geodesic_fast_vs_exact"]["mean"] for f in out])),
                mean_full_vs_exact=float(np.mean([f["geodesic_full_vs_exact"]["mean"] for f in out])),
                max_smacof_relative_difference=float(max(abs(f["smacof_raw_stress"]["relative_difference"])
                                                         for f in out)))


def profile_crop(dataset: Path, file: str, *, points: int, top: int = 14) -> dict:
    """Cumulative seconds of the heaviest calls inside one `crop_face` (cProfile; inflates small calls)."""
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.landmarks import find_landmarks
    from facescan.recognition.mask import crop_face
    from facescan.recognition.clean import clean

    cleaned = clean(read_ply(dataset / file))
    landmarks = find_landmarks(cleaned)
    crop_face(cleaned, landmarks, n_points=points)
    profiler = cProfile.Profile()
    start = time.perf_counter()
    profiler.runcall(crop_face, cleaned, landmarks, n_points=points)
    total = time.perf_counter() - start
    stats = pstats.Stats(profiler, stream=io.StringIO())
    rows = []
    for (path, line, func), (_, calls, tottime, cumtime, _) in stats.stats.items():
        where = f"{Path(path).parent.name}/{Path(path).name}:{line}({func})" if line else func
        rows.append((cumtime, tottime, calls, where))
    rows.sort(reverse=True)
    return dict(file=file, wall_seconds_profiled=total,
                heaviest=[dict(call=w, calls=c, cumulative_s=round(cum, 4), own_s=round(own, 4))
                          for cum, own, c, w in rows[1:top + 1]])


def baseline_tree(rev: str, files=OWNED) -> Path:
    """A temporary copy of the current packages with `files` (default: the stage modules) as at `rev`."""
    folder = Path(tempfile.mkdtemp(prefix="bench_canonize_baseline_"))
    for package in PACKAGES:
        shutil.copytree(REPO / package, folder / package, ignore=shutil.ignore_patterns("__pycache__"))
    for path in files:
        text = subprocess.run(["git", "-C", str(REPO), "show", f"{rev}:{path}"], check=True, capture_output=True,
                              text=True).stdout
        (folder / path).write_text(text)
    return folder


def run_baseline(rev: str, args) -> dict:
    """`measure` in a subprocess whose imports resolve to `baseline_tree(rev)`."""
    folder = baseline_tree(rev, [f for f in args.baseline_files.split(",") if f])
    try:
        env = dict(os.environ, PYTHONPATH=str(folder))
        command = [sys.executable, str(Path(__file__).resolve()), "--dataset", str(args.dataset), "--faces",
                   str(args.faces), "--repeats", str(args.repeats), "--points", str(args.points), "--space", args.space,
                   "--_measure-only", "--_root", str(folder)]
        done = subprocess.run(command, check=True, capture_output=True, text=True, env=env, cwd=folder)
        return json.loads(done.stdout)
    finally:
        shutil.rmtree(folder, ignore_errors=True)


def plot_bars(path: Path, versions: dict, cpu: dict | None = None) -> None:
    """Stacked horizontal bars of the stage times, one per version (seconds); `cpu` adds a CPU-seconds panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [("wall-clock seconds per face (median), N = 2500", versions)]
    if cpu:
        panels.append(("process CPU seconds per face, each stage alone (both cores summed)", cpu))
    fig, axes = plt.subplots(len(panels), 1, figsize=(9, len(panels) * (1.4 + 0.7 * len(versions))), squeeze=False)
    for k, (ax, (title, data)) in enumerate(zip(axes[:, 0], panels)):
        _stacked(ax, data, target=k == 0)   # the 1 s target is wall-clock
        ax.set_xlabel(title)
    axes[0, 0].set_title("canonization of one face: stage times")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _stacked(ax, data: dict, *, target: bool) -> None:
    colours = dict(zip(STAGES, ("#8dd3c7", "#ffffb3", "#bebada", "#fb8072", "#80b1d3")))
    labels = list(data)
    for row, label in enumerate(labels):
        left = 0.0
        for stage in STAGES:
            width = data[label].get(stage, 0.0)
            ax.barh(row, width, left=left, color=colours[stage], edgecolor="black", linewidth=0.5,
                    label=stage if row == 0 else None)
            if width > 0.12 * max(1.0, ax.get_xlim()[1] / 5):
                ax.text(left + width / 2, row, f"{width:.2f}", ha="center", va="center", fontsize=8)
            left += width
        ax.text(left + 0.03, row, f"{left:.2f} s", va="center", fontsize=9)
    if target:
        ax.axvline(TARGET_TOTAL_S, color="red", linestyle="--", linewidth=1)
        ax.text(TARGET_TOTAL_S, -0.5, " 1 s target", color="red", fontsize=8, va="bottom")
    ax.set_yticks(range(len(labels)), labels)
    ax.invert_yaxis()
    ax.legend(ncol=5, fontsize=7, loc="lower right")


def paper_stages() -> dict:
    """The paper's stage times summed onto our stages."""
    return {stage: sum(PAPER[k] for k in MAPPING[stage]) for stage in STAGES}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", type=Path, default=standard_dataset())
    parser.add_argument("--faces", type=int, default=6)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--space", default="r3")
    parser.add_argument("--matchers", default="moments,default", help="matchers to time (signature + one comparison)")
    parser.add_argument("--baseline-rev", default=None, help="git revision of the owned stage modules to compare")
    parser.add_argument("--plot", type=Path, default=None, help="timing-bar PNG to write")
    parser.add_argument("--profile-crop", action="store_true", help="cProfile breakdown of one crop_face")
    parser.add_argument("--accuracy", type=int, default=0, metavar="K",
                        help="on the first K faces: geodesic error vs exact MMP (fast and full), SMACOF single vs "
                             "double precision")
    parser.add_argument("--baseline-files", default=",".join(OWNED),
                        help="comma-separated modules taken from --baseline-rev (default: all the stage modules)")
    parser.add_argument("--_measure-only", dest="measure_only", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--_root", dest="root", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    require_dataset(args.dataset)
    if args.root:
        sys.path.insert(0, args.root)
    files = choose_scans(args.dataset, args.faces)
    if args.measure_only:
        json.dump(measure(args.dataset, files, repeats=args.repeats, points=args.points, space=args.space), sys.stdout)
        return 0

    load_start = list(os.getloadavg())
    versions = {}
    if args.baseline_rev:
        versions[f"before ({args.baseline_rev})"] = run_baseline(args.baseline_rev, args)
    versions["after (working tree)"] = measure(args.dataset, files, repeats=args.repeats, points=args.points,
                                               space=args.space)
    load_end = list(os.getloadavg())
    result = dict(load_average_start=load_start, load_average_end=load_end, cpu_count=os.cpu_count(),
                  space=args.space, n_points_target=args.points, dataset=str(args.dataset), files=files,
                  repeats=args.repeats, paper_seconds=PAPER, paper_on_our_stages=paper_stages(), versions=versions,
                  target_total_s=TARGET_TOTAL_S)
    after = versions["after (working tree)"]["median_seconds"]
    result["meets_target"] = after["total"] <= TARGET_TOTAL_S
    if args.matchers:
        result["matching"] = measure_matching(args.dataset, files, points=args.points, space=args.space,
                                              names=args.matchers.split(","))
    if args.profile_crop:
        result["crop_profile"] = profile_crop(args.dataset, files[0], points=args.points)
    if args.accuracy:
        result["accuracy"] = measure_accuracy(args.dataset, files[:args.accuracy], points=args.points)
    if args.plot:
        bars = {label: v["median_seconds"] for label, v in versions.items()}
        bars["paper (2.0 GHz P4)"] = paper_stages()
        plot_bars(args.plot, bars, {label: v["cpu_stage_seconds_median"] for label, v in versions.items()})
        result["plot"] = str(args.plot)

    labels = list(versions)
    print(f"load average {load_start[0]:.2f} -> {load_end[0]:.2f} ({os.cpu_count()} cores)", file=sys.stderr)
    print(f"{'stage':<14}" + "".join(f"{label[:22]:>24}" for label in labels) + "   paper (s)", file=sys.stderr)
    for stage in (*STAGES, "total"):
        cells = "".join(f"{versions[label]['median_seconds'].get(stage, float('nan')):>24.3f}" for label in labels)
        if stage == "total":
            paper = f"{sum(v for k, v in PAPER.items() if k != 'matching'):.2f} (sum of stages)"
        else:
            paper = " + ".join(f"{k} {PAPER[k]:.2f}" for k in MAPPING[stage])
        print(f"{stage:<14}{cells}   {paper}", file=sys.stderr)
    cells = "".join(f"{versions[label]['cpu_seconds_median']:>24.3f}" for label in labels)
    print(f"{'cpu canonize':<14}{cells}   (process CPU seconds of canonize(), both cores)", file=sys.stderr)
    print("process CPU seconds per stage, each stage run alone (median over faces):", file=sys.stderr)
    for stage in (*STAGES, "total"):
        cells = "".join(f"{versions[label]['cpu_stage_seconds_median'].get(stage, float('nan')):>24.3f}"
                        for label in labels)
        print(f"{'cpu ' + stage:<14}{cells}", file=sys.stderr)
    for name, m in result.get("matching", {}).items():
        print(f"match {name:<14} signature {m['signature_s'] * 1e3:.1f} ms, comparison {m['comparison_s'] * 1e3:.2f} ms "
              f"(paper matching < 5 ms)", file=sys.stderr)
    if "accuracy" in result:
        a = result["accuracy"]
        print(f"geodesics vs exact MMP, mean relative error: fast {a['mean_fast_vs_exact']:.4%}, full "
              f"{a['mean_full_vs_exact']:.4%}; SMACOF single vs double raw stress, worst relative difference "
              f"{a['max_smacof_relative_difference']:.2e}", file=sys.stderr)
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
