"""The enrolled-faces gallery: one SQLite file of names and signatures, for 1:N identify and 1:1 verify.

File layout (schema version 1)
------------------------------
``facescan_gallery(key TEXT PRIMARY KEY, value TEXT)``
    ``format = 'facescan-gallery'``, ``format_version = '1'``, ``created`` (unix seconds) and
    ``threshold:<matcher>`` rows (a verification threshold calibrated by ``facescan eval``).
``subjects(id INTEGER PRIMARY KEY, name TEXT UNIQUE, created REAL, form_meta TEXT)``
    One row per enrolled person; ``form_meta`` is the JSON metadata of the canonical form(s)
    that were enrolled (space, radius, stress, timings, source scan).
``signatures(subject_id, matcher, idx, shape, data, meta)``
    Signatures as little-endian float64 blobs with their shape as JSON, never pickles;
    a person may have several signatures per matcher (``idx`` 0, 1, ...).

Every write is one SQLite transaction (rollback journal), so a crash or a kill in the
middle of `Gallery.enroll` leaves the file exactly as it was. A new gallery is built in a
side file and renamed into place, so a half-created gallery never appears at the target
path. Opening anything that is not a facescan gallery raises `FacescanError` and never
modifies the file.
"""

from __future__ import annotations

import json
import math
import os
import sqlite3
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.canonical import Signature

GALLERY_FORMAT = "facescan-gallery"
GALLERY_VERSION = 1
_SQLITE_MAGIC = b"SQLite format 3\x00"
_BLOB_DTYPE = np.dtype("<f8")

_SCHEMA = """
CREATE TABLE facescan_gallery (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE subjects (
    id INTEGER PRIMARY KEY,
    name TEXT NOT NULL UNIQUE,
    created REAL NOT NULL,
    form_meta TEXT NOT NULL
);
CREATE TABLE signatures (
    subject_id INTEGER NOT NULL REFERENCES subjects(id) ON DELETE CASCADE,
    matcher TEXT NOT NULL,
    idx INTEGER NOT NULL,
    shape TEXT NOT NULL,
    data BLOB NOT NULL,
    meta TEXT NOT NULL,
    PRIMARY KEY (subject_id, matcher, idx)
);
CREATE INDEX signatures_by_matcher ON signatures(matcher);
"""
_EXPECTED_TABLES = {"facescan_gallery", "subjects", "signatures"}

Dissimilarity = Callable[[Signature, Signature], float]


@dataclass(frozen=True)
class Match:
    """One row of an identification: an enrolled name and its dissimilarity to the probe (lower = closer)."""

    name: str
    score: float


@dataclass(frozen=True)
class Verification:
    """A 1:1 decision: accepted when ``score <= threshold``."""

    name: str
    score: float
    threshold: float
    accepted: bool


@dataclass(frozen=True)
class Enrollment:
    """What the gallery holds for one person."""

    name: str
    created: float
    form_meta: dict
    signatures: dict  # matcher -> list[Signature]


