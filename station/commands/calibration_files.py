"""The `facescan calibration convert` command: a calibration of another tool's layout to facescan's YAML."""

from __future__ import annotations

import json

from facescan.station.commands.arguments import parse_size


def register(tree):
    """Add `facescan calibration convert` (the `calibration` group needs its line in the CLI's group table)."""
    from facescan.calibration.formats import LAYOUTS

    p = tree.add("convert", group="calibration",
                 help=f"convert a calibration file ({', '.join(LAYOUTS)} layouts, detected) to facescan's YAML")
    p.add_argument("input", metavar="IN", help="calibration file: facescan YAML, SLStudio calibration.xml or an OpenCV "
                   "stereo file (M1/D1/M2/D2/R/T)")
    p.add_argument("--out", required=True, metavar="calib.yaml", help="facescan calibration file to write")
    p.add_argument("--camera", metavar="WxH", help="camera size, for files that do not say it")
    p.add_argument("--projector", metavar="WxH", help="projector size, for files that do not say it")
    p.add_argument("--json", action="store_true", help="print what was read as JSON")
    p.set_defaults(func=_convert)


def _convert(args) -> int:
    from facescan.calibration.formats import detect_layout, load_any_calibration
    from facescan.calibration.model import save_calibration

    camera = parse_size(args.camera, "--camera") if args.camera else None
    projector = parse_size(args.projector, "--projector") if args.projector else None
    layout = detect_layout(args.input)
    calib = load_any_calibration(args.input, camera_size=camera, projector_size=projector)
    calib.meta.setdefault("converted_from", layout)
    out = save_calibration(calib, args.out)
    summary = {"in": str(args.input), "layout": layout, "out": str(out), "camera_size": list(calib.camera_size),
               "projector_size": list(calib.projector_size), "baseline_mm": calib.baseline_mm}
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        print(f"wrote {out}: {layout} calibration, camera {calib.camera_size[0]}x{calib.camera_size[1]}, projector "
              f"{calib.projector_size[0]}x{calib.projector_size[1]}, baseline {calib.baseline_mm:.1f} mm")
    return 0
