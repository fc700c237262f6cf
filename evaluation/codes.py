"""Face codes over datasets: training the code on a training dataset, codes of every scan, shortlist recall.

The face code (`facescan.recognition.face_code`) is learned on simulated *training* subjects, a
dataset of its own (other seeds than any test dataset), and evaluated on test datasets such as db30:

    facescan sim dataset --subjects 60 --twins 6 --expressions 26 --seed 1001 --out out/datasets/train60
    python3 -m facescan.evaluation.codes train --dataset out/datasets/train60 [--out MODEL.npz]

Crops come from the evaluation's form cache (`canonize_dataset`, method 'rigid'); each crop's
registered depth image depends only on the model's reference face, so it is cached once per
(dataset, reference) under the dataset's ``.codes/`` folder and every projection variant reuses it.
"""

from __future__ import annotations

import argparse
import hashlib
import sys
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError
from facescan.evaluation.datasets import canonize_dataset, form_cache_path, load_dataset_manifest
from facescan.evaluation.metrics import ScanLabel
from facescan.evaluation.parallel import map_jobs
from facescan.recognition import face_code as fc
from facescan.recognition.verification import DEFAULT_FAR, Verifier, calibrate_verifier, verifier_path

N_POINTS = 2500


def dataset_crops(dataset_dir, *, processes: int = 2, progress: bool = False) -> tuple[list, list[dict]]:
    """Every scan's rigid crop (None where canonization failed) and the manifest's scan entries.

    The form cache is used pinned (`canonize_dataset(check_code_version=False)`): a crop once made is
    kept while the canonization code changes, so codes, training and tests stay on one set of crops;
    `cache_code_versions(forms)` says which code made them.
    """
    scans = load_dataset_manifest(dataset_dir)["scans"]
    forms, _ = canonize_dataset(dataset_dir, scans, method="rigid", radius=float("inf"), n_points=N_POINTS,
                                processes=processes, progress=progress, check_code_version=False)
    return forms, scans


def _depth_job(job: tuple) -> tuple[int, np.ndarray | None]:
    index, form_path, grid, reference = job
    from facescan.recognition.canonical import CanonicalForm
    model = fc.FaceCodeModel(grid, "face", reference, np.zeros(int(grid.region_mask("face").sum())),
                             np.zeros((int(grid.region_mask("face").sum()), 1)))
    form = CanonicalForm.load(form_path)
    try:
        return index, fc.registered_depth(form, fc.register_to_reference(form, model.target), grid)
    except FacescanError:
        return index, None


def reference_key(reference: np.ndarray, grid: fc.CodeGrid) -> str:
    """12 hex digits naming a reference face and grid (the cache key of registered depth images)."""
    digest = hashlib.sha1(np.nan_to_num(np.asarray(reference, dtype=np.float64), nan=-1e9).tobytes())
    digest.update(repr(sorted(grid.__dict__.items())).encode())
    return digest.hexdigest()[:12]


def registered_depths(dataset_dir, forms: list, scans: list[dict], reference: np.ndarray, grid: fc.CodeGrid, *,
                      processes: int = 2) -> np.ndarray:
    """(n, H * W) float64 registered depth images of a dataset's crops (NaN rows for failed crops).

    Cached per (dataset, reference, grid) in ``DATASET/.codes/``; scans missing from the cache
    (a dataset scanned further, an interrupted run) are computed and added.
    """
    dataset_dir = Path(dataset_dir)
    cache = dataset_dir / ".codes" / f"depths_{reference_key(reference, grid)}_n{N_POINTS}.npz"
    known: dict[str, np.ndarray] = {}
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as data:
            known = dict(zip(data["files"].tolist(), data["depths"]))
    depths = np.full((len(scans), grid.shape[0] * grid.shape[1]), np.nan)
    jobs = []
    for i, (form, scan) in enumerate(zip(forms, scans)):
        if scan["file"] in known:
            depths[i] = known[scan["file"]]
        elif form is not None:
            jobs.append((i, str(form_cache_path(dataset_dir / ".forms", scan["file"], method="rigid",
                                                radius=float("inf"), n_points=N_POINTS)), grid, reference))
    if not jobs:
        return depths
    for index, depth in map_jobs(_depth_job, jobs, processes=processes):
        if depth is not None:
            depths[index] = depth
            known[scans[index]["file"]] = depth
    cache.parent.mkdir(parents=True, exist_ok=True)
    files = sorted(known)
    partial = cache.with_name(cache.stem + ".partial.npz")
    np.savez(partial, files=np.array(files), depths=np.stack([known[f] for f in files]))
    partial.replace(cache)
    return depths


def residuals_of(depths: np.ndarray, reference: np.ndarray, grid: fc.CodeGrid, region: str) -> np.ndarray:
    """(n, c) raw code vectors of registered depth images on a region's cells."""
    mask = grid.region_mask(region)
    return np.stack([fc.residual_vector(d, reference, mask) for d in depths])


def training_reference(dataset_dir, forms: list, scans: list[dict], grid: fc.CodeGrid) -> np.ndarray:
    """The reference face of a training dataset's neutral crops (`face_code.build_reference`), cached."""
    neutral = [i for i, (f, s) in enumerate(zip(forms, scans)) if f is not None and s.get("expression") == "neutral"]
    digest = hashlib.sha1(repr(sorted(grid.__dict__.items())).encode())
    digest.update("\n".join(scans[i]["file"] for i in neutral).encode())
    cache = Path(dataset_dir) / ".codes" / f"reference_{digest.hexdigest()[:12]}_n{N_POINTS}.npz"
    if cache.is_file():
        with np.load(cache, allow_pickle=False) as data:
            return data["reference"]
    reference = fc.build_reference([forms[i] for i in neutral], grid)
    cache.parent.mkdir(parents=True, exist_ok=True)
    np.savez(cache, reference=reference)
    return reference


