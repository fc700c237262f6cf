"""Frame-order checks: a capture whose frames are swapped, duplicated or lagged by one exposure is refused, naming them.

Frames in the wrong order decode into garbage without any pixel looking bad
on its own (a Gray pattern swapped with its inverse flips one bit everywhere),
so each check tests a property the whole sequence must have, on a subsample
of the lit pixels (a few thousand; milliseconds):

- white brighter than black, and each Gray pattern + inverse = white + black;
- no two frames alike (a duplicated frame, a camera that delivered the same
  exposure twice);
- Gray bit planes in order of stripe frequency: bit k (most significant
  first) changes about twice as often across the image as bit k - 1, so a
  plane that changes far more often than a later one is out of place;
- each Gray bit the right way round: with the bits above it, a correct bit
  keeps the decoded stripe index rising in the direction the coarser bits
  rise; a pattern swapped with its inverse (or a bit against white/black
  inverted) reverses it below that bit (a swap of the most significant pair
  mirrors the whole code, which only a phase or a calibration can tell);
- each phase frame correlates best with its own step of the sinusoid
  predicted from an independent coarse position (the Gray code, or the next
  longer period);
- each phase set of a phase-only code consistent with the others; a swap
  that mirrors a set is told from the same swap in another set by the
  direction of the decoded coordinate (`_chain_rises`);
- a one-frame lag: when the sequence fails but the same sequence read one
  frame later passes, its missing last frame rebuilt from the others where the
  codec fixes it (`_complete_last`), the camera delivered each exposure one
  frame late.

`check_frame_order` raises FacescanError with the first problem found;
`order_problems` lists them.
"""

from __future__ import annotations

import numpy as np

from facescan.acquisition.patterns import PatternSpec, gray_decode
from facescan.errors import FacescanError

MAX_SAMPLES = 6000
# Two frames are "the same exposure" when fewer than this share of lit pixels differ by more than
# DUPLICATE_STEP of the white-black contrast.
DUPLICATE_FRACTION = 0.01
DUPLICATE_STEP = 0.08
# A Gray plane changing this many times more often than a later (finer) plane is out of order.
FREQUENCY_RATIO = 1.6
# Stripe-index steps against the coarser bits' direction on more than this share of steps: a reversed bit.
REVERSED_SHARE = 0.75
MIN_STEPS = 30
# Median |pattern + inverse - white - black| / contrast above this: not a complementary pair.
MAX_PAIR_MISMATCH = 0.25
# A Gray plane takes part in the frequency test when at least this share of neighbour pairs read it cleanly.
RESOLVED_SHARE = 0.5
# ...and when it changes at most once in this many neighbour steps (finer planes alias on the sensor).
MAX_RESOLVED_RATE = 0.3
# Phase: mean cos(measured - predicted phase); a swap must gain this much to be named, and a sound set
# scores above the floor (2 / pi for a Gray reference, whose stripe centre is off by up to a quarter period).
PHASE_GAIN = 0.1
MIN_PHASE_AGREEMENT = 0.3


def _sample(lit: np.ndarray, max_samples: int = MAX_SAMPLES, seed: int = 0):
    """(rows, cols) of a fixed random sample of lit pixels that have lit right and lower neighbours."""
    inner = lit.copy()
    inner[-1, :] = False
    inner[:, -1] = False
    inner[:-1, :] &= lit[1:, :]
    inner[:, :-1] &= lit[:, 1:]
    rows, cols = np.nonzero(inner)
    if len(rows) > max_samples:
        pick = np.random.default_rng(seed).choice(len(rows), max_samples, replace=False)
        rows, cols = rows[pick], cols[pick]
    return rows, cols


class _Samples:
    """Frame values at the sample pixels and their right (dx) and lower (dy) neighbours."""

    def __init__(self, frames, rows, cols):
        self.here = frames[:, rows, cols].astype(np.float32)
        self.right = frames[:, rows, cols + 1].astype(np.float32)
        self.below = frames[:, rows + 1, cols].astype(np.float32)


def _contrast(spec: PatternSpec, s: _Samples, where: str = "here") -> np.ndarray:
    v = getattr(s, where)
    if spec.references:
        return np.abs(v[spec.white_index] - v[spec.black_index])
    idx = spec.phase_indices("columns" if spec.phase_sets("columns") else "rows")
    N = len(idx)
    z = sum(v[k] * np.exp(2j * np.pi * n / N) for n, k in enumerate(idx))
    return (4.0 / N) * np.abs(z)


