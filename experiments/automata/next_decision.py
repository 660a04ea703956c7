"""Positive protocol, learner ``next``: its decision on tuning cells, with and without the walk-prefix rule.

The experiment behind ``POSITIVE_WALK_PREFIXES_LIVE`` (docs/automata_tuning.md). Each cell is a benchmark cell (:func:`run_cell`, GRU, hidden factor 4,
``objective="next"``, the preset's data and training), trained once with its model saved under
``--models``; the decisions are then scored on the cell's test set from the saved model. None of
them changes training, so every row scores the same model:

* ``model``: the model's P alone (a cell's ``model_only``);
* ``model+walk``: the model's P, and a prefix of an accepted training walk is live (no counts);
* ``post40``: P updated with the training walks through the prefix (``next_posterior``,
  ``NEXT_PRIOR_STRENGTH``; the decision before the walk-prefix rule);
* ``post40+walk``: the same, and a prefix of an accepted training walk is live (the benchmark's
  decision since 2026-12-17, third session; a cell's ``accuracy``);
* ``test<a>+walk``: instead of the posterior, a valuation no training walk took after prefix u is
  dead when, were the model's P right, the n(u) walks would all have missed it with probability
  below a; otherwise the model's P stands. An alternative to the posterior's shrinkage, not adopted.

The tuning cells are never benchmark tasks (the same 11 as ``experiments/automata/next_support.py``). Formulas
need the ``mona`` binary. It appends one JSON line per cell to ``--out`` and prints the means.

    python experiments/automata/next_decision.py --models /tmp/next_decision --out rows.jsonl
    python experiments/automata/next_decision.py --preset-out runs/automata --out rows.jsonl  # a preset's cells

``experiments/automata/next_decision.jsonl`` holds the run of 2026-12-17 (third session; support weight 1,
before the ``model+walk`` column). ``experiments/automata/next_decision_power.jsonl``: the same 11 cells
trained at support weight 10, confidence to the power 4, without ``support_in_val`` (the models of
``experiments/automata/next_support_power.jsonl``, linked into the ``--models`` layout, ``<task>_s<seed>/model``
with a ``cell.json``). ``experiments/automata/next_decision_paper.jsonl``: the 18 ``next``
cells of the paper preset as committed (2026-12-18, with ``support_in_val``), scored the same way
afterwards with ``--preset-out`` (the two folders their rerun was split into, ltl tasks then random
DFAs; each row's ``post40+walk`` is the cell's ``accuracy``) — a
report, not a choice: the decision was fixed on the tuning cells before;
``experiments/automata/next_decision_paper_w10.jsonl`` the same for the cells of the first rerun that day
(before ``support_in_val``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from next_support import CELLS, FORMULAS  # the same tuning cells (this script's folder is on sys.path)

from pipeline.automata import benchmark as B
from pipeline.automata.decision import next_posterior, prefix_closed, sequence_metrics
from pipeline.automata.dfa import DFA, load_task
from pipeline.automata.ltlf import formula_to_dfa
from pipeline.automata.train import predict_proba
from pipeline.core.io import atomic_write_json, read_json
from pipeline.core.model import TaskModel
from pipeline.core.negatives import continuation_counts

ALPHAS = (0.01, 0.02, 0.05, 0.1, 0.2)


def score(dfa: DFA, seed: int, model: TaskModel) -> dict[str, float]:
    """Sequence accuracy of each decision on the cell's own test set (same data as :func:`run_cell`)."""
    bd = B.cell_data(dfa, "base", "positive", seed, {}, "next")
    walks = B.positives(bd).symbols
    p = predict_proba(model, bd.test.obs, bd.test.mask)
    m = bd.test.mask
    line = B.decision_threshold("positive", "next", dfa.n_symbols)

    def acc(q: np.ndarray) -> float:
        return sequence_metrics(prefix_closed(q, m) > line, bd.test.labels, m)["accuracy"]

    decided, seen = B.next_decision_p(p, bd.test.symbols, walks)  # the cells' own decision
    n, _ = continuation_counts(bd.test.symbols, dfa.n_symbols, within=walks, values=bd.test.symbols)
    post = next_posterior(p, bd.test.symbols, walks, B.NEXT_PRIOR_STRENGTH)
    out = {"model": acc(p), "model+walk": acc(np.where(seen, 1.0, p)), "post40": acc(post), "post40+walk": acc(decided)}
    miss = np.exp(n * np.log1p(-np.clip(p, 0.0, 1.0 - 1e-9)))  # P(all n(u) walks missed v | the model's P)
    for a in ALPHAS:
        out[f"test{a}+walk"] = acc(np.where(seen, 1.0, np.where((n > 0) & (miss < a), 0.0, p)))
    return out


