"""PLY files: read any triangle-mesh PLY into a `Surface`, write one as binary little-endian PLY.

Files written here are binary little-endian with vertex properties x, y, z
(float32), red, green, blue (uchar: the albedo as gray, for viewers) and
`albedo` (float32, 0..1); faces are `vertex_indices` lists; the surface's
``meta`` rides along as compact JSON in ``comment facescan-meta`` header
lines of at most MAX_HEADER_LINE characters each (RPly, Open3D's reader,
refuses lines past 1,024), concatenated in order when read back; files with
the older single ``comment facescan {json}`` line still read. `read_ply`
also accepts ASCII and big-endian PLY from other tools, with or without albedo.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from facescan.errors import FacescanError
from facescan.geometry.surface import Surface

MAX_HEADER_LINE = 1000     # characters per header line, newline excluded
_META_COMMENT = "comment facescan-meta "

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1", "short": "i2", "int16": "i2",
    "ushort": "u2", "uint16": "u2", "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}


def write_ply(surface: Surface, path: str | Path) -> Path:
    """Write `surface` as binary little-endian PLY (see module docstring); returns the path.

    The file is written to a temporary name and renamed, so a crash never
    leaves a half-written mesh under the final name.
    """
    path = Path(path)
    n, m = surface.n_vertices, surface.n_faces
    has_albedo = surface.albedo is not None
    vertex_fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if has_albedo:
        vertex_fields += [("red", "u1"), ("green", "u1"), ("blue", "u1"), ("albedo", "<f4")]
    vertex = np.empty(n, dtype=vertex_fields)
    vertex["x"], vertex["y"], vertex["z"] = surface.vertices.T
    if has_albedo:
        gray = np.clip(np.rint(surface.albedo * 255.0), 0, 255).astype(np.uint8)
        vertex["red"] = vertex["green"] = vertex["blue"] = gray
        vertex["albedo"] = surface.albedo
    face = np.empty(m, dtype=[("n", "u1"), ("v", "<i4", (3,))])
    face["n"], face["v"] = 3, surface.faces
    meta_text = json.dumps({k: v for k, v in surface.meta.items() if k != 'pixel'}, separators=(",", ":"))
    comments = [_META_COMMENT + chunk for chunk in header_chunks(meta_text, MAX_HEADER_LINE - len(_META_COMMENT))]
    header = ["ply", "format binary_little_endian 1.0", *comments, "comment units mm",
              f"element vertex {n}", "property float x", "property float y", "property float z"]
    if has_albedo:
        header += ["property uchar red", "property uchar green", "property uchar blue", "property float albedo"]
    header += [f"element face {m}", "property list uchar int vertex_indices", "end_header"]
    tmp = path.with_name(path.name + ".partial")
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(tmp, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(vertex.tobytes())
        fh.write(face.tobytes())
    tmp.replace(path)
    return path


def header_chunks(text: str, width: int) -> list[str]:
    """`text` cut into pieces of at most `width` characters, never next to a space (readers may strip them)."""
    pieces, start = [], 0
    while start < len(text):
        end = min(start + width, len(text))
        cut = end
        while cut < len(text) and cut > start + width // 2 and (text[cut - 1] == " " or text[cut] == " "):
            cut -= 1
        end = cut if cut > start + width // 2 or end == len(text) else end   # a run of spaces: cut anyway
        pieces.append(text[start:end])
        start = end
    return pieces or [""]


def read_ply(path: str | Path) -> Surface:
    """Read a triangle-mesh PLY (binary or ASCII) into a `Surface`.

    Albedo comes from an `albedo` vertex property if present, else from
    red/green/blue as gray (scaled to 0..1), else is None. Polygons with more
    than three corners are fanned into triangles.
    """
    path = Path(path)
    if not path.is_file():
        raise FacescanError(f"no scan at {path}: the file does not exist")
    raw = path.read_bytes()
    end = raw.find(b"end_header")
    if not raw.startswith(b"ply") or end < 0:
        raise FacescanError(f"{path} is not a PLY file (it does not start with a 'ply' header)")
    body_start = raw.index(b"\n", end) + 1
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    fmt, elements, meta, meta_parts = None, [], {}, []
    for line in header:
        words = line.split()
        if not words:
            continue
        if words[0] == "format":
            fmt = words[1]
        elif words[0] == "element":
            if len(words) < 3 or not words[2].isdigit():
                raise FacescanError(f"{path}: bad PLY header line {line[:80]!r} (expected 'element NAME COUNT')")
            elements.append([words[1], int(words[2]), []])
        elif words[0] == "property" and elements:
            if len(words) < 3 or (words[1] == "list" and len(words) < 5) or any(
                    t not in _PLY_TYPES for t in (words[2:4] if words[1] == "list" else words[1:2])):
                raise FacescanError(f"{path}: bad PLY header line {line[:80]!r} (expected 'property TYPE NAME' "
                                    "with a PLY type)")
            elements[-1][2].append(words[1:])
        elif line.startswith(_META_COMMENT):
            meta_parts.append(line[len(_META_COMMENT):])
        elif words[0] == "comment" and len(words) > 2 and words[1] == "facescan":
            meta = _json_or_empty(line.split("facescan", 1)[1])
    if meta_parts:
        meta = _json_or_empty("".join(meta_parts))
    if fmt not in ("binary_little_endian", "binary_big_endian", "ascii"):
        raise FacescanError(f"{path}: unsupported PLY format {fmt!r}")
    try:
        data = _read_ply_body(raw[body_start:], fmt, elements)
    except (ValueError, IndexError, KeyError) as error:
        raise FacescanError(f"{path}: the PLY body does not match its header ({error}); the file is truncated or corrupt") from None
    if "vertex" not in data:
        raise FacescanError(f"{path}: the PLY file has no vertex element")
    vertex = data["vertex"]
    missing = [axis for axis in ("x", "y", "z") if axis not in vertex]
    if missing:
        raise FacescanError(f"{path}: the PLY vertices have no {', '.join(missing)} coordinate property")
    vertices = np.stack([vertex["x"], vertex["y"], vertex["z"]], 1).astype(np.float64)
    faces = data.get("face", np.zeros((0, 3), dtype=np.int64))
    if isinstance(faces, dict):
        raise FacescanError(f"{path}: the PLY face element has no vertex index list (property list ... "
                            "vertex_indices)")
    if "albedo" in vertex:
        albedo = np.asarray(vertex["albedo"], dtype=np.float32)
    elif "red" in vertex:
        albedo = (np.stack([vertex["red"], vertex["green"], vertex["blue"]], 1).mean(1) / 255.0).astype(np.float32)
    else:
        albedo = None
    meta.setdefault("source", str(path))
    return Surface(vertices, faces, albedo, meta)


def _json_or_empty(text: str) -> dict:
    """The header's metadata; {} when another tool mangled it (the mesh itself is still good)."""
    try:
        meta = json.loads(text)
    except json.JSONDecodeError:
        return {}
    return meta if isinstance(meta, dict) else {}


