"""Benchmark: calibration accuracy on the real procam photographs and on the simulated rig against its truth.

Prints one JSON document:

- ``real``: `facescan calibrate` on ../shared/data/procam-graycode (three poses):
  RMS figures, intrinsics, baseline, per pose the board distance, corner
  spacing (mean, min, max, error %) and planarity (RMS mm), over the corners
  kept and over every decoded corner, plus the seconds taken.
- ``simulated``: a calibration target rendered with the Mitsuba rig
  (`facescan.sim.calibration_target.render_target`, or an existing one with
  ``--target DIR``), calibrated, compared with the rig's exact calibration
  (focal lengths %, principal points px, baseline mm, rotation deg), the
  corners found against the true corners (the board's true pose through
  the true calibration: camera and projector px, RMS and worst per-view
  mean), and a
  face scanned with the same rig (`facescan.sim.mitsuba_rig.scan_subject`)
  reconstructed with the calibrated parameters and with the true ones
  (median / RMS / bias of the surface error, mm).

Usage::

    python benchmarks/bench_calibration.py [--poses 12] [--target DIR] [--face DIR] [--work DIR] [--skip-sim]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def real_figures(work: Path) -> dict:
    """Calibrate the three real poses and report every figure the issue names."""
    from facescan.calibration.boards import parse_board
    from facescan.acquisition.rig_calibration import run_calibration
    from facescan.settings import data_file

    root = data_file("procam-graycode")
    captures = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("capture_"))
    t = time.perf_counter()
    result = run_calibration(captures, parse_board("chessboard:9x7:75"), projector_size=(1024, 768),
                             patterns="opencv-graycode:1024x768", out=work / "real_calibration.yaml",
                             plots=work / "real_plots")
    seconds = time.perf_counter() - t
    s, c = result.summary, result.calibration
    return {
        "captures": [p.name for p in captures], "seconds": round(seconds, 1),
        "camera_rms_px": s["camera_rms_px"], "projector_rms_px": s["projector_rms_px"],
        "stereo_rms_px": s["stereo_rms_px"],
        "camera_joint_rms_all_corners_px": s["camera_joint_rms_all_corners_px"],
        "projector_joint_rms_all_corners_px": s["projector_joint_rms_all_corners_px"],
        "views_used": s["views_used"], "views_rejected": s["views_rejected"],
        "corners_used": s["corners_used"], "corners_dropped": s["corners_dropped"],
        "camera_model": s["camera_model"], "projector_model": s["projector_model"],
        "camera_fx_px": s["camera_fx_px"], "camera_fy_px": s["camera_fy_px"],
        "camera_cx_px": round(float(c.camera_matrix[0, 2]), 2), "camera_cy_px": round(float(c.camera_matrix[1, 2]), 2),
        "projector_fx_px": s["projector_fx_px"], "projector_fy_px": s["projector_fy_px"],
        "projector_cx_px": round(float(c.projector_matrix[0, 2]), 2),
        "projector_cy_px": round(float(c.projector_matrix[1, 2]), 2),
        "baseline_mm": s["baseline_mm"],
        "poses": [{k: (round(v, 4) if isinstance(v, float) else v) for k, v in g.items()}
                  for g in s["board_geometry"]],
        "thresholds": {"camera_rms_px": 0.40, "projector_rms_px": 0.40, "stereo_rms_px": 0.45,
                       "spacing_error_pct": 0.3, "planarity_rms_mm": 0.5},
        "pass": bool(s["camera_rms_px"] <= 0.40 and s["projector_rms_px"] <= 0.40 and s["stereo_rms_px"] <= 0.45
                     and all(abs(g["spacing_error_pct"]) <= 0.3 and g["planarity_rms_mm"] <= 0.5
                             for g in s["board_geometry"])),
    }


def simulated_figures(work: Path, *, poses: int, target: Path | None, face: Path | None) -> dict:
    """Render (or reuse) a target, calibrate it, compare with the truth, then reconstruct a face with it."""
    from facescan.acquisition.reconstruct import reconstruct
    from facescan.acquisition.rig_calibration import run_calibration
    from facescan.calibration.model import load_calibration
    from facescan.sim.calibration_target import compare_calibrations, render_target, target_captures
    from facescan.sim.mitsuba_rig import scan_subject

    out = {}
    if target is None:
        target = work / f"target_{poses}"
        t = time.perf_counter()
        render_target(target, n_poses=poses, overwrite=True)
        out["render_seconds"] = round(time.perf_counter() - t, 1)
    captures, truth_file, board = target_captures(target)
    truth = load_calibration(truth_file)
    t = time.perf_counter()
    result = run_calibration(captures, board, projector_size=truth.projector_size,
                             out=work / "sim_calibration.yaml", plots=work / "sim_plots", half_window=20)
    out["calibrate_seconds"] = round(time.perf_counter() - t, 1)
    s = result.summary
    errors = compare_calibrations(result.calibration, truth)
    out["corners_vs_truth"] = corner_errors(result.observations, target, truth)
    out.update(target=str(target), board=board.to_text(), views_used=s["views_used"],
               views_rejected=s["views_rejected"], camera_rms_px=s["camera_rms_px"],
               projector_rms_px=s["projector_rms_px"], stereo_rms_px=s["stereo_rms_px"],
               camera_model=s["camera_model"], projector_model=s["projector_model"],
               errors_vs_truth={k: round(v, 4) for k, v in errors.items()},
               thresholds={"focal_pct": 0.3, "principal_point_px": 2.0, "baseline_mm": 0.5, "rotation_deg": 0.1})
    out["calibration_pass"] = bool(max(errors[k] for k in ("camera_fx_pct", "camera_fy_pct", "projector_fx_pct",
                                                           "projector_fy_pct")) <= 0.3
                                   and max(errors["camera_pp_px"], errors["projector_pp_px"]) <= 2.0
                                   and errors["baseline_mm"] <= 0.5 and errors["rotation_deg"] <= 0.1)
    if face is None:
        face = work / "face_scan"
        scan_subject(face, subject_seed=3, resolution=truth.camera_size, projector=truth.projector_size,
                     overwrite=True)
    face_report = {}
    for label, calib in (("calibrated", result.calibration), ("true", truth)):
        _, report = reconstruct(face, calib)
        face_report[label] = {k: round(float(report[k]), 4) for k in ("median_error_mm", "rms_error_mm",
                                                                      "p95_error_mm", "bias_mm",
                                                                      "object_valid_fraction")}
    out["face"] = {"capture": str(face), **face_report, "threshold_median_mm": 0.15,
                   "pass": bool(face_report["calibrated"]["median_error_mm"] <= 0.15)}
    return out


def corner_errors(observations, target: Path, truth) -> dict:
    """Corners found (camera, and projector by homography) minus the true corners, px.

    The truth is each board corner moved by the pose the target was rendered in
    and projected through the rig's exact calibration (no distortion).
    """
    import numpy as np

    poses = json.loads((Path(target) / "target.json").read_text())["poses"]
    index = {f"pose_{k:02d}": k for k in range(len(poses))}
    K, Kp = truth.camera_matrix, truth.projector_matrix
    cam, proj, means = [], [], []
    for obs in observations:
        pose = poses[index[obs.name]]
        X = obs.detection.object_points @ np.asarray(pose["R"]).T + np.asarray(pose["t_mm"])
        Xp = X @ truth.R.T + truth.T
        true_cam = X[:, :2] / X[:, 2:] @ np.diag(np.diag(K)[:2]) + K[:2, 2]
        true_proj = Xp[:, :2] / Xp[:, 2:] @ np.diag(np.diag(Kp)[:2]) + Kp[:2, 2]
        ok = obs.projector.ok
        rc = obs.detection.image_points - true_cam
        rp = (obs.projector.points - true_proj)[ok]
        cam.append(rc)
        proj.append(rp)
        means.append(max(np.abs(rc.mean(axis=0)).max(), np.abs(rp.mean(axis=0)).max()))
    rms = lambda r: round(float(np.sqrt(np.mean(np.sum(np.vstack(r) ** 2, axis=1)))), 4)
    return {"camera_rms_px": rms(cam), "projector_rms_px": rms(proj),
            "camera_max_px": round(float(max(np.linalg.norm(r, axis=1).max() for r in cam)), 4),
            "worst_view_mean_px": round(float(max(means)), 4)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--poses", type=int, default=12, help="board poses to render (default 12, the standard set)")
    parser.add_argument("--target", type=Path, default=None, help="reuse a target folder from `facescan sim calib-target`")
    parser.add_argument("--face", type=Path, default=None, help="reuse a face capture from `facescan sim scan`")
    parser.add_argument("--work", type=Path, default=Path("/tmp/bench_calibration"), help="scratch folder")
    parser.add_argument("--skip-sim", action="store_true", help="real photographs only")
    args = parser.parse_args(argv)
    args.work.mkdir(parents=True, exist_ok=True)
    doc = {"real": real_figures(args.work)}
    if not args.skip_sim:
        doc["simulated"] = simulated_figures(args.work, poses=args.poses, target=args.target, face=args.face)
    print(json.dumps(doc, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
