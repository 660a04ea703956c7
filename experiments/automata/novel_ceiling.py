"""How much of the ``novel`` variant can any learner get right? (Table II "novel")

The novel variant holds out (state, valuation) transitions that training never shows; a learner
must guess where an unseen valuation goes from the valuations it did see on that state. This
script gives a learner the *true* DFA states and lets only the guess of the unseen transitions be
made by a guard learner over the valuation bits (``pipeline.automata.extract.generalise_guards``: a decision tree,
a nearly hard-margin logistic regression or the Hamming nearest neighbour), then scores it exactly as a benchmark cell is scored (sequence-level accuracy on the
cell's novel test set). It is an estimate of the ceiling of guard generalisation, not a model.

    python experiments/automata/novel_ceiling.py [--seeds 3] [--tasks ltl0 ltl1 ltl2]
"""

from __future__ import annotations

import argparse

import numpy as np

from pipeline.automata.benchmark import cell_data, resolve_task
from pipeline.automata.extract import agreement, generalise_guards


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", nargs="+", default=["ltl0", "ltl1", "ltl2"])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    print("| task | tree guards (generalise_guards) | linear guards | Hamming 1-NN |")
    print("|---|---|---|---|")
    means = {"tree": [], "linear": [], "nn": []}
    for task in args.tasks:
        dfa = resolve_task(None, task) if task.endswith(".json") else resolve_task(task)
        acc = {"tree": [], "linear": [], "nn": []}
        for seed in range(args.seeds):
            bd = cell_data(dfa, "novel", "paper", seed, {})
            for k in acc:
                guessed = generalise_guards(dfa, bd.train.symbols, k)
                acc[k].append(agreement(guessed, bd.test.labels, bd.test.symbols)["agreement"])
        for k in means:
            means[k].append(float(np.mean(acc[k])))
        cells = [f"{np.mean(acc[k]):.3f} ± {np.std(acc[k]):.3f}" for k in ("tree", "linear", "nn")]
        print(f"| {task} | " + " | ".join(cells) + " |")
    print(f"| mean | {np.mean(means['tree']):.3f} | {np.mean(means['linear']):.3f} | {np.mean(means['nn']):.3f} |")


if __name__ == "__main__":
    main()
