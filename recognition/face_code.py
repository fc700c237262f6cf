"""The compact face code: one fixed-length float32 vector per scan, for a vector index in front of ICP.

A crop (``canonize(surface, space='rigid')``) becomes a code in three steps, one registration per scan:

1. **Registration.** The crop is put in its landmark frame (x left/right, y nose tip -> sellion,
   z out of the face, origin at the nose tip), then its upper face (the crop within
   `REGISTRATION_RADIUS` mm of the sellion: nose bridge, eyes, brows, forehead, away from the mouth)
   is registered to a *reference face* by trimmed point-to-plane ICP (`facescan.recognition.icp`).
   The reference is the mean neutral depth image of the training subjects, itself refined by
   registering them to it (`train_code`).
2. **Depth image.** The registered crop is resampled as a depth image z(x, y) on a fixed grid
   (`CodeGrid`, 2.5 mm cells). Each cell takes the tangent planes of its nearest crop vertices in
   (x, y); cells with no vertex near (the lip cut, beyond the border) take the reference's depth, so
   they add nothing. The residual against the reference, on the cells of a region
   (`REGIONS`: the upper face by default, where expressions move least: twin difference /
   expression residual 3.1 on the forehead, 2.9 eyes and nose bridge, 1.6 mouth, 0.4 chin),
   is the raw vector.
3. **Projection.** PCA, then Fisher LDA (within-class whitened), learned on training subjects that
   are never test subjects; the projection is L2-normalized, so codes compare by cosine
   (`code_distances`: 1 - cosine, in [0, 2]).

The learned model (`FaceCodeModel`) is generated, not shipped: `train_code(forms, subjects)` makes it
(`facescan.evaluation.codes` trains it over a dataset folder), `save` writes a versioned
JSON header + npz arrays, and `load_model` reads it without unpickling, from the path given or
from `default_model_path()` (the setting ``FACESCAN_CODE_MODEL``, else the user cache folder).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facescan.errors import FacescanError
from facescan.geometry.measures import vertex_normals
from facescan.recognition.alignment import align
from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.icp import IcpTarget, icp_batch, rotations_about_axes

MODEL_FORMAT = "facescan-face-code"
MODEL_VERSION = 1
MODEL_SETTING = "FACESCAN_CODE_MODEL"
TRAIN_COMMAND = ("facescan sim dataset --subjects 60 --twins 6 --expressions 26 --seed 1001 --out out/datasets/train60 "
                 "&& python3 -m facescan.evaluation.codes train --dataset out/datasets/train60")

REGISTRATION_RADIUS = 55.0  # mm around the sellion: the upper face, clear of the mouth (about 70 mm below)
# Grid cells by region, as y ranges in the reference frame (mm, nose tip at 0, sellion at about +42).
REGIONS = {
    "upper": (-12.0, math.inf),   # forehead, brows, eyes, nose bridge and the nose down to its tip
    "eyes": (12.0, math.inf),     # forehead, brows, eyes, nose bridge
    "face": (-math.inf, math.inf),  # the whole crop, mouth and chin included
}
# The projection's defaults, chosen by subject-disjoint cross-validation inside the training dataset
# (never on test subjects): see benchmarks/bench_code.py --variants.
PCA_DIMS = 200
LDA_DIMS = 20
REGULARIZATION = 1e-3
MAX_RESIDUAL = 12.0  # mm: a cell further than this from the reference is clipped (a spike, a hair, a hole's rim)


@dataclass(frozen=True)
class CodeGrid:
    """A fixed grid of cells in the reference frame (mm): x in [x_min, x_max], y in [y_min, y_max], step `spacing`."""

    spacing: float = 2.5
    x_min: float = -62.5
    x_max: float = 62.5
    y_min: float = -62.5
    y_max: float = 112.5

    @property
    def xs(self) -> np.ndarray:
        return np.arange(self.x_min, self.x_max + 1e-9, self.spacing)

    @property
    def ys(self) -> np.ndarray:
        return np.arange(self.y_min, self.y_max + 1e-9, self.spacing)

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.ys), len(self.xs)

    def cells(self) -> np.ndarray:
        """(H * W, 2) float64 cell centres (x, y), row-major over y then x."""
        x, y = np.meshgrid(self.xs, self.ys)
        return np.stack([x.ravel(), y.ravel()], 1)

    def region_mask(self, region: str) -> np.ndarray:
        """(H * W,) bool: the cells of a named region (`REGIONS`)."""
        if region not in REGIONS:
            raise FacescanError(f"unknown face-code region {region!r}; expected one of {sorted(REGIONS)}")
        low, high = REGIONS[region]
        y = self.cells()[:, 1]
        return (y >= low) & (y <= high)


# ------------------------------------------------------------------------------------------ geometry
def landmark_pose(form: CanonicalForm) -> tuple[np.ndarray, np.ndarray]:
    """(R (3, 3), t (3,)): crop point p -> R p + t in the landmark frame with the nose tip at the origin."""
    if not isinstance(form, CanonicalForm):
        raise FacescanError(f"a face code is made from a CanonicalForm (a crop), got {type(form).__name__}")
    if "nose_tip" not in form.landmarks or "sellion" not in form.landmarks:
        raise FacescanError("a face code needs the crop's nose tip and sellion landmarks; canonize the scan "
                            "with facescan.recognition.canonize.canonize(surface, space='rigid')")
    alignment = align(form.surface_points, faces=form.faces, space="r3", landmarks=form.landmarks, mode="landmarks")
    rotation = alignment.frame
    return rotation, -rotation @ form.surface_points[form.landmarks["nose_tip"]]


def depth_image(points: np.ndarray, normals: np.ndarray, grid: CodeGrid, *, neighbours: int = 4,
                reach: float | None = None) -> np.ndarray:
    """(H * W,) float64 depth z (mm) of a surface over the grid cells, NaN where the surface is absent.

    Each cell averages (inverse-distance weights) the tangent planes of its `neighbours` nearest
    vertices in (x, y) within `reach` mm (default 1.8 cells); vertices seen edge-on (|n_z| < 0.3,
    the sides of the nose) give a plane too steep to extrapolate, so they count as their own depth.
    """
    points = np.asarray(points, dtype=np.float64)
    normals = np.asarray(normals, dtype=np.float64)
    reach = 1.8 * grid.spacing if reach is None else float(reach)
    cells = grid.cells()
    distance, index = cKDTree(points[:, :2]).query(cells, k=neighbours, distance_upper_bound=reach)
    found = np.isfinite(distance)
    index = np.where(found, index, 0)
    p, n = points[index], normals[index]                     # (M, k, 3)
    nz = np.where(np.abs(n[..., 2]) >= 0.3, n[..., 2], np.inf)
    offset = cells[:, None, :] - p[..., :2]
    z = p[..., 2] - (n[..., 0] * offset[..., 0] + n[..., 1] * offset[..., 1]) / nz
    weight = np.where(found, 1.0 / (distance + 0.25 * grid.spacing), 0.0)
    total = weight.sum(1)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, (weight * np.where(found, z, 0.0)).sum(1) / total, np.nan)


def grid_surface(depth: np.ndarray, grid: CodeGrid) -> tuple[np.ndarray, np.ndarray]:
    """Points (k, 3) and unit normals (k, 3) of a depth image's valid cells (central differences)."""
    image = np.asarray(depth, dtype=np.float64).reshape(grid.shape)
    dz_dy, dz_dx = np.gradient(image, grid.spacing)
    valid = np.isfinite(image) & np.isfinite(dz_dx) & np.isfinite(dz_dy)
    cells = grid.cells()[valid.ravel()]
    normals = np.stack([-dz_dx[valid], -dz_dy[valid], np.ones(int(valid.sum()))], 1)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return np.column_stack([cells, image[valid]]), normals


