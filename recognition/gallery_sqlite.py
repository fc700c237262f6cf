"""The SQLite gallery store: one owner-only file, opened by its exact path, migrated in place.

Opening
    The path is a path: it is turned into an escaped ``file:`` URI (``#``, ``?`` and ``%`` in a
    name stay in the name) opened with ``mode=rw``, so SQLite never creates or replaces
    anything at that path. A new gallery is built in a side file created with mode 0600
    (templates are biometric data; SQLite gives its journal the same mode) and linked into
    place, so a half-created gallery never appears at the target path and a concurrent
    creator's file is never replaced.
Writing
    Every write is one ``BEGIN IMMEDIATE`` transaction (rollback journal): a crash or a kill
    mid-write leaves the file as it was. A writer waits `busy_timeout` seconds for another
    writer, then fails with one line naming the process that holds the lock (from the
    file's POSIX lock, which SQLite takes on a fixed byte range).
Read-only
    A gallery whose file or folder this user cannot write opens for reading; a write then
    fails at once with one line saying which of the two is not writable.
Migrations
    Version 1 files (subjects + signatures) gain the crops and audit tables and
    ``subjects.station`` in one transaction when opened writable; a read-only version-1
    file can still be read (identify, verify).
"""

from __future__ import annotations

import fcntl
import getpass
import os
import sqlite3
import struct
import time
import urllib.parse
from pathlib import Path

from facescan.errors import FacescanError
from facescan.recognition.gallery_records import GALLERY_FORMAT, GALLERY_VERSION
from facescan.recognition.gallery_store import GalleryStore

_SQLITE_MAGIC = b"SQLite format 3\x00"
_PENDING_BYTE = 0x40000000  # SQLite's lock bytes: pending, reserved, then 510 shared bytes
_LOCK_RANGE = 512

