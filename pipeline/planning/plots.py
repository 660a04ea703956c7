"""Figures of the planning stage (matplotlib, Agg).

* :func:`plot_search_efficiency` — the paper's Fig. 4: search efficiency ``E / K''`` per heuristic
  (box plot over seeds, mean marked).
* :func:`plot_latent_tree` — the paper's Fig. 5: the PCA of the latent states of every generated node
  of a search tree (grey edges parent → child), the final plan highlighted, and rendered frames of
  a few key states of the plan (start, key picked up, door opened, goal).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.io import atomic_path
from pipeline.planning.astar import SearchResult
from pipeline.planning.env import Layout, TaskState
from pipeline.planning.observations import ImageRenderer

__all__ = ["plot_search_efficiency", "plot_latent_tree", "key_states"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def plot_search_efficiency(reports: dict[str, Any], out: str | Path | None = None, title: str = "",
                           key: str = "search_efficiency"):
    """Box plot of per-seed ``E / K''`` (``key="expansions_per_optimal_step"``: ``E / K*``) for each
    heuristic; ``reports`` maps a label to an :class:`~pipeline.planning.evaluate.EvalReport` (or its
    ``to_dict()``)."""
    plt = _plt()
    labels, data = [], []
    for label, rep in reports.items():
        rows = rep["per_seed"] if isinstance(rep, dict) else [r.__dict__ for r in rep.per_seed]
        vals = [r[key] for r in rows if r.get(key) is not None]
        labels.append(label)
        data.append(vals if vals else [np.nan])
    fig, ax = plt.subplots(figsize=(1.4 * len(labels) + 2, 3.6))
    ax.boxplot(data, showfliers=True, whis=(5, 95))
    ax.set_xticks(range(1, len(labels) + 1), labels, rotation=20)
    means = [np.nanmean(d) for d in data]
    ax.plot(range(1, len(labels) + 1), means, "r^", label="mean")
    for i, m in enumerate(means, 1):
        ax.annotate(f"{m:.2f}", (i, m), textcoords="offset points", xytext=(8, 0), fontsize=8, color="r")
    ax.axhline(1.0, color="grey", lw=0.8, ls="--")
    ax.set_yscale("log")
    ax.set_ylabel("search efficiency E / K''" if key == "search_efficiency" else "expansions per optimal step E / K*")
    ax.set_title(title or "DoorKey: search efficiency per heuristic")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    if out is not None:
        _save(fig, out, 120)
    return fig


def key_states(states: list[TaskState], k: int = 4) -> list[int]:
    """Indices of the plan's key states: start, key picked up, door opened, goal (then evenly spaced)."""
    idx = [0]
    for i in range(1, len(states)):
        a, b = states[i - 1], states[i]
        if (b.has_key and not a.has_key) or (b.door != a.door):
            idx.append(i)
    idx.append(len(states) - 1)
    idx = sorted(set(idx))
    if len(idx) < k:
        extra = [int(round(x)) for x in np.linspace(0, len(states) - 1, k + 2)]
        idx = sorted(set(idx) | set(extra[1:-1]))[:k] if len(states) >= k else idx
    return idx[:k] if len(idx) > k else idx


def plot_latent_tree(results: dict[str, SearchResult], layout: Layout, out: str | Path | None = None,
                     tile_size: int = 16):
    """One row per search (``results`` maps a label to a :class:`SearchResult` run with
    ``keep_tree=True`` and latents): PCA of the tree's latents, then the plan's key frames."""
    from sklearn.decomposition import PCA

    plt = _plt()
    allz = np.concatenate([np.stack([n.latent for n in r.nodes if n.latent is not None]) for r in results.values()])
    pca = PCA(n_components=2).fit(allz)
    renderer = ImageRenderer(layout, tile_size)
    n_frames = 4
    fig, axes = plt.subplots(len(results), 1 + n_frames, figsize=(3.2 + 1.9 * n_frames, 3.2 * len(results)),
                             gridspec_kw={"width_ratios": [2.2] + [1] * n_frames}, squeeze=False)
    for row, (label, r) in enumerate(results.items()):
        ax = axes[row, 0]
        z = pca.transform(np.stack([n.latent for n in r.nodes]))
        for i, n in enumerate(r.nodes):
            if n.parent >= 0:
                ax.plot([z[n.parent, 0], z[i, 0]], [z[n.parent, 1], z[i, 1]], color="0.75", lw=0.5, zorder=1)
        ax.scatter(z[:, 0], z[:, 1], s=4, c=["0.55" if n.expanded else "0.8" for n in r.nodes], zorder=2)
        p = z[r.path_ids]
        ax.plot(p[:, 0], p[:, 1], "-o", color="tab:blue", ms=3, lw=1.6, zorder=3, label="plan")
        ax.scatter(p[:1, 0], p[:1, 1], marker="s", color="k", zorder=4, s=20, label="start")
        ax.set_title(f"{label}: E={r.expansions}, K''={r.plan_length}, generated={r.generated}", fontsize=9)
        ax.set_xlabel("PC 1")
        ax.set_ylabel("PC 2")
        ax.legend(fontsize=7, loc="best")
        ks = key_states(r.states, n_frames)
        for j in range(n_frames):
            a = axes[row, 1 + j]
            a.axis("off")
            if j < len(ks):
                a.imshow(renderer.frame_hwc(r.states[ks[j]]), interpolation="nearest")
                a.set_title(f"step {ks[j]}", fontsize=8)
    fig.tight_layout()
    if out is not None:
        _save(fig, out, 110)
    return fig


def _save(fig, out: str | Path, dpi: int) -> None:
    """PNG, written atomically (temp file + rename)."""
    with atomic_path(Path(out)) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
