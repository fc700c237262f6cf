"""Benchmark: the face's orientation found from the mesh alone, on rotated and head-turned simulated scans; prints JSON.

Usage: python benchmarks/bench_orientation.py [--dataset DIR] [--scans 1000] [--turned 60] [--formats 0]
       [--seed 0] [--processes 1] [--out FILE]

rotated (``--scans N``): N scans of the standard dataset (drawn without
repetition while they last), each turned by a uniformly random rotation and
moved by up to 500 mm, with its frame statement removed; the first
``--formats K`` of them are also written in a random format (OBJ, STL, OFF,
GLB, VRML, PLY) and unit (mm, cm, m, in) and read back with
`facescan.geometry.mesh_formats.read_mesh`. Then
`facescan.recognition.orientation.estimate_orientation` -> apply -> clean ->
find_landmarks, and the landmarks are turned back into the original scan's
frame and compared with those today's pipeline finds on the original (camera
frame). A scan counts as found when nose tip and sellion are within 3 mm
(``nose_sellion``) and, for ``all``, the two mouth corners too.

turned (``--turned M``): M model faces (random identity, neutral / smile /
open mouth) scanned with the head turned 15, 30 or 45 degrees left, right, up
or down (yaw or pitch, before the virtual scan), then randomly rotated. The
reference is the same face scanned frontally through today's pipeline; both
are compared in the face model's frame (``X_model = (X_cam - t) @ R``).
The issue's targets: >= 99.5 % of the rotated scans, >= 97 % of the 30-45
degree turns.

Measured (``python3 benchmarks/bench_orientation.py --scans 120 --turned 5 --formats 20 --seed 2
--processes 2``): rotated 113 of 120 with nose tip and sellion within 3 mm (95 with the mouth
corners too; median errors 0.3 mm nose tip, 0.34 mm sellion), 1 refused by the scan check after
orientation; the 20 sent through formats and units 20 of 20; heads turned 15 degrees 5 of 5,
30 degrees 4 of 5, 45 degrees 0 of 5 (refused by the scan check or the landmarks' mouth window:
one side of the face is missing).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defaults import emit_json, require_dataset, standard_dataset

LANDMARKS = ("nose_tip", "sellion", "mouth_corners")
TOLERANCE_MM = 3.0
FORMATS = ("obj", "stl", "off", "glb", "wrl", "ply")
UNITS = ("mm", "cm", "m", "in")


def landmark_positions(surface) -> dict:
    """Today's pipeline up to the landmarks on a camera-frame surface: name -> (k, 3) mm."""
    from facescan.recognition.clean import clean
    from facescan.recognition.landmarks import find_landmarks

    found = find_landmarks(clean(surface))
    return {name: np.asarray(found.positions[name], dtype=np.float64).reshape(-1, 3) for name in LANDMARKS}


def errors_between(found: dict, reference: dict) -> dict:
    return {name: float(np.linalg.norm(found[name] - reference[name], axis=1).max()) for name in LANDMARKS}


def random_rotation(rng) -> np.ndarray:
    from scipy.spatial.transform import Rotation
    return Rotation.random(random_state=int(rng.integers(2 ** 31))).as_matrix()


def oriented_landmarks(surface) -> tuple[dict, object]:
    """Estimate the orientation of `surface`, find the landmarks there, return them in `surface`'s coordinates."""
    from facescan.recognition.orientation import estimate_orientation

    estimate = estimate_orientation(surface)
    positions = landmark_positions(estimate.apply(surface))
    return {name: estimate.to_input(p) for name, p in positions.items()}, estimate


