"""Mesh files of any common format in, as a `Surface` in millimetres; meshes out in the format a viewer opens.

`read_mesh` reads, by file extension:

======================  =====================================================================
``.ply``                facescan's reader (`facescan.geometry.mesh_io.read_ply`), faster
                        than trimesh's on binary and ASCII PLY
``.obj .off``           a numpy reader of the plain forms (keeps the file's vertex order; OFF
                        4x faster than trimesh), trimesh for the rest
``.stl``                trimesh, with the vertices it repeats per triangle merged
``.glb .gltf``          trimesh (every mesh of the scene, with its node transforms)
``.wrl .vrml``          `read_vrml`: VRML 1.0 / 2.0 IndexedFaceSet and PointSet
======================  =====================================================================

Point clouds (a file with points and no faces) are meshed: from the points'
own grid where the file has one (an organized PLY: ``obj_info num_cols`` /
``num_rows`` with one vertex per grid pixel, NaN where nothing was measured),
else by a 2.5-D Delaunay triangulation of the points projected on their best
plane, with triangles longer than a few point spacings cut (a single-view
scan is a height field over that plane); a cloud too sparse to hold a face's
millimetre detail, or one that is no height field, is refused with the reason.

Units. Every `Surface` read here is in millimetres. ``units='auto'`` takes
the file's own statement where it has one (a ``comment units mm`` PLY line,
``# units cm`` in OBJ, OFF or VRML, ``UNITS=mm`` in an STL header; glTF is
metres by its specification) and otherwise decides from the mesh's size (a
face is 120-250 mm tall and wide, a head with neck and shoulders up to about
600 mm). A file whose stated (or given) units make it no face-sized object is
refused. What was decided is in ``surface.meta['input_units']``.

Frames. ``surface.meta['frame']`` keeps a facescan PLY's own statement
('camera'), is 'y-up' for glTF (+y up, the front facing +z, by the
specification) and 'unknown' otherwise: orientation is then for
`facescan.recognition.orientation` to find.

`write_mesh` writes a `Surface` as PLY (`facescan.geometry.mesh_io.write_ply`),
OBJ, OFF, STL, GLB or VRML 2.0 by extension; `export_mesh` does the same for
anything with ``points`` and ``faces`` (a canonical form).
"""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError
from facescan.geometry.surface import RangeGrid, Surface

UNIT_SCALE_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "in": 25.4}
UNITS = ("auto", *UNIT_SCALE_MM)
TYPICAL_EXTENT_MM = 220.0          # a face with some forehead and chin: the size `auto` units aim at
PLAUSIBLE_EXTENT_MM = (60.0, 1500.0)   # a face crop (~120 mm) .. a bust with shoulders; anything else is no scan
MESH_EXTENSIONS = (".ply", ".obj", ".stl", ".off", ".glb", ".gltf", ".wrl", ".vrml")
TRIMESH_EXTENSIONS = (".obj", ".stl", ".off", ".glb", ".gltf")
MIN_CLOUD_POINTS = 1000            # fewer points than this cannot hold a face at scan resolution
MAX_CLOUD_SPACING_MM = 4.0         # median nearest-neighbour spacing above this loses the nose and lips
CLOUD_EDGE_FACTOR = 4.0            # a Delaunay edge longer than this many median spacings bridges a gap
MIN_CLOUD_MESHED = 0.9             # a height field leaves at most 10 % of its points out of the triangulation
EXTENT_SAMPLE = 5000               # points the size (for the units) is measured on
MAX_FILE_BYTES = 2 ** 31
STATED_UNITS_SLACK = 3.0           # how far outside the face range a file's stated unit is still believed           # larger files are refused before anything is allocated
_UNIT_WORDS = {"mm": "mm", "millimeter": "mm", "millimeters": "mm", "millimetre": "mm", "millimetres": "mm",
               "cm": "cm", "centimeter": "cm", "centimeters": "cm", "centimetre": "cm", "centimetres": "cm",
               "m": "m", "meter": "m", "meters": "m", "metre": "m", "metres": "m",
               "in": "in", "inch": "in", "inches": "in"}
_UNIT_STATEMENT = re.compile(r"\bunits?\s*[:=]?\s*\"?([a-z]+)", re.IGNORECASE)


# ------------------------------------------------------------------------------------------------ reading
def read_mesh(path, *, units: str = "auto") -> Surface:
    """Read a mesh or point-cloud file (see module docstring) into a `Surface` in millimetres.

    Parameters
    ----------
    path : str or Path
        A .ply, .obj, .stl, .off, .glb, .gltf, .wrl or .vrml file.
    units : {'auto', 'mm', 'cm', 'm', 'in'}
        The file's length unit; 'auto' reads the file's statement, else decides from the size.

    Raises
    ------
    FacescanError
        Missing, empty, oversized or unreadable file; an unknown extension; units that make the
        mesh no face-sized object; a point cloud too sparse to mesh, or one that is no height field.
    """
    path = Path(path)
    if units not in UNITS:
        raise FacescanError(f"unknown units {units!r}; give one of {', '.join(UNITS)}")
    _check_file(path)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        surface, stated, grid = _read_ply_any(path)
    elif suffix in TRIMESH_EXTENSIONS:
        fast = {".obj": _read_obj, ".off": _read_off}.get(suffix)
        surface = (fast(path) if fast else None) or _read_with_trimesh(path)
        stated, grid = _stated_units(path), None
    elif suffix in (".wrl", ".vrml"):
        surface, stated, grid = read_vrml(path), _stated_units(path), None
    else:
        raise FacescanError(f"{path}: unknown mesh format {path.suffix!r}; expected one of "
                            f"{', '.join(MESH_EXTENSIONS)}")
    surface = _to_millimetres(surface, path, units, stated)
    if surface.n_faces == 0:
        surface = mesh_point_cloud(surface, grid_shape=grid, source=str(path))
    surface.meta.setdefault("source", str(path))
    surface.meta["source_format"] = suffix.lstrip(".")
    return surface


