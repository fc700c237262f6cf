"""Alignment of canonical forms: a centre and an orthonormal frame per form, plus the frames it is ambiguous over.

A canonical form is defined only up to an isometry of its model space (paper Sec. III-C; the
alignment of Elad & Kimmel [18] removes it by moments of order 1 and 2: centroid and principal
axes). On faces that alone is fragile: canonical forms are nearly round (second/first principal
value about 0.91-0.95), so the two in-plane principal axes swap between expressions, and every
axis has a sign ambiguity. Two remedies are offered, both returning a *reference frame* plus the
finite group of orthogonal matrices the frame is still ambiguous over, so that matchers take the
minimum dissimilarity over that group:

``'landmarks'``
    The least principal axis (the face's normal direction: canonical forms are flattened, third
    principal value about 0.3 of the first), signed towards the nose tip, and the nose -> sellion
    direction in the remaining plane. This fixes the frame up to the left/right reflection, which
    is itself an isometry of the model space, so the group is {I, diag(-1, 1, 1)}.
``'pca'``
    Principal axes only, ambiguous over all 48 signed axis permutations (384 in R^4).

Frames are rows: ``aligned = (points - centre) @ frame.T``.

S^3 forms (points in R^4 on |x| = R) have no translation among their isometries (those are O(4)
about the origin), so their centre is the origin; the 4th axis is the mean direction of the form
and the other three are found as above in the orthogonal complement. Sign of the 4th axis is fixed
(the mean has a positive component on it) so the ambiguity group acts on the first three axes only.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from facescan.errors import FacescanError

ALIGNMENT_MODES = ("auto", "landmarks", "pca")
REFLECTION_3 = np.diag([-1.0, 1.0, 1.0])  # mirror x (left/right) in the landmark frame


@dataclass(frozen=True)
class Alignment:
    """A reference frame for one form and the group of frame changes it cannot tell apart.

    Attributes
    ----------
    centre : (k,) float64, mm
        Subtracted before rotating (zeros for S^3 forms).
    frame : (k, k) float64
        Orthonormal rows: axis i of the aligned coordinates.
    group : (g, k, k) float64
        Signed permutation matrices Q (identity first): the alignment is only known up to
        ``aligned -> aligned @ Q.T`` for any Q in the group.
    mode : {'landmarks', 'pca'}
    principal_values : (k,) float64, mm^2
        Principal variances, descending (diagnostics: close values mean swapping axes).
    """

    centre: np.ndarray
    frame: np.ndarray
    group: np.ndarray
    mode: str
    principal_values: np.ndarray

    def apply(self, points: np.ndarray) -> np.ndarray:
        """Aligned coordinates (n, k) of points (n, k) given in the form's embedding frame."""
        return (np.asarray(points, dtype=np.float64) - self.centre) @ self.frame.T