def _bit_planes(spec: PatternSpec, axis: str, v: np.ndarray, contrast: np.ndarray):
    """(bits, clean) (n_bits, m) bool: each Gray bit at the samples and whether it was read with a clear margin."""
    pairs = spec.gray_pairs(axis)
    if not pairs:
        return None, None
    if spec.inverse_frames:
        diff = np.stack([v[i] - v[j] for i, j in pairs])
        margin = 0.25 * contrast
    else:
        mid = 0.5 * (v[spec.white_index] + v[spec.black_index])
        diff = np.stack([v[i] - mid for i, _ in pairs])
        margin = 0.125 * contrast
    return diff > 0, np.abs(diff) > margin


def _pair_problems(spec, s, contrast):
    out = []
    if not spec.references:
        return out
    white, black = s.here[spec.white_index], s.here[spec.black_index]
    if float(white.mean()) <= float(black.mean()):
        out.append((f"the white frame {spec.describe_frame(spec.white_index)} is not brighter than the black frame "
                    f"{spec.describe_frame(spec.black_index)}: the frames are out of order or the projector was off",
                    (spec.white_index, spec.black_index)))
    if spec.inverse_frames:
        wb = white + black
        c = np.maximum(contrast, 1e-6)
        for axis in ("columns", "rows"):
            for bit, (i, j) in enumerate(spec.gray_pairs(axis)):
                med = float(np.median(np.abs(s.here[i] + s.here[j] - wb) / c))
                if med > MAX_PAIR_MISMATCH:
                    out.append((f"frames #{i} and #{j} should be the Gray {axis} bit {bit} pattern and its inverse, "
                                f"but they are not complementary (median |pattern + inverse - white - black| = "
                                f"{med:.2f} of the white-black contrast): frames are out of order, missing or from "
                                "another capture", (i, j)))
    return out


def _duplicate_problems(spec, s, contrast):
    out = []
    v = s.here
    step = DUPLICATE_STEP * np.maximum(contrast, 1e-6)
    K = len(v)
    # A pattern may be dark (or lit) over all the camera sees, when the object covers only part of the
    # projector's field: equal to the black (white) frame, but no duplicate. Frames that stand in for a
    # pattern are caught by the pattern checks (a Gray pair that is not complementary, a phase out of step).
    references = {k for k in (spec.white_index, spec.black_index) if k >= 0}
    for a in range(K):
        for b in range(a + 1, K):
            if (a in references) != (b in references):
                continue
            if np.mean(np.abs(v[a] - v[b]) > step) < DUPLICATE_FRACTION:
                out.append((f"frames {spec.describe_frame(a)} and {spec.describe_frame(b)} are the same image: a "
                            "frame was duplicated (or the camera delivered one exposure twice)", (a, b)))
    return out


