"""Coded-light decoding: from a camera frame stack to the projector pixel each camera pixel sees.

`decode(frames, spec)` is vectorized over the image (numpy, no per-pixel
Python loop). Per axis (columns, then rows if coded):

1. Shadow test: white - black must exceed `min_shadow` (the projector reaches the pixel).
2. Gray bits: bit k = pattern_k > inverse_k; its contrast |pattern_k - inverse_k|
   must exceed ``max(min_contrast, noise_k * sigma)`` where sigma is the noise of
   a pattern-inverse difference, estimated from the data itself: on lit pixels
   pattern + inverse = white + black exactly for any linear optics (blur
   included), so the spread of that sum is pure noise.
   With phase shifting one weak bit is tolerated: only one Gray bit changes at a
   stripe border, a weak bit is a border bit, and a border error is off by one
   stripe, which the phase repairs.
3. Phase (if projected): phi = atan2(sum I_n sin(2 pi n / N), sum I_n cos(2 pi n / N)),
   modulation B = (2 / N) |sum I_n e^(i 2 pi n / N)| must exceed both
   ``min_modulation * (white - black) / 2`` and the noise floor. The period index
   comes from the Gray code, ``n = round((x_gray - P phi / 2 pi) / P)`` (see
   `facescan.acquisition.patterns` for why P = 2 * stripe makes that robust), so
   off-by-one Gray stripes at borders are fixed by the phase; a pixel whose Gray
   and phase estimates disagree by more than `max_gray_phase_residual` stripes
   is rejected.
4. Isolated outliers: a pixel needs at least `min_neighbours` of its 8
   neighbours valid and within `outlier_tol_px` projector pixels of it.

Coordinates follow OpenCV: projector pixel centres at integers. Gray code alone
gives the stripe centre (for stripe 1: the integer column that OpenCV's
``GrayCodePattern.getProjPixel`` returns); with phase the coordinate is sub-pixel.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numba
import numpy as np

from facescan.acquisition.patterns import PatternSpec, gray_decode
from facescan.errors import FacescanError

# Bits of `Decoded.diagnostics['reason']`: why a pixel is invalid (0 = valid).
REASON_SHADOW = 1          # white - black too small: not lit by the projector
REASON_CONTRAST = 2        # a Gray pair (pattern vs inverse) indistinguishable from noise
REASON_MODULATION = 4      # phase images too flat
REASON_INCONSISTENT = 8    # Gray code and phase disagree
REASON_RANGE = 16          # decoded outside the projector
REASON_OUTLIER = 32        # disagrees with its neighbours
REASON_NAMES = {REASON_SHADOW: "shadow", REASON_CONTRAST: "contrast", REASON_MODULATION: "modulation",
                REASON_INCONSISTENT: "gray_phase_inconsistent", REASON_RANGE: "out_of_range",
                REASON_OUTLIER: "outlier"}


@dataclass
class Decoded:
    """Per-camera-pixel projector coordinates.

    Attributes
    ----------
    proj_x, proj_y : (H, W) float32
        Projector column and row, px (pixel centres at integers), NaN where
        invalid on that axis; proj_y is all NaN if the rows were not coded.
    valid : (H, W) bool
        Column decoded, and row decoded too when the spec codes rows.
    valid_x, valid_y : (H, W) bool
        Per axis (valid_y all False without row code).
    texture : (H, W) float32
        Linear intensity in [0, 1] (the white frame, by default).
    spec : PatternSpec
    diagnostics : dict
        'shadow' (H, W) white - black; 'contrast_x'/'contrast_y' (H, W) weakest
        Gray pair contrast; with phase 'modulation_x'/'modulation_y' and
        'residual_x'/'residual_y' (Gray minus phase, in stripes) and
        'gray_fixed_x'/'gray_fixed_y' (the phase moved the Gray stripe);
        'reason' (H, W) uint8 bit mask (REASON_*); 'noise_sigma' (float, one
        frame's noise); 'contrast_threshold'; 'counts' {reason name: pixels}.
    """

    proj_x: np.ndarray
    proj_y: np.ndarray
    valid: np.ndarray
    valid_x: np.ndarray
    valid_y: np.ndarray
    texture: np.ndarray
    spec: PatternSpec
    diagnostics: dict = field(default_factory=dict)

    @property
    def valid_fraction(self) -> float:
        return float(self.valid.mean())


def _as_float_frames(frames) -> np.ndarray:
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames.astype(np.float32) / 255.0
    if frames.dtype == np.uint16:
        return frames.astype(np.float32) / 65535.0
    return frames.astype(np.float32, copy=False)


def _subgrid(lit: np.ndarray, max_samples: int):
    step = max(1, int(np.sqrt(lit.size / max_samples)))
    return step, lit[::step, ::step]


def _robust_sigma(values: np.ndarray) -> float:
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def estimate_noise(frames: np.ndarray, spec: PatternSpec, lit: np.ndarray, *, max_samples: int = 20_000) -> float:
    """Standard deviation of one frame's noise on lit pixels, from combinations of frames that cancel the signal.

    The first available of:

    - Gray pairs with white and black: pattern + inverse - white - black is zero
      for linear optics (blur included), so its spread is the noise of four frames;
    - Gray bits against white and black: a pixel inside a stripe equals white or
      black, so the nearer of the two differs from it by noise alone (the median
      over pixels ignores the few on stripe borders);
    - two phase sets (or a phase set and white and black) share the offset: the
      difference of their means is noise;
    - one phase set of N >= 4 steps: its component at twice the fringe frequency is noise.

    Returns 0 without lit pixels or a usable combination.
    """
    # A regular subgrid of pixels is a fair sample and costs no index arrays.
    step, sub = _subgrid(lit, max_samples)
    if not sub.any():
        return 0.0

    def at(k):
        return frames[k, ::step, ::step][sub]

    axes = [a for a in ("columns", "rows") if spec.gray_pairs(a)]
    if spec.references and axes:
        pairs = spec.gray_pairs(axes[0])[:2]
        wb = (frames[spec.white_index, ::step, ::step] + frames[spec.black_index, ::step, ::step])[sub]
        if spec.inverse_frames:
            r = np.concatenate([(frames[i, ::step, ::step] + frames[j, ::step, ::step])[sub] - wb for i, j in pairs])
            return float(1.4826 * np.median(np.abs(r - np.median(r))) / 2.0)
        white, black = at(spec.white_index), at(spec.black_index)
        r = np.concatenate([np.minimum(np.abs(at(i) - white), np.abs(at(i) - black)) for i, _ in pairs])
        return float(np.median(r) / (0.6745 * np.sqrt(2.0)))
    N = spec.phase_steps
    for axis in ("columns", "rows"):
        sets = spec.phase_sets(axis)
        if not sets:
            continue
        mean0 = np.mean([at(k) for k in sets[0][1]], axis=0)
        if len(sets) > 1:
            mean1 = np.mean([at(k) for k in sets[1][1]], axis=0)
            return _robust_sigma(mean0 - mean1) / np.sqrt(2.0 / N)
        if spec.references:
            mid = 0.5 * (at(spec.white_index) + at(spec.black_index))
            return _robust_sigma(mean0 - mid) / np.sqrt(1.0 / N + 0.5)
        if N >= 4:
            w = np.cos(4 * np.pi * np.arange(N) / N)
            r = np.sum([w[n] * at(k) for n, k in enumerate(sets[0][1])], axis=0)
            return _robust_sigma(r) / float(np.sqrt(np.sum(w ** 2)))
    return 0.0


def _chain(spec: PatternSpec, axis: str) -> tuple:
    """(set frame indices (S, N) int64, periods (S,) float64, beat) in unwrapping order: coarsest first, fine last."""
    sets = spec.phase_sets(axis)
    if not sets:
        return np.zeros((0, 0), np.int64), np.zeros(0), False
    if spec.unwrap == "gray":
        ordered = sets[:1]
    else:
        ordered = sorted(sets, key=lambda s: -float(s[0]))
    size = spec.projector_width if axis == "columns" else spec.projector_height
    beat = spec.unwrap == "heterodyne" and float(ordered[0][0]) < size
    return (np.array([s[1] for s in ordered], np.int64), np.array([float(s[0]) for s in ordered], np.float64), beat)


def _axis_numpy(frames, pi, pj, ref, set_idx, periods, use_gray, beat, stripe, size, threshold, rel_contrast,
                tolerated, min_modulation, mod_floor, max_residual, shadow, min_shadow):
    """Reference implementation of one axis (numpy, array at a time); same outputs as `_axis_numba`."""
    H, W = shadow.shape
    nb = len(pi)
    code = np.zeros((H, W), dtype=np.int64)
    weakest = np.full((H, W), np.inf, dtype=np.float32)
    n_weak = np.zeros((H, W), dtype=np.int16)
    for b in range(nb):
        diff = frames[pi[b]] - (frames[pj[b]] if pj[b] >= 0 else ref)
        code <<= 1
        code |= diff > 0
        mag = np.abs(diff)
        np.minimum(weakest, mag, out=weakest)
        n_weak += (mag < threshold) | (mag < np.float32(rel_contrast) * shadow)
    index = gray_decode(code)
    reason = np.where(n_weak <= tolerated, 0, REASON_CONTRAST).astype(np.uint8)
    centre = (index * stripe).astype(np.float32) + np.float32((stripe - 1) / 2)
    modulation = residual = fixed = None
    S = len(periods)
    if S:
        N = set_idx.shape[1]
        fracs, mods = [], []
        for s in range(S):
            Ss = np.zeros((H, W), dtype=np.float32)
            Cs = np.zeros((H, W), dtype=np.float32)
            for n, k in enumerate(set_idx[s]):
                Ss += np.float32(np.sin(2 * np.pi * n / N)) * frames[k]
                Cs += np.float32(np.cos(2 * np.pi * n / N)) * frames[k]
            frac = np.arctan2(Ss, Cs) / np.float32(2 * np.pi)
            fracs.append(np.where(frac < 0, frac + 1, frac))
            mods.append((np.float32(2.0 / N) * np.hypot(Ss, Cs)).astype(np.float32))
        if use_gray:
            coord, start = centre, 0
        else:
            if beat:
                fb = fracs[1] - fracs[0]
                fb = np.where(fb < 0, fb + 1, fb)
                span = periods[0] * periods[1] / (periods[0] - periods[1])
                coord, start = fb * np.float32(span), 0
            else:
                span = periods[0]
                coord, start = fracs[0] * np.float32(span), 1
            coord = np.where(coord >= size - 0.5 + (span - size) / 2, coord - np.float32(span), coord)
        worst = np.zeros((H, W), np.float32)
        res = np.zeros((H, W), np.float32)
        for s in range(start, S):
            P = np.float32(periods[s])
            u_frac = (fracs[s] * P).astype(np.float32)
            new = np.rint((coord - u_frac) / P) * P + u_frac
            res = ((coord - new) / (P / np.float32(2))).astype(np.float32)
            worst = np.maximum(worst, np.abs(res))
            coord = new
        residual = res
        modulation = mods[-1]
        for m in mods:
            reason |= np.where((m >= min_modulation * 0.5 * shadow) & (m >= mod_floor),
                               0, REASON_MODULATION).astype(np.uint8)
        reason |= np.where(worst <= max_residual, 0, REASON_INCONSISTENT).astype(np.uint8)
        fixed = (np.floor((coord + 0.5) / stripe).astype(np.int64) != index) if use_gray else np.zeros((H, W), bool)
    else:
        coord = centre
    coord = coord.astype(np.float32)
    reason |= np.where((coord >= -0.5) & (coord < size - 0.5), 0, REASON_RANGE).astype(np.uint8)
    # Unlit pixels carry only the caller's shadow flag, as in the numba kernel.
    lit = shadow > min_shadow
    reason[~lit] = 0
    coord[~lit] = np.nan
    if modulation is not None:
        modulation[~lit] = 0.0
        residual[~lit] = np.nan
        fixed[~lit] = False
    return coord, reason, weakest, modulation, residual, fixed


def run_in_row_bands(kernel, n_rows: int, *args) -> None:
    """Call ``kernel(r0, r1, *args)`` on row bands in threads (numba kernels compiled with nogil=True).

    Threads over plain `njit(nogil=True)` kernels parallelize as well as
    numba's `parallel=True` here, at a fraction of its compile time (which a
    fresh CI run pays in full).
    """
    n = max(1, min(os.cpu_count() or 1, n_rows // 16 or 1))
    if n == 1:
        kernel(0, n_rows, *args)
        return
    bounds = np.linspace(0, n_rows, n + 1).astype(int)
    with ThreadPoolExecutor(n) as pool:
        for f in [pool.submit(kernel, int(a), int(b), *args) for a, b in zip(bounds[:-1], bounds[1:])]:
            f.result()


@numba.njit(cache=True, inline="always")
def _fast_atan2(y, x):
    """atan2 within 1e-5 rad (Abramowitz & Stegun 4.4.49 on one octant): 2.5e-5 px at a 16 px period.

    np.arctan2 was a third of the decoder's time; this is exact enough by two
    orders of magnitude below the phase noise of any capture.
    """
    ax, ay = abs(x), abs(y)
    big, small = (ax, ay) if ax >= ay else (ay, ax)
    if big == 0.0:
        return 0.0
    a = small / big
    s = a * a
    r = a * (0.9998660 + s * (-0.3302995 + s * (0.1801410 + s * (-0.0851330 + s * 0.0208351))))
    if ay > ax:
        r = 0.5 * np.pi - r
    if x < 0:
        r = np.pi - r
    return -r if y < 0 else r


@numba.njit(cache=True, nogil=True)
def _axis_kernel(r_start, r_stop, frames, pi, pj, ref, set_idx, periods, use_gray, beat, stripe, size, threshold,
                 rel_contrast, tolerated, min_modulation, mod_floor, max_residual, shadow, min_shadow, coord, reason,
                 weakest, modulation, residual, fixed):
    K, H, W = frames.shape
    nb = pi.shape[0]
    S = periods.shape[0]
    N = set_idx.shape[1] if S > 0 else 0
    cs = np.empty(N)
    sn = np.empty(N)
    for n in range(N):
        cs[n] = np.cos(2 * np.pi * n / N)
        sn[n] = np.sin(2 * np.pi * n / N)
    span = 0.0
    start = 0
    if S > 0 and not use_gray:
        if beat:
            span = periods[0] * periods[1] / (periods[0] - periods[1])
        else:
            span = periods[0]
            start = 1
    for r in range(r_start, r_stop):
        code = np.zeros(W, np.int64)
        nweak = np.zeros(W, np.int32)
        weak = np.full(W, np.inf, np.float32)
        # Frame-major inner loops keep memory access contiguous along the row.
        for b in range(nb):
            fa = frames[pi[b], r]
            fb = frames[pj[b], r] if pj[b] >= 0 else ref[r]
            for c in range(W):
                d = fa[c] - fb[c]
                code[c] = (code[c] << 1) | (1 if d > 0 else 0)
                m = abs(d)
                if m < weak[c]:
                    weak[c] = m
                if m < threshold or m < rel_contrast * shadow[r, c]:
                    nweak[c] += 1
        Ssum = np.zeros((S, W))
        Csum = np.zeros((S, W))
        for s in range(S):
            for n in range(N):
                f = frames[set_idx[s, n], r]
                for c in range(W):
                    Ssum[s, c] += sn[n] * f[c]
                    Csum[s, c] += cs[n] * f[c]
        for c in range(W):
            if not shadow[r, c] > min_shadow:
                # Unlit (the caller flags it): skip the costly per-pixel phase arithmetic.
                coord[r, c] = np.nan
                reason[r, c] = 0
                weakest[r, c] = weak[c]
                if S > 0:
                    modulation[r, c] = 0.0
                    residual[r, c] = np.nan
                    fixed[r, c] = False
                continue
            g = code[c]
            shift = 1
            while shift < 63:           # Gray -> binary (prefix XOR)
                g ^= g >> shift
                shift *= 2
            centre = g * stripe + (stripe - 1) / 2.0
            why = 0 if nweak[c] <= tolerated else 2
            x = centre
            if S > 0:
                if not use_gray:
                    if beat:
                        f0 = _fast_atan2(Ssum[0, c], Csum[0, c]) / (2 * np.pi)
                        f1 = _fast_atan2(Ssum[1, c], Csum[1, c]) / (2 * np.pi)
                        fbeat = f1 - f0
                        fbeat -= np.floor(fbeat)
                        x = fbeat * span
                    else:
                        f0 = _fast_atan2(Ssum[0, c], Csum[0, c]) / (2 * np.pi)
                        if f0 < 0:
                            f0 += 1.0
                        x = f0 * span
                    if x >= size - 0.5 + (span - size) / 2.0:
                        x -= span
                worst = 0.0
                res = 0.0
                mod = 0.0
                for s in range(S):
                    mod = 2.0 / N * np.sqrt(Ssum[s, c] * Ssum[s, c] + Csum[s, c] * Csum[s, c])
                    if mod < min_modulation * 0.5 * shadow[r, c] or mod < mod_floor:
                        why |= 4
                    if s < start:
                        continue
                    P = periods[s]
                    frac = _fast_atan2(Ssum[s, c], Csum[s, c]) / (2 * np.pi)
                    if frac < 0:
                        frac += 1.0
                    uf = frac * P
                    xn = np.rint((x - uf) / P) * P + uf
                    res = (x - xn) / (P / 2.0)
                    if abs(res) > worst:
                        worst = abs(res)
                    x = xn
                if worst > max_residual:
                    why |= 8
                modulation[r, c] = mod
                residual[r, c] = res
                fixed[r, c] = (np.floor((x + 0.5) / stripe) != g) if use_gray else False
            if not (x >= -0.5 and x < size - 0.5):
                why |= 16
            coord[r, c] = x
            reason[r, c] = why
            weakest[r, c] = weak[c]


def _axis_numba(frames, pi, pj, ref, set_idx, periods, use_gray, beat, stripe, size, threshold, rel_contrast,
                tolerated, min_modulation, mod_floor, max_residual, shadow, min_shadow):
    """One axis with the fused numba kernel (one pass over the frames)."""
    H, W = shadow.shape
    coord = np.empty((H, W), np.float32)
    reason = np.empty((H, W), np.uint8)
    weakest = np.empty((H, W), np.float32)
    has_phase = len(periods) > 0
    modulation = np.empty((H, W), np.float32) if has_phase else np.empty((1, 1), np.float32)
    residual = np.empty((H, W), np.float32) if has_phase else np.empty((1, 1), np.float32)
    fixed = np.empty((H, W), np.bool_) if has_phase else np.empty((1, 1), np.bool_)
    run_in_row_bands(_axis_kernel, H, frames, pi, pj, ref, set_idx, periods, bool(use_gray), bool(beat), int(stripe),
                     float(size), float(threshold), float(rel_contrast), int(tolerated), float(min_modulation),
                     float(mod_floor), float(max_residual), shadow, float(min_shadow), coord, reason, weakest,
                     modulation, residual, fixed)
    if not has_phase:
        modulation = residual = fixed = None
    return coord, reason, weakest, modulation, residual, fixed


def _neighbour_support(x, valid, tol):
    """Number of 8-neighbours that are valid and within `tol` projector px of the pixel."""
    H, W = valid.shape
    xp = np.pad(np.where(valid, x, np.nan), 1, constant_values=np.nan)
    count = np.zeros((H, W), dtype=np.int8)
    with np.errstate(invalid="ignore"):
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                if dr == 0 and dc == 0:
                    continue
                sl = (slice(1 + dr, 1 + dr + H), slice(1 + dc, 1 + dc + W))
                count += np.abs(xp[sl] - x) <= tol
    return count


def phase_shadow(frames: np.ndarray, spec: PatternSpec) -> np.ndarray:
    """(H, W) float32 stand-in for white - black without reference frames: twice the fine phase set's modulation."""
    axis = "columns" if spec.phase_sets("columns") else "rows"
    idx = spec.phase_indices(axis)
    N = len(idx)
    S = np.zeros(frames.shape[1:], np.float32)
    C = np.zeros(frames.shape[1:], np.float32)
    for n, k in enumerate(idx):
        S += np.float32(np.sin(2 * np.pi * n / N)) * frames[k]
        C += np.float32(np.cos(2 * np.pi * n / N)) * frames[k]
    return (np.float32(4.0 / N) * np.hypot(S, C)).astype(np.float32)


