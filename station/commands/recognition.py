"""The recognition commands: canonize a scan, enroll it in a gallery, identify or verify it against the gallery.

    facescan canonize SCAN.ply --out FORM.npz [--space r3|s3|s2|rigid] [--radius MM]
    facescan enroll   --gallery FILE --name NAME SCAN.ply|FORM.npz [--matcher M ...] [--replace]
    facescan identify --gallery FILE SCAN.ply|FORM.npz [--matcher M] [--top K] [--json]
    facescan verify   --gallery FILE --name NAME SCAN.ply|FORM.npz [--threshold T] [--json]

Every handler returns an exit code; bad input raises `FacescanError` (printed as one line).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from facescan.errors import FacescanError
from facescan.station.commands.outputs import check_output_file, clean_partials
from facescan.station.templates import choose_matcher, form_method, form_summary, load_form

# Below this a remeshed crop no longer resolves the nose, eyes and mouth the landmarks and matchers use.
MIN_CROP_POINTS = 100
EXPORT_EXTENSIONS = (".ply", ".obj", ".off", ".stl", ".glb", ".wrl")


def register(tree) -> None:
    """Add `canonize`, `enroll`, `identify` and `verify` to the command tree."""
    p = tree.add("canonize", help="canonical form of one face scan (PLY, OBJ, STL, OFF, GLB/glTF or VRML) -> FORM.npz")
    p.add_argument("scan", help="face scan: a mesh or point cloud in any of those formats")
    p.add_argument("--out", required=True, help="output canonical form (.npz)")
    p.add_argument("--export", metavar="MESH", help="also write the canonical form as a mesh any viewer opens "
                   "(.ply, .obj, .off, .stl, .glb or .wrl, by extension)")
    _add_form_options(p)
    p.add_argument("--json", action="store_true", help="print the form's summary as JSON")
    p.set_defaults(func=cmd_canonize)

    p = tree.add("enroll", help="add a person (or a batch of people) to a gallery (SQLite file or postgresql:// URL)")
    p.add_argument("input", nargs="?", help="face scan (PLY) or canonical form (.npz); omit with --batch")
    p.add_argument("--gallery", required=True, help="SQLite file or postgresql://... URL")
    p.add_argument("--name", help="who the scan is (required without --batch)")
    p.add_argument("--matcher", action="append", help="matcher(s) to store signatures for (default: the method's best)")
    p.add_argument("--replace", action="store_true", help="replace a person already enrolled under NAME")
    p.add_argument("--batch", metavar="DIR|MANIFEST",
                   help="enroll every scan of a folder (one person per file, named by the file) or a manifest "
                   "(JSON or CSV with name and file columns; or a 'facescan sim dataset' manifest); resumable: a restart skips "
                   "what is enrolled")
    p.add_argument("--processes", type=int, default=1, help="with --batch: worker processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDR|local",
                   help="with --batch: a Dask scheduler address (tcp://host:8786), or 'local' for a local cluster of "
                   "--processes workers")
    _add_form_options(p)
    p.set_defaults(func=cmd_enroll)

    p = tree.add("rebuild", group="gallery",
                 help="recompute the gallery's signatures for matchers from the crops it stores (no re-scanning)")
    p.add_argument("--gallery", required=True, help="SQLite file or postgresql://... URL")
    p.add_argument("--matcher", action="append", required=True, help="matcher(s) whose signatures to (re)compute")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_rebuild)

    p = tree.add("identify", help="1:N: rank the gallery's people by similarity to a scan")
    p.add_argument("input", help="face scan (PLY) or canonical form (.npz)")
    p.add_argument("--gallery", required=True)
    p.add_argument("--matcher", help="matcher to compare with (default: the method's best)")
    p.add_argument("--top", type=int, default=5)
    p.add_argument("--json", action="store_true")
    _add_form_options(p)
    p.set_defaults(func=cmd_identify)

    p = tree.add("verify", help="1:1: accept or reject a claimed identity")
    p.add_argument("input", help="face scan (PLY) or canonical form (.npz)")
    p.add_argument("--gallery", required=True)
    p.add_argument("--name", required=True)
    p.add_argument("--matcher")
    p.add_argument("--threshold", type=float, help="accept when dissimilarity <= T (default: stored in the gallery)")
    p.add_argument("--json", action="store_true")
    _add_form_options(p)
    p.set_defaults(func=cmd_verify)


def _add_form_options(p) -> None:
    p.add_argument("--space", "--method", dest="space", choices=("r3", "s3", "s2", "rigid"), default="r3",
                   help="embedding space of the canonical form (rigid: the crop itself)")
    p.add_argument("--radius", type=float, help="sphere radius, mm (s3/s2; default 100)")
    p.add_argument("--points", type=int, default=2500, help="points of the remeshed crop")
    p.add_argument("--iterations", type=int, help="embedding iterations (default: SMACOF 40, spheres to convergence)")
    p.add_argument("--units", choices=("auto", "mm", "cm", "m", "in"), default="auto",
                   help="length unit of a mesh from another tool (default auto: the file's own statement, else "
                   "decided from the face's size, and said)")
    p.add_argument("--frame", choices=("auto", "camera", "y-up", "z-up"), default="auto",
                   help="axes of a mesh from another tool (default auto: the face's direction and up found from "
                   "the mesh; camera: OpenCV camera frame, face looking along -z; y-up / z-up: modelling tools, "
                   "face toward +z / -y)")


# ----------------------------------------------------------------------------- shared pieces


def _matrix_of(matcher):
    """The matcher's batch scoring, (probes, gallery) -> (P, G)."""
    from facescan.recognition.matchers import dissimilarity_matrix
    return lambda probes, gallery: dissimilarity_matrix(matcher, probes, gallery)


