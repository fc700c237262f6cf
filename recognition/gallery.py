"""The enrolled-faces gallery: names, signatures and the crops they came from, for 1:N identify and 1:1 verify.

A gallery lives in one of two stores behind this one interface:

- an SQLite file (the embedded default; `gallery_sqlite`): ``--gallery staff.sqlite``;
- a PostgreSQL database that several stations share (`gallery_postgres`):
  ``--gallery postgresql://station1@dbhost/facescan``.

Both hold the same records (`gallery_store` lists the tables, `gallery_records` the blob
formats): per person the signatures of any number of matchers, the rigid crop each
enrollment came from (so `Gallery.rebuild` recomputes signatures of a new matcher without a
new scan), and an append-only audit log of every enroll, replace, delete and rebuild with
its time, station and user. The schema is versioned; older files are migrated on open.

Every write is one transaction: a crash or a kill in the middle of `Gallery.enroll` leaves
the gallery exactly as it was, and two stations writing at once lose nothing. A busy
gallery is waited for `BUSY_TIMEOUT_S` seconds, then refused with one line naming the
holder. Opening anything that is not a facescan gallery raises `FacescanError` and never
modifies it.
"""

from __future__ import annotations

import math
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.canonical import Signature
from facescan.recognition.gallery_postgres import PostgresStore, database_name, is_postgres_url, redact
from facescan.recognition.gallery_records import (GALLERY_FORMAT, GALLERY_VERSION, AuditEntry, StoredCrop,  # noqa: F401
                                                   check_name, from_json, to_json)
from facescan.recognition.gallery_sqlite import SqliteStore

BUSY_TIMEOUT_S = 10.0  # how long a write waits for another station's write before it gives up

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
    station: str = ""
    crops: list = field(default_factory=list)  # list[StoredCrop]


@dataclass(frozen=True)
class PostgresLocation:
    """A ``postgresql://`` gallery address; ``name`` is its database, ``str()`` hides the password."""

    url: str

    @property
    def name(self) -> str:
        return database_name(self.url)

    def __str__(self) -> str:
        return redact(self.url)


def gallery_location(value: "str | Path | PostgresLocation") -> "Path | PostgresLocation":
    """What a ``--gallery`` value names: a `PostgresLocation` for a ``postgresql://`` URL, else a file path."""
    if isinstance(value, PostgresLocation):
        return value
    if is_postgres_url(value):
        return PostgresLocation(str(value))
    return Path(value)