class Gallery:
    """An open gallery file. Use `Gallery.open(path)` (existing) or `Gallery.open(path, create=True)`.

    Use as a context manager or call `close()`; every method that writes commits before it returns.
    """

    def __init__(self, path: Path, connection: sqlite3.Connection):
        self.path = path
        self._db = connection

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, path: str | Path, *, create: bool = False) -> "Gallery":
        """Open the gallery at `path`; with ``create=True`` a missing file becomes a new empty gallery.

        Raises
        ------
        FacescanError
            The file is missing (and ``create`` is False), is not an SQLite database, is an
            SQLite database of another schema, is damaged or half-written, or has a newer
            format version. The file is never modified in these cases.
        """
        path = Path(path)
        if not path.exists():
            if not create:
                raise FacescanError(f"no gallery at {path}; enroll a face first (facescan enroll --gallery {path} ...)")
            _create_file(path)
        elif path.is_dir():
            raise FacescanError(f"{path} is a directory, not a gallery file")
        _check_sqlite_header(path)
        try:
            # mode=rw: never let SQLite create or silently replace anything at this path.
            connection = sqlite3.connect(f"file:{path}?mode=rw", uri=True, isolation_level=None, timeout=10.0)
        except sqlite3.Error as error:
            raise FacescanError(f"cannot open gallery {path}: {error}") from None
        try:
            _check_schema(connection, path)
            connection.execute("PRAGMA foreign_keys = ON")
        except BaseException:
            connection.close()
            raise
        return cls(path, connection)

    def close(self) -> None:
        self._db.close()

    def __enter__(self) -> "Gallery":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ writing
    def enroll(self, name: str, signatures: Iterable[Signature], *, form_meta: dict | None = None,
               replace: bool = False, created: float | None = None) -> None:
        """Add person `name` with `signatures` (any number per matcher) in one transaction.

        Parameters
        ----------
        name : str
            Non-empty; unique in the gallery.
        signatures : iterable of Signature
            Consumed inside the transaction: if producing or storing any of them fails,
            nothing of this enrollment is kept.
        form_meta : dict, optional
            JSON-serialisable metadata of the canonical form(s) enrolled.
        replace : bool
            Replace an existing person of that name instead of failing.
        """
        name = _check_name(name)
        meta_json = _to_json(form_meta or {}, "form metadata")
        with self._transaction():
            row = self._db.execute("SELECT id FROM subjects WHERE name = ?", (name,)).fetchone()
            if row is not None:
                if not replace:
                    raise FacescanError(f"{name!r} is already enrolled in {self.path}; pass --replace to overwrite it")
                self._db.execute("DELETE FROM signatures WHERE subject_id = ?", (row[0],))
                self._db.execute("DELETE FROM subjects WHERE id = ?", (row[0],))
            subject_id = self._db.execute(
                "INSERT INTO subjects (name, created, form_meta) VALUES (?, ?, ?)",
                (name, time.time() if created is None else float(created), meta_json)).lastrowid
            counts: dict[str, int] = {}
            for signature in signatures:
                if not isinstance(signature, Signature):
                    raise FacescanError(f"enroll takes Signature objects, got {type(signature).__name__}")
                idx = counts.get(signature.matcher, 0)
                counts[signature.matcher] = idx + 1
                shape, blob = _encode(signature.values)
                self._db.execute(
                    "INSERT INTO signatures (subject_id, matcher, idx, shape, data, meta) VALUES (?, ?, ?, ?, ?, ?)",
                    (subject_id, signature.matcher, idx, shape, blob, _to_json(signature.meta, "signature metadata")))
            if not counts:
                raise FacescanError(f"nothing to enroll for {name!r}: no signatures given")

    def remove(self, name: str) -> None:
        """Delete person `name` (FacescanError if absent)."""
        with self._transaction():
            cursor = self._db.execute("DELETE FROM subjects WHERE name = ?", (name,))
            if cursor.rowcount == 0:
                raise FacescanError(f"{name!r} is not enrolled in {self.path}")

    def set_threshold(self, matcher: str, threshold: float) -> None:
        """Store the verification threshold for `matcher` (e.g. the EER threshold from an evaluation)."""
        if not math.isfinite(threshold):
            raise FacescanError(f"a verification threshold must be finite, got {threshold}")
        with self._transaction():
            self._db.execute("INSERT OR REPLACE INTO facescan_gallery (key, value) VALUES (?, ?)",
                             (f"threshold:{matcher}", repr(float(threshold))))

    # ------------------------------------------------------------------ reading
    def names(self) -> list[str]:
        return [row[0] for row in self._db.execute("SELECT name FROM subjects ORDER BY name")]

    def __len__(self) -> int:
        return self._db.execute("SELECT COUNT(*) FROM subjects").fetchone()[0]

    def __contains__(self, name: str) -> bool:
        return self._db.execute("SELECT 1 FROM subjects WHERE name = ?", (name,)).fetchone() is not None

    def matchers(self) -> list[str]:
        """Matcher names that have at least one enrolled signature."""
        return [row[0] for row in self._db.execute("SELECT DISTINCT matcher FROM signatures ORDER BY matcher")]

    def threshold(self, matcher: str) -> float | None:
        row = self._db.execute("SELECT value FROM facescan_gallery WHERE key = ?", (f"threshold:{matcher}",)).fetchone()
        return None if row is None else float(row[0])

    def get(self, name: str) -> Enrollment:
        row = self._db.execute("SELECT id, created, form_meta FROM subjects WHERE name = ?", (name,)).fetchone()
        if row is None:
            raise FacescanError(f"{name!r} is not enrolled in {self.path}; enrolled: {', '.join(self.names()) or 'nobody'}")
        signatures: dict[str, list[Signature]] = {}
        for matcher, shape, blob, meta in self._db.execute(
                "SELECT matcher, shape, data, meta FROM signatures WHERE subject_id = ? ORDER BY matcher, idx", (row[0],)):
            signatures.setdefault(matcher, []).append(Signature(matcher, _decode(shape, blob, self.path), json.loads(meta)))
        return Enrollment(name=name, created=row[1], form_meta=json.loads(row[2]), signatures=signatures)

    def signatures(self, matcher: str) -> list[tuple[str, Signature]]:
        """All (name, signature) pairs enrolled for `matcher`, ordered by name."""
        rows = self._db.execute(
            "SELECT s.name, g.shape, g.data, g.meta FROM signatures g JOIN subjects s ON s.id = g.subject_id "
            "WHERE g.matcher = ? ORDER BY s.name, g.idx", (matcher,)).fetchall()
        return [(name, Signature(matcher, _decode(shape, blob, self.path), json.loads(meta)))
                for name, shape, blob, meta in rows]

    def identify(self, probe: Signature, *, dissimilarity: Dissimilarity | None = None,
                 matrix: Callable | None = None, top: int | None = None) -> list[Match]:
        """1:N: every enrolled person ranked by dissimilarity to `probe` (closest first).

        A person's score is the smallest dissimilarity over their signatures of the probe's
        matcher. `dissimilarity` defaults to that matcher's (``facescan.recognition.matchers``);
        `matrix(probes, gallery) -> (P, G)` scores the whole gallery at once instead (matchers
        that normalize a probe's scores over the gallery, e.g. an unfitted fusion, need it).
        """
        enrolled = self.signatures(probe.matcher)
        if not enrolled:
            have = ", ".join(self.matchers()) or "none"
            raise FacescanError(f"no signatures for matcher {probe.matcher!r} in {self.path} (it has: {have}); "
                                "enroll with that matcher or identify with one it has")
        if matrix is not None:
            scores = np.asarray(matrix([probe], [s for _, s in enrolled]), dtype=np.float64).reshape(-1)
        else:
            dissimilarity = dissimilarity or _matcher_dissimilarity(probe.matcher)
            scores = [float(dissimilarity(probe, signature)) for _, signature in enrolled]
        best: dict[str, float] = {}
        for (name, _), score in zip(enrolled, scores):
            best[name] = min(float(score), best.get(name, math.inf))
        ranked = sorted((Match(name, score) for name, score in best.items()), key=lambda m: (m.score, m.name))
        return ranked if top is None else ranked[: max(int(top), 0)]

    def verify(self, name: str, probe: Signature, *, threshold: float | None = None,
               dissimilarity: Dissimilarity | None = None, matrix: Callable | None = None) -> Verification:
        """1:1: accept when the probe's dissimilarity to `name` is at most `threshold`.

        `threshold` defaults to the one stored for the probe's matcher (`set_threshold`).
        `matrix(probes, gallery) -> (P, G)` scores the probe against every enrolled signature of its
        matcher at once (the gallery as cohort), for matchers whose scores are normalized per probe over
        the gallery (e.g. 'fusion-rigid'); the threshold is then on that normalized scale.
        """
        if threshold is None:
            threshold = self.threshold(probe.matcher)
            if threshold is None:
                raise FacescanError(f"no verification threshold for matcher {probe.matcher!r} in {self.path}: "
                                    "pass --threshold T (e.g. the eer_threshold printed by facescan eval)")
        enrollment = self.get(name)
        candidates = enrollment.signatures.get(probe.matcher)
        if not candidates:
            raise FacescanError(f"{name!r} has no signature for matcher {probe.matcher!r}; "
                                f"it has: {', '.join(enrollment.signatures) or 'none'}")
        if matrix is not None:
            enrolled = self.signatures(probe.matcher)
            row = np.asarray(matrix([probe], [s for _, s in enrolled]), dtype=np.float64).reshape(-1)
            score = min(float(v) for (who, _), v in zip(enrolled, row) if who == name)
        else:
            dissimilarity = dissimilarity or _matcher_dissimilarity(probe.matcher)
            score = min(float(dissimilarity(probe, s)) for s in candidates)
        return Verification(name=name, score=score, threshold=float(threshold), accepted=bool(score <= threshold))

    # ------------------------------------------------------------------ internals
    def _transaction(self):
        return _Transaction(self._db)


