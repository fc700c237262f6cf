"""Every codec on the Mitsuba rig: decoded projector coordinates, codec-to-codec agreement, strong expressions, speed.

1. One face with a strong expression rendered with each codec (`CODECS`,
   640x480 camera, 1024x768 projector), once through a noise-free camera (the
   decoder's own error) and once through the default camera model: the decoded projector column against
   the truth (the ray-cast point projected into the projector) on valid lit
   pixels, as the share within 0.1 px (phase codecs) or within half a stripe
   + 0.1 px (Gray code alone quantizes to the stripe centre); then every codec
   pair's triangulated ranges on the pixels both call valid (median |a - b|).
2. Strong expressions (open mouth, one-sided smile, puffed cheeks) with the
   default codec: median, RMS and max error against the truth, points > 2 mm
   off, valid share of lit face pixels.
3. Speed: decode + triangulation of the 640x480 default capture (median of
   --repeats, load average recorded: read it at low load) and each codec's
   decode time at SLStudio's 1688x1352 camera (analytic frames of a sphere,
   `facescan.acquisition.capture.simulate_capture`, 1824x1140 projector).
4. SLStudio-style captures through the command line alone: slstudio-gray and
   slstudio-2x3 rendered at --slstudio-camera / --slstudio-projector, written as
   8-bit frameSeq_<k>.bmp with SLStudio's calibration.xml and no capture.json,
   reconstructed by ``facescan reconstruct DIR --patterns ... --calib calibration.xml
   --out a.ply --json``, the PLY compared with the truth.

Targets (issue 12): coordinate within 0.1 px on >= 99 % of valid pixels; codec
pairs agree within 0.05 mm median; strong expressions median <= 0.06 mm, RMS
<= 0.15 mm, no point > 2 mm, >= 97 % of lit face pixels valid; decode +
triangulation of 640x480 <= 0.1 s. A few minutes by default:

    nice python benchmarks/bench_codecs.py --out out/bench/codecs.json
    nice python benchmarks/bench_codecs.py --subjects 4 --spp 8        # bigger
    nice python benchmarks/bench_codecs.py --skip accuracy,speed,slstudio --first-subject 1009 --subjects 3
"""

from __future__ import annotations

import argparse
import contextlib
import io
import itertools
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import cv2  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defaults import emit_json  # noqa: E402
from facescan.acquisition.capture import simulate_capture  # noqa: E402
from facescan.acquisition.decoding import decode  # noqa: E402
from facescan.acquisition.patterns import parse_patterns  # noqa: E402
from facescan.acquisition.triangulation import camera_rays, triangulate  # noqa: E402
from facescan.calibration.formats import write_slstudio  # noqa: E402
from facescan.geometry.mesh_io import read_ply  # noqa: E402
from facescan.sim.camera_model import CameraModel  # noqa: E402
from facescan.sim.mitsuba_rig import RigGeometry, SimulatedRig, subject_surface  # noqa: E402

CODECS = ("facescan-default", "opencv-graycode", "slstudio-gray", "slstudio-2x3", "facescan-multifreq")
STRONG_EXPRESSIONS = ("smile_open_left", "jaw_open_full", "puff_cheeks")
TARGETS = {"within_0.1px_share": 0.99, "pair_median_mm": 0.05, "median_error_mm": 0.06, "rms_error_mm": 0.15,
           "max_error_mm": 2.0, "lit_valid_fraction": 0.97, "decode_triangulate_640x480_s": 0.1}
AMBIENT = 0.05


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def projector_truth(points: np.ndarray, calib) -> np.ndarray:
    """(H, W) projector column of each true point (the sim rig's projector has no distortion)."""
    p = points.reshape(-1, 3).astype(np.float64) @ calib.R.T + calib.T
    K = calib.projector_matrix
    return (K[0, 0] * p[:, 0] / p[:, 2] + K[0, 1] * p[:, 1] / p[:, 2] + K[0, 2]).reshape(points.shape[:2])


def face_errors(grid, truth) -> dict:
    """Error statistics of a range grid on the lit face pixels."""
    face = truth.lit & (truth.label == 0)
    both = face & grid.valid
    e = np.linalg.norm(grid.points[both] - truth.points[both], axis=1)
    return {"lit_valid_fraction": float(both.sum() / max(int(face.sum()), 1)), "median_error_mm": float(np.median(e)),
            "rms_error_mm": float(np.sqrt(np.mean(e ** 2))), "max_error_mm": float(e.max()),
            "points_over_2mm": int((e > 2.0).sum()), "n_valid": int(both.sum())}


def noise_free_camera() -> CameraModel:
    """A camera whose shot and read noise are negligible (16 bits, the largest full well): the decoders' own error."""
    return CameraModel(bit_depth=16, full_well_e=1e7, read_noise_e=0.0)