class Gallery:
    """An open gallery. Use `Gallery.open(location)` (existing) or `Gallery.open(location, create=True)`.

    Use as a context manager or call `close()`; every method that writes commits before it returns.
    """

    def __init__(self, store):
        self._store = store
        self.path = store.path if isinstance(store, SqliteStore) else store.location

    # ------------------------------------------------------------------ opening
    @classmethod
    def open(cls, location: "str | Path | PostgresLocation", *, create: bool = False, station: str | None = None,
             busy_timeout: float = BUSY_TIMEOUT_S) -> "Gallery":
        """Open the gallery at `location` (a file path or a ``postgresql://`` URL).

        Parameters
        ----------
        create : bool
            Make a missing gallery (a new owner-only file; the tables in an existing PostgreSQL database).
        station : str, optional
            This station's name for the audit log (default: the host name).
        busy_timeout : float, s
            How long a write waits for another writer before it fails.

        Raises
        ------
        FacescanError
            Missing (and ``create`` is False), not a gallery, another schema, damaged or half-written,
            a newer format version, unreadable by this user or role, or a server that cannot be
            reached. The gallery is never modified in these cases.
        """
        station = str(station or socket.gethostname() or "station")
        where = gallery_location(location)
        if isinstance(where, PostgresLocation):
            store = PostgresStore.open(where.url, create=create, station=station, busy_timeout=busy_timeout)
        else:
            store = SqliteStore.open(where, create=create, station=station, busy_timeout=busy_timeout)
        return cls(store)

    @property
    def station(self) -> str:
        return self._store.station

    @property
    def read_only(self) -> bool:
        return self._store.read_only

    @property
    def version(self) -> int:
        """The schema version of the open gallery (`GALLERY_VERSION` unless a read-only old file)."""
        return self._store.version

    def close(self) -> None:
        self._store.close()

    def __enter__(self) -> "Gallery":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ writing
    def require_writable(self) -> None:
        """FacescanError, saying why, if this gallery cannot be written here (read-only file, folder or server)."""
        self._store.require_writable()

    def check_enrollable(self, name: str, *, replace: bool = False) -> str:
        """Fail now, before a slow canonization, if `name` cannot be enrolled here (read-only, taken, empty)."""
        name = check_name(name)
        self.require_writable()
        if not replace and name in self:
            raise FacescanError(f"{name!r} is already enrolled in {self.path}; pass --replace to overwrite it")
        return name

    def enroll(self, name: str, signatures: Iterable[Signature], *, form_meta: dict | None = None,
               replace: bool = False, created: float | None = None, crop=None) -> None:
        """Add person `name` with `signatures` (any number per matcher) and the crop(s) they came from, in one transaction.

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
            Replace an existing person of that name instead of failing (logged as 'replace').
        crop : CanonicalForm or StoredCrop, or a sequence of them, optional
            The crop(s) to keep for `rebuild`: a form's ``surface_points``, ``faces``, ``landmarks``.
        """
        name = check_name(name)
        meta_json = to_json(form_meta or {}, "form metadata")
        crops = [_as_crop(c) for c in _as_list(crop)]
        store = self._store
        with store.transaction(name):
            row = store.subject(name)
            if row is not None:
                if not replace:
                    raise FacescanError(f"{name!r} is already enrolled in {self.path}; pass --replace to overwrite it")
                store.delete_subject(row[0])
            subject_id = store.insert_subject(name, time.time() if created is None else float(created), meta_json)
            counts = store.insert_signatures(subject_id, signatures)
            if not counts:
                raise FacescanError(f"nothing to enroll for {name!r}: no signatures given")
            store.insert_crops(subject_id, crops)
            store.log("replace" if row is not None else "enroll", name,
                      {"signatures": counts, "crops": len(crops)})

    def remove(self, name: str) -> None:
        """Delete person `name` (FacescanError if absent); logged as 'delete'."""
        store = self._store
        with store.transaction(name):
            row = store.subject(name)
            if row is None:
                raise FacescanError(f"{name!r} is not enrolled in {self.path}")
            store.delete_subject(row[0])
            store.log("delete", name, {})

    def set_threshold(self, matcher: str, threshold: float) -> None:
        """Store the verification threshold for `matcher` (e.g. the EER threshold from an evaluation)."""
        if not math.isfinite(threshold):
            raise FacescanError(f"a verification threshold must be finite, got {threshold}")
        with self._store.transaction():
            self._store.put_setting(f"threshold:{matcher}", repr(float(threshold)))
            self._store.log("threshold", "", {"matcher": matcher, "threshold": float(threshold)})

    def rebuild(self, matchers: Sequence, *, names: Sequence[str] | None = None, progress=None) -> dict:
        """Recompute the signatures of `matchers` (objects or names) from every person's stored crops.

        A person's old signatures of those matchers are replaced in one transaction per person
        (logged as 'rebuild'); other matchers' signatures stay. People enrolled without a crop
        (galleries from before version 2) are left as they are and listed under 'skipped'.
        `progress(done, total)` is called after each person.

        Returns {'rebuilt': [names], 'skipped': [names], 'matchers': [names]}.
        """
        from facescan.recognition.matchers import get_matcher
        objects = [get_matcher(m) if isinstance(m, str) else m for m in matchers]
        if not objects:
            raise FacescanError("rebuild needs at least one matcher")
        store = self._store
        store.require_writable()
        todo = list(names) if names is not None else self.names()
        rebuilt, skipped = [], []
        for done, name in enumerate(todo, 1):
            crops = self.crops(name)
            if not crops:
                skipped.append(name)
            else:
                signatures = [m.signature(form_for_matcher(c, m)) for c in crops for m in objects]
                with store.transaction(name):
                    row = store.subject(name)
                    if row is None:  # removed meanwhile by another station
                        skipped.append(name)
                        continue
                    for m in objects:
                        store.delete_signatures(row[0], m.name)
                    counts = store.insert_signatures(row[0], signatures)
                    store.log("rebuild", name, {"signatures": counts})
                rebuilt.append(name)
            if progress is not None:
                progress(done, len(todo))
        return dict(rebuilt=rebuilt, skipped=skipped, matchers=[m.name for m in objects])

    def grant_station(self, role: str) -> None:
        """PostgreSQL: let another station's database role read and write this gallery (owner only)."""
        if not isinstance(self._store, PostgresStore):
            raise FacescanError(f"{self.path} is an SQLite file: who may read it is its file permissions "
                                "(owner-only, 0600); share a gallery between stations with a postgresql:// one")
        self._store.grant_station(role)

    # ------------------------------------------------------------------ reading
    def names(self) -> list[str]:
        return self._store.names()

    def __len__(self) -> int:
        return self._store.count()

    def __contains__(self, name: str) -> bool:
        return self._store.subject(str(name).strip()) is not None

    def matchers(self) -> list[str]:
        """Matcher names that have at least one enrolled signature."""
        return self._store.matchers()

    def threshold(self, matcher: str) -> float | None:
        value = self._store.setting(f"threshold:{matcher}")
        if value is None:
            return None
        try:
            return float(value)
        except ValueError:
            raise FacescanError(f"{self.path}: the stored threshold of {matcher!r} is {value!r}, not a number; "
                                "store it again with facescan eval --set-threshold") from None

    def get(self, name: str) -> Enrollment:
        store = self._store
        with store.snapshot():
            row = store.subject(name)
            if row is None:
                raise FacescanError(f"{name!r} is not enrolled in {self.path}; "
                                    f"enrolled: {', '.join(store.names()) or 'nobody'}")
            signatures = store.subject_signatures(row[0])
            crops = store.subject_crops(row[0]) if store.version >= 2 else []
        return Enrollment(name=name, created=float(row[1]), form_meta=from_json(row[2], "form metadata", self.path),
                          signatures=signatures, station=row[3] if len(row) > 3 else "", crops=crops)

    def form_metas(self, names: Sequence[str]) -> dict[str, dict]:
        """{name: form metadata} of those of `names` that are enrolled (one query per 500 names)."""
        return {name: from_json(meta, "form metadata", self.path)
                for name, meta in self._store.form_metas([str(n) for n in names]).items()}

    def crops(self, name: str) -> list[StoredCrop]:
        """The crops `name` was enrolled from (empty for enrollments from before version 2)."""
        store = self._store
        with store.snapshot():
            row = store.subject(name)
            if row is None:
                raise FacescanError(f"{name!r} is not enrolled in {self.path}")
            return store.subject_crops(row[0])

    def signatures(self, matcher: str) -> list[tuple[str, Signature]]:
        """All (name, signature) pairs enrolled for `matcher`, ordered by name."""
        return self._store.signatures(matcher)

    def signature_matrix(self, matcher: str) -> tuple[list[str], np.ndarray]:
        """Every `matcher` signature as one (N, d) float32 matrix and the name of each row, ordered by name.

        A person with several signatures of the matcher has several rows. FacescanError if the
        signatures differ in length (made with different options).
        """
        return self._store.signature_matrix(matcher)

    def audit(self, name: str | None = None) -> list[AuditEntry]:
        """The audit log (oldest first): every create, enroll, replace, delete, rebuild, threshold and migration."""
        return self._store.audit(name)

    def revision(self) -> int:
        """A counter that grows with every change (for caches of `signature_matrix`)."""
        return self._store.revision()

    def identify(self, probe: Signature, *, dissimilarity: Dissimilarity | None = None,
                 matrix: Callable | None = None, top: int | None = None) -> list[Match]:
        """1:N: every enrolled person ranked by dissimilarity to `probe` (closest first).

        A person's score is the smallest dissimilarity over their signatures of the probe's
        matcher. `dissimilarity` defaults to that matcher's (``facescan.recognition.matchers``);
        `matrix(probes, gallery) -> (P, G)` scores the whole gallery at once instead (matchers
        that normalize a probe's scores over the gallery, e.g. an unfitted fusion, need it).
        """
        if top is not None and int(top) < 1:
            raise FacescanError(f"the number of matches to show must be at least 1, got {top}")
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
        return ranked if top is None else ranked[: int(top)]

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
        if not math.isfinite(float(threshold)):
            raise FacescanError(f"a verification threshold must be a finite number, got {threshold} "
                                "(inf would accept anyone, nan no one)")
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


