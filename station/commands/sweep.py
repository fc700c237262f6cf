"""`facescan sweep`: embedding error and recognition against the sphere radius (the experiment is `facescan.evaluation.sweep`).

    facescan sweep --dataset DIR --method s3|s2 --radii 50,60,...,200,inf [--json] [--plots DIR]
                   [--expressions 1,2,3] [--iterations 40] [--scores FILE.npz] [--texture-from DIR]
"""

from __future__ import annotations

import json
import math
import sys

from facescan.errors import FacescanError


def register(tree) -> None:
    """Add `facescan sweep`."""
    p = tree.add("sweep", help="embedding error and recognition against the sphere radius (S^3 / S^2)")
    p.add_argument("--dataset", required=True)
    p.add_argument("--method", choices=("s3", "s2"), default="s3")
    p.add_argument("--radii", default="50,60,70,75,80,90,100,120,150,200,inf", help="radii in mm, comma separated; inf = Euclidean")
    p.add_argument("--matcher", help="matcher at finite radii (default: 's3-moments' / 'sh-alm')")
    p.add_argument("--euclidean-matcher", help="matcher at R = inf (default: 'moments-mesh' for s3, none for s2)")
    p.add_argument("--iterations", type=int, help="optimizer budget per embedding (default: to convergence)")
    p.add_argument("--tol", type=float, help="convergence tolerance")
    p.add_argument("--points", type=int, default=2500)
    p.add_argument("--cache", help="canonical-form cache (default DATASET/.forms)")
    p.add_argument("--limit-subjects", type=int)
    p.add_argument("--limit-expressions", type=int)
    p.add_argument("--expressions", help="comma-separated expression ids to probe with (e.g. 1,5,9); neutral always")
    p.add_argument("--texture-from", help="dataset with the same scans whose albedo to warp (e.g. a shared-albedo copy)")
    p.add_argument("--scores", help="save each radius's (P, G) score matrix to this .npz")
    p.add_argument("--processes", type=int, default=2)
    p.add_argument("--plots", help="folder for the sweep plots")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_sweep)


def parse_radii(text: str) -> list[float]:
    """'50,60,inf' -> [50.0, 60.0, inf]; every radius must be > 0."""
    radii = []
    for part in str(text).split(","):
        part = part.strip().lower()
        if not part:
            continue
        try:
            value = math.inf if part in ("inf", "infinity") else float(part)
        except ValueError:
            raise FacescanError(f"--radii: {part!r} is not a number (give mm values like 50,75,inf)") from None
        if not value > 0:
            raise FacescanError(f"--radii: a sphere radius must be > 0 mm, got {part}")
        radii.append(value)
    if not radii:
        raise FacescanError("--radii is empty: give mm values like 50,75,inf")
    return radii


def cmd_sweep(args) -> int:
    """Run the sweep and print its JSON (--json) or a table, one row per radius."""
    from facescan.evaluation.sweep import run_sweep
    euclid = "default" if args.euclidean_matcher is None else (None if args.euclidean_matcher == "none"
                                                              else args.euclidean_matcher)
    result = run_sweep(args.dataset, method=args.method, radii=parse_radii(args.radii), matcher=args.matcher,
                       euclidean_matcher=euclid, iterations=args.iterations, tol=args.tol, n_points=args.points,
                       cache=args.cache, limit_subjects=args.limit_subjects, limit_expressions=args.limit_expressions,
                       expressions=args.expressions, texture_from=args.texture_from, scores=args.scores,
                       processes=args.processes, plots=args.plots)
    if args.json:
        json.dump(result, sys.stdout, indent=2)
        print()
    else:
        f = lambda v: "    n/a" if v is None else f"{v * 100:6.2f}%"  # noqa: E731
        print(f"{'R (mm)':>7} {'stress':>8} {'eq.12':>8} {'iters':>6} {'unconv':>6} {'rank-1':>7} {'EER':>7}  matcher")
        for r in result["radii"]:
            radius = "inf" if r["radius"] is None else f"{r['radius']:g}"
            print(f"{radius:>7} {r['embedding_error_mean']:>8.5f} {r['embedding_error_d_mean']:>8.5f} "
                  f"{r['iterations_median']:>6.0f} {len(r['not_converged']):>6} {f(r['rank1_error'])} {f(r['eer'])}  "
                  f"{r['matcher']}")
        if result["failures"]:
            print(f"{len(result['failures'])} scans failed: " + "; ".join(f"{x['file']}: {x['error']}"
                                                                         for x in result["failures"][:5]))
    return 0