def codec_accuracy(rig, args, camera: CameraModel) -> dict:
    """Each codec on one face: coordinate errors, face errors, and the codec pairs' agreement."""
    truth = rig.ground_truth()
    calib = rig.calibration
    px_truth = projector_truth(truth.points, calib)
    ranges, out = {}, {}
    for name in CODECS:
        spec = parse_patterns(f"{name}:{args.projector}")
        frames = rig.capture(spec, camera=camera, ambient=AMBIENT, seed=11)
        dec = decode(frames, spec)
        grid = triangulate(dec, calib)
        lit = truth.lit
        v = lit & dec.valid_x
        err = np.abs(dec.proj_x[v] - px_truth[v])
        quantum = 0.0 if spec.phase_steps else spec.stripe / 2.0
        ranges[name] = np.where(grid.valid, np.linalg.norm(grid.points, axis=2), np.nan)
        out[name] = {"frames": int(spec.n_frames), "valid_share_of_lit": float(v.sum() / max(int(lit.sum()), 1)),
                     "coordinate_median_error_px": float(np.median(err)),
                     "within_0.1px_share": float(np.mean(err <= 0.1)),
                     "within_quantum_plus_0.1px_share": float(np.mean(err <= quantum + 0.1)),
                     "quantum_px": quantum, "face": face_errors(grid, truth)}
        print(f"  {name:>20}: {spec.n_frames} frames, coordinate within 0.1 px {out[name]['within_0.1px_share']:.4f}"
              f" (within quantum+0.1 {out[name]['within_quantum_plus_0.1px_share']:.4f}), face median "
              f"{out[name]['face']['median_error_mm']:.3f} rms {out[name]['face']['rms_error_mm']:.3f} mm", flush=True)
    pairs = {}
    for a, b in itertools.combinations(CODECS, 2):
        both = np.isfinite(ranges[a]) & np.isfinite(ranges[b]) & truth.lit & (truth.label == 0)
        d = np.abs(ranges[a][both] - ranges[b][both])
        pairs[f"{a} vs {b}"] = {"median_mm": float(np.median(d)), "p95_mm": float(np.percentile(d, 95)),
                                "n_pixels": int(both.sum())}
    return {"codecs": out, "pairs": pairs}


def strong_expressions(rig, args) -> dict:
    """The default codec on strong expressions of --subjects subjects."""
    spec = parse_patterns(f"facescan-default:{args.projector}")
    rows = []
    for subject in range(args.subjects):
        seed = args.first_subject + subject
        for expression in STRONG_EXPRESSIONS:
            surface, labels, info = subject_surface(seed, expression=expression)
            rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
            frames = rig.capture(spec, camera=CameraModel(), ambient=AMBIENT, seed=subject)
            grid = triangulate(decode(frames, spec), rig.calibration)
            row = {"subject_seed": seed, "expression": expression, **face_errors(grid, rig.ground_truth())}
            rows.append(row)
            print(f"  s{seed} {expression:>16}: median {row['median_error_mm']:.3f} rms "
                  f"{row['rms_error_mm']:.3f} max {row['max_error_mm']:.2f} mm, >2 mm {row['points_over_2mm']}, "
                  f"lit valid {row['lit_valid_fraction']:.4f}", flush=True)
    get = lambda k: [r[k] for r in rows]  # noqa: E731
    return {"scans": rows, "worst_median_error_mm": max(get("median_error_mm")),
            "worst_rms_error_mm": max(get("rms_error_mm")), "max_error_mm": max(get("max_error_mm")),
            "points_over_2mm": int(sum(get("points_over_2mm"))),
            "worst_lit_valid_fraction": min(get("lit_valid_fraction"))}


