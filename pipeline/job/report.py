"""The run report: ``report.md`` plus PNG plots in ``plots/``.

Plots: training curves (from the CSV logger), P(accept) along validation takes and their
negatives, key-step confusion on the most-confused step pairs (single-segment vs latent head),
and a PCA of the latent states coloured by step.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from pipeline.core.io import atomic_path, atomic_write_text
from pipeline.core.model import TaskModel
from pipeline.egoexo.store import SegmentTable
from pipeline.job.augment import SequenceSet, take_sequences
from pipeline.job.keystep import latent_features

__all__ = ["write_report"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> str:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")
    _plt().close(fig)
    return path.name


def plot_training_curves(train_dir: Path, path: Path) -> str | None:
    csv = train_dir / "logs" / "metrics.csv"
    if not csv.is_file():
        return None
    df = pd.read_csv(csv)
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.5))
    for col, label in (("train/loss_epoch", "train loss"), ("val/loss", "val loss")):
        if col in df:
            d = df.dropna(subset=[col])
            axes[0].plot(d["epoch"], d[col], marker="o", ms=3, label=label)
    axes[0].set_xlabel("epoch"), axes[0].set_ylabel("cross-entropy"), axes[0].legend()
    for col, label in (("train/step_accuracy", "train step acc."), ("val/step_accuracy", "val step acc."),
                       ("val/sequence_accuracy", "val sequence acc."), ("val/auroc", "val AUROC")):
        if col in df:
            d = df.dropna(subset=[col])
            axes[1].plot(d["epoch"], d[col], marker="o", ms=3, label=label)
    axes[1].set_xlabel("epoch"), axes[1].set_ylim(0.4, 1.01), axes[1].legend(fontsize=8)
    fig.suptitle("acceptance training")
    return _save(fig, path)


def plot_accept_curves(seqs: SequenceSet, p: np.ndarray, path: Path, n_takes: int = 3, n_neg: int = 3) -> str:
    plt = _plt()
    rng = np.random.default_rng(0)
    pos_idx = np.flatnonzero(seqs.deviation < 0)
    pos_idx = pos_idx[np.argsort(-seqs.lengths[pos_idx], kind="stable")][: max(n_takes * 4, n_takes)]
    chosen = rng.choice(pos_idx, size=min(n_takes, len(pos_idx)), replace=False)
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.2 * len(chosen), 3.2), squeeze=False)
    for ax, j in zip(axes[0], chosen):
        take = seqs.take[j]
        ax.plot(p[seqs.offsets[j]: seqs.offsets[j + 1]], "k-o", ms=4, lw=2.2, label="real take", zorder=5)
        negs = np.flatnonzero((seqs.take == take) & (seqs.deviation >= 0))
        for q in rng.choice(negs, size=min(n_neg, len(negs)), replace=False) if len(negs) else []:
            line, = ax.plot(p[seqs.offsets[q]: seqs.offsets[q + 1]], "-o", ms=2, alpha=0.8)
            ax.axvline(seqs.deviation[q], color=line.get_color(), ls=":", alpha=0.6)
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.set_ylim(-0.03, 1.03), ax.set_xlabel("step k"), ax.set_title(str(seqs.take_uids[take])[:13], fontsize=9)
    axes[0][0].set_ylabel("P(accept | o_0..o_k)")
    axes[0][0].legend(fontsize=8, loc="lower left")
    fig.suptitle("validation takes (black) and negatives (dotted line = deviation step)")
    return _save(fig, path)


def plot_order_negative(seqs: SequenceSet, p: np.ndarray, path: Path, n: int = 3) -> str | None:
    """P(accept) along ``order`` negatives (the take's own later segment brought forward) next to
    the real take they come from."""
    from pipeline.job.families import FAMILIES

    neg = np.flatnonzero(seqs.families() == FAMILIES.index("order"))
    if not len(neg):
        return None
    pos_of = {int(seqs.take[j]): j for j in np.flatnonzero(seqs.deviation < 0)}
    rng = np.random.default_rng(0)
    chosen = rng.choice(neg, size=min(n, len(neg)), replace=False)
    plt = _plt()
    fig, axes = plt.subplots(1, len(chosen), figsize=(4.2 * len(chosen), 3.2), squeeze=False)
    for ax, q in zip(axes[0], chosen):
        j = pos_of.get(int(seqs.take[q]))
        if j is not None:
            ax.plot(p[seqs.offsets[j]: seqs.offsets[j + 1]], "k-o", ms=3, lw=2, label="real take")
        ax.plot(p[seqs.offsets[q]: seqs.offsets[q + 1]], "-o", color="tab:red", ms=3, label="order negative")
        ax.axvline(seqs.deviation[q], color="tab:red", ls=":", label="first invalid step")
        ax.axhline(0.5, color="grey", lw=0.5)
        ax.set_ylim(-0.03, 1.03), ax.set_xlabel("step k"), ax.set_title(str(seqs.take_uids[seqs.take[q]])[:13], fontsize=9)
    axes[0][0].set_ylabel("P(accept | o_0..o_k)")
    axes[0][0].legend(fontsize=7, loc="lower left")
    fig.suptitle(f"{seqs.split}: a take's own later segment brought forward (red) vs the real take (black)")
    return _save(fig, path)


def _procedure_sections(metrics: dict[str, Any]) -> list[str]:
    """The family x method tables, key-step methods and the label noise of the synthesis rule."""
    lines: list[str] = []
    fam = metrics.get("acceptance_by_family", {})
    for split in ("test", "val"):
        if split not in fam:
            continue
        lines += ["", f"## Acceptance by negative family and method ({split})", "",
                  "Each row: the positives of the split plus one family's negatives. LATMOS accepts above 0.5; "
                  "a baseline's threshold is the one that maximises val step accuracy. Matched AUROC: at each "
                  "negative's first wrong step against the same take's intact execution at the same step "
                  "(a position prior scores 0.5 there; on order, skip and repeat so do scenario and style).", "",
                  "| family | method | step acc. | AUROC | matched AUROC | detected | delay | sequences |",
                  "|---|---|---|---|---|---|---|---|"]
        methods = fam[split]
        families = list(next(iter(methods.values())).keys()) if methods else []
        for f in families:
            for name, per in methods.items():
                m = per.get(f)
                if m:
                    lines.append(f"| {f} | {name} | {_fmt(m['step_accuracy'])} | {_fmt(m['auroc'])} | "
                                 f"{_fmt(m.get('matched_auroc', float('nan')))} | "
                                 f"{_fmt(m.get('detected', float('nan')))} | {_fmt(m.get('detection_delay', float('nan')))} | "
                                 f"{m['num_sequences']} |")
    ks = metrics.get("keystep", {})
    if any("methods" in v for v in ks.values()):
        splits = [s for s in ("val", "test") if s in ks]
        lines += ["", "## Key-step top-1 by method (training-split label space)", "",
                  "| method | " + " | ".join(splits) + " |", "|---|" + "---|" * len(splits)]
        for name in ks[splits[0]]["methods"]:
            lines.append(f"| {name} | " + " | ".join(_fmt(ks[s]["methods"][name]["top1"]) for s in splits) + " |")
    neg = metrics.get("negatives", {})
    if neg:
        lines += ["", "## Negatives and their labels", ""]
        for split in ("val", "test"):
            if split not in neg:
                continue
            truth = neg[split]["labels"] == "truth"
            lines += [f"{split}: labels from {'the task graphs (ground truth)' if truth else 'the synthesis rule'}.", ""]
            if not truth:
                lines += ["No ground truth here (real data): the synthesis rule's label (\"not a prefix of any real "
                          "take of the split\") is all there is, and it can call a valid order a negative.", ""]
            lines += ["| family | candidates | kept | too-short takes | rule: valid negatives | rule: step label noise |",
                      "|---|---|---|---|---|---|"]
            for f, st in neg[split]["families"].items():
                noise = st.get("noise") or {}
                lines.append(f"| {f} | {st['candidates']} | {st['kept']} | {st['takes_too_short']} | "
                             f"{_fmt(noise.get('valid_negatives', float('nan')))} | "
                             f"{_fmt(noise.get('step_label_noise', float('nan')))} |")
            lines.append("")
        if "training_mix" in neg:
            lines += [f"Training mix (synthesis-rule labels, weights): {neg['training_mix']}.", ""]
    return lines


def confused_pairs(y: np.ndarray, proba: np.ndarray, n: int = 4) -> list[tuple[int, int, int]]:
    """The ``n`` class pairs the classifier confuses most: ``(a, b, count)``."""
    c = proba.shape[1]
    pred = proba.argmax(1)
    cm = np.bincount(y * c + pred, minlength=c * c).reshape(c, c)
    sym = cm + cm.T
    np.fill_diagonal(sym, 0)
    iu = np.triu_indices(c, 1)
    order = np.argsort(-sym[iu], kind="stable")[:n]
    return [(int(iu[0][i]), int(iu[1][i]), int(sym[iu][i])) for i in order if sym[iu][i] > 0]


def plot_confusion(keystep_dir: Path, names: dict[int, str], path: Path) -> tuple[str | None, list[dict[str, Any]]]:
    f = keystep_dir / "val_predictions.npz"
    if not f.is_file():
        return None, []
    d = np.load(f)
    y, single, latent = d["y"], d["single"], d["latent"]
    pairs = confused_pairs(y, single)
    if not pairs:
        return None, []
    plt = _plt()
    fig, axes = plt.subplots(2, len(pairs), figsize=(3.4 * len(pairs), 7), squeeze=False)
    fig.subplots_adjust(hspace=0.6, wspace=0.6)
    rows = []
    for col, (a, b, _) in enumerate(pairs):
        sel = np.isin(y, [a, b])
        for r, (tag, proba) in enumerate((("single segment", single), ("LATMOS latent", latent))):
            pred = proba[sel].argmax(1)
            m = np.array([[np.sum((y[sel] == t) & (pred == q)) for q in (a, b)] for t in (a, b)])
            ax = axes[r][col]
            ax.imshow(m, cmap="Blues")
            for i in range(2):
                for j in range(2):
                    ax.text(j, i, int(m[i, j]), ha="center", va="center")
            labels = [names.get(a, str(a))[:18], names.get(b, str(b))[:18]]
            ax.set_xticks([0, 1], labels, fontsize=7, rotation=15), ax.set_yticks([0, 1], labels, fontsize=7)
            ax.set_title(f"{tag}: acc {np.trace(m) / max(1, m.sum()):.2f}", fontsize=8)
            if r == 0:
                rows.append({"a": labels[0], "b": labels[1], "n": int(sel.sum())})
            rows[-1][tag] = float(np.trace(m) / max(1, m.sum()))
    fig.suptitle("val key-step confusion on the most-confused pairs (rows: true, cols: predicted; other classes omitted)")
    return _save(fig, path), rows


def plot_latent_pca(model: TaskModel, table: SegmentTable, path: Path, max_steps: int = 12) -> str | None:
    from sklearn.decomposition import PCA

    meta = table.meta
    if (meta["split"] == "val").sum() < 3:
        return None
    pos = take_sequences(meta, "val")
    lat = latent_features(model, table.embeddings, pos)[pos.rows]
    steps = meta["step_unique_id"].to_numpy(dtype=np.int64, na_value=-1)[pos.rows]
    top = pd.Series(steps).value_counts().index[:max_steps].to_numpy()
    keep = np.isin(steps, top)
    z = PCA(2, random_state=0).fit_transform(lat[keep])
    emb_z = PCA(2, random_state=0).fit_transform(table.embeddings[pos.rows][keep])
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    named = meta.dropna(subset=["step_unique_id"])
    names = dict(zip(named["step_unique_id"].astype(int), named["step_name"]))
    for s in top:
        m = steps[keep] == s
        axes[0].scatter(emb_z[m, 0], emb_z[m, 1], s=6, alpha=0.6, label=str(names.get(int(s), s))[:22])
        axes[1].scatter(z[m, 0], z[m, 1], s=6, alpha=0.6)
    axes[0].set_title("segment embeddings (PCA)"), axes[1].set_title("LATMOS latent states h_k (PCA)")
    axes[0].legend(fontsize=6, markerscale=2, loc="best")
    return _save(fig, path)


def _fmt(v: Any) -> str:
    return f"{v:.4f}" if isinstance(v, float) else str(v)


def write_report(run_dir: Path, metrics: dict[str, Any], table: SegmentTable, model: TaskModel,
                 scores: dict[str, tuple[SequenceSet, np.ndarray]], train_dir: Path) -> Path:
    """Write ``run_dir/report.md`` and ``run_dir/plots/*.png``."""
    plots = run_dir / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    keystep_dir = run_dir / "keystep"
    space = keystep_dir / "label_mapping.csv"
    label_names = {}
    if space.is_file():
        lm = pd.read_csv(space)
        label_names = dict(zip(lm["label_id"], lm["step_name"].astype(str)))
    curves = plot_training_curves(train_dir, plots / "training_curves.png")
    accept = plot_accept_curves(*scores["val"], plots / "p_accept_val.png")
    order_split = "test" if "test" in scores else "val"
    order = plot_order_negative(*scores[order_split], plots / "p_accept_order.png")
    conf, conf_rows = plot_confusion(keystep_dir, label_names, plots / "keystep_confusion.png")
    pca = plot_latent_pca(model, table, plots / "latent_pca.png")
    acc = metrics["acceptance"]
    lines = [f"# LATMOS run report: `{run_dir.name}`", "",
             f"Features: `{metrics['data']['provenance'].get('source')}` "
             f"({metrics['data']['provenance'].get('model')}, dim {metrics['data']['provenance'].get('dim')}), "
             f"{metrics['data']['segments']} segments, takes {metrics['data']['takes']}.", "",
             "## Acceptance (per step = the paper's metric)", "",
             "| split | step acc. | sequence acc. | AUROC | pos. steps | neg. steps | detected | delay | sequences |",
             "|---|---|---|---|---|---|---|---|---|"]
    for split, m in acc.items():
        lines.append(f"| {split} | {_fmt(m['step_accuracy'])} | {_fmt(m['sequence_accuracy'])} | {_fmt(m['auroc'])} | "
                     f"{_fmt(m['positive_step_accuracy'])} | {_fmt(m['negative_step_accuracy'])} | "
                     f"{_fmt(m.get('detected', float('nan')))} | {_fmt(m.get('detection_delay', float('nan')))} | "
                     f"{m['num_sequences']} |")
    lines += _procedure_sections(metrics)
    lines += ["", "## Key-step recognition (frozen backbone vs single segment, val)", "",
              "| label space | classes | top-1 latent | top-1 single | top-5 latent | top-5 single | val segments |",
              "|---|---|---|---|---|---|---|"]
    for key, label in (("keystep", "training split"), ("keystep_benchmark", "benchmark label_mapping.csv")):
        if key in metrics:
            m = metrics[key]["val"]
            lines.append(f"| {label} | {m['num_classes']} | {_fmt(m['top1_latent'])} | {_fmt(m['top1_single'])} | "
                         f"{_fmt(m['top5_latent'])} | {_fmt(m['top5_single'])} | {m['num_val_segments']} |")
    if conf_rows:
        lines += ["", "Most-confused step pairs of the single-segment head (accuracy within the pair):", "",
                  "| pair | segments | single | latent |", "|---|---|---|---|"]
        for r in conf_rows:
            lines.append(f"| {r['a']} / {r['b']} | {r['n']} | {r['single segment']:.2f} | {r['LATMOS latent']:.2f} |")
    if "training" in metrics:
        t = metrics["training"]
        lines += ["", "## Training", "", ", ".join(f"{k}: {v}" for k, v in t.items())]
    lines += ["", "## Plots", ""]
    for title, f in (("Training curves", curves), ("P(accept) along validation takes", accept),
                     ("P(accept) along order negatives and their real takes", order),
                     ("Key-step confusion", conf), ("Latent states", pca)):
        if f:
            lines += [f"### {title}", "", f"![{title}](plots/{f})", ""]
    return atomic_write_text(run_dir / "report.md", "\n".join(lines) + "\n")
