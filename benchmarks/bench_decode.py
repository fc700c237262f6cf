"""Decoder benchmark: agreement with OpenCV's GrayCodePattern.getProjPixel, speed-up over it, and 640x480 speed.

1. Real photographs (`procam-graycode/capture_0..2`, 1280x1024 camera,
   1024x768 projector, OpenCV layout): `facescan.acquisition.decoding.decode` on the
   whole image vs `getProjPixel` on `--samples` random pixels; agreement is
   the share of pixels both call valid where both give the same (column, row).
   OpenCV's time per pixel is measured on those samples, ours is the whole
   image's decode time divided by its pixel count; their ratio is the speed-up.
2. Simulated frames: the OpenCV pattern set rendered by the Mitsuba rig
   (`facescan.sim.mitsuba_rig.scan_subject`, 640x480) and compared the same way; if the
   rig cannot render here, frames from `facescan.acquisition.capture.simulate_capture`
   (a sphere before a plane through a known calibration) are used and the JSON
   says so.
3. Speed: decode + triangulation of a 640x480 capture of the default pattern
   set (Gray code to 8 px + 4-step phase on columns and rows), median of
   `--repeats` runs, with the camera rays computed in the call and precomputed
   once per calibration.

Targets (issue 3): agreement >= 99.9 %, speed-up >= 100x, decode +
triangulation <= 0.1 s. Prints JSON (also written to --out if given).

    python benchmarks/bench_decode.py [--samples 50000] [--out out/bench/decode.json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defaults import emit_json  # noqa: E402
from facescan.acquisition.capture import example_calibration, read_capture, simulate_capture  # noqa: E402
from facescan.acquisition.decoding import decode  # noqa: E402
from facescan.acquisition.patterns import default_spec, opencv_graycode_spec  # noqa: E402
from facescan.acquisition.triangulation import camera_rays, triangulate  # noqa: E402
from facescan import settings  # noqa: E402


def compare_with_opencv(frames: np.ndarray, spec, *, samples: int, seed: int = 0, repeats: int = 3) -> dict:
    """Agreement and speed of `decode` vs per-pixel getProjPixel on random pixels of one capture."""
    K, H, W = frames.shape
    images = [np.rint(np.clip(f, 0, 1) * 255).astype(np.uint8) for f in frames[:spec.white_index]]
    pattern = cv2.structured_light.GrayCodePattern.create(spec.projector_width, spec.projector_height)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        decoded = decode(frames, spec)
        times.append(time.perf_counter() - t)
    ours_s = float(np.median(times))
    rng = np.random.default_rng(seed)
    ys, xs = rng.integers(0, H, samples), rng.integers(0, W, samples)
    t = time.perf_counter()
    results = [pattern.getProjPixel(images, int(x), int(y)) for x, y in zip(xs, ys)]
    opencv_s = time.perf_counter() - t
    cv_ok = np.array([not r[0] for r in results])
    cv_xy = np.array([r[1] for r in results], dtype=np.float64)
    ours_ok = decoded.valid[ys, xs]
    both = cv_ok & ours_ok
    same = both & (decoded.proj_x[ys, xs] == cv_xy[:, 0]) & (decoded.proj_y[ys, xs] == cv_xy[:, 1])
    opencv_us = opencv_s / samples * 1e6
    ours_us = ours_s / (H * W) * 1e6
    return {
        "camera": [W, H], "samples": samples,
        "opencv_valid_fraction": float(cv_ok.mean()), "ours_valid_fraction": float(ours_ok.mean()),
        "both_valid": int(both.sum()), "agreement": float(same.sum() / max(int(both.sum()), 1)),
        "disagreeing_pixels": int(both.sum() - same.sum()),
        "opencv_us_per_pixel": opencv_us, "ours_us_per_pixel": ours_us,
        "ours_decode_seconds_full_image": ours_s, "speedup": opencv_us / ours_us,
    }


def simulated_opencv_frames(tmp: Path):
    """OpenCV-layout frames at 640x480 from the Mitsuba rig, or from the analytic test double."""
    spec = opencv_graycode_spec(1024, 768)
    try:
        from facescan.sim.mitsuba_rig import scan_subject
        t = time.perf_counter()
        directory = scan_subject(tmp / "mitsuba_opencv", subject_seed=3, resolution=(640, 480), patterns=spec, spp=4)
        cap = read_capture(directory)
        return cap.frames, spec, {"source": "facescan.sim.mitsuba_rig.scan_subject", "subject_seed": 3, "spp": 4,
                                  "render_seconds": time.perf_counter() - t}
    except Exception as error:  # the rig is optional here: say why it was not used
        cap = simulate_capture(example_calibration((640, 480)), spec, sphere=((0.0, 0.0, 600.0), 90.0), rng=0)
        return cap.frames, spec, {"source": "facescan.acquisition.capture.simulate_capture (sphere + plane)",
                                  "mitsuba_unavailable": f"{type(error).__name__}: {error}"}


def speed_640x480(repeats: int) -> dict:
    """Median seconds of decode and triangulate for a 640x480 capture of the default pattern set."""
    calib = example_calibration((640, 480))
    spec = default_spec(1024, 768)
    cap = simulate_capture(calib, spec, sphere=((0.0, 0.0, 600.0), 90.0), rng=1)
    decode(cap.frames, spec)  # warm the numba cache
    rays = camera_rays(calib)
    rows = {"decode": [], "triangulate": [], "triangulate_precomputed_rays": []}
    cpu = {k: [] for k in rows}
    # CPU seconds (all threads) beside wall seconds: on a machine shared with other jobs the wall
    # clock measures the queue as much as the code.
    for _ in range(repeats):
        for key, run in (("decode", lambda: decode(cap.frames, spec)), ("triangulate", lambda: triangulate(d, calib)),
                         ("triangulate_precomputed_rays", lambda: triangulate(d, calib, rays=rays))):
            c0, t0 = time.process_time(), time.perf_counter()
            out = run()
            rows[key].append(time.perf_counter() - t0)
            cpu[key].append(time.process_time() - c0)
            if key == "decode":
                d = out
    med = {k: float(np.median(v)) for k, v in rows.items()}
    med_cpu = {k: float(np.median(v)) for k, v in cpu.items()}
    return {"camera": [640, 480], "frames": spec.n_frames, "repeats": repeats, "valid_fraction": d.valid_fraction,
            "decode_s": med["decode"], "triangulate_s": med["triangulate"],
            "triangulate_precomputed_rays_s": med["triangulate_precomputed_rays"],
            "decode_plus_triangulate_s": med["decode"] + med["triangulate"],
            "decode_plus_triangulate_precomputed_rays_s": med["decode"] + med["triangulate_precomputed_rays"],
            "cpu_s": med_cpu, "threads": os.cpu_count(), "load_average": os.getloadavg()[0]}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=50_000, help="pixels sampled for getProjPixel per capture")
    parser.add_argument("--repeats", type=int, default=7, help="runs for the speed medians")
    parser.add_argument("--no-mitsuba", action="store_true", help="use the analytic test double for simulated frames")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)

    result = {"real": {}, "targets": {"agreement": 0.999, "speedup": 100, "decode_plus_triangulate_s": 0.1}}
    root = settings.data_file("procam-graycode")
    for name in ("capture_0", "capture_1", "capture_2"):
        cap = read_capture(root / name, patterns="opencv-graycode:1024x768")
        result["real"][name] = compare_with_opencv(cap.frames, cap.spec, samples=args.samples)
        print(f"{name}: {json.dumps(result['real'][name])}", file=sys.stderr)
    with tempfile.TemporaryDirectory(prefix="bench_decode_") as tmp:
        if args.no_mitsuba:
            cap = simulate_capture(example_calibration((640, 480)), opencv_graycode_spec(1024, 768),
                                   sphere=((0.0, 0.0, 600.0), 90.0), rng=0)
            frames, spec, info = cap.frames, cap.spec, {"source": "facescan.acquisition.capture.simulate_capture"}
        else:
            frames, spec, info = simulated_opencv_frames(Path(tmp))
        result["simulated"] = dict(info, **compare_with_opencv(frames, spec, samples=args.samples))
    print(f"simulated: {json.dumps(result['simulated'])}", file=sys.stderr)
    result["speed"] = speed_640x480(args.repeats)
    checks = [r["agreement"] for r in result["real"].values()] + [result["simulated"]["agreement"]]
    speedups = [r["speedup"] for r in result["real"].values()] + [result["simulated"]["speedup"]]
    result["summary"] = {
        "min_agreement": min(checks), "min_speedup": min(speedups),
        "decode_plus_triangulate_s": result["speed"]["decode_plus_triangulate_s"],
        "decode_plus_triangulate_precomputed_rays_s": result["speed"]["decode_plus_triangulate_precomputed_rays_s"],
        "load_average": os.getloadavg()[0],
    }
    emit_json(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