def _median_seconds(fn, repeats: int) -> float:
    fn()        # compile and warm the caches
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def speed(rig, args) -> dict:
    spec = parse_patterns(f"facescan-default:{args.projector}")
    frames = rig.capture(spec, camera=CameraModel(), ambient=AMBIENT, seed=0)
    rays = camera_rays(rig.calibration)
    load = os.getloadavg()[0]
    t640 = _median_seconds(lambda: triangulate(decode(frames, spec), rig.calibration, rays=rays), args.repeats)
    big = {}
    calib = RigGeometry(camera_size=(1688, 1352), projector_size=(1824, 1140)).calibration()
    for name in CODECS:
        sspec = parse_patterns(f"{name}:1824x1140")
        cap = simulate_capture(calib, sspec, sphere=((0.0, 0.0, 680.0), 150.0), supersample=1, rng=0)
        big[name] = _median_seconds(lambda: decode(cap.frames, sspec), max(1, args.repeats // 2))
        print(f"  decode {name} at 1688x1352: {big[name]:.3f} s", flush=True)
    return {"decode_triangulate_640x480_s": t640, "load_average_at_640x480": load,
            "decode_1688x1352_s": big, "load_average_end": os.getloadavg()[0], "cpu_count": os.cpu_count()}


def write_slstudio_folder(folder: Path, frames: np.ndarray) -> Path:
    """Frames as SLStudio saves them: 8-bit BMP named frameSeq_<k>.bmp, no capture.json."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"frameSeq_{k}.bmp"), np.clip(np.rint(frame * 255.0), 0, 255).astype(np.uint8))
    return folder


def slstudio_cli(args, work: Path) -> dict:
    """Render SLStudio's two codecs, write SLStudio's files, reconstruct each through the command line."""
    from facescan.station.cli import main

    camera, projector = _size(args.slstudio_camera), _size(args.slstudio_projector)
    rig = SimulatedRig(RigGeometry(camera_size=camera, projector_size=projector), spp=args.spp)
    surface, labels, info = subject_surface(1007, expression="smile_open_left")
    rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
    truth = rig.ground_truth()
    calib_xml = write_slstudio(rig.calibration, work / "calibration.xml")
    out = {"camera": list(camera), "projector": list(projector)}
    for preset in ("slstudio-gray", "slstudio-2x3"):
        name = f"{preset}:{projector[0]}x{projector[1]}"
        t = time.perf_counter()
        frames = rig.capture(parse_patterns(name), camera=CameraModel(), ambient=AMBIENT, seed=2)
        render = time.perf_counter() - t
        folder = write_slstudio_folder(work / preset, frames)
        ply = work / f"{preset}.ply"
        argv = ["reconstruct", str(folder), "--patterns", name, "--calib", str(calib_xml), "--out", str(ply), "--json"]
        buffer = io.StringIO()
        with contextlib.redirect_stdout(buffer):
            code = main(argv)
        report = json.loads(buffer.getvalue()) if code == 0 else {}
        row = {"command": f"facescan reconstruct DIR --patterns {name} --calib calibration.xml --out a.ply --json",
               "exit_code": code, "render_seconds": render,
               "report": {k: report.get(k) for k in ("lit_valid_fraction", "valid_fraction", "n_vertices", "seconds")}}
        if code == 0:
            v = np.asarray(read_ply(ply).vertices, np.float64)
            K = rig.calibration.camera_matrix
            uv = np.rint((v[:, :2] / v[:, 2:3]) @ K[:2, :2].T + K[:2, 2]).astype(int)
            ok = (uv[:, 0] >= 0) & (uv[:, 0] < camera[0]) & (uv[:, 1] >= 0) & (uv[:, 1] < camera[1])
            face = truth.lit[uv[ok, 1], uv[ok, 0]] & (truth.label[uv[ok, 1], uv[ok, 0]] == 0)
            e = np.linalg.norm(v[ok][face] - truth.points[uv[ok, 1], uv[ok, 0]][face], axis=1)
            row["face_vs_truth"] = {"median_error_mm": float(np.median(e)), "rms_error_mm": float(np.sqrt(np.mean(e ** 2))),
                                    "n": int(len(e))}
        out[preset] = row
        print(f"  {row['command']}: exit {code}, {row['report']}, {row.get('face_vs_truth')}", flush=True)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--camera", default="640x480")
    parser.add_argument("--projector", default="1024x768")
    parser.add_argument("--spp", type=int, default=4)
    parser.add_argument("--subjects", type=int, default=1, help="subjects for the strong expressions")
    parser.add_argument("--first-subject", type=int, default=1007, help="subject seed of the first of them")
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--slstudio-camera", default="1688x1352")
    parser.add_argument("--slstudio-projector", default="1824x1140")
    parser.add_argument("--skip", default="", help="comma list of parts to skip: accuracy,expressions,speed,slstudio")
    parser.add_argument("--out", help="also write the JSON here")
    args = parser.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    rig = SimulatedRig(RigGeometry(camera_size=_size(args.camera), projector_size=_size(args.projector)), spp=args.spp)
    surface, labels, info = subject_surface(1007, expression="smile_open_left")
    rig.set_mesh(surface, labels=labels, label_names=info["label_names"])
    doc = {"benchmark": "bench_codecs", "targets": TARGETS, "args": vars(args)}
    if "accuracy" not in skip:
        print("codecs, noise-free camera (the decoders' own error):", flush=True)
        doc["accuracy_noise_free"] = codec_accuracy(rig, args, noise_free_camera())
        print("codecs, the default camera model (sensor noise):", flush=True)
        doc["accuracy"] = codec_accuracy(rig, args, CameraModel())
    if "speed" not in skip:
        doc["speed"] = speed(rig, args)
    if "expressions" not in skip:
        doc["strong_expressions"] = strong_expressions(rig, args)
    if "slstudio" not in skip:
        work = Path(tempfile.mkdtemp(prefix="slstudio-"))
        try:
            doc["slstudio_cli"] = slstudio_cli(args, work)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    emit_json(doc, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