def _check_file(path: Path) -> None:
    """Refuse a missing, empty or oversized file before reading it."""
    if not path.is_file():
        raise FacescanError(f"no scan at {path}: the file does not exist")
    size = path.stat().st_size
    if size == 0:
        raise FacescanError(f"{path} is empty (0 bytes): nothing to read")
    if size > MAX_FILE_BYTES:
        raise FacescanError(f"{path} is {size / 2 ** 30:.1f} GiB; face scans are far smaller: decimate it first")


# ------------------------------------------------------------------------------------------------ PLY
def _ply_header(path: Path) -> tuple[list[str], int]:
    """The PLY header's lines and the byte offset of the body; FacescanError when there is none."""
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    end = head.find(b"end_header")
    if not head.startswith(b"ply") or end < 0:
        raise FacescanError(f"{path} is not a PLY file (no 'ply' ... 'end_header' header in its first 64 KiB)")
    newline = head.find(b"\n", end)
    return head[:end].decode("ascii", errors="replace").splitlines(), newline + 1


def _check_ply_counts(path: Path, header: list[str], body_start: int) -> None:
    """Refuse element counts the file cannot hold (binary: fixed-size records) before allocating for them."""
    fmt = next((line.split()[1] for line in header if line.startswith("format ")), None)
    body_bytes = path.stat().st_size - body_start
    minimum = 0
    for line in header:
        words = line.split()
        if words[:1] == ["element"]:
            if len(words) < 3 or not words[2].isdigit():
                raise FacescanError(f"{path}: bad PLY element line {line!r} (expected 'element NAME COUNT')")
            count = int(words[2])
            # Each record takes at least one byte (ASCII: a digit and a separator per property, roughly).
            minimum += count * (1 if fmt != "ascii" else 2)
    if minimum > body_bytes:
        raise FacescanError(f"{path}: the PLY header announces more elements than its {body_bytes} body bytes can "
                            "hold: the file is truncated or its header is wrong")


def _read_ply_any(path: Path):
    """(Surface, stated units, organized grid shape or None) of a PLY file."""
    from facescan.geometry.mesh_io import read_ply

    header, body_start = _ply_header(path)
    _check_ply_counts(path, header, body_start)
    surface = read_ply(path)       # faster than trimesh's PLY loader, binary and ASCII (bench_mesh_io.py)
    stated = None
    for line in header:
        words = line.split()
        if len(words) >= 3 and words[0] in ("comment", "obj_info") and words[1].lower() in ("units", "unit"):
            stated = _unit_word(words[2], path)
    grid = _ply_grid_shape(header, surface.n_vertices)
    surface.meta.setdefault("frame", "unknown")        # a PLY from another tool states no axes
    return surface, stated, grid


def _ply_grid_shape(header: list[str], n_vertices: int):
    """(rows, cols) of an organized PLY (obj_info num_rows / num_cols, one vertex per pixel), else None."""
    info = {}
    for line in header:
        words = line.split()
        if len(words) == 3 and words[0] == "obj_info" and words[1] in ("num_rows", "num_cols"):
            info[words[1]] = int(words[2]) if words[2].isdigit() else -1
    rows, cols = info.get("num_rows", -1), info.get("num_cols", -1)
    return (rows, cols) if rows > 0 and cols > 0 and rows * cols == n_vertices else None


# ------------------------------------------------------------------------------------------------ OBJ, OFF
def _read_obj(path: Path):
    """A Surface of a plain OBJ (v and f lines; colours after x y z read as gray), or None for trimesh to read.

    Whole-file numpy parsing, as fast as trimesh's OBJ loader (`benchmarks/bench_mesh_io.py`), keeping
    the file's vertex order; texture and normal indices (f a/b/c) are ignored, polygons fanned.
    """
    lines = path.read_bytes().decode("latin-1").splitlines()
    vertex_lines = [line[2:] for line in lines if line.startswith("v ")]
    face_lines = [line[2:] for line in lines if line.startswith("f ")]
    if not vertex_lines or any(line.startswith(("v\t", "f\t")) for line in lines[:1000]):
        return None
    try:
        values = np.array(" ".join(vertex_lines).split(), dtype=np.float64)
    except ValueError:
        return None
    n = len(vertex_lines)
    if len(values) not in (3 * n, 6 * n):
        return None                                   # homogeneous w, or mixed colours: trimesh knows those
    values = values.reshape(n, -1)
    vertices = values[:, :3]
    albedo = values[:, 3:6].mean(1).astype(np.float32) if values.shape[1] == 6 else None
    if albedo is not None and albedo.max(initial=0.0) > 1.0:
        albedo = albedo / 255.0
    tokens = re.sub(r"/\S*", "", " ".join(face_lines)).split()
    try:
        index = np.array(tokens, dtype=np.int64)
    except ValueError:
        return None
    if len(index) == 3 * len(face_lines):
        corners = index.reshape(-1, 3)
    else:
        sizes = np.array([len(line.split()) for line in face_lines])
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        corners = np.concatenate([np.stack([np.full(k - 2, index[a]), index[a + 1:a + k - 1], index[a + 2:a + k]], 1)
                                  for a, k in zip(starts, sizes) if k >= 3] or [np.zeros((0, 3), np.int64)])
    faces = np.where(corners < 0, corners + n, corners - 1)
    if faces.size and (faces.min() < 0 or faces.max() >= n):
        raise FacescanError(f"{path}: a face refers to vertex {int(faces.max()) + 1} but the file has {n} vertices")
    return Surface(vertices, faces, albedo, {"frame": "unknown", "source": str(path)})


