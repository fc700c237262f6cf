"""Canonical forms and signatures: what canonization produces and what the gallery stores.

`CanonicalForm`
    The cropped face after embedding its geodesic distances into a model space:
    R^3 (Euclidean canonical form), S^3 (spherical canonical form, points in R^4),
    S^2 (canonical image domain, points in R^3 on the sphere) or R^2. It keeps the
    crop it came from (`surface_points`, `faces`, `albedo`) so every matcher, the
    rigid baseline included, works from one file.

`Signature`
    A fixed-length description of one face for one matcher (moments, spherical
    harmonic magnitudes, ...), compared by a dissimilarity of that matcher.

Both save to `.npz` with plain arrays plus one JSON string; loading never unpickles.
"""

from __future__ import annotations

import json
import math
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError

SPACES = {"r3": 3, "s3": 4, "s2": 3, "r2": 2}  # model space -> ambient coordinates per point
FORMAT_VERSION = 1


@dataclass
class CanonicalForm:
    """A face embedded in a model space.

    Attributes
    ----------
    points : (n, k) float64
        Embedding coordinates, mm: k = 3 in R^3, 4 in S^3 (on the sphere |x| = radius
        in R^4), 3 in S^2 (|x| = radius), 2 in R^2.
    faces : (m, 3) int64
        Triangles of the cropped surface (shared by `points` and `surface_points`).
    space : {'r3', 's3', 's2', 'r2'}
    radius : float
        Sphere radius in mm; ``math.inf`` for the Euclidean spaces.
    surface_points : (n, 3) float64
        The cropped, resampled face surface itself, mm (frame in ``meta``).
    albedo : (n,) float32 or None
        Texture per point, for canonical images.
    landmarks : dict[str, int]
        Landmark name -> point index (``nose_tip``, ``sellion``, ...).
    stress : float
        Final embedding error; ``meta['stress_kind']`` says which ('normalized', 'raw').
    iterations : int
        Optimizer iterations used; ``meta['converged']`` says whether it met its tolerance.
    meta : dict
        JSON-serialisable facts (timings, mask radii, expression model, source scan).
    """

    points: np.ndarray
    faces: np.ndarray
    space: str
    radius: float
    surface_points: np.ndarray
    albedo: np.ndarray | None = None
    landmarks: dict = field(default_factory=dict)
    stress: float = math.nan
    iterations: int = 0
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.space not in SPACES:
            raise FacescanError(f"unknown embedding space {self.space!r}; expected one of {sorted(SPACES)}")
        self.points = np.ascontiguousarray(self.points, dtype=np.float64)
        self.faces = np.ascontiguousarray(self.faces, dtype=np.int64).reshape(-1, 3)
        self.surface_points = np.ascontiguousarray(self.surface_points, dtype=np.float64)
        k = SPACES[self.space]
        if self.points.ndim != 2 or self.points.shape[1] != k:
            raise FacescanError(f"a canonical form in {self.space} has (n, {k}) points, got {self.points.shape}")
        if self.surface_points.shape != (len(self.points), 3):
            raise FacescanError(f"surface_points must be ({len(self.points)}, 3), got {self.surface_points.shape}")
        if not np.isfinite(self.points).all():
            raise FacescanError("canonical form has non-finite coordinates: the embedding diverged")
        self.radius = float(self.radius)
        if not self.radius > 0:
            raise FacescanError(f"embedding radius must be > 0 mm (inf for Euclidean), got {self.radius}")
        if self.albedo is not None:
            self.albedo = np.asarray(self.albedo, dtype=np.float32).reshape(-1)
        self.landmarks = {str(k): int(v) for k, v in self.landmarks.items()}

    @property
    def n_points(self) -> int:
        return len(self.points)

    def save(self, path: str | Path) -> Path:
        """Write as `.npz` (arrays + JSON header); atomic."""
        header = dict(format="facescan-canonical-form", format_version=FORMAT_VERSION, space=self.space,
                      radius=None if math.isinf(self.radius) else self.radius, landmarks=self.landmarks,
                      stress=self.stress, iterations=self.iterations, meta=self.meta)
        arrays = dict(points=self.points, faces=self.faces, surface_points=self.surface_points,
                      header=np.array(json.dumps(header)))
        if self.albedo is not None:
            arrays["albedo"] = self.albedo
        return _save_npz(path, arrays)

    @classmethod
    def load(cls, path: str | Path) -> "CanonicalForm":
        """Read a form written by `save`, every field checked first (FacescanError naming the file and the field)."""
        path = Path(path)
        arrays = _read_npz(path, FORM_ARRAYS, "facescan-canonical-form")
        header = _check_header(path, arrays.pop("header"), "facescan-canonical-form")
        return cls(**_form_fields(path, arrays, header))