class _Transaction:
    """BEGIN IMMEDIATE ... COMMIT, or ROLLBACK on any exception (KeyboardInterrupt included)."""

    def __init__(self, db: sqlite3.Connection):
        self._db = db

    def __enter__(self):
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type, exc, tb):
        if exc_type is None:
            self._db.execute("COMMIT")
        else:
            self._db.execute("ROLLBACK")
        return False


def _create_file(path: Path) -> None:
    """Build an empty gallery in a side file, then rename it to `path` (never a half-made gallery at `path`)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    side = path.with_name(f".{path.name}.{os.getpid()}.creating")
    side.unlink(missing_ok=True)
    try:
        db = sqlite3.connect(side, isolation_level=None)
        try:
            db.executescript("BEGIN;" + _SCHEMA + "COMMIT;")
            with _Transaction(db):
                db.executemany("INSERT INTO facescan_gallery (key, value) VALUES (?, ?)",
                               [("format", GALLERY_FORMAT), ("format_version", str(GALLERY_VERSION)),
                                ("created", repr(time.time()))])
        finally:
            db.close()
        if path.exists():  # someone else made it meanwhile: theirs wins, ours is discarded
            side.unlink()
        else:
            os.replace(side, path)
    finally:
        side.unlink(missing_ok=True)


def _check_sqlite_header(path: Path) -> None:
    with open(path, "rb") as handle:
        head = handle.read(100)
    if len(head) == 0:
        raise FacescanError(f"{path} is an empty file, not a facescan gallery; remove it or choose another --gallery path")
    if not head.startswith(_SQLITE_MAGIC):
        raise FacescanError(f"{path} is not a facescan gallery (not an SQLite database); "
                            "it was left untouched: choose another --gallery path")
    if len(head) < 100:
        raise FacescanError(f"{path} is a truncated SQLite file (half-written?), not a usable gallery; "
                            "restore it from a backup or choose another --gallery path")


def _check_schema(db: sqlite3.Connection, path: Path) -> None:
    try:
        check = db.execute("PRAGMA quick_check").fetchone()[0]
        tables = {row[0] for row in db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
    except sqlite3.DatabaseError as error:
        raise FacescanError(f"{path} is damaged or half-written ({error}); it was left untouched: "
                            "restore it from a backup or choose another --gallery path") from None
    if check != "ok":
        raise FacescanError(f"{path} failed SQLite's integrity check ({check}); it was left untouched: "
                            "restore it from a backup")
    if "facescan_gallery" not in tables:
        raise FacescanError(f"{path} is an SQLite database but not a facescan gallery (tables: "
                            f"{', '.join(sorted(tables)) or 'none'}); it was left untouched: choose another --gallery path")
    info = dict(db.execute("SELECT key, value FROM facescan_gallery").fetchall())
    if info.get("format") != GALLERY_FORMAT:
        raise FacescanError(f"{path} holds format {info.get('format')!r}, not {GALLERY_FORMAT!r}")
    if info.get("format_version") != str(GALLERY_VERSION):
        raise FacescanError(f"{path} is gallery format version {info.get('format_version')}; "
                            f"this facescan reads version {GALLERY_VERSION}: upgrade facescan")
    missing = _EXPECTED_TABLES - tables
    if missing:
        raise FacescanError(f"{path} says it is a facescan gallery but lacks tables {sorted(missing)}: it is damaged")


def _check_name(name: str) -> str:
    name = str(name).strip()
    if not name:
        raise FacescanError("an enrolled name must not be empty")
    return name


def _to_json(value: dict, what: str) -> str:
    try:
        return json.dumps(value, allow_nan=True)
    except (TypeError, ValueError) as error:
        raise FacescanError(f"{what} is not JSON-serialisable ({error})") from None


def _encode(values: np.ndarray) -> tuple[str, bytes]:
    array = np.ascontiguousarray(values, dtype=_BLOB_DTYPE)
    return json.dumps(list(array.shape)), array.tobytes()


def _decode(shape_json: str, blob: bytes, path: Path) -> np.ndarray:
    shape = tuple(json.loads(shape_json))
    expected = int(np.prod(shape, dtype=np.int64)) * _BLOB_DTYPE.itemsize
    if len(blob) != expected:
        raise FacescanError(f"{path}: a stored signature has {len(blob)} bytes but its shape {shape} needs {expected}; "
                            "the gallery is damaged")
    return np.frombuffer(blob, dtype=_BLOB_DTYPE).reshape(shape).astype(np.float64)


def _matcher_dissimilarity(matcher: str) -> Dissimilarity:
    from facescan.recognition.matchers import get_matcher  # H4's registry; imported late so the gallery stands alone
    return get_matcher(matcher).dissimilarity
