"""Spherical harmonic transform on a Gauss-Legendre grid and the paper's SH signatures (eq. 17-19, 23).

Conventions
-----------
Points on the unit sphere are (colatitude theta in [0, pi] from the north pole +z, azimuth phi
in [0, 2 pi)); the paper's elevation is ``pi/2 - theta``, which changes nothing below.
``Y_lm(theta, phi) = Nbar_lm P_l^m(cos theta) e^{i m phi}`` orthonormal on the unit sphere
(Condon-Shortley phase; magnitudes do not depend on it). For a real image
``a_{l,-m} = (-1)^m conj(a_{l,m})``, so only m >= 0 is stored: ``alm`` is (L+1, L+1) complex with
``alm[l, m]`` for m <= l and zeros above the diagonal.

Quadrature: ``nlat`` Gauss-Legendre nodes in cos(theta) and ``nlon`` equispaced azimuths. With
nlat >= L+1 and nlon >= 2L+1 the analysis of a function band-limited to L is exact; a finer grid
(the default oversamples by 2) integrates a non-band-limited canonical image more accurately.

Signatures
----------
- `alm_magnitudes`: ``c_lm = |a_lm|`` (eq. 17-19), invariant to rotation about the pole and to
  reflection about a plane through it. Stored for m >= 0 with the m > 0 entries multiplied by
  sqrt(2), so that the squared Euclidean distance of two stored vectors *is* eq. 19 summed over
  all |m| <= l (the printed "|m| <= 0" is an OCR slip): ``sum_l sum_{|m|<=l} (c_lm - c'_lm)^2``.
- `band_energies`: ``c_l = ||a_l|| = (sum_{|m|<=l} |a_lm|^2)^(1/2)`` (eq. 23), invariant to every
  rotation and reflection of the sphere.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.special import roots_legendre

from facescan.errors import FacescanError

MAX_BAND_LIMIT = 512


@dataclass(frozen=True)
class SphereGrid:
    """A Gauss-Legendre grid on the unit sphere.

    Attributes
    ----------
    theta : (nlat,) float64, rad, colatitude, increasing from near the north pole
    phi : (nlon,) float64, rad, azimuth ``2 pi j / nlon``
    weights : (nlat,) float64, Gauss-Legendre weights in cos(theta) (sum 2)
    """

    theta: np.ndarray
    phi: np.ndarray
    weights: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return len(self.theta), len(self.phi)

    def directions(self) -> np.ndarray:
        """Unit vectors (nlat, nlon, 3) of the grid nodes."""
        st = np.sin(self.theta)[:, None]
        return np.stack([st * np.cos(self.phi), st * np.sin(self.phi),
                         np.broadcast_to(np.cos(self.theta)[:, None], (len(self.theta), len(self.phi)))], axis=-1)


@lru_cache(maxsize=16)
def gauss_legendre_grid(nlat: int, nlon: int) -> SphereGrid:
    """The grid with `nlat` Gauss-Legendre colatitudes and `nlon` azimuths."""
    if nlat < 1 or nlon < 1:
        raise FacescanError(f"a sphere grid needs nlat, nlon >= 1, got {nlat}, {nlon}")
    x, w = roots_legendre(nlat)
    order = np.argsort(-x)  # north pole first
    grid = SphereGrid(theta=np.arccos(x[order]), phi=2 * np.pi * np.arange(nlon) / nlon, weights=w[order])
    for a in (grid.theta, grid.phi, grid.weights):
        a.setflags(write=False)
    return grid


def legendre_table(band_limit: int, x: np.ndarray) -> np.ndarray:
    """Orthonormalized associated Legendre values (L+1, L+1, len(x)): ``[l, m] = Nbar_lm P_l^m(x)`` for m <= l.

    Standard stable three-term recurrence in l for each m, started from the sectoral values;
    zero for m > l. ``2 pi * sum_x w(x) table[l, m] table[l', m] = delta_ll'`` on a Gauss grid.
    """
    L = band_limit
    x = np.asarray(x, dtype=np.float64)
    s = np.sqrt(np.maximum(1.0 - x * x, 0.0))
    table = np.zeros((L + 1, L + 1, len(x)))
    sectoral = np.full(len(x), 1.0 / np.sqrt(4 * np.pi))
    for m in range(L + 1):
        if m > 0:
            sectoral = -np.sqrt((2 * m + 1) / (2 * m)) * s * sectoral
        table[m, m] = sectoral
        if m + 1 <= L:
            table[m + 1, m] = np.sqrt(2 * m + 3) * x * sectoral
        for l in range(m + 2, L + 1):
            a = np.sqrt((4 * l * l - 1) / (l * l - m * m))
            b = np.sqrt(((l - 1) ** 2 - m * m) / (4 * (l - 1) ** 2 - 1))
            table[l, m] = a * (x * table[l - 1, m] - b * table[l - 2, m])
    return table


@dataclass(frozen=True)
class SHTransform:
    """Forward and inverse real-image spherical harmonic transform for one band limit and grid.

    Build with `sh_transform(band_limit, ...)` (cached): the Legendre table is computed once.
    """

    band_limit: int
    grid: SphereGrid
    table: np.ndarray  # (L+1 [m], L+1 [l], nlat): m-major so each m is one contiguous matrix product

    def analyze(self, image: np.ndarray) -> np.ndarray:
        """Coefficients alm (L+1, L+1) complex128 (m >= 0; eq. 17) of a real image (nlat, nlon) on the grid."""
        image = np.asarray(image, dtype=np.float64)
        if image.shape != self.grid.shape:
            raise FacescanError(f"image must be on the transform's grid {self.grid.shape}, got {image.shape}")
        L = self.band_limit
        nlon = self.grid.shape[1]
        # e^{-i m phi} integral over phi by FFT: (2 pi / nlon) * F_m per ring
        rings = np.fft.rfft(image, axis=1)[:, : L + 1] * (2 * np.pi / nlon)
        weighted = (rings * self.grid.weights[:, None]).T  # (L+1 [m], nlat) complex
        parts = np.stack([weighted.real, weighted.imag], axis=-1)  # real matmuls: no complex copy of the table
        out = np.matmul(self.table, parts)  # (m, l, 2)
        return (out[..., 0] + 1j * out[..., 1]).T  # (l, m)

    def synthesize(self, alm: np.ndarray) -> np.ndarray:
        """Real image (nlat, nlon) from coefficients alm (L+1, L+1) (m >= 0 half of a real function)."""
        L = self.band_limit
        alm = np.asarray(alm)
        if alm.shape != (L + 1, L + 1):
            raise FacescanError(f"alm must be ({L + 1}, {L + 1}), got {alm.shape}")
        nlon = self.grid.shape[1]
        parts = np.stack([alm.real.T, alm.imag.T], axis=-1)  # (m, l, 2)
        out = np.matmul(self.table.transpose(0, 2, 1), parts)  # (m, nlat, 2): sum_l a_lm P_lm
        rings = (out[..., 0] + 1j * out[..., 1]).T
        spectrum = np.zeros((rings.shape[0], nlon // 2 + 1), dtype=complex)
        spectrum[:, : L + 1] = rings
        # irfft of the m >= 0 half gives sum_m (a_m e^{im phi} + conj) / nlon; the m = 0 term is counted once
        return np.fft.irfft(spectrum * nlon, n=nlon, axis=1)


@lru_cache(maxsize=8)
def sh_transform(band_limit: int, *, nlat: int | None = None, nlon: int | None = None) -> SHTransform:
    """The transform at band limit L on a Gauss-Legendre grid (default nlat = 2(L+1), nlon = 2 nlat)."""
    if not (isinstance(band_limit, int) and 0 <= band_limit <= MAX_BAND_LIMIT):
        raise FacescanError(f"band limit must be an integer in 0..{MAX_BAND_LIMIT}, got {band_limit!r}")
    nlat = 2 * (band_limit + 1) if nlat is None else int(nlat)
    nlon = 2 * nlat if nlon is None else int(nlon)
    if nlat < band_limit + 1 or nlon < 2 * band_limit + 1:
        raise FacescanError(f"grid {nlat}x{nlon} is too coarse for band limit {band_limit}: "
                            f"need nlat >= {band_limit + 1} and nlon >= {2 * band_limit + 1}")
    grid = gauss_legendre_grid(nlat, nlon)
    table = np.ascontiguousarray(legendre_table(band_limit, np.cos(grid.theta)).transpose(1, 0, 2))
    table.setflags(write=False)
    return SHTransform(band_limit=band_limit, grid=grid, table=table)


def evaluate(alm: np.ndarray, theta: np.ndarray, phi: np.ndarray) -> np.ndarray:
    """The real function with coefficients alm (L+1, L+1) at arbitrary points (theta, phi) of equal shape."""
    alm = np.asarray(alm)
    L = alm.shape[0] - 1
    theta, phi = np.broadcast_arrays(np.asarray(theta, dtype=np.float64), np.asarray(phi, dtype=np.float64))
    table = legendre_table(L, np.cos(theta.ravel()))  # (L+1, L+1, n)
    per_m = np.einsum("lmn,lm->nm", table, alm)        # (n, L+1)
    m = np.arange(L + 1)
    phase = np.exp(1j * np.outer(phi.ravel(), m))
    factor = np.where(m == 0, 1.0, 2.0)
    return (factor * (per_m * phase).real).sum(1).reshape(theta.shape)


def _triangle_mask(L: int) -> np.ndarray:
    return np.tril(np.ones((L + 1, L + 1), dtype=bool))


def alm_magnitudes(alm: np.ndarray) -> np.ndarray:
    """Eq. 17-19 signature: |a_lm| for m <= l, m > 0 entries scaled by sqrt(2) ((L+1)(L+2)/2,) float64.

    The squared Euclidean distance of two such vectors equals eq. 19 summed over all |m| <= l.
    """
    alm = np.asarray(alm)
    L = alm.shape[0] - 1
    weight = np.where(np.arange(L + 1) == 0, 1.0, np.sqrt(2.0))[None, :]
    return (np.abs(alm) * weight)[_triangle_mask(L)]


def band_energies(alm: np.ndarray) -> np.ndarray:
    """Eq. 23 signature: ||a_l|| over |m| <= l, (L+1,) float64."""
    alm = np.asarray(alm)
    L = alm.shape[0] - 1
    power = np.abs(alm) ** 2
    power[:, 1:] *= 2.0  # the m < 0 half has the same magnitudes for a real image
    return np.sqrt((power * _triangle_mask(L)).sum(1))


def sh_dissimilarity(a: np.ndarray, b: np.ndarray) -> float:
    """Eq. 19: squared Euclidean distance of two SH signatures (as the paper writes it, no square root)."""
    return float(((np.asarray(a) - np.asarray(b)) ** 2).sum())
