"""Positive protocol: relabel the synthesized negatives by the model's own state signatures, retrain.

An experiment (positive-only on random DFAs), not yet part of the benchmark. Trained on
its own sequences with the *true* liveness labels, the benchmark's GRU cell comes within 0.02 of
RPNI on the random DFAs (``experiments/automata/positive_ceiling.py --labels true-same``); what it lacks is a
right label for each synthesized negative ``u·a`` (a real prefix ``u``, then a valuation ``a`` that
no positive takes after ``u``), most of which are in truth live. This script gets those labels from
positives and the model alone, with no ground truth:

1. Train the cell as the benchmark does (:func:`run_cell`: positives + synthesized negatives).
2. Signature of every distinct positive prefix ``u`` up to ``--max-depth`` steps: the model's
   prefix-closed verdicts on ``u·s`` for every suffix ``s`` of 1..``--suffix-len`` valuations.
3. A negative ``u·a`` is relabelled live when more than ``--min-votes`` of the ``--k`` positive
   prefixes nearest to ``u`` (Hamming distance of the signatures, leaving out the suffixes that
   start with ``a``, where the model's verdict on ``u·a`` itself shows) are followed by ``a`` in
   some positive walk (ties in distance go to the prefix met first in the walks). Leaving those suffixes out is what makes it work: the model memorises the
   exact negatives, so ``u``'s verdicts on ``a…`` are the very mistake to correct. Two prefixes
   in the same DFA state share their live transitions, and the positives take every live
   (state, valuation) step (the ceiling script's ``states`` row is 1.000).
4. Retrain the same cell (same seed) on the relabelled set and score it on the cell's test set with
   the prefix-closed decision at several thresholds: with mostly right labels the decision moves
   back towards 0.5.

It prints one JSON object per cell: how many negatives (copies, not distinct sequences) were
considered and relabelled, how many of each are in truth live (read from the DFA, for the report
only), and the test accuracy at each threshold before and after.

    python experiments/automata/positive_relabel.py --task random-10-2-s100 --seed 0 [--min-votes 0.1]
"""

from __future__ import annotations

import argparse
import itertools
import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.automata.benchmark import POSITIVE_THRESHOLD, cell_data, resolve_task, run_cell
from pipeline.automata.data import Split
from pipeline.automata.decision import prefix_closed, sequence_metrics
from pipeline.automata.extract import batch_accept
from pipeline.automata.train import predict_proba
from pipeline.core.model import TaskModel

THRESHOLDS = (0.02, 0.05, 0.1, 0.2, 0.5)


def _key(u: np.ndarray) -> bytes:
    return np.asarray(u, dtype=np.int16).tobytes()


