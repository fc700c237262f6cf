"""Coded-light pattern sets as data: the spec a rig projects, a capture stores and the decoder reads.

A `PatternSpec` names every image a projector throws. Its frames, in the
canonical order (a capture may hold them in any other, see ``order``):

1. Gray code on columns: ``column_bits`` bits, most significant first. Bit
   ``k`` of column ``x`` is bit ``k`` of the binary-reflected Gray code of
   ``x // stripe`` (``stripe`` = the finest stripe width, px, a power of two).
   White (1.0) where the bit is 1. With ``gray='inverse'`` each bit is a pair
   (pattern, inverse) and decided by pattern minus inverse; with
   ``gray='reference'`` it is one image, decided against the mean of the white
   and black frames; ``gray='none'`` projects no Gray code. Dropping the least
   significant bits of a Gray code is the same as coding ``x // 2`` (the top
   ``k`` bits of gray(x) are gray(x >> (n - k))), so a coarser ``stripe`` is
   how a code that never shows its finest bits is written.
2. Gray code on rows: the same with ``row_bits`` bits of ``y // row_stripe``.
3. A white frame (all 1.0), then a black frame (all 0.0) (``references``).
4. N-step phase shifting on columns (and on rows if ``phase_rows``):
   ``I_n(x) = 0.5 + 0.5 cos(2 pi x / P - 2 pi n / N)`` for n = 0..N-1, with the
   period ``P`` (default ``2 * stripe``: one period per two of the finest Gray
   stripes), each followed by the sets that unwrap it (``unwrap``):

   - ``'gray'``: the Gray code gives the period index (no more frames);
   - ``'cue'``: one more N-step set of a single period across the projector
     (the whole width for columns, height for rows);
   - ``'heterodyne'``: one N-step set per period in ``extra_periods``
     (longest first). The longest either spans the projector, or it and the
     next one beat at a period that does (temporal heterodyne unwrapping); each
     shorter period is then unwrapped by the one before.

Why ``P = 2 * stripe`` is robust with Gray unwrapping: the Gray code locates
a pixel to one stripe (P/2); its centre is off the true position by at most
P/4, and by P/4 plus a little when a pixel on a stripe border decodes to the
neighbouring stripe (only one Gray bit changes at any border, so a border error
is always off by exactly one stripe). Choosing the period index
``n = round((x_gray - x_phase) / P)`` therefore tolerates every border error
with a margin of P/4. A longer period is allowed (the margin only grows); a
shorter one is refused.

Without phase and with ``stripe = 1`` the first three blocks are exactly
OpenCV's ``cv2.structured_light.GrayCodePattern`` order (``generate()``, then
white, then black): the preset ``opencv-graycode:WxH``. SLStudio's codecs are
presets too (`slstudio_gray_spec`, `slstudio_2x3_spec`); `PRESETS` lists every
name `parse_patterns` reads.

Projector pixel centres are at integer coordinates (OpenCV convention), so the
phase of pixel x is sampled at x, and decoded sub-pixel coordinates lie in
[-0.5, W - 0.5).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field, fields

import numpy as np

from facescan.errors import FacescanError

SPEC_FORMAT = "facescan-patterns"
# Version 1 specs are the Gray (with inverses) + white + black + phase layout; a spec using any of the later
# fields (reference Gray code, other periods, other unwrapping, another frame order) is written as version 2 so
# an older reader refuses it instead of decoding it wrongly.
SPEC_VERSION = 2
SPEC_VERSIONS_READ = (1, 2)
OPENCV_PRESET = "opencv-graycode"
DEFAULT_PRESET = "facescan-default"
SLSTUDIO_GRAY_PRESET = "slstudio-gray"
SLSTUDIO_2X3_PRESET = "slstudio-2x3"
SLSTUDIO_CALIBRATION_PRESET = "slstudio-calibration"
MULTIFREQ_PRESET = "facescan-multifreq"

# Frame roles, as `PatternSpec.frames()` lists them.
ROLE_GRAY_COLUMN = "gray-column"
ROLE_GRAY_ROW = "gray-row"
ROLE_WHITE = "white"
ROLE_BLACK = "black"
ROLE_PHASE_COLUMN = "phase-column"
ROLE_PHASE_ROW = "phase-row"

GRAY_MODES = ("inverse", "reference", "none")
UNWRAP_MODES = ("gray", "cue", "heterodyne")
REFERENCE_POSITIONS = ("middle", "first", "last")
# SLStudio shows this many Gray bits on columns and on rows (the most significant ones), and divides the
# projector into this many phase periods (CodecGrayCode.cpp, CodecPhaseShift2x3.cpp).
SLSTUDIO_COLUMN_BITS = 10
SLSTUDIO_ROW_BITS = 6
SLSTUDIO_PERIODS = 16


def bits_for(n_codes: int) -> int:
    """Number of Gray bits needed for `n_codes` distinct stripes (at least 1)."""
    return max(1, int(math.ceil(math.log2(max(int(n_codes), 2)))))


@dataclass(frozen=True)
class Frame:
    """One projected image: its index in the capture, file-name stem, role and parameters.

    ``bit`` is the Gray bit (0 = most significant) for Gray frames, ``inverse``
    tells the inverse of a pair, ``step`` is n of the N-step phase shift and
    ``phase_set`` which set of an axis (0 = the fine set, 1.. its unwrapping sets).
    """

    index: int
    name: str
    role: str
    bit: int = -1
    inverse: bool = False
    step: int = -1
    phase_set: int = -1

    @property
    def axis(self) -> str:
        """'columns', 'rows' or '' (white and black)."""
        if self.role in (ROLE_GRAY_COLUMN, ROLE_PHASE_COLUMN):
            return "columns"
        if self.role in (ROLE_GRAY_ROW, ROLE_PHASE_ROW):
            return "rows"
        return ""


def _int(value, key: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise FacescanError(f"pattern spec {key} must be an integer, got {value!r}")
    return int(value)


def _number(value, key: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(float(value)):
        raise FacescanError(f"pattern spec {key} must be a finite number, got {value!r}")
    return float(value)


def _whole(value: float):
    """An integral float as an int (so default periods print and compare as before)."""
    return int(value) if float(value).is_integer() else float(value)


@dataclass(frozen=True)
class PatternSpec:
    """A coded-light pattern set for a projector of `projector_width` x `projector_height` px.

    Attributes
    ----------
    projector_width, projector_height : int
        Projector resolution, px.
    stripe : int
        Width of the finest Gray stripe on columns, px (a power of two).
    columns, rows : bool
        Whether the columns (x) and rows (y) are coded. Triangulation needs
        the columns; rows add a second constraint and are what projector
        calibration needs.
    phase_steps : int
        N of the N-step phase shift (0 = no phase, else >= 3).
    phase_rows : bool
        Phase-shift the rows too (only with `rows` and phase_steps > 0).
    name : str
        Free label (the preset name for presets).
    gray : {'inverse', 'reference', 'none'}
        Gray bits as (pattern, inverse) pairs, as single images decided against
        the white and black frames, or no Gray code.
    row_stripe : int
        Finest Gray stripe on rows, px (0 = `stripe`).
    phase_period, phase_row_period : float
        Phase period on columns and rows, px (0 = ``2 * stripe`` / ``2 * row_stripe``;
        the row period defaults to the column period when only that is given).
    unwrap : {'gray', 'cue', 'heterodyne'}
        How the phase's period index is found (module docstring).
    extra_periods : tuple of float
        Heterodyne only: the longer periods, px, longest first (the same on both axes).
    references : bool
        Whether the white and black frames are projected.
    reference_position : {'middle', 'first', 'last'}
        Where white and black sit: after the Gray code (facescan, OpenCV), first
        (SLStudio) or last.
    order : tuple of str
        An explicit capture order: every canonical frame name exactly once
        (empty = the canonical order with `reference_position`).
    """

    projector_width: int
    projector_height: int
    stripe: int = 1
    columns: bool = True
    rows: bool = True
    phase_steps: int = 0
    phase_rows: bool = True
    name: str = ""
    gray: str = "inverse"
    row_stripe: int = 0
    phase_period: float = 0.0
    phase_row_period: float = 0.0
    unwrap: str = "gray"
    extra_periods: tuple = ()
    references: bool = True
    reference_position: str = "middle"
    order: tuple = ()
    _layout: tuple = field(default=(), init=False, repr=False, compare=False)

    def __post_init__(self):
        for key in ("projector_width", "projector_height", "stripe", "phase_steps", "row_stripe"):
            object.__setattr__(self, key, _int(getattr(self, key), key))
        for key in ("phase_period", "phase_row_period"):
            object.__setattr__(self, key, _number(getattr(self, key), key))
        for key in ("columns", "rows", "phase_rows", "references"):
            object.__setattr__(self, key, bool(getattr(self, key)))
        object.__setattr__(self, "name", str(self.name))
        object.__setattr__(self, "extra_periods", tuple(_number(p, "extra_periods") for p in self.extra_periods))
        object.__setattr__(self, "order", tuple(str(n) for n in self.order))
        W, H = self.projector_width, self.projector_height
        if W < 2 or H < 2:
            raise FacescanError(f"pattern spec projector size must be at least 2x2 px, got {W}x{H}")
        for key, value in (("gray", self.gray), ("unwrap", self.unwrap),
                           ("reference_position", self.reference_position)):
            allowed = {"gray": GRAY_MODES, "unwrap": UNWRAP_MODES, "reference_position": REFERENCE_POSITIONS}[key]
            if value not in allowed:
                raise FacescanError(f"pattern spec {key} must be one of {', '.join(allowed)}, got {value!r}")
        for key in ("stripe", "row_stripe"):
            value = getattr(self, key)
            if key == "row_stripe" and value == 0:
                continue
            if value < 1 or value & (value - 1):
                raise FacescanError(f"pattern spec {key} must be a power of two (1, 2, 4, ...), got {value}")
        if self.gray != "none":
            if self.columns and self.stripe >= W:
                raise FacescanError(f"pattern spec stripe {self.stripe} px is not smaller than the projector "
                                    f"({W}x{H})")
            if self.rows and self.row_stripe_px >= H:
                raise FacescanError(f"pattern spec row stripe {self.row_stripe_px} px is not smaller than the "
                                    f"projector height {H}")
        if not (self.columns or self.rows):
            raise FacescanError("pattern spec codes neither columns nor rows: nothing would be decoded")
        if self.phase_steps != 0 and self.phase_steps < 3:
            raise FacescanError(f"pattern spec phase_steps must be 0 (no phase) or >= 3, got {self.phase_steps}")
        if self.phase_steps:
            self._check_phase()
        else:
            if self.gray == "none":
                raise FacescanError("pattern spec has neither Gray code nor phase: nothing would be decoded")
            if self.unwrap != "gray" or self.extra_periods or self.phase_period or self.phase_row_period:
                raise FacescanError("pattern spec sets phase periods or unwrapping but phase_steps is 0")
        if self.gray == "reference" and not self.references:
            raise FacescanError("a Gray code without inverses is decided against the white and black frames: "
                                "it needs references=True")
        if not self.references and not self.phase_steps:
            raise FacescanError("a pattern set without white and black frames needs phase frames (their offset "
                                "and modulation tell which pixels are lit)")
        object.__setattr__(self, "_layout", tuple(self._arrange()))

    def _check_phase(self):
        W, H = self.projector_width, self.projector_height
        if self.unwrap == "gray":
            if self.gray == "none":
                raise FacescanError("phase unwrapping by Gray code needs a Gray code: use gray='inverse' or "
                                    "'reference', or unwrap='cue' / 'heterodyne'")
            if self.extra_periods:
                raise FacescanError("extra_periods are for unwrap='heterodyne'")
            for axis, stripe, period in (("columns", self.stripe, self.period), ("rows", self.row_stripe_px,
                                                                                  self.row_period)):
                if axis == "rows" and not self.has_phase_rows:
                    continue
                if axis == "columns" and not self.columns:
                    continue
                if not self.phase_period and stripe < 4:
                    raise FacescanError(f"phase shifting needs a Gray stripe of at least 4 px (period 8 px), got "
                                        f"stripe {stripe}: use stripe=8 (period 16 px) for example")
                if period < 2 * stripe:
                    raise FacescanError(f"the {axis} phase period {period:g} px is shorter than two Gray stripes "
                                        f"({2 * stripe} px): the Gray code cannot pick the period; use a longer "
                                        "period or a finer stripe")
        elif self.unwrap == "cue" and self.extra_periods:
            raise FacescanError("extra_periods are for unwrap='heterodyne'; the cue's period is the projector size")
        elif self.unwrap == "heterodyne":
            if not self.extra_periods:
                raise FacescanError("heterodyne unwrapping needs extra_periods (the longer periods, longest first)")
            periods = (*self.extra_periods, self.period)
            if any(a <= b for a, b in zip(periods, periods[1:])):
                raise FacescanError(f"heterodyne periods must fall strictly from the longest to the phase period, "
                                    f"got {', '.join(f'{p:g}' for p in periods)}")
            for axis, size in (("columns", W), ("rows", H)):
                if (axis == "columns" and self.columns) or (axis == "rows" and self.has_phase_rows):
                    if self.coarsest_span(axis) < size:
                        raise FacescanError(
                            f"heterodyne periods {', '.join(f'{p:g}' for p in self.phase_periods(axis))} px do not "
                            f"span the projector's {size} px {axis}: the longest period, or the beat of the two "
                            "longest, must reach it")
        for value in (self.phase_period, self.phase_row_period, *self.extra_periods):
            if value and value < 3:
                raise FacescanError(f"a phase period must be at least 3 px, got {value:g}")

    # ----------------------------------------------------------- derived sizes
    @property
    def row_stripe_px(self) -> int:
        """Finest Gray stripe on rows, px."""
        return self.row_stripe or self.stripe

    @property
    def inverse_frames(self) -> bool:
        """Whether each Gray bit has an inverse frame."""
        return self.gray == "inverse"

    @property
    def column_bits(self) -> int:
        """Gray bits on columns: enough for ceil(width / stripe) stripes (0 without column Gray code)."""
        if not self.columns or self.gray == "none":
            return 0
        return bits_for(-(-self.projector_width // self.stripe))

    @property
    def row_bits(self) -> int:
        """Gray bits on rows: enough for ceil(height / row_stripe) stripes (0 without row Gray code)."""
        if not self.rows or self.gray == "none":
            return 0
        return bits_for(-(-self.projector_height // self.row_stripe_px))

    @property
    def period(self):
        """Column phase period, px, or 0 without phase."""
        if not self.phase_steps:
            return 0
        return _whole(self.phase_period) if self.phase_period else 2 * self.stripe

    @property
    def row_period(self):
        """Row phase period, px, or 0 without phase."""
        if not self.phase_steps:
            return 0
        if self.phase_row_period:
            return _whole(self.phase_row_period)
        return _whole(self.phase_period) if self.phase_period else 2 * self.row_stripe_px

    @property
    def has_phase_columns(self) -> bool:
        return bool(self.phase_steps and self.columns)

    @property
    def has_phase_rows(self) -> bool:
        return bool(self.phase_steps and self.rows and self.phase_rows)

    def phase_periods(self, axis: str) -> list:
        """Periods of the phase sets of `axis`, px, in frame order: the fine one, then its unwrapping sets."""
        fine = self.period if axis == "columns" else self.row_period
        if not fine:
            return []
        if self.unwrap == "cue":
            return [fine, self.projector_width if axis == "columns" else self.projector_height]
        if self.unwrap == "heterodyne":
            return [fine, *(_whole(p) for p in self.extra_periods)]
        return [fine]

    def coarsest_span(self, axis: str) -> float:
        """The longest unambiguous span of the phase sets of `axis`: the longest period or the beat of the two longest."""
        periods = sorted(self.phase_periods(axis), reverse=True)
        if len(periods) < 2:
            return float(periods[0]) if periods else 0.0
        a, b = periods[0], periods[1]
        return float(max(a, a * b / (a - b)))

    @property
    def n_frames(self) -> int:
        return len(self._layout)

    @property
    def white_index(self) -> int:
        """Index of the white frame (-1 without references)."""
        return self._index_of("white")

    @property
    def black_index(self) -> int:
        """Index of the black frame (-1 without references)."""
        return self._index_of("black")

    @property
    def projector_size(self) -> tuple[int, int]:
        """(width, height), px."""
        return (self.projector_width, self.projector_height)

    def _index_of(self, name: str) -> int:
        for f in self._layout:
            if f.name == name:
                return f.index
        return -1

    def gray_pairs(self, axis: str) -> list[tuple[int, int]]:
        """Frame indices (pattern, inverse) of each Gray bit on `axis`, MSB first; inverse -1 without inverses."""
        role = self._role(axis, ROLE_GRAY_COLUMN, ROLE_GRAY_ROW)
        n = self.column_bits if axis == "columns" else self.row_bits
        found = {(f.bit, f.inverse): f.index for f in self._layout if f.role == role}
        return [(found[(k, False)], found.get((k, True), -1)) for k in range(n)]

    def phase_indices(self, axis: str) -> list[int]:
        """Frame indices of the N steps of the fine phase set on `axis`; empty if not projected."""
        sets = self.phase_sets(axis)
        return sets[0][1] if sets else []

    def phase_sets(self, axis: str) -> list[tuple]:
        """[(period px, [frame index of each step])] of `axis`, the fine set first, then its unwrapping sets."""
        role = self._role(axis, ROLE_PHASE_COLUMN, ROLE_PHASE_ROW)
        out = []
        for s, period in enumerate(self.phase_periods(axis)):
            steps = {f.step: f.index for f in self._layout if f.role == role and f.phase_set == s}
            if not steps:
                return []
            out.append((period, [steps[n] for n in range(self.phase_steps)]))
        return out

    @staticmethod
    def _role(axis: str, column_role: str, row_role: str) -> str:
        if axis == "columns":
            return column_role
        if axis == "rows":
            return row_role
        raise FacescanError(f"axis must be 'columns' or 'rows', got {axis!r}")

    def _canonical(self) -> list:
        """(name, role, keywords) of every frame in the canonical order (references in the middle)."""
        gray, refs, phase = [], [], []
        for axis, tag, role, n in (("columns", "col", ROLE_GRAY_COLUMN, self.column_bits),
                                   ("rows", "row", ROLE_GRAY_ROW, self.row_bits)):
            for k in range(n):
                gray.append((f"gray_{tag}_{k:02d}", role, dict(bit=k)))
                if self.inverse_frames:
                    gray.append((f"gray_{tag}_{k:02d}_inv", role, dict(bit=k, inverse=True)))
        if self.references:
            refs = [("white", ROLE_WHITE, {}), ("black", ROLE_BLACK, {})]
        for axis, tag, role, on in (("columns", "col", ROLE_PHASE_COLUMN, self.has_phase_columns),
                                    ("rows", "row", ROLE_PHASE_ROW, self.has_phase_rows)):
            if not on:
                continue
            for s in range(len(self.phase_periods(axis))):
                prefix = f"phase_{tag}" if s == 0 else (f"cue_{tag}" if self.unwrap == "cue" else f"phase_{tag}_p{s}")
                for n in range(self.phase_steps):
                    phase.append((f"{prefix}_{n:02d}", role, dict(step=n, phase_set=s)))
        if self.reference_position == "first":
            return refs + gray + phase
        if self.reference_position == "last":
            return gray + phase + refs
        return gray + refs + phase

    def _arrange(self) -> list:
        canonical = self._canonical()
        if self.order:
            names = [c[0] for c in canonical]
            if sorted(self.order) != sorted(names):
                missing = sorted(set(names) - set(self.order))
                extra = sorted(set(self.order) - set(names))
                raise FacescanError(
                    f"pattern spec order must name each of its {len(names)} frames once"
                    + (f"; missing {', '.join(missing[:4])}" if missing else "")
                    + (f"; unknown {', '.join(extra[:4])}" if extra else "")
                    + ("; some named twice" if not missing and not extra else ""))
            by_name = {c[0]: c for c in canonical}
            canonical = [by_name[n] for n in self.order]
        return [Frame(i, name, role, **kw) for i, (name, role, kw) in enumerate(canonical)]

    def frames(self) -> list[Frame]:
        """Every frame in capture order, with its file-name stem and role."""
        return list(self._layout)

    def frame_names(self) -> list[str]:
        """File-name stems of the frames, in order (e.g. 'gray_col_00', ..., 'white', 'black', 'phase_col_00')."""
        return [f.name for f in self._layout]

    def describe_frame(self, index: int) -> str:
        """'#k (name)' for messages."""
        if 0 <= index < self.n_frames:
            return f"#{index} ({self._layout[index].name})"
        return f"#{index}"

    # ------------------------------------------------------------------- I/O
    _V2_FIELDS = ("gray", "row_stripe", "phase_period", "phase_row_period", "unwrap", "extra_periods", "references",
                  "reference_position", "order")

    def _uses_v2(self) -> bool:
        defaults = {f.name: f.default for f in fields(self) if f.name in self._V2_FIELDS}
        return any(getattr(self, k) != v for k, v in defaults.items()) or self.phase_steps == 3

    def to_dict(self) -> dict:
        """JSON-ready dict (with format, version and the derived counts, for readers in other languages)."""
        v2 = self._uses_v2()
        d = {"format": SPEC_FORMAT, "format_version": 2 if v2 else 1}
        for key in ("projector_width", "projector_height", "stripe", "columns", "rows", "phase_steps", "phase_rows",
                    "name"):
            d[key] = getattr(self, key)
        if v2:
            for key in self._V2_FIELDS:
                value = getattr(self, key)
                d[key] = list(value) if isinstance(value, tuple) else value
        d.update(column_bits=self.column_bits, row_bits=self.row_bits, period=self.period,
                 n_frames=self.n_frames, order=self.frame_names())
        if v2:
            d["explicit_order"] = list(self.order)
            del d["order"]
            d["frame_order"] = self.frame_names()
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "PatternSpec":
        """The spec from `to_dict` output; raises FacescanError on a foreign, newer or inconsistent dict."""
        if not isinstance(d, dict):
            raise FacescanError(f"pattern spec must be a JSON object, got {type(d).__name__}")
        if d.get("format") != SPEC_FORMAT:
            raise FacescanError(f"pattern spec has format {d.get('format')!r}, expected {SPEC_FORMAT!r}")
        if d.get("format_version") not in SPEC_VERSIONS_READ:
            raise FacescanError(f"pattern spec has format_version {d.get('format_version')!r}; this facescan reads "
                                f"versions {', '.join(map(str, SPEC_VERSIONS_READ))}")
        missing = [k for k in ("projector_width", "projector_height") if k not in d]
        if missing:
            raise FacescanError(f"pattern spec lacks {', '.join(missing)}")
        keys = ["projector_width", "projector_height", "stripe", "columns", "rows", "phase_steps", "phase_rows", "name"]
        if d["format_version"] >= 2:
            keys += [k for k in cls._V2_FIELDS if k != "order"]
        kw = {k: d[k] for k in keys if k in d}
        if d["format_version"] >= 2 and d.get("explicit_order"):
            kw["order"] = tuple(d["explicit_order"])
        if "extra_periods" in kw:
            kw["extra_periods"] = tuple(kw["extra_periods"])
        spec = cls(**kw)
        # Derived counts are stored for other readers; if present they must agree, or the file was edited by hand.
        for key in ("column_bits", "row_bits", "period", "n_frames"):
            if key in d and d[key] != getattr(spec, key):
                raise FacescanError(f"pattern spec says {key} = {d[key]} but its parameters give "
                                    f"{getattr(spec, key)}: the spec is inconsistent")
        return spec


# ---------------------------------------------------------------------------- presets
def opencv_graycode_spec(width: int, height: int) -> PatternSpec:
    """The preset of OpenCV's GrayCodePattern(width, height) + white + black (42 frames for 1024x768)."""
    return PatternSpec(width, height, stripe=1, columns=True, rows=True, phase_steps=0,
                       name=f"{OPENCV_PRESET}:{width}x{height}")