def _as_list(value) -> list:
    if value is None:
        return []
    if isinstance(value, (list, tuple)):
        return list(value)
    return [value]


def _as_crop(value) -> StoredCrop:
    if isinstance(value, StoredCrop):
        return value
    if hasattr(value, "surface_points") and hasattr(value, "faces"):
        return StoredCrop.from_form(value)
    raise FacescanError(f"a gallery crop is a CanonicalForm or a StoredCrop, got {type(value).__name__}")


def form_for_matcher(crop: StoredCrop, matcher):
    """The canonical form `matcher` reads, made from a stored crop: the crop itself for rigid matchers,
    else its geodesic distances embedded in the matcher's space (at the default radius of that space)."""
    if matcher.space == "rigid":
        return crop.to_form()
    from types import SimpleNamespace

    from facescan.geometry.surface import Surface
    from facescan.recognition.canonize import DEFAULT_RADIUS, assemble_form, embed_stage, geodesics_stage
    space = matcher.space
    radius = DEFAULT_RADIUS.get(space, math.inf)
    surface = Surface(crop.vertices.astype(np.float64), crop.faces, albedo=crop.albedo,
                      meta=dict(crop.meta.get("source", {})))
    distances = geodesics_stage(surface)
    embedding = embed_stage(distances, space=space, radius=radius, anchor=crop.landmarks.get("nose_tip"), check=False)
    lip_cut = np.asarray(crop.meta.get("lip_cut", []), dtype=np.int64)
    view = SimpleNamespace(surface=surface, landmarks=crop.landmarks, lip_cut=lip_cut, meta=crop.meta.get("crop", {}))
    return assemble_form(view, SimpleNamespace(mouth_open=bool(crop.meta.get("mouth_open", False))), embedding,
                         space=space, radius=radius, source_meta=surface.meta)


def _matcher_dissimilarity(matcher: str) -> Dissimilarity:
    from facescan.recognition.matchers import get_matcher  # the matcher registry, imported late so the gallery stands alone
    return get_matcher(matcher).dissimilarity
