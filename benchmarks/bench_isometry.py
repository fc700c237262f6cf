"""Benchmark: the paper's isometric-model check (Sec. II-A, Fig. 3) on the ICT model, table + histogram.

Usage: python benchmarks/bench_isometry.py [--subjects 0,1,2] [--points 130] [--plots DIR] > isometry.json
Prints the table to stderr and JSON to stdout.
"""

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.defaults import output_dir  # noqa: E402

from facescan.evaluation import isometry as isometry_check  # noqa: E402
from facescan.sim.face_model import FaceModel  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--subjects", default="0,1,2", help="subject seeds, comma separated")
    parser.add_argument("--points", type=int, default=130)
    parser.add_argument("--plots", default=str(output_dir("isometry")), help="folder for the histogram PNG")
    args = parser.parse_args()
    seeds = tuple(int(s) for s in args.subjects.split(","))
    start = time.perf_counter()
    result = isometry_check.run_check(FaceModel.load(), subject_seeds=seeds, n_samples=args.points, progress=True)
    elapsed = time.perf_counter() - start
    plot = Path(args.plots) / "isometry_histograms.png"
    isometry_check.plot_histograms(result, plot)
    print(isometry_check.format_table(result), file=sys.stderr)
    result.pop("changes")
    result.update(seconds=round(elapsed, 1), histogram=str(plot))
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
