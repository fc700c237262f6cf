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
        arrays, header = _load_npz(path, "facescan-canonical-form")
        radius = header["radius"]
        return cls(points=arrays["points"], faces=arrays["faces"], space=header["space"],
                   radius=math.inf if radius is None else radius, surface_points=arrays["surface_points"],
                   albedo=arrays.get("albedo"), landmarks=header["landmarks"], stress=header["stress"],
                   iterations=header["iterations"], meta=header["meta"])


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
        arrays, header = _load_npz(path, "facescan-signature")
        return cls(matcher=header["matcher"], values=arrays["values"], meta=header["meta"])


def _save_npz(path: str | Path, arrays: dict) -> Path:
    path = Path(path)
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".partial.npz")
    np.savez(tmp, **arrays)
    tmp.replace(path)
    return path


def _load_npz(path: str | Path, expected_format: str) -> tuple[dict, dict]:
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no file at {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {key: data[key] for key in data.files}
        header = json.loads(str(arrays.pop("header")))
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as error:
        raise FacescanError(f"{path} is not a {expected_format} file ({error})") from None
    if header.get("format") != expected_format:
        raise FacescanError(f"{path} holds {header.get('format')!r}, expected {expected_format!r}")
    if header.get("format_version") != FORMAT_VERSION:
        raise FacescanError(f"{path} has format version {header.get('format_version')}, this facescan reads {FORMAT_VERSION}")
    return arrays, header
