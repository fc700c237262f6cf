"""Batch enrollment: a folder or a manifest of scans into a gallery, over worker processes or a Dask cluster, resumable.

    enroll_batch("scans/", "staff.sqlite", processes=2)
    enroll_batch("batch.json", "postgresql://station1@db/facescan", scheduler="tcp://10.0.0.5:8786")

What is enrolled
    Each scan's template is made exactly as ``facescan enroll`` makes it (the functions of
    `facescan.station.commands.recognition`: `load_form`, the matchers' signatures, the form
    summary), plus its crop for `Gallery.rebuild`. Workers make templates; this process alone
    writes them, one transaction per person, as they arrive.
Sources
    A folder: every ``*.ply`` (scan) and ``*.npz`` (canonical form) in it, the name being the
    file's stem. A manifest: JSON ``{"scans": [{"file": ..., "name": ...}, ...]}`` (files
    relative to the manifest), or CSV with ``name`` and ``file`` columns. A facescan dataset
    manifest (``facescan sim dataset``: entries with ``subject`` and ``expression``, no
    ``name``) enrolls its neutral scans as ``subject<N>``, as the demo does.
Engines
    ``processes=N`` starts one spawn pool of N workers for the whole batch (each imports
    facescan once); ``processes=1`` makes templates in this process. ``scheduler=ADDRESS``
    sends them to a running Dask scheduler instead (``distributed``; the workers must see the
    scan files at the same paths), and ``scheduler="local"`` starts a `LocalCluster` of N
    worker processes for the batch.
Resuming
    The gallery is the progress record: a person enrolled from the same file by a batch of
    the same settings (``form_meta['batch']``, a digest of the matchers and form options) is
    done, so a batch restarted after a crash or a kill skips what was committed and redoes
    only the rest. A scan that fails (bad file, failed canonization, a name another station
    enrolled meanwhile) is reported under ``failed`` and not recorded, so a restart tries it again.
"""

from __future__ import annotations

import csv
import hashlib
import json
import time
from dataclasses import dataclass
from pathlib import Path

from facescan.errors import FacescanError
from facescan.station.templates import choose_matcher, form_method, form_summary, load_form

SCAN_SUFFIXES = (".ply", ".npz")


@dataclass(frozen=True)
class BatchScan:
    """One scan of a batch: who it is and where the file is."""

    name: str
    path: Path


@dataclass(frozen=True)
class FormOptions:
    """How scans become canonical forms (the options of ``facescan enroll``)."""

    space: str = "r3"
    radius: float | None = None
    n_points: int = 2500
    iterations: int | None = None

    def as_kwargs(self) -> dict:
        return dict(space=self.space, radius=self.radius, n_points=self.n_points, iterations=self.iterations)


# ----------------------------------------------------------------------------- sources
def read_batch(source: str | Path) -> list[BatchScan]:
    """The scans of a folder or a manifest (see the module docstring), in a stable order; names are unique."""
    source = Path(source)
    if source.is_dir():
        scans = [BatchScan(p.stem, p) for p in sorted(source.iterdir()) if p.suffix.lower() in SCAN_SUFFIXES
                 and p.is_file() and not p.name.startswith(".")]
        if not scans:
            raise FacescanError(f"no scans (*.ply, *.npz) in the folder {source}")
    elif source.is_file():
        scans = _read_csv(source) if source.suffix.lower() == ".csv" else _read_json(source)
    else:
        raise FacescanError(f"no folder or manifest at {source}")
    seen: dict[str, Path] = {}
    for scan in scans:
        if scan.name in seen:
            raise FacescanError(f"{source}: the name {scan.name!r} is given to two scans ({seen[scan.name]} and "
                                f"{scan.path}); one scan per person in a batch")
        seen[scan.name] = scan.path
    return scans


