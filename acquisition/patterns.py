"""Coded-light pattern sets as data: the spec a rig projects, a capture stores and the decoder reads.

A `PatternSpec` names every image a projector throws, in order:

1. Gray code on columns: ``column_bits`` pairs (pattern, inverse), most
   significant bit first. Bit ``k`` of column ``x`` is bit ``k`` of the
   binary-reflected Gray code of ``x // stripe`` (``stripe`` = the finest stripe
   width, px, a power of two). White (1.0) where the bit is 1.
2. Gray code on rows: the same with ``row_bits`` pairs.
3. A white frame (all 1.0), then a black frame (all 0.0).
4. N-step phase shifting on columns (and on rows if ``phase_rows``):
   ``I_n(x) = 0.5 + 0.5 cos(2 pi x / P - 2 pi n / N)`` for n = 0..N-1, with the
   period ``P = 2 * stripe``: one period per two of the finest Gray stripes.
   (The least significant Gray bit itself runs two stripes wide, so its
   period is 4 stripes; a phase period that long would halve the phase's
   resolution for a margin the decoder does not need.)

Why ``P = 2 * stripe`` is robust: the Gray code locates a pixel to one stripe
(P/2); its centre is off the true position by at most P/4, and by P/4 plus a little when
a pixel on a stripe border decodes to the neighbouring stripe (only one Gray
bit changes at any border, so a border error is always off by exactly one
stripe). Choosing the period index ``n = round((x_gray - x_phase) / P)``
therefore tolerates every border error with a margin of P/4, and the phase's
own wrap at multiples of P is absorbed by the same rounding. A longer period
would need fewer Gray bits but lose phase accuracy; a shorter one would make
the finest Gray stripes too thin to survive projector and camera blur.

Without phase (``phase_steps = 0``) and with ``stripe = 1`` the first three
blocks are exactly OpenCV's ``cv2.structured_light.GrayCodePattern`` order
(``generate()``, then white, then black): the preset ``opencv-graycode:WxH``
(`opencv_graycode_spec`).

Projector pixel centres are at integer coordinates (OpenCV convention), so the
phase of pixel x is sampled at x, and decoded sub-pixel coordinates lie in
[-0.5, W - 0.5).
"""

from __future__ import annotations

import math
import re
from dataclasses import asdict, dataclass

import numpy as np

from facescan.errors import FacescanError

SPEC_FORMAT = "facescan-patterns"
SPEC_VERSION = 1
OPENCV_PRESET = "opencv-graycode"

# Frame roles, as `PatternSpec.frames()` lists them.
ROLE_GRAY_COLUMN = "gray-column"
ROLE_GRAY_ROW = "gray-row"
ROLE_WHITE = "white"
ROLE_BLACK = "black"
ROLE_PHASE_COLUMN = "phase-column"
ROLE_PHASE_ROW = "phase-row"


def bits_for(n_codes: int) -> int:
    """Number of Gray bits needed for `n_codes` distinct stripes (at least 1)."""
    return max(1, int(math.ceil(math.log2(max(int(n_codes), 2)))))


@dataclass(frozen=True)
class Frame:
    """One projected image: its index in the sequence, file-name stem, role and parameter.

    ``bit`` is the Gray bit (0 = most significant) for Gray frames, ``inverse``
    tells the inverse of a pair, ``step`` is n of the N-step phase shift.
    """

    index: int
    name: str
    role: str
    bit: int = -1
    inverse: bool = False
    step: int = -1


