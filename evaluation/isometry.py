"""The isometric-model check (paper Sec. II-A, Fig. 3) on the ICT face model, with fixed correspondences.

Do the model's expressions bend the face (geodesic distances kept) or stretch it? On about
130 points spread over the narrow face area (farthest-point sampling on the mean face), the
geodesic and the Euclidean distances between all point pairs are computed on the neutral face
and on each expression of a few subjects; the changes against neutral are pooled and their
standard deviations reported, absolute (mm) and relative (% of the neutral distance).
No scanner and no landmark detection are involved: the model's vertices are the correspondences.

Two topologies:

``cut``
    The model's own narrow face: the mouth is a hole, so no geodesic crosses the lips
    (the paper's topological constraint, Sec. III-A).
``no_cut``
    The mouth hole closed by a triangle fan around its centroid, as if the lips were
    glued: geodesics may cross the mouth, and an opening jaw stretches them.

Paper (one real subject, markers): geodesic 5.89 mm / 15.85 %, Euclidean 12.03 mm / 39.62 %.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facescan.errors import FacescanError
from facescan.evaluation.plots import pyplot, save_figure
from facescan.geometry.surface import Surface

PAPER = {"geodesic": {"abs_std_mm": 5.89, "rel_std_pct": 15.85},
         "euclidean": {"abs_std_mm": 12.03, "rel_std_pct": 39.62}}
MOUTH_LANDMARKS = slice(60, 68)  # Multi-PIE inner-lip landmarks: they sit on the mouth hole's rim


@dataclass(frozen=True)
class FaceArea:
    """The narrow face area of the model: its triangles, its mouth rim loop and the sample points.

    Attributes
    ----------
    n_vertices : int
        Model vertices 0..n_vertices-1 form the area.
    faces : (m, 3) int64
    mouth_loop : (k,) int64
        Ordered boundary loop of the mouth hole.
    samples : (p,) int64
        Vertex indices of the sample points.
    """

    n_vertices: int
    faces: np.ndarray
    mouth_loop: np.ndarray
    samples: np.ndarray


def face_area(model, *, n_samples: int = 130) -> FaceArea:
    """The narrow face area of `model` and `n_samples` farthest-point samples on its mean face."""
    n = model.narrow_face_last_vertex + 1
    faces = model.triangles[(model.triangles < n).all(axis=1)]
    loops = boundary_loops(faces)
    mouth_centre = model.neutral[model.landmarks_68[MOUTH_LANDMARKS]].mean(axis=0)
    mouth_loop = min(loops, key=lambda loop: np.linalg.norm(model.neutral[loop].mean(axis=0) - mouth_centre))
    samples = farthest_point_sampling(np.asarray(model.neutral[:n], dtype=np.float64), n_samples,
                                      start=model.nose_tip_vertex)
    return FaceArea(n_vertices=n, faces=faces, mouth_loop=np.asarray(mouth_loop, dtype=np.int64), samples=samples)


def boundary_loops(faces: np.ndarray) -> list[np.ndarray]:
    """Ordered boundary loops (vertex index arrays) of a manifold triangle mesh."""
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    undirected = np.sort(directed, axis=1)
    _, inverse, counts = np.unique(undirected, axis=0, return_inverse=True, return_counts=True)
    border = directed[counts[inverse.reshape(-1)] == 1]
    successor = dict(zip(border[:, 0].tolist(), border[:, 1].tolist()))
    loops, seen = [], set()
    for start in successor:
        if start in seen:
            continue
        loop, v = [], start
        while v not in seen:
            seen.add(v)
            loop.append(v)
            v = successor[v]
        loops.append(np.array(loop))
    return loops


def farthest_point_sampling(points: np.ndarray, count: int, *, start: int = 0) -> np.ndarray:
    """(count,) int64: indices of `count` points each farthest (Euclidean) from those chosen before."""
    if count > len(points):
        raise FacescanError(f"cannot sample {count} points from {len(points)}")
    chosen = np.empty(count, dtype=np.int64)
    chosen[0] = start
    nearest = np.linalg.norm(points - points[start], axis=1)
    for k in range(1, count):
        chosen[k] = int(np.argmax(nearest))
        np.minimum(nearest, np.linalg.norm(points - points[chosen[k]], axis=1), out=nearest)
    return chosen


def area_surface(vertices: np.ndarray, area: FaceArea, *, cut: bool) -> Surface:
    """The narrow face of one shape as a Surface; without the cut the mouth hole is fan-filled."""
    v = np.asarray(vertices[: area.n_vertices], dtype=np.float64)
    if cut:
        return Surface(v, area.faces)
    centre = len(v)
    loop = area.mouth_loop
    # The loop runs along the hole with the face on its left, so (next, current, centre) keeps orientation.
    fan = np.stack([np.roll(loop, -1), loop, np.full_like(loop, centre)], axis=1)
    return Surface(np.vstack([v, v[loop].mean(axis=0)]), np.vstack([area.faces, fan]))


def pair_distances(surface: Surface, samples: np.ndarray, *, geodesic: bool) -> np.ndarray:
    """(p*(p-1)/2,) float64 mm: distances between all sample pairs (upper triangle, row-major)."""
    iu = np.triu_indices(len(samples), k=1)
    if geodesic:
        from facescan.recognition.geodesics import distances_from
        d = distances_from(surface, samples)[:, samples]
        d = 0.5 * (d + d.T)
    else:
        p = surface.vertices[samples]
        d = np.linalg.norm(p[:, None] - p[None], axis=-1)
    return d[iu]


def run_check(model, *, subject_seeds=(0, 1, 2), n_samples: int = 130, expressions=None,
              progress: bool = False) -> dict:
    """Pool distance changes (expression minus neutral) over subjects and expressions.

    Returns
    -------
    dict: {'cut'|'no_cut': {'geodesic'|'euclidean': {abs_std_mm, rel_std_pct, abs_mean_mm, rel_mean_pct,
    'open'|'closed' splits}}}, plus 'changes' (raw arrays for the histogram, not JSON) and the setup.
    """
    from facescan.sim.subjects import draw_subject, standard_expressions
    expressions = expressions or standard_expressions()[1:]
    area = face_area(model, n_samples=n_samples)
    changes = {(t, kind): {"abs": [], "rel": [], "open": []} for t in ("cut", "no_cut") for kind in ("geodesic", "euclidean")}
    jobs = [(seed, e) for seed in subject_seeds for e in expressions]
    iterator = jobs
    if progress:
        from tqdm import tqdm
        iterator = tqdm(jobs, desc="isometry check", unit="shape")
    reference = {}
    for seed, expression in iterator:
        identity = draw_subject(seed).identity
        for cut in (True, False):
            topo = "cut" if cut else "no_cut"
            if (seed, topo) not in reference:
                neutral = area_surface(model.shape(identity), area, cut=cut)
                reference[seed, topo] = {kind: pair_distances(neutral, area.samples, geodesic=kind == "geodesic")
                                         for kind in ("geodesic", "euclidean")}
            shape = area_surface(model.shape(identity, expression.weights), area, cut=cut)
            for kind in ("geodesic", "euclidean"):
                d0 = reference[seed, topo][kind]
                d = pair_distances(shape, area.samples, geodesic=kind == "geodesic")
                bucket = changes[topo, kind]
                bucket["abs"].append(d - d0)
                bucket["rel"].append((d - d0) / d0 * 100.0)
                bucket["open"].append(np.full(d.size, expression.mouth_open))
    table = {}
    raw = {}
    for (topo, kind), bucket in changes.items():
        a, r, o = (np.concatenate(bucket[k]) for k in ("abs", "rel", "open"))
        raw[topo, kind] = (a, r)
        entry = dict(abs_std_mm=float(a.std()), rel_std_pct=float(r.std()),
                     abs_mean_mm=float(a.mean()), rel_mean_pct=float(r.mean()))
        for name, rows in (("open", o), ("closed", ~o)):
            if rows.any():
                entry[name] = dict(abs_std_mm=float(a[rows].std()), rel_std_pct=float(r[rows].std()))
        table.setdefault(topo, {})[kind] = entry
    for topo in table:
        g, e = table[topo]["geodesic"], table[topo]["euclidean"]
        table[topo]["ratio_rel_std"] = g["rel_std_pct"] / e["rel_std_pct"]
    return dict(expression_model="ict-linear", subjects=list(subject_seeds), n_expressions=len(expressions),
                n_points=int(n_samples), n_pairs=int(n_samples * (n_samples - 1) // 2), geodesics="facescan.recognition.geodesics (FMM)",
                table=table, paper=PAPER, paper_ratio_rel_std=PAPER["geodesic"]["rel_std_pct"] / PAPER["euclidean"]["rel_std_pct"],
                changes=raw)


def format_table(result: dict) -> str:
    """The check as a printable table beside the paper's numbers."""
    lines = [f"{'topology':<8} {'distance':<10} {'std abs (mm)':>13} {'std rel (%)':>12}   open/closed rel (%)",
             "-" * 70]
    for topo in ("cut", "no_cut"):
        for kind in ("geodesic", "euclidean"):
            e = result["table"][topo][kind]
            split = f"{e.get('open', {}).get('rel_std_pct', float('nan')):.2f} / {e.get('closed', {}).get('rel_std_pct', float('nan')):.2f}"
            lines.append(f"{topo:<8} {kind:<10} {e['abs_std_mm']:>13.2f} {e['rel_std_pct']:>12.2f}   {split}")
        lines.append(f"{'':<8} {'ratio g/e':<10} {'':>13} {result['table'][topo]['ratio_rel_std']:>12.2f}")
    for kind in ("geodesic", "euclidean"):
        p = result["paper"][kind]
        lines.append(f"{'paper':<8} {kind:<10} {p['abs_std_mm']:>13.2f} {p['rel_std_pct']:>12.2f}")
    lines.append(f"{'paper':<8} {'ratio g/e':<10} {'':>13} {result['paper_ratio_rel_std']:>12.2f}")
    return "\n".join(lines)


def plot_histograms(result: dict, path) -> None:
    """Fig. 3 style: normalized histograms of absolute and relative changes, geodesic solid, Euclidean dotted."""
    plt = pyplot()
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for row, topo in enumerate(("cut", "no_cut")):
        for col, (index, unit, limit) in enumerate(((0, "mm", 15.0), (1, "%", 30.0))):
            ax = axes[row, col]
            bins = np.linspace(-limit, limit, 121)
            for kind, style in (("geodesic", "-"), ("euclidean", ":")):
                values = result["changes"][topo, kind][index]
                hist, edges = np.histogram(values, bins=bins, density=True)
                ax.plot(0.5 * (edges[1:] + edges[:-1]), hist, style, color="k", label=f"{kind} (std {values.std():.2f} {unit})")
            ax.set_xlabel(f"{'absolute' if index == 0 else 'relative'} change ({unit})")
            ax.set_title(f"{'with lip cut' if topo == 'cut' else 'without lip cut'}", fontsize=9)
            ax.legend(fontsize=8)
    fig.suptitle(f"distance changes under {result['n_expressions']} expressions, {len(result['subjects'])} subjects, "
                 f"{result['n_points']} points ({result['expression_model']})", fontsize=10)
    save_figure(fig, path)
