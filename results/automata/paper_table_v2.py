"""The paper's table at protocol v2's settings: its three formulas (``ltl0``-``ltl2``), paper protocol,
seeds 0-2, every cell with the spec protocol v2 gives it (nothing chosen here). Base: the GRU,
attention (the paper's backbone) and the SSM; noisy-0.1, novel (the valuation split) and novel-edge
(the paper's whole-edge split): the GRU and attention. The baselines run on every cell's data.

The three formulas are in no suite: they are reported separately, as the issue asks. They are not
held-out data (the pre-protocol numbers were tuned on them, results/automata/pre_protocol.md), so
this table is the paper's comparison under v2's frozen settings, not a generalisation result.

    python results/automata/paper_table_v2.py [OUT] [--jobs N]

Cells are cached by their spec hash under ``OUT/cells`` (default ``runs/automata-paper-v2``); the
record goes to ``paper_table_v2.json`` next to this file, and the tables are printed as Markdown.
"""

from __future__ import annotations

import argparse
import statistics
from pathlib import Path

from backbones_v2 import PROTOCOL, protocol_cells

from pipeline.automata.protocol import load_protocol, protocol_digest
from pipeline.automata.tables import avg_over_tasks, mean_std, select
from pipeline.core.io import atomic_write_json

TASKS = ["ltl0", "ltl1", "ltl2"]
VARIANTS = ["base", "noisy-0.1", "novel", "novel-edge"]
#: the backbones each variant runs: every one on base, the recommended one and the paper's on the rest
BACKBONES = {"base": ["gru", "attention", "ssm"], "noisy-0.1": ["gru", "attention"], "novel": ["gru", "attention"],
             "novel-edge": ["gru", "attention"]}
MODELS = [("GRU", "latmos-gru"), ("attention", "latmos-attention"), ("SSM", "latmos-ssm"), ("ALERGIA", "alergia"),
          ("Sp-Learn", "spectral"), ("RPNI (true labels)", "rpni")]


def _symbolize(variant: str) -> str:
    """The baselines' observations reported: thresholded on noisy variants (on exact noisy
    observations every baseline rejects every prefix), exact otherwise."""
    return "threshold" if variant.startswith("noisy") else "exact"


def study(out: str | Path = "runs/automata-paper-v2", jobs: int = 1, progress: bool = True) -> dict:
    """Run (or read back) the table's cells into ``out`` and return its record (written next to this
    file when no cell is missing)."""
    p = load_protocol(PROTOCOL)
    res = protocol_cells(p, TASKS, {v: {bb: list(TASKS) for bb in BACKBONES[v]} for v in VARIANTS}, out, jobs=jobs,
                         progress=progress)
    cells = sorted(select(res["cells"], protocol="paper"), key=lambda c: c["seed"])  # each list in seed order

    def of(v: str, m: str, **sel) -> list[dict]:
        """Model ``m``'s cells on variant ``v`` (a baseline's on the observations reported for ``v``)."""
        return [c for c in select(cells, variant=v, model=m, **sel)
                if m.startswith("latmos-") or c.get("symbolize", "exact") == _symbolize(v)]

    table = {v: {t: {m: [c["accuracy"] for c in of(v, m, task=t)] for _, m in MODELS} for t in TASKS}
             for v in VARIANTS}
    # the mean over the formulas per seed (only where a model has every formula), as the paper's tables average
    means = {v: {m: avg_over_tasks(of(v, m)) for _, m in MODELS
                 if all(len(table[v][t][m]) == len(p.seeds) for t in TASKS)} for v in VARIANTS}
    train_s = {v: {m: [c["train_seconds"] for c in select(cells, model=m, variant=v)] for _, m in MODELS[:3]}
               for v in VARIANTS}
    record = {"protocol": PROTOCOL, "protocol_digest": protocol_digest(p), "tasks": TASKS, "variants": VARIANTS,
              "backbones": BACKBONES, "seeds": p.seeds, "missing_cells": res["missing_cells"],
              "baseline_observations": {v: _symbolize(v) for v in VARIANTS}, "accuracy": table,
              "mean_over_formulas": means, "train_seconds": train_s,
              "cells": [{k: c.get(k) for k in ("task", "variant", "model", "seed", "symbolize", "accuracy",
                                               "accuracy_unseen_prefix", "train_seconds")} for c in cells]}
    if not res["missing_cells"]:
        atomic_write_json(Path(__file__).with_name("paper_table_v2.json"), record)
    return record


def markdown(record: dict) -> str:
    """One table per variant: a row per formula and their mean (mean ± std over seeds)."""
    lines = [f"Protocol {record['protocol']} (digest {record['protocol_digest'][:12]}) settings, the paper's formulas, "
             f"seeds {', '.join(map(str, record['seeds']))}; missing cells: {record['missing_cells']}.", ""]
    for v in record["variants"]:
        acc = record["accuracy"][v]
        models = [(label, m) for label, m in MODELS if any(acc[t][m] for t in record["tasks"])]
        lines += [f"**{v}** (baselines on {record['baseline_observations'][v]} observations)", "",
                  "| formula | " + " | ".join(label for label, _ in models) + " |", "|---|" + "---|" * len(models)]
        for t in record["tasks"]:
            lines.append(f"| {t} | " + " | ".join(mean_std(acc[t][m]) for _, m in models) + " |")
        means = record["mean_over_formulas"][v]
        lines += ["| mean | " + " | ".join(mean_std(means.get(m, [])) for _, m in models) + " |", ""]
    for v, by_model in record["train_seconds"].items():
        lines.append(f"Training seconds per {v} cell (one torch thread; median / max): " + "; ".join(
            f"{m.removeprefix('latmos-')} {statistics.median(t):.1f} / {max(t):.1f}" for m, t in by_model.items() if t))
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default="runs/automata-paper-v2")
    ap.add_argument("--jobs", type=int, default=1, help="cells side by side (one torch thread each)")
    args = ap.parse_args()
    print(markdown(study(args.out, jobs=args.jobs)))
