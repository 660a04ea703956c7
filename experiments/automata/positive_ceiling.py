"""Where does positive-only LATMOS lose against RPNI on random DFAs? (positive protocol)

RPNI is trained on the *true* liveness labels of its sequences; LATMOS sees positives only and
labels its synthesized negatives itself. This script trains the same LATMOS cell (task, backbone,
hidden factor, seed; the positive protocol's test set and prefix-closed decision) on other training
labels, to separate what the labels cost from what the model and its budget cost:

* ``protocol``: the cell as the benchmark runs it (positives + synthesized negatives);
* ``clean``: the same, with every synthesized 0-label that is in truth live dropped (a perfect
  cleaner of the negatives — an oracle, not a method);
* ``true-same``: LATMOS's own training sequences (positives + synthesized negatives) with the true
  liveness label of every prefix (a perfect relabeller: the live "negatives" become positives);
* ``true``: RPNI's own training set (positives + the paper's full random tails, test copies
  dropped: ``reference_sequences``) with the true liveness label of every prefix — LATMOS
  supervised exactly as RPNI is;
* ``states``: no model at all — the true DFA states, and a prefix is live iff every
  (state, valuation) step it takes is taken by some positive trace: how much of the answer the
  positives hold.

    python experiments/automata/positive_ceiling.py --task random-10-2-s100 --labels protocol true-same true \\
        --epochs 80 --hidden-factor 4 [--seed 0] [--weight-decay 0] [--max-seconds inf]
"""

from __future__ import annotations

import argparse
import json
import math
from dataclasses import replace

import numpy as np

from pipeline.automata.benchmark import (
    POSITIVE_THRESHOLD,
    POSITIVE_TRAIN,
    cell_data,
    reference_sequences,
    resolve_task,
    run_cell,
)
from pipeline.automata.data import BenchmarkData, Split
from pipeline.automata.decision import sequence_metrics

LABELS = ("protocol", "clean", "true-same", "true", "states")


def relabelled(bd: BenchmarkData, how: str, seed: int) -> BenchmarkData:
    """``bd`` with the training split of ``how`` (see the module docstring)."""
    dfa = bd.dfa
    if how == "protocol":
        return bd
    if how == "clean":
        tr = bd.train
        wrong = ((tr.labels < 0.5) & tr.mask & (dfa.prefix_labels(tr.symbols, "live") > 0)).any(1)
        keep = ~wrong
        return replace(bd, train=Split(tr.symbols[keep], tr.labels[keep], tr.obs[keep]))
    if how == "true-same":
        live = (dfa.prefix_labels(bd.train.symbols, "live") > 0) & bd.train.mask
        return replace(bd, train=Split(bd.train.symbols, live.astype(np.float32), bd.train.obs))
    if how == "true":
        full, _ = reference_sequences(bd, seed)  # RPNI's sequences, test copies dropped
        live = (dfa.prefix_labels(full.symbols, "live") > 0) & full.mask
        return replace(bd, train=Split(full.symbols, live.astype(np.float32), full.obs))
    raise ValueError(f"unknown labels {how!r}; choose {', '.join(LABELS)}")


def states_ceiling(bd: BenchmarkData) -> float:
    dfa = bd.dfa
    seen = dfa.taken(bd.train.symbols[: bd.info["n_train_positive"]])
    ts = bd.test.symbols
    tm = ts >= 0
    ok = seen[dfa.run(ts)[:, :-1], np.maximum(ts, 0)] | ~tm
    return sequence_metrics(np.cumprod(ok, axis=1).astype(bool), bd.test.labels, tm)["accuracy"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="random-10-2-s100")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--backbone", default="gru")
    ap.add_argument("--hidden-factor", type=float, default=4)
    ap.add_argument("--labels", nargs="+", default=list(LABELS), choices=LABELS)
    ap.add_argument("--epochs", type=int, default=POSITIVE_TRAIN["epochs"])
    ap.add_argument("--weight-decay", type=float, default=POSITIVE_TRAIN["weight_decay"])
    ap.add_argument("--max-seconds", type=float, default=math.inf)
    ap.add_argument("--train-max-len", type=int,
                    help="longest training walk (default: the protocol's, 3 x 12; the results of "
                         "before 2026-12-14 used 12)")
    args = ap.parse_args()
    dfa = resolve_task(args.task)
    bd = cell_data(dfa, "base", "positive", args.seed,
                    {} if args.train_max_len is None else {"train_max_len": args.train_max_len})
    train = {"epochs": args.epochs, "weight_decay": args.weight_decay, "max_seconds": args.max_seconds}
    for how in args.labels:
        if how == "states":
            row = {"labels": how, "accuracy": states_ceiling(bd)}
        else:
            r = run_cell(dfa, "base", args.backbone, args.hidden_factor, args.seed, protocol="positive",
                         train=train, splits=relabelled(bd, how, args.seed))
            row = {"labels": how, **{k: r[k] for k in ("accuracy", "step_accuracy", "stopped", "train_seconds",
                                                       "n_train")}, "epochs_run": r["epochs"]}
        cap = None if math.isinf(args.max_seconds) else args.max_seconds  # JSON has no Infinity
        print(json.dumps({"task": args.task, "seed": args.seed, "backbone": args.backbone,
                          "train_max_len": bd.info["train_max_len"], "threshold": POSITIVE_THRESHOLD,
                          "hidden_factor": args.hidden_factor, **train, "max_seconds": cap, **row}), flush=True)


if __name__ == "__main__":
    main()