def _read_off(path: Path):
    """A Surface of a plain OFF file of triangles, or None for trimesh to read (COFF, NOFF, polygons...)."""
    text = re.sub(r"#[^\n]*", " ", path.read_bytes().decode("latin-1"))
    tokens = text.split()
    if not tokens or tokens[0] != "OFF" or len(tokens) < 4:
        return None
    try:
        n_vertices, n_faces = int(tokens[1]), int(tokens[2])
        vertices = np.array(tokens[4:4 + 3 * n_vertices], dtype=np.float64)
        rest = np.array(tokens[4 + 3 * n_vertices:], dtype=np.int64)
    except ValueError:
        return None
    if len(vertices) != 3 * n_vertices or len(rest) != 4 * n_faces or (n_faces and not (rest[::4] == 3).all()):
        return None
    faces = rest.reshape(-1, 4)[:, 1:]
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise FacescanError(f"{path}: a face refers to vertex {int(faces.max())} but the file has {n_vertices}")
    return Surface(vertices.reshape(-1, 3), faces, None, {"frame": "unknown", "source": str(path)})


# ------------------------------------------------------------------------------------------------ trimesh
def _read_with_trimesh(path: Path) -> Surface:
    """A Surface of whatever trimesh reads at `path` (scene meshes concatenated with their transforms)."""
    import trimesh

    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
    except Exception as error:     # trimesh raises many types for a malformed file
        raise FacescanError(f"{path}: not a readable {path.suffix.lstrip('.').upper()} mesh ({error})") from None
    vertices = np.asarray(getattr(loaded, "vertices", np.zeros((0, 3))), dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(getattr(loaded, "faces", np.zeros((0, 3))), dtype=np.int64).reshape(-1, 3)
    if len(vertices) == 0:
        raise FacescanError(f"{path}: the file holds no vertices")
    albedo = _vertex_gray(loaded, len(vertices))
    vertices, faces, albedo = merge_repeated_vertices(vertices, faces, albedo)
    frame = "y-up" if path.suffix.lower() in (".glb", ".gltf") else "unknown"
    return Surface(vertices, faces, albedo, {"frame": frame, "source": str(path)})


def _vertex_gray(loaded, n: int):
    """Per-vertex gray albedo (0..1) from trimesh vertex colours, or None when the file has none."""
    visual = getattr(loaded, "visual", None)
    if visual is None or getattr(visual, "kind", None) != "vertex":
        return None
    colors = np.asarray(visual.vertex_colors)
    if colors.shape[0] != n:
        return None
    return (colors[:, :3].astype(np.float32).mean(1) / 255.0).astype(np.float32)


def merge_repeated_vertices(vertices: np.ndarray, faces: np.ndarray, albedo=None):
    """Vertices at exactly the same position made one (STL repeats them per triangle); first-seen order kept.

    Returns (vertices, faces, albedo); the inputs themselves when no position repeats.
    """
    if len(vertices) == 0:
        return vertices, faces, albedo
    rows = np.ascontiguousarray(vertices, dtype=np.float64) + 0.0          # + 0.0: -0.0 and 0.0 are one position
    order = np.lexsort(rows.T[::-1])                                        # equal positions become neighbours
    sorted_rows = rows[order]
    new_group = np.ones(len(rows), bool)
    new_group[1:] = (sorted_rows[1:] != sorted_rows[:-1]).any(1)
    if new_group.all():
        return vertices, faces, albedo
    group = np.cumsum(new_group) - 1
    inverse = np.empty(len(rows), np.int64)
    inverse[order] = group
    first = np.full(group[-1] + 1, len(rows), np.int64)
    np.minimum.at(first, group, order)
    order = np.argsort(first)                    # unique rows in order of first appearance
    new_id = np.empty(len(first), np.int64)
    new_id[order] = np.arange(len(first))
    keep = first[order]
    faces = new_id[inverse.reshape(-1)][faces]
    faces = faces[(faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 2] != faces[:, 0])]
    return vertices[keep], faces, None if albedo is None else albedo[keep]


# ------------------------------------------------------------------------------------------------ units
def _unit_word(word: str, path: Path) -> str:
    unit = _UNIT_WORDS.get(word.strip('"\',;').lower())
    if unit is None:
        raise FacescanError(f"{path}: the file states its units as {word!r}, which facescan does not know; "
                            f"give --units {'|'.join(UNIT_SCALE_MM)}")
    return unit


def _stated_units(path: Path):
    """The length unit a non-PLY file states (see module docstring), or None."""
    suffix = path.suffix.lower()
    if suffix in (".glb", ".gltf"):
        return "m"                                  # glTF 2.0: "the units for all linear distances are meters"
    with open(path, "rb") as fh:
        head = fh.read(1 << 16)
    if suffix == ".stl":
        lines = [head[:80].decode("latin-1")]
    else:
        text = head.decode("latin-1")
        lines = [line.split("#", 1)[1] for line in text.splitlines() if "#" in line][:200]
    for line in lines:
        match = _UNIT_STATEMENT.search(line)
        if match and match.group(1).lower() in _UNIT_WORDS:
            return _UNIT_WORDS[match.group(1).lower()]
    return None


