"""Sensor and projector models around the linear render: what a real camera and projector add to the light.

`ProjectorResponse` turns an ideal pattern (values in [0, 1] per projector
pixel) into the irradiance image the projector really throws: a black level
(light leaking through a "black" pixel), a response curve (gamma) and lens
blur over the pixel grid, optionally at a finer texel grid than the
projector's pixels so the blur and the pixels' edges are resolved.

`CameraModel` turns linear radiance (as `facescan.sim.mitsuba_rig` renders it) into
digital numbers: exposure to electrons, shot noise (Gaussian with the Poisson
variance, or exact Poisson), read noise, clipping at full well, an optional
gamma curve and quantization to 8-16 bits. Frames are stored in 16-bit PNGs
holding the raw code values 0 .. 2**bit_depth - 1. Everything random comes
from a `numpy.random.Generator` seeded by the caller, so a scan reproduces.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from facescan.errors import FacescanError


@dataclass(frozen=True)
class ProjectorResponse:
    """How a projector renders an ideal pattern.

    Attributes
    ----------
    black_level : float
        Relative irradiance of a pixel driven at 0 (contrast ratio 1 / black_level), in [0, 0.5).
    gamma : float
        Response exponent: irradiance = black + (1 - black) * value ** gamma (1.0 = linearized projector).
    blur_px : float
        Standard deviation of the lens blur, projector pixels (0 = crisp).
    supersample : int
        Texels per projector pixel per axis in the emitted image (1 - 8); blur needs >= 2
        to be resolved, otherwise the blur is applied on the pixel grid.
    """

    black_level: float = 0.0
    gamma: float = 1.0
    blur_px: float = 0.0
    supersample: int = 1

    def __post_init__(self):
        if not 0.0 <= self.black_level < 0.5:
            raise FacescanError(f"projector black level must be in [0, 0.5), got {self.black_level}")
        if not 0.2 <= self.gamma <= 5.0:
            raise FacescanError(f"projector gamma must be in [0.2, 5], got {self.gamma}")
        if not 0.0 <= self.blur_px <= 20.0:
            raise FacescanError(f"projector blur must be 0-20 px, got {self.blur_px}")
        if int(self.supersample) != self.supersample or not 1 <= self.supersample <= 8:
            raise FacescanError(f"projector supersample must be an integer 1-8, got {self.supersample}")

    def emit(self, pattern: np.ndarray) -> np.ndarray:
        """The emitted irradiance image of one pattern.

        Parameters
        ----------
        pattern : (Hp, Wp) float in [0, 1] (values outside are clipped)

        Returns
        -------
        (Hp * s, Wp * s) float32, relative irradiance (1 = full white), s = `supersample`.
        For a pattern constant along rows or columns (Gray code, phase shift)
        this is a read-only broadcast view of the 1-D profile.
        """
        pattern = np.asarray(pattern, dtype=np.float32)
        if pattern.ndim != 2:
            raise FacescanError(f"a projector pattern must be a 2-D (Hp, Wp) image, got shape {pattern.shape}")
        Hp, Wp = pattern.shape
        s = int(self.supersample)
        # Separable patterns: work on the 1-D profile, the same numbers at a fraction of the cost.
        if (pattern == pattern[:1]).all():
            profile = self._response(pattern[:1])
            return np.broadcast_to(self._resample(profile, s, axis=1), (Hp * s, Wp * s))
        if (pattern == pattern[:, :1]).all():
            profile = self._response(pattern[:, :1])
            return np.broadcast_to(self._resample(profile, s, axis=0), (Hp * s, Wp * s))
        values = self._response(pattern)
        if s > 1:
            values = np.repeat(np.repeat(values, s, axis=0), s, axis=1)
        if self.blur_px > 0:
            values = gaussian_blur(values, self.blur_px * s)
        return np.ascontiguousarray(values, dtype=np.float32)

    def _response(self, values: np.ndarray) -> np.ndarray:
        """Black level and response curve, elementwise (float32)."""
        values = np.clip(values, 0.0, 1.0)
        if self.gamma != 1.0:
            values = values ** np.float32(self.gamma)
        if self.black_level:
            values = np.float32(self.black_level) + np.float32(1.0 - self.black_level) * values
        return values.astype(np.float32)

    def _resample(self, profile: np.ndarray, s: int, *, axis: int) -> np.ndarray:
        """A (1, n) or (n, 1) profile supersampled by `s` along `axis` and blurred (1-D Gaussian)."""
        if s > 1:
            profile = np.repeat(profile, s, axis=axis)
        if self.blur_px > 0:
            flat = profile.reshape(1, -1) if axis == 1 else profile.reshape(-1, 1)
            blurred = gaussian_blur(np.ascontiguousarray(flat), self.blur_px * s, axes=(axis,))
            profile = blurred.reshape(profile.shape)
        return profile.astype(np.float32)

    def to_dict(self) -> dict:
        return asdict(self)


def gaussian_blur(image: np.ndarray, sigma: float, *, axes=(0, 1)) -> np.ndarray:
    """(h, w) float32 image blurred by a Gaussian of `sigma` px along `axes`, borders replicated."""
    import cv2

    radius = max(1, int(np.ceil(4.0 * sigma)))
    x = np.arange(-radius, radius + 1, dtype=np.float64)
    kernel = np.exp(-0.5 * (x / sigma) ** 2)
    kernel = (kernel / kernel.sum()).astype(np.float32)
    identity = np.ones(1, np.float32)
    kx = kernel if 1 in axes else identity
    ky = kernel if 0 in axes else identity
    return cv2.sepFilter2D(np.asarray(image, np.float32), -1, kx, ky, borderType=cv2.BORDER_REPLICATE)


@dataclass(frozen=True)
class CameraModel:
    """A monochrome machine-vision camera.

    Attributes
    ----------
    bit_depth : int
        ADC resolution, 8-16 bits; code values 0 .. 2**bit_depth - 1.
    exposure : float
        Fraction of full well reached by radiance 1.0 (white on albedo 1 facing the projector).
    full_well_e : float
        Electrons at saturation (sets the shot noise: SNR at full well = sqrt(full_well_e)).
    read_noise_e : float
        Read noise standard deviation, electrons.
    black_offset_dn : float
        Code value of a dark pixel (the ADC pedestal), DN.
    gamma : float
        Output curve exponent: code = max * (signal / full) ** (1 / gamma); 1.0 = linear output.
    exact_poisson : bool
        Draw shot noise from a Poisson distribution instead of its Gaussian approximation (slower).
    """

    bit_depth: int = 10
    exposure: float = 1.2
    full_well_e: float = 12000.0
    read_noise_e: float = 6.0
    black_offset_dn: float = 0.0
    gamma: float = 1.0
    exact_poisson: bool = False

    def __post_init__(self):
        if int(self.bit_depth) != self.bit_depth or not 8 <= self.bit_depth <= 16:
            raise FacescanError(f"camera bit depth must be an integer 8-16, got {self.bit_depth}")
        if not 0.0 < self.exposure <= 100.0:
            raise FacescanError(f"camera exposure must be in (0, 100], got {self.exposure}")
        if not 10.0 <= self.full_well_e <= 1e7:
            raise FacescanError(f"camera full well must be 10 - 1e7 electrons, got {self.full_well_e}")
        if not 0.0 <= self.read_noise_e <= 1000.0:
            raise FacescanError(f"camera read noise must be 0-1000 electrons, got {self.read_noise_e}")
        if not 0.0 <= self.black_offset_dn < self.max_code / 4:
            raise FacescanError(f"camera black offset must be in [0, {self.max_code / 4:.0f}) DN, got {self.black_offset_dn}")
        if not 0.2 <= self.gamma <= 5.0:
            raise FacescanError(f"camera gamma must be in [0.2, 5], got {self.gamma}")

    @property
    def max_code(self) -> int:
        return (1 << int(self.bit_depth)) - 1

    @property
    def dn_per_electron(self) -> float:
        """Gain of the linear output (gamma 1), DN per electron."""
        return (self.max_code - self.black_offset_dn) / self.full_well_e

    def electrons(self, radiance: np.ndarray) -> np.ndarray:
        """Expected photo-electrons per pixel for linear `radiance` (any shape), float32."""
        radiance = np.asarray(radiance, dtype=np.float32)
        return np.maximum(radiance, 0.0) * np.float32(self.exposure * self.full_well_e)

    def capture(self, radiance: np.ndarray, *, rng: np.random.Generator) -> np.ndarray:
        """Noisy, quantized frames from linear radiance.

        Parameters
        ----------
        radiance : (..., H, W) float, linear, >= 0
        rng : numpy.random.Generator

        Returns
        -------
        (..., H, W) uint16 code values in 0 .. 2**bit_depth - 1
        """
        radiance = np.asarray(radiance, dtype=np.float32)
        if not np.isfinite(radiance).all():
            raise FacescanError("the rendered radiance holds NaN or infinite values")
        mean_e = self.electrons(radiance)
        read_variance = np.float32(self.read_noise_e ** 2)
        if self.exact_poisson:
            signal = rng.poisson(mean_e).astype(np.float32)
            if self.read_noise_e:
                signal += np.float32(self.read_noise_e) * rng.standard_normal(mean_e.shape, dtype=np.float32)
        else:
            # Shot and read noise are independent Gaussians here, so their sum is one Gaussian of the summed
            # variance: one draw per pixel instead of two (the draws are most of a frame's cost).
            signal = mean_e + np.sqrt(mean_e + read_variance) * rng.standard_normal(mean_e.shape, dtype=np.float32)
        return self.quantize(signal)

    def quantize(self, electrons: np.ndarray) -> np.ndarray:
        """Code values (uint16) of (noisy) electron counts: clip at full well, output curve, ADC rounding."""
        fraction = np.clip(np.asarray(electrons, dtype=np.float32) / np.float32(self.full_well_e), 0.0, 1.0)
        if self.gamma != 1.0:
            fraction = fraction ** np.float32(1.0 / self.gamma)
        span = np.float32(self.max_code - self.black_offset_dn)
        codes = np.rint(np.float32(self.black_offset_dn) + fraction * span)
        return np.clip(codes, 0, self.max_code).astype(np.uint16)

    def noise_std_dn(self, radiance: np.ndarray) -> np.ndarray:
        """Predicted standard deviation of the code value at `radiance` (linear output, before clipping), DN."""
        e = self.electrons(radiance).astype(np.float64)
        return np.sqrt(e + self.read_noise_e ** 2 + 1.0 / 12.0 / self.dn_per_electron ** 2) * self.dn_per_electron

    def to_linear(self, codes: np.ndarray) -> np.ndarray:
        """Code values back to the fraction of full well (float32), undoing offset and gamma."""
        span = np.float32(self.max_code - self.black_offset_dn)
        fraction = np.clip((np.asarray(codes, dtype=np.float32) - np.float32(self.black_offset_dn)) / span, 0, 1)
        if self.gamma != 1.0:
            fraction = fraction ** np.float32(self.gamma)
        return fraction

    def to_dict(self) -> dict:
        return asdict(self)