def _form_args(args) -> dict:
    return dict(space=args.space, radius=args.radius, n_points=args.points, iterations=args.iterations,
                units=args.units, frame=args.frame)


def print_json(payload) -> None:
    """`payload` as indented JSON on stdout, numpy scalars and arrays included."""
    json.dump(payload, sys.stdout, indent=2, default=_json_default)
    print()


def _json_default(value):
    import numpy as np
    if isinstance(value, (np.integer, np.floating)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"not JSON-serialisable: {type(value).__name__}")


# ----------------------------------------------------------------------------- handlers
def _form_path(text: str):
    """The .npz path `CanonicalForm.save` writes for --out TEXT."""
    path = Path(text)
    return path if path.suffix == ".npz" else path.with_name(path.name + ".npz")


def check_top(top: int) -> int:
    """`top` if it is a number of matches to list (>= 1)."""
    if top < 1:
        raise FacescanError(f"--top must be at least 1 (the number of best matches to list), got {top}")
    return top


def check_threshold(threshold: float | None) -> float | None:
    """`threshold` if it is None (the gallery's) or a finite dissimilarity (inf would accept anyone, nan no one)."""
    if threshold is not None and not math.isfinite(threshold):
        raise FacescanError(f"--threshold must be a finite dissimilarity, got {threshold}: inf would accept anyone "
                            "and nan no one")
    return threshold


def _check_form_options(args) -> None:
    """Refuse form options no canonization can use, before anything slow starts."""
    if args.radius is not None and not (math.isfinite(args.radius) and args.radius > 0):
        raise FacescanError(f"--radius must be a sphere radius > 0 mm, got {args.radius}")
    if args.points < MIN_CROP_POINTS:
        raise FacescanError(f"--points must be at least {MIN_CROP_POINTS} (points of the remeshed crop), "
                            f"got {args.points}")
    if args.iterations is not None and args.iterations < 1:
        raise FacescanError(f"--iterations must be at least 1, got {args.iterations}")