_SCHEMA_V1 = """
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

# version -> the statements that take a gallery from that version to the next
_MIGRATIONS = {
    1: [
        "ALTER TABLE subjects ADD COLUMN station TEXT NOT NULL DEFAULT ''",
        """CREATE TABLE crops (
            subject_id INTEGER NOT NULL REFERENCES subjects(id) ON DELETE CASCADE,
            idx INTEGER NOT NULL,
            n_vertices INTEGER NOT NULL,
            n_faces INTEGER NOT NULL,
            vertices BLOB NOT NULL,
            faces BLOB NOT NULL,
            albedo BLOB,
            landmarks TEXT NOT NULL,
            meta TEXT NOT NULL,
            PRIMARY KEY (subject_id, idx))""",
        """CREATE TABLE audit (
            id INTEGER PRIMARY KEY,
            at REAL NOT NULL,
            station TEXT NOT NULL,
            actor TEXT NOT NULL,
            action TEXT NOT NULL,
            name TEXT NOT NULL,
            detail TEXT NOT NULL)""",
        "CREATE TRIGGER audit_no_update BEFORE UPDATE ON audit BEGIN "
        "SELECT RAISE(ABORT, 'the gallery audit log is append-only'); END",
        "CREATE TRIGGER audit_no_delete BEFORE DELETE ON audit BEGIN "
        "SELECT RAISE(ABORT, 'the gallery audit log is append-only'); END",
    ],
}
_TABLES = {1: {"facescan_gallery", "subjects", "signatures"}, 2: {"facescan_gallery", "subjects", "signatures",
                                                                   "crops", "audit"}}


class SqliteStore(GalleryStore):
    """A gallery in one SQLite file (see the module docstring)."""

    begin_write_sql = "BEGIN IMMEDIATE"
    begin_read_sql = "BEGIN"

    def __init__(self, connection, *, path: Path, busy_timeout: float, **kwargs):
        super().__init__(connection, **kwargs)
        self.path = path
        self.busy_timeout = busy_timeout

    @classmethod
    def open(cls, path: str | Path, *, create: bool, station: str, busy_timeout: float) -> "SqliteStore":
        path = Path(path)
        if not path.exists():
            if not create:
                raise FacescanError(f"no gallery at {path}; enroll a face first (facescan enroll --gallery {path} ...)")
            _create_file(path, busy_timeout, station)
        elif path.is_dir():
            raise FacescanError(f"{path} is a directory, not a gallery file")
        _check_header(path)
        read_only = _unwritable_reason(path) is not None
        try:
            connection = sqlite3.connect(_uri(path), uri=True, isolation_level=None, timeout=busy_timeout)
        except sqlite3.Error as error:
            raise FacescanError(f"cannot open gallery {path}: {error}") from None
        store = cls(connection, path=path, busy_timeout=busy_timeout, location=str(path), station=station,
                    actor=_os_user(), read_only=read_only, version=0)
        try:
            store.version = store._check_schema()
            connection.execute("PRAGMA foreign_keys = ON")
            if store.version < GALLERY_VERSION and not read_only:
                store._migrate()
        except BaseException:
            connection.close()
            raise
        return store

    # ------------------------------------------------------------------ schema
    def _check_schema(self) -> int:
        path = self.path
        try:
            check = self._db.execute("PRAGMA quick_check").fetchone()[0]
            tables = {row[0] for row in self._db.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        except sqlite3.OperationalError as error:
            translated = self.translate(error)
            if translated is not None and "damaged" not in str(translated):
                raise translated from None
            raise _damaged(path, error) from None
        except sqlite3.DatabaseError as error:
            raise _damaged(path, error) from None
        if check != "ok":
            raise FacescanError(f"{path} failed SQLite's integrity check ({check}); it was left untouched: "
                                "restore it from a backup")
        if "facescan_gallery" not in tables:
            raise FacescanError(f"{path} is an SQLite database but not a facescan gallery (tables: "
                                f"{', '.join(sorted(tables)) or 'none'}); it was left untouched: "
                                "choose another --gallery path")
        info = dict(self._db.execute("SELECT key, value FROM facescan_gallery").fetchall())
        if info.get("format") != GALLERY_FORMAT:
            raise FacescanError(f"{path} holds format {info.get('format')!r}, not {GALLERY_FORMAT!r}")
        version = info.get("format_version")
        if version not in {str(v) for v in _TABLES}:
            raise FacescanError(f"{path} is gallery format version {version}; this facescan reads versions up to "
                                f"{GALLERY_VERSION}: upgrade facescan")
        missing = _TABLES[int(version)] - tables
        if missing:
            raise FacescanError(f"{path} says it is a facescan gallery but lacks tables {sorted(missing)}: it is damaged")
        return int(version)

    def _migrate(self) -> None:
        """Every migration from the file's version to `GALLERY_VERSION`, in one transaction."""
        with self.transaction():
            start = version = int(self.setting("format_version"))  # another process may have migrated meanwhile
            while version < GALLERY_VERSION:
                for statement in _MIGRATIONS[version]:
                    self.execute(statement)
                version += 1
                self.put_setting("format_version", str(version))
            if version != start:
                self.version = version
                self.log("migrate", "", {"from_version": start, "to_version": version})
        self.version = GALLERY_VERSION
        _make_owner_only(self.path)

    # ------------------------------------------------------------------ errors
    def require_writable(self) -> None:
        reason = _unwritable_reason(self.path) if self.read_only else None
        if reason is not None:
            raise FacescanError(f"the gallery {self.path} is read-only: {reason}; make it writable "
                                f"(chmod u+w) or use another --gallery path")

    def translate(self, error: Exception) -> Exception | None:
        if not isinstance(error, sqlite3.Error):
            return None
        text = str(error)
        if "locked" in text or "busy" in text:
            return FacescanError(f"the gallery {self.path} is busy: {_lock_holder(self.path)} has held it for more "
                                 f"than {self.busy_timeout:g} s; try again when it has finished")
        if "readonly" in text or "read-only" in text or "unable to open" in text:
            reason = _unwritable_reason(self.path) or "SQLite could not write it or its journal"
            return FacescanError(f"the gallery {self.path} is read-only: {reason}; make it writable "
                                 f"(chmod u+w) or use another --gallery path")
        if "disk" in text and ("full" in text or "I/O" in text):
            return FacescanError(f"cannot write the gallery {self.path}: {text}; free space on its disk and retry")
        return None


def _uri(path: Path) -> str:
    """The ``file:`` URI of exactly `path` (every character that means something in a URI escaped), read-write."""
    return f"file:{urllib.parse.quote(str(path.absolute()))}?mode=rw"


def _os_user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return str(os.getuid())