def _gray_problems(spec, s, contrast):
    out = []
    c_right = _contrast(spec, s, "right")
    c_below = _contrast(spec, s, "below")
    for axis in ("columns", "rows"):
        pairs = spec.gray_pairs(axis)
        if len(pairs) < 2:
            continue
        b0, k0 = _bit_planes(spec, axis, s.here, contrast)
        bx, kx = _bit_planes(spec, axis, s.right, c_right)
        by, ky = _bit_planes(spec, axis, s.below, c_below)
        # Transition rate of each plane among clean neighbour pairs (both directions: any rig rotation).
        rate = []
        for k in range(len(pairs)):
            ok_x, ok_y = k0[k] & kx[k], k0[k] & ky[k]
            n = ok_x.sum() + ok_y.sum()
            changes = (ok_x & (b0[k] != bx[k])).sum() + (ok_y & (b0[k] != by[k])).sum()
            # Planes finer than the camera resolves are read cleanly on few pixels and say nothing.
            rate.append(changes / n if n >= max(MIN_STEPS, RESOLVED_SHARE * 2 * len(ok_x)) else np.nan)
        rate = np.array(rate)
        worst, culprit = FREQUENCY_RATIO, None
        for a in range(len(pairs)):
            for b in range(a + 1, len(pairs)):
                if np.isfinite(rate[a]) and np.isfinite(rate[b]) and 0.01 < rate[a] <= MAX_RESOLVED_RATE and \
                        rate[a] / max(rate[b], 1e-3) > worst:
                    worst, culprit = rate[a] / max(rate[b], 1e-3), (a, b)
        if culprit is not None:
            a, b = culprit
            if True:
                    frames = tuple(i for i in (*pairs[a], *pairs[b]) if i >= 0)
                    out.append((f"the Gray {axis} bit planes are out of order: bit {a} changes {rate[a] / max(rate[b], 1e-3):.1f}x "
                                f"as often as the finer bit {b} (frames {', '.join(spec.describe_frame(i) for i in frames)}"
                                "): two bits' frames are swapped", frames))
                    return out
        # Direction of the stripe index, coarse to fine.
        n_bits = len(pairs)
        reference_sign = None
        for m in range(1, n_bits + 1):
            steps_plus = steps_minus = 0
            for other, okn in ((bx, kx), (by, ky)):
                clean = np.all(k0[:m] & okn[:m], axis=0)
                idx_here = gray_decode(_pack(b0[:m]))
                idx_next = gray_decode(_pack(other[:m]))
                d = (idx_next - idx_here)[clean]
                small = np.abs(d) == 1   # one stripe apart: a block boundary of a reversed bit jumps further
                steps_plus += int((d[small] > 0).sum())
                steps_minus += int((d[small] < 0).sum())
            total = steps_plus + steps_minus
            if total < MIN_STEPS:
                continue
            sign = 1 if steps_plus >= steps_minus else -1
            share = max(steps_plus, steps_minus) / total
            if reference_sign is None:
                reference_sign = sign if share >= REVERSED_SHARE else None
                continue
            if sign != reference_sign and share >= REVERSED_SHARE:
                bit = m - 1
                i, j = pairs[bit]
                what = (f"frames {spec.describe_frame(i)} and {spec.describe_frame(j)} (the Gray {axis} bit {bit} "
                        "pattern and its inverse) are swapped" if j >= 0 else
                        f"frame {spec.describe_frame(i)} (the Gray {axis} bit {bit}) is inverted or out of place")
                out.append((f"{what}: below that bit the decoded stripe index runs backwards",
                            tuple(k for k in (i, j) if k >= 0)))
                return out
    return out


def _pack(bits: np.ndarray) -> np.ndarray:
    code = np.zeros(bits.shape[1], np.int64)
    for b in bits:
        code = (code << 1) | b.astype(np.int64)
    return code


def _phase_fraction(v, idx):
    N = len(idx)
    z = sum(v[k] * np.exp(2j * np.pi * n / N) for n, k in enumerate(idx))
    return (np.angle(z) / (2 * np.pi)) % 1.0


def _chain_position(v, sets, size):
    """Phase-only position at the samples: the coarsest set (or the beat of the two coarsest) unwrapping the finer ones.

    Returns ({set number: the coarse position it is unwrapped from}, the finished position), px.
    """
    order = sorted(range(len(sets)), key=lambda k: -float(sets[k][0]))
    fr = {k: _phase_fraction(v, sets[k][1]) for k in order}
    P0 = float(sets[order[0]][0])
    if P0 >= size:
        x = fr[order[0]] * P0
        x = np.where(x >= size - 0.5 + (P0 - size) / 2, x - P0, x)
        rest = order[1:]
    else:
        P1 = float(sets[order[1]][0])
        span = P0 * P1 / (P0 - P1)
        x = ((fr[order[1]] - fr[order[0]]) % 1.0) * span
        rest = order
    refs = {}
    for k in rest:
        refs[k] = x.copy()
        P = float(sets[k][0])
        x = np.rint((x - fr[k] * P) / P) * P + fr[k] * P
    # The coarsest set is checked against the finished position.
    refs.setdefault(order[0], x)
    return refs, x


def _set_agreement(v, idx, period, reference) -> float:
    """Mean cos(measured - predicted phase) of one phase set against a coarse position (1 = perfect)."""
    N = len(idx)
    z = sum(v[f] * np.exp(2j * np.pi * n / N) for n, f in enumerate(idx))
    return float(np.mean(np.cos(np.angle(z) - 2 * np.pi * reference / float(period))))


def _chain_agreement(v, sets, size) -> float:
    """The worst agreement of any set of a phase-only chain with the position it is unwrapped from."""
    refs, _ = _chain_position(v, sets, size)
    return min(_set_agreement(v, sets[k][1], sets[k][0], refs[k]) for k in refs)