def training_vectors(dataset_dir, *, region: str, grid: fc.CodeGrid, processes: int = 2, progress: bool = False):
    """(reference, residuals (n, c), subjects (n,), neutral (n,) bool, usable crops) of a training dataset."""
    forms, scans = dataset_crops(dataset_dir, processes=processes, progress=progress)
    reference = training_reference(dataset_dir, forms, scans, grid)
    depths = registered_depths(dataset_dir, forms, scans, reference, grid, processes=processes)
    usable = [i for i, f in enumerate(forms) if f is not None and np.isfinite(depths[i]).any()]
    residuals = residuals_of(depths[usable], reference, grid, region)
    subjects = np.array([int(scans[i]["subject"]) for i in usable])
    neutral = np.array([scans[i].get("expression") == "neutral" for i in usable])
    return reference, residuals, subjects, neutral, [forms[i] for i in usable]


def train_on_dataset(dataset_dir, *, region: str = "upper", grid: fc.CodeGrid = fc.CodeGrid(),
                     pca_dims: int = fc.PCA_DIMS, regularization: float = fc.REGULARIZATION,
                     lda_dims: int | None = fc.LDA_DIMS, processes: int = 2,
                     progress: bool = False) -> tuple[fc.FaceCodeModel, Verifier]:
    """A face-code model trained on every scan of a (training) dataset, and its calibrated verifier.

    The reference face comes from the dataset's neutral scans; the verifier's cohort is the model's
    codes of those neutral scans, its thresholds come from subject-disjoint cross-fitting
    (`verification.calibrate_verifier`).
    """
    reference, residuals, subjects, neutral, forms = training_vectors(dataset_dir, region=region, grid=grid,
                                                                      processes=processes, progress=progress)
    manifest = load_dataset_manifest(dataset_dir)
    meta = dict(dataset=Path(dataset_dir).name, dataset_seed=manifest.get("seed"),
                subject_seeds=sorted(int(s["seed"]) for s in manifest.get("subjects", []) if "seed" in s))
    model = fc.train_code(forms, subjects, region=region, grid=grid, pca_dims=pca_dims, regularization=regularization,
                          lda_dims=lda_dims, meta=meta, residuals=residuals, reference=reference)

    def fit(x, labels):
        mean, projection, _ = fc.fit_projection(x, labels, pca_dims=pca_dims, regularization=regularization,
                                                lda_dims=lda_dims)
        return lambda r: fc.project_codes(r, mean, projection)
    twins = {int(s["subject"]): int(s["twin_of"]) for s in manifest.get("subjects", []) if s.get("twin_of") is not None}
    twins.update({b: a for a, b in list(twins.items())})
    verifier = calibrate_verifier(residuals, subjects, neutral, fit, cohort_codes=model.project(residuals[neutral]),
                                  twins=twins)
    verifier.meta.update(model=meta)
    return model, verifier


def dataset_codes(model: fc.FaceCodeModel, dataset_dir, *, processes: int = 2) -> tuple[np.ndarray, list[ScanLabel], list]:
    """(n, d) float32 codes of every scan of a dataset (NaN rows where the crop failed), labels and crops."""
    forms, scans = dataset_crops(dataset_dir, processes=processes)
    depths = registered_depths(dataset_dir, forms, scans, model.reference, model.grid, processes=processes)
    residuals = residuals_of(depths, model.reference, model.grid, model.region)
    codes = model.project(residuals)
    codes[~np.isfinite(depths).any(1)] = np.nan
    return codes, [ScanLabel.from_manifest(s) for s in scans], forms


def gallery_split(labels: list[ScanLabel], usable: np.ndarray | None = None) -> tuple[list[int], list[int]]:
    """(gallery indices: each subject's neutral scan, probe indices: every expressive scan), the paper's protocol."""
    usable = np.ones(len(labels), dtype=bool) if usable is None else usable
    gallery = [i for i, lab in enumerate(labels) if usable[i] and lab.expression == "neutral"]
    probes = [i for i, lab in enumerate(labels) if usable[i] and lab.expression != "neutral"]
    return gallery, probes


def _main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python3 -m facescan.evaluation.codes",
                                     description="train the face code on a training dataset (never test subjects)")
    sub = parser.add_subparsers(dest="command", required=True)
    train = sub.add_parser("train", help="learn the reference face and the PCA -> LDA projection; write the model")
    train.add_argument("--dataset", required=True, help="training dataset folder (facescan sim dataset ...)")
    train.add_argument("--out", default=None, help=f"model file (default: ${fc.MODEL_SETTING} or the user cache)")
    train.add_argument("--region", default="upper", choices=sorted(fc.REGIONS))
    train.add_argument("--pca-dims", type=int, default=fc.PCA_DIMS)
    train.add_argument("--lda-dims", type=int, default=fc.LDA_DIMS)
    train.add_argument("--processes", type=int, default=2)
    args = parser.parse_args(argv)
    try:
        model, verifier = train_on_dataset(args.dataset, region=args.region, pca_dims=args.pca_dims,
                                           lda_dims=args.lda_dims, processes=args.processes, progress=True)
        path = model.save(args.out or fc.default_model_path())
        verifier.save(verifier_path(path))
    except FacescanError as error:
        print(f"facescan: error: {error}", file=sys.stderr)
        return 2
    print(f"wrote face-code model ({model.dim} dimensions, region {model.region}, "
          f"{model.meta['training_subjects']} training subjects) to {path} and its verifier (default threshold "
          f"{verifier.default_threshold:.3f} at FAR {DEFAULT_FAR:g}) to {verifier_path(path)}")
    return 0


if __name__ == "__main__":
    sys.exit(_main())