def _create_file(path: Path, busy_timeout: float, station: str) -> None:
    """Build an empty gallery in an owner-only side file, then link it to `path` (never replacing one).

    It is built as version 1 and migrated, so every gallery has come the way an old one comes.
    """
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        side = path.with_name(f".{path.name}.{os.getpid()}.creating")
        side.unlink(missing_ok=True)
        os.close(os.open(side, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600))
    except PermissionError:
        raise FacescanError(f"cannot create the gallery {path}: its folder {path.parent} is not writable; "
                            "choose another --gallery path") from None
    except OSError as error:
        raise FacescanError(f"cannot create the gallery {path}: {error.strerror}") from None
    try:
        db = sqlite3.connect(_uri(side), uri=True, isolation_level=None, timeout=busy_timeout)
        try:
            db.execute("BEGIN IMMEDIATE")
            for statement in [s for s in _SCHEMA_V1.split(";") if s.strip()] + [
                    s for version in sorted(_MIGRATIONS) for s in _MIGRATIONS[version]]:
                db.execute(statement)
            now = time.time()
            db.executemany("INSERT INTO facescan_gallery (key, value) VALUES (?, ?)",
                           [("format", GALLERY_FORMAT), ("format_version", str(GALLERY_VERSION)),
                            ("created", repr(now))])
            db.execute("INSERT INTO audit (at, station, actor, action, name, detail) VALUES (?, ?, ?, 'create', '', '{}')",
                       (now, station, _os_user()))
            db.execute("COMMIT")
        finally:
            db.close()
        try:
            os.link(side, path)  # fails if someone else made it meanwhile: theirs wins
        except FileExistsError:
            pass
    finally:
        side.unlink(missing_ok=True)


def _make_owner_only(path: Path) -> None:
    """Drop group and other permissions from a gallery this user owns (older files were created 0644)."""
    try:
        status = path.stat()
        if status.st_uid == os.getuid() and status.st_mode & 0o077:
            os.chmod(path, status.st_mode & 0o700)
    except OSError:
        pass


def _check_header(path: Path) -> None:
    try:
        with open(path, "rb") as handle:
            head = handle.read(100)
    except PermissionError:
        raise FacescanError(f"the gallery {path} is not readable by this user ({_os_user()}); "
                            "it is owner-only: open it as its owner") from None
    if len(head) == 0:
        raise FacescanError(f"{path} is an empty file, not a facescan gallery; remove it or choose another --gallery path")
    if not head.startswith(_SQLITE_MAGIC):
        raise FacescanError(f"{path} is not a facescan gallery (not an SQLite database); "
                            "it was left untouched: choose another --gallery path")
    if len(head) < 100:
        raise FacescanError(f"{path} is a truncated SQLite file (half-written?), not a usable gallery; "
                            "restore it from a backup or choose another --gallery path")


def _damaged(path: Path, error) -> FacescanError:
    return FacescanError(f"{path} is damaged or half-written ({error}); it was left untouched: "
                         "restore it from a backup or choose another --gallery path")


def _unwritable_reason(path: Path) -> str | None:
    """Why this user cannot write the gallery (SQLite writes the file and a journal beside it), or None."""
    if not os.access(path, os.W_OK):
        return f"the file is not writable by {_os_user()}"
    folder = path.absolute().parent
    if not os.access(folder, os.W_OK | os.X_OK):
        return f"its folder {folder} is not writable by {_os_user()} (SQLite writes its journal there)"
    return None


def _lock_holder(path: Path) -> str:
    """Who holds SQLite's write lock on `path`: a process of this host by its pid and command, if it can be seen."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return "another writer"
    try:
        # struct flock {short l_type, l_whence; off_t l_start, l_len; pid_t l_pid}, native layout
        query = struct.pack("hhqqi", fcntl.F_WRLCK, os.SEEK_SET, _PENDING_BYTE, _LOCK_RANGE, 0)
        reply = fcntl.fcntl(fd, fcntl.F_GETLK, query + b"\0" * 8)
        lock_type, _, _, _, pid = struct.unpack("hhqqi", reply[: struct.calcsize("hhqqi")])
    except OSError:
        return "another writer"
    finally:
        os.close(fd)
    if lock_type == fcntl.F_UNLCK or pid <= 0:
        return "another writer (it has just finished, or runs on another host)"
    try:
        command = " ".join(Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace").split())
    except OSError:
        command = ""
    return f"process {pid}" + (f" ({command[:120]})" if command else "")
