"""Benchmark: per-stage canonization timings for one face at N = 2500, beside the paper's.

Median over several scans of a dataset (default /work/out/datasets/small), after one warm-up
canonization (numba compiles on first use; its cache makes later processes start warm).

Usage: python benchmarks/bench_canonize.py [--dataset DIR] [--faces 6] [--points 2500] [--space r3] > canonize.json
"""

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from acquisition.surface import read_ply  # noqa: E402
from recognition.canonize import canonize  # noqa: E402
from recognition.evaluation import load_dataset_manifest  # noqa: E402

# Paper (Sec. V, ~2500 points, 2.0 GHz Pentium 4): seconds per stage.
PAPER = {"smoothing": 0.33, "subsampling": 0.08, "mask": 0.10, "cropping": 0.08, "geodesics": 1.6,
         "smacof_40_iterations": 2.08, "matching": 0.005}
# Our stage -> the paper's stages it covers.
MAPPING = {"clean": ["smoothing"], "landmarks": ["mask"], "crop": ["subsampling", "cropping"],
           "geodesics": ["geodesics"], "embed": ["smacof_40_iterations"]}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--dataset", default="/work/out/datasets/small")
    parser.add_argument("--faces", type=int, default=6)
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--space", default="r3")
    parser.add_argument("--matchers", default="moments,default", help="matchers to time (signature + one comparison)")
    args = parser.parse_args()
    manifest = load_dataset_manifest(args.dataset)
    scans = manifest["scans"]
    step = max(1, len(scans) // args.faces)
    chosen = scans[::step][: args.faces]
    canonize(read_ply(Path(args.dataset) / chosen[0]["file"]), space=args.space, n_points=args.points)  # warm-up
    timings, forms = [], []
    for scan in chosen:
        surface = read_ply(Path(args.dataset) / scan["file"])
        form = canonize(surface, space=args.space, n_points=args.points)
        timings.append(form.meta["timings"])
        forms.append(form)
    stages = list(timings[0])
    median = {stage: statistics.median(t[stage] for t in timings) for stage in stages}
    matching = {}
    from recognition.matchers import default_matcher, get_matcher
    for name in args.matchers.split(","):
        matcher = get_matcher(default_matcher(args.space) if name == "default" else name)
        start = time.perf_counter()
        signatures = [matcher.signature(f) for f in forms]
        t_sig = (time.perf_counter() - start) / len(forms)
        start = time.perf_counter()
        pairs = 0
        for a in signatures:
            for b in signatures:
                matcher.dissimilarity(a, b)
                pairs += 1
        matching[matcher.name] = dict(signature_s=t_sig, comparison_s=(time.perf_counter() - start) / pairs)
    result = dict(load_average=list(__import__("os").getloadavg()), space=args.space, n_points_target=args.points, faces=len(chosen), dataset=args.dataset,
                  n_points=[f.n_points for f in forms], stress=[f.stress for f in forms],
                  iterations=[f.iterations for f in forms], median_seconds=median, paper_seconds=PAPER,
                  matching=matching, target_total_s=1.0, meets_target=median["total"] <= 1.0)
    print(f"{'stage':<12} {'ours (s)':>9}   paper (s)", file=sys.stderr)
    for stage in stages:
        if stage == "total":
            paper = f"{sum(v for k, v in PAPER.items() if k != 'matching'):.2f} (sum of stages)"
        else:
            paper = " + ".join(f"{k} {PAPER[k]:.2f}" for k in MAPPING.get(stage, []))
        print(f"{stage:<12} {median[stage]:>9.3f}   {paper}", file=sys.stderr)
    for name, m in matching.items():
        print(f"match {name:<14} signature {m['signature_s'] * 1e3:.1f} ms, comparison {m['comparison_s'] * 1e3:.2f} ms "
              f"(paper matching < 5 ms)", file=sys.stderr)
    json.dump(result, sys.stdout, indent=2)
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
