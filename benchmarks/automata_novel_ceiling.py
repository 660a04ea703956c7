"""How much of the ``novel`` variant can any learner get right? (issue 4, Table II "novel")

The novel variant holds out (state, valuation) transitions that training never shows; a learner
must guess where an unseen valuation goes from the valuations it did see on that state. This
script gives a learner the *true* DFA states and lets only the guess of the unseen transitions be
made by a guard learner over the valuation bits (``generalise_guards`` below: a decision tree,
a nearly hard-margin logistic regression or the Hamming nearest neighbour), then scores it exactly as a benchmark cell is scored (sequence-level accuracy on the
cell's novel test set). It is an estimate of the ceiling of guard generalisation, not a model.

    python benchmarks/automata_novel_ceiling.py [--seeds 3] [--tasks ltl0 ltl1 ltl2]
"""

from __future__ import annotations

import argparse

import numpy as np

from pipeline.automata.benchmark import _cell_data, resolve_task
from pipeline.automata.dfa import DFA, valuation_bits
from pipeline.automata.extract import agreement


def generalise_guards(dfa: DFA, symbols: np.ndarray, how: str = "tree") -> DFA:
    """Re-decide the transitions that ``symbols`` (the training sequences) never take, by a
    per-state guard over the valuation bits.

    A DFA from a temporal formula has guards that are Boolean formulas over the atoms, so a
    valuation never seen in a state should go where a small guard consistent with the seen ones
    sends it. Per state: if every seen valuation goes to one state, every unseen one does too;
    otherwise ``how`` decides: ``tree`` (CART grown until pure: a Boolean formula over the atoms),
    ``linear`` (nearly hard-margin multinomial logistic regression) or ``nn`` (the Hamming-nearest
    seen valuation, first on ties). States that no training sequence leaves keep their transitions.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.tree import DecisionTreeClassifier

    if how not in ("tree", "linear", "nn"):
        raise ValueError(f"unknown guard learner {how!r}; choose tree, linear or nn")

    bits = valuation_bits(dfa.n_atoms).astype(np.float64)
    mask = symbols >= 0
    states = dfa.run(symbols)[:, :-1]
    seen = np.zeros(dfa.delta.shape, dtype=bool)
    seen[states[mask], symbols[mask]] = True
    delta = dfa.delta.copy()
    for q in np.flatnonzero(seen.any(1) & ~seen.all(1)):
        vs, unseen = np.flatnonzero(seen[q]), np.flatnonzero(~seen[q])
        targets = dfa.delta[q, vs]
        if len(np.unique(targets)) == 1:
            delta[q, unseen] = targets[0]
        elif how == "tree":
            delta[q, unseen] = DecisionTreeClassifier(random_state=0).fit(bits[vs], targets).predict(bits[unseen])
        elif how == "linear":
            delta[q, unseen] = LogisticRegression(C=100.0, max_iter=3000).fit(bits[vs], targets).predict(bits[unseen])
        else:
            dist = (bits[unseen][:, None, :] != bits[vs][None, :, :]).sum(-1)
            delta[q, unseen] = targets[dist.argmin(1)]
    return DFA(list(dfa.atoms), delta, dfa.initial, dfa.accepting.copy(), dfa.name, dfa.formula)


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
            bd = _cell_data(dfa, "novel", "paper", seed, {})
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