def triangle_areas_and_centroids(points: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Area and centroid of every triangle of a mesh embedded in R^k.

    Parameters
    ----------
    points : (n, k) float64, mm
    faces : (m, 3) int64

    Returns
    -------
    areas : (m,) float64, mm^2 (Gram-determinant formula, valid in any dimension k)
    centroids : (m, k) float64, mm
    """
    a, b, c = points[faces[:, 0]], points[faces[:, 1]], points[faces[:, 2]]
    u, v = b - a, c - a
    uu, vv, uv = (u * u).sum(1), (v * v).sum(1), (u * v).sum(1)
    areas = 0.5 * np.sqrt(np.maximum(uu * vv - uv * uv, 0.0))
    return areas, (a + b + c) / 3.0


def weighted_points(points: np.ndarray, faces: np.ndarray | None, *, area_weighted: bool) -> tuple[np.ndarray, np.ndarray]:
    """Sample points and weights summing to 1: triangle centroids by area, or the vertices equally.

    Area weighting makes centre and axes independent of how densely the surface was sampled.
    """
    if area_weighted and faces is not None and len(faces):
        areas, centroids = triangle_areas_and_centroids(points, faces)
        total = areas.sum()
        if total > 0:
            return centroids, areas / total
    return points, np.full(len(points), 1.0 / len(points))


@lru_cache(maxsize=8)
def signed_permutations(dim: int) -> np.ndarray:
    """All (2^dim * dim!, dim, dim) signed permutation matrices, identity first."""
    mats = []
    for perm in itertools.permutations(range(dim)):
        for signs in itertools.product((1.0, -1.0), repeat=dim):
            q = np.zeros((dim, dim))
            q[np.arange(dim), perm] = signs
            mats.append(q)
    out = np.array(mats)
    out.setflags(write=False)
    return out


def principal_axes(samples: np.ndarray, weights: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes (rows, descending variance) and variances (mm^2) of weighted samples about `centre`."""
    d = samples - centre
    cov = (d * weights[:, None]).T @ d
    values, vectors = np.linalg.eigh(cov)
    order = np.argsort(values)[::-1]
    return vectors[:, order].T, values[order]


def _landmark_axes(axes: np.ndarray, nose: np.ndarray, sellion: np.ndarray) -> np.ndarray:
    """Frame rows (x: left/right, y: nose->sellion, z: out of the face) from principal axes (3, 3) and two landmarks.

    `nose` and `sellion` are coordinates relative to the centre, in the same 3D space as `axes`.
    """
    normal = axes[2] * (1.0 if nose @ axes[2] >= 0 else -1.0)
    up = sellion - nose
    up = up - (up @ normal) * normal
    norm = np.linalg.norm(up)
    if norm < 1e-9:
        raise FacescanError("nose tip and sellion coincide along the face plane: the landmarks are wrong; "
                            "re-run landmark detection")
    up /= norm
    return np.stack([np.cross(up, normal), up, normal])


def align(points: np.ndarray, *, faces: np.ndarray | None = None, space: str = "r3",
          landmarks: dict | None = None, mode: str = "auto", area_weighted: bool = True) -> Alignment:
    """Reference frame of a canonical form and its remaining ambiguity group.

    Parameters
    ----------
    points : (n, 3) float64 for R^3 forms or (n, 4) float64 for S^3 forms, mm
    faces : (m, 3) int64, optional
        Triangles: with `area_weighted` the centre and axes use triangle areas.
    space : {'r3', 's3'}
    landmarks : dict name -> point index, optional
        ``nose_tip`` and ``sellion`` enable the landmark frame.
    mode : {'auto', 'landmarks', 'pca'}
        'auto' uses landmarks when both are present, else 'pca'.

    Returns
    -------
    Alignment
    """
    points = np.asarray(points, dtype=np.float64)
    landmarks = landmarks or {}
    use_landmarks = _use_landmarks(points, space=space, landmarks=landmarks, mode=mode)
    samples, weights = weighted_points(points, faces, area_weighted=area_weighted)
    centre, basis, extra_axis = _face_space(samples, weights, space)
    local = (samples - centre) @ basis.T  # samples in the (3D) space the face frame is chosen in
    mean_local = weights @ local
    axes3, values = principal_axes(local, weights, mean_local)
    if use_landmarks:
        rel = (points[[landmarks["nose_tip"], landmarks["sellion"]]] - centre) @ basis.T - mean_local
        axes3 = _landmark_axes(axes3, rel[0], rel[1])
        group3 = np.stack([np.eye(3), REFLECTION_3])
        used_mode = "landmarks"
    else:
        group3 = signed_permutations(3)
        used_mode = "pca"
    frame = axes3 @ basis
    if extra_axis is not None:
        frame = np.vstack([frame, extra_axis])
        group = np.zeros((len(group3), 4, 4))
        group[:, :3, :3] = group3
        group[:, 3, 3] = 1.0
    else:
        group = np.array(group3)
    return Alignment(centre=centre, frame=frame, group=group, mode=used_mode, principal_values=values)


def _use_landmarks(points: np.ndarray, *, space: str, landmarks: dict, mode: str) -> bool:
    """Whether `align` takes the landmark frame, once the points, space, mode and landmarks are checked."""
    if mode not in ALIGNMENT_MODES:
        raise FacescanError(f"unknown alignment mode {mode!r}; expected one of {ALIGNMENT_MODES}")
    if space not in ("r3", "s3"):
        raise FacescanError(f"alignment is defined for 'r3' and 's3' canonical forms, not {space!r}")
    k = 3 if space == "r3" else 4
    if points.ndim != 2 or points.shape[1] != k or len(points) < 4:
        raise FacescanError(f"a {space} form needs (n >= 4, {k}) points, got {points.shape}")
    have_landmarks = "nose_tip" in landmarks and "sellion" in landmarks
    if mode == "landmarks" and not have_landmarks:
        raise FacescanError("landmark alignment needs 'nose_tip' and 'sellion' in form.landmarks; "
                            f"got {sorted(landmarks)} (use mode='pca' for forms without landmarks)")
    use_landmarks = have_landmarks and mode != "pca"
    for name in ("nose_tip", "sellion") if use_landmarks else ():
        if not 0 <= landmarks[name] < len(points):
            raise FacescanError(f"landmark {name} = {landmarks[name]} is not a point index (form has {len(points)} points)")
    return use_landmarks


def _face_space(samples: np.ndarray, weights: np.ndarray, space: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """The centre, the (3, k) rows spanning the 3D space the face frame is chosen in, and the 4th axis of an S^3 form.

    R^3: the weighted centroid, the identity, no 4th axis. S^3: the origin (sphere isometries fix it),
    the orthogonal complement of the mean direction, and that direction.
    """
    if space == "r3":
        return weights @ samples, np.eye(3), None
    mean = weights @ samples
    if np.linalg.norm(mean) < 1e-9:
        raise FacescanError("S^3 form has zero mean direction: it is not a cap on the sphere")
    extra_axis = mean / np.linalg.norm(mean)
    basis = np.linalg.svd(np.eye(4) - np.outer(extra_axis, extra_axis))[0][:, :3].T  # (3, 4) complement
    return np.zeros(4), basis, extra_axis


def align_form(form, *, mode: str = "auto", area_weighted: bool = True) -> Alignment:
    """`align` applied to a `CanonicalForm` (its points, faces, space and landmarks)."""
    return align(form.points, faces=form.faces, space=form.space, landmarks=form.landmarks, mode=mode,
                 area_weighted=area_weighted)


def random_isometry(dim: int, rng: np.random.Generator, *, reflect: bool = False,
                    translation_scale: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A random orthogonal matrix (det -1 if `reflect`) and translation (mm): for tests and checks."""
    q, r = np.linalg.qr(rng.normal(size=(dim, dim)))
    q = q * np.sign(np.diag(r))
    if (np.linalg.det(q) < 0) != reflect:
        q[:, 0] = -q[:, 0]
    return q, rng.normal(scale=translation_scale, size=dim)
