"""Fingerprints of canonization and matching on a fixed set of scans, as JSON: a refactoring must not change them.

For each scan of a fixed list (db30 subjects x expressions, open mouths included),
SHA-1 digests of the rigid crop and the R^3 and S^3 canonical forms (points, faces,
landmarks), and of the (probe x gallery) score matrices of the matchers the product
ranks with. Run it before and after a change and compare the two files:

    python3 benchmarks/check_same_results.py --out before.json
    ...change...
    python3 benchmarks/check_same_results.py --out after.json && cmp before.json after.json

The dataset is `out/datasets/db30` or `$FACESCAN_BENCH_DATASET` (see the README).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from defaults import require_dataset, standard_dataset  # noqa: E402

from facescan.geometry.mesh_io import read_ply  # noqa: E402
from facescan.recognition.canonize import canonize  # noqa: E402
from facescan.recognition.matchers import dissimilarity_matrix, get_matcher  # noqa: E402

SUBJECTS = (0, 1, 2, 3)
EXPRESSIONS = (0, 3, 6, 13)        # neutral (the gallery), then probes with a smile, an open mouth, a puff
MATCHERS = {"rigid": ("rigid-upper", "rigid-lts", "fusion-rigid", "rerank-rigid"), "r3": ("disc", "moments")}
SPACES = ("rigid", "r3", "s3")


def digest(*arrays) -> str:
    """12 hex digits of SHA-1 over the arrays' dtypes, shapes and bytes."""
    h = hashlib.sha1()
    for a in arrays:
        a = np.ascontiguousarray(a)
        h.update(f"{a.dtype}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:12]


def form_digest(form) -> str:
    landmarks = np.array(sorted(form.landmarks.items(), key=lambda kv: kv[0]), dtype=object)
    names = ",".join(k for k, _ in landmarks) if len(landmarks) else ""
    return digest(form.points, form.faces, form.surface_points,
                  np.array([v for _, v in landmarks], np.int64)) + ":" + hashlib.sha1(names.encode()).hexdigest()[:6]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--dataset", type=Path, default=None)
    parser.add_argument("--out", type=Path, default=None, help="write the JSON here too")
    args = parser.parse_args()
    dataset = require_dataset(args.dataset or standard_dataset())
    scans = [f"s{s:03d}_e{e:02d}" for s in SUBJECTS for e in EXPRESSIONS]
    forms = {space: {} for space in SPACES}
    result = {"scans": scans, "forms": {}, "scores": {}}
    for name in scans:
        surface = read_ply(dataset / f"{name}.ply")
        for space in SPACES:
            form = canonize(surface, space=space)
            forms[space][name] = form
            result["forms"][f"{space}/{name}"] = form_digest(form)
    gallery = [f"s{s:03d}_e00" for s in SUBJECTS]
    probes = [n for n in scans if not n.endswith("_e00")]
    for space, names in MATCHERS.items():
        for matcher_name in names:
            matcher = get_matcher(matcher_name)
            g = [matcher.signature(forms[space][n]) for n in gallery]
            p = [matcher.signature(forms[space][n]) for n in probes]
            result["scores"][matcher_name] = digest(np.round(dissimilarity_matrix(matcher, p, g), 9))
    text = json.dumps(result, indent=1, sort_keys=True)
    if args.out:
        args.out.write_text(text + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
