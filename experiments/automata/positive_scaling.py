"""Positive-only protocol on random DFAs: does the gap to RPNI close with more positives?

The benchmark trains on 1000 accepted walks (the paper's count). This script trains the same cell
(GRU, hidden factor 4, seed 0, the protocol's 20 epochs and weight decay) on more accepted walks
and reports sequence-level accuracy on the cell's test set (liveness labels), with the share of
synthesized 0-labels that are in fact live and the fewest epochs any of the row's runs got. The
wall-clock cap is raised to 900 s (``max_seconds``), which kept the larger sizes from being cut
short with 12-step walks (``--train-max-len 12``, the published numbers); with the protocol's
default 36-step walks 1000 walks already train for 5-9 minutes, so the larger sizes will hit it (the
table's "epochs (fewest)" column shows it; the plateau rule still applies). Each size draws its own test set after its training walks (test
sequences that occur in training are removed). Seed 0 only. Cells are cached as JSON under ``--out``/cells.

    python experiments/automata/positive_scaling.py [--sizes 1000 3000 10000] [--out runs/positive_scaling]
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.automata.benchmark import POSITIVE_THRESHOLD, cached, cell_data_kw, run_cell

TASKS = ("random-10-2-s0", "random-10-2-s1", "random-10-2-s2")
KEYS = ("task", "n_train_positive", "n_train", "accuracy", "step_accuracy", "epochs", "stopped", "train_seconds",
        "train_label_noise")


def cell(task: str, n: int, out: Path, train_max_len: int | None = None) -> dict:
    data = cell_data_kw("positive", {"n_train": n, "train_max_len": train_max_len})

    def run() -> dict:
        r = run_cell(task, "base", "gru", 4, 0, protocol="positive", data=data, train={"max_seconds": 900})
        return {k: r[k] for k in KEYS}

    # the walk length and the decision threshold are part of the key: cells cached before either
    # existed (12-step walks, threshold 0.2) are not reused
    return cached(out, f"{task}_n{n}_len{data['train_max_len']}_t{POSITIVE_THRESHOLD}", run)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 3000, 10000])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS))
    ap.add_argument("--out", default="runs/positive_scaling")
    ap.add_argument("--train-max-len", type=int,
                    help="longest training walk (default: the protocol's, 3 x 12; the results of "
                         "before 2026-12-14 used 12)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    print("| accepted walks | " + " | ".join(args.tasks) + " | live share of 0-labels | epochs (fewest) | train seconds |")
    print("|---|" + "---|" * (len(args.tasks) + 3))
    for n in args.sizes:
        cs = [cell(t, n, out, args.train_max_len) for t in args.tasks]
        noise = sum(c["train_label_noise"] for c in cs) / len(cs)
        secs = max(c["train_seconds"] for c in cs)
        epochs = min(c["epochs"] for c in cs)
        print(f"| {n} | " + " | ".join(f"{c['accuracy']:.3f}" for c in cs) + f" | {noise:.2f} | {epochs} | ≤ {secs:.0f} |")


if __name__ == "__main__":
    main()
