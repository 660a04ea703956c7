"""How does the ``novel`` variant's difficulty depend on how many transitions it holds out?

The benchmark's ``novel`` holds out a seeded 25 % of the reachable (state, valuation) transitions
(``novel_frac``). This script runs the Table II novel cell (LATMOS attention, hidden factor 12, with
extraction) at other shares and reports, per share: the model, its extracted DFA, the extracted
DFA with Boolean guards, and the oracle-state ceiling (the true states, unseen transitions guessed
by the unlimited guard tree, as ``experiments/automata/novel_ceiling.py``). Sequence-level accuracy,
mean over the three tasks, then mean ± std over seeds. Cells are cached as JSON under ``--out``/cells.

    python experiments/automata/novel_fraction.py [--fracs 0.1 0.25] [--seeds 3] [--out runs/novel_fraction]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from pipeline.automata.benchmark import cached, cell_data, resolve_task, run_cell
from pipeline.automata.extract import agreement, generalise_guards

TASKS = ("ltl0", "ltl1", "ltl2")


def cell(task: str, seed: int, frac: float, out: Path) -> dict:
    def run() -> dict:
        dfa = resolve_task(task)
        bd = cell_data(dfa, "novel", "paper", seed, {"novel_frac": frac})  # one data set for the cell and the ceiling
        r = run_cell(dfa, "novel", "attention", 12, seed, extract=True, splits=bd)
        ceiling = agreement(generalise_guards(dfa, bd.train.symbols, "tree"), bd.test.labels,
                            bd.test.symbols)["agreement"]
        return {"task": task, "seed": seed, "novel_frac": frac, "model": r["accuracy"],
                "extracted": r["extraction"]["agreement"], "guards": r["extraction"]["guards"]["agreement"],
                "oracle_ceiling": ceiling, "heldout_transitions": r["heldout_transitions"],
                "train_seconds": r["train_seconds"]}

    return cached(out, f"{task}_s{seed}_frac{frac:g}", run)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--fracs", type=float, nargs="+", default=[0.1, 0.25])
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--out", default="runs/novel_fraction")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cols = ("model", "extracted", "guards", "oracle_ceiling")
    print("| held-out share | held-out transitions (mean) | LATMOS attention | extracted DFA | + Boolean guards | oracle-state ceiling |")
    print("|---|---|---|---|---|---|")
    for frac in args.fracs:
        cells = [cell(t, s, frac, out) for s in range(args.seeds) for t in TASKS]
        per_seed = {k: [np.mean([c[k] for c in cells if c["seed"] == s]) for s in range(args.seeds)] for k in cols}
        held = np.mean([c["heldout_transitions"] for c in cells])
        print(f"| {frac:g} | {held:.1f} | " + " | ".join(f"{np.mean(per_seed[k]):.3f} ± {np.std(per_seed[k]):.3f}" for k in cols) + " |")


if __name__ == "__main__":
    main()
