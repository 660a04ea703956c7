"""Guard distillation on the novel tuning formulas (Table II "novel").

The record behind ``benchmark.DISTIL_WALKS``: each cell (attention, hidden factor 12, paper
protocol, novel) trains LATMOS, extracts its DFA with Boolean guards and then trains the network
further on that automaton (``run_cell(distil=True)``, :func:`pipeline.automata.benchmark.distil_guards`).
It runs on the three LTLf formulas the novel settings were tuned on — never the benchmark tasks —
and prints one JSON line per cell: the model's accuracy, the extracted DFA's, the guarded DFA's
and the distilled network's (all sequence-level, on the cell's novel test set).

    python experiments/automata/novel_distil.py --seeds 0 1 > novel_distil.jsonl

``--oracle`` trains nothing: per cell, the guards (depth ≤ 2 and unlimited) on the *true* DFA's
states instead of the extracted ones — the oracle-state ceiling of
``experiments/automata/novel_ceiling.py`` on these formulas, which says whether a miss is the guards'
or the extracted states'.
"""

from __future__ import annotations

import argparse
import json

from pipeline.automata.benchmark import GUARD_MAX_DEPTH, cell_data, run_cell
from pipeline.automata.extract import agreement, generalise_guards
from pipeline.automata.ltlf import formula_to_dfa

#: the novel tuning formulas (docs/automata.md, "Data and protocols")
TUNING_FORMULAS = {"tune0": "G(p0 -> X(p1 | p2)) & F p2", "tune1": "(p0 U (p1 & X p2)) | G !p1",
                   "tune2": "G(p0 xor p1) | F(p0 & X p1)"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--formulas", nargs="+", default=list(TUNING_FORMULAS), choices=list(TUNING_FORMULAS))
    ap.add_argument("--oracle", action="store_true", help="the guards on the true states only (no training)")
    args = ap.parse_args()
    for seed in args.seeds:
        for name in args.formulas:
            dfa = formula_to_dfa(TUNING_FORMULAS[name], name=name)
            if args.oracle:
                bd = cell_data(dfa, "novel", "paper", seed, {})
                acc = {f"oracle_guards_depth{d or '_unlimited'}": agreement(
                    generalise_guards(dfa, bd.train.symbols, "tree", max_depth=d), bd.test.labels, bd.test.symbols)["agreement"]
                    for d in (GUARD_MAX_DEPTH, None)}
                print(json.dumps({"formula": name, "seed": seed, "n_states": dfa.n_states,
                                  "heldout_transitions": bd.info["heldout_transitions"], **acc}), flush=True)
                continue
            r = run_cell(dfa, "novel", "attention", 12, seed, distil=True)
            e, d = r["extraction"], r["distilled"]
            print(json.dumps({"formula": name, "seed": seed, "model": r["accuracy"], "extracted": e["agreement"],
                              "guards": e["guards"]["agreement"], "distilled": d["accuracy"],
                              "n_walks": d["n_walks"], "epochs": r["epochs"], "distil_epochs": d["epochs"],
                              "train_seconds": round(r["train_seconds"], 1),
                              "distil_seconds": round(d["train_seconds"], 1)}), flush=True)


if __name__ == "__main__":
    main()