def relabel(model, bd, k: int, max_depth: int, suffix_len: int, min_votes: float,
            threshold: float = POSITIVE_THRESHOLD) -> tuple[np.ndarray, dict]:
    """Step 2-3 of the module docstring: the relabelled training labels and what was done."""
    dfa, tr = bd.dfa, bd.train
    n_pos, n_sym = bd.info["n_train_positive"], dfa.n_symbols
    # the voters: distinct positive prefixes up to max_depth; ``seen`` one step deeper, so that what
    # follows a voter of max_depth steps is known too
    seen: set[bytes] = set()
    prefixes: dict[bytes, np.ndarray] = {b"": np.zeros(0, dtype=np.int64)}
    for w in tr.symbols[:n_pos]:
        w = w[w >= 0]
        for t in range(1, min(len(w), max_depth + 1) + 1):
            seen.add(_key(w[:t]))
            if t <= max_depth:
                prefixes.setdefault(_key(w[:t]), w[:t])
    keys = list(prefixes)
    index = {kk: i for i, kk in enumerate(keys)}
    taken = np.array([[_key(np.append(prefixes[kk], a)) in seen for a in range(n_sym)] for kk in keys])
    suffixes = [np.array(s) for n in range(1, suffix_len + 1) for s in itertools.product(range(n_sym), repeat=n)]
    first = np.array([s[0] for s in suffixes])
    seqs = [np.concatenate([prefixes[kk], s]) for kk in keys for s in suffixes]
    sig = batch_accept(model, dfa.symbol_vectors(), seqs, threshold, closed=True).reshape(len(keys), len(suffixes))
    labels = tr.labels.copy()
    lengths = tr.mask.sum(1)
    live = dfa.prefix_labels(tr.symbols, "live") > 0  # the truth, for the report only
    votes_of: dict[bytes, float] = {}
    n_rel = n_true = n_cand = n_cand_live = 0
    for j in range(n_pos, len(tr)):
        n = int(lengths[j])
        if n > max_depth:
            continue
        s = tr.symbols[j, :n]
        u, a = s[:-1], int(s[-1])
        kk = _key(s)
        if kk not in votes_of:
            i = index[_key(u)]
            cols = first != a
            d = (sig[:, cols] != sig[i, cols][None]).sum(1)
            d[i] = np.iinfo(d.dtype).max
            votes_of[kk] = float(taken[np.argsort(d, kind="stable")[:k], a].mean())
        is_live = bool(live[j, n - 1])
        n_cand += 1
        n_cand_live += is_live
        if votes_of[kk] > min_votes:
            labels[j, n - 1] = 1.0
            n_rel += 1
            n_true += is_live
    return labels, {"negatives_considered": n_cand, "considered_truly_live": n_cand_live,
                    "relabelled": n_rel, "relabelled_truly_live": n_true,
                    "n_prefixes": len(keys), "n_suffixes": len(suffixes)}


def _train(bd, args, out: Path) -> tuple[TaskModel, dict, dict[str, float]]:
    """The benchmark's own cell (:func:`run_cell`) on ``bd``; its model and its test accuracy at each
    of ``THRESHOLDS`` (the cell itself reports the protocol's one)."""
    cell = run_cell(bd.dfa, "base", "gru", args.hidden_factor, args.seed, protocol="positive", splits=bd, out_dir=out)
    model = TaskModel.from_pretrained(out / "model")
    pc = prefix_closed(predict_proba(model, bd.test.obs, bd.test.mask), bd.test.mask)
    return model, cell, {str(t): sequence_metrics(pc > t, bd.test.labels, bd.test.mask)["accuracy"] for t in THRESHOLDS}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--task", default="random-10-2-s100")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--hidden-factor", type=float, default=4)
    ap.add_argument("--k", type=int, default=10, help="nearest positive prefixes that vote")
    ap.add_argument("--min-votes", type=float, default=0.1, help="relabel when the share of votes exceeds this")
    ap.add_argument("--max-depth", type=int, default=12, help="negatives up to this length are relabelled")
    ap.add_argument("--suffix-len", type=int, default=3, help="signature suffixes: every word of 1..this length")
    args = ap.parse_args()
    dfa = resolve_task(args.task)
    bd = cell_data(dfa, "base", "positive", args.seed, {})
    with tempfile.TemporaryDirectory() as tmp:
        model, cell0, before = _train(bd, args, Path(tmp) / "protocol")
        t0 = time.perf_counter()
        labels, info = relabel(model, bd, args.k, args.max_depth, args.suffix_len, args.min_votes)
        info["relabel_seconds"] = time.perf_counter() - t0
        relabelled = replace(bd, train=Split(bd.train.symbols, labels, bd.train.obs))
        _, cell1, after = _train(relabelled, args, Path(tmp) / "relabelled")
    print(json.dumps({"task": args.task, "seed": args.seed, "backbone": "gru", "hidden_factor": args.hidden_factor,
                      "k": args.k, "min_votes": args.min_votes, "max_depth": args.max_depth,
                      "suffix_len": args.suffix_len, **info,
                      "train_seconds": [cell0["train_seconds"], cell1["train_seconds"]],
                      "accuracy_before": before, "accuracy_after": after}), flush=True)


if __name__ == "__main__":
    main()
