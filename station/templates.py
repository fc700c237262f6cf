"""What a scan becomes in a gallery: the canonical form of a scan or form file, the matchers that sign it, its summary.

The single-scan commands (`enroll`, `identify`, `verify`), batch enrollment and
the station all make templates here, so a template is the same whichever path made it.
"""

from __future__ import annotations

import math
from pathlib import Path

from facescan.errors import FacescanError


def load_form(path: str | Path, *, space: str = "r3", radius: float | None = None, n_points: int = 2500,
              iterations: int | None = None, units: str = "auto", frame: str = "auto"):
    """A CanonicalForm from a .npz form file, or by canonizing a mesh file of any supported format.

    `units` and `frame` say how to read a mesh from another tool ('auto': its own statement, else its
    size; its orientation estimated from the mesh); facescan's own PLY scans state both.
    """
    from facescan.geometry.mesh_formats import MESH_EXTENSIONS
    from facescan.recognition.canonical import CanonicalForm
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no file at {path}")
    if path.suffix.lower() == ".npz":
        return CanonicalForm.load(path)
    if path.suffix.lower() not in MESH_EXTENSIONS:
        raise FacescanError(f"{path}: expected a face scan ({', '.join(MESH_EXTENSIONS)}) or a canonical form (.npz)")
    from facescan.geometry.mesh_formats import read_mesh
    from facescan.recognition.canonize import canonize
    surface = read_mesh(path, units=units)
    form = canonize(surface, space=space, radius=radius, n_points=n_points, iterations=iterations, frame=frame)
    if "input_units" in surface.meta:
        form.meta["input_units"] = surface.meta["input_units"]
    return form


def form_method(form) -> str:
    return form.meta.get("method", form.space)


def choose_matcher(name: str | None, form):
    from facescan.recognition.matchers import default_matcher, get_matcher
    return get_matcher(name or default_matcher(form_method(form)))


def form_summary(form) -> dict:
    return dict(space=form.space, radius=None if math.isinf(form.radius) else form.radius, n_points=form.n_points,
                stress=form.stress, iterations=form.iterations, converged=form.meta.get("converged"),
                mouth_open=form.meta.get("mouth_open"), timings=form.meta.get("timings", {}),
                input_units=form.meta.get("input_units"), orientation=form.meta.get("orientation"))
