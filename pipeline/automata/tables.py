"""The benchmark's Markdown tables and plot, read off a list of finished cells and the preset grid:
one function per table (:func:`table1`, :func:`table1_per_task`, :func:`table2`,
:func:`table_positive`, :func:`table_extraction`), :func:`plot_accuracy_vs_hidden`, and
:func:`write_tables` writing them all."""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.automata.settings import POSITIVE_WALK_PREFIXES_LIVE
from pipeline.core.io import atomic_path, atomic_write_text

__all__ = ["mean_std", "avg_over_tasks", "select", "table1", "table1_per_task", "table2", "table_positive",
           "table_extraction", "plot_accuracy_vs_hidden", "write_tables"]

Cells = list[dict[str, Any]]


def mean_std(values: list[float]) -> str:
    """``mean ± std`` to three places (one value: the value; none: ``–``)."""
    if not values:
        return "–"
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.3f} ± {a.std():.3f}" if len(a) > 1 else f"{a.mean():.3f}"


def avg_over_tasks(cells: Cells, key: str = "accuracy") -> list[float]:
    """Per seed, the mean over tasks (the paper's tables average the formulas); one value per seed."""
    by_seed: dict[int, list[float]] = defaultdict(list)
    for c in cells:
        by_seed[c["seed"]].append(c[key])
    return [float(np.mean(v)) for _, v in sorted(by_seed.items())]


def select(cells: Cells, **kw: Any) -> Cells:
    """The cells whose fields equal ``kw``."""
    return [c for c in cells if all(c.get(k) == v for k, v in kw.items())]


def _base(cells: Cells) -> Cells:
    return select(cells, variant="base", protocol="paper")


def _subset(cells: Cells, backbone: str, tasks: list[str]) -> str:
    """A row label's note when a backbone's cells cover only some of the tasks (a protocol's scope):
    its mean is then over those tasks only."""
    n = len({c["task"] for c in cells if c.get("model") == f"latmos-{backbone}"})
    return f" ({n} of {len(tasks)} tasks)" if 0 < n < len(tasks) else ""


def table1(cells: Cells, spec: dict[str, Any]) -> str:
    """Table I: base variant, paper protocol, mean over tasks, by hidden / rank factor."""
    hfs, tasks = spec["hidden_factors"], spec["tasks"]
    ms, avg = mean_std, avg_over_tasks
    lines = [f"Table I — base, paper protocol: sequence-level acceptance accuracy, mean over tasks "
             f"({', '.join(tasks)}), mean ± std over seeds.", "",
             "| model | " + " | ".join(f"factor {f:g}" for f in hfs) + " |", "|---" * (len(hfs) + 1) + "|"]
    base = _base(cells)
    al = select(base, model="alergia", symbolize="exact")
    lines.append("| ALERGIA (aalpy, MDP) | " + " | ".join([ms(avg(al))] * len(hfs)) + " |")
    row = [ms(avg(select(base, model="spectral", rank_factor=rf, symbolize="exact"))) for rf in hfs]
    lines.append("| Sp-Learn (scikit-splearn), rank factor | " + " | ".join(row) + " |")
    rp = select(base, model="rpni", symbolize="exact")
    lines.append("| RPNI (aalpy, true labels; reference) | " + " | ".join([ms(avg(rp))] * len(hfs)) + " |")
    for bb in spec["backbones"]:
        row = [ms(avg(select(base, model=f"latmos-{bb}", hidden_factor=hf))) for hf in hfs]
        lines.append(f"| LATMOS ({bb}), hidden factor{_subset(base, bb, tasks)} | " + " | ".join(row) + " |")
    secs = [c["train_seconds"] for c in base if c["model"].startswith("latmos")]
    if secs:
        lines += ["", f"LATMOS train seconds per cell: median {np.median(secs):.1f}, max {np.max(secs):.1f} "
                  f"(CPU, {len(secs)} cells)."]
    ov = [c["test_overlap_raw"] for c in base if c.get("test_overlap_raw") is not None and c["model"] == "alergia"]
    if ov:
        lines.append(f"Sampled test walks already in training (removed from the test set): "
                     f"{100 * np.mean(ov):.1f} % on average; the test sets have 0 % overlap.")
    return "\n".join(lines) + "\n"