def grid_target(depth: np.ndarray, grid: CodeGrid) -> IcpTarget:
    """A depth image (the reference face) as an ICP target."""
    return IcpTarget.build(*grid_surface(depth, grid))


@dataclass
class Registration:
    """Where one crop sits in the reference frame: point p -> rotation @ p + translation; `rms` of the fit (mm)."""

    rotation: np.ndarray
    translation: np.ndarray
    rms: float

    def apply(self, points: np.ndarray) -> np.ndarray:
        return np.asarray(points, dtype=np.float64) @ self.rotation.T + self.translation


def register_to_reference(form: CanonicalForm, target: IcpTarget, *, radius: float = REGISTRATION_RADIUS,
                          trim: float = 0.8, iterations: int = 25, starts: np.ndarray | None = None) -> Registration:
    """The crop's upper face (within `radius` mm of the sellion) registered to the reference face by trimmed ICP.

    Starts from the landmark frame and small rotations about it (`starts`, default +-6 degrees about
    each axis), all in one batch on every point of the upper face; the least final RMS wins. (The fit
    has shallow minima along the pitch. In cross-validation on the training subjects the best of the
    starts identified better than the landmark frame's own minimum, rank-1 error 0.7 vs 1.9 %, at a
    slightly higher EER, 1.8 vs 1.5 %: `python3 benchmarks/bench_code.py --variants`, designs 'upper'
    and 'upper, landmark start'.)
    """
    r0, t0 = landmark_pose(form)
    framed = form.surface_points @ r0.T + t0
    sellion = framed[form.landmarks["sellion"]]
    source = framed[np.linalg.norm(framed - sellion, axis=1) <= radius]
    if len(source) < 50:
        raise FacescanError(f"only {len(source)} crop points lie within {radius:g} mm of the sellion: the crop is "
                            "too small or its landmarks are wrong; re-scan the face")
    starts = rotations_about_axes((-6.0, 6.0), (0, 1, 2)) if starts is None else np.asarray(starts, dtype=np.float64)
    rr, tt, rms, _ = icp_batch(source, target, starts, np.zeros((len(starts), 3)), iterations=iterations, trim=trim,
                               tolerance=1e-4)
    best = int(np.argmin(rms))
    return Registration(rotation=rr[best] @ r0, translation=rr[best] @ t0 + tt[best], rms=float(rms[best]))


