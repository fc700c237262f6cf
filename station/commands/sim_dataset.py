"""`facescan sim dataset`: write a synthetic scan database (PLY scans + manifest.json) from a seed."""

from __future__ import annotations

import re
import time

from facescan.errors import FacescanError


def parse_resolution(text: str) -> tuple[int, int]:
    """'WxH' -> (W, H) in pixels; FacescanError for anything else."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not match:
        raise FacescanError(f"--resolution must look like 640x480 (width x height in pixels), got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if width < 16 or height < 16 or width > 8192 or height > 8192:
        raise FacescanError(f"--resolution {width}x{height} is out of range; give 16..8192 pixels per side")
    return width, height


def register(tree):
    """Add `facescan sim dataset`."""
    parser = tree.add("dataset", group="sim", help="write a database of simulated face scans (PLY + manifest.json)")
    parser.add_argument("--subjects", type=int, required=True, help="number of subjects, twins included")
    parser.add_argument("--twins", type=int, default=0, help="twin pairs: the last K subjects are twins of the first K")
    parser.add_argument("--expressions", type=int, default=26,
                        help="probe expressions per subject from the standard set (0..26), neutral added")
    parser.add_argument("--seed", type=int, default=0, help="seed of the whole dataset (default 0)")
    parser.add_argument("--out", required=True, help="output folder (new or empty; see --force)")
    parser.add_argument("--albedo", choices=("subject", "shared"), default="subject",
                        help="per-subject albedo, or one albedo shared by all (texture results without identity cues)")
    parser.add_argument("--resolution", default="640x480", help="camera WxH, same field of view (default 640x480)")
    parser.add_argument("--force", action="store_true", help="replace the scans and manifest in a non-empty --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=run)


def run(args) -> int:
    from facescan.sim.dataset import check_counts, generate_dataset
    from facescan.sim.range_scanner import ScannerConfig

    check_counts(args.subjects, args.twins, args.expressions)
    width, height = parse_resolution(args.resolution)
    config = ScannerConfig().with_resolution(width, height)
    start = time.perf_counter()
    manifest = generate_dataset(args.out, subjects=args.subjects, twins=args.twins, expressions=args.expressions,
                                seed=args.seed, albedo=args.albedo, config=config, force=args.force,
                                progress=not args.quiet)
    seconds = time.perf_counter() - start
    n = len(manifest["scans"])
    print(f"wrote {n} scans ({args.subjects} subjects, {args.twins} twin pair{'' if args.twins == 1 else 's'}, "
          f"{manifest['n_expressions']} "
          f"expressions incl. neutral, albedo {args.albedo}) to {args.out} in {seconds:.1f} s "
          f"({seconds / n:.2f} s per scan)")
    return 0
