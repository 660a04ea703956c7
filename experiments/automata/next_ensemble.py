"""Positive protocol, learner ``next``: an ensemble of K next-valuation models on one cell.

An experiment (positive-only on random DFAs), not part of the benchmark. One ``next`` model
varies a lot with its held-out split and initialisation (random-10-2-s100 seed 0: 0.905 in the library
against 0.964 in the tuning script). This script trains K of them on the cell's accepted walks as the
benchmark's own cell does (:func:`run_cell` with ``objective="next"`` on the cell's data; model k has
seed ``seed + 1000 k``, so model 0 is the benchmark cell's own model) and scores, after each added model, the single model, the
arithmetic and the geometric mean of their P(valuation | prefix), at several ratios (the benchmark's
decision is ratio 0.32: the running minimum of |Σ| × P > 0.32). It scores the models' P alone: the
cells' decision has since (2026-12-17) updated P with the training walks through the prefix
(``NEXT_PRIOR_STRENGTH``), so model 0's ``single`` numbers are a cell's ``model_only`` accuracy.

It prints one JSON object per cell: ``k<j>_<single|mean|geo>_<ratio>`` = sequence accuracy.

    python experiments/automata/next_ensemble.py --task random-10-2-s100 --seed 0 [--k 3] [--train-max-len 36]

``experiments/automata/next_ensemble.jsonl`` was written with the 36-step walks the ``next`` cells had then
(``--train-max-len 36``); by default the script now uses the cells' walks of today
(``NEXT_TRAIN_LEN_FACTOR``).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.automata import benchmark as B
from pipeline.automata.decision import prefix_closed, sequence_metrics
from pipeline.automata.train import predict_proba
from pipeline.core.model import TaskModel

RATIOS = (0.16, 0.24, 0.32, 0.4)


def run(task: str, seed: int, k: int, train_max_len: int | None = None) -> dict:
    dfa = B.resolve_task(task)
    bd = B.cell_data(dfa, "base", "positive", seed, {"train_max_len": train_max_len}, "next")
    ps: list[np.ndarray] = []
    out: dict = {"task": task, "seed": seed, "K": k, "train_max_len": bd.info["train_max_len"]}
    t0 = time.perf_counter()
    for j in range(k):
        with tempfile.TemporaryDirectory() as tmp:  # the cell writes its model; read it back
            B.run_cell(dfa, "base", "gru", 4, seed + 1000 * j, protocol="positive", splits=bd, out_dir=tmp,
                       objective="next")
            model = TaskModel.from_pretrained(Path(tmp) / "model")
        ps.append(predict_proba(model, bd.test.obs, bd.test.mask))
        geo = np.exp(np.mean(np.log(np.maximum(ps, 1e-9)), 0))
        for r in RATIOS:
            for name, p in (("single", ps[-1]), ("mean", np.mean(ps, 0)), ("geo", geo)):
                pred = prefix_closed(p, bd.test.mask) > r / dfa.n_symbols
                out[f"k{j + 1}_{name}_{r}"] = round(sequence_metrics(pred, bd.test.labels, bd.test.mask)["accuracy"], 3)
    out["seconds"] = round(time.perf_counter() - t0)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k", type=int, default=3, help="models in the ensemble")
    ap.add_argument("--train-max-len", type=int, default=None,
                    help="longest training walk (default: the next cells' own, NEXT_TRAIN_LEN_FACTOR x max_len)")
    args = ap.parse_args()
    print(json.dumps(run(args.task, args.seed, args.k, args.train_max_len)))


if __name__ == "__main__":
    main()