def default_spec(width: int = 1024, height: int = 768, *, phase_steps: int = 4, stripe: int = 8) -> PatternSpec:
    """The facescan default: Gray code to 8-px stripes on columns and rows + 4-step phase (period 16 px) on both."""
    return PatternSpec(width, height, stripe=stripe, phase_steps=phase_steps, name=DEFAULT_PRESET)


def _directions(direction: str) -> tuple[bool, bool]:
    table = {"horizontal": (True, False), "vertical": (False, True), "both": (True, True)}
    if direction not in table:
        raise FacescanError(f"direction must be horizontal (columns), vertical (rows) or both, got {direction!r}")
    return table[direction]


def slstudio_gray_spec(width: int, height: int, direction: str = "horizontal") -> PatternSpec:
    """SLStudio's Gray codec: white, black, then the 10 most significant column bits (6 on rows), no inverses.

    SLStudio codes ``ceil(log2(width))`` bits and shows the top 10 of them, so
    the least significant bits are never projected: that is a Gray code of
    ``x >> (ceil(log2 W) - 10)``, a stripe of 2 px for 1824 columns. Bits are
    decided against the mean of the white and black frames.
    """
    columns, rows = _directions(direction)
    if columns and bits_for(width) < SLSTUDIO_COLUMN_BITS:
        raise FacescanError(f"SLStudio's Gray codec shows {SLSTUDIO_COLUMN_BITS} column bits, which needs a projector "
                            f"wider than {2 ** (SLSTUDIO_COLUMN_BITS - 1)} px, got {width}")
    if rows and bits_for(height) < SLSTUDIO_ROW_BITS:
        raise FacescanError(f"SLStudio's Gray codec shows {SLSTUDIO_ROW_BITS} row bits, which needs a projector "
                            f"taller than {2 ** (SLSTUDIO_ROW_BITS - 1)} px, got {height}")
    stripe = 2 ** (bits_for(width) - SLSTUDIO_COLUMN_BITS)
    row_stripe = 2 ** (bits_for(height) - SLSTUDIO_ROW_BITS)
    suffix = "" if direction == "horizontal" else f":{direction}"
    return PatternSpec(width, height, stripe=stripe, row_stripe=row_stripe, columns=columns, rows=rows, gray="reference",
                       reference_position="first", name=f"{SLSTUDIO_GRAY_PRESET}:{width}x{height}{suffix}")


