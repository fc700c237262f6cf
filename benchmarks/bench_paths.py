"""Do the two acquisition paths agree? Mitsuba coded-light scans identified against a virtual-scanner gallery.

The same simulated subjects (`facescan.sim.dataset.plan_subjects`, i.e. `facescan.sim.subjects.draw_subject`
seeds) are scanned twice:

- by the *virtual range scanner* (`facescan.sim.dataset.scan_expression`: 640x480, fx = 700 px, nose
  at 600 mm, ~0.86 mm/px, a random small head pose, its defect model), and
- by the *Mitsuba coded-light rig* (`facescan.sim.mitsuba_rig.scan_subject`: frames rendered for real,
  decoded and triangulated by `facescan.acquisition.reconstruct.reconstruct`; the rig's own
  `RigGeometry`: 28 deg vertical field of view, subject at 640 mm, ~0.67 mm/px at 640x480,
  frontal pose).

Both go through the same canonization stages (`facescan.recognition.canonize`: clean -> landmarks ->
crop -> geodesics -> R^3 SMACOF, composed as `canonize` does, with the crop shared by the R^3
form and the rigid baseline, whose form is the crop itself). Then:

- ``forward``: Mitsuba probes (every expression) against the virtual-scanner neutral gallery;
- ``reverse``: virtual-scanner probes against the Mitsuba neutral gallery;
- ``within_virtual`` / ``within_mitsuba``: each path against itself, for scale;

each with the default R^3 matcher (`facescan.recognition.matchers.default_matcher('r3')`) and the
rigid baseline (``rigid-icp``): rank-1 correct per probe, the dissimilarity to the subject's
own gallery entry and to the nearest other subject, and their ratio (margin).

The surface check compares the two neutral scans of one subject directly: the Mitsuba crop is
aligned to the virtual-scanner crop by trimmed point-to-plane ICP (started from the landmark
frames), giving the ICP RMS (mm), nearest-vertex and tangent-plane distance percentiles, and how far
the ICP transform is from the true relative pose (both scans' head poses are known). Landmark
errors against the model's ground truth, crop size and mean geodesic distance per path
diagnose where the paths would part (scale, crop, landmarks, albedo).

    nice -n 10 python benchmarks/bench_paths.py --subjects 4 \
        --expressions neutral,smile_mild,jaw_open_half --resolution 640x480 --out out/bench/paths

Prints JSON (also written to OUT/paths.json).

Measured by `python3 benchmarks/bench_paths.py --subjects 5 --out DIR` (neutral, smile_mild, jaw_open_half,
640x480, spp 4, N = 2500):
neutral crops of one subject from the two paths are 0.14-0.21 mm ICP RMS apart (tangent-plane median
0.05 mm), and the ICP recovers the true relative pose within 0.08 deg / 0.13 mm. rigid-icp gets 15/15
forward and 15/15 reverse (own / nearest-other ratio <= 0.72). The default R^3 matcher gets 12/15 and
13/15: all misses are one subject whose virtual-scanner closed-mouth lip cut is short (14-19 crop
vertices against 34-56). The grazing-angle dropout in the lip groove cuts the traced slit short, and
within the virtual path alone it misses the same way.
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

from facescan.acquisition.reconstruct import reconstruct  # noqa: E402
from facescan.errors import FacescanError  # noqa: E402
from facescan.recognition.canonize import StageTimer, assemble_form, crop_scan, embed_stage, geodesics_stage  # noqa: E402
from facescan.geometry.measures import vertex_normals  # noqa: E402
from facescan.recognition.icp import IcpTarget, icp  # noqa: E402
from facescan.recognition.matchers import default_matcher, dissimilarity_matrix, get_matcher  # noqa: E402

MATCHER_NAMES = (default_matcher("r3"), default_matcher("rigid"))


# ------------------------------------------------------------------ the two acquisition paths
def virtual_scan(model, planned, expression_name: str, *, seed: int):
    """Scan `planned` (a `facescan.sim.dataset.PlannedSubject`) with the virtual range scanner.

    Returns (Surface mm camera frame, manifest-style record with 'pose' and 'landmarks', seconds).
    """
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import scan_expression
    from facescan.sim.range_scanner import ScannerConfig
    from facescan.sim.subjects import standard_expressions

    table = {e.name: (i, e) for i, e in enumerate(standard_expressions())}
    index, expression = table[expression_name]
    start = time.perf_counter()
    albedo = subject_albedo(model, planned.subject.seed)
    surface, record = scan_expression(model, planned, index, expression, albedo, seed=seed, config=ScannerConfig())
    return surface, record, time.perf_counter() - start


def mitsuba_scan(rig, subject_seed: int, expression_name: str, out_dir: Path, *, seed: int):
    """Scan one subject with the Mitsuba rig into `out_dir` and reconstruct it.

    Returns (Surface mm camera frame, reconstruction report, capture meta (subject info, timings)).
    """
    from facescan.sim.mitsuba_rig import scan_subject

    capture = scan_subject(out_dir, subject_seed=subject_seed, expression=expression_name,
                           resolution=rig.geometry.camera_size, projector=rig.geometry.projector_size,
                           seed=seed, rig=rig, overwrite=True)
    meta = json.loads((capture / "capture.json").read_text())["meta"]
    surface, report = reconstruct(capture)
    return surface, report, meta


def canonical_forms(surface, *, n_points: int):
    """The R^3 canonical form and the rigid form (the crop) of one scan, sharing one crop.

    The same stages `facescan.recognition.canonize.canonize` composes (clean, landmarks, crop,
    geodesics, embed with SMACOF's default budget), timed by stage.

    Returns (r3 form, rigid form, Landmarks of the cleaned surface, FaceCrop, stage seconds, mean geodesic mm).
    """
    timer = StageTimer()
    crop, landmarks = crop_scan(surface, n_points=n_points, timer=timer)
    distances = timer.run("geodesics", geodesics_stage, crop.surface)
    mean_geodesic = float(distances.mean())
    embedding = timer.run("embed", embed_stage, distances, space="r3", radius=math.inf)
    del distances
    r3 = assemble_form(crop, landmarks, embedding, space="r3", radius=math.inf, timings=dict(timer.timings),
                       source_meta=dict(surface.meta))
    rigid = assemble_form(crop, landmarks, None, space="rigid", radius=math.inf, timings=dict(timer.timings),
                          source_meta=dict(surface.meta))
    return r3, rigid, landmarks, crop, dict(timer.timings), mean_geodesic


# ------------------------------------------------------------------ measurements
def landmark_errors(model, identity, weights: dict, pose_dict: dict, landmarks) -> dict:
    """Distance (mm) of the found nose tip and sellion from the model's true ones in the scan frame."""
    from facescan.sim.dataset import ground_truth_landmarks
    from facescan.sim.range_scanner import Pose

    pose = Pose(R=np.array(pose_dict["R"]), t=np.array(pose_dict["t_mm"]))
    truth = ground_truth_landmarks(model, model.shape(identity, weights), pose)
    return {name: float(np.linalg.norm(np.asarray(landmarks.positions[name]) - np.asarray(truth[name])))
            for name in ("nose_tip", "sellion")}


def surface_difference(crop_m, lm_m, pose_m: dict, crop_v, lm_v, pose_v: dict) -> dict:
    """How far the Mitsuba neutral crop is from the virtual-scanner one after rigid alignment.

    ICP (trimmed 90 %, point-to-plane) of the Mitsuba crop onto the virtual crop, started from the
    landmark frames (nose tips matched). Returns the trimmed ICP RMS, untrimmed nearest-neighbour
    distance percentiles (mm), and the ICP transform's deviation from the true relative pose
    ``pose_v o pose_m^-1`` (degrees; mm at the true nose tip), which would expose a unit, frame or
    handedness slip between the paths.
    """
    src = crop_m.surface.vertices
    dst = crop_v.surface.vertices
    target = IcpTarget.build(dst, vertex_normals(dst, crop_v.surface.faces))
    r0 = lm_v.frame.T @ lm_m.frame
    t0 = np.asarray(lm_v.positions["nose_tip"]) - r0 @ np.asarray(lm_m.positions["nose_tip"])
    fit = icp(src, target, rotation=r0, translation=t0, iterations=60, trim=0.9)
    moved = src @ fit.rotation.T + fit.translation
    nn, idx = target.tree.query(moved)
    # Distance to the nearest target vertex's tangent plane: free of the ~2 mm remeshing spacing.
    plane = np.abs(np.einsum("ij,ij->i", moved - dst[idx], target.normals[idx]))
    Rm, tm = np.array(pose_m["R"]), np.array(pose_m["t_mm"])
    Rv, tv = np.array(pose_v["R"]), np.array(pose_v["t_mm"])
    R_true = Rv @ Rm.T
    t_true = tv - R_true @ tm
    cos = np.clip((np.trace(fit.rotation @ R_true.T) - 1) / 2, -1, 1)
    nose = np.asarray(lm_m.positions["nose_tip"])
    return {"icp_rms_mm": fit.rms, "icp_iterations": int(fit.iterations),
            "nn_median_mm": float(np.median(nn)), "nn_p95_mm": float(np.percentile(nn, 95)),
            "plane_median_mm": float(np.median(plane)), "plane_p95_mm": float(np.percentile(plane, 95)),
            "pose_rotation_error_deg": float(np.degrees(np.arccos(cos))),
            "pose_error_at_nose_mm": float(np.linalg.norm((fit.rotation @ nose + fit.translation)
                                                          - (R_true @ nose + t_true))),
            "n_source": int(len(src)), "n_target": int(len(dst))}


def identification(D: np.ndarray, probe_subjects, gallery_subjects, probe_labels) -> dict:
    """Rank-1 results of a (P, G) dissimilarity matrix, with own vs nearest-other dissimilarities."""
    gallery_subjects = np.asarray(gallery_subjects)
    rows = []
    for i, (subject, label) in enumerate(zip(probe_subjects, probe_labels)):
        own = float(D[i, gallery_subjects == subject].min())
        others = D[i, gallery_subjects != subject]
        nearest = float(others.min()) if others.size else math.nan
        best = int(gallery_subjects[int(np.argmin(D[i]))])
        rows.append({"probe": label, "subject": int(subject), "rank1": best, "correct": best == subject,
                     "own": own, "nearest_other": nearest, "ratio": own / nearest if nearest else math.nan})
    correct = sum(r["correct"] for r in rows)
    ratios = [r["ratio"] for r in rows]
    return {"rank1_correct": int(correct), "n_probes": len(rows), "rank1_rate": correct / max(len(rows), 1),
            "worst_ratio": float(max(ratios)) if ratios else math.nan, "probes": rows}


# ------------------------------------------------------------------ the benchmark
def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise FacescanError(f"--resolution must be WIDTHxHEIGHT, e.g. 640x480; got {text!r}") from None
    return w, h


def checked_expressions(text: str) -> list[str]:
    """The comma-separated expression names, 'neutral' first; FacescanError unless all are standard and neutral is one."""
    from facescan.sim.subjects import standard_expressions

    known = [e.name for e in standard_expressions()]
    expressions = [e.strip() for e in text.split(",") if e.strip()]
    unknown = [e for e in expressions if e not in known]
    if unknown or "neutral" not in expressions:
        raise FacescanError(f"--expressions must include 'neutral' and name standard expressions; unknown: {unknown}")
    return ["neutral"] + [e for e in expressions if e != "neutral"]


def scan_record(path: str, planned, expression: str, *, model, rig, matchers: dict, out: Path, args) -> dict:
    """Scan one subject's expression by one path and canonize it: the record of the JSON's `scans`.

    The signatures, landmarks and crop ride along under ``_objects`` (dropped before the JSON is written);
    a scan that fails to canonize has ``error`` instead.
    """
    label = f"{path}:s{planned.index}:{expression}"
    print(f"[bench_paths] {label}", file=sys.stderr, flush=True)
    rec = {"label": label, "path": path, "subject": planned.index, "subject_seed": planned.subject.seed,
           "expression": expression}
    t = time.perf_counter()
    if path == "virtual":
        surface, record, seconds = virtual_scan(model, planned, expression, seed=args.seed)
        pose, weights = record["pose"], record["weights"]
        rec["timings"] = {"scan": seconds}
    else:
        cap_dir = out / "captures" / f"s{planned.index:02d}_{expression}"
        surface, report, meta = mitsuba_scan(rig, planned.subject.seed, expression, cap_dir, seed=args.seed)
        pose, weights = meta["subject"]["pose"], meta["subject"]["weights"]
        rec["timings"] = {"render": meta["timings_s"]["render"], **{
            k: report["timings"][k] for k in ("read", "decode", "triangulate", "mesh") if k in report["timings"]}}
        rec["reconstruction"] = {k: report.get(k) for k in (
            "valid_fraction", "object_valid_fraction", "median_error_mm", "rms_error_mm", "bias_mm")}
    rec["pose"] = pose
    rec["n_scan_vertices"] = int(surface.n_vertices)
    edges = np.linalg.norm(surface.vertices[surface.faces[:, 0]] - surface.vertices[surface.faces[:, 1]], axis=1)
    rec["scan_edge_median_mm"] = float(np.median(edges))
    rec["scan_albedo"] = {"mean": float(np.mean(surface.albedo)), "std": float(np.std(surface.albedo))}
    try:
        r3, rigid, landmarks, crop, stage_seconds, mean_geodesic = canonical_forms(surface, n_points=args.points)
    except FacescanError as error:
        rec["error"] = str(error)
        print(f"[bench_paths] {label}: canonization failed: {error}", file=sys.stderr, flush=True)
        return rec
    rec["timings"].update(stage_seconds)
    signatures = {}
    for name, matcher in matchers.items():
        ts = time.perf_counter()
        signatures[name] = matcher.signature(r3 if matcher.space != "rigid" else rigid)
        rec["timings"][f"signature:{name}"] = time.perf_counter() - ts
    rec["timings"]["total"] = time.perf_counter() - t
    rec["crop"] = {"n_points": int(crop.surface.n_vertices), "area_mm2": crop.meta.get("mask_area_mm2"),
                   "spacing_mm": crop.meta.get("spacing_mm"),
                   "mean_geodesic_mm": mean_geodesic,
                   "albedo_mean": float(np.mean(crop.surface.albedo)),
                   "mouth_open": bool(landmarks.mouth_open), "mouth_gap_mm": float(landmarks.mouth_gap_mm),
                   "lip_cut_vertices": int(len(crop.lip_cut)),
                   "boundary_loops": crop.meta.get("n_boundary_loops"),
                   "holes_filled": crop.meta.get("holes_filled"), "stress": float(r3.stress)}
    rec["landmark_error_mm"] = landmark_errors(model, planned.subject.identity, weights, pose, landmarks)
    rec["_objects"] = (signatures, landmarks, crop)
    return rec


COMPARISONS = {"forward": ("mitsuba", "virtual"), "reverse": ("virtual", "mitsuba"),
               "within_virtual": ("virtual", "virtual"), "within_mitsuba": ("mitsuba", "mitsuba")}


def compare_paths(ok: list[dict], matchers: dict) -> dict:
    """Identification of each comparison's probes (`COMPARISONS`: probe path, gallery path) by every matcher."""
    def select(path, neutral_only=False):
        return [s for s in ok if s["path"] == path and (not neutral_only or s["expression"] == "neutral")]

    results = {}
    for name, (probe_path, gallery_path) in COMPARISONS.items():
        gallery = select(gallery_path, neutral_only=True)
        probes = [s for s in select(probe_path) if not (probe_path == gallery_path and s["expression"] == "neutral")]
        results[name] = {"probes_from": probe_path, "gallery_from": gallery_path}
        for mname, matcher in matchers.items():
            t = time.perf_counter()
            D = dissimilarity_matrix(matcher, [p["_objects"][0][mname] for p in probes],
                                     [g["_objects"][0][mname] for g in gallery])
            seconds = time.perf_counter() - t
            result = identification(D, [p["subject"] for p in probes], [g["subject"] for g in gallery],
                                    [p["label"] for p in probes])
            result["seconds_per_pair"] = seconds / max(D.size, 1)
            results[name][mname] = result
    return results


def neutral_differences(plan: list, ok: list[dict]) -> list[dict]:
    """Per subject with both neutral scans: how far the Mitsuba crop is from the virtual-scanner one."""
    surfaces = []
    for planned in plan:
        pair = {s["path"]: s for s in ok if s["subject"] == planned.index and s["expression"] == "neutral"}
        if len(pair) == 2:
            m, v = pair["mitsuba"], pair["virtual"]
            diff = surface_difference(m["_objects"][2], m["_objects"][1], m["pose"], v["_objects"][2], v["_objects"][1],
                                      v["pose"])
            diff["subject"] = planned.index
            diff["mean_geodesic_ratio_mitsuba_over_virtual"] = m["crop"]["mean_geodesic_mm"] / v["crop"]["mean_geodesic_mm"]
            surfaces.append(diff)
    return surfaces


def run(args) -> dict:
    from facescan.sim.dataset import plan_subjects
    from facescan.sim.face_model import FaceModel
    from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig

    expressions = checked_expressions(args.expressions)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    model = FaceModel.load()
    plan = plan_subjects(args.subjects, 0, args.seed)
    width, height = parse_size(args.resolution)
    rig = SimulatedRig(RigGeometry(camera_size=(width, height)), spp=args.spp)
    matchers = {name: get_matcher(name) for name in MATCHER_NAMES}

    scans = [scan_record(path, planned, expression, model=model, rig=rig, matchers=matchers, out=out, args=args)
             for planned in plan for expression in expressions for path in ("virtual", "mitsuba")]
    ok = [s for s in scans if "error" not in s]
    results = compare_paths(ok, matchers)
    surfaces = neutral_differences(plan, ok)
    for s in scans:
        s.pop("_objects", None)
    summary = {name: {m: f"{r[m]['rank1_correct']}/{r[m]['n_probes']}" for m in MATCHER_NAMES}
               for name, r in results.items()}
    doc = {"benchmark": "paths", "subjects": [{"index": p.index, "seed": p.subject.seed} for p in plan],
           "expressions": expressions, "mitsuba": {**rig.describe()}, "virtual": {"scanner": "facescan.sim.range_scanner defaults"},
           "points": args.points, "matchers": list(MATCHER_NAMES), "summary": summary,
           "identification": results, "surface_difference": surfaces, "scans": scans,
           "failed": [s["label"] for s in scans if "error" in s], "load_average": os.getloadavg()}
    (out / "paths.json").write_text(json.dumps(doc, indent=1, default=_json_default))
    return doc


def _json_default(value):
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return str(value)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", type=int, default=4)
    parser.add_argument("--expressions", default="neutral,smile_mild,jaw_open_half")
    parser.add_argument("--resolution", default="640x480", help="Mitsuba camera WIDTHxHEIGHT")
    parser.add_argument("--spp", type=int, default=4, help="Mitsuba samples per pixel")
    parser.add_argument("--points", type=int, default=2500, help="canonical form size")
    parser.add_argument("--seed", type=int, default=0, help="subject plan, scan and render seed")
    parser.add_argument("--out", required=True)
    args = parser.parse_args(argv)
    try:
        doc = run(args)
    except FacescanError as error:
        print(f"bench_paths: {error}", file=sys.stderr)
        return 2
    print(json.dumps(doc, indent=1, default=_json_default))
    return 0


if __name__ == "__main__":
    sys.exit(main())
