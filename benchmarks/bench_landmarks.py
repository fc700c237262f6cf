"""Benchmark: landmark accuracy, mouth-open decision, lip-cut length and crop stability on a dataset; prints JSON.

Usage: python benchmarks/bench_landmarks.py [--dataset DIR] [--subjects N] [--expressions 0,1,2,3,5]
       [--crop] [--resample-check K] [--processes P] [--points N]

Per scan: clean -> find_landmarks (-> crop_face with --crop), compared with the
manifest's model ground truth (`landmarks`, scan frame). Everything is reported
in the face model's frame (``X_model = (X_cam - t) @ R``, +x the subject's left,
+y up, +z out), so errors and borders do not depend on head pose.

- landmarks: per landmark and expression, median / p95 / max 3-D error (mm) and
  the median signed error along model y (up) and x (lateral);
  mouth corners against the model's mouth corners.
- mouth_open: confusion matrix (truth x decision) and the misflagged scans.
- lip cut (--crop): lateral span of the cut's vertices over the true
  inter-corner width, for closed and open mouths.
- mask stability (--crop): the crop's region in model (x, y) rasterized at
  1 mm, IoU against the same subject's neutral crop, and the border drift
  (median / p95 distance, mm, from each border vertex of one crop to the
  other's border in model x-y, symmetric); with --resample-check K the same
  for K neutral scans cropped at n_points 2000 vs `--points`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.defaults import require_dataset, standard_dataset  # noqa: E402

POINT_LANDMARKS = ("nose_tip", "sellion")


def _model(pose: dict, X) -> np.ndarray:
    R, t = np.asarray(pose["R"]), np.asarray(pose["t_mm"])
    return (np.asarray(X, dtype=np.float64).reshape(-1, 3) - t) @ R


def _outer_border(surface) -> np.ndarray:
    from facescan.geometry.topology import boundary_loops

    loops = boundary_loops(surface)
    return max(loops, key=len) if loops else np.zeros(0, np.int64)


def _one(job: tuple) -> dict:
    """clean, landmarks (and crops) of one scan; numbers in model coordinates."""
    path, scan, crop, points_list = job
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.landmarks import find_landmarks
    from facescan.recognition.mask import crop_face
    from facescan.recognition.clean import clean

    out = {"file": scan["file"], "subject": scan["subject"], "expression": scan["expression"],
           "mouth_open_truth": bool(scan["mouth_open"]), "yaw_deg": scan["pose"]["yaw_deg"]}
    try:
        t0 = time.perf_counter()
        cleaned = clean(read_ply(path))
        lm = find_landmarks(cleaned)
        out["landmark_seconds"] = time.perf_counter() - t0
    except Exception as error:  # a failure is a result here: counted, not fatal
        out["error"] = f"{type(error).__name__}: {error}"
        return out
    pose, truth = scan["pose"], scan["landmarks"]
    for name in POINT_LANDMARKS:
        e = _model(pose, lm.positions[name])[0] - _model(pose, truth[name])[0]
        out[name] = e.tolist()
    found = _model(pose, lm.positions["mouth_corners"])
    true = _model(pose, np.vstack([truth["mouth_right"], truth["mouth_left"]]))
    # Image-left is the subject's right; match by lateral order to be safe.
    found = found[np.argsort(found[:, 0])]
    true = true[np.argsort(true[:, 0])]
    out["mouth_corners"] = np.linalg.norm(found - true, axis=1).tolist()
    out["mouth_width_mm"] = float(np.linalg.norm(true[1] - true[0]))
    out["mouth_open"] = bool(lm.mouth_open)
    out["mouth_gap_mm"] = float(lm.mouth_gap_mm)
    if crop:
        crops = {}
        for n in points_list:
            try:
                t0 = time.perf_counter()
                c = crop_face(cleaned, lm, n_points=n)
                crops[n] = {"seconds": time.perf_counter() - t0, "n_vertices": int(c.surface.n_vertices),
                            "xy": _model(pose, c.surface.vertices)[:, :2].astype(np.float32),
                            "faces": c.surface.faces.astype(np.int32),
                            "border": _outer_border(c.surface),
                            "quality": c.meta["quality"]}
                cut = _model(pose, c.surface.vertices[c.lip_cut])
                crops[n]["lip_cut_span_mm"] = float(np.ptp(cut[:, 0])) if len(cut) else 0.0
                crops[n]["lip_cut_vertices"] = int(len(c.lip_cut))
            except Exception as error:
                crops[n] = {"error": f"{type(error).__name__}: {error}"}
        out["crops"] = crops
    return out


def _occupancy(xy: np.ndarray, faces: np.ndarray, lo=(-110, -130), shape=(240, 220)) -> np.ndarray:
    """(H, W) bool 1-mm raster of a mesh's model-x-y footprint."""
    import cv2

    img = np.zeros(shape, np.uint8)
    pts = np.round((xy - np.asarray(lo, np.float32)) * 4).astype(np.int32)
    tri = pts[faces]
    cv2.fillPoly(img, list(tri), 1, lineType=cv2.LINE_8, shift=2)
    return img.astype(bool)