def table1_per_task(cells: Cells, spec: dict[str, Any]) -> str:
    """Table I broken down by task."""
    hfs, rfs, tasks = spec["hidden_factors"], spec["rank_factors"], spec["tasks"]
    base = _base(cells)
    lines = ["Table I per task (sequence-level accuracy, mean ± std over seeds).", "",
             "| model | factor | " + " | ".join(tasks) + " |", "|---|---" + "|---" * len(tasks) + "|"]

    def accs(**kw: Any) -> list[str]:
        return [mean_std([c["accuracy"] for c in select(base, task=t, **kw)]) for t in tasks]

    for bb in spec["backbones"]:
        for hf in hfs:
            lines.append(f"| LATMOS ({bb}) | {hf:g} | " + " | ".join(accs(model=f"latmos-{bb}", hidden_factor=hf)) + " |")
    for rf in rfs:
        lines.append(f"| Sp-Learn | {rf:g} | " + " | ".join(accs(model="spectral", rank_factor=rf, symbolize="exact")) + " |")
    for m in ("alergia", "rpni"):
        lines.append(f"| {m.upper()} | – | " + " | ".join(accs(model=m, symbolize="exact")) + " |")
    return "\n".join(lines) + "\n"


_T2_BASELINES = [("ALERGIA", dict(model="alergia", symbolize="exact")),
                 ("ALERGIA, thresholded obs", dict(model="alergia", symbolize="threshold")),
                 ("Sp-Learn", dict(model="spectral", symbolize="exact")),
                 ("Sp-Learn, thresholded obs", dict(model="spectral", symbolize="threshold")),
                 ("RPNI (true labels)", dict(model="rpni", symbolize="exact")),
                 ("RPNI (true labels), thresholded obs", dict(model="rpni", symbolize="threshold"))]
# rows read off the same LATMOS cells: their extracted DFA, with guards, and the guard-distilled network
_T2_DERIVED = ((" → extracted DFA", lambda c: (c.get("extraction") or {}).get("agreement")),
               (" → extracted DFA, Boolean guards", lambda c: ((c.get("extraction") or {}).get("guards") or {}).get("agreement")),
               (", guard-distilled network", lambda c: (c.get("distilled") or {}).get("accuracy")))


def table2(cells: Cells, spec: dict[str, Any]) -> str:
    """Table II: noisy / novel variants, paper protocol, with the extracted and distilled rows."""
    variants, hf2, rf2 = spec["table2_variants"], spec["table2_hidden_factor"], spec["table2_rank_factor"]
    lines = [f"Table II — noisy / novel, paper protocol: sequence-level accuracy, mean over tasks, "
             f"mean ± std over seeds (LATMOS hidden factor {hf2:g}, Sp-Learn rank factor {rf2:g}).", "",
             "| model | " + " | ".join(variants) + " |", "|---" * (len(variants) + 1) + "|"]
    paper = select(cells, protocol="paper")
    for label, sel in _T2_BASELINES:
        sel = {**sel, "rank_factor": rf2} if sel["model"] == "spectral" else sel
        vals = [mean_std(avg_over_tasks(select(paper, variant=v, **sel))) for v in variants]
        if any(v != "–" for v in vals):
            lines.append(f"| {label} | " + " | ".join(vals) + " |")
    for bb in spec["backbones"]:
        vals = [mean_std(avg_over_tasks(select(paper, variant=v, model=f"latmos-{bb}", hidden_factor=hf2)))
                for v in variants]
        notes = [_subset(select(paper, variant=v), bb, spec["tasks"]) for v in variants]
        note = next((n for n in notes if n), "")
        lines.append(f"| LATMOS ({bb}){note} | " + " | ".join(vals) + " |")
        for label, pick in _T2_DERIVED:
            vals = [mean_std(avg_over_tasks([{"seed": c["seed"], "accuracy": pick(c)}
                                             for c in select(paper, variant=v, model=f"latmos-{bb}", hidden_factor=hf2)
                                             if pick(c) is not None])) for v in variants]
            if any(v != "–" for v in vals):
                lines.append(f"| LATMOS ({bb}){label} | " + " | ".join(vals) + " |")
    if any("→ extracted DFA" in line for line in lines):
        lines += ["", "Extracted rows: the DFA read from the trained model on its training sequences "
                  "(`extract_best`); with Boolean guards, every (state, valuation) pair that training never "
                  "took is re-decided by a decision tree over the valuations seen in that state "
                  "(`generalise_guards`) instead of by the model."]
    if any("guard-distilled" in line for line in lines):
        lines += ["", "Guard-distilled rows: the same network after a second training stage, on its training "
                  "sequences plus walks on that guarded DFA through pairs training never took (none of them a test "
                  "sequence), labelled by that DFA (`distil_guards`); scored like the cell."]
    if any("thresholded obs" in line for line in lines):
        lines += ["", "Thresholded rows: the baselines given a hand-made denoiser (bit = obs > 0.5); "
                  "the plain rows match symbols exactly, as the paper's baselines do."]
    return "\n".join(lines) + "\n"


