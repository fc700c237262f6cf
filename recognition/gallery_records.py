"""What a gallery row holds, as plain bytes and JSON: signature and crop blobs, names, metadata.

Both gallery stores (`gallery_sqlite`, `gallery_postgres`) keep the same records:

- a signature as little-endian float64 bytes with its shape as JSON;
- the cropped surface a person was enrolled from (`StoredCrop`: vertices as little-endian
  float32 (n, 3) mm, triangles as little-endian int32 (m, 3), albedo as float32 (n,) or
  none, landmarks and crop facts as JSON), so signatures of any matcher can be rebuilt
  without a new scan.

Nothing is ever pickled; every decode checks the byte count against the stated shape
before it allocates, and a mismatch is a `FacescanError` naming the gallery.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from facescan.errors import FacescanError

GALLERY_FORMAT = "facescan-gallery"
GALLERY_VERSION = 2  # 1: subjects + signatures; 2: + crops, audit, subjects.station
SIGNATURE_DTYPE = np.dtype("<f8")
VERTEX_DTYPE = np.dtype("<f4")
FACE_DTYPE = np.dtype("<i4")
AUDIT_ACTIONS = ("create", "migrate", "enroll", "replace", "delete", "rebuild", "threshold", "grant")


@dataclass
class StoredCrop:
    """The rigid crop of one enrolled scan: the surface every matcher's signature is made from.

    Attributes
    ----------
    vertices : (n, 3) float32, mm
        The cropped, resampled face surface (the canonical form's ``surface_points``).
    faces : (m, 3) int32
        Its triangles.
    landmarks : dict[str, int]
        Landmark name -> vertex index.
    albedo : (n,) float32 or None
    meta : dict
        JSON facts of the crop (``mouth_open``, ``lip_cut``, ``n_points``, source scan).
    """

    vertices: np.ndarray
    faces: np.ndarray
    landmarks: dict = field(default_factory=dict)
    albedo: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.vertices = np.ascontiguousarray(self.vertices, dtype=VERTEX_DTYPE).reshape(-1, 3)
        self.faces = np.ascontiguousarray(self.faces, dtype=FACE_DTYPE).reshape(-1, 3)
        if self.albedo is not None:
            self.albedo = np.ascontiguousarray(self.albedo, dtype=VERTEX_DTYPE).reshape(-1)
            if len(self.albedo) != len(self.vertices):
                raise FacescanError(f"a crop's albedo has {len(self.albedo)} values for {len(self.vertices)} vertices")
        if len(self.faces) and (self.faces.min() < 0 or self.faces.max() >= len(self.vertices)):
            raise FacescanError("a crop's triangles index vertices it does not have")
        self.landmarks = {str(k): int(v) for k, v in dict(self.landmarks).items()}

    @classmethod
    def from_form(cls, form) -> "StoredCrop":
        """The crop a `CanonicalForm` carries (its ``surface_points``, ``faces``, ``landmarks``, ``albedo``)."""
        meta = {key: form.meta[key] for key in ("mouth_open", "lip_cut", "n_points", "source", "crop")
                if key in form.meta}
        meta = json.loads(json.dumps(meta, default=_plain))  # numpy values and the like as JSON has them
        return cls(vertices=form.surface_points, faces=form.faces, landmarks=form.landmarks, albedo=form.albedo,
                   meta=meta)

    def to_form(self):
        """The rigid `CanonicalForm` of this crop (space 'r3', points = the surface): what rigid matchers read."""
        from facescan.recognition.canonical import CanonicalForm
        vertices = self.vertices.astype(np.float64)
        return CanonicalForm(points=vertices, faces=self.faces, space="r3", radius=math.inf, surface_points=vertices,
                             albedo=self.albedo, landmarks=self.landmarks, stress=0.0, iterations=0,
                             meta=dict(self.meta, method="rigid", converged=True, timings={}))


def _plain(value):
    """JSON's stand-in for a value it has no type for: numbers and arrays as such, anything else as text."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    return str(value)


@dataclass(frozen=True)
class AuditEntry:
    """One logged change of a gallery: when, which station (and database or OS user), what, whom."""

    at: float
    station: str
    actor: str
    action: str
    name: str
    detail: dict


def check_name(name: str) -> str:
    name = str(name).strip()
    if not name:
        raise FacescanError("an enrolled name must not be empty")
    return name


def to_json(value: dict, what: str) -> str:
    try:
        return json.dumps(value, allow_nan=True)
    except (TypeError, ValueError) as error:
        raise FacescanError(f"{what} is not JSON-serialisable ({error})") from None


def from_json(text: str, what: str, where) -> dict | list:
    try:
        return json.loads(text)
    except (TypeError, ValueError) as error:
        raise FacescanError(f"{where}: {what} is not valid JSON ({error}); the gallery is damaged") from None


def encode_array(values: np.ndarray, dtype: np.dtype) -> tuple[str, bytes]:
    """(shape as JSON, raw little-endian bytes) of `values` in `dtype`."""
    array = np.ascontiguousarray(values, dtype=dtype)
    return json.dumps(list(array.shape)), array.tobytes()


def decode_array(shape_json: str, blob: bytes, dtype: np.dtype, where) -> np.ndarray:
    """The array a blob holds; its byte count must match the stated shape (checked before allocating)."""
    shape = from_json(shape_json, "a stored shape", where)
    if not isinstance(shape, list) or not all(isinstance(n, int) and n >= 0 for n in shape):
        raise FacescanError(f"{where}: a stored shape {shape_json!r} is not a list of sizes; the gallery is damaged")
    expected = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
    if blob is None or len(blob) != expected:
        raise FacescanError(f"{where}: a stored array has {0 if blob is None else len(blob)} bytes but its shape "
                            f"{tuple(shape)} needs {expected}; the gallery is damaged")
    return np.frombuffer(bytes(blob), dtype=dtype).reshape(shape)


def encode_crop(crop: StoredCrop) -> dict:
    """The crop's columns: counts, blobs (float32 vertices and albedo, int32 faces) and JSON."""
    return dict(n_vertices=len(crop.vertices), n_faces=len(crop.faces), vertices=crop.vertices.tobytes(),
                faces=crop.faces.tobytes(), albedo=None if crop.albedo is None else crop.albedo.tobytes(),
                landmarks=to_json(crop.landmarks, "crop landmarks"), meta=to_json(crop.meta, "crop metadata"))


def decode_crop(n_vertices: int, n_faces: int, vertices: bytes, faces: bytes, albedo: bytes | None, landmarks: str,
                meta: str, where) -> StoredCrop:
    vertex_array = decode_array(json.dumps([int(n_vertices), 3]), vertices, VERTEX_DTYPE, where)
    face_array = decode_array(json.dumps([int(n_faces), 3]), faces, FACE_DTYPE, where)
    albedo_array = None if albedo is None else decode_array(json.dumps([int(n_vertices)]), albedo, VERTEX_DTYPE, where)
    return StoredCrop(vertices=vertex_array, faces=face_array, landmarks=from_json(landmarks, "crop landmarks", where),
                      albedo=albedo_array, meta=from_json(meta, "crop metadata", where))
