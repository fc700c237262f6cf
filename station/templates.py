"""What a scan becomes in a gallery: the canonical form of a scan or form file, the matchers that sign it, its summary.

The single-scan commands (`enroll`, `identify`, `verify`), batch enrollment and
the station all make templates here, so a template is the same whichever path made it.
"""

from __future__ import annotations

import math
from pathlib import Path

from facescan.errors import FacescanError


def load_form(path: str | Path, *, space: str = "r3", radius: float | None = None, n_points: int = 2500,
              iterations: int | None = None):
    """A CanonicalForm from a .npz form file or by canonizing a .ply scan."""
    from facescan.recognition.canonical import CanonicalForm
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no file at {path}")
    if path.suffix.lower() == ".npz":
        return CanonicalForm.load(path)
    if path.suffix.lower() != ".ply":
        raise FacescanError(f"{path}: expected a face scan (.ply) or a canonical form (.npz)")
    from facescan.geometry.mesh_io import read_ply
    from facescan.recognition.canonize import canonize
    return canonize(read_ply(path), space=space, radius=radius, n_points=n_points, iterations=iterations)


def form_method(form) -> str:
    return form.meta.get("method", form.space)


def choose_matcher(name: str | None, form):
    from facescan.recognition.matchers import default_matcher, get_matcher
    return get_matcher(name or default_matcher(form_method(form)))


def form_summary(form) -> dict:
    return dict(space=form.space, radius=None if math.isinf(form.radius) else form.radius, n_points=form.n_points,
                stress=form.stress, iterations=form.iterations, converged=form.meta.get("converged"),
                mouth_open=form.meta.get("mouth_open"), timings=form.meta.get("timings", {}))