def slstudio_2x3_spec(width: int, height: int, direction: str = "horizontal", *, name: str = "") -> PatternSpec:
    """SLStudio's 2x3 phase codec: a 3-step shift at a period of 1/16 of the projector, then a 3-step cue of one period.

    Per coded direction (columns first): I_n = 0.5 + 0.5 cos(2 pi x / P - 2 pi n / 3)
    with P = width / 16 (height / 16 on rows), then the same with P = width;
    no Gray code and no white or black frame (SLStudio's calibration sequences are
    this codec in both directions).
    """
    columns, rows = _directions(direction)
    suffix = "" if direction == "horizontal" else f":{direction}"
    return PatternSpec(width, height, stripe=1, columns=columns, rows=rows, phase_steps=3, gray="none",
                       references=False, unwrap="cue", phase_period=width / SLSTUDIO_PERIODS,
                       phase_row_period=height / SLSTUDIO_PERIODS,
                       name=name or f"{SLSTUDIO_2X3_PRESET}:{width}x{height}{suffix}")


def multifreq_spec(width: int = 1024, height: int = 768, *, phase_steps: int = 4, period: int = 16) -> PatternSpec:
    """Phase only, unwrapped by two longer periods: one spanning the projector and one in between (temporal unwrapping)."""
    span = float(max(width, height))
    middle = float(round(math.sqrt(span * period)))
    return PatternSpec(width, height, phase_steps=phase_steps, gray="none", unwrap="heterodyne",
                       phase_period=float(period), extra_periods=(span, middle), references=True,
                       name=f"{MULTIFREQ_PRESET}:{width}x{height}")