@dataclass(frozen=True)
class PatternSpec:
    """A coded-light pattern set for a projector of `projector_width` x `projector_height` px.

    Attributes
    ----------
    projector_width, projector_height : int
        Projector resolution, px.
    stripe : int
        Width of the finest Gray stripe, px (a power of two). 1 gives a pure
        Gray code to the pixel; with phase shifting the phase period is
        ``2 * stripe``.
    columns, rows : bool
        Whether the columns (x) and rows (y) are coded. Columns are needed for
        triangulation; rows add a second constraint (ray-ray triangulation)
        and are what projector calibration needs.
    phase_steps : int
        N of the N-step phase shift (0 = Gray code only, else >= 4).
    phase_rows : bool
        Phase-shift the rows too (only with `rows` and phase_steps > 0).
    name : str
        Free label (the preset name for presets).
    """

    projector_width: int
    projector_height: int
    stripe: int = 1
    columns: bool = True
    rows: bool = True
    phase_steps: int = 0
    phase_rows: bool = True
    name: str = ""

    def __post_init__(self):
        for key in ("projector_width", "projector_height", "stripe", "phase_steps"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
                raise FacescanError(f"pattern spec {key} must be an integer, got {value!r}")
            object.__setattr__(self, key, int(value))
        if self.projector_width < 2 or self.projector_height < 2:
            raise FacescanError(f"pattern spec projector size must be at least 2x2 px, got "
                                f"{self.projector_width}x{self.projector_height}")
        if self.stripe < 1 or self.stripe & (self.stripe - 1):
            raise FacescanError(f"pattern spec stripe must be a power of two (1, 2, 4, ...), got {self.stripe}")
        if self.stripe >= max(self.projector_width, self.projector_height):
            raise FacescanError(f"pattern spec stripe {self.stripe} px is not smaller than the projector "
                                f"({self.projector_width}x{self.projector_height})")
        if self.phase_steps != 0 and self.phase_steps < 4:
            raise FacescanError(f"pattern spec phase_steps must be 0 (Gray code only) or >= 4, got {self.phase_steps}")
        if self.phase_steps and self.stripe < 4:
            raise FacescanError(f"phase shifting needs a Gray stripe of at least 4 px (period 8 px), got stripe "
                                f"{self.stripe}: use stripe=8 (period 16 px) for example")
        if not self.columns:
            raise FacescanError("pattern spec must code the columns: triangulation needs the projector column")
        for key in ("columns", "rows", "phase_rows"):
            object.__setattr__(self, key, bool(getattr(self, key)))
        object.__setattr__(self, "name", str(self.name))

    # ----------------------------------------------------------- derived sizes
    @property
    def column_bits(self) -> int:
        """Gray bits on columns: enough for ceil(width / stripe) stripes."""
        return bits_for(-(-self.projector_width // self.stripe)) if self.columns else 0

    @property
    def row_bits(self) -> int:
        """Gray bits on rows: enough for ceil(height / stripe) stripes (0 without row code)."""
        return bits_for(-(-self.projector_height // self.stripe)) if self.rows else 0

    @property
    def period(self) -> int:
        """Phase period, px (2 * stripe), or 0 without phase."""
        return 2 * self.stripe if self.phase_steps else 0

    @property
    def has_phase_rows(self) -> bool:
        return bool(self.phase_steps and self.rows and self.phase_rows)

    @property
    def n_frames(self) -> int:
        n = 2 * (self.column_bits + self.row_bits) + 2
        if self.phase_steps:
            n += self.phase_steps * (1 + int(self.has_phase_rows))
        return n

    @property
    def white_index(self) -> int:
        return 2 * (self.column_bits + self.row_bits)

    @property
    def black_index(self) -> int:
        return self.white_index + 1

    @property
    def projector_size(self) -> tuple[int, int]:
        """(width, height), px."""
        return (self.projector_width, self.projector_height)

    def gray_pairs(self, axis: str) -> list[tuple[int, int]]:
        """Frame indices (pattern, inverse) of each Gray bit on `axis` ('columns' or 'rows'), MSB first."""
        if axis == "columns":
            start, n = 0, self.column_bits
        elif axis == "rows":
            start, n = 2 * self.column_bits, self.row_bits
        else:
            raise FacescanError(f"axis must be 'columns' or 'rows', got {axis!r}")
        return [(start + 2 * k, start + 2 * k + 1) for k in range(n)]

    def phase_indices(self, axis: str) -> list[int]:
        """Frame indices of the N phase steps on `axis` ('columns' or 'rows'); empty if not projected."""
        if not self.phase_steps:
            return []
        start = self.black_index + 1
        if axis == "columns":
            return list(range(start, start + self.phase_steps))
        if axis == "rows":
            return list(range(start + self.phase_steps, start + 2 * self.phase_steps)) if self.has_phase_rows else []
        raise FacescanError(f"axis must be 'columns' or 'rows', got {axis!r}")

    def frames(self) -> list[Frame]:
        """Every frame in projection order, with its file-name stem and role."""
        out: list[Frame] = []

        def add(role, stem, **kw):
            out.append(Frame(len(out), stem, role, **kw))

        for axis, role, n in (("col", ROLE_GRAY_COLUMN, self.column_bits), ("row", ROLE_GRAY_ROW, self.row_bits)):
            for k in range(n):
                add(role, f"gray_{axis}_{k:02d}", bit=k)
                add(role, f"gray_{axis}_{k:02d}_inv", bit=k, inverse=True)
        add(ROLE_WHITE, "white")
        add(ROLE_BLACK, "black")
        for n in range(self.phase_steps):
            add(ROLE_PHASE_COLUMN, f"phase_col_{n:02d}", step=n)
        if self.has_phase_rows:
            for n in range(self.phase_steps):
                add(ROLE_PHASE_ROW, f"phase_row_{n:02d}", step=n)
        return out

    def frame_names(self) -> list[str]:
        """File-name stems of the frames, in order (e.g. 'gray_col_00', ..., 'white', 'black', 'phase_col_00')."""
        return [f.name for f in self.frames()]

    # ------------------------------------------------------------------- I/O
    def to_dict(self) -> dict:
        """JSON-ready dict (with format, version and the derived counts, for readers in other languages)."""
        d = {"format": SPEC_FORMAT, "format_version": SPEC_VERSION}
        d.update(asdict(self))
        d.update(column_bits=self.column_bits, row_bits=self.row_bits, period=self.period,
                 n_frames=self.n_frames, order=self.frame_names())
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PatternSpec":
        """The spec from `to_dict` output; raises FacescanError on a foreign, newer or inconsistent dict."""
        if not isinstance(d, dict):
            raise FacescanError(f"pattern spec must be a JSON object, got {type(d).__name__}")
        if d.get("format") != SPEC_FORMAT:
            raise FacescanError(f"pattern spec has format {d.get('format')!r}, expected {SPEC_FORMAT!r}")
        if d.get("format_version") != SPEC_VERSION:
            raise FacescanError(f"pattern spec has format_version {d.get('format_version')!r}; this facescan reads "
                                f"version {SPEC_VERSION}")
        fields = ("projector_width", "projector_height", "stripe", "columns", "rows", "phase_steps",
                  "phase_rows", "name")
        missing = [k for k in ("projector_width", "projector_height") if k not in d]
        if missing:
            raise FacescanError(f"pattern spec lacks {', '.join(missing)}")
        spec = cls(**{k: d[k] for k in fields if k in d})
        # Derived counts are stored for other readers; if present they must agree, or the file was edited by hand.
        for key in ("column_bits", "row_bits", "period", "n_frames"):
            if key in d and d[key] != getattr(spec, key):
                raise FacescanError(f"pattern spec says {key} = {d[key]} but its parameters give "
                                    f"{getattr(spec, key)}: the spec is inconsistent")
        return spec


def opencv_graycode_spec(width: int, height: int) -> PatternSpec:
    """The preset of OpenCV's GrayCodePattern(width, height) + white + black (42 frames for 1024x768)."""
    return PatternSpec(width, height, stripe=1, columns=True, rows=True, phase_steps=0,
                       name=f"{OPENCV_PRESET}:{width}x{height}")


def default_spec(width: int = 1024, height: int = 768, *, phase_steps: int = 4, stripe: int = 8) -> PatternSpec:
    """The facescan default: Gray code to 8-px stripes on columns and rows + 4-step phase (period 16 px) on both."""
    return PatternSpec(width, height, stripe=stripe, phase_steps=phase_steps, name="facescan-default")


def parse_patterns(text: str) -> PatternSpec:
    """A spec from a command-line name: 'opencv-graycode:WxH' or 'facescan:WxH[:stripe=S][:steps=N]'."""
    m = re.fullmatch(r"\s*([a-z-]+):(\d+)x(\d+)((?::[a-z_]+=\d+)*)\s*", str(text))
    if not m:
        raise FacescanError(f"unknown pattern set {text!r}: use 'opencv-graycode:WIDTHxHEIGHT' (e.g. "
                            "opencv-graycode:1024x768) or 'facescan:WIDTHxHEIGHT[:stripe=8][:steps=4]'")
    kind, w, h, opts = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
    if kind == OPENCV_PRESET:
        if opts:
            raise FacescanError(f"{OPENCV_PRESET} takes no options, got {opts!r}")
        return opencv_graycode_spec(w, h)
    if kind == "facescan":
        kw = dict(o.split("=") for o in opts.strip(":").split(":") if o)
        unknown = set(kw) - {"stripe", "steps"}
        if unknown:
            raise FacescanError(f"unknown pattern option(s) {sorted(unknown)}: use stripe= and steps=")
        return default_spec(w, h, stripe=int(kw.get("stripe", 8)), phase_steps=int(kw.get("steps", 4)))
    raise FacescanError(f"unknown pattern set kind {kind!r}: use '{OPENCV_PRESET}' or 'facescan'")


def gray_encode(n: np.ndarray) -> np.ndarray:
    """Binary-reflected Gray code of non-negative integers."""
    n = np.asarray(n, dtype=np.int64)
    return n ^ (n >> 1)


def gray_decode(g: np.ndarray) -> np.ndarray:
    """Inverse of `gray_encode` (prefix XOR), vectorized; int64 in, int64 out."""
    n = np.asarray(g, dtype=np.int64).copy()
    shift = 1
    while shift < 63:
        n ^= n >> shift
        shift *= 2
    return n


def _gray_profiles(length: int, stripe: int, bits: int) -> np.ndarray:
    """(bits, length) float32: bit k (MSB first) of gray(x // stripe) for x = 0..length-1."""
    code = gray_encode(np.arange(length) // stripe)
    return ((code[None, :] >> (bits - 1 - np.arange(bits))[:, None]) & 1).astype(np.float32)


def _phase_profiles(length: int, period: int, steps: int) -> np.ndarray:
    """(steps, length) float32 in [0, 1]: 0.5 + 0.5 cos(2 pi x / P - 2 pi n / N)."""
    x = np.arange(length, dtype=np.float64)
    n = np.arange(steps, dtype=np.float64)[:, None]
    return (0.5 + 0.5 * np.cos(2 * np.pi * x / period - 2 * np.pi * n / steps)).astype(np.float32)


def generate_patterns(spec: PatternSpec) -> np.ndarray:
    """All projector images of `spec`, in order.

    Returns
    -------
    patterns : (K, Hp, Wp) float32
        Linear projector intensity in [0, 1], K = spec.n_frames, row 0 at the
        top and column 0 at the left as seen from the projector.
    """
    W, H = spec.projector_width, spec.projector_height
    out = np.empty((spec.n_frames, H, W), dtype=np.float32)
    i = 0
    for length, bits, along_x in ((W, spec.column_bits, True), (H, spec.row_bits, False)):
        if not bits:
            continue
        prof = _gray_profiles(length, spec.stripe, bits)
        for k in range(bits):
            img = prof[k][None, :] if along_x else prof[k][:, None]
            out[i] = img
            out[i + 1] = 1.0 - img
            i += 2
    out[i] = 1.0
    out[i + 1] = 0.0
    i += 2
    if spec.phase_steps:
        prof = _phase_profiles(W, spec.period, spec.phase_steps)
        out[i:i + spec.phase_steps] = prof[:, None, :]
        i += spec.phase_steps
        if spec.has_phase_rows:
            prof = _phase_profiles(H, spec.period, spec.phase_steps)
            out[i:i + spec.phase_steps] = prof[:, :, None]
            i += spec.phase_steps
    assert i == spec.n_frames
    return out
