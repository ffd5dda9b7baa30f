"""Figures of the modality gap: cosine heatmap, per-dimension mean difference, t-SNE before/after collapse."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: figures go to files
import matplotlib.pyplot as plt
import numpy as np
import torch

from robomutual.gap.diagnostics import class_prototypes
from robomutual.gap.ops import l2_normalize
from robomutual.gap.stats import GapStats


def _save(fig: plt.Figure, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path


def cosine_heatmap(visual: torch.Tensor, text: torch.Tensor, visual_labels: torch.Tensor, text_labels: torch.Tensor,
                   task_names: Sequence[str], path: str | Path, title: str) -> Path:
    """Cosine between each task's text prototype (rows) and visual prototype (columns); matched on the diagonal."""
    vc, vp = class_prototypes(visual, visual_labels)
    tc, tp = class_prototypes(text, text_labels)
    common = [int(c) for c in vc.tolist() if c in set(tc.tolist())]
    vp = vp[[vc.tolist().index(c) for c in common]]
    tp = tp[[tc.tolist().index(c) for c in common]]
    sims = (tp @ vp.T).numpy()
    names = [task_names[c] for c in common]
    size = max(4.0, 0.45 * len(names) + 2.5)
    fig, ax = plt.subplots(figsize=(size + 1.0, size))
    lim = float(np.abs(sims).max()) or 1.0
    im = ax.imshow(sims, cmap="RdBu_r", vmin=-lim, vmax=lim)
    ax.set_xticks(range(len(names)), names, rotation=60, ha="right", fontsize=8)
    ax.set_yticks(range(len(names)), names, fontsize=8)
    ax.set_xlabel("visual goal (task prototype)")
    ax.set_ylabel("language (task prototype)")
    if len(names) <= 12:
        for i in range(len(names)):
            for j in range(len(names)):
                ax.text(j, i, f"{sims[i, j]:.2f}", ha="center", va="center", fontsize=7,
                        fontweight="bold" if i == j else "normal")
    fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="cosine similarity")
    ax.set_title(title)
    return _save(fig, path)


def mean_difference_plot(stats: GapStats, path: str | Path, highlight_k: int = 0) -> Path:
    """|visual_mean - text_mean| per dimension, the top ``highlight_k`` dimensions marked (paper's Fig. 3a)."""
    diff = stats.gap.abs().double().numpy()
    fig, ax = plt.subplots(figsize=(9, 3.2))
    ax.bar(np.arange(stats.dim), diff, width=1.0, color="#4477aa")
    if highlight_k:
        top = stats.top_gap_dims(highlight_k).numpy()
        ax.bar(top, diff[top], width=1.0, color="#cc3311", label=f"top {highlight_k} (deleted by collapse=delete)")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlabel("embedding dimension")
    ax.set_ylabel("|mean visual - mean text|")
    ax.set_xlim(-0.5, stats.dim - 0.5)
    ax.set_title(f"Per-dimension modality gap (D={stats.dim}, {stats.count_visual} visual, {stats.count_text} text)")
    return _save(fig, path)


def _tsne(points: np.ndarray, seed: int) -> np.ndarray:
    from sklearn.manifold import TSNE

    perplexity = float(min(30.0, max(2.0, (points.shape[0] - 1) / 3.0)))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(points)


def tsne_plot(panels: Sequence[tuple[str, torch.Tensor, torch.Tensor]], visual_labels: torch.Tensor,
              text_labels: torch.Tensor, path: str | Path, max_points: int = 1500, seed: int = 0) -> Path:
    """One t-SNE panel per (title, visual, text) of both modalities; colour = task, marker = modality."""
    rng = np.random.default_rng(seed)
    n_v, n_t = panels[0][1].shape[0], panels[0][2].shape[0]
    keep_v = np.sort(rng.permutation(n_v)[: max(1, max_points * n_v // (n_v + n_t))])
    keep_t = np.sort(rng.permutation(n_t)[: max(1, max_points * n_t // (n_v + n_t))])
    vl, tl = visual_labels.numpy()[keep_v], text_labels.numpy()[keep_t]
    cmap = plt.get_cmap("tab20")
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 4.8), squeeze=False)
    for ax, (title, vis, txt) in zip(axes[0], panels, strict=True):
        pts = torch.cat([l2_normalize(vis[keep_v].double()), l2_normalize(txt[keep_t].double())]).numpy()
        xy = _tsne(pts, seed)
        ax.scatter(xy[: len(keep_v), 0], xy[: len(keep_v), 1], c=[cmap(int(c) % 20) for c in vl], marker="o", s=14,
                   alpha=0.7, label="visual goal")
        ax.scatter(xy[len(keep_v):, 0], xy[len(keep_v):, 1], c=[cmap(int(c) % 20) for c in tl], marker="^", s=40,
                   edgecolors="black", linewidths=0.5, label="language")
        ax.set_title(title)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0][0].legend(loc="best", fontsize=8)
    fig.suptitle("t-SNE of visual-goal and language embeddings (colour = task)")
    return _save(fig, path)
