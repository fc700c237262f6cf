"""Synthetic scan databases: subjects x expressions scanned by the virtual range scanner.

`generate_dataset(out_dir, subjects=N, twins=K, expressions=E, seed=S)` writes
one PLY per scan (`s{subject:03d}_e{expression:02d}.ply`, per-vertex albedo =
the scanner's shaded texture) and `manifest.json` (the format in
notes/contracts.md), written last and atomically: a directory without a
manifest is an unfinished dataset. Everything follows from the seed: subject
seeds come from ``default_rng(S)``, and every scan's pose, light and defects
from ``default_rng([S, subject, expression])``, so the albedo choice
(``'subject'`` or ``'shared'``) changes the texture but not the geometry.

Subjects ``0 .. N-K-1`` are independent draws; subject ``N-K+k`` is the twin
of subject ``k`` (`facescan.sim.subjects.twin_of`). In the manifest ``twin_of`` is
symmetric (each member of a pair names the other), ``twin_pairs`` lists
(original, twin), and twins share skin tone but not marks.

Ground-truth landmarks are model vertices of the scanned (posed, expressed)
face mapped into the scan frame, mm: nose tip (Multi-PIE 30), sellion (the
deepest point of the nose bridge on the symmetry plane of the mean face, see
`sellion_vertex`), the outer (48-59) and inner (60-67) lip contours, eye
corners, chin and all 68 Multi-PIE points.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from facescan.geometry.mesh_io import write_ply
from facescan.errors import FacescanError
from facescan.settings import data_file
from facescan.sim.albedo import shared_albedo, subject_albedo
from facescan.sim.range_scanner import Pose, ScannerConfig, scan_face
from facescan.sim.subjects import EXPRESSION_MODEL, N_PROBE_EXPRESSIONS, Expression, Subject, draw_subject, \
    expression_displacement_mm, select_expressions, twin_of

FORMAT = "facescan-dataset"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
CAVITY_REGIONS = ("mouth_socket", "gums_tongue", "teeth")
SPECULAR_REGIONS = ("eyeball_left", "eyeball_right")
ALBEDO_MODES = ("subject", "shared")
SCAN_KEYS = ("file", "subject", "subject_seed", "twin_of", "expression", "weights", "mouth_open", "strength",
             "landmarks", "pose")
NAMED_LANDMARKS = {"right_eye_outer": 36, "right_eye_inner": 39, "left_eye_inner": 42, "left_eye_outer": 45,
                   "mouth_right": 48, "mouth_left": 54, "chin": 8}


def sellion_vertex(model) -> int:
    """Model vertex of the sellion: the smallest z (deepest) on the mean face's midline between nose bridge and brows.

    Searched among face vertices with |x| < 0.5 mm and y between the top of the
    nose bridge (landmark 27) minus 10 mm and the inner brow ends (21, 22).
    """
    v = model.neutral
    lm = v[model.landmarks_68]
    y_low, y_high = lm[27, 1] - 10.0, max(lm[21, 1], lm[22, 1])
    candidates = np.flatnonzero(model.region_mask("face") & (np.abs(v[:, 0]) < 0.5)
                                & (v[:, 1] > y_low) & (v[:, 1] < y_high) & (v[:, 2] > lm[27, 2] - 20.0))
    if candidates.size == 0:
        raise FacescanError("no midline vertices between the nose bridge and the brows: is this the ICT model?")
    return int(candidates[np.argmin(v[candidates, 2])])


def ground_truth_landmarks(model, vertices: np.ndarray, pose) -> dict:
    """Landmark positions (mm, scan frame) of the scanned face.

    Parameters
    ----------
    model : FaceModel
    vertices : (V, 3) float, mm, model frame: the face as scanned (identity + expression)
    pose : facescan.sim.range_scanner.Pose of the scan

    Returns
    -------
    dict
        nose_tip, sellion, chin, eye corners, mouth corners: [x, y, z];
        lip_contour (12 outer, Multi-PIE 48-59), lip_inner (8, 60-67),
        multipie68 (68 points): lists of [x, y, z].
    """
    lm = model.landmarks_68
    scan = pose.apply(vertices[lm])
    out = {"nose_tip": scan[30].tolist(), "sellion": pose.apply(vertices[sellion_vertex(model)]).tolist()}
    out.update({name: scan[i].tolist() for name, i in NAMED_LANDMARKS.items()})
    out["lip_contour"] = scan[48:60].tolist()
    out["lip_inner"] = scan[60:68].tolist()
    out["multipie68"] = scan.tolist()
    return out


@dataclass(frozen=True)
class PlannedSubject:
    """A subject of a dataset: its index, identity and twin relations."""

    index: int
    subject: Subject
    twin_of: int | None
    derived_from: int | None


def plan_subjects(n_subjects: int, n_twins: int, seed: int) -> list[PlannedSubject]:
    """The subjects of a dataset: the last `n_twins` are twins of the first `n_twins` (see module docstring)."""
    check_counts(n_subjects, n_twins, 0)
    seeds = np.random.default_rng(seed).choice(2 ** 31 - 1, size=n_subjects, replace=False)
    first_twin = n_subjects - n_twins
    plan = []
    for i in range(n_subjects):
        if i < first_twin:
            twin = i + first_twin if i < n_twins else None
            plan.append(PlannedSubject(i, draw_subject(int(seeds[i])), twin, None))
        else:
            original = plan[i - first_twin]
            plan.append(PlannedSubject(i, twin_of(original.subject, int(seeds[i])), original.index, original.index))
    return plan


def check_counts(n_subjects, n_twins, n_expressions) -> None:
    """Raise FacescanError unless 1 <= subjects, 0 <= twins <= subjects/2, 0 <= expressions <= 26."""
    for name, value in (("subjects", n_subjects), ("twins", n_twins), ("expressions", n_expressions)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
            raise FacescanError(f"--{name} must be an integer, got {value!r}")
    if n_subjects < 1:
        raise FacescanError(f"--subjects must be at least 1, got {n_subjects}")
    if not 0 <= n_twins <= n_subjects // 2:
        raise FacescanError(f"--twins {n_twins} is impossible with {n_subjects} subjects: each twin pair takes two "
                            f"subjects, so give 0..{n_subjects // 2}")
    if not 0 <= n_expressions <= N_PROBE_EXPRESSIONS:
        raise FacescanError(f"--expressions {n_expressions}: the standard set has {N_PROBE_EXPRESSIONS} probe "
                            f"expressions (plus neutral); give 0..{N_PROBE_EXPRESSIONS}")


def _check_out_dir(out_dir: Path, force: bool) -> None:
    """Refuse a non-empty output folder unless `force`; with `force`, remove only files a dataset writes."""
    if out_dir.exists() and not out_dir.is_dir():
        raise FacescanError(f"{out_dir} exists and is not a folder; give a new or empty folder for the dataset")
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not force:
            raise FacescanError(f"{out_dir} is not empty; choose a new folder or pass --force to replace the "
                                "dataset in it (only its scans and manifest are removed)")
        for path in [*out_dir.glob("s[0-9][0-9][0-9]_e[0-9][0-9].ply"), out_dir / MANIFEST]:
            path.unlink(missing_ok=True)


def scan_expression(model, planned: PlannedSubject, expression_index: int, expression: Expression,
                    albedo: np.ndarray, *, seed: int, config: ScannerConfig):
    """Shape, scan and describe one scan: returns (Surface, manifest scan record without 'file')."""
    vertices = model.shape(planned.subject.identity, expression.weights)
    rng = np.random.default_rng([seed, planned.index, expression_index, 0x5CA])
    grid = scan_face(vertices, model.triangles, albedo, rng=rng, config=config,
                     no_return=model.region_mask(*CAVITY_REGIONS), specular=model.region_mask(*SPECULAR_REGIONS))
    surface = grid.to_surface()
    pose = grid.meta["pose"]
    pose_obj = Pose(R=np.array(pose["R"]), t=np.array(pose["t_mm"]))
    surface.meta.update(subject=planned.index, expression=expression.name, expression_model=EXPRESSION_MODEL)
    record = {
        "subject": planned.index,
        "subject_seed": planned.subject.seed,
        "twin_of": planned.twin_of,
        "expression_index": expression_index,
        "expression": expression.name,
        "weights": {k: float(v) for k, v in expression.weights.items()},
        "mouth_open": bool(expression.mouth_open),
        "strength": expression.strength,
        "displacement_mm": round(expression_displacement_mm(model, expression.weights), 3),
        "landmarks": ground_truth_landmarks(model, vertices, pose_obj),
        "pose": pose,
        "light_direction": grid.meta["light_direction"],
        "exposure": grid.meta["exposure"],
        "defect_counts": grid.meta["defect_counts"],
        "n_vertices": surface.n_vertices,
        "n_faces": surface.n_faces,
    }
    return surface, record


def generate_dataset(out_dir, *, subjects: int, twins: int = 0, expressions: int = N_PROBE_EXPRESSIONS,
                     seed: int = 0, albedo: str = "subject", config: ScannerConfig = ScannerConfig(),
                     force: bool = False, progress: bool = True) -> dict:
    """Scan `subjects` x (neutral + `expressions`) faces into `out_dir`; returns the manifest.

    Raises FacescanError for impossible counts, an unknown albedo mode, a
    non-empty `out_dir` without `force`, or a missing model file (the message
    names FACESCAN_DATA).
    """
    check_counts(subjects, twins, expressions)
    if albedo not in ALBEDO_MODES:
        raise FacescanError(f"--albedo must be one of {ALBEDO_MODES}, got {albedo!r}")
    out_dir = Path(out_dir)
    _check_out_dir(out_dir, force)
    from facescan.sim.face_model import MODEL_FILE, FaceModel
    data_file(MODEL_FILE)  # the settings' message naming FACESCAN_DATA, even when a model is already cached
    model = FaceModel.load()
    plan = plan_subjects(subjects, twins, seed)
    expression_set = select_expressions(expressions)
    out_dir.mkdir(parents=True, exist_ok=True)
    shared = shared_albedo(model) if albedo == "shared" else None
    scans = []
    from tqdm import tqdm
    bar = tqdm(total=len(plan) * len(expression_set), desc="scanning", unit="scan", disable=not progress)
    for planned in plan:
        if shared is not None:
            texture = shared
        else:
            tone_seed = None if planned.derived_from is None else plan[planned.derived_from].subject.seed
            texture = subject_albedo(model, planned.subject.seed, tone_seed=tone_seed)
        for e_index, expression in enumerate(expression_set):
            surface, record = scan_expression(model, planned, e_index, expression, texture, seed=seed, config=config)
            name = f"s{planned.index:03d}_e{e_index:02d}.ply"
            write_ply(surface, out_dir / name)
            scans.append({"file": name, **record})
            bar.update()
    bar.close()
    manifest = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "expression_model": EXPRESSION_MODEL,
        "seed": int(seed),
        "n_subjects": subjects,
        "n_expressions": len(expression_set),
        "albedo": albedo,
        "scanner": {"model": "facescan.sim.range_scanner (z-buffer, see its module docstring for the defect model)",
                    **config.to_dict()},
        "subjects": [{"subject": p.index, "seed": p.subject.seed, "twin_of": p.twin_of,
                      "derived_from": p.derived_from} for p in plan],
        "twin_pairs": [[p.derived_from, p.index] for p in plan if p.derived_from is not None],
        "expressions": [{"index": i, "name": e.name, "weights": e.weights, "mouth_open": e.mouth_open,
                         "strength": e.strength} for i, e in enumerate(expression_set)],
        "scans": scans,
    }
    tmp = out_dir / (MANIFEST + ".partial")
    tmp.write_text(json.dumps(manifest, indent=1))
    tmp.replace(out_dir / MANIFEST)
    return manifest


def load_manifest(directory) -> dict:
    """Read and validate `directory/manifest.json`; returns the manifest dict (see module docstring).

    Raises FacescanError when the folder or manifest is missing (an unfinished
    dataset has none), is not JSON, is another format or version, or names
    scans that lack keys or files.
    """
    directory = Path(directory)
    path = directory / MANIFEST
    if not directory.is_dir():
        raise FacescanError(f"no dataset at {directory}: the folder does not exist "
                            "(make one with `facescan sim dataset --out DIR`)")
    if not path.is_file():
        raise FacescanError(f"{directory} has no {MANIFEST}: it is not a dataset, or its generation did not finish "
                            "(run `facescan sim dataset ... --out DIR --force` again)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as error:
        raise FacescanError(f"{path} is not valid JSON ({error}); regenerate the dataset") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise FacescanError(f"{path} is not a facescan dataset manifest (format must be {FORMAT!r})")
    if manifest.get("format_version") != FORMAT_VERSION:
        raise FacescanError(f"{path} has format_version {manifest.get('format_version')!r}; this facescan reads "
                            f"version {FORMAT_VERSION}")
    scans = manifest.get("scans")
    if not isinstance(scans, list) or not scans:
        raise FacescanError(f"{path} lists no scans")
    for i, scan in enumerate(scans):
        missing = [key for key in SCAN_KEYS if not isinstance(scan, dict) or key not in scan]
        if missing:
            raise FacescanError(f"{path}: scan {i} lacks {missing}; the manifest is damaged, regenerate the dataset")
        if not (directory / scan["file"]).is_file():
            raise FacescanError(f"{path}: scan {i} names {scan['file']}, which is not in {directory}")
    return manifest
