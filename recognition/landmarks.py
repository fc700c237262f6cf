"""Automatic facial landmarks on a cleaned scan: nose tip, sellion, mouth corners, the lip contour and open/closed mouth.

The paper segmented the lips by hand; here they come from geometry, with
texture (lips are darker) as a guide, on a height map of the surface seen
along the face's own out axis (`face_frame`: a plane fitted around the nose,
so the frame turns with the head's yaw instead of staying the camera's):

- nose tip: the point that stands out most of both a 12-18 mm and a 30-42 mm
  ring around it (the upper of the strong peaks: puckered lips can compete),
  refined to the centroid of the top 1 mm of the nose's cap (`facescan.recognition.nose`);
- face midline: a line fitted through the nasal ridge (handles head roll);
- sellion: the deepest point of the midline profile below its upper convex
  hull (nose to brow), moved up to where the model's sellion lies;
- mouth: a window below the nose in the face-aligned frame. An open mouth is
  the widest hole (no return from the cavity) or pit far behind the lips
  there; its upper and lower borders are the inner lip lines. Where the lips
  touch (a closed mouth, or the corners of a half-open one) the mouth is a
  slit: the valley of largest concavity along the vertical (of the candidate
  valleys, the one between the darkest surroundings, else the strongest), tracked
  column by column out to the corners, where it fades or leaves the dark lips.
  `mouth_open` means the lips are at least OPEN_GAP_MM apart. A hole that
  is not an opening (the closed groove's steep pixels lost at grazing
  angles) is filled and the slit traced through it from the centre, so a
  closed mouth's slit runs corner to corner whatever the dropout.

`lip_contour` is the inner lip contour (the mouth opening's border, the line
the lip cut follows), ordered: upper lip from the left corner (image left) to
the right corner, then the lower lip back. For a closed mouth the upper and
lower lines coincide along the slit.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from facescan.errors import FacescanError
from facescan.geometry.heightmap import HeightMap, fill_enclosed, height_map, view_frame
from facescan.geometry.surface import Surface
from facescan.recognition.nose import (NOSE_PROTRUSION_MM, NOSE_SEARCH_PIXEL_MM, find_nose_tip, nose_peak,
                                       nose_score)

PIXEL_MM = 0.5                  # height-map resolution for landmarks
MOUTH_WINDOW_MM = ((-42.0, 42.0), (-82.0, -20.0))  # lateral, vertical (below the nose tip) extent searched
CAVITY_DEPTH_MM = 8.0           # a pixel this far behind the closed-over lip surface is inside the mouth
OPEN_GAP_MM = 9.0               # lips this far apart: mouth open (db30: closed-groove dropouts 2.5-7.5, open >= 10.5)
OPEN_AREA_MM2 = 25.0
MIN_OPENING_WIDTH_MM = 10.0     # a mouth opening is at least this wide (dropout holes are rounder, smaller)
OPEN_SLIT_EXTENSION_MM = 5.0    # an open mouth's slit goes at most this far beyond the opening
MAX_CORNER_ASYMMETRY_MM = 8.0   # one corner at most this much farther from the midline than the other
MIN_MOUTH_WINDOW_SEEN = 0.6     # fraction of the mouth window that must have data
SELLION_SEARCH_MM = (12.0, 65.0)   # the bridge's deepest point is searched this far above the nose tip
SELLION_ABOVE_DEEPEST_MM = 4.0     # the model's sellion lies this far above it (db30 neutral median 3.8 mm)
MAX_SLIT_GAP_MM = 8.0          # gaps in the traced mouth line up to this wide are bridged
LIP_CONTRAST = 0.03             # texture difference (0..1) lips vs skin below which texture is not used
SLIT_FADE = 0.15                # the slit ends where its concavity falls below this fraction of the centre's
FACE_FRAME_RADIUS_MM = 60.0     # the face plane (out axis of the landmark frame) is fitted within this of the nose
MAX_FRAME_TILT_DEG = 30.0       # a face plane tilted more than this from the view is not trusted
SLIT_STEP_MM = 1.0              # the slit moves at most this much vertically per mm sideways


@dataclass
class Landmarks:
    """Landmarks of one surface: vertex indices into it and positions (mm, the surface's frame).

    Attributes
    ----------
    nose_tip, sellion : int, vertex indices
    lip_contour : (k,) int64, ordered inner lip contour (see module docstring)
    mouth_open : bool
    positions : dict name -> (3,) or (k, 3) float64 mm: nose_tip, sellion, lip_contour,
        lip_upper, lip_lower (left to right), mouth_corners ((2, 3): image-left, image-right)
    frame : (3, 3) float64, rows: lateral (image right), up (along the midline), out of the face
    mouth_gap_mm : float, largest vertical opening between the lips (0 when closed)
    """

    nose_tip: int
    sellion: int
    lip_contour: np.ndarray
    mouth_open: bool
    positions: dict = field(default_factory=dict)
    frame: np.ndarray = field(default_factory=lambda: np.eye(3))
    mouth_gap_mm: float = 0.0

    def to_dict(self) -> dict:
        """JSON-serialisable form."""
        return {"nose_tip": int(self.nose_tip), "sellion": int(self.sellion),
                "lip_contour": [int(i) for i in self.lip_contour], "mouth_open": bool(self.mouth_open),
                "mouth_gap_mm": float(self.mouth_gap_mm), "frame": self.frame.tolist(),
                "positions": {k: np.asarray(v).tolist() for k, v in self.positions.items()}}


def _midline(hm: HeightMap, smooth_h: np.ndarray, tip: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit up and lateral directions in (row, col) pixel space, from a line fitted to the nasal ridge."""
    px = hm.pixel_mm
    t = np.arange(4.0, 24.0, 1.0) / px              # rows above the tip (v grows with the row)
    s = np.arange(-10.0, 10.0 + 1e-9, 0.5) / px
    rows = tip[0] + t[:, None] + 0 * s[None, :]
    cols = tip[1] + s[None, :] + 0 * t[:, None]
    h = hm.sample(smooth_h, np.stack([rows.ravel(), cols.ravel()], 1)).reshape(rows.shape)
    h = np.where(np.isfinite(h), h, -np.inf)
    ridge_col = s[np.argmax(h, axis=1)]
    ok = np.isfinite(h.max(axis=1))
    slope = np.polyfit(t[ok], ridge_col[ok], 1)[0] if ok.sum() >= 5 else 0.0
    slope = float(np.clip(slope, -0.35, 0.35))      # more than ~20 degrees of roll is not a small pose
    up = np.array([1.0, slope]) / np.hypot(1.0, slope)
    lateral = np.array([-up[1], up[0]])              # +col (image right) when upright
    return up, lateral


def _profile_points(tip, up, lateral, s_mm, t_mm, px):
    """(len(t), len(s), 2) pixel positions of a face-aligned grid (s lateral, t up from the tip), mm."""
    return (tip[None, None, :] + (t_mm[:, None, None] * up[None, None, :]
                                  + s_mm[None, :, None] * lateral[None, None, :]) / px)


def _find_sellion(hm, smooth_h, tip, up, lateral) -> np.ndarray:
    """(row, col) pixel of the sellion, from the midline ridge profile 0-80 mm above the tip.

    The bridge's valley is flat along the profile and the forehead slopes
    back with the head's pitch, so neither the profile's lowest point nor a
    level above it is stable. The deepest point below the profile's upper
    convex hull (the line resting on nose and brow) is; the sellion is
    SELLION_ABOVE_DEEPEST_MM above it along the midline (the ICT model's
    sellion; db30 neutral scans: median 3.8 mm).
    """
    px = hm.pixel_mm
    t = np.arange(0.0, 80.0, px)
    s = np.arange(-4.0, 4.0 + 1e-9, px)
    grid = _profile_points(tip, up, lateral, s, t, px)
    h = hm.sample(smooth_h, grid.reshape(-1, 2)).reshape(len(t), len(s))
    ridge = np.nanmax(np.where(np.isfinite(h), h, -np.inf), axis=1)   # across the bridge it is a ridge
    ok = np.isfinite(ridge)
    search = ok & (t >= SELLION_SEARCH_MM[0]) & (t <= SELLION_SEARCH_MM[1])
    if search.sum() < 5:
        raise FacescanError("no nasal bridge above the nose tip: the scan is missing the upper face")
    depth = np.where(search, _upper_hull(t[ok], ridge[ok], t) - ridge, -np.inf)
    t_best = min(t[int(np.argmax(depth))] + SELLION_ABOVE_DEEPEST_MM, t[ok].max())
    i = int(np.argmin(np.abs(t - t_best)))
    j = int(np.nanargmax(np.where(np.isfinite(h[i]), h[i], -np.inf))) if np.isfinite(h[i]).any() else len(s) // 2
    return tip + (t_best * up + s[j] * lateral) / px


def _upper_hull(x: np.ndarray, y: np.ndarray, at: np.ndarray) -> np.ndarray:
    """The upper convex hull of the points (x, y) (x increasing), evaluated at `at`."""
    hull: list[int] = []
    for k in range(len(x)):  # monotone chain: a few hundred profile samples
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            if (x[b] - x[a]) * (y[k] - y[a]) - (y[b] - y[a]) * (x[k] - x[a]) >= 0:
                hull.pop()
            else:
                break
        hull.append(k)
    return np.interp(at, x[hull], y[hull])


@dataclass
class _Mouth:
    s: np.ndarray          # lateral positions of the contour columns, mm
    upper: np.ndarray      # t of the upper inner lip per column, mm (up from the tip)
    lower: np.ndarray
    gap_mm: float
    open: bool


def _mouth(hm, smooth_h, tip, up, lateral) -> _Mouth:
    """Inner lip lines in the face-aligned frame (see module docstring)."""
    px = hm.pixel_mm
    (s_lo, s_hi), (t_lo, t_hi) = MOUTH_WINDOW_MM
    s = np.arange(s_lo, s_hi + 1e-9, px)
    t = np.arange(t_lo, t_hi + 1e-9, px)
    grid = _profile_points(tip, up, lateral, s, t, px)
    raw = hm.sample(hm.height, grid.reshape(-1, 2)).reshape(len(t), len(s))
    h = hm.sample(smooth_h, grid.reshape(-1, 2)).reshape(len(t), len(s))
    valid = np.isfinite(raw)
    if valid.mean() < MIN_MOUTH_WINDOW_SEEN:
        raise FacescanError(f"no mouth found below the nose: only {100 * valid.mean():.0f} % of the region where the "
                            "mouth should be was scanned; is the lower face in view?")
    # Cavity: no return, or far behind the surface closed over it (teeth, tongue seen through the lips).
    floor = np.nanmin(h) if valid.any() else 0.0
    closed_over = grey_closing(np.where(valid, h, floor - 30.0), _disk(6.0 / px))
    cavity = ~valid | (np.nan_to_num(closed_over - h, nan=0.0) > CAVITY_DEPTH_MM)
    labels, n = ndimage.label(cavity)
    central = (np.abs(s)[None, :] < 12.0) & (t[:, None] < -24.0) & (t[:, None] > -75.0)
    opening = np.zeros_like(cavity)
    if n:
        touching = np.unique(labels[central & cavity])
        touching = touching[touching > 0]
        area = ndimage.sum(np.ones_like(labels), labels, index=touching) * px * px
        # Not the window border (a face edge or neck), and big enough to be an opening.
        border = np.unique(np.r_[labels[0], labels[-1], labels[:, 0], labels[:, -1]])
        cols = np.arange(len(s))[None, :]
        width = {lab: (np.ptp(np.broadcast_to(cols, labels.shape)[labels == lab]) + 1) * px for lab in touching}
        keep = [(width[lab], lab) for lab, a in zip(touching, area)
                if a >= OPEN_AREA_MM2 * 0.3 and lab not in border and width[lab] >= MIN_OPENING_WIDTH_MM]
        # The mouth is one opening, wide and flat: the widest; a round dropout hole near it is not part of it.
        if keep:
            opening = labels == max(keep)[1]
    cols_open = opening.any(axis=0)
    gap = 0.0
    upper = np.full(len(s), np.nan)
    lower = np.full(len(s), np.nan)
    if cols_open.any():
        tt = np.where(opening, t[:, None], np.nan)
        top, bottom = np.nanmax(tt[:, cols_open], axis=0), np.nanmin(tt[:, cols_open], axis=0)
        upper[cols_open] = top + px
        lower[cols_open] = bottom - px
        gap = float(np.max(top - bottom + px))
    # Closed lips often leave a thin gap with no return along the slit: it is still the contour, but not "open".
    is_open = bool(opening.sum() * px * px >= OPEN_AREA_MM2 and gap >= OPEN_GAP_MM)
    seen = valid
    slit_row = None  # a dropout hole is no guide to where the lips meet (it can sit below the slit)
    if not is_open:
        # A closed mouth's groove loses its steep pixels at grazing angles (a dropout hole along the slit): such a
        # hole is no opening and must neither seed nor stop the slit. Fill the window's enclosed holes and trace
        # the slit through them from the centre, as on a hole-free closed mouth.
        h, seen = _fill_enclosed(h, valid)
        cols_open = np.zeros(len(s), bool)
        upper[:] = lower[:] = np.nan
        gap = 0.0
    # The slit where the lips touch: concavity along t of the smoothed height.
    hs = ndimage.gaussian_filter(np.where(seen, h, np.nanmean(h) if seen.any() else 0.0), 1.0 / px)
    concavity = np.zeros_like(hs)
    concavity[1:-1] = (hs[2:] - 2 * hs[1:-1] + hs[:-2]) / (px * px)
    concavity[~seen] = 0.0
    texture = None
    if hm.albedo is not None:
        texture = hm.sample(np.nan_to_num(hm.albedo, nan=0.0), grid.reshape(-1, 2)).reshape(valid.shape)
        texture = np.where(valid, texture, np.nan)
    lip_like = _lip_texture(hm, grid, valid, s, t, upper, lower, cols_open, concavity, texture, slit_row)
    _track_slit(s, t, concavity, upper, lower, cols_open, lip_like, texture, slit_row)
    if is_open:
        # Parted lips part nearly to the corners: the slit beyond the opening is short.
        open_s = s[cols_open]
        beyond = (s < open_s.min() - OPEN_SLIT_EXTENSION_MM) | (s > open_s.max() + OPEN_SLIT_EXTENSION_MM)
        upper[beyond] = lower[beyond] = np.nan
    # Short gaps (a column or two where neither the opening nor the slit was found) are bridged linearly.
    fin = np.isfinite(upper) & np.isfinite(lower)
    if fin.sum() >= 2:
        idx = np.flatnonzero(fin)
        short = ~fin & (np.arange(len(s)) > idx[0]) & (np.arange(len(s)) < idx[-1])
        nxt = idx[np.minimum(np.searchsorted(idx, np.flatnonzero(short)), len(idx) - 1)]
        prv = idx[np.maximum(np.searchsorted(idx, np.flatnonzero(short)) - 1, 0)]
        bridge = np.flatnonzero(short)[(nxt - prv) * px <= MAX_SLIT_GAP_MM]
        upper[bridge] = np.interp(s[bridge], s[idx], upper[idx])
        lower[bridge] = np.interp(s[bridge], s[idx], lower[idx])
    keep = np.isfinite(upper) & np.isfinite(lower)
    if keep.sum() < 4:
        raise FacescanError("no mouth found below the nose: neither an opening nor a lip slit; "
                            "is the lower face in view?")
    # One contiguous run of columns around the centre.
    runs, n_runs = ndimage.label(keep)
    centre = runs[np.argmin(np.abs(s))] if keep[np.argmin(np.abs(s))] else np.bincount(runs[runs > 0]).argmax()
    keep = runs == centre
    # A face is nearly symmetric: a corner much farther from the midline than the other is a run-away
    # along a fold (nasolabial, chin); trim it.
    left, right = -s[keep].min(), s[keep].max()
    if min(left, right) > 5.0:  # a mouth pulled to one side (mouthLeft) is not trimmed
        keep &= np.abs(s) <= min(left, right) + MAX_CORNER_ASYMMETRY_MM
    if keep.sum() < 4:
        raise FacescanError("no mouth found below the nose: the lip line found lies to one side of the face's "
                            "midline; is the face turned too far, or the lower face hidden?")
    return _Mouth(s[keep], upper[keep], lower[keep], gap, is_open)


def _fill_enclosed(h: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(h, seen): heights with the holes enclosed by valid pixels filled (smooth inpainting), and where h is set.

    Holes touching the window border (face edge, neck) stay holes.
    """
    import cv2

    holes = fill_enclosed(valid) & ~valid
    if not holes.any():
        return h, valid
    base = float(np.nanmin(h[valid]))
    filled = cv2.inpaint(np.where(valid, h - base, 0.0).astype(np.float32), holes.astype(np.uint8), 3,
                         cv2.INPAINT_TELEA).astype(np.float64) + base
    return np.where(holes, filled, h), valid | holes


def _lip_texture(hm, grid, valid, s, t, upper, lower, cols_open, concavity, texture=None, slit_row=None):
    """(T, S) bool 'darker like lips' image of the mouth window, or None without usable texture contrast.

    Lips are darker than the skin around them; the slit ends at the mouth
    corners, where the dark lip region ends. The threshold lies between
    the skin (75th percentile of the window) and a quarter of the way to the lips at the centre of the
    mouth (median over 10 x 6 mm around the mouth line's middle).
    """
    if hm.albedo is None:
        return None
    tex = hm.sample(np.nan_to_num(hm.albedo, nan=0.0), grid.reshape(-1, 2)).reshape(valid.shape)
    px = s[1] - s[0]
    tex = ndimage.gaussian_filter(np.where(valid, tex, np.nanmedian(tex[valid]) if valid.any() else 0.0), 0.7 / px)
    if cols_open.any():
        t_mid = float(np.nanmedian(0.5 * (upper + lower)[cols_open]))
    else:
        t_mid = float(t[_central_slit_row(s, t, concavity, texture) if slit_row is None else slit_row])
    box = (np.abs(s)[None, :] < 5.0) & (np.abs(t - t_mid)[:, None] < 3.0) & valid
    if box.sum() < 10 or valid.sum() < 100:
        return None
    skin, lip = np.percentile(tex[valid], 75), np.median(tex[box])
    if skin - lip < LIP_CONTRAST:
        return None
    return tex < skin - 0.25 * (skin - lip)


def _central_slit_row(s, t, concavity, texture=None):
    """Row of the slit at the centre: of the three strongest valleys in the middle 10 mm, 22-70 mm below the
    tip (each at least 0.3 of the strongest), the one with the darkest surroundings (lips) when the texture
    tells them apart, else the strongest.

    The groove under the lower lip and the one under the nose are valleys too; the lips around the slit are
    what tells them apart.
    """
    mid = np.abs(s) < 5.0
    rows = np.flatnonzero((t > -70.0) & (t < -22.0))
    score = concavity[np.ix_(rows, mid)].mean(axis=1)
    peaks = np.flatnonzero((score >= np.r_[-np.inf, score[:-1]]) & (score >= np.r_[score[1:], -np.inf])
                           & (score > 0))
    if peaks.size == 0:
        return int(rows[int(np.argmax(score))])
    peaks = peaks[np.argsort(-score[peaks])][:3]
    peaks = peaks[score[peaks] >= 0.3 * score[peaks[0]]]
    if peaks.size == 1 or texture is None:
        return int(rows[peaks[0]])
    px = t[1] - t[0]
    m = int(round(4.0 / px))
    dark = np.array([np.nanmean(texture[max(rows[p] - m, 0):rows[p] + m + 1][:, mid]) for p in peaks])
    if not np.isfinite(dark).all() or np.ptp(dark) < LIP_CONTRAST:
        return int(rows[peaks[0]])
    return int(rows[peaks[int(np.argmin(dark))]])


def _track_slit(s, t, concavity, upper, lower, cols_open, lip_like=None, texture=None, slit_row=None):
    """Fill columns without an opening with the slit valley, tracked outwards from the opening or the centre.

    Tracking stops where the valley fades (below SLIT_FADE of where it started)
    or, with texture, where no lip-dark pixel lies within 3 mm of it.
    """
    px = s[1] - s[0]
    band = max(1, int(np.ceil(SLIT_STEP_MM)))  # rows (px mm) per column (px mm)
    centre = int(np.argmin(np.abs(s)))
    if cols_open.any():
        # Track out of every end of every run of opening columns (gaps between runs are filled from both sides).
        left_ends = np.flatnonzero(cols_open & ~np.r_[False, cols_open[:-1]])
        right_ends = np.flatnonzero(cols_open & ~np.r_[cols_open[1:], False])
        starts = [(j, -1) for j in left_ends] + [(j, +1) for j in right_ends]
        ref_strength = None
    else:
        if slit_row is None:
            r = _central_slit_row(s, t, concavity, texture)
        else:  # the valley nearest the hole's middle (within 2 mm)
            lo = max(slit_row - int(round(2.0 / px)), 0)
            r = lo + int(np.argmax(concavity[lo:slit_row + int(round(2.0 / px)) + 1, centre]))
        upper[centre] = lower[centre] = t[r]
        starts = [(centre, -1), (centre, +1)]
        ref_strength = max(concavity[r, centre], 1e-6)
    max_misses = int(round(0.5 * MAX_SLIT_GAP_MM / px))
    for start, step in starts:
        r_prev = int(np.argmin(np.abs(t - 0.5 * (upper[start] + lower[start]))))
        strength0 = ref_strength
        misses = 0
        j = start + step
        while 0 <= j < len(s) and not cols_open[j] and not np.isfinite(upper[j]):
            reach = band * (misses + 1)
            lo, hi = max(r_prev - reach, 1), min(r_prev + reach + 1, len(t) - 1)
            seg = concavity[lo:hi, j]
            if seg.size == 0:
                break
            r = lo + int(np.argmax(seg))
            if strength0 is None:
                strength0 = max(concavity[r, j], 1e-6)
            weak = concavity[r, j] < SLIT_FADE * strength0
            not_lip = lip_like is not None and not lip_like[max(r - 6, 0):r + 7, j].any()
            if weak or not_lip:
                # A short weak stretch (a dropout along the slit) is jumped over; a long one is the corner.
                misses += 1
                if misses > max_misses:
                    break
            else:
                misses = 0
                upper[j] = lower[j] = t[r]
                r_prev = r
            j += step


def grey_closing(image: np.ndarray, footprint: np.ndarray) -> np.ndarray:
    """Grey closing of a float64 image by a symmetric footprint, mirrored borders: ``ndimage.grey_closing``'s
    values (max and min are exact) from OpenCV's morphology, ~7x faster on the mouth window."""
    import cv2

    kernel = footprint.astype(np.uint8)
    image = np.ascontiguousarray(image, dtype=np.float64)
    dilated = cv2.dilate(image, kernel, borderType=cv2.BORDER_REFLECT)
    return cv2.erode(dilated, kernel, borderType=cv2.BORDER_REFLECT)


def _disk(radius_px: float) -> np.ndarray:
    k = int(np.ceil(radius_px))
    yy, xx = np.mgrid[-k:k + 1, -k:k + 1]
    return (yy * yy + xx * xx) <= radius_px * radius_px


def face_frame(surface: Surface, *, radius_mm: float = FACE_FRAME_RADIUS_MM) -> np.ndarray:
    """(3, 3) float64 rows right, up, out: the view frame turned about its up axis with the head's yaw.

    The out axis is the normal of a plane fitted to the surface within
    `radius_mm` of a first nose estimate (the view frame's strongest
    protrusion), projected on the view's horizontal plane, so "most
    protruding" means the same point of the face whatever the head's yaw.
    """
    view = view_frame(surface)
    coarse = height_map(surface, pixel_mm=NOSE_SEARCH_PIXEL_MM, frame=view)
    protrusion = nose_score(coarse)
    if not np.isfinite(protrusion).any() or np.nanmax(protrusion) < 0.75 * NOSE_PROTRUSION_MM:
        return view  # find_nose_tip will say what is wrong
    r, c = nose_peak(protrusion, coarse.pixel_mm)
    tip = coarse.to_points(np.array([[r, c]], dtype=float), height=coarse.height[r, c][None])[0]
    near = surface.vertices[np.linalg.norm(surface.vertices - tip, axis=1) <= radius_mm]
    if len(near) < 100:
        return view
    centred = near - near.mean(0)
    out = np.linalg.svd(centred, full_matrices=False)[2][2]
    out = out if out @ view[2] > 0 else -out
    if out @ view[2] < np.cos(np.radians(MAX_FRAME_TILT_DEG)):
        return view  # not a plausible face plane (a profile view, a fragment): keep the camera's
    # Only the turn about the view's up axis (yaw) is taken from the fit: the face plane's pitch differs from
    # face to face and expression to expression (the chin, the brows), and the mouth search below is tuned in
    # the camera's pitch.
    up = view[1]
    out = out - (out @ up) * up
    out /= np.linalg.norm(out)
    return np.stack([np.cross(up, out), up, out])


def find_landmarks(surface: Surface, *, pixel_mm: float = PIXEL_MM) -> Landmarks:
    """Find nose tip, sellion, the inner lip contour and whether the mouth is open.

    Parameters
    ----------
    surface : Surface
        A cleaned face scan (`facescan.recognition.clean.clean`), mm, seen along
        `facescan.geometry.heightmap.view_frame`.
    pixel_mm : float
        Resolution of the height map the search runs on.

    Returns
    -------
    Landmarks

    Raises
    ------
    FacescanError
        No nose, no nasal bridge or no mouth found (not a frontal face).
    """
    hm = height_map(surface, pixel_mm=pixel_mm, frame=face_frame(surface))
    filled = np.where(hm.valid, hm.height, np.nanmin(hm.height))
    weight = ndimage.gaussian_filter(hm.valid.astype(float), 1.0 / pixel_mm)
    smooth_h = ndimage.gaussian_filter(filled * hm.valid, 1.0 / pixel_mm) / np.maximum(weight, 1e-6)
    smooth_h[~hm.valid] = np.nan
    tip = find_nose_tip(surface, hm, smooth_h)
    up, lateral = _midline(hm, smooth_h, tip)
    sellion = _find_sellion(hm, smooth_h, tip, up, lateral)
    mouth = _mouth(hm, smooth_h, tip, up, lateral)

    def lift(rc):
        rc = np.asarray(rc, dtype=np.float64).reshape(-1, 2)
        p = hm.to_points(rc)
        bad = ~np.isfinite(p).all(1)
        if bad.any():  # on a hole's rim: fall back to the nearest valid pixel's height
            near = hm.to_points(rc[bad], height=hm.nearest_valid_height(rc[bad]))
            p[bad] = near
        return p

    tip_p, sellion_p = lift(tip)[0], lift(sellion)[0]
    s = mouth.s
    up_rc = np.stack([tip + (mouth.upper[i] * up + s[i] * lateral) / pixel_mm for i in range(len(s))])
    lo_rc = np.stack([tip + (mouth.lower[i] * up + s[i] * lateral) / pixel_mm for i in range(len(s))])
    upper_p, lower_p = lift(up_rc), lift(lo_rc)
    # Resample the lines at ~1 mm steps for a compact contour.
    step = max(int(round(1.0 / pixel_mm)), 1)
    sel = np.unique(np.r_[np.arange(0, len(s), step), len(s) - 1])
    upper_p, lower_p = upper_p[sel], lower_p[sel]
    contour_p = np.vstack([upper_p, lower_p[::-1][1:-1]]) if len(sel) > 2 else upper_p
    idx = hm.nearest_vertices(surface, np.vstack([tip_p, sellion_p, contour_p]))
    # Face-aligned frame in 3-D: lateral and up from the image directions, out from the view frame.
    up3 = (up[0] * hm.frame[1] + up[1] * hm.frame[0])
    lat3 = np.cross(up3, hm.frame[2])
    frame = np.stack([lat3, up3, hm.frame[2]])
    corners = np.stack([0.5 * (upper_p[0] + lower_p[0]), 0.5 * (upper_p[-1] + lower_p[-1])])
    positions = {"nose_tip": tip_p, "sellion": sellion_p, "lip_contour": contour_p, "lip_upper": upper_p,
                 "lip_lower": lower_p, "mouth_corners": corners}
    return Landmarks(nose_tip=int(idx[0]), sellion=int(idx[1]), lip_contour=idx[2:], mouth_open=mouth.open,
                     positions=positions, frame=frame, mouth_gap_mm=float(mouth.gap_mm))