@dataclass
class Signature:
    """A fixed-length descriptor of one face for one matcher.

    Attributes
    ----------
    matcher : str
        Name of the matcher that made it and compares it (e.g. 'moments', 'sh-alm').
    values : (d,) float64
    meta : dict
        JSON-serialisable parameters (moment order, band limit, radius, ...).
    """

    matcher: str
    values: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.values = np.ascontiguousarray(self.values, dtype=np.float64).reshape(-1)
        if not np.isfinite(self.values).all():
            raise FacescanError(f"signature '{self.matcher}' has non-finite values")

    def save(self, path: str | Path) -> Path:
        header = dict(format="facescan-signature", format_version=FORMAT_VERSION, matcher=self.matcher, meta=self.meta)
        return _save_npz(path, dict(values=self.values, header=np.array(json.dumps(header))))

    @classmethod
    def load(cls, path: str | Path) -> "Signature":
        """Read a signature written by `save`, every field checked first (FacescanError naming the file and the field)."""
        path = Path(path)
        arrays = _read_npz(path, SIGNATURE_ARRAYS, "facescan-signature")
        header = _check_header(path, arrays.pop("header"), "facescan-signature")
        matcher = _field(path, header, "matcher", str)
        meta = _field(path, header, "meta", dict)
        values = arrays["values"]
        if not np.isfinite(values).all():
            raise _damaged(path, "values", "holds NaN or infinite values")
        return cls(matcher=matcher, values=values, meta=meta)


def _save_npz(path: str | Path, arrays: dict) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


# The arrays of each file kind: name -> (dtype kinds accepted, number of dimensions, required).
_NUMBER = "fiu"
FORM_ARRAYS = {"points": (_NUMBER, 2, True), "faces": ("iu", 2, True), "surface_points": (_NUMBER, 2, True),
               "albedo": (_NUMBER, 1, False), "header": ("U", 0, True)}
SIGNATURE_ARRAYS = {"values": (_NUMBER, 1, True), "header": ("U", 0, True)}
# A form of the default 2500 points is about 0.3 MB; a member claiming more than this is damaged, not large.
MAX_ARRAY_BYTES = 256 * 2 ** 20
_ZIP_MAGIC, _NPY_MAGIC = b"PK\x03\x04", b"\x93NUMPY"
_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, ValueError, OSError, NotImplementedError, RuntimeError)


def _damaged(path: Path, field_name: str, what: str) -> FacescanError:
    return FacescanError(f"{path}: '{field_name}' {what}: the file is damaged or not written by facescan; "
                         "make it again (facescan canonize)")


def _read_npz(path: Path, expected: dict, kind: str) -> dict[str, np.ndarray]:
    """The arrays of an .npz file, each member's header (dtype, shape, size) checked before its data is read."""
    if not path.is_file():
        raise FacescanError(f"no file at {path}" + (" (it is a folder)" if path.is_dir() else "")
                            + f": give a {kind} file (.npz)")
    with open(path, "rb") as fh:
        magic = fh.read(6)
    if magic.startswith(_NPY_MAGIC):
        raise FacescanError(f"{path} is a single NumPy array (.npy), not a {kind} archive (.npz): "
                            "give the .npz file facescan wrote")
    if not magic.startswith(_ZIP_MAGIC):
        raise FacescanError(f"{path} is not a {kind} file (not an .npz archive; empty or truncated?): "
                            "give the .npz file facescan wrote")
    arrays = {}
    try:
        with zipfile.ZipFile(path) as archive:
            members = {info.filename: info for info in archive.infolist()}
            for name, (kinds, ndim, required) in expected.items():
                info = members.get(name + ".npy")
                if info is None:
                    if required:
                        raise _damaged(path, name, "is missing")
                    continue
                with archive.open(info) as member:
                    arrays[name] = _read_member(path, name, member, info.file_size, kinds, ndim)
    except FacescanError:
        raise
    except RecursionError:
        raise FacescanError(f"{path} is not a {kind} file (its structure is nested absurdly deep)") from None
    except _READ_ERRORS as error:
        raise FacescanError(f"{path} is not a readable {kind} file, truncated or damaged ({error}): "
                            "make it again") from None
    return arrays


