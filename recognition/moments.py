"""Moment signatures of aligned canonical forms (paper eq. 5-7) and their ambiguity-aware dissimilarity.

Point moments (eq. 6) ``mu_p = sum_i prod_k x_ik^p_k`` and mesh moments (eq. 7)
``mu_p = sum_t s_t prod_k xbar_tk^p_k`` (triangle areas s_t and centroids xbar_t) are taken of the
form in its reference frame (`facescan.recognition.alignment`), for every exponent vector with
``min_order <= |p| <= order``; the dissimilarity is eq. 5, ``sum_p (mu_p - mu'_p)^2``, minimized
over the frame's ambiguity group.

Choices, each an option (defaults in `MomentOptions`):

- ``density`` ('mean'): point moments are divided by N and mesh moments by the total area, i.e.
  moments of the sampling density rather than sums. The paper sums over its fixed N; dividing
  makes the signature independent of how many points the crop was resampled to (resampling
  invariance), and for a fixed N it differs from the paper only by a constant factor. Scale is
  **not** normalized away: size carries identity. ``density='sum'`` gives the paper's sums.
- ``unit`` (mm): moments of order |p| are divided by ``unit**|p|`` so that orders are comparable
  (with unit = 1 mm, eq. 5 is dominated by the highest order, whose values are ~50^P larger).
  A linear rescaling keeps eq. 5's form; unit = 1 is the paper's literal choice.
- Orders 0 and 1 are constants after alignment (1 and ~0); ``min_order`` = 2 drops them.

Signed permutations act on moments without recomputing them: if ``y = Q x`` with
``y_k = s_k x_{pi(k)}``, then ``mu^y_p = (prod_k s_k^{p_k}) mu^x_{q}`` with ``q_{pi(k)} = p_k``.
So one moment vector per face suffices and the minimum over 48 (or 2) frames costs one
gather per frame.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, asdict
from functools import lru_cache

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.alignment import Alignment, align, triangle_areas_and_centroids

DENSITIES = ("mean", "sum")


@dataclass(frozen=True)
class MomentOptions:
    """Parameters of a moment signature (all JSON-serialisable; stored in Signature.meta)."""

    order: int = 4
    min_order: int = 2
    mesh: bool = True            # eq. 7 (triangle areas and centroids) rather than eq. 6 (points)
    density: str = "mean"
    unit: float = 10.0           # mm; order-p moments divided by unit**p
    alignment: str = "auto"      # see facescan.recognition.alignment.align
    area_weighted_alignment: bool = True

    def validate(self) -> "MomentOptions":
        if not (isinstance(self.order, int) and 1 <= self.order <= 12):
            raise FacescanError(f"moment order must be an integer in 1..12, got {self.order!r}")
        if not 0 <= self.min_order <= self.order:
            raise FacescanError(f"min_order must be in 0..order ({self.order}), got {self.min_order}")
        if self.density not in DENSITIES:
            raise FacescanError(f"moment density must be one of {DENSITIES}, got {self.density!r}")
        if not self.unit > 0:
            raise FacescanError(f"moment unit must be > 0 mm, got {self.unit}")
        return self


@lru_cache(maxsize=32)
def exponents(dim: int, order: int, min_order: int = 0) -> np.ndarray:
    """Exponent vectors (K, dim) int64 with min_order <= sum <= order, sorted by total order then lexicographically."""
    rows = [p for total in range(min_order, order + 1)
            for p in sorted(itertools.product(range(total + 1), repeat=dim), reverse=True) if sum(p) == total]
    out = np.array(rows, dtype=np.int64).reshape(-1, dim)
    out.setflags(write=False)
    return out


def monomials(coords: np.ndarray, exps: np.ndarray) -> np.ndarray:
    """Values (n, K) of the monomials prod_k x_k^p_k for coordinates (n, dim) and exponents (K, dim).

    Built from a table of coordinate powers (n, dim, order+1), so the cost is n*K*dim multiplications.
    """
    order = int(exps.max()) if exps.size else 0
    powers = np.empty((len(coords), coords.shape[1], order + 1))
    powers[:, :, 0] = 1.0
    for p in range(1, order + 1):
        powers[:, :, p] = powers[:, :, p - 1] * coords
    out = np.ones((len(coords), len(exps)))
    for k in range(coords.shape[1]):
        out *= powers[:, k, exps[:, k]]
    return out


def point_moments(points: np.ndarray, exps: np.ndarray, *, density: str = "mean") -> np.ndarray:
    """Eq. 6: moments (K,) of a point cloud (n, dim) for exponents (K, dim); 'mean' divides by n."""
    m = monomials(points, exps).sum(0)
    return m / len(points) if density == "mean" else m


def mesh_moments(points: np.ndarray, faces: np.ndarray, exps: np.ndarray, *, density: str = "mean") -> np.ndarray:
    """Eq. 7: area-weighted moments (K,) of triangle centroids; 'mean' divides by the total area."""
    areas, centroids = triangle_areas_and_centroids(points, faces)
    m = areas @ monomials(centroids, exps)
    return m / areas.sum() if density == "mean" else m


@lru_cache(maxsize=64)
def _group_action(dim: int, order: int, min_order: int, group_key: bytes, n_group: int) -> tuple[np.ndarray, np.ndarray]:
    """(g, K) gather indices and signs implementing each signed permutation on a moment vector."""
    group = np.frombuffer(group_key, dtype=np.float64).reshape(n_group, dim, dim)
    exps = exponents(dim, order, min_order)
    lookup = {tuple(p): i for i, p in enumerate(exps)}
    index = np.empty((n_group, len(exps)), dtype=np.int64)
    signs = np.empty((n_group, len(exps)))
    for g, q in enumerate(group):
        perm = np.abs(q).argmax(1)          # y_k = s_k x_perm[k]
        s = q[np.arange(dim), perm]
        for i, p in enumerate(exps):
            src = np.zeros(dim, dtype=np.int64)
            src[perm] = p
            index[g, i] = lookup[tuple(src)]
            signs[g, i] = np.prod(s ** p)
    return index, signs


def moment_orbit(moments: np.ndarray, group: np.ndarray, *, dim: int, order: int, min_order: int) -> np.ndarray:
    """The moment vectors (g, K) of the form under every frame change in `group` (g, dim, dim)."""
    group = np.ascontiguousarray(group, dtype=np.float64)
    index, signs = _group_action(dim, order, min_order, group.tobytes(), len(group))
    return moments[index] * signs


def moment_signature(points: np.ndarray, faces: np.ndarray | None, *, space: str = "r3", landmarks: dict | None = None,
                     options: MomentOptions = MomentOptions()) -> tuple[np.ndarray, Alignment]:
    """Moment vector (K,) of a canonical form in its reference frame, and the alignment used.

    Parameters
    ----------
    points : (n, 3) float64 (R^3) or (n, 4) float64 (S^3, R^4 coordinates), mm
    faces : (m, 3) int64 or None (required when ``options.mesh``)
    space : {'r3', 's3'}
    landmarks : dict name -> point index, optional (see `facescan.recognition.alignment.align`)
    options : MomentOptions

    Returns
    -------
    moments : (K,) float64, scaled by unit**-|p| (dimensionless)
    alignment : Alignment (its group is what `moment_dissimilarity` minimizes over)
    """
    options.validate()
    if options.mesh and (faces is None or len(faces) == 0):
        raise FacescanError("mesh moments (eq. 7) need the form's triangles; the form has none "
                            "(use point moments, options.mesh=False)")
    alignment = align(points, faces=faces, space=space, landmarks=landmarks, mode=options.alignment,
                      area_weighted=options.area_weighted_alignment)
    aligned = alignment.apply(points)
    if space == "s3":
        # The 4th axis is the form's mean direction, |x| = R: its raw powers are ~R^p and would
        # swamp every other moment, so it is shifted by its mean (a fixed function of the aligned
        # form, so still an isometry invariant; the mean itself, ~R cos(extent), is dropped with
        # the order-1 moments when min_order >= 2, the spread it reflects stays in order 2).
        aligned[:, 3] -= aligned[:, 3].mean()
    exps = exponents(points.shape[1], options.order, options.min_order)
    if options.mesh:
        m = mesh_moments(aligned, faces, exps, density=options.density)
    else:
        m = point_moments(aligned, exps, density=options.density)
    m = m / options.unit ** exps.sum(1)
    return m, alignment


def moment_dissimilarity(a: np.ndarray, b: np.ndarray, group: np.ndarray, *, dim: int, order: int,
                         min_order: int) -> float:
    """Eq. 5 minimized over the ambiguity group: ``min_Q sum_p (a_p - (Q b)_p)^2``."""
    orbit = moment_orbit(b, group, dim=dim, order=order, min_order=min_order)
    return float(((orbit - a) ** 2).sum(1).min())


def options_meta(options: MomentOptions) -> dict:
    return asdict(options)
