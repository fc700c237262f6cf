"""Simulated subjects: reproducible identities, twins, and the standard expression set.

A subject is a draw of the ICT model's 100 identity weights, ``w ~ N(0, 1)``,
from a seed: the same seed always gives the same face. An expression is a set
of blendshape weights in [0, 1] (ICT's ARKit names); the expression model is
the model's own linear blendshapes, named ``EXPRESSION_MODEL = "ict-linear"``
in every result.

Twins
-----
`twin_of(subject, seed)` makes a near-identical sibling: ``w_twin = w +
TWIN_SIGMA * N(0, 1)`` on every identity mode, with ``TWIN_SIGMA = 0.3``.
Every mode is perturbed (real twins differ a little everywhere, not in one
feature), and a third of a standard deviation keeps the faces near-identical:
measured on the narrow face area (vertices 0..6705, 20 pairs), the mean vertex
distance between twins is 1.24 mm (0.70-1.97) against 5.63 mm (3.88-9.24)
between unrelated subjects. That is well above the scanner's 0.2 mm depth
noise, so twins are distinguishable, but far below strangers.

Expressions
-----------
`standard_expressions()` returns the neutral face (index 0, the gallery
instance) followed by 26 probe expressions in a fixed order: symmetric and
asymmetric smiles, frowns, cheek puffs, pucker, brow raises, winks, and jaw
openings of several amounts alone or with smiles, surprise and shouting.
Ten of the 26 have an open mouth (``jawOpen >= 0.3``); the order interleaves
closed, closed, open, so any prefix of length k holds about k/3 open mouths
(`select_expressions(k)`). Strength (mild, moderate, strong, extreme) is the
intended intensity, set per expression in the table: 5 mild, 8 moderate,
8 strong, 5 extreme. It is labelled by hand because a measured size (the RMS
displacement of the narrow face, `expression_displacement_mm`, also written to
dataset manifests) is dominated by the jaw: ``jawOpen 0.3`` moves the face
more than a broad closed smile. On average the measure still rises with the
label (mild 2.4 mm, extreme 9.3 mm).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from facescan.errors import FacescanError

EXPRESSION_MODEL = "ict-linear"
N_IDENTITY = 100
TWIN_SIGMA = 0.3
# A mouth counts as open when the jaw opens at least this much (every open
# expression in the set is at or above it, every closed one has jawOpen = 0).
MOUTH_OPEN_JAW = 0.3
STRENGTHS = ("mild", "moderate", "strong", "extreme")


@dataclass(frozen=True)
class Subject:
    """One simulated person.

    Attributes
    ----------
    seed : int
        The seed the identity was drawn from.
    identity : (100,) float64
        Identity weights, in standard deviations of each ICT mode.
    twin_seed : int or None
        For a twin, the seed of the subject it was derived from.
    """

    seed: int
    identity: np.ndarray = field(repr=False)
    twin_seed: int | None = None

    @property
    def is_twin(self) -> bool:
        return self.twin_seed is not None


@dataclass(frozen=True)
class Expression:
    """A named blendshape combination with its labels.

    Attributes
    ----------
    name : str
        Stable identifier ('neutral', 'smile_mild', ...).
    weights : dict[str, float]
        Blendshape name -> weight in [0, 1]; empty for neutral.
    mouth_open : bool
        True when ``weights['jawOpen'] >= MOUTH_OPEN_JAW``.
    strength : str
        'neutral' or one of STRENGTHS (see module docstring).
    """

    name: str
    weights: dict
    mouth_open: bool
    strength: str


def _check_seed(seed) -> int:
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise FacescanError(f"a subject seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def draw_subject(seed: int) -> Subject:
    """The subject of `seed`: identity weights (100,) ~ N(0, 1), reproducible."""
    seed = _check_seed(seed)
    identity = np.random.default_rng([seed, 0x1D]).standard_normal(N_IDENTITY)
    return Subject(seed=seed, identity=identity)


def twin_of(subject: Subject, seed: int) -> Subject:
    """A near-identical twin of `subject`: ``w + TWIN_SIGMA * N(0, 1)`` drawn from `seed`."""
    seed = _check_seed(seed)
    if seed == subject.seed:
        raise FacescanError(f"a twin needs a seed of its own; {seed} is the seed of the subject it copies")
    offset = np.random.default_rng([seed, 0x7F1]).standard_normal(subject.identity.shape)
    return Subject(seed=seed, identity=subject.identity + TWIN_SIGMA * offset, twin_seed=subject.seed)


# The 26 probe expressions, in the interleaved order closed, closed, open (see module docstring).
_PROBES: tuple[tuple[str, str, dict], ...] = (
    ("smile_mild", "mild", {"mouthSmile_L": 0.35, "mouthSmile_R": 0.35}),
    ("frown", "moderate", {"mouthFrown_L": 0.6, "mouthFrown_R": 0.6, "browDown_L": 0.5, "browDown_R": 0.5,
               "mouthShrugLower": 0.3}),
    ("jaw_open_slight", "mild", {"jawOpen": 0.3}),
    ("smile_left", "moderate", {"mouthSmile_L": 0.7, "cheekSquint_L": 0.4, "mouthDimple_L": 0.3}),
    ("puff_cheeks", "strong", {"cheekPuff_L": 0.9, "cheekPuff_R": 0.9, "mouthPucker": 0.2}),
    ("surprise", "extreme", {"jawOpen": 0.6, "browInnerUp_L": 0.9, "browInnerUp_R": 0.9, "browOuterUp_L": 0.9,
                  "browOuterUp_R": 0.9, "eyeWide_L": 0.8, "eyeWide_R": 0.8, "mouthFunnel": 0.2}),
    ("brows_raised", "strong", {"browInnerUp_L": 0.8, "browInnerUp_R": 0.8, "browOuterUp_L": 0.8, "browOuterUp_R": 0.8,
                      "eyeWide_L": 0.5, "eyeWide_R": 0.5}),
    ("pucker", "strong", {"mouthPucker": 0.9, "mouthFunnel": 0.2}),
    ("smile_open", "moderate", {"jawOpen": 0.35, "mouthSmile_L": 0.7, "mouthSmile_R": 0.7, "cheekSquint_L": 0.4,
                    "cheekSquint_R": 0.4}),
    ("smile_right", "mild", {"mouthSmile_R": 0.6, "mouthDimple_R": 0.3}),
    ("lips_pressed", "moderate", {"mouthPress_L": 0.7, "mouthPress_R": 0.7, "mouthRollLower": 0.4, "mouthRollUpper": 0.4}),
    ("jaw_open_half", "moderate", {"jawOpen": 0.55}),
    ("smile_broad", "strong", {"mouthSmile_L": 0.85, "mouthSmile_R": 0.85, "cheekSquint_L": 0.5, "cheekSquint_R": 0.5,
                     "eyeSquint_L": 0.3, "eyeSquint_R": 0.3}),
    ("puff_left", "moderate", {"cheekPuff_L": 0.8}),
    ("laugh", "extreme", {"jawOpen": 0.7, "mouthSmile_L": 1.0, "mouthSmile_R": 1.0, "cheekSquint_L": 0.7,
               "cheekSquint_R": 0.7, "eyeSquint_L": 0.5, "eyeSquint_R": 0.5}),
    ("sad", "moderate", {"browInnerUp_L": 0.7, "browInnerUp_R": 0.7, "mouthFrown_L": 0.5, "mouthFrown_R": 0.5,
             "mouthShrugLower": 0.3, "mouthPress_L": 0.2, "mouthPress_R": 0.2}),
    ("sneer", "strong", {"noseSneer_L": 0.8, "noseSneer_R": 0.8, "mouthUpperUp_L": 0.3, "mouthUpperUp_R": 0.3,
               "browDown_L": 0.3, "browDown_R": 0.3}),
    ("smile_open_left", "strong", {"jawOpen": 0.4, "mouthSmile_L": 0.8, "mouthSmile_R": 0.2, "cheekSquint_L": 0.4}),
    ("eyes_closed", "mild", {"eyeBlink_L": 1.0, "eyeBlink_R": 1.0, "cheekSquint_L": 0.3, "cheekSquint_R": 0.3}),
    ("mouth_left", "strong", {"mouthLeft": 0.7, "jawLeft": 0.3}),
    ("say_oh", "moderate", {"jawOpen": 0.45, "mouthFunnel": 0.5, "mouthPucker": 0.3}),
    ("wink_left", "mild", {"eyeBlink_L": 1.0, "mouthSmile_L": 0.4, "cheekSquint_L": 0.5}),
    ("frown_extreme", "extreme", {"mouthFrown_L": 1.0, "mouthFrown_R": 1.0, "browDown_L": 1.0, "browDown_R": 1.0,
                       "noseSneer_L": 0.6, "noseSneer_R": 0.6, "mouthShrugLower": 0.6, "mouthPress_L": 0.5,
                       "mouthPress_R": 0.5}),
    ("jaw_open_right", "strong", {"jawOpen": 0.5, "jawRight": 0.4}),
    ("shout", "extreme", {"jawOpen": 0.9, "mouthStretch_L": 0.6, "mouthStretch_R": 0.6, "browDown_L": 0.4,
               "browDown_R": 0.4, "eyeSquint_L": 0.4, "eyeSquint_R": 0.4, "noseSneer_L": 0.3,
               "noseSneer_R": 0.3}),
    ("jaw_open_full", "extreme", {"jawOpen": 1.0}),
)
N_PROBE_EXPRESSIONS = len(_PROBES)


def expression_displacement_mm(model, weights: dict) -> float:
    """RMS displacement (mm) of the mean face's narrow face area under blendshape `weights`."""
    face = slice(0, model.narrow_face_last_vertex + 1)
    delta = np.zeros_like(model.neutral[face], dtype=np.float64)
    for name, value in weights.items():
        delta += value * model.expression_modes[model.expression_index(name), face]
    return float(np.sqrt((delta ** 2).sum(axis=1).mean()))


def standard_expressions() -> list[Expression]:
    """Neutral (index 0) plus the 26 probe expressions, labelled open/closed and by strength."""
    expressions = [Expression("neutral", {}, False, "neutral")]
    for name, strength, weights in _PROBES:
        expressions.append(Expression(name, dict(weights), weights.get("jawOpen", 0.0) >= MOUTH_OPEN_JAW, strength))
    return expressions


def select_expressions(count: int) -> list[Expression]:
    """Neutral plus the first `count` (0..26) probe expressions of the standard set."""
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or not 0 <= count <= N_PROBE_EXPRESSIONS:
        raise FacescanError(f"the standard expression set has {N_PROBE_EXPRESSIONS} probe expressions; "
                            f"asked for {count!r} (give 0..{N_PROBE_EXPRESSIONS})")
    return standard_expressions()[: count + 1]