def _chain_rises(s, sets, size) -> bool:
    """Whether the finished position rises along the camera axis it varies most along.

    One swap of two frames of an N = 3 set mirrors its phase, so a swap in the
    coarse set and the same swap in the fine set make equally consistent
    chains; they differ in direction. A projector column (row) rises with the
    camera column (row) in any upright rig without a mirror, which breaks the tie.
    """
    _, here = _chain_position(s.here, sets, size)
    _, right = _chain_position(s.right, sets, size)
    _, below = _chain_position(s.below, sets, size)
    dx, dy = np.median(right - here), np.median(below - here)
    return bool((dx if abs(dx) >= abs(dy) else dy) > 0)


def _swapped(sets, k, a, b):
    idx = list(sets[k][1])
    idx[a], idx[b] = idx[b], idx[a]
    return [(p, idx if j == k else i) for j, (p, i) in enumerate(sets)]


def _phase_only_problems(spec, s, axis, sets, size):
    """Order problems of a phase set chain unwrapped without Gray code (cue or heterodyne)."""
    v = s.here
    as_given = _chain_agreement(v, sets, size)
    candidates = []
    for k, (period, idx) in enumerate(sets):
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                trial = _swapped(sets, k, a, b)
                candidates.append((_chain_agreement(v, trial, size), k, idx[a], idx[b], trial))
    best = max(c[0] for c in candidates) if candidates else -np.inf
    if best > as_given + PHASE_GAIN:
        near = [c for c in candidates if c[0] >= best - PHASE_GAIN / 2]
        rising = [c for c in near if _chain_rises(s, c[4], size)]
        score, k, i, j, _ = max(rising or near, key=lambda c: c[0])
        name = "fine phase shift" if k == 0 else "unwrapping phase set"
        return [(f"frames {spec.describe_frame(i)} and {spec.describe_frame(j)} of the {axis} {name} (period "
                 f"{float(sets[k][0]):g} px) are swapped: exchanged, the phase sets agree with each other "
                 f"({score:.2f} against {as_given:.2f})", (i, j))]
    if as_given < MIN_PHASE_AGREEMENT:
        frames = [f for _, idx in sets for f in idx]
        return [(f"the {axis} phase frames ({', '.join(spec.describe_frame(f) for f in frames)}) do not agree with "
                 f"each other (agreement {as_given:.2f}): phase frames are out of order or missing", tuple(frames))]
    return []


def _phase_problems(spec, s, contrast):
    out = []
    v = s.here
    for axis in ("columns", "rows"):
        sets = spec.phase_sets(axis)
        if not sets:
            continue
        size = spec.projector_width if axis == "columns" else spec.projector_height
        pairs = spec.gray_pairs(axis)
        if not (spec.unwrap == "gray" and pairs):
            out += _phase_only_problems(spec, s, axis, sets, size)
            if out:
                return out
            continue
        # The Gray code is an independent coarse position for the phase set.
        bits, _ = _bit_planes(spec, axis, v, contrast)
        stripe = spec.stripe if axis == "columns" else spec.row_stripe_px
        reference = gray_decode(_pack(bits)) * stripe + (stripe - 1) / 2.0
        period, idx = sets[0]
        as_given = _set_agreement(v, idx, period, reference)
        best, swap = as_given, None
        for a in range(len(idx)):
            for b in range(a + 1, len(idx)):
                trial = list(idx)
                trial[a], trial[b] = trial[b], trial[a]
                score = _set_agreement(v, trial, period, reference)
                if score > best:
                    best, swap = score, (idx[a], idx[b])
        if swap is not None and best > as_given + PHASE_GAIN:
            out.append((f"frames {spec.describe_frame(swap[0])} and {spec.describe_frame(swap[1])} of the {axis} "
                        f"phase shift (period {float(period):g} px) are swapped: exchanged they agree with the "
                        f"Gray code ({best:.2f} against {as_given:.2f})", swap))
            return out
        if as_given < MIN_PHASE_AGREEMENT:
            out.append((f"the {axis} phase frames of period {float(period):g} px "
                        f"({', '.join(spec.describe_frame(f) for f in idx)}) do not agree with the Gray code "
                        f"(agreement {as_given:.2f}): phase frames are out of order or missing", tuple(idx)))
            return out
    return out