def _tuning_rows(models: Path, cells: list[str]):
    """The tuning cells, trained into ``models/<task>_s<seed>`` unless there already."""
    for spec in cells:
        task, seed = spec.rsplit(":", 1)
        dfa = formula_to_dfa(FORMULAS[task], name=task) if task in FORMULAS else load_task(task)
        d = models / f"{task}_s{seed}"
        if not (d / "cell.json").is_file():
            t0 = time.time()
            cell = B.run_cell(dfa, "base", "gru", 4, int(seed), "positive", objective="next", out_dir=d)
            atomic_write_json(d / "cell.json", {**cell, "script_seconds": time.time() - t0})
        cell = read_json(d / "cell.json")
        got = score(dfa, int(seed), TaskModel.from_pretrained(d / "model").eval())
        yield {"task": task, "seed": int(seed), **{k: round(v, 4) for k, v in got.items()},
               "train_seconds": round(cell["train_seconds"], 1), "best_epoch": cell.get("best_epoch")}


def _preset_rows(outs: list[Path]):
    """The ``next`` cells of ``latmos automata --preset`` output folders, scored from the models the
    preset saved (``OUT/models/<cell file name>/model``); each cell's own ``accuracy`` must come out
    as ``post40+walk``, else the folder holds another decision's cells."""
    for out in outs:
        for f in sorted((out / "cells").glob("cell_*.json")):
            cell = read_json(f)
            if not cell.get("model", "").endswith("-next"):
                continue
            got = score(B.resolve_task(cell["task"]), cell["seed"],
                        TaskModel.from_pretrained(out / "models" / f.stem / "model").eval())
            if abs(got["post40+walk"] - cell["accuracy"]) > 1e-9:
                raise SystemExit(f"{f}: its accuracy {cell['accuracy']} is not this decision's {got['post40+walk']}")
            yield {"task": cell["task"], "seed": cell["seed"], **{k: round(v, 4) for k, v in got.items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", help="folder of the trained tuning cells (reused when there)")
    ap.add_argument("--preset-out", type=Path, action="append",
                    help="instead of the tuning cells: a --preset output folder whose next cells to score (repeatable)")
    ap.add_argument("--out", required=True, help="JSON-lines file to append to")
    ap.add_argument("cells", nargs="*", default=CELLS, help="TASK:SEED (a formula key or a task name); default: the 11")
    args = ap.parse_args()
    if (args.models is None) == (args.preset_out is None):
        ap.error("give --models (tuning cells) or --preset-out (a preset's cells)")
    rows = []
    for row in (_preset_rows(args.preset_out) if args.preset_out else _tuning_rows(Path(args.models), args.cells)):
        rows.append(row)
        print(json.dumps(row), flush=True)
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")
    keys = [k for k in rows[0] if k not in ("task", "seed", "train_seconds", "best_epoch")]
    print("mean of", len(rows), "cells:", json.dumps({k: round(float(np.mean([r[k] for r in rows])), 4) for k in keys}))


if __name__ == "__main__":
    main()