def _read_json(manifest: Path) -> list[BatchScan]:
    try:
        document = json.loads(manifest.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as error:
        raise FacescanError(f"{manifest} is not a JSON manifest ({error})") from None
    entries = document.get("scans") if isinstance(document, dict) else None
    if not isinstance(entries, list) or not entries:
        raise FacescanError(f"{manifest}: a manifest is an object with a non-empty 'scans' list of "
                            "{{'file': ..., 'name': ...}}")
    scans = []
    for k, entry in enumerate(entries):
        if not isinstance(entry, dict) or not isinstance(entry.get("file"), str):
            raise FacescanError(f"{manifest}: scans[{k}] has no 'file' string")
        if "name" in entry:
            name = str(entry["name"]).strip()
        elif "subject" in entry:  # a facescan dataset manifest: its neutral scans are the gallery
            if entry.get("expression", "neutral") != "neutral":
                continue
            name = f"subject{entry['subject']}"
        else:
            raise FacescanError(f"{manifest}: scans[{k}] has neither 'name' nor 'subject'")
        if not name:
            raise FacescanError(f"{manifest}: scans[{k}] has an empty name")
        scans.append(BatchScan(name, (manifest.parent / entry["file"]).resolve()))
    return scans


def _read_csv(manifest: Path) -> list[BatchScan]:
    try:
        with open(manifest, newline="") as handle:
            rows = list(csv.DictReader(handle))
    except (OSError, UnicodeDecodeError, csv.Error) as error:
        raise FacescanError(f"{manifest} is not a CSV manifest ({error})") from None
    if not rows or not {"name", "file"} <= set(rows[0]):
        raise FacescanError(f"{manifest}: a CSV manifest needs a header with 'name' and 'file' columns and one row "
                            "per scan")
    return [BatchScan(row["name"].strip(), (manifest.parent / row["file"]).resolve()) for row in rows]


# ----------------------------------------------------------------------------- one template
def scan_template(path: str | Path, matcher_names: tuple | None, options: FormOptions) -> dict:
    """What ``facescan enroll`` stores for one scan: {'signatures', 'form_meta', 'crop'} (the canonical form's crop).

    Module-level, so worker processes and Dask workers can run it.
    """
    form = load_form(path, **options.as_kwargs())
    matchers = [choose_matcher(name, form) for name in (matcher_names or (None,))]
    signatures = [m.signature(form) for m in matchers]
    meta = dict(form_summary(form), source=str(path), method=form_method(form))
    return dict(signatures=signatures, form_meta=meta, crop=form)


def _template_job(job: tuple) -> tuple:
    """Worker: (name, path, matchers, options) -> (name, template or None, error line or None)."""
    name, path, matcher_names, options = job
    try:
        template = scan_template(path, matcher_names, options)
        from facescan.recognition.gallery import StoredCrop
        template["crop"] = StoredCrop.from_form(template["crop"])  # the crop only: a form is 50x larger
        return name, template, None
    except FacescanError as error:
        return name, None, str(error)


def batch_digest(matcher_names: tuple | None, options: FormOptions) -> str:
    """Names the settings a template was made with, so a restart knows which enrollments are its own."""
    text = json.dumps(dict(matchers=list(matcher_names or []), **options.as_kwargs()), sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------- the batch
def enroll_batch(source: str | Path, gallery, *, processes: int = 1, scheduler: str | None = None,
                 matchers: list[str] | None = None, space: str = "r3", radius: float | None = None,
                 n_points: int = 2500, iterations: int | None = None, replace: bool = False,
                 station: str | None = None, progress: bool = True) -> dict:
    """Enroll every scan of `source` (a folder or a manifest) into `gallery` (a path or ``postgresql://`` URL).

    Parameters
    ----------
    processes : int
        Worker processes on the local host (one pool for the whole batch); with `scheduler`,
        the size of a ``"local"`` cluster.
    scheduler : str, optional
        A Dask scheduler address (``tcp://host:8786``), or ``"local"`` for a LocalCluster.
    matchers : list of str, optional
        Matchers whose signatures are stored (default: the method's best, as ``facescan enroll``).
    space, radius, n_points, iterations
        The canonical-form options of ``facescan enroll``.
    replace : bool
        Re-enroll people already in the gallery from another scan or batch (a person this
        batch already enrolled from the same file is always skipped: that is the resume).
    progress : bool
        A tqdm bar on stderr.

    Returns
    -------
    dict
        ``scans`` (in the batch), ``enrolled`` (now), ``skipped`` (done before: resumed),
        ``failed`` ([{name, file, error}]), ``seconds``, ``scans_per_second`` (enrolled now),
        ``engine`` ('in-process', 'processes', 'dask'), ``workers``.
    """
    from tqdm import tqdm

    from facescan.recognition.gallery import Gallery

    if int(processes) < 1:
        raise FacescanError(f"--processes must be at least 1, got {processes}")
    options = FormOptions(space=space, radius=radius, n_points=int(n_points), iterations=iterations)
    matcher_names = tuple(matchers) if matchers else None
    digest = batch_digest(matcher_names, options)
    scans = read_batch(source)
    start = time.perf_counter()
    with Gallery.open(gallery, create=True, station=station) as target:  # a bad gallery fails before any work
        target.require_writable()
        done = _already_enrolled(target, scans, digest)
        todo = [s for s in scans if s.name not in done]
        if not replace:
            taken = [s.name for s in todo if s.name in target]
            if taken:
                raise FacescanError(f"{len(taken)} names of the batch are already enrolled in {target.path} from other "
                                    f"scans (e.g. {taken[0]!r}); pass --replace to re-enroll them")
        jobs = [(s.name, str(s.path), matcher_names, options) for s in todo]
        files = {s.name: str(s.path) for s in todo}
        enrolled, failed = 0, []
        engine, workers = _engine(processes, scheduler)
        bar = tqdm(total=len(scans), initial=len(done), unit="scan", desc="enrolling", disable=not progress)
        try:
            for name, template, error in _run(jobs, engine, workers, scheduler):
                if error is not None:
                    failed.append(dict(name=name, file=files[name], error=error))
                else:
                    meta = dict(template["form_meta"], batch=digest)
                    try:
                        target.enroll(name, template["signatures"], form_meta=meta, crop=template["crop"],
                                      replace=replace)
                        enrolled += 1
                    except FacescanError as refused:  # e.g. another station enrolled the name meanwhile
                        failed.append(dict(name=name, file=files[name], error=str(refused)))
                bar.update()
        finally:
            bar.close()
    seconds = time.perf_counter() - start
    return dict(scans=len(scans), enrolled=enrolled, skipped=len(done), failed=failed, seconds=seconds,
                scans_per_second=enrolled / seconds if seconds > 0 else None, engine=engine, workers=workers)


def _already_enrolled(gallery, scans: list[BatchScan], digest: str) -> set[str]:
    """Names of `scans` this batch (same settings, same file) has committed before."""
    wanted = {s.name: str(s.path) for s in scans}
    done = set()
    for name, meta in gallery.form_metas(list(wanted)).items():
        if meta.get("batch") == digest and meta.get("source") == wanted[name]:
            done.add(name)
    return done


def _engine(processes: int, scheduler: str | None) -> tuple[str, int]:
    if scheduler:
        return "dask", int(processes)
    return ("processes", int(processes)) if processes > 1 else ("in-process", 1)


def _run(jobs: list, engine: str, workers: int, scheduler: str | None):
    """(name, template, error) for every job, in order of completion, on the chosen engine."""
    if not jobs:
        return
    if engine == "in-process":
        for job in jobs:
            yield _template_job(job)
    elif engine == "processes":
        from multiprocessing import get_context
        with get_context("spawn").Pool(min(workers, len(jobs))) as pool:
            yield from pool.imap_unordered(_template_job, jobs)
    else:
        yield from _run_dask(jobs, workers, scheduler)


def _run_dask(jobs: list, workers: int, scheduler: str):
    try:
        from distributed import Client, LocalCluster, as_completed
    except ImportError:
        raise FacescanError("--scheduler needs Dask's distributed package: pip install distributed") from None
    cluster = None
    try:
        if scheduler == "local":
            cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
            client = Client(cluster)
        else:
            try:
                client = Client(scheduler, timeout=30)
            except (OSError, TimeoutError) as error:
                raise FacescanError(f"cannot reach the Dask scheduler at {scheduler} ({error}); start it "
                                    "(dask scheduler) or pass another --scheduler address") from None
        with client:
            futures = client.map(_template_job, jobs, pure=False)
            for future in as_completed(futures):
                yield future.result()
    finally:
        if cluster is not None:
            cluster.close()
