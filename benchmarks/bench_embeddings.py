"""Benchmark: geodesic accuracy and speed, SMACOF, and S^3 / S^2 embeddings on ICT face crops; prints JSON.

Usage: nice -n 10 python benchmarks/bench_embeddings.py [--cache out/bench/embeddings] [--radii 50,75,90,100,150,200,inf]
       [--baseline-rev REV] [--dataset out/datasets/db30 --real 3]

Face crops: the ICT model (subjects drawn from fixed seeds, one neutral and two with
expressions), its narrow face area within 90 mm (Euclidean) of the nose tip, the largest
connected piece, isotropically remeshed (gpytoolbox.remesh_botsch) to about 1000 and 2500
vertices. The exact reference (pygeodesic's MMP, one source at a time: minutes per crop)
is computed once and cached in --cache. Errors are mean relative errors over all pairs
i != j of the symmetrised matrices. Times are wall-clock seconds, best of --repeat runs,
after a warm-up that compiles the numba kernels; ``cpu_seconds`` (time.process_time, all
threads) is the work done, the figure to compare on a shared machine (the load average is
reported at the start and the end).

--baseline-rev REV times the geodesics, SMACOF and S^3 modules as they were at git revision
REV (extracted with ``git show`` into a temporary package) beside the current ones, on the
same inputs: the before/after table. --real N adds N scans of --dataset, cropped by the
project's pipeline (``facescan.recognition.canonize.crop_scan``, N = 2500), with geodesic errors
against exact MMP distances from a sample of sources (all pairs would take minutes each).
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.defaults import output_dir, standard_dataset  # noqa: E402

from facescan.geometry.surface import Surface  # noqa: E402
from facescan.recognition import geodesics, smacof, spherical  # noqa: E402

CROPS = {  # name: (row of default_rng(0).normal(size=(3, 20)) as identity weights, expression, target vertices)
    "c1000": (2, {"browInnerUp_L": 0.6, "browInnerUp_R": 0.6}, 1000),
    "a2500": (0, None, 2500),
    "b2500": (1, {"jawOpen": 0.4, "mouthSmile_L": 0.5}, 2500),
}
CROP_RADIUS_MM = 90.0


def make_crop(model, row, expression, target_n):
    """(vertices (n, 3) mm, faces (m, 3), nose-tip index) of an isotropically remeshed face crop."""
    import gpytoolbox as gp

    from facescan.geometry.topology import face_components

    w = np.random.default_rng(0).normal(size=(3, 20))[row]
    V = model.shape(w, expression)
    F = model.triangles[(model.triangles <= model.narrow_face_last_vertex).all(axis=1)]
    nose = V[model.nose_tip_vertex]
    F = F[(np.linalg.norm(V - nose, axis=1) < CROP_RADIUS_MM)[F].all(axis=1)]
    # The largest connected piece (the ball also catches bits of the eyelids), compacted.
    piece = Surface(V, F)
    _, label = face_components(piece)
    piece = piece.submesh(label == np.bincount(label[F.ravel()]).argmax())
    V, F = piece.vertices, piece.faces
    area = 0.5 * gp.doublearea(V, F).sum()
    h = math.sqrt(4 * area / math.sqrt(3) / (2 * target_n))
    for _ in range(3):
        U, G = gp.remesh_botsch(V, F.astype(np.int32), i=15, h=h)
        if abs(len(U) - target_n) < 0.05 * target_n:
            break
        h *= math.sqrt(len(U) / target_n)
    return U, G.astype(np.int64), int(np.argmin(np.linalg.norm(U - nose, axis=1)))


def exact_distances(V, F):
    import pygeodesic.geodesic as pyg
    algorithm = pyg.PyGeodesicAlgorithmExact(V, F.astype(np.int32))
    D = np.array([algorithm.geodesicDistances(np.array([i]), None)[0] for i in range(len(V))])
    return 0.5 * (D + D.T)


def load_crops(cache: Path):
    from facescan.sim.face_model import FaceModel
    crops = {}
    model = None
    for name, (seed, expression, target) in CROPS.items():
        path = cache / f"bench_crop_{name}.npz"
        if not path.is_file():
            model = model or FaceModel.load()
            V, F, nose = make_crop(model, seed, expression, target)
            print(f"[bench] exact MMP geodesics for {name} ({len(V)} vertices), cached in {path} ...", file=sys.stderr)
            t = time.perf_counter()
            E = exact_distances(V, F)
            np.savez(path, vertices=V, faces=F, nose=nose, exact=E, exact_seconds=time.perf_counter() - t)
        with np.load(path, allow_pickle=False) as data:
            crops[name] = dict(vertices=data["vertices"], faces=data["faces"], nose=int(data["nose"]),
                               exact=data["exact"], exact_seconds=float(data["exact_seconds"]))
    return crops


CPU = {}  # id(result) -> CPU seconds (all threads) of the best run


def best_time(function, repeat):
    """(best wall seconds, value); the CPU seconds of that run (all threads) go to CPU[id(value)].

    On a shared machine the wall time is inflated by other jobs; CPU time is the work done.
    """
    best, value = math.inf, None
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        candidate = function()
        wall, cpu = time.perf_counter() - t, time.process_time() - c
        if wall < best:
            best, value = wall, candidate
            CPU[id(value)] = cpu
    return best, value


def cpu_of(value):
    return round(CPU.get(id(value), math.nan), 3)


def bench_geodesics(crops, repeat):
    rows = {}
    for name, crop in crops.items():
        surface = Surface(crop["vertices"], crop["faces"])
        seconds, D = best_time(lambda: geodesics.all_pairs(surface), repeat)
        E = crop["exact"]
        off = ~np.eye(len(E), dtype=bool)
        rel = np.abs(D - E)[off] / E[off]
        rows[name] = dict(n=len(E), seconds=round(seconds, 3), cpu_seconds=cpu_of(D), mean_relative_error=float(rel.mean()),
                          median_relative_error=float(np.median(rel)), p99_relative_error=float(np.percentile(rel, 99)),
                          mean_signed_relative_error=float(((D - E)[off] / E[off]).mean()),
                          exact_mmp_seconds=round(crop["exact_seconds"], 1))
        crop["fmm"] = D
    return rows


def bench_smacof(D, repeat):
    t40, e40 = best_time(lambda: smacof.embed_euclidean(D, iterations=40), repeat)
    tc, ec = best_time(lambda: smacof.embed_euclidean(D, iterations=2000, tol=1e-6), 1)
    init = smacof.classical_mds(D, dim=3)
    t_init, _ = best_time(lambda: smacof.classical_mds(D, dim=3), repeat)
    t40_only, e40_only = best_time(lambda: smacof.embed_euclidean(D, iterations=40, init=init), repeat)
    return dict(n=len(D), iterations_40=dict(seconds=round(t40, 3), cpu_seconds=cpu_of(e40),
                                             seconds_without_init=round(t40_only, 3),
                                             cpu_seconds_without_init=cpu_of(e40_only),
                                             classical_mds_seconds=round(t_init, 3), stress=e40.stress),
                to_convergence=dict(tol=1e-6, iterations=ec.iterations, converged=ec.converged,
                                    seconds=round(tc, 3), cpu_seconds=cpu_of(ec), stress=ec.stress,
                                    stress_d=ec.stress_d)), ec


def bench_s3(D, radii, r3_converged, r3_40):
    rows = []
    for radius in radii:
        if math.isinf(radius):
            rows.append(dict(radius="inf", stress=r3_converged.stress, stress_d=r3_converged.stress_d,
                             iterations=r3_converged.iterations, converged=r3_converged.converged,
                             seconds=None, note="R^3 SMACOF to tol 1e-6"))
            continue
        seconds, e = best_time(lambda: spherical.embed_s3(D, radius=radius, init=r3_converged.points), 1)
        rows.append(dict(radius=radius, stress=e.stress, stress_d=e.stress_d, iterations=e.iterations,
                         chordal_steps=e.meta["chordal_steps"], evaluations=e.meta["evaluations"],
                         converged=e.converged, seconds=round(seconds, 3), cpu_seconds=cpu_of(e),
                         ratio_to_r3_converged=e.stress / r3_converged.stress,
                         ratio_to_r3_40_iterations=e.stress / r3_40.stress))
    return rows


BASELINE_MODULES = ("geodesics", "smacof", "spherical")


def load_baseline(rev: str):
    """The embedding modules at git revision `rev`, importable side by side with the current ones."""
    repo = Path(__file__).resolve().parents[1]
    folder = Path(tempfile.mkdtemp(prefix="bench_baseline_"))
    package = folder / "baseline_recognition"
    package.mkdir()
    (package / "__init__.py").write_text("")
    for name in BASELINE_MODULES:
        text = subprocess.run(["git", "-C", str(repo), "show", f"{rev}:recognition/{name}.py"], check=True,
                              capture_output=True, text=True).stdout
        text = text.replace("from facescan.recognition.smacof", "from baseline_recognition.smacof")
        (package / f"{name}.py").write_text(text)
    sys.path.insert(0, str(folder))
    return {name: importlib.import_module(f"baseline_recognition.{name}") for name in BASELINE_MODULES}


def timed(function):
    """(wall seconds, CPU seconds of all threads, value) of one call."""
    t, c = time.perf_counter(), time.process_time()
    value = function()
    return time.perf_counter() - t, time.process_time() - c, value


def compare_versions(surface, versions, *, exact_rows=None, sources=None, radius=90.0):
    """Per version: all_pairs, 40 SMACOF iterations (default init) and one S^3 embedding (default init)."""
    out = {}
    for label, mods in versions.items():
        geo, sm, sph = mods["geodesics"], mods["smacof"], mods["spherical"]
        wall, cpu, D = timed(lambda: geo.all_pairs(surface))
        row = dict(n=len(D), all_pairs=dict(seconds=round(wall, 3), cpu_seconds=round(cpu, 3)))
        if exact_rows is not None:
            E = exact_rows
            mask = E > 0
            rel = np.abs(D[sources] - E)[mask] / E[mask]
            row["all_pairs"].update(mean_relative_error=float(rel.mean()),
                                    p99_relative_error=float(np.percentile(rel, 99)), error_sources=len(sources))
        wall, cpu, e = timed(lambda: sm.embed_euclidean(D, iterations=40))
        row["smacof_40"] = dict(seconds=round(wall, 3), cpu_seconds=round(cpu, 3), stress=e.stress)
        wall, cpu, e = timed(lambda: sph.embed_s3(D, radius=radius))
        row[f"s3_radius_{radius:g}"] = dict(seconds=round(wall, 3), cpu_seconds=round(cpu, 3), stress=e.stress,
                                           stress_d=e.stress_d, iterations=e.iterations, converged=e.converged,
                                           evaluations=e.meta.get("evaluations"))
        out[label] = row
    return out


def real_crops(dataset: Path, count: int):
    """`count` db30 scans (different subjects, varied expressions) cropped by the project's pipeline at N = 2500."""
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import crop_scan
    manifest = json.loads((dataset / "manifest.json").read_text())
    scans = manifest["scans"]
    picked = [scans[(k * 7 * 27 + 3 * k) % len(scans)] for k in range(count)]
    crops = []
    for scan in picked:
        surface = read_ply(dataset / scan["file"])
        crop, _ = crop_scan(surface, n_points=2500)
        crops.append((scan["file"], scan.get("expression"), crop.surface))
    return crops


