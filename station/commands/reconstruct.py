"""The `facescan reconstruct` command: a capture directory and a calibration to a PLY scan."""

from __future__ import annotations

import json
import math
import sys

from facescan.station.commands.outputs import check_output_file, clean_partials


def register(tree):
    """Add `reconstruct` to the command tree."""
    p = tree.add("reconstruct", help="decode a coded-light capture and triangulate it into a PLY surface")
    p.add_argument("capture", metavar="CAPTURE_DIR", help="capture directory (capture.json + frames), or a folder "
                   "of frames from another tool with --patterns")
    from facescan.acquisition.patterns import presets_help

    p.add_argument("--calib", metavar="FILE", help="rig calibration: facescan YAML, SLStudio calibration.xml or an "
                   "OpenCV stereo file (M1/D1/M2/D2/R/T), detected (default: the capture's calibration.yaml)")
    p.add_argument("--patterns", metavar="SPEC", help="pattern set of a folder without capture.json, "
                   f"PRESET:WxH[:options]: {presets_help()}")
    p.add_argument("--frames", metavar="GLOB", help="frame files of a folder without capture.json (a glob, taken "
                   "in natural order; default every image file)")
    p.add_argument("--method", choices=("column", "ray-ray"), default="column",
                   help="triangulation: camera ray vs projector column (default) or ray-ray least squares")
    p.add_argument("--out", metavar="SCAN.ply", required=True, help="output mesh (binary PLY, mm, camera frame)")
    p.add_argument("--json", action="store_true", help="print the report as JSON on stdout")
    p.set_defaults(func=_run_reconstruct)


def _clean(value):
    """JSON-safe copy: NaN becomes null."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    return value


def _run_reconstruct(args) -> int:
    from facescan.acquisition.reconstruct import reconstruct
    from facescan.geometry.mesh_io import write_ply

    out = check_output_file(args.out, "--out")  # before the decoding, so a bad --out costs nothing
    surface, report = reconstruct(args.capture, args.calib, patterns=args.patterns, method=args.method,
                                  frames=args.frames)
    clean_partials(out)
    report["out"] = str(write_ply(surface, out))
    if args.json:
        json.dump(_clean(report), sys.stdout, indent=1)
        sys.stdout.write("\n")
    else:
        line = (f"{report['out']}: {report['n_vertices']} vertices, {report['n_faces']} faces, "
                f"{report['valid_fraction']:.1%} of pixels valid, {report['seconds'] * 1000:.0f} ms")
        if "median_error_mm" in report:
            line += (f"; vs ground truth median {report['median_error_mm']:.3f} mm, RMS {report['rms_error_mm']:.3f} "
                     f"mm, bias {report['bias_mm']:+.3f} mm")
        print(line)
    return 0