# name -> (one-line description, factory(width, height, options dict))
def _facescan(w, h, kw):
    unknown = set(kw) - {"stripe", "steps"}
    if unknown:
        raise FacescanError(f"unknown pattern option(s) {sorted(unknown)}: use stripe= and steps=")
    return default_spec(w, h, stripe=int(kw.get("stripe", 8)), phase_steps=int(kw.get("steps", 4)))


def _no_options(factory, preset):
    def make(w, h, kw):
        if kw:
            raise FacescanError(f"{preset} takes no options, got {sorted(kw)}")
        return factory(w, h)
    return make


def _with_direction(factory, preset):
    def make(w, h, kw):
        unknown = set(kw) - {"dir"}
        if unknown:
            raise FacescanError(f"{preset} takes only dir=horizontal|vertical|both, got {sorted(unknown)}")
        return factory(w, h, kw.get("dir", "horizontal"))
    return make


PRESETS = {
    DEFAULT_PRESET: ("Gray code to 8 px with inverses + 4-step phase (period 16 px), columns and rows",
                     _no_options(default_spec, DEFAULT_PRESET)),
    "facescan": ("the default with options: facescan:WxH[:stripe=8][:steps=4]", _facescan),
    OPENCV_PRESET: ("OpenCV GrayCodePattern: Gray code to the pixel with inverses, columns and rows, white, black",
                    _no_options(opencv_graycode_spec, OPENCV_PRESET)),
    SLSTUDIO_GRAY_PRESET: ("SLStudio CodecGrayCode: white, black, 10 column Gray bits (MSB first, no inverses) "
                           "[:dir=vertical|both]", _with_direction(slstudio_gray_spec, SLSTUDIO_GRAY_PRESET)),
    SLSTUDIO_2X3_PRESET: ("SLStudio CodecPhaseShift2x3: 3-step phase at 1/16 of the projector + 3-step cue "
                          "[:dir=vertical|both]", _with_direction(slstudio_2x3_spec, SLSTUDIO_2X3_PRESET)),
    SLSTUDIO_CALIBRATION_PRESET: ("SLStudio CodecCalibration: the 2x3 codec on columns and rows (12 frames)",
                                  _no_options(lambda w, h: slstudio_2x3_spec(
                                      w, h, "both", name=f"{SLSTUDIO_CALIBRATION_PRESET}:{w}x{h}"),
                                      SLSTUDIO_CALIBRATION_PRESET)),
    MULTIFREQ_PRESET: ("white, black, 4-step phase at 16 px unwrapped by two longer periods (temporal)",
                       _no_options(multifreq_spec, MULTIFREQ_PRESET)),
}


