"""Datasets for evaluation: the manifest, which scans to use, and their canonical forms made once and cached.

A dataset folder holds PLY scans and a manifest.json (`facescan.sim.dataset`). Canonical
forms are cached beside it (default DATASET/.forms), one file per (scan, method, radius, N),
and each cached form carries a hash of the canonization code that made it, so a form made by
other code is made again (`form_code_version`).
"""

from __future__ import annotations

import functools
import hashlib
import math
import traceback
from pathlib import Path

from tqdm import tqdm

import facescan.recognition
from facescan.errors import FacescanError
from facescan.evaluation.parallel import map_jobs
from facescan.geometry.mesh_io import read_ply
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.canonize import canonize
from facescan.sim.dataset import load_manifest


def load_dataset_manifest(dataset_dir) -> dict:
    """The dataset's manifest.json, validated by `facescan.sim.dataset.load_manifest` (FacescanError if it is not one)."""
    return load_manifest(dataset_dir)


def select_scans(manifest: dict, *, max_subjects: int | None = None, max_expressions: int | None = None) -> list[dict]:
    """Manifest scan entries, limited to the first subjects and the first expressions of each (neutral kept)."""
    scans = manifest["scans"]
    subjects = sorted({int(s["subject"]) for s in scans})
    if max_subjects is not None:
        subjects = subjects[:max_subjects]
    keep, per_subject = [], {}
    for scan in scans:
        subject = int(scan["subject"])
        if subject not in subjects:
            continue
        if scan.get("expression", "neutral") != "neutral":
            per_subject[subject] = per_subject.get(subject, 0) + 1
            if max_expressions is not None and per_subject[subject] > max_expressions:
                continue
        keep.append(scan)
    return keep


def form_cache_path(cache_dir, scan_file: str, *, method: str, radius: float, n_points: int) -> Path:
    """Where the canonical form of one scan is cached: one file per (scan, method, radius, N)."""
    space = "crop" if method == "rigid" else method
    r = "" if method in ("r3", "rigid", "r2") else f"_R{'inf' if math.isinf(radius) else f'{radius:g}'}"
    return Path(cache_dir) / f"{Path(scan_file).stem}.{space}{r}_n{n_points}.npz"


# The modules whose code decides a canonical form. A cached form made by other code is stale:
# its file name (scan, method, R, N) cannot tell, so each form carries a hash of this code.
FORM_CODE_MODULES = ("geometry.surface", "geometry.rowwise", "geometry.topology", "geometry.measures",
                     "geometry.heightmap", "geometry.remesh", "recognition.nose", "recognition.clean",
                     "recognition.landmarks", "recognition.mask", "recognition.geodesics", "recognition.smacof",
                     "recognition.spherical", "recognition.canonize")


@functools.lru_cache(maxsize=1)
def form_code_version() -> str:
    """12 hex digits of SHA-1 over the source of `FORM_CODE_MODULES` (stored as ``meta['code_version']``)."""
    digest = hashlib.sha1()
    floors = Path(facescan.recognition.__file__).resolve().parents[1]   # the folder holding the floors' folders
    for name in FORM_CODE_MODULES:
        digest.update((floors / f"{name.replace('.', '/')}.py").read_bytes())
    return digest.hexdigest()[:12]


def load_current_form(path, *, check_code_version: bool = True):
    """The CanonicalForm cached at `path` if it is readable and made by the current code, else None.

    ``check_code_version=False`` accepts a readable form made by any code (a pinned cache: forms of
    one fixed code snapshot, kept while the canonization code changes; its version is in
    ``form.meta['code_version']`` for the caller to report).
    """
    path = Path(path)
    if not path.is_file():
        return None
    try:
        form = CanonicalForm.load(path)
    except FacescanError:
        return None
    if not check_code_version:
        return form
    return form if form.meta.get("code_version") == form_code_version() else None


def cached_form_is_current(path) -> bool:
    """True if `path` holds a readable form made by the current canonization code."""
    return load_current_form(path) is not None


def cache_code_versions(forms: list) -> dict[str, int]:
    """How many of `forms` (None entries skipped) each canonization code version made ('unknown' if unrecorded)."""
    counts: dict[str, int] = {}
    for form in forms:
        if form is not None:
            key = str(form.meta.get("code_version", "unknown"))
            counts[key] = counts.get(key, 0) + 1
    return counts


def _canonize_job(job: tuple) -> tuple:
    """Worker: canonize one scan (or load its cached form). Returns (index, cache path or None, error or None)."""
    index, scan_path, cache_path, method, radius, n_points = job
    cache_path = Path(cache_path)
    if cached_form_is_current(cache_path):
        return index, str(cache_path), None
    cache_path.unlink(missing_ok=True)  # a stale, broken or older-code entry is recomputed
    try:
        form = canonize(read_ply(scan_path), space=method, radius=radius, n_points=n_points)
        form.meta["scan_file"] = Path(scan_path).name
        form.meta["code_version"] = form_code_version()
        form.save(cache_path)
        return index, str(cache_path), None
    except FacescanError as error:
        return index, None, str(error)
    except Exception as error:  # a bug in a stage: report it with the scan instead of losing the whole run
        return index, None, _describe_unexpected(error)


def _describe_unexpected(error: Exception) -> str:
    """One line naming an unexpected exception and the innermost frame of facescan's code it came from."""
    frames = traceback.extract_tb(error.__traceback__)
    ours = [f for f in frames if "/site-packages/" not in f.filename and "/lib/python" not in f.filename]
    where = (ours or frames)[-1]
    return f"unexpected {type(error).__name__} in {Path(where.filename).name}:{where.lineno} ({where.name}): {error}"


def canonize_dataset(dataset_dir, scans: list[dict], *, method: str, radius: float, n_points: int = 2500,
                     cache_dir=None, processes: int = 2, progress: bool = True,
                     check_code_version: bool = True) -> tuple[list, list]:
    """Canonize every scan once (cached under `cache_dir`, default DATASET/.forms), in parallel.

    ``check_code_version=False`` uses every readable cached form as it is, whatever code made it
    (a pinned cache, see `load_current_form`; `cache_code_versions` says which code that was);
    scans missing from the cache are still canonized with the current code.

    Returns
    -------
    forms : list of CanonicalForm or None (None where canonization failed)
    failures : list of {file, error}
    """
    dataset_dir = Path(dataset_dir)
    cache_dir = Path(cache_dir) if cache_dir else dataset_dir / ".forms"
    cache_dir.mkdir(parents=True, exist_ok=True)
    results, todo = [None] * len(scans), []
    for i, scan in enumerate(scans):
        cached = form_cache_path(cache_dir, scan["file"], method=method, radius=radius, n_points=n_points)
        if method == "rigid":  # an R^3 form carries its crop: reuse it rather than cropping again
            r3 = form_cache_path(cache_dir, scan["file"], method="r3", radius=math.inf, n_points=n_points)
            results[i] = load_current_form(r3, check_code_version=check_code_version)
        if results[i] is None:
            results[i] = load_current_form(cached, check_code_version=check_code_version)
        if results[i] is None:
            todo.append((i, str(dataset_dir / scan["file"]), str(cached), method, radius, n_points))
    bar = None
    if progress:
        bar = tqdm(total=len(scans), initial=len(scans) - len(todo), desc=f"canonize ({method})", unit="scan")
    outcomes = map_jobs(_canonize_job, todo, processes=processes, bar=bar)
    if bar:
        bar.close()
    failures = []
    for index, path, error in outcomes:
        if error is None:
            results[index] = CanonicalForm.load(path)
        else:
            failures.append(dict(file=scans[index]["file"], error=error))
    return results, failures
