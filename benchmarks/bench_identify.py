"""Benchmark: identification time per probe against N enrolled face codes, split into code, shortlist and re-rank.

One probe's identification is: its face code (registration to the reference face, depth image,
projection: `code_ms`), its re-ranking signatures ('rigid-upper' and 'rigid-lts': `signature_ms`), the
code index's k nearest (`shortlist_ms`), then the re-ranking ICP on those k only (`rerank_ms`:
'rigid-upper' on k pairs, 'rigid-lts' on the best `top`). Only the shortlist depends on N.

Enrolled codes: the real neutral codes of the dataset's subjects (db30: 30), and beyond them codes
drawn from a Gaussian fitted to real enrolled codes (the neutral codes of the dataset and of the
training dataset the model was learned on), normalized to unit length like real codes
(`synthetic_codes`); the JSON says so in `synthetic_codes`. The ICP stage needs crops, which synthetic
entries have not: a synthetic candidate is matched against a real enrolled crop instead (the cost of
an ICP pair does not depend on whose face it is). Memory: the index's codes and ids in RAM
(`memory_mb`, `bytes_per_person`); the re-ranking signatures stay in the gallery store and are read
for the k candidates only (`rerank_signature_bytes_per_person`).

Needs the trained face code (see `facescan.recognition.face_code.TRAIN_COMMAND`) and db30's crops
(the evaluation's form cache; made on first use).

Usage: python3 benchmarks/bench_identify.py --enrolled 1000[,10000,...] [--probes 12] [--k 10] [--top 3]
       [--backend numpy|faiss-flat|faiss-hnsw|usearch] [--dataset DIR] [--model FILE] --json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.defaults import require_dataset, standard_dataset  # noqa: E402
from facescan.errors import FacescanError  # noqa: E402
from facescan.evaluation.codes import dataset_codes  # noqa: E402
from facescan.recognition import face_code  # noqa: E402
from facescan.recognition.code_index import CodeIndex  # noqa: E402
from facescan.recognition.matchers import get_matcher  # noqa: E402


def synthetic_codes(real: np.ndarray, count: int, *, seed: int = 0) -> np.ndarray:
    """(count, d) float32 unit codes drawn from N(mean, covariance) of `real` codes (n, d), then normalized."""
    rng = np.random.default_rng(seed)
    mean = real.mean(0)
    covariance = np.cov(real, rowvar=False) + 1e-6 * np.eye(real.shape[1])
    factor = np.linalg.cholesky(covariance)
    out = np.empty((count, real.shape[1]), dtype=np.float32)
    for start in range(0, count, 100_000):  # in blocks: 10^6 x d float64 at once is needlessly large
        stop = min(count, start + 100_000)
        z = mean + rng.standard_normal((stop - start, real.shape[1])) @ factor.T
        out[start:stop] = z / np.linalg.norm(z, axis=1, keepdims=True)
    return out


def median_ms(seconds: list[float]) -> float:
    return float(np.median(seconds) * 1e3)


def run(enrolled: int, *, model, gallery_codes, fitted_codes, probe_forms, gallery_forms, k: int, top: int,
        backend: str, seed: int = 0) -> dict:
    """Time `len(probe_forms)` identifications against `enrolled` codes (see the module docstring)."""
    real = len(gallery_codes)
    extra = max(0, enrolled - real)
    index = CodeIndex(model.dim, backend=backend)
    start = time.perf_counter()
    index.add(np.arange(min(real, enrolled)), gallery_codes[:enrolled])
    if extra:
        index.add(np.arange(real, real + extra), synthetic_codes(fitted_codes, extra, seed=seed))
    build_s = time.perf_counter() - start
    first, finer = get_matcher("rigid-upper"), get_matcher("rigid-lts")
    gallery_upper = [first.signature(f) for f in gallery_forms]
    gallery_lts = [finer.signature(f) for f in gallery_forms]
    code_s, signature_s, shortlist_s, rerank_s = [], [], [], []
    for form in probe_forms:
        t0 = time.perf_counter()
        code = model.code(form)
        t1 = time.perf_counter()
        upper, lts = first.signature(form), finer.signature(form)
        t2 = time.perf_counter()
        ids, _ = index.search(code, k)
        t3 = time.perf_counter()
        real_of = [int(i) if i < real else int(i) % real for i in ids[0]]  # synthetic entries: a real crop's cost
        coarse = np.array([first.dissimilarity(upper, gallery_upper[j]) for j in real_of])
        best = np.argsort(coarse)[:top]
        refined = [finer.dissimilarity(lts, gallery_lts[real_of[j]]) + coarse[j] for j in best]
        int(ids[0][best[int(np.argmin(refined))]])
        t4 = time.perf_counter()
        code_s.append(t1 - t0)
        signature_s.append(t2 - t1)
        shortlist_s.append(t3 - t2)
        rerank_s.append(t4 - t3)
    signature_bytes = (gallery_upper[0].values.nbytes + gallery_lts[0].values.nbytes)
    return dict(enrolled=int(enrolled), real_codes=int(min(real, enrolled)), synthetic_codes=int(extra), backend=backend,
                k=k, top=top, probes=len(probe_forms), code_dim=model.dim,
                code_ms_per_probe=median_ms(code_s), signature_ms_per_probe=median_ms(signature_s),
                shortlist_ms_per_probe=median_ms(shortlist_s), shortlist_ms_max=float(max(shortlist_s) * 1e3),
                rerank_ms_per_probe=median_ms(rerank_s),
                total_ms_per_probe=median_ms([a + b + c + d for a, b, c, d in zip(code_s, signature_s, shortlist_s,
                                                                                   rerank_s)]),
                index_build_s=build_s, memory_mb=index.nbytes / 1e6, bytes_per_person=index.nbytes / max(len(index), 1),
                rerank_signature_bytes_per_person=int(signature_bytes))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--enrolled", default="1000", help="enrolled codes, comma-separated (e.g. 1000,10000,100000,1000000)")
    parser.add_argument("--probes", type=int, default=12, help="expressive db30 probes timed (spread over subjects)")
    parser.add_argument("--k", type=int, default=10)
    parser.add_argument("--top", type=int, default=3)
    parser.add_argument("--backend", default="numpy")
    parser.add_argument("--dataset", default=None)
    parser.add_argument("--training-dataset", default=None,
                        help="the model's training dataset (its neutral codes join the fitted distribution)")
    parser.add_argument("--model", default=None)
    parser.add_argument("--json", action="store_true", help="print JSON (always on; kept for the documented command)")
    args = parser.parse_args(argv)
    dataset = require_dataset(args.dataset or standard_dataset())
    try:
        model = face_code.load_model(args.model)
        codes, labels, forms = dataset_codes(model, dataset)
    except FacescanError as error:
        raise SystemExit(f"facescan: error: {error}")
    neutral = [i for i, lab in enumerate(labels) if lab.expression == "neutral" and forms[i] is not None]
    expressive = [i for i, lab in enumerate(labels) if lab.expression != "neutral" and forms[i] is not None]
    fitted = [codes[neutral]]
    training = args.training_dataset or (Path(dataset).parent / model.meta.get("dataset", "")
                                         if model.meta.get("dataset") else None)
    if training and (Path(training) / "manifest.json").is_file():
        train_codes, train_labels, _ = dataset_codes(model, training)
        fitted.append(train_codes[[i for i, lab in enumerate(train_labels) if lab.expression == "neutral"
                                   and np.isfinite(train_codes[i]).all()]])
    fitted_codes = np.vstack(fitted).astype(np.float64)
    rng = np.random.default_rng(0)
    probe_idx = sorted(rng.choice(expressive, size=min(args.probes, len(expressive)), replace=False).tolist())
    runs = []
    for n in [int(v) for v in args.enrolled.split(",")]:
        runs.append(run(n, model=model, gallery_codes=codes[neutral], fitted_codes=fitted_codes,
                        probe_forms=[forms[i] for i in probe_idx], gallery_forms=[forms[i] for i in neutral],
                        k=args.k, top=args.top, backend=args.backend))
        print(json.dumps({key: runs[-1][key] for key in ("enrolled", "code_ms_per_probe", "shortlist_ms_per_probe",
                                                         "rerank_ms_per_probe", "total_ms_per_probe", "memory_mb")}),
              file=sys.stderr)
    common = dict(dataset=str(Path(dataset).name), fitted_on=int(len(fitted_codes)),
                  synthetic="codes beyond the real enrolled ones are drawn from a Gaussian fitted to "
                            f"{len(fitted_codes)} real neutral codes, normalized to unit length")
    print(json.dumps(dict(runs[0], **common) if len(runs) == 1 else dict(common, runs=runs), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