def _compare(a: dict, b: dict) -> dict:
    from scipy.spatial import cKDTree

    oa, ob = _occupancy(a["xy"], a["faces"]), _occupancy(b["xy"], b["faces"])
    iou = float((oa & ob).sum() / max((oa | ob).sum(), 1))
    ba, bb = a["xy"][a["border"]], b["xy"][b["border"]]
    d = np.r_[cKDTree(bb).query(ba)[0], cKDTree(ba).query(bb)[0]]
    return {"iou": iou, "border_median_mm": float(np.median(d)), "border_p95_mm": float(np.percentile(d, 95))}


def _stats(values) -> dict:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=np.float64)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "median": round(float(np.median(v)), 2), "p95": round(float(np.percentile(v, 95)), 2),
            "max": round(float(v.max()), 2)}


def summarize(results: list[dict], *, points: int) -> dict:
    """The report (see module docstring) from per-scan results."""
    ok = [r for r in results if "error" not in r]
    exprs = sorted({r["expression"] for r in results}, key=lambda e: [r["file"] for r in results
                                                                     if r["expression"] == e][0])
    report = {"n_scans": len(results), "failures": [(r["file"], r["error"]) for r in results if "error" in r]}
    lms = {}
    for name in POINT_LANDMARKS + ("mouth_corners",):
        per = {}
        for e in exprs + ["all"]:
            rows = [r for r in ok if e in ("all", r["expression"])]
            if name == "mouth_corners":
                per[e] = _stats([x for r in rows for x in r[name]])
            else:
                err = np.array([r[name] for r in rows])
                per[e] = dict(_stats(np.linalg.norm(err, axis=1)),
                              median_dy=round(float(np.median(err[:, 1])), 2),
                              median_dx=round(float(np.median(err[:, 0])), 2))
                if e == "all":
                    yaw = np.array([r["yaw_deg"] for r in rows])
                    per[e]["corr_yaw_dx"] = round(float(np.corrcoef(yaw, err[:, 0])[0, 1]), 2)
                    per[e]["over_5mm"] = int((np.linalg.norm(err, axis=1) > 5).sum())
                    per[e]["over_10mm"] = int((np.linalg.norm(err, axis=1) > 10).sum())
        lms[name] = per
    report["landmarks_mm"] = lms
    conf = {"closed_as_closed": 0, "closed_as_open": 0, "open_as_open": 0, "open_as_closed": 0}
    wrong = []
    for r in ok:
        key = ("open" if r["mouth_open_truth"] else "closed") + "_as_" + ("open" if r["mouth_open"] else "closed")
        conf[key] += 1
        if r["mouth_open"] != r["mouth_open_truth"]:
            wrong.append(r["file"])
    report["mouth_open_confusion"] = conf
    report["mouth_open_wrong"] = wrong
    report["landmark_seconds_median"] = round(float(np.median([r["landmark_seconds"] for r in ok])), 3) if ok else None
    cropped = [r for r in ok if "crops" in r and "error" not in r["crops"].get(points, {"error": 1})]
    if cropped:
        report["crop_failures"] = [(r["file"], r["crops"][points]["error"]) for r in ok
                                   if "crops" in r and "error" in r["crops"].get(points, {})]
        rel = {"closed": [], "open": []}
        for r in cropped:
            rel["open" if r["mouth_open_truth"] else "closed"].append(r["crops"][points]["lip_cut_span_mm"]
                                                                      / r["mouth_width_mm"])
        report["lip_cut_span_over_mouth_width"] = {k: dict(_stats(v), min=round(float(np.min(v)), 2) if v else None)
                                                  for k, v in rel.items()}
        report["crop_vertices"] = _stats([r["crops"][points]["n_vertices"] for r in cropped])
        report["crop_min_angle_p5_deg"] = _stats([r["crops"][points]["quality"]["min_angle_p5_deg"] for r in cropped])
        report["crop_seconds"] = _stats([r["crops"][points]["seconds"] for r in cropped])
        neutral = {r["subject"]: r for r in cropped if r["expression"] == "neutral"}
        stab = {}
        for e in exprs:
            if e == "neutral":
                continue
            cmp = [_compare(neutral[r["subject"]]["crops"][points], r["crops"][points])
                   for r in cropped if r["expression"] == e and r["subject"] in neutral]
            if cmp:
                stab[e] = {k: _stats([c[k] for c in cmp]) for k in cmp[0]}
        allc = [_compare(neutral[r["subject"]]["crops"][points], r["crops"][points])
                for r in cropped if r["expression"] != "neutral" and r["subject"] in neutral]
        if allc:
            stab["all"] = {k: _stats([c[k] for c in allc]) for k in allc[0]}
        report["mask_stability_vs_neutral"] = stab
        res = [_compare(r["crops"][points], r["crops"][n]) for r in cropped for n in r["crops"]
               if n != points and "error" not in r["crops"][n]]
        if res:
            report["mask_stability_resampling"] = {k: _stats([c[k] for c in res]) for k in res[0]}
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default=str(standard_dataset()))
    parser.add_argument("--subjects", type=int, default=30, help="first N subjects")
    parser.add_argument("--expressions", default="0,1,2,3,5", help="comma-separated expression indices")
    parser.add_argument("--crop", action="store_true", help="also crop (lip cut, mask stability)")
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--resample-check", type=int, default=0,
                        help="neutral scans also cropped at 2000 points (border stability under resampling)")
    parser.add_argument("--processes", type=int, default=1)
    parser.add_argument("--raw", help="write per-scan numbers (no meshes) to this JSON file")
    args = parser.parse_args()
    require_dataset(args.dataset)
    from facescan.evaluation.parallel import map_jobs
    from facescan.sim.dataset import load_manifest

    manifest = load_manifest(args.dataset)
    wanted = {int(e) for e in args.expressions.split(",")}
    scans = [s for s in manifest["scans"] if s["subject"] < args.subjects and s["expression_index"] in wanted]
    jobs, n_check = [], 0
    for s in scans:
        pts = [args.points]
        if args.crop and s["expression_index"] == 0 and n_check < args.resample_check:
            pts.append(2000)
            n_check += 1
        jobs.append((str(Path(args.dataset) / s["file"]), s, args.crop, pts))
    t0 = time.perf_counter()
    results = map_jobs(_one, jobs, processes=args.processes)
    results.sort(key=lambda r: r["file"])
    report = {"dataset": args.dataset, "n_subjects": args.subjects, "expressions": sorted(wanted),
              "points": args.points, "seconds": round(time.perf_counter() - t0, 1)}
    report.update(summarize(results, points=args.points))
    if args.raw:
        slim = [{k: v for k, v in r.items() if k != "crops"} for r in results]
        Path(args.raw).write_text(json.dumps(slim, indent=1))
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