def registered_depth(form: CanonicalForm, registration: Registration, grid: CodeGrid) -> np.ndarray:
    """(H * W,) depth image (mm, NaN where absent) of the crop moved by `registration`."""
    points = registration.apply(form.surface_points)
    normals = vertex_normals(form.surface_points, form.faces) @ registration.rotation.T
    return depth_image(points, normals, grid)


# ------------------------------------------------------------------------------------------ the model
@dataclass
class FaceCodeModel:
    """A learned face code: the reference face, the grid region, and the PCA -> LDA projection.

    Attributes
    ----------
    grid : CodeGrid
    region : str, a key of `REGIONS`
    reference : (H * W,) float64 mm, the reference face's depth image (NaN outside it)
    mean : (c,) float64, mean residual vector of the training scans over the region's cells
    projection : (c, d) float64, the PCA -> LDA projection; codes have d dimensions
    meta : dict, JSON-serialisable facts about the training (subjects, scans, dataset, options)
    """

    grid: CodeGrid
    region: str
    reference: np.ndarray
    mean: np.ndarray
    projection: np.ndarray
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        self.reference = np.asarray(self.reference, dtype=np.float64).reshape(-1)
        self.mean = np.asarray(self.mean, dtype=np.float64).reshape(-1)
        self.projection = np.asarray(self.projection, dtype=np.float64)
        cells = int(self.grid.region_mask(self.region).sum())
        if self.reference.shape != (self.grid.shape[0] * self.grid.shape[1],):
            raise FacescanError(f"face-code reference has {self.reference.size} cells, its grid {self.grid.shape}")
        if self.mean.shape != (cells,) or self.projection.ndim != 2 or self.projection.shape[0] != cells:
            raise FacescanError(f"face-code projection {self.projection.shape} and mean {self.mean.shape} do not fit "
                                f"the {cells} cells of region {self.region!r}")
        self._target = None

    @property
    def dim(self) -> int:
        return int(self.projection.shape[1])

    @property
    def target(self) -> IcpTarget:
        """The reference face as an ICP target (built once)."""
        if self._target is None:
            self._target = grid_target(self.reference, self.grid)
        return self._target

    def residual(self, form: CanonicalForm) -> tuple[np.ndarray, Registration]:
        """The raw vector (region cells, mm against the reference) of one crop, and its registration."""
        registration = register_to_reference(form, self.target)
        return residual_vector(registered_depth(form, registration, self.grid), self.reference,
                               self.grid.region_mask(self.region)), registration

    def project(self, residuals: np.ndarray) -> np.ndarray:
        """(n, d) float32 unit codes of raw vectors (n, c)."""
        return project_codes(residuals, self.mean, self.projection)

    def code(self, form: CanonicalForm) -> np.ndarray:
        """(d,) float32 unit-length code of one crop (one registration)."""
        return self.project(self.residual(form)[0][None])[0]

    def save(self, path: str | Path) -> Path:
        """Write as `.npz`: arrays plus a JSON header (format, version, grid, region, meta); atomic."""
        path = Path(path)
        if path.suffix != ".npz":
            path = path.with_name(path.name + ".npz")
        header = dict(format=MODEL_FORMAT, format_version=MODEL_VERSION, grid=self.grid.__dict__, region=self.region,
                      meta=self.meta)
        path.parent.mkdir(parents=True, exist_ok=True)
        partial = path.with_name(path.stem + ".partial.npz")
        np.savez(partial, reference=self.reference, mean=self.mean, projection=self.projection,
                 header=np.array(json.dumps(header)))
        partial.replace(path)
        return path