def mesh_extent(vertices: np.ndarray) -> float:
    """Largest spread of the points along their principal axes (1st-99th percentile), in their units.

    Independent of the mesh's orientation and of a few outliers; measured on
    at most EXTENT_SAMPLE evenly spaced points (the answer only picks a unit).
    """
    v = np.asarray(vertices, dtype=np.float64)
    v = v[:: max(1, len(v) // EXTENT_SAMPLE)]
    v = v[np.isfinite(v).all(1)]
    if len(v) < 3:
        return 0.0
    centred = v - v.mean(0)
    _, _, axes = np.linalg.svd(centred, full_matrices=False)
    low, high = np.percentile(centred @ axes.T, [1.0, 99.0], axis=0)
    return float((high - low).max())


def decide_units(extent: float, stated=None, given: str = "auto") -> tuple[str, str]:
    """(unit, how decided: 'argument' | 'file' | 'size') for a mesh spanning `extent` of its own units.

    Raises FacescanError when the given or stated unit makes it no face-sized object, or no unit does.
    """
    low, high = PLAUSIBLE_EXTENT_MM
    if given != "auto" or stated is not None:
        unit, how = (given, "argument") if given != "auto" else (stated, "file")
        size_mm = extent * UNIT_SCALE_MM[unit]
        # A file's own statement is believed a factor STATED_UNITS_SLACK beyond the range: a partial scan
        # (a nose, a cheek) is smaller than a face without being in other units; a unit slip is 10x or more.
        slack = STATED_UNITS_SLACK if how == "file" else 1.0
        if not low / slack <= size_mm <= high * slack:
            fits = _best_unit(extent)
            advice = f"--units {fits}" if fits else "a mesh of a face"
            said = "were given as" if how == "argument" else "states its units as"
            size = f"{extent:.4g} mm" if unit == "mm" else f"{extent:.4g} {unit} = {size_mm:.4g} mm"
            raise FacescanError(f"the mesh {said} '{unit}' but spans {size}, and a face scan spans "
                                f"{low:.0f}-{high:.0f} mm: the units are wrong; give {advice}")
        return unit, how
    unit = _best_unit(extent)
    if unit is None:
        raise FacescanError(f"the mesh spans {extent:.4g} units across, which no unit ({', '.join(UNIT_SCALE_MM)}) "
                            f"makes a face-sized object ({low:.0f}-{high:.0f} mm): is this a face scan?")
    return unit, "size"


def _best_unit(extent: float):
    """The unit making `extent` closest (in ratio) to a face's typical size, among those that make it plausible."""
    low, high = PLAUSIBLE_EXTENT_MM
    options = [(abs(math.log(extent * s / TYPICAL_EXTENT_MM)), u) for u, s in UNIT_SCALE_MM.items()
               if extent > 0 and low <= extent * s <= high]
    return min(options)[1] if options else None


def _to_millimetres(surface: Surface, path: Path, units: str, stated) -> Surface:
    """`surface` scaled to mm in place, with the decision in meta['input_units']; the file named in any error."""
    extent = mesh_extent(surface.vertices)
    if extent == 0.0 and not np.isfinite(surface.vertices).all(1).any():
        raise FacescanError(f"{path}: no vertex has finite coordinates")
    try:
        unit, how = decide_units(extent, stated, units)
    except FacescanError as error:
        raise FacescanError(f"{path}: {error}") from None
    scale = UNIT_SCALE_MM[unit]
    if scale != 1.0:
        surface.vertices *= scale
    surface.meta.update(units="mm", input_units={"unit": unit, "decided_by": how, "scale_to_mm": scale,
                                                 "stated": stated, "extent_mm": round(extent * scale, 2)})
    return surface


# ------------------------------------------------------------------------------------------------ point clouds
def mesh_point_cloud(cloud: Surface, *, grid_shape=None, source: str = "the point cloud") -> Surface:
    """A triangle mesh of a point cloud in mm (a `Surface` with no faces); see module docstring.

    `grid_shape` (rows, cols): the points are an organized grid, meshed pixel to pixel.
    """
    points = cloud.vertices
    if grid_shape is not None:
        rows, cols = grid_shape
        grid = points.reshape(rows, cols, 3)
        albedo = None if cloud.albedo is None else cloud.albedo.reshape(rows, cols)
        surface = RangeGrid(grid, np.isfinite(grid).all(2), albedo, dict(cloud.meta)).to_surface()
        surface.meta.update(meshed_from="organized point grid", frame=cloud.meta.get("frame", "unknown"))
        surface.meta.pop("grid_shape", None)
        return surface
    finite = np.isfinite(points).all(1)
    points = points[finite]
    albedo = None if cloud.albedo is None else cloud.albedo[finite]
    if len(points) < MIN_CLOUD_POINTS:
        raise FacescanError(f"{source}: a point cloud of {len(points)} points is too sparse to mesh a face "
                            f"(at least {MIN_CLOUD_POINTS} needed)")
    from scipy.spatial import Delaunay, QhullError, cKDTree

    points, keep = _unique_points(points)
    albedo = None if albedo is None else albedo[keep]
    distance, _ = cKDTree(points).query(points, k=2)
    spacing = float(np.median(distance[:, 1]))
    if spacing > MAX_CLOUD_SPACING_MM:
        raise FacescanError(f"{source}: the points are {spacing:.1f} mm apart (median), too sparse to keep a face's "
                            f"shape (at most {MAX_CLOUD_SPACING_MM:g} mm): rescan at a finer resolution")
    centred = points - points.mean(0)
    _, _, axes = np.linalg.svd(centred[:: max(1, len(points) // 20000)], full_matrices=False)
    plane = centred @ axes[:2].T
    try:
        triangles = Delaunay(plane).simplices.astype(np.int64)
    except QhullError as error:     # degenerate (collinear, coincident) points
        raise FacescanError(f"{source}: the points cannot be triangulated ({error})") from None
    corners = points[triangles]
    longest = np.max([np.linalg.norm(corners[:, i] - corners[:, (i + 1) % 3], axis=1) for i in range(3)], axis=0)
    triangles, corners = triangles[longest <= CLOUD_EDGE_FACTOR * spacing], corners[longest <= CLOUD_EDGE_FACTOR * spacing]
    used = np.zeros(len(points), bool)
    used[triangles.ravel()] = True
    if used.mean() < MIN_CLOUD_MESHED:
        raise FacescanError(f"{source}: only {100 * used.mean():.0f} % of the points mesh as one height field over "
                            "their best plane: not a single-view scan; mesh it with its scanner's software first")
    # One winding for all triangles (toward the plane's third axis); which side faced the scanner a cloud does
    # not say: `facescan.recognition.orientation` finds it.
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    flip = normal @ axes[2] < 0
    triangles[flip] = triangles[flip][:, [0, 2, 1]]
    meta = dict(cloud.meta, meshed_from="point cloud (2.5-D Delaunay)", cloud_spacing_mm=round(spacing, 3))
    surface = Surface(points, triangles, albedo, meta)
    return surface.submesh(used)


def _unique_points(points: np.ndarray):
    """Points with exact duplicates dropped (Delaunay needs distinct points) and the kept indices."""
    _, first = np.unique(points, axis=0, return_index=True)
    first.sort()
    return points[first], first


# ------------------------------------------------------------------------------------------------ VRML
_VRML_TOKEN = re.compile(r'"(?:[^"\\]|\\.)*"|[{}\[\]]|[^\s,{}\[\]"]+')
_NUMBER_START = re.compile(r"[-+.\d]")


class _VrmlState:
    """The transform in force (4x4, column vectors) and, for VRML 1.0, the current coordinates."""

    def __init__(self, matrix=None, coords=None):
        self.matrix = np.eye(4) if matrix is None else matrix
        self.coords = coords

    def copy(self):
        return _VrmlState(self.matrix.copy(), self.coords)


def read_vrml(path) -> Surface:
    """A Surface of the IndexedFaceSet (or PointSet) geometry of a VRML 1.0 or 2.0 file, in the file's units.

    Follows Transform (translation, rotation, scale, center, scaleOrientation),
    VRML 1.0's Separator, Translation, Rotation, Scale and MatrixTransform,
    Group/Anchor/Collision/Billboard children and DEF/USE. Polygons are fanned
    into triangles; ``ccw FALSE`` faces are turned. Raises FacescanError when
    the file is no VRML, is malformed, or holds no geometry.
    """
    path = Path(path)
    raw = path.read_bytes()
    first_line = raw[:64].split(b"\n", 1)[0].decode("latin-1").strip()
    match = re.match(r"#VRML V([12])\.0", first_line)
    if not match:
        raise FacescanError(f"{path} is not a VRML file (its first line {first_line[:40]!r} is not '#VRML V1.0' or "
                            "'#VRML V2.0')")
    version = int(match.group(1))
    text = re.sub(r"#[^\n]*", " ", raw.decode("latin-1"))
    parser = _VrmlParser(text, path, version)
    parser.parse_scene()
    if not parser.vertices:
        raise FacescanError(f"{path}: the VRML file holds no IndexedFaceSet or PointSet geometry")
    vertices = np.concatenate(parser.vertices)
    faces = np.concatenate(parser.faces) if parser.faces else np.zeros((0, 3), np.int64)
    if len(faces) == 0 and not parser.point_sets:
        raise FacescanError(f"{path}: the VRML IndexedFaceSet has coordinates but no faces (its coordIndex is empty)")
    albedo = np.concatenate(parser.albedo) if len(parser.albedo) == len(parser.vertices) else None
    return Surface(vertices, faces, albedo, {"frame": "unknown", "source": str(path), "vrml_version": version})


class _VrmlParser:
    """A small recursive-descent reader of the VRML node syntax, keeping only geometry and transforms."""

    GROUPS = ("Group", "Anchor", "Collision", "Billboard", "LOD", "Switch", "Inline", "Scene")

    def __init__(self, text: str, path: Path, version: int):
        self.text, self.path, self.version = text, path, version
        self.pos = 0
        self.defs: dict = {}
        self.vertices, self.faces, self.albedo = [], [], []
        self.n_vertices = 0
        self.point_sets = 0

    # -- tokens
    def _error(self, what: str):
        line = self.text.count("\n", 0, self.pos) + 1
        return FacescanError(f"{self.path}: malformed VRML near line {line}: {what}")

    def peek(self):
        match = _VRML_TOKEN.search(self.text, self.pos)
        return None if match is None else match.group(0)

    def next(self):
        match = _VRML_TOKEN.search(self.text, self.pos)
        if match is None:
            raise self._error("the file ends inside a node")
        self.pos = match.end()
        return match.group(0)

    def expect(self, token: str):
        got = self.next()
        if got != token:
            raise self._error(f"expected {token!r}, found {got!r}")

    # -- values
    def numbers(self) -> np.ndarray:
        """A '[ ... ]' list of numbers (bulk-parsed) or the bare numbers up to the next word."""
        token = self.peek()
        if token == "[":
            self.next()
            end = self.text.find("]", self.pos)
            if end < 0:
                raise self._error("a '[' list is never closed")
            chunk = self.text[self.pos:end].replace(",", " ")
            self.pos = end + 1
            try:
                return np.array(chunk.split(), dtype=np.float64)
            except ValueError:
                raise self._error("a number list holds something that is not a number") from None
        values = []
        while (token := self.peek()) is not None and _NUMBER_START.match(token) and token not in ("[", "]"):
            try:
                values.append(float(token))
            except ValueError:
                break
            self.next()
        return np.array(values, dtype=np.float64)

    def skip_value(self):
        """Skip one field value: a node, a bracketed list, or a run of scalars."""
        token = self.peek()
        if token == "[":
            depth = 0
            while True:
                t = self.next()
                depth += (t in "[{") - (t in "]}") if len(t) == 1 else 0
                if depth == 0:
                    return
        if token in ("DEF", "USE", "NULL") or self._starts_node():
            self.node(_VrmlState(), collect=False)
            return
        if token is not None and (_NUMBER_START.match(token) or token.startswith('"')):
            if token.startswith('"'):
                self.next()
            else:
                self.numbers()
            return
        self.next()           # TRUE, FALSE, an enum word

    def _starts_node(self) -> bool:
        match = _VRML_TOKEN.search(self.text, self.pos)
        if match is None or not match.group(0)[:1].isalpha():
            return False
        following = _VRML_TOKEN.search(self.text, match.end())
        return following is not None and following.group(0) == "{"

    # -- nodes
    def parse_scene(self):
        state = _VrmlState()
        while self.peek() is not None:
            token = self.peek()
            if token == "ROUTE":
                for _ in range(4):
                    self.next()
            elif token in ("PROTO", "EXTERNPROTO"):
                raise self._error(f"{token} (prototypes) are not supported; export the geometry without them")
            else:
                self.node(state, collect=True)

    def node(self, state: _VrmlState, *, collect: bool):
        """Parse one node; geometry met inside is added when `collect`. Returns the node's type name."""
        token = self.next()
        if token == "NULL":
            return "NULL"
        if token == "USE":
            name = self.next()
            if name not in self.defs:
                raise self._error(f"USE {name} before any DEF {name}")
            saved = self.pos
            self.pos = self.defs[name]
            kind = self.node(state, collect=collect)
            self.pos = saved
            return kind
        if token == "DEF":
            name = self.next()
            self.defs[name] = self.pos
            token = self.next()
        kind = token
        if not kind[:1].isalpha():
            raise self._error(f"expected a node name, found {kind!r}")
        self.expect("{")
        handler = getattr(self, f"_node_{kind}", None)
        if handler is not None and collect:
            handler(state)
        elif kind in self.GROUPS or kind == "Separator" or kind == "TransformSeparator":
            self._group(state.copy() if kind in ("Separator", "TransformSeparator", "Scene") or self.version == 2
                        else state, collect)
        else:
            self._skip_fields()
        return kind

    def _skip_fields(self):
        while (token := self.peek()) != "}":
            if token is None:
                raise self._error("the file ends inside a node")
            if self._starts_node() or token in ("DEF", "USE"):
                self.node(_VrmlState(), collect=False)     # VRML 1.0 children of a node we ignore
                continue
            self.next()
            self.skip_value()
        self.next()

    def _fields(self, wanted: dict, state: _VrmlState, collect: bool = True):
        """Read the fields of the current node: names in `wanted` map to 'numbers', 'nodes' or 'word'."""
        values = {}
        while (token := self.peek()) != "}":
            if token is None:
                raise self._error("the file ends inside a node")
            if self.version == 1 and (self._starts_node() or token in ("DEF", "USE")):
                self.node(state, collect=collect)    # VRML 1.0: children follow the fields, in order
                continue
            name = self.next()
            kind = wanted.get(name)
            if kind == "numbers":
                values[name] = self.numbers()
            elif kind == "word":
                values[name] = self.next()
            elif kind == "nodes":
                values[name] = self._child_nodes(state, collect)
            elif kind == "node":
                values[name] = self._child_node_positions()
            else:
                self.skip_value()
        self.next()
        return values

    def _child_nodes(self, state, collect):
        if self.peek() == "[":
            self.next()
            while self.peek() != "]":
                if self.peek() is None:
                    raise self._error("a children list is never closed")
                self.node(state.copy(), collect=collect)
            self.next()
        else:
            self.node(state.copy(), collect=collect)

    def _child_node_positions(self):
        """Parse an SFNode field (coord, color) and return its numbers list, following DEF/USE."""
        token = self.next()
        if token == "NULL":
            return None
        if token == "USE":
            name = self.next()
            if name not in self.defs:
                raise self._error(f"USE {name} before any DEF {name}")
            saved = self.pos
            self.pos = self.defs[name]
            self.next()
            self.expect("{")
            values = self._fields({"point": "numbers", "color": "numbers"}, _VrmlState(), collect=False)
            self.pos = saved
            return values
        if token == "DEF":
            name = self.next()
            self.defs[name] = self.pos
            self.next()
        self.expect("{")
        return self._fields({"point": "numbers", "color": "numbers"}, _VrmlState(), collect=False)

    def _group(self, state, collect):
        if self.version == 1:
            self._fields({}, state, collect)
        else:
            self._fields({"children": "nodes"}, state, collect)

    # -- transforms
    def _node_Transform(self, state):
        fields = {"translation": "numbers", "rotation": "numbers", "scale": "numbers", "center": "numbers",
                  "scaleOrientation": "numbers", "scaleFactor": "numbers", "children": "nodes"}
        if self.version == 2:
            # The children must see the transform: read the transform fields first, the children after.
            start = self.pos
            values = self._fields({k: v for k, v in fields.items() if k != "children"}, state, collect=False)
            local = state.copy()
            local.matrix = state.matrix @ self._transform_matrix(values)
            self.pos = start
            self._fields({"children": "nodes"}, local)
        else:
            values = self._fields(fields, state, collect=False)
            state.matrix = state.matrix @ self._transform_matrix(values)

    def _transform_matrix(self, values: dict) -> np.ndarray:
        def vec(name, size, default):
            v = values.get(name)
            if v is None:
                return np.array(default, dtype=np.float64)
            if len(v) != size:
                raise self._error(f"Transform {name} needs {size} numbers, has {len(v)}")
            return v

        T = _translation(vec("translation", 3, [0, 0, 0]))
        C = _translation(vec("center", 3, [0, 0, 0]))
        R = _axis_angle(vec("rotation", 4, [0, 0, 1, 0]))
        SR = _axis_angle(vec("scaleOrientation", 4, [0, 0, 1, 0]))
        scale = values.get("scale", values.get("scaleFactor"))
        S = np.diag([*(np.ones(3) if scale is None else vec("scale" if "scale" in values else "scaleFactor", 3,
                                                             [1, 1, 1])), 1.0])
        return T @ C @ R @ SR @ S @ SR.T @ np.linalg.inv(C)

    def _node_Translation(self, state):
        state.matrix = state.matrix @ _translation(self._fields({"translation": "numbers"}, state)
                                                   .get("translation", np.zeros(3)))

    def _node_Rotation(self, state):
        state.matrix = state.matrix @ _axis_angle(self._fields({"rotation": "numbers"}, state)
                                                  .get("rotation", np.array([0, 0, 1, 0.0])))

    def _node_Scale(self, state):
        s = self._fields({"scaleFactor": "numbers"}, state).get("scaleFactor", np.ones(3))
        state.matrix = state.matrix @ np.diag([*s, 1.0])

    def _node_MatrixTransform(self, state):
        m = self._fields({"matrix": "numbers"}, state).get("matrix")
        if m is None or len(m) != 16:
            raise self._error("MatrixTransform needs 16 numbers")
        state.matrix = state.matrix @ m.reshape(4, 4).T      # VRML 1.0 / Inventor: row vectors, translation last row

    # -- geometry
    def _node_Coordinate3(self, state):
        state.coords = self._points(self._fields({"point": "numbers"}, state).get("point", np.zeros(0)))

    def _node_Shape(self, state):
        self._fields({"geometry": "nodes"}, state)

    def _node_IndexedFaceSet(self, state):
        wanted = {"coordIndex": "numbers", "ccw": "word"}
        if self.version == 2:
            wanted.update(coord="node", color="node", colorPerVertex="word", colorIndex="numbers")
        values = self._fields(wanted, state, collect=False)
        if self.version == 2:
            coord = values.get("coord") or {}
            points = self._points(coord.get("point", np.zeros(0)))
        else:
            points = state.coords
            if points is None:
                raise self._error("an IndexedFaceSet with no Coordinate3 before it")
        index = values.get("coordIndex", np.zeros(0))
        faces = _fan_polygons(index, len(points), self._error)
        if values.get("ccw", "TRUE") == "FALSE":
            faces = faces[:, [0, 2, 1]]
        gray = None
        color = (values.get("color") or {}).get("color") if self.version == 2 else None
        if color is not None and len(color) == 3 * len(points) and values.get("colorPerVertex", "TRUE") == "TRUE" \
                and "colorIndex" not in values:
            gray = color.reshape(-1, 3).mean(1).astype(np.float32)
        self._add(points, faces, gray, state)

    def _node_PointSet(self, state):
        values = self._fields({"coord": "node"}, state, collect=False)
        points = self._points((values.get("coord") or {}).get("point", np.zeros(0))) if self.version == 2 \
            else state.coords
        if points is None:
            raise self._error("a PointSet with no coordinates")
        self.point_sets += 1
        self._add(points, np.zeros((0, 3), np.int64), None, state)

    def _points(self, flat: np.ndarray) -> np.ndarray:
        if len(flat) % 3:
            raise self._error(f"a point list of {len(flat)} numbers is not a list of x y z triples")
        return flat.reshape(-1, 3)

    def _add(self, points, faces, gray, state):
        transformed = points @ state.matrix[:3, :3].T + state.matrix[:3, 3]
        if np.linalg.det(state.matrix[:3, :3]) < 0:
            faces = faces[:, [0, 2, 1]]
        self.vertices.append(transformed)
        self.faces.append(faces + self.n_vertices)
        if gray is not None:
            self.albedo.append(gray)
        self.n_vertices += len(points)


def _translation(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _axis_angle(rotation) -> np.ndarray:
    """4x4 rotation of a VRML SFRotation (axis x y z, angle in radians)."""
    axis, angle = np.asarray(rotation[:3], dtype=np.float64), float(rotation[3])
    norm = np.linalg.norm(axis)
    m = np.eye(4)
    if norm == 0 or angle == 0:
        return m
    x, y, z = axis / norm
    K = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    m[:3, :3] = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    return m


def _fan_polygons(index: np.ndarray, n_points: int, error) -> np.ndarray:
    """(m, 3) int64 triangles of a -1-separated coordIndex list, each polygon fanned from its first corner."""
    index = np.asarray(index)
    if index.size == 0:
        return np.zeros((0, 3), np.int64)
    if np.any(index != np.round(index)):
        raise error("coordIndex holds non-integers")
    index = index.astype(np.int64)
    if index.max() >= n_points or index.min() < -1:
        raise error(f"coordIndex refers to point {index.max()} but only {n_points} points are defined")
    if index[-1] != -1:
        index = np.append(index, -1)
    ends = np.flatnonzero(index == -1)
    starts = np.concatenate([[0], ends[:-1] + 1])
    sizes = ends - starts
    if np.all(sizes == 3):
        return index.reshape(-1, 4)[:, :3].copy()
    triangles = []
    for start, size in zip(starts, sizes):
        if size < 3:
            continue
        poly = index[start:start + size]
        triangles.append(np.stack([np.full(size - 2, poly[0]), poly[1:-1], poly[2:]], 1))
    return np.concatenate(triangles) if triangles else np.zeros((0, 3), np.int64)


# ------------------------------------------------------------------------------------------------ writing
WRITE_EXTENSIONS = (".ply", ".obj", ".off", ".stl", ".glb", ".wrl")


def write_mesh(surface: Surface, path, *, units: str = "mm") -> Path:
    """Write `surface` (mm) to `path` in the format its extension names; returns the path.

    PLY goes through `facescan.geometry.mesh_io.write_ply` (with albedo and
    metadata); OBJ, OFF, STL and GLB through trimesh with the albedo as gray
    vertex colours where the format holds them; .wrl as VRML 2.0. `units`
    rescales the coordinates for the file (GLB: always metres, by glTF's
    specification) and is stated in the file where the format has a place for it.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in WRITE_EXTENSIONS:
        raise FacescanError(f"cannot write {path.name}: give a file name ending in {', '.join(WRITE_EXTENSIONS)}")
    if units not in UNIT_SCALE_MM:
        raise FacescanError(f"unknown units {units!r}; give one of {', '.join(UNIT_SCALE_MM)}")
    if suffix == ".glb":
        units = "m"
    scale = 1.0 / UNIT_SCALE_MM[units]
    path.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".ply":
        from facescan.geometry.mesh_io import write_ply
        if units != "mm":
            raise FacescanError("facescan PLY files are in millimetres; write OBJ, OFF or STL for other units")
        return write_ply(surface, path)
    vertices = surface.vertices * scale
    if suffix == ".wrl":
        return _write_vrml(vertices, surface.faces, surface.albedo, path, units)
    import trimesh

    colors = None
    if surface.albedo is not None:
        gray = np.clip(np.rint(surface.albedo * 255.0), 0, 255).astype(np.uint8)
        colors = np.stack([gray, gray, gray, np.full_like(gray, 255)], 1)
    mesh = trimesh.Trimesh(vertices, surface.faces, vertex_colors=colors, process=False)
    tmp = path.with_name(path.name + ".partial")
    data = mesh.export(file_type=suffix.lstrip("."))
    if isinstance(data, str):
        data = data.encode("utf-8")
    if suffix in (".obj", ".off"):
        data = f"# units {units}\n".encode() + data if suffix == ".obj" else data
    tmp.write_bytes(data)
    tmp.replace(path)
    return path


def _write_vrml(vertices, faces, albedo, path: Path, units: str) -> Path:
    """VRML 2.0: one Shape with an IndexedFaceSet (and gray per-vertex colours when there is an albedo)."""
    lines = ["#VRML V2.0 utf8", f"# units {units}", "Shape {", " geometry IndexedFaceSet {",
             "  coord Coordinate { point ["]
    body = [" ".join(f"{x:.6g}" for x in v) + "," for v in vertices]
    tail = ["  ] }"]
    if albedo is not None:
        tail += ["  color Color { color ["] + [f"{a:.4f} {a:.4f} {a:.4f}," for a in albedo] + ["  ] }"]
    tail += ["  coordIndex ["] + [f"{a} {b} {c} -1," for a, b, c in faces] + ["  ]", " }", "}"]
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text("\n".join(lines + body + tail) + "\n")
    tmp.replace(path)
    return path


def export_mesh(mesh, path, *, units: str = "mm") -> Path:
    """Write a `Surface`, or anything with (n, 3) ``points`` and ``faces`` (a canonical form), as a mesh file.

    A canonical form is written with its embedding coordinates as the vertices
    (what a viewer should show); forms in a 4-D or 2-D space are refused with
    the reason. The format follows the extension (see `write_mesh`).
    """
    if isinstance(mesh, Surface):
        return write_mesh(mesh, path, units=units)
    points = getattr(mesh, "points", None)
    faces = getattr(mesh, "faces", None)
    if points is None or faces is None:
        raise FacescanError(f"cannot export a {type(mesh).__name__}: it has no points and faces")
    points = np.asarray(points, dtype=np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        space = getattr(mesh, "space", "?")
        raise FacescanError(f"a canonical form in {space} has {points.shape[1]}-D points, which no mesh viewer shows; "
                            "export an R^3 or S^2 form (canonize --method r3)")
    meta = {"frame": "canonical form", "space": str(getattr(mesh, "space", "r3"))}
    return write_mesh(Surface(points, faces, getattr(mesh, "albedo", None), meta), path, units=units)
