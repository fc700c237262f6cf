"""Benchmark: reading a 100k-vertex face mesh in each format, facescan's readers beside trimesh's; prints JSON.

Usage: python benchmarks/bench_mesh_io.py [--vertices 100000] [--repeats 3] [--out FILE]

The mesh is a simulated face scan (the virtual range scanner at the
resolution that gives about `--vertices` vertices, with albedo), written once
per format with `facescan.geometry.mesh_formats.write_mesh` (binary PLY, ASCII
PLY by trimesh, OBJ, STL, OFF, GLB, VRML 2.0). Per format, the best of
`--repeats` wall times (s) of:

- ``read_mesh``: `facescan.geometry.mesh_formats.read_mesh` (units decided, vertices merged, everything);
- ``trimesh``: ``trimesh.load(path, force='mesh', process=False)`` alone (no units, no merging; trimesh has
  no VRML reader);
- ``read_ply``: `facescan.geometry.mesh_io.read_ply` (PLY only: the reader before `read_mesh`).

Measured (``python3 benchmarks/bench_mesh_io.py --repeats 3``, 100,024 vertices, 196,886 triangles;
read_mesh / trimesh / read_ply, s): binary PLY 0.012 / 0.168 / 0.005 (read_mesh is read_ply plus the
header and units checks), ASCII PLY 1.13 / 1.24 / 1.19, OBJ 0.69 / 0.81, STL 0.39 / 0.14 (read_mesh
merges STL's repeated vertices), OFF 0.33 / 1.28, GLB 0.17 / 0.13, VRML 2.0 0.70 / (no reader).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from defaults import emit_json  # noqa: E402

import numpy as np


def face_mesh(n_vertices: int):
    """A simulated face scan with about `n_vertices` vertices."""
    from facescan.sim.albedo import subject_albedo
    from facescan.sim.dataset import CAVITY_REGIONS
    from facescan.sim.face_model import FaceModel
    from facescan.sim.range_scanner import ScannerConfig, make_pose, scan_face

    model = FaceModel.load()
    vertices = model.shape(np.random.default_rng(0).normal(0.0, 1.0, 40), {})
    # The default 640 x 480 camera sees ~45k vertices of this face; the count grows with the pixel count.
    scale = float(np.sqrt(n_vertices / 44_800.0))
    config = ScannerConfig().with_resolution(int(640 * scale), int(480 * scale))
    grid = scan_face(vertices, model.triangles, subject_albedo(model, 0), rng=np.random.default_rng(1),
                     config=config, pose=make_pose(config=config), no_return=model.region_mask(*CAVITY_REGIONS))
    return grid.to_surface()


def best_time(function, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        function()
        times.append(time.perf_counter() - start)
    return min(times)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--vertices", type=int, default=100_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    import trimesh
    from facescan.geometry.mesh_formats import read_mesh, write_mesh
    from facescan.geometry.mesh_io import read_ply

    surface = face_mesh(args.vertices)
    results = {"benchmark": "mesh_io", "n_vertices": surface.n_vertices, "n_faces": surface.n_faces,
               "repeats": args.repeats, "seconds": {}}
    with tempfile.TemporaryDirectory() as folder:
        files = {name: write_mesh(surface, Path(folder) / f"face.{ext}")
                 for name, ext in [("ply (binary)", "ply"), ("obj", "obj"), ("stl", "stl"), ("off", "off"),
                                   ("glb", "glb"), ("vrml 2.0", "wrl")]}
        ascii_ply = Path(folder) / "face_ascii.ply"
        trimesh.Trimesh(surface.vertices, surface.faces, process=False).export(str(ascii_ply), encoding="ascii")
        files["ply (ascii)"] = ascii_ply
        for name, path in files.items():
            row = {"file_mb": round(path.stat().st_size / 2 ** 20, 2)}
            row["read_mesh"] = round(best_time(lambda p=path: read_mesh(p), args.repeats), 4)
            if not name.startswith("vrml"):
                row["trimesh"] = round(best_time(lambda p=path: trimesh.load(str(p), force="mesh", process=False),
                                                 args.repeats), 4)
            if name.startswith("ply"):
                row["read_ply"] = round(best_time(lambda p=path: read_ply(p), args.repeats), 4)
            check = read_mesh(path)
            row["vertices_read"] = check.n_vertices
            row["faces_read"] = check.n_faces
            results["seconds"][name] = row
            print(name, row, file=sys.stderr)
    results["command"] = "python3 benchmarks/bench_mesh_io.py " + " ".join(argv if argv is not None else sys.argv[1:])
    emit_json(results, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
