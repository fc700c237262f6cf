"""The Matcher interface, and the (P, G) dissimilarity matrix every matcher fills.

A matcher turns a canonical form into a `Signature` and two signatures into a dissimilarity
(>= 0, small = same face). The matchers themselves are in `basic_matchers` (one signature of one
form), `composite_matchers` (built from other matchers) and `sphere_matchers` (S^3 tangent
space); `matchers` names them.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from facescan.errors import FacescanError
from facescan.recognition.canonical import CanonicalForm, Signature


class Matcher:
    """Base class: a named signature of a canonical form and a dissimilarity of two signatures.

    ``name`` is the registry name, ``space`` the model space of the forms it reads ('r3', 's3',
    's2', or 'rigid' for the cropped surface every form carries), ``trainable`` whether `fit`
    learns anything. A matcher may also have a vectorized ``matrix(probes, gallery)``, and mark
    ``costly_signature`` (evaluation then makes signatures in worker processes) or
    ``parallel_rows`` (its costly matrix may be split by probe rows).
    """

    name: str = ""
    space: str = ""
    trainable: bool = False

    def signature(self, form: CanonicalForm) -> Signature:
        """The signature of one canonical form (options recorded in ``meta['options']``)."""
        raise NotImplementedError

    def dissimilarity(self, a: Signature, b: Signature) -> float:
        """>= 0, small = same face; FacescanError for signatures of another matcher or other options."""
        raise NotImplementedError

    def fit(self, signatures: Sequence[Signature], labels: Sequence) -> None:
        """Learn from a training split (never from test subjects). Default: nothing to learn."""

    def __getstate__(self) -> dict:
        # sent to worker processes with its options; per-signature caches (KD-trees keyed by id()) stay home
        return {k: v for k, v in self.__dict__.items() if k not in ("_cache", "_bases")}

    # --- checks shared by subclasses -------------------------------------------------------
    def _check_form(self, form: CanonicalForm) -> None:
        """Refuse what is not a CanonicalForm of this matcher's space (a 'rigid' matcher reads any form's crop)."""
        if not isinstance(form, CanonicalForm):
            raise FacescanError(f"matcher '{self.name}' needs a CanonicalForm, got {type(form).__name__}")
        wanted = "r3" if self.space == "rigid" else self.space
        if self.space != "rigid" and form.space != wanted:
            raise FacescanError(f"matcher '{self.name}' compares {wanted} canonical forms; this form is in "
                                f"{form.space} (canonize with space='{wanted}' or pick a {form.space} matcher)")

    def _check_pair(self, a: Signature, b: Signature) -> None:
        """Refuse signatures made by another matcher, or by this one with other options."""
        check_made_by(self.name, a, b)
        if a.meta.get("options") != b.meta.get("options"):
            raise FacescanError(f"'{self.name}' signatures made with different options: "
                                f"{a.meta.get('options')} vs {b.meta.get('options')}; re-enroll with one setting")


def check_made_by(name: str, *signatures: Signature) -> None:
    """Refuse signatures that matcher `name` did not make (their values mean something else)."""
    for s in signatures:
        if s.matcher != name:
            raise FacescanError(f"signature made by matcher '{s.matcher}' given to matcher '{name}'")


def dissimilarity_matrix(matcher: Matcher, probes: Sequence[Signature], gallery: Sequence[Signature]) -> np.ndarray:
    """(P, G) float64 dissimilarities of every probe to every gallery signature.

    Vectorized by the matcher's ``matrix`` when it has one (vector signatures, cohort
    normalizations), else one `dissimilarity` call per pair.
    """
    if hasattr(matcher, "matrix"):
        return np.asarray(matcher.matrix(list(probes), list(gallery)), dtype=np.float64)
    out = np.empty((len(probes), len(gallery)))
    for i, p in enumerate(probes):
        for j, g in enumerate(gallery):
            out[i, j] = matcher.dissimilarity(p, g)
    return out


def squared_distances(p: np.ndarray, g: np.ndarray) -> np.ndarray:
    """(P, G) squared Euclidean distances between the rows of p (P, k) and g (G, k), clipped at 0."""
    d = (p * p).sum(1)[:, None] + (g * g).sum(1)[None, :] - 2 * p @ g.T
    return np.maximum(d, 0.0)
