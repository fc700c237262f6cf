"""Plausible grayscale albedo per model vertex: skin tone, lips, brows, eyes, marks and noise.

The ICT model has no texture, so one is made from its geometry: every feature
is a smooth distance field on the mean neutral face (model frame, mm), so the
albedo follows the vertices through identity and expression changes.

- Skin: a per-subject tone in [0.40, 0.56] (modest: a gray tone must not
  become an identity code), times low-frequency blotchiness (+-3 %, a few
  random plane waves 25-70 mm long) and per-vertex noise (1 %).
- Lips: inside the outer lip contour (Multi-PIE landmarks 48-59, seen from
  the front) the skin is multiplied by 0.70-0.80, with a 1 mm soft edge.
- Brows: a band 7-10 mm wide around the brow landmarks (17-21, 22-26),
  raised 2 mm, multiplied by 0.50-0.65 and thinning towards the temples.
- Eyes: sclera 0.75, iris 0.30 within 5.5 mm of the cornea apex, pupil 0.06
  within 2 mm; mouth socket, gums and tongue 0.25, teeth 0.80 (the scanner
  drops these but a renderer may show them).
- Marks: 2 + Poisson(5) moles/freckles per subject on the face, radius
  0.8-2.2 mm, each darkening by 15-40 %.

`subject_albedo(model, seed)` draws all of this from the subject's seed;
twins may share `tone_seed` (skin, lips and brows) and still differ in
marks. `shared_albedo(model)` is one fixed albedo for everybody, so texture
results can be reported with the geometry's share alone.
"""

from __future__ import annotations

import numpy as np

SHARED_SEED = 2024
TONE_RANGE = (0.40, 0.56)
LIP_FACTOR_RANGE = (0.70, 0.80)
BROW_FACTOR_RANGE = (0.50, 0.65)
BROW_WIDTH_MM = (7.0, 10.0)
OUTER_LIP = np.arange(48, 60)
RIGHT_BROW, LEFT_BROW = np.arange(17, 22), np.arange(22, 27)


def _segment_distance(points: np.ndarray, polyline: np.ndarray, *, closed: bool) -> np.ndarray:
    """Distance (n,) from 2-D points (n, 2) to a polyline (k, 2), vectorized over points and segments."""
    a = polyline if closed else polyline[:-1]
    b = np.roll(polyline, -1, axis=0) if closed else polyline[1:]
    ab = b - a
    ap = points[:, None, :] - a[None]
    s = np.clip(np.einsum("nkj,kj->nk", ap, ab) / np.einsum("kj,kj->k", ab, ab), 0.0, 1.0)
    return np.linalg.norm(ap - s[..., None] * ab[None], axis=2).min(axis=1)


