"""`facescan sim scan`: scan a simulated subject with the Mitsuba rig into a capture directory."""

from __future__ import annotations

import json
import re
import sys
import time

from facescan.errors import FacescanError


def register(tree):
    """Add `sim scan` to the command tree."""
    p = tree.add("scan", group="sim", help="scan a simulated subject with the Mitsuba-rendered coded-light rig")
    p.add_argument("--subject-seed", type=int, required=True, metavar="S", help="identity seed of the subject")
    p.add_argument("--expression", action="append", default=[], metavar="NAME[=W]",
                   help="blendshape weight NAME=W (repeatable), or a standard expression name such as smile_mild "
                        "or jaw_open_full (NAME=W entries then adjust it)")
    p.add_argument("--resolution", default="640x480", metavar="WxH", help="camera resolution (default 640x480)")
    p.add_argument("--projector", default="1024x768", metavar="WxH", help="projector resolution (default 1024x768)")
    p.add_argument("--spp", type=int, default=4, metavar="N", help="samples per pixel: 1, 4, 16, 64 or 256 (default 4)")
    p.add_argument("--seed", type=int, default=0, help="render and sensor-noise seed (default 0)")
    p.add_argument("--ambient", type=float, default=None, metavar="A",
                   help="ambient light level, fraction of the projector's white (default 0.03)")
    p.add_argument("--distance", type=float, default=None, metavar="MM", help="camera to nose tip, mm (default 640)")
    p.add_argument("--pose", default="0,0,0", metavar="YAW,PITCH,ROLL", help="head rotation, degrees")
    p.add_argument("--albedo", choices=("subject", "shared"), default="subject",
                   help="the subject's own skin texture, or one texture shared by all subjects")
    p.add_argument("--skin", choices=("diffuse", "glossy"), default="diffuse", help="skin reflectance model")
    p.add_argument("--bit-depth", type=int, default=10, metavar="B", help="camera ADC bits, 8-16 (default 10)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing capture directory")
    p.add_argument("--json", action="store_true", help="print the capture's metadata as JSON")
    p.add_argument("--out", required=True, metavar="CAPTURE_DIR", help="capture directory to write")
    p.set_defaults(func=run_scan)


def parse_size(text: str, what: str) -> tuple[int, int]:
    """(width, height) from 'WxH'."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", str(text))
    if not m:
        raise FacescanError(f"{what} must be WIDTHxHEIGHT, e.g. 640x480; got {text!r}")
    return int(m.group(1)), int(m.group(2))


def parse_expression(items: list[str]):
    """None, a standard expression name, or a weights dict, from repeated --expression values."""
    names = [item for item in items if "=" not in item]
    pairs = [item for item in items if "=" in item]
    if len(names) > 1:
        raise FacescanError(f"give at most one standard expression name, got {', '.join(names)}")
    weights = {}
    if names:
        from facescan.sim.face_model import FaceModel
        from facescan.sim.mitsuba_rig import resolve_expression

        weights.update(resolve_expression(FaceModel.load(), names[0])[1])
    for item in pairs:
        name, _, value = item.partition("=")
        try:
            weights[name.strip()] = float(value)
        except ValueError:
            raise FacescanError(f"--expression {item!r}: the weight must be a number in [0, 1], e.g. jawOpen=0.6") from None
    if names and not pairs:
        return names[0]
    return weights or None


def parse_pose(text: str) -> tuple[float, float, float]:
    parts = str(text).split(",")
    try:
        values = tuple(float(v) for v in parts)
    except ValueError:
        values = ()
    if len(values) != 3 or any(abs(v) > 60 for v in values):
        raise FacescanError(f"--pose must be YAW,PITCH,ROLL in degrees (each within +-60), got {text!r}")
    return values


def run_scan(args) -> int:
    from facescan.sim.camera_model import CameraModel
    from facescan.sim.mitsuba_rig import (DEFAULT_AMBIENT, DEFAULT_DISTANCE_MM, RigGeometry, SimulatedRig,
                                 scan_subject)

    resolution = parse_size(args.resolution, "--resolution")
    projector = parse_size(args.projector, "--projector")
    expression = parse_expression(args.expression)
    pose = parse_pose(args.pose)
    if args.subject_seed < 0:
        raise FacescanError(f"--subject-seed must be >= 0, got {args.subject_seed}")
    camera = CameraModel(bit_depth=args.bit_depth)
    rig = SimulatedRig(RigGeometry(camera_size=resolution, projector_size=projector), spp=args.spp, skin=args.skin)
    t0 = time.perf_counter()
    from facescan.acquisition.patterns import default_spec

    spec = default_spec(*projector)
    progress = _progress_bar(spec.n_frames)
    try:
        out = scan_subject(args.out, subject_seed=args.subject_seed, expression=expression, resolution=resolution,
                           projector=projector, spp=args.spp, seed=args.seed, patterns=spec, camera=camera,
                           ambient=DEFAULT_AMBIENT if args.ambient is None else args.ambient,
                           distance_mm=DEFAULT_DISTANCE_MM if args.distance is None else args.distance,
                           pose_deg=pose, albedo=args.albedo, rig=rig, overwrite=args.overwrite,
                           progress=progress)
    finally:
        progress.close()
    seconds = time.perf_counter() - t0
    doc = json.loads((out / "capture.json").read_text())
    if args.json:
        print(json.dumps({"capture": str(out), "frames": len(doc["frames"]), "seconds": seconds,
                          "meta": doc["meta"]}, indent=1))
    else:
        subject = doc["meta"]["subject"]
        print(f"wrote {out}: {len(doc['frames'])} frames {resolution[0]}x{resolution[1]}, subject "
              f"{subject['subject_seed']} ({subject['expression']}), {seconds:.1f} s")
    return 0


class _progress_bar:
    """A tqdm bar on stderr over the frames rendered (silent when stderr is not a terminal)."""

    def __init__(self, total: int):
        from tqdm import tqdm

        self._bar = tqdm(total=total, unit="frame", desc="render", file=sys.stderr, disable=not sys.stderr.isatty())
        self._done = 0

    def __call__(self, done: int):
        self._bar.update(done - self._done)
        self._done = done

    def close(self):
        self._bar.close()
