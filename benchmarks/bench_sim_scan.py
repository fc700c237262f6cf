"""Accuracy and speed of the Mitsuba-simulated scanner: render, decode, triangulate, compare with the truth.

For every camera resolution, subject and expression: `scan_subject` renders
the full pattern set (timed: wall clock and CPU), `facescan.acquisition.reconstruct`
decodes and triangulates it with the rig's exact calibration, and the result
is measured against the ray-cast ground truth, on the lit pixels of the face
region (the ICT model's 'face') and on every lit pixel of the object:

- ``median_error_mm`` / ``rms_error_mm``: |measured - true| per pixel (both
  lie on the pixel's ray, so this is the error along the ray);
- ``surface_median_mm``: that error times |cos| of the angle between ray and
  true normal, the distance to the true tangent plane;
- ``bias_mm``: mean signed error along the ray (positive = too far);
- ``valid_fraction``: valid pixels among the lit ones (lit = the pixel centre
  sees the object, and the seen point sees the projector).

Targets (issue 3): median <= 0.10 mm, RMS <= 0.25 mm, |bias| <= 0.02 mm,
valid >= 95 % of lit face pixels at 640x480 and 1280x1024; a full simulated
scan (render of all patterns) <= 10 s at 640x480. Prints a table, writes JSON
and an error-map PNG per resolution.

    python benchmarks/bench_sim_scan.py --out out/bench/sim_scan
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.defaults import output_dir  # noqa: E402

from facescan.acquisition.capture import read_capture  # noqa: E402
from facescan.acquisition.patterns import default_spec  # noqa: E402
from facescan.acquisition.reconstruct import reconstruct  # noqa: E402
from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, scan_subject  # noqa: E402

TARGETS = {"median_error_mm": 0.10, "rms_error_mm": 0.25, "abs_bias_mm": 0.02, "valid_fraction": 0.95,
           "scan_seconds_640x480": 10.0}
DEFAULT_EXPRESSIONS = ("neutral", "smile_broad", "jaw_open_full", "laugh")


def parse_size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def error_stats(measured: np.ndarray, truth: dict, normals: np.ndarray, region: np.ndarray,
                valid: np.ndarray) -> dict:
    """Error statistics on `region` (H, W) bool of lit pixels; `valid` the reconstruction's mask."""
    both = region & valid
    out = {"n_lit": int(region.sum()), "n_valid": int(both.sum()),
           "valid_fraction": float(both.sum() / max(int(region.sum()), 1))}
    m, t = measured[both].astype(np.float64), truth["points"][both].astype(np.float64)
    error = np.linalg.norm(m - t, axis=1)
    signed = np.linalg.norm(m, axis=1) - np.linalg.norm(t, axis=1)
    ray = t / np.linalg.norm(t, axis=1, keepdims=True)
    cos = np.abs(np.einsum("ij,ij->i", ray, normals[both].astype(np.float64)))
    out.update(median_error_mm=float(np.median(error)), rms_error_mm=float(np.sqrt(np.mean(error ** 2))),
               p95_error_mm=float(np.percentile(error, 95)), bias_mm=float(np.mean(signed)),
               surface_median_mm=float(np.median(error * cos)),
               surface_rms_mm=float(np.sqrt(np.mean((error * cos) ** 2))))
    return out, signed, both


def pooled(rows: list[dict], key: str) -> dict:
    """Pixel-weighted pooling of per-scan statistics (medians as the median of scan medians)."""
    n = np.array([r[key]["n_valid"] for r in rows], float)
    get = lambda name: np.array([r[key][name] for r in rows], float)  # noqa: E731
    return {"median_error_mm": float(np.median(get("median_error_mm"))),
            "worst_median_error_mm": float(get("median_error_mm").max()),
            "rms_error_mm": float(np.sqrt(np.sum(n * get("rms_error_mm") ** 2) / n.sum())),
            "worst_rms_error_mm": float(get("rms_error_mm").max()),
            "bias_mm": float(np.sum(n * get("bias_mm")) / n.sum()),
            "worst_abs_bias_mm": float(np.abs(get("bias_mm")).max()),
            "surface_median_mm": float(np.median(get("surface_median_mm"))),
            "valid_fraction": float(np.sum(get("n_valid")) / np.sum([r[key]["n_lit"] for r in rows])),
            "worst_valid_fraction": float(get("valid_fraction").min())}


