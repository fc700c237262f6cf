"""Pictures of recognition results: ROC and CMC curves, the MDS map of dissimilarities (paper Fig. 6), PNG files.

`pyplot` and `save_figure` are the matplotlib set-up every evaluation picture uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from facescan.evaluation.metrics import STRENGTHS, ScanLabel, equal_error_rate, roc_curve


def classical_mds(dissimilarity: np.ndarray, *, dim: int = 2) -> np.ndarray:
    """(n, dim) float64: Torgerson's classical MDS of a symmetric (n, n) dissimilarity matrix."""
    d = np.asarray(dissimilarity, dtype=np.float64)
    d = 0.5 * (d + d.T)
    n = len(d)
    centred = -0.5 * (d ** 2 - (d ** 2).mean(axis=0) - (d ** 2).mean(axis=1)[:, None] + (d ** 2).mean())
    values, vectors = np.linalg.eigh(centred)
    order = np.argsort(values)[::-1][:dim]
    return vectors[:, order] * np.sqrt(np.clip(values[order], 0, None))[None, :] if n else np.zeros((0, dim))


def plot_roc(curves: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path, *, title: str = "ROC") -> Path:
    """Plot FRR against FAR (log FAR) for each named (genuine, impostor) pair; PNG at `path`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, (genuine, impostor) in curves.items():
        far, frr, _ = roc_curve(genuine, impostor)
        eer, _ = equal_error_rate(genuine, impostor)
        ax.plot(np.maximum(far, 1e-4) * 100, frr * 100, label=f"{name} (EER {eer * 100:.2f} %)")
    ax.plot([0.01, 100], [0.01, 100], color="0.7", lw=0.8, ls=":")
    ax.set_xscale("log")
    ax.set_xlim(0.01, 100)
    ax.set_ylim(0, 100)
    ax.set_xlabel("false accept rate (%)")
    ax.set_ylabel("false reject rate (%)")
    ax.set_title(title)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_cmc(curves: dict[str, np.ndarray], path: str | Path, *, title: str = "CMC") -> Path:
    """Plot recognition rate against rank for each named CMC curve; PNG at `path`."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.5))
    for name, cmc in curves.items():
        cmc = np.asarray(cmc)
        ax.step(np.arange(1, cmc.size + 1), cmc * 100, where="post", label=f"{name} (rank-1 {cmc[0] * 100:.1f} %)")
    ax.set_xlabel("rank")
    ax.set_ylabel("recognition rate (%)")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="lower right")
    ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_mds_map(dissimilarity: np.ndarray, labels: list[ScanLabel], path: str | Path, *,
                 title: str = "dissimilarities (classical MDS)") -> Path:
    """The paper's Fig. 6: all-vs-all dissimilarities drawn in 2-D, one colour per subject.

    Marker: circle closed mouth, triangle open mouth, star the neutral (gallery) scan;
    marker size grows with expression strength.
    """
    plt = pyplot()
    xy = classical_mds(dissimilarity)
    subjects = np.array([l.subject for l in labels])
    palette = plt.get_cmap("tab20")
    sizes = {s: 14 + 12 * i for i, s in enumerate(STRENGTHS)}
    fig, ax = plt.subplots(figsize=(7, 6))
    for k, subject in enumerate(np.unique(subjects)):
        colour = palette(k % 20)
        for label, (x, y) in zip(labels, xy):
            if label.subject != subject:
                continue
            marker = "*" if label.strength == "neutral" else ("^" if label.mouth_open else "o")
            ax.scatter(x, y, s=sizes.get(label.strength, 30) * (3 if marker == "*" else 1), marker=marker,
                       color=colour, edgecolors="k" if marker == "*" else "none", linewidths=0.5, alpha=0.85)
        centre = xy[subjects == subject].mean(axis=0)
        ax.annotate(str(subject), centre, fontsize=7, ha="center", va="center")
    ax.set_title(title + "\ncolour: subject; o closed, ^ open mouth, * neutral; size: strength", fontsize=9)
    ax.set_xticks([])
    ax.set_yticks([])
    return save_figure(fig, path)


def pyplot():
    """matplotlib.pyplot on the Agg backend (files only: no display is needed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def save_figure(fig, path: str | Path) -> Path:
    """Write `fig` as a PNG at `path` (folders made), close it and return the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    pyplot().close(fig)
    return path