def run_rotated(job) -> dict:
    """One rotated scan: the errors (mm) of its landmarks against the original's, or the failure."""
    path, seed, through_format = job
    from facescan.geometry.mesh_formats import UNIT_SCALE_MM, read_mesh, write_mesh
    from facescan.geometry.mesh_io import read_ply
    from facescan.geometry.surface import Surface

    rng = np.random.default_rng(seed)
    original = read_ply(path)
    record = {"file": Path(path).name, "seed": seed}
    try:
        reference = landmark_positions(original)
    except Exception as error:      # the original itself fails today: not the orientation's failure
        return dict(record, skipped=f"{type(error).__name__}: {error}")
    Q = random_rotation(rng)
    t = rng.uniform(-500.0, 500.0, 3)
    moved = Surface(original.vertices @ Q.T + t, original.faces, original.albedo, {"source": "bench"})
    scale = 1.0
    if through_format:
        fmt, unit = FORMATS[int(rng.integers(len(FORMATS)))], UNITS[int(rng.integers(len(UNITS)))]
        if fmt == "ply":
            unit = "mm"
        record.update(format=fmt, unit=unit)
        with tempfile.TemporaryDirectory() as folder:
            file = write_mesh(moved, Path(folder) / f"scan.{fmt}", units=unit)
            moved = read_mesh(file)
        moved.meta.pop("frame", None)
        scale = moved.meta["input_units"]["scale_to_mm"] / UNIT_SCALE_MM[unit if fmt != "glb" else "m"]
    start = time.perf_counter()
    try:
        found, estimate = oriented_landmarks(moved)
    except Exception as error:
        return dict(record, failed=f"{type(error).__name__}: {error}")
    record["seconds"] = time.perf_counter() - start
    back = {name: ((p / scale) - t) @ Q for name, p in found.items()}
    record["errors_mm"] = errors_between(back, reference)
    record.update(method=estimate.method, confidence=estimate.confidence)
    return record


def run_turned(job) -> dict:
    """One head turned before the scan: its landmarks (model frame) against the frontal scan's."""
    index, seed, axis, degrees = job
    from facescan.geometry.surface import Surface
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import (
        CAVITY_REGIONS,
        SPECULAR_REGIONS,
        ground_truth_landmarks,
    )
    from facescan.sim.face_model import FaceModel
    from facescan.sim.range_scanner import ScannerConfig, make_pose, scan_face

    model = FaceModel.load()
    rng = np.random.default_rng(seed)
    identity = rng.normal(0.0, 1.0, 40)
    expression = [{}, {"mouthSmile_L": 0.7, "mouthSmile_R": 0.7}, {"jawOpen": 0.5}][index % 3]
    vertices = model.shape(identity, expression)
    config = ScannerConfig()
    albedo = subject_albedo(model, seed)

    def scan(yaw, pitch):
        pose = make_pose(yaw, pitch, 0.0, config=config)
        grid = scan_face(vertices, model.triangles, albedo, rng=np.random.default_rng(seed + 1), config=config,
                         pose=pose, no_return=model.region_mask(*CAVITY_REGIONS),
                         specular=model.region_mask(*SPECULAR_REGIONS))
        return grid.to_surface(), pose

    def to_model(points, pose):
        return (points - pose.t) @ pose.R

    record = {"index": index, "seed": seed, "axis": axis, "degrees": degrees}
    frontal, frontal_pose = scan(0.0, 0.0)
    try:
        reference = {k: to_model(v, frontal_pose) for k, v in landmark_positions(frontal).items()}
    except Exception as error:
        return dict(record, skipped=f"{type(error).__name__}: {error}")
    turned, pose = scan(degrees if axis == "yaw" else 0.0, degrees if axis == "pitch" else 0.0)
    Q = random_rotation(rng)
    moved = Surface(turned.vertices @ Q.T, turned.faces, turned.albedo, {"source": "bench"})
    start = time.perf_counter()
    try:
        found, estimate = oriented_landmarks(moved)
    except Exception as error:
        return dict(record, failed=f"{type(error).__name__}: {error}")
    record["seconds"] = time.perf_counter() - start
    back = {k: to_model(v @ Q, pose) for k, v in found.items()}
    record["errors_mm"] = errors_between(back, reference)
    truth = ground_truth_landmarks(model, vertices, pose)
    record["nose_tip_vs_truth_mm"] = float(np.linalg.norm(back["nose_tip"][0] - to_model(np.array(truth["nose_tip"]),
                                                                                        pose)))
    record.update(method=estimate.method, confidence=estimate.confidence)
    return record