def _read_member(path: Path, name: str, member, size: int, kinds: str, ndim: int) -> np.ndarray:
    """One .npy member: its header checked against `kinds` and `ndim`, its stated size against the archive's."""
    version = np.lib.format.read_magic(member)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(member)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(member)
    else:
        raise _damaged(path, name, f"has NumPy format version {version}, facescan writes 1.0")
    if dtype.hasobject or dtype.kind not in kinds or dtype.fields is not None or dtype.subdtype is not None:
        raise _damaged(path, name, f"has type {dtype}, expected {'text' if kinds == 'U' else 'numbers'}")
    if len(shape) != ndim:
        raise _damaged(path, name, f"has shape {shape}, expected {ndim} dimension{'s' if ndim != 1 else ''}")
    nbytes = math.prod(shape) * dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES or nbytes != size - member.tell():
        raise _damaged(path, name, f"states {nbytes} bytes of data but the archive holds {size - member.tell()}")
    data = bytearray(member.read(nbytes))
    if len(data) != nbytes:
        raise _damaged(path, name, "is truncated")
    return np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")


def _check_header(path: Path, header: np.ndarray, kind: str) -> dict:
    """The JSON header of a form or signature file, its format and version checked."""
    try:
        doc = json.loads(str(header[()]))
    except (ValueError, RecursionError) as error:
        raise _damaged(path, "header", f"is not JSON ({error})") from None
    if not isinstance(doc, dict):
        raise _damaged(path, "header", f"is a JSON {type(doc).__name__}, expected an object")
    if doc.get("format") != kind:
        raise FacescanError(f"{path} holds {doc.get('format')!r}, expected {kind!r}")
    if doc.get("format_version") != FORMAT_VERSION:
        raise FacescanError(f"{path} has format version {doc.get('format_version')}, this facescan reads "
                            f"{FORMAT_VERSION}: make it again with this facescan")
    return doc


def _field(path: Path, header: dict, name: str, kind, *, nullable: bool = False):
    """header[name] if it is of type `kind` (bool never counts as a number), or null if `nullable`."""
    if name not in header:
        raise _damaged(path, name, "is missing from the header")
    value = header[name]
    if value is None and nullable:
        return None
    kinds = kind if isinstance(kind, tuple) else (kind,)
    if isinstance(value, bool) and bool not in kinds or not isinstance(value, kinds):
        names = " or ".join(k.__name__ for k in kinds)
        raise _damaged(path, name, f"is {type(value).__name__} {value!r:.40}, expected {names}")
    return value


def _form_fields(path: Path, arrays: dict, header: dict) -> dict:
    """The CanonicalForm constructor's arguments from a form file's checked arrays and header."""
    space = _field(path, header, "space", str)
    if space not in SPACES:
        raise _damaged(path, "space", f"is {space!r}, expected one of {sorted(SPACES)}")
    radius = _field(path, header, "radius", (int, float), nullable=True)
    if radius is not None and not (math.isfinite(radius) and radius > 0):
        raise _damaged(path, "radius", f"is {radius}, expected a sphere radius > 0 mm (or null for Euclidean)")
    if radius is None and space in ("s3", "s2"):
        raise _damaged(path, "radius", f"is missing: a form in {space} lies on a sphere of stated radius")
    points, faces, surface = arrays["points"], arrays["faces"], arrays["surface_points"]
    n = len(points)
    if points.shape[1] != SPACES[space]:
        raise _damaged(path, "points", f"has shape {points.shape}, a form in {space} has (n, {SPACES[space]})")
    if surface.shape != (n, 3):
        raise _damaged(path, "surface_points", f"has shape {surface.shape}, expected ({n}, 3)")
    if faces.shape[1] != 3:
        raise _damaged(path, "faces", f"has shape {faces.shape}, expected (m, 3) triangles")
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise _damaged(path, "faces", f"index points outside 0..{n - 1}")
    for name, values in (("points", points), ("surface_points", surface)):
        if not np.isfinite(values).all():
            raise _damaged(path, name, "holds NaN or infinite coordinates")
    albedo = arrays.get("albedo")
    if albedo is not None and albedo.shape != (n,):
        raise _damaged(path, "albedo", f"has shape {albedo.shape}, expected ({n},)")
    landmarks = _field(path, header, "landmarks", dict)
    for name, index in landmarks.items():
        if isinstance(index, bool) or not isinstance(index, int) or not 0 <= index < n:
            raise _damaged(path, "landmarks", f"gives {name!r} the index {index!r:.40}, expected 0..{n - 1}")
    stress = _field(path, header, "stress", (int, float), nullable=True)
    iterations = _field(path, header, "iterations", int)
    if iterations < 0:
        raise _damaged(path, "iterations", f"is {iterations}, expected >= 0")
    return dict(points=points, faces=faces, space=space, radius=math.inf if radius is None else radius,
                surface_points=surface, albedo=albedo, landmarks=landmarks,
                stress=math.nan if stress is None else stress, iterations=iterations,
                meta=_field(path, header, "meta", dict))