def presets_help() -> str:
    """One line per preset name, for command-line help."""
    return "; ".join(f"{name}:WxH ({text})" for name, (text, _) in PRESETS.items())


def parse_patterns(text: str) -> PatternSpec:
    """A spec from a command-line name: PRESET:WxH[:key=value...] (see `PRESETS`)."""
    m = re.fullmatch(r"\s*([a-z0-9-]+):(\d+)x(\d+)((?::[a-z_]+=[a-z0-9]+)*)\s*", str(text))
    if not m:
        raise FacescanError(f"unknown pattern set {text!r}: use PRESET:WIDTHxHEIGHT with a preset among "
                            f"{', '.join(PRESETS)} (e.g. opencv-graycode:1024x768, slstudio-gray:1824x1140)")
    kind, w, h, opts = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
    if kind not in PRESETS:
        raise FacescanError(f"unknown pattern set kind {kind!r}: use one of {', '.join(PRESETS)}")
    kw = dict(o.split("=") for o in opts.strip(":").split(":") if o)
    return PRESETS[kind][1](w, h, kw)


# ---------------------------------------------------------------------------- images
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


def _phase_profiles(length: int, period: float, steps: int) -> np.ndarray:
    """(steps, length) float32 in [0, 1]: 0.5 + 0.5 cos(2 pi x / P - 2 pi n / N)."""
    x = np.arange(length, dtype=np.float64)
    n = np.arange(steps, dtype=np.float64)[:, None]
    return (0.5 + 0.5 * np.cos(2 * np.pi * x / period - 2 * np.pi * n / steps)).astype(np.float32)