def residual_vector(depth: np.ndarray, reference: np.ndarray, region: np.ndarray) -> np.ndarray:
    """(c,) float64 residual depth (mm) on the region's cells; absent cells and the reference's holes give 0."""
    residual = np.clip(depth - reference, -MAX_RESIDUAL, MAX_RESIDUAL)
    return np.nan_to_num(residual[region], nan=0.0)


def project_codes(residuals: np.ndarray, mean: np.ndarray, projection: np.ndarray) -> np.ndarray:
    """(n, d) float32 codes: centred, projected, then L2-normalized (so the dot product is the cosine)."""
    z = (np.atleast_2d(np.asarray(residuals, dtype=np.float64)) - mean) @ projection
    norm = np.linalg.norm(z, axis=1, keepdims=True)
    return (z / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def code_distances(probes: np.ndarray, gallery: np.ndarray) -> np.ndarray:
    """(P, G) float64: 1 - cosine between unit codes (0 = same direction, 2 = opposite)."""
    p = np.atleast_2d(np.asarray(probes, dtype=np.float32))
    g = np.atleast_2d(np.asarray(gallery, dtype=np.float32))
    return np.clip(1.0 - (p @ g.T).astype(np.float64), 0.0, 2.0)


# ------------------------------------------------------------------------------------------ training
def fit_projection(residuals: np.ndarray, subjects, *, pca_dims: int = PCA_DIMS, regularization: float = REGULARIZATION,
                   lda_dims: int | None = LDA_DIMS) -> tuple[np.ndarray, np.ndarray, dict]:
    """PCA then Fisher LDA on training vectors (n, c) with subject labels: (mean (c,), projection (c, d), facts).

    PCA keeps `pca_dims` axes (at most n - classes, so the within-class scatter is invertible); LDA
    solves S_b v = lambda (S_w + eps) v on them and keeps the leading `lda_dims` axes (at most
    classes - 1; None: all of those), scaled to unit within-class variance.
    """
    from scipy.linalg import eigh
    x = np.asarray(residuals, dtype=np.float64)
    labels = np.asarray(subjects)
    if x.ndim != 2 or len(x) != len(labels):
        raise FacescanError(f"training needs (n, c) vectors and n labels, got {x.shape} and {labels.shape}")
    classes, y = np.unique(labels, return_inverse=True)
    if len(classes) < 3:
        raise FacescanError(f"learning a face code needs scans of >= 3 training subjects, got {len(classes)}")
    mean = x.mean(0)
    xc = x - mean
    _, s, vt = np.linalg.svd(xc, full_matrices=False)
    rank = int((s > s[0] * 1e-8).sum())
    keep = max(1, min(int(pca_dims), rank, len(x) - len(classes)))
    basis = vt[:keep].T
    z = xc @ basis
    means = np.stack([z[y == c].mean(0) for c in range(len(classes))])
    within = z - means[y]
    sw = within.T @ within / len(z)
    sw += regularization * np.trace(sw) / keep * np.eye(keep)
    counts = np.bincount(y)
    sb = (means * counts[:, None]).T @ means / len(z)
    values, vectors = eigh(sb, sw)  # vectors are sw-orthonormal: unit within-class variance on every axis
    d = min(len(classes) - 1, keep, len(classes) - 1 if lda_dims is None else int(lda_dims))
    projection = basis @ vectors[:, ::-1][:, :d]
    facts = dict(pca_dims=keep, lda_dims=d, training_scans=int(len(x)), training_subjects=int(len(classes)),
                 explained_variance=float((s[:keep] ** 2).sum() / (s ** 2).sum()),
                 discriminant_values=[float(v) for v in values[::-1][:d]])
    return mean, projection, facts


def mean_reference(depths: list[np.ndarray], *, coverage: float = 0.6) -> np.ndarray:
    """The cell-wise mean of depth images (NaN where fewer than `coverage` of them have the surface)."""
    stack = np.stack(depths)
    present = np.isfinite(stack)
    count = present.sum(0)
    mean = np.where(present, stack, 0.0).sum(0) / np.maximum(count, 1)
    return np.where(count >= coverage * len(stack), mean, np.nan)


def build_reference(neutral_forms: list[CanonicalForm], grid: CodeGrid, *, rounds: int = 2) -> np.ndarray:
    """The reference face: mean neutral depth image in the landmark frame, refined `rounds` times by
    registering every face to the current mean (so the mean is sharp where faces agree)."""
    if len(neutral_forms) < 2:
        raise FacescanError(f"a reference face needs >= 2 neutral training crops, got {len(neutral_forms)}")
    depths = []
    for form in neutral_forms:
        r, t = landmark_pose(form)
        depths.append(registered_depth(form, Registration(r, t, math.nan), grid))
    reference = mean_reference(depths)
    for _ in range(rounds):
        target = grid_target(reference, grid)
        reference = mean_reference([registered_depth(f, register_to_reference(f, target), grid) for f in neutral_forms])
    return reference


def train_code(forms: list[CanonicalForm], subjects, *, neutral: list[bool] | None = None, region: str = "upper",
               grid: CodeGrid = CodeGrid(), pca_dims: int = PCA_DIMS, regularization: float = REGULARIZATION,
               lda_dims: int | None = LDA_DIMS, meta: dict | None = None, residuals: np.ndarray | None = None,
               reference: np.ndarray | None = None) -> FaceCodeModel:
    """A face-code model learned on training crops (never test subjects) with their subject labels.

    `neutral` marks the scans the reference face is built from (default: every scan). `residuals`
    and `reference` reuse what an earlier call computed (`FaceCodeModel.residual` per form) when
    only the projection's options change.
    """
    subjects = np.asarray(subjects)
    if len(forms) != len(subjects):
        raise FacescanError(f"train_code got {len(forms)} crops but {len(subjects)} subject labels")
    neutral = np.ones(len(forms), dtype=bool) if neutral is None else np.asarray(neutral, dtype=bool)
    if reference is None:
        reference = build_reference([f for f, n in zip(forms, neutral) if n], grid)
    mask = grid.region_mask(region)
    if residuals is None:
        empty = FaceCodeModel(grid, region, reference, np.zeros(int(mask.sum())), np.zeros((int(mask.sum()), 1)))
        residuals = np.stack([empty.residual(f)[0] for f in forms])
    mean, projection, facts = fit_projection(residuals, subjects, pca_dims=pca_dims, regularization=regularization,
                                             lda_dims=lda_dims)
    facts.update(regularization=regularization, **(meta or {}))
    return FaceCodeModel(grid, region, reference, mean, projection, meta=facts)


# ------------------------------------------------------------------------------------------ where it lives
def default_model_path() -> Path:
    """`$FACESCAN_CODE_MODEL` if set, else ``face_code_v<version>.npz`` in the user cache folder
    (``$XDG_CACHE_HOME/facescan``, default ``~/.cache/facescan``)."""
    value = os.environ.get(MODEL_SETTING)
    if value:
        return Path(value).expanduser()
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser()
    return cache / "facescan" / f"face_code_v{MODEL_VERSION}.npz"


def load_model(path: str | Path | None = None) -> FaceCodeModel:
    """The face-code model at `path` (default `default_model_path()`); never unpickles.

    Raises FacescanError naming the setting and the command that trains one when it is absent or unreadable.
    """
    path = Path(path) if path is not None else default_model_path()
    if not path.is_file():
        raise FacescanError(f"no face-code model at {path} (setting {MODEL_SETTING}); train one on simulated training "
                            f"subjects: {TRAIN_COMMAND} --out {path}")
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
        header = json.loads(str(arrays.pop("header")))
    except (ValueError, KeyError, OSError, json.JSONDecodeError) as error:
        raise FacescanError(f"{path} is not a face-code model ({error}); train it again: {TRAIN_COMMAND}") from None
    if header.get("format") != MODEL_FORMAT:
        raise FacescanError(f"{path} holds {header.get('format')!r}, expected {MODEL_FORMAT!r}")
    if header.get("format_version") != MODEL_VERSION:
        raise FacescanError(f"{path} is a face-code model of version {header.get('format_version')}; this facescan "
                            f"reads version {MODEL_VERSION}: train it again ({TRAIN_COMMAND})")
    return FaceCodeModel(CodeGrid(**header["grid"]), header["region"], arrays["reference"], arrays["mean"],
                         arrays["projection"], meta=header.get("meta", {}))