def decode(frames, spec: PatternSpec, *, min_shadow: float = 0.02, min_contrast: float = 0.01,
           noise_k: float = 3.0, min_modulation: float = 0.15, max_gray_phase_residual: float = 0.75,
           outlier_tol_px: float | None = None, min_neighbours: int = 2, texture: str | None = None,
           min_relative_contrast: float | None = None, engine: str = "numba") -> Decoded:
    """Decode a frame stack into projector coordinates (see module docstring for each test).

    Parameters
    ----------
    frames : (K, H, W) float32 in [0, 1] (uint8 / uint16 are scaled)
        Camera images in `spec` order, linear.
    spec : PatternSpec
    min_shadow : float
        Minimum white - black (full scale = 1); without reference frames, twice the phase modulation.
    min_contrast : float
        Minimum |pattern - inverse| regardless of the noise estimate (half of it against white/black).
    noise_k : float
        Gray contrast must exceed noise_k times the noise of a difference of two frames.
    min_modulation : float
        Phase modulation B relative to the full swing (white - black) / 2.
    max_gray_phase_residual : float
        Largest accepted disagreement between a coarse estimate (Gray centre or the longer period) and the
        unwrapped phase, in half periods (stripes for the default code; 0.5 + slack).
    outlier_tol_px : float or None
        Neighbour agreement tolerance, projector px (default: the stripe width or half the phase period,
        whichever is larger, at least 2).
    min_neighbours : int
        Required agreeing neighbours (0 disables the outlier test).
    texture : {'white', 'phase-mean', 'white-minus-black'} or None
        None: 'white', or 'phase-mean' for codes without a white frame.
    min_relative_contrast : float or None
        A Gray bit is weak below this fraction of the local white - black as well
        (default 0 with inverse frames, 0.1 against white and black).
    engine : {'numba', 'numpy'}
        The fused per-pixel kernel (default) or the array-at-a-time reference; same results.

    Returns
    -------
    Decoded
    """
    frames = np.ascontiguousarray(_as_float_frames(frames))
    if frames.ndim != 3 or len(frames) != spec.n_frames:
        raise FacescanError(f"decode needs a (K, H, W) stack with K = {spec.n_frames} for this pattern spec, "
                            f"got shape {frames.shape}")
    if engine not in ("numba", "numpy"):
        raise FacescanError(f"engine must be 'numba' or 'numpy', got {engine!r}")
    if texture is None:
        texture = "white" if spec.references else "phase-mean"
    if texture not in ("white", "phase-mean", "white-minus-black"):
        raise FacescanError(f"texture must be 'white', 'phase-mean' or 'white-minus-black', got {texture!r}")
    if texture == "phase-mean" and not spec.phase_steps:
        raise FacescanError("texture='phase-mean' needs phase-shift frames; this pattern spec has none")
    if texture != "phase-mean" and not spec.references:
        raise FacescanError(f"texture={texture!r} needs the white and black frames; this pattern spec has none: "
                            "use texture='phase-mean'")
    H, W = frames.shape[1:]
    if spec.references:
        white, black = frames[spec.white_index], frames[spec.black_index]
        shadow = white - black
    else:
        white = None
        shadow = phase_shadow(frames, spec)
    lit = shadow > min_shadow
    sigma = estimate_noise(frames, spec, lit)
    reference_gray = spec.gray == "reference"
    if reference_gray:
        # A bit against the mid level swings half as far as against its inverse, and the noise of
        # frame - (white + black) / 2 is sqrt(1.5) sigma instead of sqrt(2) sigma.
        threshold = max(0.5 * min_contrast, noise_k * np.sqrt(1.5) * sigma)
        ref = np.ascontiguousarray(0.5 * (white + black), dtype=np.float32)
    else:
        threshold = max(min_contrast, noise_k * np.sqrt(2.0) * sigma)
        ref = np.empty((1, 1), np.float32)
    rel = float(min_relative_contrast) if min_relative_contrast is not None else (0.1 if reference_gray else 0.0)
    # A wrong period index or Gray stripe moves a pixel by a whole period (or stripe) from its neighbours, while
    # neighbours on a steep surface differ by several projector px: half the fine period (at least the stripe)
    # tells them apart for any code.
    fine_period = spec.period if spec.columns and spec.phase_steps else 0.0
    tol = float(outlier_tol_px) if outlier_tol_px is not None else float(max(2, spec.stripe, fine_period / 2))
    reason = np.where(lit, 0, REASON_SHADOW).astype(np.uint8)
    diagnostics: dict = {"shadow": shadow, "noise_sigma": sigma, "contrast_threshold": float(threshold)}

    coords, valids = {}, {}
    for axis, tag, size in (("columns", "x", spec.projector_width), ("rows", "y", spec.projector_height)):
        coded = spec.columns if axis == "columns" else spec.rows
        if not coded:
            coords[tag] = np.full((H, W), np.nan, np.float32)
            valids[tag] = np.zeros((H, W), bool)
            continue
        pairs = spec.gray_pairs(axis)
        pi = np.array([p[0] for p in pairs], np.int64)
        pj = np.array([p[1] for p in pairs], np.int64)
        set_idx, periods, beat = _chain(spec, axis)
        n_phase = set_idx.shape[1] if len(periods) else 0
        mod_floor = max(noise_k * sigma * np.sqrt(2.0 / n_phase), 1e-6) if n_phase else 0.0
        stripe = spec.stripe if axis == "columns" else spec.row_stripe_px
        use_gray = spec.unwrap == "gray" and len(pairs) > 0
        # With phase one weak Gray bit is tolerated: a weak bit is a stripe-border bit, and the phase repairs
        # an off-by-one stripe there.
        tolerated = 1 if (n_phase and use_gray) else 0
        run = _axis_numba if engine == "numba" else _axis_numpy
        coord, axis_reason, weakest, modulation, residual, fixed = run(
            frames, pi, pj, ref, set_idx, periods, use_gray, beat, stripe, size, threshold, rel, tolerated,
            min_modulation, mod_floor, max_gray_phase_residual, shadow, min_shadow)
        diagnostics[f"contrast_{tag}"] = weakest
        if n_phase:
            diagnostics[f"modulation_{tag}"] = modulation
            diagnostics[f"residual_{tag}"] = residual
            diagnostics[f"gray_fixed_{tag}"] = fixed
        reason |= axis_reason
        coords[tag] = coord
        valids[tag] = (axis_reason == 0) & lit

    if min_neighbours > 0:
        # Each axis is judged on its own coordinate, so a pixel valid only in x keeps x.
        for tag in ("x", "y"):
            if valids[tag].any():
                support = _neighbour_support(coords[tag], valids[tag], tol)
                isolated = valids[tag] & (support < min_neighbours)
                reason |= np.where(isolated, REASON_OUTLIER, 0).astype(np.uint8)
                valids[tag] = valids[tag] & ~isolated

    valid = (valids["x"] if spec.columns else True) & (valids["y"] if spec.rows else True)
    proj_x = np.where(valids["x"], coords["x"], np.nan).astype(np.float32)
    proj_y = np.where(valids["y"], coords["y"], np.nan).astype(np.float32)
    if texture == "white":
        tex = white.copy()
    elif texture == "white-minus-black":
        tex = np.clip(shadow, 0, 1)
    else:
        axis = "columns" if spec.phase_sets("columns") else "rows"
        tex = np.mean(frames[spec.phase_indices(axis)], axis=0)
    diagnostics["reason"] = reason
    diagnostics["counts"] = {name: int(np.count_nonzero(reason & bit)) for bit, name in REASON_NAMES.items()}
    return Decoded(proj_x, proj_y, np.asarray(valid, bool), valids["x"], valids["y"], tex.astype(np.float32), spec,
                   diagnostics)


def reason_names(code: int) -> list[str]:
    """Names of the REASON_* bits set in `code`."""
    return [name for bit, name in REASON_NAMES.items() if code & bit]