def _lit(frames: np.ndarray, spec: PatternSpec) -> np.ndarray:
    """Pixels the projector reaches (|white - black|, or the phase modulation, above 2 % of full scale)."""
    if spec.references:
        return np.abs(frames[spec.white_index] - frames[spec.black_index]) > 0.02
    from facescan.acquisition.decoding import phase_shadow
    return phase_shadow(frames.astype(np.float32, copy=False), spec) > 0.02


def order_problems(frames: np.ndarray, spec: PatternSpec, *, lit: np.ndarray | None = None,
                   seed: int = 0, exhaustive: bool = False) -> list:
    """[(message, suspect frame indices)] of the first order check that fails (of every one if `exhaustive`)."""
    frames = np.asarray(frames)
    if lit is None:
        lit = _lit(frames, spec)
    rows, cols = _sample(lit, seed=seed)
    if len(rows) < MIN_STEPS:
        return []
    s = _Samples(frames, rows, cols)
    contrast = _contrast(spec, s)
    found = []
    for check in (_pair_problems, _duplicate_problems, _gray_problems, _phase_problems):
        found += check(spec, s, contrast)
        if found and not exhaustive:
            return found
    return found


def _complete_last(frames: np.ndarray, spec: PatternSpec) -> tuple[np.ndarray, bool]:
    """`frames` with the last frame rebuilt from the others where the codec determines it, and whether it could be.

    A lagged capture read one frame later lacks its last pattern. The codec
    often fixes it anyway: a Gray pattern's inverse is white + black minus the
    pattern (and white or black is a pattern plus its inverse minus the other),
    and the N steps of a phase set sum to N times the offset that every phase
    set (and the mean of white and black) shares.
    """
    out = frames.astype(np.float32, copy=True)
    last = len(frames) - 1
    f = spec.frames()[last]
    refs = spec.references
    if f.bit >= 0 and refs:
        pairs = spec.gray_pairs(f.axis)
        i, j = pairs[f.bit]
        partner = j if last == i else i
        if partner >= 0:
            out[last] = out[spec.white_index] + out[spec.black_index] - out[partner]
            return out, True
    if f.role in ("white", "black") and spec.inverse_frames:
        # Any pattern and its inverse sum to white + black.
        i, j = spec.gray_pairs("columns" if spec.column_bits else "rows")[0]
        other = spec.black_index if f.role == "white" else spec.white_index
        out[last] = out[i] + out[j] - out[other]
        return out, True
    if f.step >= 0:
        sets = spec.phase_sets(f.axis)
        idx = sets[f.phase_set][1]
        others = [k for k in idx if k != last]
        complete = [i for _, i in (*spec.phase_sets("columns"), *spec.phase_sets("rows")) if last not in i]
        if complete:
            offset = np.mean(out[complete[0]], axis=0)
        elif refs:
            offset = 0.5 * (out[spec.white_index] + out[spec.black_index])
        else:
            return out, False
        out[last] = len(idx) * offset - np.sum(out[others], axis=0)
        return out, True
    return out, False


def lag_explains(frames: np.ndarray, spec: PatternSpec) -> bool:
    """Whether the capture is sound once read one frame later (frame k + 1 holding pattern k)."""
    frames = np.asarray(frames)
    later, rebuilt = _complete_last(np.concatenate([frames[1:], frames[-1:]]), spec)
    last = len(frames) - 1
    # The later reading gets its own lit mask: the lagged one's white and black are other patterns.
    lit = _lit(later, spec)
    if len(_sample(lit)[0]) < MIN_STEPS:
        return False        # nothing lit under that reading: no evidence for it
    problems = order_problems(later, spec, lit=lit, exhaustive=True)
    return not [p for p in problems if rebuilt or last not in p[1]]


def check_frame_order(frames: np.ndarray, spec: PatternSpec, *, source: str = "capture",
                      lit: np.ndarray | None = None) -> None:
    """Raise FacescanError naming the suspect frames if `frames` are not in `spec` order (module docstring)."""
    problems = order_problems(frames, spec, lit=lit)
    if not problems:
        return
    if lag_explains(frames, spec):
        raise FacescanError(
            f"{source}: the frames lag the patterns by one exposure (frame #k shows pattern k - 1: frame "
            f"{spec.describe_frame(1)} holds what {spec.describe_frame(0)} should, and so on): the camera delivered "
            "each image one frame late; fix the trigger delay (or the frame shift) and capture again")
    message, _ = problems[0]
    raise FacescanError(f"{source}: {message}")