def _next_rows(pos: Cells, bb: str, ptasks: list[str]) -> list[str]:
    """The ``next`` learner's rows of the positive-only table: the decision, and the model's P alone."""
    nxt = select(pos, model=f"latmos-{bb}-next")
    steps = sorted({c["train_max_len"] for c in nxt if "train_max_len" in c})
    walks = f" (walks ≤ {'/'.join(map(str, steps))} steps)" if steps else ""
    sup = sorted({(c["train_config"].get("support_weight", 0.0), c["train_config"].get("support_power", 1.0))
                  for c in nxt if "train_config" in c})
    walks += (", support term weight " + "/".join(f"{w:g}" + (f" (confidence ^ {k:g})" if k != 1 else "")
                                                 for w, k in sup)) if any(w for w, _ in sup) else ""
    vals = [mean_std([c["accuracy"] for c in select(nxt, task=t)]) for t in ptasks]
    rule = (", prefixes of training walks live"
            if nxt and all(POSITIVE_WALK_PREFIXES_LIVE in c.get("decision", "") for c in nxt) else "")
    lines = [f"| LATMOS ({bb}), next-valuation head on the positives alone, prefix-closed decision, "
             f"P updated with the training walks through the prefix{rule}{walks} | " + " | ".join(vals) + " |"]
    alone = [mean_std([c["model_only"]["accuracy"] for c in select(nxt, task=t) if "model_only" in c]) for t in ptasks]
    if any(v != "–" for v in alone):
        lines.append(f"| LATMOS ({bb}), the same model's P alone{walks} | " + " | ".join(alone) + " |")
    return lines


def table_positive(cells: Cells, spec: dict[str, Any]) -> str:
    """The positive-only protocol (test labels = liveness): both LATMOS learners and the baselines."""
    ptasks, rf2 = spec["positive_tasks"], spec["table2_rank_factor"]
    pos_all = select(cells, protocol="positive")
    # rows on the data of the ``accept`` learner; the ``next`` learner's data (longer walks) apart
    pos = [c for c in pos_all if c.get("objective", "accept") == "accept" or c["model"].startswith("latmos")]
    # the upper reference again on the ``next`` cells' data, tabled next to the other RPNI row
    ref_next = [select(pos_all, task=t, symbolize="exact", model="rpni", objective="next") for t in ptasks]
    lines = ["Positive-only protocol — test labels = liveness; sequence-level accuracy (mean ± std over seeds).", "",
             "| model | " + " | ".join(ptasks) + " |", "|---" * (len(ptasks) + 1) + "|"]
    for bb in spec["positive_backbones"]:
        vals = [mean_std([c["accuracy"] for c in select(pos, model=f"latmos-{bb}", task=t)]) for t in ptasks]
        lines.append(f"| LATMOS ({bb}), positives + synthesized negatives, prefix-closed decision | "
                     + " | ".join(vals) + " |")
        if "next" in spec.get("positive_objectives", ()):
            lines += _next_rows(pos, bb, ptasks)
    for label, sel in [("RPNI, true liveness labels, full random tails (upper reference)", dict(model="rpni")),
                       ("RPNI on LATMOS's training set (synthesized labels), prefix-closed decision",
                        dict(model="rpni-synthesized")),
                       ("ALERGIA (MC on positives; live = non-zero probability)", dict(model="alergia")),
                       (f"Sp-Learn rank factor {rf2:g}", dict(model="spectral"))]:
        got = [select(pos, task=t, symbolize="exact", **sel) for t in ptasks]
        if not any(got):
            continue  # a baseline the preset does not run (the paper preset has no rpni-synthesized)
        lines.append(f"| {label} | " + " | ".join(mean_std([c["accuracy"] for c in g]) for g in got) + " |")
        if sel["model"] == "rpni" and any(ref_next):
            lines.append("| RPNI, true liveness labels, on the `next` cells' data (their walks and test draw) | "
                         + " | ".join(mean_std([c["accuracy"] for c in g]) for g in ref_next) + " |")
    noise = [c.get("train_label_noise") for c in pos
             if c.get("train_label_noise") is not None and c.get("objective", "accept") == "accept"]
    if noise:
        lines += ["", f"Share of synthesized 0-labels that are in fact live prefixes: {100 * np.mean(noise):.0f} % "
                  "on average (the label noise positive-only training has to live with)."]
    return "\n".join(lines) + "\n"