def _check_input(text: str) -> None:
    """Refuse an input that is neither a mesh file nor a .npz form file, before the gallery is touched."""
    from facescan.geometry.mesh_formats import MESH_EXTENSIONS
    path = Path(text)
    kinds = f"a face scan ({', '.join(MESH_EXTENSIONS)}) or a canonical form (.npz)"
    if not path.is_file():
        raise FacescanError(f"no file at {path}" + (" (it is a folder)" if path.is_dir() else "") + f": give {kinds}")
    if path.suffix.lower() not in (*MESH_EXTENSIONS, ".npz"):
        raise FacescanError(f"{path}: expected {kinds}")


def cmd_canonize(args) -> int:
    _check_form_options(args)
    _check_input(args.scan)
    check_output_file(args.out, "--out")  # a folder is refused before '.npz' is added to its name
    target = check_output_file(_form_path(args.out), "--out")
    if args.export:
        _check_export(args.export, args.space)
    form = load_form(args.scan, **_form_args(args))
    clean_partials(target)
    out = form.save(target)
    summary = dict(form_summary(form), out=str(out))
    if args.export:
        from facescan.geometry.mesh_formats import export_mesh
        clean_partials(args.export)
        summary["export"] = str(export_mesh(form, args.export))
    _warn_about_the_crop(form)
    if args.json:
        print_json(summary)
    else:
        timings = ", ".join(f"{k} {v * 1000:.0f} ms" for k, v in summary["timings"].items())
        print(f"{out}: {form.n_points} points in {form.space}, stress {form.stress:.4g}; {timings}")
    return 0


def _check_export(path: str, space: str) -> None:
    """Refuse an --export target no viewer format fits, before the slow canonization."""
    if Path(path).suffix.lower() not in EXPORT_EXTENSIONS:
        raise FacescanError(f"--export {path}: give a mesh file name ending in {', '.join(EXPORT_EXTENSIONS)}")
    if space == "s3":
        raise FacescanError("--export writes 3-D meshes; an S^3 form has 4 coordinates per point: export an r3, s2 "
                            "or rigid form")
    check_output_file(path, "--export")


def _warn_about_the_crop(form) -> None:
    """Say so when the crop kept less of the surface than it should, or the orientation was estimated."""
    crop = form.meta.get("crop") if isinstance(form.meta.get("crop"), dict) else {}
    note = form.meta.get("area_note") or crop.get("area_note")
    if note:
        print(f"facescan: warning: {note}", file=sys.stderr)
    orientation = form.meta.get("orientation")
    if isinstance(orientation, dict) and orientation.get("confidence") is not None:
        print(f"facescan: the face's orientation was estimated from the mesh (confidence "
              f"{orientation['confidence']:.2f})", file=sys.stderr)


def cmd_enroll(args) -> int:
    from facescan.recognition.gallery import Gallery
    _check_form_options(args)
    if args.batch:
        return _enroll_batch(args)
    if args.processes != 1 or args.scheduler:
        raise FacescanError("--processes and --scheduler go with --batch DIR|MANIFEST")
    if not args.input or not args.name:
        raise FacescanError("enroll needs a scan and --name NAME (or --batch DIR|MANIFEST for many people)")
    _check_input(args.input)
    # The gallery and the name are checked first: a bad gallery or a taken name fails before the slow canonization.
    with Gallery.open(args.gallery, create=True) as gallery:
        name = gallery.check_enrollable(args.name, replace=args.replace)
        form = load_form(args.input, **_form_args(args))
        _warn_about_the_crop(form)
        names = args.matcher or [None]
        matchers = [choose_matcher(matcher, form) for matcher in names]
        signatures = [m.signature(form) for m in matchers]
        meta = dict(form_summary(form), source=str(args.input), method=form_method(form))
        gallery.enroll(name, signatures, form_meta=meta, replace=args.replace, crop=form)
        total = len(gallery)
    print(f"enrolled {name!r} in {args.gallery} ({', '.join(m.name for m in matchers)}); {total} people enrolled")
    return 0


