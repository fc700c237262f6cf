"""Benchmark of the signature stage: ICP per pair, moments, canonical images and the SH transform.

Builds two ICT faces cropped (80 mm geodesic) and remeshed to about N points, with heat-method
geodesics and SMACOF (facescan.recognition.smacof), then times each matcher's signature and dissimilarity,
and the spherical harmonic transform alone. Prints a table, or JSON with --json. Wall and CPU
(process) time are both reported: wall time alone misleads when other processes share the CPU.

    python benchmarks/bench_signatures.py [--points 2500] [--repeat 20] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import gpytoolbox as gpy
import numpy as np
import potpourri3d as pp
from scipy.spatial import cKDTree

from facescan.recognition.canonical import CanonicalForm
from facescan.recognition.harmonics import sh_transform
from facescan.recognition.matchers import get_matcher
from facescan.recognition.smacof import embed_euclidean
from facescan.recognition.spherical import exp_map_at_pole
from facescan.sim.face_model import FaceModel


def crop_form(model, seed: int, n_points: int) -> CanonicalForm:
    last = model.narrow_face_last_vertex
    tri = model.triangles[(model.triangles <= last).all(1)]
    V = model.shape(np.random.default_rng(seed).normal(size=40))[: last + 1]
    nose, sellion = model.nose_tip_vertex, int(model.landmarks_68[27])
    keep = pp.MeshHeatMethodDistanceSolver(V, tri).compute_distance(nose) < 80.0
    F = tri[keep[tri].all(1)]
    used = np.unique(F)
    remap = np.full(len(V), -1)
    remap[used] = np.arange(len(used))
    Vc, Fc = V[used], remap[F]
    area = 0.5 * np.linalg.norm(np.cross(Vc[Fc[:, 1]] - Vc[Fc[:, 0]], Vc[Fc[:, 2]] - Vc[Fc[:, 0]]), axis=1).sum()
    h = math.sqrt(area * 4 / math.sqrt(3) / (2 * n_points)) * 1.1  # the remesher lands denser than this h
    Vr, Fr = gpy.remesh_botsch(Vc.copy(), Fc.astype(np.int32), i=10, h=h)
    solver = pp.MeshHeatMethodDistanceSolver(Vr, Fr)
    D = np.stack([solver.compute_distance(i) for i in range(len(Vr))])
    D = 0.5 * (D + D.T)
    X = embed_euclidean(D, dim=3, iterations=100).points
    tree = cKDTree(Vr)
    lm = {"nose_tip": int(tree.query(V[nose])[1]), "sellion": int(tree.query(V[sellion])[1])}
    albedo = 0.5 + 0.2 * np.sin(Vr[:, 0] / 7.0)
    return CanonicalForm(points=X, faces=Fr, space="r3", radius=math.inf, surface_points=Vr, albedo=albedo,
                         landmarks=lm)


def s2_stand_in(form: CanonicalForm, radius: float = 90.0) -> CanonicalForm:
    """An S^2 form from the R^3 one by the exponential map at the nose (timing only, not an S^2 embedding)."""
    planar = form.points[:, :2] - form.points[form.landmarks["nose_tip"], :2]
    unit = exp_map_at_pole(np.vstack([planar, -planar.sum(0)]), radius=radius)[:-1]
    return CanonicalForm(points=unit * radius, faces=form.faces, space="s2", radius=radius,
                         surface_points=form.surface_points, albedo=form.albedo, landmarks=form.landmarks)


def timed(fn, repeat: int) -> tuple[float, float]:
    """Median wall and mean CPU seconds of `repeat` calls."""
    fn()
    walls, cpu0 = [], time.process_time()
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        walls.append(time.perf_counter() - t)
    return float(np.median(walls)), (time.process_time() - cpu0) / repeat


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=2500)
    parser.add_argument("--repeat", type=int, default=20)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    model = FaceModel.load()
    a, b = crop_form(model, 1, args.points), crop_form(model, 2, args.points)
    sa, sb = s2_stand_in(a), s2_stand_in(b)
    rows = []
    for name in ("moments", "moments-mesh", "aligned", "rigid-icp", "sh-alm", "sh-band"):
        m = get_matcher(name)
        fa, fb = (sa, sb) if m.space == "s2" else (a, b)
        sig_wall, sig_cpu = timed(lambda: m.signature(fa), max(3, args.repeat // 4))
        x, y = m.signature(fa), m.signature(fb)
        pair_wall, pair_cpu = timed(lambda: m.dissimilarity(x, y), args.repeat)
        rows.append(dict(stage=f"{name}", n_points=a.n_points, signature_ms=1e3 * sig_wall,
                         signature_cpu_ms=1e3 * sig_cpu, pair_ms=1e3 * pair_wall, pair_cpu_ms=1e3 * pair_cpu,
                         signature_floats=len(x.values)))
    for L in (32, 64):
        T = sh_transform(L)
        image = np.random.default_rng(0).normal(size=T.grid.shape)
        wall, cpu = timed(lambda: T.analyze(image), args.repeat * 5)
        rows.append(dict(stage=f"SHT analyze L={L} grid {T.grid.shape[0]}x{T.grid.shape[1]}", pair_ms=None,
                         signature_ms=1e3 * wall, signature_cpu_ms=1e3 * cpu))
        T = sh_transform(L, nlat=L + 1, nlon=2 * L + 1)
        image = np.random.default_rng(0).normal(size=T.grid.shape)
        wall, cpu = timed(lambda: T.analyze(image), args.repeat * 5)
        rows.append(dict(stage=f"SHT analyze L={L} grid {T.grid.shape[0]}x{T.grid.shape[1]}", pair_ms=None,
                         signature_ms=1e3 * wall, signature_cpu_ms=1e3 * cpu))
    if args.json:
        print(json.dumps(rows, indent=1))
        return
    print(f"{'stage':34s} {'N':>5s} {'sig ms':>8s} {'sig cpu':>8s} {'pair ms':>8s} {'pair cpu':>8s} {'floats':>7s}")
    for r in rows:
        pair = "" if r.get("pair_ms") is None else f"{r['pair_ms']:8.2f} {r['pair_cpu_ms']:8.2f}"
        print(f"{r['stage']:34s} {r.get('n_points', ''):>5} {r['signature_ms']:8.2f} {r['signature_cpu_ms']:8.2f} "
              f"{pair:17s} {r.get('signature_floats', ''):>7}")


if __name__ == "__main__":
    main()