def exact_rows_from(surface, sources):
    import pygeodesic.geodesic as pyg
    algorithm = pyg.PyGeodesicAlgorithmExact(np.asarray(surface.vertices, dtype=np.float64),
                                             np.asarray(surface.faces, dtype=np.int32))
    return np.array([algorithm.geodesicDistances(np.array([int(i)]), None)[0] for i in sources])


def bench_before_after(crops, versions, dataset, n_real, n_sources):
    rows = {}
    for name in ("a2500", "b2500"):
        crop = crops[name]
        surface = Surface(crop["vertices"], crop["faces"])
        sources = np.arange(len(crop["exact"]))
        rows[name] = compare_versions(surface, versions, exact_rows=crop["exact"], sources=sources)
        print(f"[bench] before/after on {name} done", file=sys.stderr)
    if n_real > 0:
        for file, expression, surface in real_crops(dataset, n_real):
            sources = np.random.default_rng(0).choice(len(surface.vertices), size=n_sources, replace=False)
            E = exact_rows_from(surface, sources)
            row = compare_versions(surface, versions, exact_rows=E, sources=sources)
            rows[f"{file} ({expression})"] = row
            print(f"[bench] before/after on {file} done", file=sys.stderr)
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cache", default=str(output_dir("embeddings")), help="folder for crops and exact reference distances")
    parser.add_argument("--radii", default="50,75,90,100,150,200,inf")
    parser.add_argument("--repeat", type=int, default=2)
    parser.add_argument("--baseline-rev", default=None,
                        help="git revision whose geodesics/smacof/spherical modules are timed beside the current ones")
    parser.add_argument("--dataset", default=str(standard_dataset()), help="dataset folder for --real")
    parser.add_argument("--real", type=int, default=3, help="number of real pipeline crops in the before/after table")
    parser.add_argument("--error-sources", type=int, default=16,
                        help="sources of exact MMP rows used for the geodesic error on real crops")
    parser.add_argument("--skip-sweep", action="store_true", help="only the before/after table")
    args = parser.parse_args()
    load_start = os.getloadavg()
    cache = Path(args.cache)
    cache.mkdir(parents=True, exist_ok=True)
    radii = [math.inf if r.strip() == "inf" else float(r) for r in args.radii.split(",")]
    crops = load_crops(cache)

    # Warm-up: compile (or load cached) numba kernels on a small problem.
    small = crops["c1000"]
    geodesics.distances_from(Surface(small["vertices"], small["faces"]), [0, 1])
    Dw = small["exact"][:60, :60]
    smacof.embed_euclidean(Dw, iterations=3)
    spherical.embed_s3(Dw, radius=90.0, iterations=3)
    spherical.embed_s2(Dw, radius=90.0, anchor=0, iterations=3)

    import numba
    result = dict(machine_note="wall times are upper bounds when the cores are shared with other jobs; "
                               "cpu_seconds sums all threads", numba_threads=numba.get_num_threads(),
                  crop=f"ICT narrow face within {CROP_RADIUS_MM:g} mm of the nose tip, isotropic remesh",
                  load_average_start=[round(x, 2) for x in load_start])
    versions = {"current": dict(geodesics=geodesics, smacof=smacof, spherical=spherical)}
    if args.baseline_rev:
        versions = {f"baseline {args.baseline_rev}": load_baseline(args.baseline_rev), **versions}
        base = versions[f"baseline {args.baseline_rev}"]
        base["geodesics"].distances_from(Surface(small["vertices"], small["faces"]), [0, 1])
        base["smacof"].embed_euclidean(Dw, iterations=3)
        base["spherical"].embed_s3(Dw, radius=90.0, iterations=3)
    result["before_after"] = bench_before_after(crops, versions, Path(args.dataset), args.real, args.error_sources)
    if args.skip_sweep:
        result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
        json.dump(result, sys.stdout, indent=2)
        print()
        return 0
    result["geodesics"] = bench_geodesics(crops, args.repeat)
    print("[bench] geodesics done", file=sys.stderr)
    embeddings = {}
    for name in ("a2500", "b2500"):
        D = crops[name]["fmm"]
        smacof_row, r3 = bench_smacof(D, args.repeat)
        r3_40 = smacof.embed_euclidean(D, iterations=40)
        s3_rows = bench_s3(D, radii, r3, r3_40)
        s2_seconds, s2 = best_time(lambda: spherical.embed_s2(D, radius=90.0, anchor=crops[name]["nose"]), 1)
        r2 = smacof.embed_euclidean(D, dim=2, iterations=2000, tol=1e-6)
        embeddings[name] = dict(
            smacof=smacof_row, s3=s3_rows,
            s2_radius_90=dict(stress=s2.stress, raw_stress=s2.raw_stress, iterations=s2.iterations,
                              converged=s2.converged, seconds=round(s2_seconds, 3), cpu_seconds=cpu_of(s2),
                              r2_converged_stress=r2.stress))
        print(f"[bench] embeddings of {name} done", file=sys.stderr)
    result["embeddings"] = embeddings
    result["load_average_end"] = [round(x, 2) for x in os.getloadavg()]
    result["stress_note"] = ("stress = sum (d - delta)^2 / sum delta^2 (same denominator for every space); "
                             "stress_d = sum (d - delta)^2 / sum d^2 (paper eq. 4/12, the S^3 objective)")
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