def _inside_polygon(points: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """(n,) bool: even-odd rule, 2-D points (n, 2) in a closed polygon (k, 2)."""
    x, y = points[:, 0:1], points[:, 1:2]
    x0, y0 = polygon[:, 0], polygon[:, 1]
    x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
    crosses = (y0 > y) != (y1 > y)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
    return (crosses & (x < x_at)).sum(axis=1) % 2 == 1


def _smoothstep(d: np.ndarray, width: float) -> np.ndarray:
    """1 at d <= -width/2, 0 at d >= width/2, smooth in between."""
    s = np.clip(0.5 - d / width, 0.0, 1.0)
    return s * s * (3 - 2 * s)


def _front_face(model) -> np.ndarray:
    """(V,) bool: skin vertices on the front of the face (where lips and brows can be)."""
    return model.region_mask("face") & (model.neutral[:, 2] > 60.0)


def lip_weight(model) -> np.ndarray:
    """(V,) float in [0, 1]: how much each vertex is lip (outer contour seen from the front)."""
    xy = model.neutral[:, :2].astype(np.float64)
    contour = xy[model.landmarks_68[OUTER_LIP]]
    d = _segment_distance(xy, contour, closed=True)
    signed = np.where(_inside_polygon(xy, contour), -d, d)
    return _smoothstep(signed, 1.0) * _front_face(model)


def brow_weight(model, width_mm: float) -> np.ndarray:
    """(V,) float in [0, 1]: eyebrow band `width_mm` wide, thinning towards the outer ends."""
    xy = model.neutral[:, :2].astype(np.float64)
    weight = np.zeros(len(xy))
    for brow in (RIGHT_BROW, LEFT_BROW):
        line = xy[model.landmarks_68[brow]] + [0.0, 2.0]
        d = _segment_distance(xy, line, closed=False)
        # Thinner at the temple end: half width scales from 1 (inner) to 0.5 (outer), by |x| along the brow.
        span = np.abs(line[:, 0])
        taper = np.clip(1.0 - 0.5 * (np.abs(xy[:, 0]) - span.min()) / np.ptp(span), 0.5, 1.0)
        weight = np.maximum(weight, _smoothstep(d - 0.5 * width_mm * taper, 1.5))
    return weight * _front_face(model)


def _eye_and_mouth_albedo(model, albedo: np.ndarray) -> np.ndarray:
    """Set sclera/iris/pupil on the eyeballs and dark mouth interior, white teeth (in place)."""
    v = model.neutral.astype(np.float64)
    for name in ("eyeball_left", "eyeball_right"):
        eye = model.region_mask(name)
        apex = v[np.flatnonzero(eye)[np.argmax(v[eye, 2])]]
        r = np.linalg.norm(v[:, :2] - apex[:2], axis=1)
        front = v[:, 2] > apex[2] - 6.0
        albedo[eye] = 0.75
        albedo[eye & front & (r < 5.5)] = 0.30
        albedo[eye & front & (r < 2.0)] = 0.06
    albedo[model.region_mask("mouth_socket", "gums_tongue")] = 0.25
    albedo[model.region_mask("teeth")] = 0.80
    return albedo


def _blotches(points: np.ndarray, rng: np.random.Generator, *, amplitude: float = 0.03, n_waves: int = 6) -> np.ndarray:
    """(V,) float: low-frequency multiplicative variation around 1 (random plane waves)."""
    directions = rng.standard_normal((n_waves, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    wavelengths = rng.uniform(25.0, 70.0, n_waves)
    phases = rng.uniform(0, 2 * np.pi, n_waves)
    waves = np.sin(points @ (directions.T * (2 * np.pi / wavelengths)) + phases)
    return 1.0 + amplitude * waves.sum(axis=1) / np.sqrt(n_waves)


def _marks(model, rng: np.random.Generator) -> np.ndarray:
    """(V,) float multiplicative darkening (<= 1) from 2 + Poisson(5) moles/freckles on the face."""
    v = model.neutral.astype(np.float64)
    face = np.flatnonzero(model.region_mask("face")[: model.narrow_face_last_vertex + 1]
                          & (v[: model.narrow_face_last_vertex + 1, 2] > 40.0))
    n = 2 + int(rng.poisson(5))
    centres = v[rng.choice(face, size=n, replace=False)]
    radii = rng.uniform(0.8, 2.2, n)
    darkness = rng.uniform(0.15, 0.40, n)
    factor = np.ones(len(v))
    for centre, radius, dark in zip(centres, radii, darkness):  # a few marks, each vectorized over vertices
        d2 = ((v - centre) ** 2).sum(axis=1)
        factor *= 1.0 - dark * np.exp(-d2 / (2 * radius ** 2))
    return factor


def _albedo(model, tone: float, lip_factor: float, brow_factor: float, brow_width: float,
            rng: np.random.Generator) -> np.ndarray:
    """Assemble the albedo (V,) float32 from its parameters; `rng` draws marks and noise."""
    v = model.neutral.astype(np.float64)
    skin = tone * _blotches(v, rng) * _marks(model, rng)
    skin *= 1.0 - (1.0 - lip_factor) * lip_weight(model)
    skin *= 1.0 - (1.0 - brow_factor) * brow_weight(model, brow_width)
    skin *= 1.0 + 0.01 * rng.standard_normal(len(v))
    return np.clip(_eye_and_mouth_albedo(model, skin), 0.0, 1.0).astype(np.float32)


def subject_albedo(model, seed: int, *, tone_seed: int | None = None) -> np.ndarray:
    """The albedo (V,) float32 in [0, 1] of the subject with `seed`.

    Parameters
    ----------
    model : FaceModel
    seed : int
        Draws marks and noise (and tone, lips and brows unless `tone_seed`).
    tone_seed : int, optional
        Draws skin tone, lip and brow darkness and brow width; twins pass the
        seed of the subject they copy, so they share these and differ in marks.
    """
    tone_rng = np.random.default_rng([seed if tone_seed is None else tone_seed, 0xA1])
    tone = tone_rng.uniform(*TONE_RANGE)
    lip = tone_rng.uniform(*LIP_FACTOR_RANGE)
    brow = tone_rng.uniform(*BROW_FACTOR_RANGE)
    width = tone_rng.uniform(*BROW_WIDTH_MM)
    return _albedo(model, tone, lip, brow, width, np.random.default_rng([seed, 0xA2]))


def shared_albedo(model) -> np.ndarray:
    """One albedo (V,) float32 for every subject: mid-range tone, lips, brows, fixed marks and noise."""
    return _albedo(model, float(np.mean(TONE_RANGE)), float(np.mean(LIP_FACTOR_RANGE)),
                   float(np.mean(BROW_FACTOR_RANGE)), float(np.mean(BROW_WIDTH_MM)),
                   np.random.default_rng([SHARED_SEED, 0xA2]))