def summarize(records: list, label: str) -> dict:
    done = [r for r in records if "errors_mm" in r]
    failed = [r for r in records if "failed" in r]
    counted = len(done) + len(failed)
    if counted == 0:
        return {"n": 0}
    errors = {name: np.array([r["errors_mm"][name] for r in done]) for name in LANDMARKS}
    nose_sellion = sum(r["errors_mm"]["nose_tip"] <= TOLERANCE_MM and r["errors_mm"]["sellion"] <= TOLERANCE_MM
                       for r in done)
    every = sum(all(r["errors_mm"][n] <= TOLERANCE_MM for n in LANDMARKS) for r in done)
    out = {"n": counted, "skipped_reference_failed": len(records) - counted, "failed": len(failed),
           "found_nose_sellion_within_3mm": round(nose_sellion / counted, 4),
           "found_all_within_3mm": round(every / counted, 4),
           "error_mm": {name: {"median": round(float(np.median(e)), 2), "p95": round(float(np.percentile(e, 95)), 2),
                               "max": round(float(e.max()), 2)} for name, e in errors.items() if len(e)},
           "seconds_median": round(float(np.median([r["seconds"] for r in done])), 3) if done else None,
           "failures": [{k: r.get(k) for k in ("file", "index", "axis", "degrees", "format", "unit", "failed")}
                        for r in failed][:10],
           "worst": sorted(({k: r.get(k) for k in ("file", "index", "axis", "degrees", "seed", "format", "unit")}
                            | {"errors_mm": {n: round(v, 2) for n, v in r["errors_mm"].items()}} for r in done),
                           key=lambda r: -max(r["errors_mm"].values()))[:5]}
    print(f"{label}: {out['found_nose_sellion_within_3mm']:.3f} nose+sellion, {out['found_all_within_3mm']:.3f} all, "
          f"{len(failed)} failed of {counted}", file=sys.stderr)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(standard_dataset()))
    parser.add_argument("--scans", type=int, default=1000)
    parser.add_argument("--turned", type=int, default=60, help="turned heads per angle (15, 30, 45)")
    parser.add_argument("--formats", type=int, default=0, help="rotated scans also sent through a random format")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    results = {"benchmark": "orientation", "tolerance_mm": TOLERANCE_MM,
               "targets": {"rotated": 0.995, "turned_30_45": 0.97}}
    pool = ProcessPoolExecutor(args.processes) if args.processes > 1 else None
    run = (lambda f, jobs: list(pool.map(f, jobs, chunksize=2))) if pool else (lambda f, jobs: [f(j) for j in jobs])
    start = time.perf_counter()
    if args.scans:
        files = sorted(str(p) for p in require_dataset(args.dataset).glob("s*_e*.ply"))
        picks = np.concatenate([rng.permutation(len(files)) for _ in range(args.scans // len(files) + 1)])[:args.scans]
        jobs = [(files[i], int(rng.integers(2 ** 31)), k < args.formats) for k, i in enumerate(picks)]
        rotated = run(run_rotated, jobs)
        results["rotated"] = summarize(rotated, "rotated")
        if args.formats:
            results["rotated_through_formats"] = summarize([r for r in rotated if "format" in r], "formats")
    if args.turned:
        jobs = [(k, int(rng.integers(2 ** 31)), axis, sign * degrees)
                for degrees in (15.0, 30.0, 45.0) for k in range(args.turned)
                for axis, sign in [(("yaw", "pitch")[k % 2], (1, -1)[(k // 2) % 2])]]
        turned = run(run_turned, jobs)
        by_angle = {}
        for degrees in (15.0, 30.0, 45.0):
            by_angle[f"{degrees:g}"] = summarize([r for r in turned if abs(r["degrees"]) == degrees], f"turned {degrees:g}")
        results["turned"] = by_angle
        results["turned_30_45"] = summarize([r for r in turned if abs(r["degrees"]) >= 30.0], "turned 30-45")
    results["wall_seconds"] = round(time.perf_counter() - start, 1)
    results["command"] = "python3 benchmarks/bench_orientation.py " + " ".join(argv if argv is not None else sys.argv[1:])
    emit_json(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