def save_error_map(path: Path, signed: np.ndarray, lit: np.ndarray, valid: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = np.nonzero(lit)
    crop = (slice(max(rows.min() - 5, 0), rows.max() + 6), slice(max(cols.min() - 5, 0), cols.max() + 6))
    signed, lit, valid = signed[crop], lit[crop], valid[crop]
    image = np.full(lit.shape, np.nan)
    image[valid & lit] = signed[valid & lit]
    lost = lit & ~valid
    fig, axes = plt.subplots(1, 2, figsize=(12, 6), gridspec_kw={"width_ratios": [1.1, 1]})
    shown = axes[0].imshow(image, cmap="RdBu_r", vmin=-0.3, vmax=0.3, interpolation="nearest")
    fig.colorbar(shown, ax=axes[0], label="measured - true range, mm")
    axes[0].set_title(title)
    axes[1].hist(signed[valid & lit], bins=200, range=(-0.5, 0.5), color="0.3")
    axes[1].set_xlabel("signed error along the ray, mm")
    axes[1].set_title(f"{int((valid & lit).sum())} valid, {int(lost.sum())} lit but lost")
    ys, xs = np.nonzero(lost)
    axes[0].scatter(xs, ys, s=2.0, c="gold", marker="s", linewidths=0, label="lit, not measured")
    axes[0].legend(loc="lower right", fontsize=8, markerscale=3)
    for ax in axes[:1]:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_resolution(resolution, args, work: Path, out: Path) -> dict:
    projector = parse_size(args.projector)
    spec = default_spec(*projector)
    rig = SimulatedRig(RigGeometry(camera_size=resolution, projector_size=projector), spp=args.spp, skin=args.skin)
    rows = []
    worst = None
    tag = f"{resolution[0]}x{resolution[1]}"
    for subject in range(args.subjects):
        for expression in args.expressions:
            name = f"s{subject}_{expression}"
            target = work / f"{tag}_{name}"
            load = os.getloadavg()[0]
            cpu, wall = time.process_time(), time.perf_counter()
            scan_subject(target, subject_seed=1000 + subject, expression=None if expression == "neutral" else expression,
                         resolution=resolution, projector=projector, seed=subject, patterns=spec, rig=rig,
                         overwrite=True)
            wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
            capture = read_capture(target)
            timings = capture.meta["timings_s"]
            truth_full = rig.ground_truth()
            _, report = reconstruct(capture)
            from facescan.acquisition.decoding import decode  # noqa: F401  (reconstruct already decoded; re-run for the grid)
            from facescan.acquisition.triangulation import triangulate
            grid = triangulate(decode(capture.frames, capture.spec), capture.calibration)
            truth = {"points": truth_full.points}
            lit = truth_full.lit
            face = lit & (truth_full.label == 0)
            face_stats, signed_face, _ = error_stats(grid.points, truth, truth_full.normals, face, grid.valid)
            all_stats, signed_all, _ = error_stats(grid.points, truth, truth_full.normals, lit, grid.valid)
            row = {"resolution": tag, "subject_seed": 1000 + subject, "expression": expression,
                   "mouth_open": capture.meta["subject"]["mouth_open"], "frames": int(capture.spec.n_frames),
                   "scan_seconds": wall, "scan_cpu_seconds": cpu, "render_seconds": timings["render"],
                   "load_average": load, "reconstruct_seconds": report["seconds"],
                   "reconstruct_report": {k: report[k] for k in ("median_error_mm", "rms_error_mm", "bias_mm",
                                                                  "object_valid_fraction", "valid_fraction")},
                   "face": face_stats, "object": all_stats}
            rows.append(row)
            print(f"  {tag} {name:>22}: face median {face_stats['median_error_mm']:.3f} rms "
                  f"{face_stats['rms_error_mm']:.3f} bias {face_stats['bias_mm']:+.4f} mm valid "
                  f"{face_stats['valid_fraction']:.3f} | object valid {all_stats['valid_fraction']:.3f} | "
                  f"scan {wall:.1f} s (render {timings['render']:.1f} s, cpu {cpu:.1f} s, load {load:.1f})",
                  flush=True)
            signed_map = np.full(lit.shape, np.nan)
            signed_map[grid.valid & lit] = (np.linalg.norm(grid.points, axis=2)
                                            - np.linalg.norm(truth_full.points, axis=2))[grid.valid & lit]
            if worst is None or (row["mouth_open"] and not worst[0]["mouth_open"]):
                worst = (row, signed_map, lit, grid.valid, name)
            if not args.keep:
                shutil.rmtree(target, ignore_errors=True)
    row, signed_map, lit, valid, name = worst
    map_path = out / f"error_map_{tag}.png"
    save_error_map(map_path, signed_map, lit, valid, f"{tag} {name}: signed range error")
    summary = {"resolution": tag, "spp": args.spp, "frames": int(spec.n_frames), "variant": rig.variant,
               "face": pooled(rows, "face"), "object": pooled(rows, "object"),
               "scan_seconds_median": float(np.median([r["scan_seconds"] for r in rows])),
               "render_seconds_median": float(np.median([r["render_seconds"] for r in rows])),
               "scan_cpu_seconds_median": float(np.median([r["scan_cpu_seconds"] for r in rows])),
               "error_map": str(map_path), "scans": rows}
    return summary


def check_targets(summary: dict) -> dict:
    face = summary["face"]
    checks = {"median_error_mm": face["median_error_mm"] <= TARGETS["median_error_mm"],
              "rms_error_mm": face["rms_error_mm"] <= TARGETS["rms_error_mm"],
              "abs_bias_mm": abs(face["bias_mm"]) <= TARGETS["abs_bias_mm"],
              "valid_fraction": face["valid_fraction"] >= TARGETS["valid_fraction"]}
    if summary["resolution"] == "640x480":
        checks["scan_seconds"] = summary["scan_seconds_median"] <= TARGETS["scan_seconds_640x480"]
    return checks


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--resolutions", default="640x480,1280x1024")
    parser.add_argument("--projector", default="1024x768")
    parser.add_argument("--subjects", type=int, default=2)
    parser.add_argument("--expressions", default=",".join(DEFAULT_EXPRESSIONS))
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--skin", default="diffuse", choices=("diffuse", "glossy"))
    parser.add_argument("--out", default=str(output_dir("sim_scan")), help="folder for the JSON and the error maps")
    parser.add_argument("--keep", action="store_true", help="keep the capture directories")
    args = parser.parse_args(argv)
    args.expressions = [e for e in args.expressions.split(",") if e]
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="captures-", dir=out)) if not args.keep else out / "captures"
    work.mkdir(parents=True, exist_ok=True)
    results = []
    try:
        for text in args.resolutions.split(","):
            summary = run_resolution(parse_size(text), args, work, out)
            summary["targets_met"] = check_targets(summary)
            results.append(summary)
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)
    print()
    print(f"{'resolution':>10} {'region':>7} {'median':>8} {'rms':>7} {'bias':>8} {'surface':>8} {'valid':>7} "
          f"{'scan s':>7} {'render s':>8} {'cpu s':>6}")
    for s in results:
        for region in ("face", "object"):
            r = s[region]
            print(f"{s['resolution']:>10} {region:>7} {r['median_error_mm']:8.3f} {r['rms_error_mm']:7.3f} "
                  f"{r['bias_mm']:+8.4f} {r['surface_median_mm']:8.3f} {r['valid_fraction']:7.3f} "
                  f"{s['scan_seconds_median']:7.1f} {s['render_seconds_median']:8.1f} {s['scan_cpu_seconds_median']:6.1f}")
        print(f"{'':>10} targets met: {s['targets_met']}")
    doc = {"benchmark": "bench_sim_scan", "targets": TARGETS, "cpu_count": os.cpu_count(),
           "args": {k: v for k, v in vars(args).items()}, "results": results}
    (out / "bench_sim_scan.json").write_text(json.dumps(doc, indent=1))
    print(f"\nwrote {out / 'bench_sim_scan.json'} and error maps in {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