def table_extraction(cells: Cells, spec: dict[str, Any] | None = None) -> str:
    """Every extraction cell: agreement of the extracted DFA with the ground truth, state counts."""
    ex = [c for c in cells if "extraction" in c]
    lines = ["Automaton extraction from trained LATMOS models (agreement with the ground-truth labels on the "
             "held-out test sequences).", "",
             "| task | protocol | model | seed | agreement (seq) | agreement (step) | extracted states | true states | equivalent |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in sorted(ex, key=lambda c: (c["protocol"], c["variant"] != "base", c["variant"], c["task"], c["model"],
                                        c["seed"])):
        e = c["extraction"]
        proto = c["protocol"] if c["variant"] == "base" else f"{c['protocol']}, {c['variant']}"
        lines.append(f"| {c['task']} | {proto} | {c['model']} | {c['seed']} | {e['agreement']:.3f} | "
                     f"{e['step_agreement']:.3f} | {e['n_states']} | {e['n_states_true']} | {e['equivalent']} |")
    return "\n".join(lines) + "\n"


def plot_accuracy_vs_hidden(cells: Cells, spec: dict[str, Any], path: Path) -> None:
    """Base tasks, paper protocol: accuracy against the hidden (LATMOS) / rank (Sp-Learn) factor."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    base = _base(cells)
    fig, ax = plt.subplots(figsize=(5, 3.4))
    hfs = spec["hidden_factors"]
    for bb in spec["backbones"]:
        means, stds = [], []
        for hf in hfs:
            v = avg_over_tasks(select(base, model=f"latmos-{bb}", hidden_factor=hf))
            means.append(np.mean(v) if v else np.nan)
            stds.append(np.std(v) if v else 0.0)
        ax.errorbar(hfs, means, yerr=stds, marker="o", capsize=3, label=f"LATMOS ({bb})")
    sp = [np.mean(avg_over_tasks(select(base, model="spectral", rank_factor=rf, symbolize="exact")) or [np.nan])
          for rf in hfs]
    ax.plot(hfs, sp, "k--", marker="s", label="Sp-Learn (rank factor)")
    ax.set_xscale("log")
    ax.set_xticks(hfs)
    ax.set_xticklabels([f"{h:g}" for h in hfs])
    ax.set_xlabel("hidden / rank factor")
    ax.set_ylabel("sequence-level accuracy")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("Base tasks, paper protocol")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


TABLES = {"table1": table1, "table1_per_task": table1_per_task, "table2": table2, "table_positive": table_positive,
          "table_extraction": table_extraction}


def write_tables(cells: Cells, spec: dict[str, Any], out: Path) -> dict[str, str]:
    """Write the Markdown tables (``<name>.md``) and ``accuracy_vs_hidden.png`` into ``out``; return
    the tables' Markdown by name."""
    out = Path(out)
    tables = {name: fn(cells, spec) for name, fn in TABLES.items()}
    for k, v in tables.items():
        atomic_write_text(out / f"{k}.md", v)
    plot_accuracy_vs_hidden(cells, spec, out / "accuracy_vs_hidden.png")
    return tables
