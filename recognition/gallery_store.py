"""The gallery's storage interface: every read and write of a gallery in portable SQL over one connection.

`GalleryStore` holds the operations the `Gallery` needs (subjects, signatures, crops, the
audit log, settings) written once in the SQL that SQLite and PostgreSQL share; a store
subclass (`gallery_sqlite.SqliteStore`, `gallery_postgres.PostgresStore`) supplies the
dialect (placeholders, name collation), opening and creating, migrations, the write lock
and the translation of driver errors into one-line `FacescanError`s.

Tables (schema version 2, both stores)
--------------------------------------
``facescan_gallery(key, value)``      format, format_version, created, ``threshold:<matcher>``
``subjects(id, name UNIQUE, created, form_meta, station)``
``signatures(subject_id, matcher, idx, shape, data, meta)``   float64 blobs (`gallery_records`)
``crops(subject_id, idx, n_vertices, n_faces, vertices, faces, albedo, landmarks, meta)``
``audit(id, at, station, actor, action, name, detail)``       append-only: enroll, replace, delete, ...
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterable, Iterator

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery_records import (
    SIGNATURE_DTYPE, AuditEntry, StoredCrop, decode_array, decode_crop, encode_array, encode_crop, from_json, to_json)


class GalleryStore:
    """One open connection to a gallery; subclasses implement the hooks at the bottom."""

    placeholder = "?"  # the driver's parameter marker; the SQL below is written with '?'
    name_order = "s.name"  # ORDER BY expression that sorts names by code point in every store

    def __init__(self, connection, *, location: str, station: str, actor: str, read_only: bool = False,
                 version: int = 2):
        self._db = connection
        self.location = location
        self.station = station
        self.actor = actor
        self.read_only = read_only
        self.version = version

    # ------------------------------------------------------------------ plumbing
    def execute(self, sql: str, params: tuple = ()):
        if self.placeholder != "?":
            sql = sql.replace("?", self.placeholder)
        try:
            return self._run(sql, params)
        except Exception as error:  # noqa: BLE001  (only driver errors are translated; others re-raise as they are)
            translated = self.translate(error)
            if translated is None:
                raise
            raise translated from None

    @contextmanager
    def transaction(self, name: str | None = None) -> Iterator[None]:
        """One write transaction; `name` (the person written) is locked against a concurrent writer of it."""
        self.require_writable()
        self.execute(self.begin_write_sql)
        try:
            if name is not None:
                self.lock_name(name)
            yield
        except BaseException:
            self._rollback()
            raise
        try:
            self.execute("COMMIT")
        except BaseException:  # e.g. busy readers outlasting the timeout: nothing of it is kept
            self._rollback()
            raise

    @contextmanager
    def snapshot(self) -> Iterator[None]:
        """Several reads that see one state of the gallery."""
        self.execute(self.begin_read_sql)
        try:
            yield
        finally:
            self._rollback()

    def _run(self, sql: str, params: tuple):
        return self._db.execute(sql, params)

    def _rollback(self) -> None:
        try:
            self._db.execute("ROLLBACK")
        except Exception:  # noqa: BLE001  (a lost connection has rolled back already)
            pass

    def close(self) -> None:
        self._db.close()

    # ------------------------------------------------------------------ settings
    def info(self) -> dict:
        return dict(self.execute("SELECT key, value FROM facescan_gallery").fetchall())

    def setting(self, key: str) -> str | None:
        row = self.execute("SELECT value FROM facescan_gallery WHERE key = ?", (key,)).fetchone()
        return None if row is None else row[0]

    def put_setting(self, key: str, value: str) -> None:
        self.execute("INSERT INTO facescan_gallery (key, value) VALUES (?, ?) "
                     "ON CONFLICT (key) DO UPDATE SET value = excluded.value", (key, value))

    # ------------------------------------------------------------------ subjects
    def names(self) -> list[str]:
        return [row[0] for row in self.execute(f"SELECT s.name FROM subjects s ORDER BY {self.name_order}")]

    def count(self) -> int:
        return int(self.execute("SELECT COUNT(*) FROM subjects").fetchone()[0])

    def subject(self, name: str) -> tuple | None:
        """(id, created, form_meta JSON, station) of `name`, or None."""
        return self.execute("SELECT id, created, form_meta, station FROM subjects WHERE name = ?", (name,)).fetchone()

    def form_metas(self, names: list[str]) -> dict[str, str]:
        """{name: form_meta JSON} of those of `names` that are enrolled."""
        found: dict[str, str] = {}
        for start in range(0, len(names), 500):
            chunk = names[start:start + 500]
            marks = ", ".join("?" * len(chunk))
            found.update(self.execute(f"SELECT name, form_meta FROM subjects WHERE name IN ({marks})",
                                      tuple(chunk)).fetchall())
        return found

    def matchers(self) -> list[str]:
        return [row[0] for row in self.execute("SELECT DISTINCT matcher FROM signatures ORDER BY matcher")]

    def insert_subject(self, name: str, created: float, form_meta_json: str) -> int:
        row = self.execute("INSERT INTO subjects (name, created, form_meta, station) VALUES (?, ?, ?, ?) RETURNING id",
                           (name, float(created), form_meta_json, self.station)).fetchone()
        return int(row[0])

    def delete_subject(self, subject_id: int) -> None:
        for table in ("signatures", "crops"):
            self.execute(f"DELETE FROM {table} WHERE subject_id = ?", (subject_id,))
        self.execute("DELETE FROM subjects WHERE id = ?", (subject_id,))

    # ------------------------------------------------------------------ signatures
    def insert_signatures(self, subject_id: int, signatures: Iterable[Signature]) -> dict[str, int]:
        """Store `signatures` (numbered per matcher from 0); returns the count per matcher."""
        counts: dict[str, int] = {}
        for signature in signatures:
            if not isinstance(signature, Signature):
                raise FacescanError(f"enroll takes Signature objects, got {type(signature).__name__}")
            idx = counts.get(signature.matcher, 0)
            counts[signature.matcher] = idx + 1
            shape, blob = encode_array(signature.values, SIGNATURE_DTYPE)
            self.execute("INSERT INTO signatures (subject_id, matcher, idx, shape, data, meta) VALUES (?, ?, ?, ?, ?, ?)",
                         (subject_id, signature.matcher, idx, shape, blob, to_json(signature.meta, "signature metadata")))
        return counts

    def delete_signatures(self, subject_id: int, matcher: str) -> None:
        self.execute("DELETE FROM signatures WHERE subject_id = ? AND matcher = ?", (subject_id, matcher))

    def subject_signatures(self, subject_id: int) -> dict[str, list[Signature]]:
        signatures: dict[str, list[Signature]] = {}
        for matcher, shape, blob, meta in self.execute(
                "SELECT matcher, shape, data, meta FROM signatures WHERE subject_id = ? ORDER BY matcher, idx",
                (subject_id,)).fetchall():
            signatures.setdefault(matcher, []).append(self._signature(matcher, shape, blob, meta))
        return signatures

    def signatures(self, matcher: str) -> list[tuple[str, Signature]]:
        rows = self.execute(
            "SELECT s.name, g.shape, g.data, g.meta FROM signatures g JOIN subjects s ON s.id = g.subject_id "
            f"WHERE g.matcher = ? ORDER BY {self.name_order}, g.idx", (matcher,)).fetchall()
        return [(name, self._signature(matcher, shape, blob, meta)) for name, shape, blob, meta in rows]

    def signature_matrix(self, matcher: str) -> tuple[list[str], np.ndarray]:
        """(names, (N, d) float32) of every signature of `matcher`, one row per signature, ordered by name."""
        # sorted here, not by the database: a sort of N names in Python costs less than the store's ORDER BY
        # over a join, and Python's code-point order is the order of `names()` in both stores
        rows = self.execute("SELECT s.name, g.idx, g.shape, g.data FROM signatures g JOIN subjects s "
                            "ON s.id = g.subject_id WHERE g.matcher = ?", (matcher,)).fetchall()
        if not rows:
            return [], np.zeros((0, 0), np.float32)
        rows = [(name, shape, blob) for name, _, shape, blob in sorted(rows, key=lambda r: (r[0], r[1]))]
        shapes = {shape for _, shape, _ in rows}
        if len(shapes) != 1:
            raise FacescanError(f"{self.location}: the '{matcher}' signatures have {len(shapes)} different shapes "
                                f"({', '.join(sorted(shapes)[:3])}); re-enroll or rebuild them with one setting")
        d = int(decode_array(rows[0][1], rows[0][2], SIGNATURE_DTYPE, self.location).size)
        data = b"".join(bytes(blob) for _, _, blob in rows)
        if len(data) != len(rows) * d * SIGNATURE_DTYPE.itemsize:
            raise FacescanError(f"{self.location}: a stored '{matcher}' signature does not match its shape; "
                                "the gallery is damaged")
        matrix = np.frombuffer(data, dtype=SIGNATURE_DTYPE).reshape(len(rows), d).astype(np.float32)
        return [name for name, _, _ in rows], matrix

    def _signature(self, matcher: str, shape: str, blob: bytes, meta: str) -> Signature:
        values = decode_array(shape, blob, SIGNATURE_DTYPE, self.location).astype(np.float64)
        meta = from_json(meta, "signature metadata", self.location)
        if not isinstance(meta, dict):
            raise FacescanError(f"{self.location}: a stored '{matcher}' signature's metadata is not a JSON object; "
                                "the gallery is damaged: re-enroll that person")
        return Signature(matcher, values, meta)

    # ------------------------------------------------------------------ crops
    def insert_crops(self, subject_id: int, crops: Iterable[StoredCrop]) -> int:
        count = 0
        for idx, crop in enumerate(crops):
            c = encode_crop(crop)
            self.execute("INSERT INTO crops (subject_id, idx, n_vertices, n_faces, vertices, faces, albedo, landmarks, "
                         "meta) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                         (subject_id, idx, c["n_vertices"], c["n_faces"], c["vertices"], c["faces"], c["albedo"],
                          c["landmarks"], c["meta"]))
            count += 1
        return count

    def subject_crops(self, subject_id: int) -> list[StoredCrop]:
        self.require_version(2, "stored crops")
        rows = self.execute("SELECT n_vertices, n_faces, vertices, faces, albedo, landmarks, meta FROM crops "
                            "WHERE subject_id = ? ORDER BY idx", (subject_id,)).fetchall()
        return [decode_crop(*row, where=self.location) for row in rows]

    # ------------------------------------------------------------------ audit
    def log(self, action: str, name: str, detail: dict | None = None) -> None:
        self.execute("INSERT INTO audit (at, station, actor, action, name, detail) VALUES (?, ?, ?, ?, ?, ?)",
                     (time.time(), self.station, self.actor, action, name, to_json(detail or {}, "audit detail")))

    def audit(self, name: str | None = None) -> list[AuditEntry]:
        self.require_version(2, "an audit log")
        where, params = ("WHERE name = ?", (name,)) if name is not None else ("", ())
        rows = self.execute(f"SELECT at, station, actor, action, name, detail FROM audit {where} ORDER BY id",
                            params).fetchall()
        return [AuditEntry(at=float(at), station=station, actor=actor, action=action, name=who,
                           detail=from_json(detail, "audit detail", self.location))
                for at, station, actor, action, who, detail in rows]

    def revision(self) -> int:
        """A number that grows with every logged change (the last audit entry's id); 0 for none."""
        self.require_version(2, "a revision counter")
        return int(self.execute("SELECT COALESCE(MAX(id), 0) FROM audit").fetchone()[0])

    # ------------------------------------------------------------------ hooks for the stores
    begin_write_sql = "BEGIN"
    begin_read_sql = "BEGIN"

    def lock_name(self, name: str) -> None:
        """Hold a lock on `name` until the transaction ends (a store whose BEGIN locks everything needs none)."""

    def require_writable(self) -> None:
        if self.read_only:
            raise FacescanError(f"the gallery {self.location} is read-only here; open it where it is writable")

    def require_version(self, version: int, what: str) -> None:
        if self.version < version:
            raise FacescanError(f"{self.location} is gallery format version {self.version}, which has no {what}; "
                                "open it once with write access to upgrade it")

    def translate(self, error: Exception) -> Exception | None:
        """A `FacescanError` for a driver error a user can fix (busy, read-only, no permission), else None."""
        return None
