"""The nose: how far each point of a height map stands out of its surroundings, and where the tip is.

A nose tip stands out of a 12-18 mm ring and a 30-42 mm ring around it on
every side (a chin does not: the lips above are nearly as high; a sphere or a
puffed cheek does not fall off within 15 mm). `nose_protrusion` scores that
per pixel (the scan check of `facescan.recognition.clean` asks for one such
point: a face in view); `nose_score` is the landmarks' puff-proof variant,
`nose_peak` picks the nose among the strong peaks and `find_nose_tip`
refines it on the landmarks' fine height map.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from facescan.errors import FacescanError
from facescan.geometry.heightmap import HeightMap, height_map
from facescan.geometry.surface import Surface

NOSE_PROTRUSION_MM = 6.0       # the nose tip stands 8-35 mm above the highest side of a 30-42 mm ring around it
NOSE_RING_MM = (30.0, 42.0)    # ring radii used to measure that protrusion
NOSE_SHARPNESS_MM = 5.0        # ... and 8-15 mm above the mean of a 12-18 mm ring (a sphere or cheek: 1-3 mm)
NOSE_NEAR_RING_MM = (12.0, 18.0)
NOSE_SEARCH_PIXEL_MM = 2.0     # coarse map for the nose search
NOSE_HIGH_SECTORS = 3          # the nose's far-ring bar: the 3rd highest of 8 sector means (puffed cheeks)
NOSE_CAP_MM = 1.0              # the nose tip: centroid of the top this-many mm of the nose's cap


def sector_means(image: np.ndarray, valid: np.ndarray, radii_px: tuple, n_sectors: int = 8):
    """Mean of `image` over the valid pixels of each of `n_sectors` sectors of an annulus around every pixel.

    Returns (n_sectors, R, C) float32 means (NaN where a sector has no valid
    pixel) and (n_sectors, R, C) valid fractions.
    """
    import cv2

    r_in, r_out = radii_px
    k = int(np.ceil(r_out))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    d, angle = np.hypot(yy, xx), np.arctan2(yy, xx)
    sector = np.floor((angle + np.pi) / (2 * np.pi) * n_sectors).astype(int) % n_sectors
    values = np.where(valid, image, 0.0).astype(np.float32)
    weight = valid.astype(np.float32)
    means, fractions = [], []
    for j in range(n_sectors):
        kernel = ((d >= r_in) & (d <= r_out) & (sector == j)).astype(np.float32)
        total = cv2.filter2D(values, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        count = cv2.filter2D(weight, -1, kernel, borderType=cv2.BORDER_CONSTANT)
        with np.errstate(invalid="ignore", divide="ignore"):
            means.append(np.where(count > 0.5, total / np.maximum(count, 1e-6), np.nan))
        fractions.append(count / kernel.sum())
    return np.stack(means), np.stack(fractions)


def nose_protrusion(hm: HeightMap, *, min_sectors: int = 6, far_bar=None) -> np.ndarray:
    """(R, C) nose score (mm): how far each pixel stands out of its near and far surroundings.

    The score is the smaller of (a) the height above the highest of 8 sector
    means of a 30-42 mm ring, scaled so that NOSE_PROTRUSION_MM is the same
    bar, and (b) the height above the mean of a 12-18 mm ring times
    NOSE_PROTRUSION_MM / NOSE_SHARPNESS_MM. A nose tip passes both: it stands
    out on every side (a chin does not: the lips above are nearly as high) and
    falls off within 15 mm (a large sphere or a puffed cheek does not).
    Pixels with fewer than `min_sectors` sectors at least 30 % seen get -inf.
    `far_bar`, if given, replaces the highest sector as the far ring's bar: a
    function of the (8, R, C) sector means (-inf where unseen) giving (R, C).
    """
    means, fractions = sector_means(hm.height, hm.valid, (NOSE_RING_MM[0] / hm.pixel_mm,
                                                          NOSE_RING_MM[1] / hm.pixel_mm))
    seen = fractions >= 0.3
    means = np.where(seen, means, -np.inf)
    highest = np.max(means, axis=0) if far_bar is None else far_bar(means)
    near, near_fraction = sector_means(hm.height, hm.valid, (NOSE_NEAR_RING_MM[0] / hm.pixel_mm,
                                                             NOSE_NEAR_RING_MM[1] / hm.pixel_mm), n_sectors=1)
    sharp = (hm.height - near[0]) * (NOSE_PROTRUSION_MM / NOSE_SHARPNESS_MM)
    score = np.minimum(hm.height - highest, sharp)
    ok = hm.valid & (seen.sum(0) >= min_sectors) & (near_fraction[0] > 0.5)
    return np.where(ok & np.isfinite(score), score, -np.inf)


def nose_score(hm: HeightMap, *, high_sectors: int = NOSE_HIGH_SECTORS, min_sectors: int = 6) -> np.ndarray:
    """(R, C) float64 nose score (mm, -inf where unmeasurable): `nose_protrusion` made puff-proof.

    As there, the smaller of the height above a 30-42 mm ring and the
    (scaled) height above a 12-18 mm ring; but the far ring's bar is its
    highest sector above (the forehead), or else its `high_sectors`-th highest of
    8: puffed cheeks stand as high as the nose in two or so lateral sectors,
    and with the highest sector as the bar the nose scored below the puckered
    lips (db30 puff_cheeks: 5 of 30 tips at the mouth), while the bridge,
    with the forehead above it, must not score.
    """
    def far_bar(means):
        # Sectors 5, 6 of `sector_means` look up: a nasal bridge has the forehead there, a nose tip has not.
        return np.maximum(np.sort(means, axis=0)[-high_sectors], means[[5, 6]].max(axis=0))

    return nose_protrusion(hm, min_sectors=min_sectors, far_bar=far_bar)


def nose_peak(protrusion: np.ndarray, pixel_mm: float) -> tuple[int, int]:
    """(row, col) of the nose in a protrusion map: of the strong local peaks, the upper one.

    Puckered lips, a chin or puffed cheeks can score close to the nose.
    """
    best = np.nanmax(protrusion)
    peaks = (protrusion == ndimage.maximum_filter(protrusion, size=int(30.0 / pixel_mm) | 1)) & \
        (protrusion >= max(0.5 * best, 0.75 * NOSE_PROTRUSION_MM))
    rows, cols = np.nonzero(peaks)
    if rows.size:
        k = int(np.argmax(rows))      # rows grow with the view frame's up axis
        return int(rows[k]), int(cols[k])
    r, c = np.unravel_index(np.nanargmax(protrusion), protrusion.shape)
    return int(r), int(c)


def find_nose_tip(surface: Surface, hm: HeightMap, smooth_h: np.ndarray) -> np.ndarray:
    """(row, col) float pixel of the nose tip in `hm` (a height map of `surface`; `smooth_h` its smoothed heights).

    The nose is found on a coarse map in the same frame (`nose_score`, `nose_peak`), then refined on `hm`.
    """
    coarse = height_map(surface, pixel_mm=NOSE_SEARCH_PIXEL_MM, frame=hm.frame)
    protrusion = nose_score(coarse)
    r, c = nose_peak(protrusion, coarse.pixel_mm)
    if not protrusion[r, c] >= 0.75 * NOSE_PROTRUSION_MM:
        raise FacescanError("no nose found: no point stands out of its surroundings on every side; "
                            "is a face in view?")
    peak = hm.to_pixel(coarse.to_points(np.array([[r, c]], dtype=float), height=coarse.height[r, c][None]))[0]
    # Refine: the highest (smoothed) point within 8 mm of the protrusion peak.
    k = int(8.0 / hm.pixel_mm)
    r, c = np.rint(peak).astype(int)
    r0, c0 = max(r - k, 0), max(c - k, 0)
    window = smooth_h[r0:r + k + 1, c0:c + k + 1]
    # The tip is a rounded cap: its single highest pixel wanders by ~2 mm with noise and pose, the centroid of
    # the cap's top NOSE_CAP_MM does not.
    weight = np.nan_to_num(window - (np.nanmax(window) - NOSE_CAP_MM), nan=0.0).clip(min=0.0)
    rr, cc = np.mgrid[0:window.shape[0], 0:window.shape[1]]
    return np.array([r0 + (weight * rr).sum() / weight.sum(), c0 + (weight * cc).sum() / weight.sum()])