def _read_ply_body(body: bytes, fmt: str, elements: list) -> dict:
    """Parse the PLY body: {'vertex': {name: (n,) array}, 'face': (m, 3) int64}."""
    out: dict = {}
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            if name == "face":
                faces = []
                first_list = next(i for i, prop in enumerate(props) if prop[0] == "list")
                for _ in range(count):
                    for i_prop, prop in enumerate(props):  # the index list; per-face values (colours) skipped
                        if prop[0] != "list":
                            pos += 1
                            continue
                        k = int(tokens[pos]); pos += 1
                        poly = [int(t) for t in tokens[pos:pos + k]]; pos += k
                        if i_prop == first_list:
                            faces.extend([poly[0], poly[i], poly[i + 1]] for i in range(1, k - 1))
                out["face"] = np.array(faces, dtype=np.int64).reshape(-1, 3)
            else:
                width = len(props)
                values = np.array(tokens[pos:pos + count * width], dtype=np.float64).reshape(count, width)
                pos += count * width
                out[name] = {p[-1]: values[:, i] for i, p in enumerate(props)}
        return out
    order = "<" if fmt == "binary_little_endian" else ">"
    offset = 0
    for name, count, props in elements:
        if props and props[0][0] == "list":
            count_type, index_type = order + _PLY_TYPES[props[0][1]], order + _PLY_TYPES[props[0][2]]
            if len(props) == 1:
                # Fast path: all triangles (the common case), checked before trusting it.
                tri = np.dtype([("n", count_type), ("v", index_type, (3,))])
                block = np.frombuffer(body, dtype=tri, count=count, offset=offset) if count else np.zeros(0, tri)
                if count == 0 or (block["n"] == 3).all():
                    out["face"] = block["v"].astype(np.int64)
                    offset += tri.itemsize * count
                    continue
            faces, n_size, i_size = [], np.dtype(count_type).itemsize, np.dtype(index_type).itemsize
            for _ in range(count):
                k = int(np.frombuffer(body, count_type, 1, offset)[0]); offset += n_size
                poly = np.frombuffer(body, index_type, k, offset); offset += k * i_size
                faces.extend([poly[0], poly[i], poly[i + 1]] for i in range(1, k - 1))
                for extra in props[1:]:
                    offset += np.dtype(_PLY_TYPES[extra[0]]).itemsize
            out["face"] = np.array(faces, dtype=np.int64).reshape(-1, 3)
        else:
            dtype = np.dtype([(p[-1], order + _PLY_TYPES[p[0]]) for p in props])
            block = np.frombuffer(body, dtype=dtype, count=count, offset=offset)
            offset += dtype.itemsize * count
            out[name] = {p[-1]: block[p[-1]] for p in props}
    return out
