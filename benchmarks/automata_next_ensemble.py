"""Positive protocol, learner ``next``: an ensemble of K next-valuation models on one cell.

An experiment (issue 4, positive-only on random DFAs), not part of the benchmark. One ``next`` model
varies a lot with its held-out split and initialisation (random-10-2-s100 seed 0: 0.905 in the library
against 0.964 in the tuning script). This script trains K of them on the cell's accepted walks with
the benchmark's own settings (``NEXT_TRAIN``, ``NEXT_DROPOUT``; model k has seed ``seed + 1000 k``, so
model 0 is the benchmark cell's own model) and scores, after each added model, the single model, the
arithmetic and the geometric mean of their P(valuation | prefix), at several ratios (the benchmark's
decision is ratio 0.32: the running minimum of |Σ| × P > 0.32).

It prints one JSON object per cell: ``k<j>_<single|mean|geo>_<ratio>`` = sequence accuracy.

    python benchmarks/automata_next_ensemble.py --task random-10-2-s100 --seed 0 [--k 3]
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from pipeline.automata import benchmark as B
from pipeline.automata import train as T

RATIOS = (0.16, 0.24, 0.32, 0.4)


def run(task: str, seed: int, k: int) -> dict:
    dfa = B.resolve_task(task)
    bd = B._cell_data(dfa, "base", "positive", seed, {})
    pos = B._positives(bd)
    ps: list[np.ndarray] = []
    out: dict = {"task": task, "seed": seed, "K": k}
    t0 = time.perf_counter()
    for j in range(k):
        s = seed + 1000 * j
        mcfg = T.model_config(dfa.n_atoms, dfa.n_states, "gru", 4, pos.symbols.shape[1], B.NEXT_DROPOUT,
                            next_vocab=dfa.symbol_vectors())
        model = T.build_model(mcfg, s)
        T.train_model(model, pos.obs, pos.mask, None, replace(T.TrainConfig(seed=s), **B.NEXT_TRAIN))
        ps.append(T.predict_proba(model, bd.test.obs, bd.test.mask))
        geo = np.exp(np.mean(np.log(np.maximum(ps, 1e-9)), 0))
        for r in RATIOS:
            for name, p in (("single", ps[-1]), ("mean", np.mean(ps, 0)), ("geo", geo)):
                pred = T.prefix_closed(p, bd.test.mask) > r / dfa.n_symbols
                out[f"k{j + 1}_{name}_{r}"] = round(T.sequence_metrics(pred, bd.test.labels, bd.test.mask)["accuracy"], 3)
    out["seconds"] = round(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k", type=int, default=3, help="models in the ensemble")
    args = ap.parse_args()
    print(json.dumps(run(args.task, args.seed, args.k)))


if __name__ == "__main__":
    main()