def cmd_identify(args) -> int:
    from facescan.recognition.gallery import Gallery
    check_top(args.top)
    _check_form_options(args)
    _check_input(args.input)
    with Gallery.open(args.gallery) as gallery:  # open first: a bad gallery fails before the slow part
        form = load_form(args.input, **_form_args(args))
        _warn_about_the_crop(form)
        matcher = choose_matcher(args.matcher, form)
        ranked = gallery.identify(matcher.signature(form), matrix=_matrix_of(matcher), top=args.top)
    if args.json:
        print_json(dict(matcher=matcher.name, matches=[dict(rank=i + 1, name=m.name, score=m.score)
                                                        for i, m in enumerate(ranked)]))
    else:
        print(f"{'rank':>4}  {'name':<24} {'dissimilarity':>13}   ({matcher.name})")
        for i, match in enumerate(ranked):
            print(f"{i + 1:>4}  {match.name:<24} {match.score:>13.5g}")
    return 0


def cmd_verify(args) -> int:
    from facescan.recognition.gallery import Gallery
    check_threshold(args.threshold)
    _check_form_options(args)
    _check_input(args.input)
    with Gallery.open(args.gallery) as gallery:
        if args.name not in gallery:
            raise FacescanError(f"{args.name!r} is not enrolled in {args.gallery}")
        form = load_form(args.input, **_form_args(args))
        matcher = choose_matcher(args.matcher, form)
        # a cohort-normalized matcher (fusion-rigid) scores the probe against the whole gallery
        cohort = getattr(matcher, "cohort_normalized", False)
        result = gallery.verify(args.name, matcher.signature(form), threshold=args.threshold,
                                dissimilarity=None if cohort else matcher.dissimilarity,
                                matrix=_matrix_of(matcher) if cohort else None)
    if args.json:
        print_json(dict(name=result.name, matcher=matcher.name, score=result.score, threshold=result.threshold,
                         accepted=result.accepted))
    else:
        verdict = "ACCEPT" if result.accepted else "REJECT"
        print(f"{verdict} {result.name}: dissimilarity {result.score:.5g} vs threshold {result.threshold:.5g} ({matcher.name})")
    return 0 if result.accepted else 1


def _enroll_batch(args) -> int:
    if args.input or args.name:
        raise FacescanError("--batch enrolls the people its folder or manifest names: drop the scan and --name")
    if args.processes < 1:
        raise FacescanError(f"--processes must be at least 1, got {args.processes}")
    from facescan.station.batch import enroll_batch

    result = enroll_batch(args.batch, args.gallery, processes=args.processes, scheduler=args.scheduler,
                          matchers=args.matcher, space=args.space, radius=args.radius, n_points=args.points,
                          iterations=args.iterations, replace=args.replace)
    print(f"{args.gallery}: {result['enrolled']} enrolled, {result['skipped']} already there, "
          f"{len(result['failed'])} failed, of {result['scans']} scans in {result['seconds']:.1f} s "
          f"({result['engine']}, {result['workers']} workers)")
    for failure in result["failed"]:
        print(f"  not enrolled: {failure['name']} ({failure['file']}): {failure['error']}", file=sys.stderr)
    return 0 if not result["failed"] else 1


def cmd_rebuild(args) -> int:
    from facescan.recognition.gallery import Gallery

    with Gallery.open(args.gallery) as gallery:
        gallery.require_writable()
        result = gallery.rebuild(args.matcher)
    if args.json:
        print_json(result)
    else:
        print(f"{args.gallery}: signatures of {', '.join(result['matchers'])} rebuilt from the stored crops of "
              f"{len(result['rebuilt'])} people" + (f"; {len(result['skipped'])} enrolled without a crop kept theirs"
                                                   if result["skipped"] else ""))
    return 0