def generate_patterns(spec: PatternSpec) -> np.ndarray:
    """All projector images of `spec`, in capture order.

    Returns
    -------
    patterns : (K, Hp, Wp) float32
        Linear projector intensity in [0, 1], K = spec.n_frames, row 0 at the
        top and column 0 at the left as seen from the projector.
    """
    W, H = spec.projector_width, spec.projector_height
    out = np.empty((spec.n_frames, H, W), dtype=np.float32)
    gray = {"columns": _gray_profiles(W, spec.stripe, spec.column_bits) if spec.column_bits else None,
            "rows": _gray_profiles(H, spec.row_stripe_px, spec.row_bits) if spec.row_bits else None}
    phase = {}
    for axis, length in (("columns", W), ("rows", H)):
        for s, period in enumerate(spec.phase_periods(axis)):
            phase[axis, s] = _phase_profiles(length, period, spec.phase_steps)
    for f in spec.frames():
        if f.role == ROLE_WHITE:
            out[f.index] = 1.0
            continue
        if f.role == ROLE_BLACK:
            out[f.index] = 0.0
            continue
        if f.role in (ROLE_GRAY_COLUMN, ROLE_GRAY_ROW):
            profile = gray[f.axis][f.bit]
            if f.inverse:
                profile = 1.0 - profile
        else:
            profile = phase[f.axis, f.phase_set][f.step]
        out[f.index] = profile[None, :] if f.axis == "columns" else profile[:, None]
    return out
