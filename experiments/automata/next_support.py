"""Positive protocol, learner ``next``: the support term's weight, swept on tuning cells.

The experiment behind ``NEXT_TRAIN["support_weight"]`` (docs/automata_tuning.md). Each cell is a benchmark cell (:func:`run_cell`,
GRU, hidden factor 4, ``objective="next"``, the preset's data and training) with the support
term's settings given here: ``--weight``, ``--power`` (default 1) and ``--in-val`` (default off) —
so ``--weight 10`` alone is not the preset; the preset is ``--weight 10 --power 4 --in-val``. The
decision is the benchmark's (the posterior of ``NEXT_PRIOR_STRENGTH`` and, since 2026-12-17, the
walk-prefix rule), and ``model_only`` is the model's P alone.
The tuning cells are never benchmark tasks: LTLf formulas with a transient start state, written
after ltl0 showed that failure (A, C, D), another formula (T1), and random DFAs (seeds 100+).
Formulas need the ``mona`` binary.

It appends one JSON line per (weight, cell) to ``--out``:
``{"task", "seed", "lam", "power", "in_val", "acc", "model_only", "step", "secs", "epochs", "best"}``.

    python experiments/automata/next_support.py --weight 10 --power 4 --out rows.jsonl A:0 C:1 random-10-2-s100:0

``experiments/automata/next_support.jsonl`` holds the sweep of 2026-12-17 (power 1; weights 1, 3, 10 on the 11
cells; weight 0 on A seed 0 only — the other weight-0 numbers are the posterior's tuning, in the
notes; the decision had no walk-prefix rule yet). ``experiments/automata/next_support_power.jsonl`` holds the
run of 2026-12-18 that chose ``NEXT_TRAIN``'s weight 10 with the confidence to the power 4
(``support_power``), on the same 11 cells with the walk-prefix rule; its baseline, weight 1 and
power 1 with the same decision, is the ``post40+walk`` column of ``experiments/automata/next_decision.jsonl``;
it also has six more seeds of the transient-start formulas (A seeds 2-3, C seeds 2-3, D seeds 1-2),
run afterwards to look for a tuning cell that fails like ltl0 seed 2 (C seed 2 does).
``experiments/automata/next_support_inval.jsonl``: those 17 cells again with ``--in-val`` (``support_in_val``,
the preset since 2026-12-18, later). The rows of those two files were written by an earlier form of
this loop and have no ``step`` column.

    python experiments/automata/next_support.py --weight 10 --power 4 --in-val --out rows.jsonl C:2
"""

from __future__ import annotations

import argparse
import json
import time

from pipeline.automata.benchmark import run_cell
from pipeline.automata.dfa import load_task
from pipeline.automata.ltlf import formula_to_dfa

#: the tuning formulas (never reported tasks)
FORMULAS = {"A": "(p0 U p1) & G F p2", "C": "(p0 U (p1 | p2)) & G F p3", "D": "(p1 U p0) & F p2 & F p3",
            "T1": "(p0 U (p1 & X p2)) | G !p1"}
#: the 11 tuning cells of the posterior's strength and of the support weight
CELLS = ["A:0", "A:1", "C:0", "C:1", "D:0", "T1:0", "T1:1", "random-10-2-s100:0", "random-10-2-s100:1",
         "random-10-2-s101:0", "random-6-4-s100:0"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weight", type=float, required=True, help="support_weight of the cells")
    ap.add_argument("--power", type=float, default=1.0, help="support_power of the cells (default 1: the confidence as it is)")
    ap.add_argument("--in-val", action="store_true", help="support_in_val: the held-out loss includes the term")
    ap.add_argument("--out", required=True, help="JSON-lines file to append to")
    ap.add_argument("cells", nargs="*", default=CELLS, help="TASK:SEED (a formula key or a task name); default: the 11")
    args = ap.parse_args()
    for spec in args.cells:
        task, seed = spec.rsplit(":", 1)
        dfa = formula_to_dfa(FORMULAS[task], name=task) if task in FORMULAS else load_task(task)
        t0 = time.time()
        # run_cell sets support_min_p to the decision's line, NEXT_RATIO / number of valuations
        r = run_cell(dfa, "base", "gru", 4, int(seed), "positive", objective="next",
                     train={"support_weight": args.weight, "support_power": args.power, "support_in_val": args.in_val})
        row = {"task": task, "seed": int(seed), "lam": args.weight, "power": args.power, "in_val": args.in_val,
               "acc": r["accuracy"],
               "model_only": r["model_only"]["accuracy"], "step": r["step_accuracy"], "secs": round(time.time() - t0, 1),
               "epochs": r["epochs"], "best": r.get("best_epoch")}
        print(json.dumps(row), flush=True)
        with open(args.out, "a") as f:
            f.write(json.dumps(row) + "\n")


if __name__ == "__main__":
    main()
