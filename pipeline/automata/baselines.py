"""Symbolic baselines through the libraries made for them: ALERGIA and RPNI (aalpy), spectral (scikit-splearn).

All baselines see what LATMOS sees — the training observations and labels of a cell — and must map
observations to symbols first (:func:`symbolize`):

* ``exact`` (default, the paper's setting): a symbol is the exact observation vector. With noisy
  training observations every training step is a new symbol and no exact test valuation was ever
  seen, so every test prefix is unknown ("symbol-matching baselines break on noise"; the paper
  reports 0).
* ``threshold``: bit ``i`` is ``obs_i > 0.5`` — a hand-made denoiser the baselines would need, shown
  as an extra row.

An unseen symbol (or a missing transition) makes the rest of the sequence "reject".

Acceptance rules:

* ALERGIA, ``paper`` protocol: an MDP over inputs = symbols, outputs = the observed label, learned
  with ``run_Alergia(..., 'mdp')``; a test prefix follows the most probable successor under each
  input and is accepted if that state's output is ``acc``.
* ALERGIA, ``positive`` protocol: a Markov chain over the positive traces (``'mc'``); a prefix is
  predicted live iff it has non-zero probability (every step has a successor with that symbol).
* RPNI (``run_RPNI(..., 'dfa')``): trained on every training prefix with its *true* label (accepting
  for ``paper``; liveness for ``positive`` — the upper reference of the positive-only claim). On the
  ``positive`` protocol also ``rpni-synthesized``: the same algorithm given exactly what LATMOS
  trains on (positives + synthesized negatives with their synthesized labels) and LATMOS's
  prefix-closed decision — the like-for-like comparison of the two learners.
* Spectral (``splearn.Spectral``, rank = round(rank factor × number of states)): a weighted
  automaton fitted on the accepted (``paper``) or positive (``positive``) training prefixes; a prefix
  is accepted if its weight exceeds a threshold chosen per prefix length on *training* prefixes
  (paper: their true labels; positive: positives vs the synthesized negatives), never on test data.
"""

from __future__ import annotations

import contextlib
import io
import time
from typing import Any

import numpy as np

from pipeline.core.errors import LatmosConfigError

__all__ = ["symbolize", "run_alergia", "run_rpni", "run_spectral", "prefix_dataset", "MAX_VOCAB"]

#: above this many distinct training symbols a symbol-matching learner has nothing to generalise
#: from (noisy observations); its predictions are computed without fitting (all test symbols unseen).
MAX_VOCAB = 512


def symbolize(train_obs: np.ndarray, train_mask: np.ndarray, test_obs: np.ndarray, test_mask: np.ndarray,
              mode: str = "exact") -> tuple[np.ndarray, np.ndarray, int]:
    """Map observation vectors to integer symbols.

    Returns:
        ``(train_ids [N, T], test_ids [M, T], vocab)``: ``-1`` = padding; test observations never
        seen in training get id ``vocab`` (unknown).
    """
    if mode == "threshold":
        k = train_obs.shape[-1]
        w = 2 ** np.arange(k - 1, -1, -1)
        tr = ((train_obs > 0.5) * w).sum(-1)
        te = ((test_obs > 0.5) * w).sum(-1)
        vocab = 2**k
        return np.where(train_mask, tr, -1), np.where(test_mask, te, -1), vocab
    if mode != "exact":
        raise LatmosConfigError(f"symbolize mode {mode!r}: choose exact or threshold")
    rows = np.round(train_obs[train_mask].astype(np.float64), 6)
    uniq, inv = np.unique(rows, axis=0, return_inverse=True)
    tr = -np.ones(train_mask.shape, dtype=np.int64)
    tr[train_mask] = inv.ravel()
    lookup = {r.tobytes(): i for i, r in enumerate(uniq)}
    te_rows = np.round(test_obs[test_mask].astype(np.float64), 6)
    te = -np.ones(test_mask.shape, dtype=np.int64)
    te[test_mask] = [lookup.get(r.tobytes(), len(uniq)) for r in te_rows]
    return tr, te, len(uniq)


def _rows(ids: np.ndarray) -> list[tuple[int, ...]]:
    return [tuple(int(x) for x in r[r >= 0]) for r in ids]


def prefix_dataset(ids: np.ndarray, labels: np.ndarray) -> list[tuple[tuple[int, ...], bool]]:
    """Every non-empty prefix of every row with its label, de-duplicated (first label kept)."""
    seen: dict[tuple[int, ...], bool] = {}
    for r, lab in zip(ids, labels):
        n = int((r >= 0).sum())
        for t in range(1, n + 1):
            seen.setdefault(tuple(int(x) for x in r[:t]), bool(lab[t - 1] > 0.5))
    return list(seen.items())


def _quiet():
    return contextlib.redirect_stdout(io.StringIO())


def _predict_dfa_like(step, init, ids: np.ndarray) -> np.ndarray:
    """Run ``step(state, symbol) -> (state | None, accept: bool)`` over rows; ``None`` = reject from there on."""
    out = np.zeros(ids.shape, dtype=bool)
    for i, r in enumerate(ids):
        s = init
        for t, a in enumerate(r):
            if a < 0:
                break
            s, acc = step(s, int(a))
            if s is None:
                break
            out[i, t] = acc
    return out


def run_alergia(train_ids: np.ndarray, train_labels: np.ndarray, test_ids: np.ndarray, vocab: int,
                protocol: str, eps: float = 0.05) -> dict[str, Any]:
    """ALERGIA (aalpy); see the module docstring for the acceptance rules. Returns predictions + info."""
    from aalpy.learning_algs import run_Alergia

    t0 = time.perf_counter()
    if vocab > MAX_VOCAB:
        return {"pred": np.zeros(test_ids.shape, dtype=bool), "fit_seconds": 0.0, "n_states": None,
                "note": f"{vocab} distinct training symbols; no test symbol was seen in training"}
    if protocol == "paper":
        data = [["init"] + [(a, "acc" if lab > 0.5 else "rej") for a, lab in zip(r[r >= 0], y)]
                for r, y in zip(train_ids, train_labels)]
        data = [[d[0]] + [(int(a), o) for a, o in d[1:]] for d in data]
        with _quiet():
            model = run_Alergia(data, automaton_type="mdp", eps=eps)

        def step(s, a):
            succ = s.transitions.get(a)
            if not succ:
                return None, False
            nxt = max(succ, key=lambda sp: sp[1])[0]
            return nxt, nxt.output == "acc"
    else:
        pos = train_ids[(train_labels > 0.5).sum(1) == (train_ids >= 0).sum(1)]
        data = [["start"] + [int(a) for a in r[r >= 0]] for r in pos]
        with _quiet():
            model = run_Alergia(data, automaton_type="mc", eps=eps)

        def step(s, a):
            for nxt, p in s.transitions:
                if nxt.output == a and p > 0:
                    return nxt, True
            return None, False
    pred = _predict_dfa_like(step, model.initial_state, test_ids)
    return {"pred": pred, "fit_seconds": time.perf_counter() - t0, "n_states": len(model.states)}


def run_rpni(train_ids: np.ndarray, true_labels: np.ndarray, test_ids: np.ndarray, vocab: int) -> dict[str, Any]:
    """RPNI (aalpy GSM) on every training prefix with its true label."""
    from aalpy.learning_algs import run_RPNI

    t0 = time.perf_counter()
    if vocab > MAX_VOCAB:
        return {"pred": np.zeros(test_ids.shape, dtype=bool), "fit_seconds": 0.0, "n_states": None,
                "note": f"{vocab} distinct training symbols; no test symbol was seen in training"}
    data = [(list(k), v) for k, v in prefix_dataset(train_ids, true_labels)]
    with _quiet():
        model = run_RPNI(data, automaton_type="dfa", print_info=False)
    if model is None:
        raise LatmosConfigError("RPNI: the training labels are not deterministic")

    def step(s, a):
        nxt = s.transitions.get(a)
        return (None, False) if nxt is None else (nxt, bool(nxt.is_accepting))
    pred = _predict_dfa_like(step, model.initial_state, test_ids)
    return {"pred": pred, "fit_seconds": time.perf_counter() - t0, "n_states": len(model.states)}


def _splearn():
    import numpy as np_

    if not hasattr(np_, "float_"):
        np_.float_ = np_.float64  # scikit-splearn 1.2.1 compares dtypes against np.float_ (removed in NumPy 2)
    from splearn import Spectral
    from splearn.datasets.data_sample import SplearnArray

    return Spectral, SplearnArray


def _wa_scores(automaton, ids: np.ndarray) -> np.ndarray:
    """Weight of every prefix ``[N, T]`` under a splearn weighted automaton (unknown symbol → 0)."""
    init = np.asarray(automaton.initial, dtype=np.float64)
    fin = np.asarray(automaton.final, dtype=np.float64)
    mats = np.stack([np.asarray(m.todense() if hasattr(m, "todense") else m, dtype=np.float64)
                     for m in automaton.transitions])
    zero = np.zeros_like(mats[0])
    mats = np.concatenate([mats, zero[None]])  # index nbL = unknown
    n, t = ids.shape
    v = np.tile(init, (n, 1))
    out = np.zeros((n, t))
    for i in range(t):
        a = ids[:, i]
        a_idx = np.where((a >= 0) & (a < len(mats) - 1), a, len(mats) - 1)
        v = np.einsum("nr,nrs->ns", v, mats[a_idx])
        out[:, i] = np.where(a >= 0, v @ fin, 0.0)
    return out


def _best_threshold(scores: np.ndarray, labels: np.ndarray) -> float:
    s = scores.ravel()
    y = labels.ravel() > 0.5
    cand = np.unique(np.quantile(s, np.linspace(0, 1, 401)))
    cand = np.concatenate([cand, [cand[-1] + 1e-12]])
    acc = [((s > c) == y).mean() for c in cand]
    return float(cand[int(np.argmax(acc))])


def run_spectral(train_ids: np.ndarray, train_labels: np.ndarray, test_ids: np.ndarray, vocab: int,
                 rank: int, lrows: int = 5, lcolumns: int = 5) -> dict[str, Any]:
    """Spectral learning (scikit-splearn) + a threshold chosen on the training prefixes.

    The weighted automaton is fitted on the training prefixes labelled 1; the threshold maximises
    step accuracy on all training prefixes against ``train_labels``.
    """
    t0 = time.perf_counter()
    if vocab > MAX_VOCAB:
        return {"pred": np.zeros(test_ids.shape, dtype=bool), "fit_seconds": 0.0, "threshold": None,
                "note": f"{vocab} distinct training symbols; no test symbol was seen in training"}
    Spectral, SplearnArray = _splearn()
    words = [k for k, v in prefix_dataset(train_ids, train_labels) if v]
    # multiplicities matter for a weighted automaton: count every positive prefix occurrence
    counts: list[tuple[int, ...]] = []
    for r, y in zip(train_ids, train_labels):
        n = int((r >= 0).sum())
        counts.extend(tuple(int(x) for x in r[:t]) for t in range(1, n + 1) if y[t - 1] > 0.5)
    if not words:
        return {"pred": np.zeros(test_ids.shape, dtype=bool), "fit_seconds": 0.0, "threshold": None,
                "note": "no positive training prefix"}
    width = max(len(w) for w in counts)
    arr = -np.ones((len(counts), width))
    for i, w in enumerate(counts):
        arr[i, :len(w)] = w
    X = SplearnArray(arr, nbL=vocab, nbEx=len(counts))
    est = Spectral(rank=max(1, int(rank)), lrows=lrows, lcolumns=lcolumns, version="classic", partial=True,
                   sparse=True, smooth_method="none", mode_quiet=True)
    with _quiet():
        est.fit(X)
    if est.automaton is None:
        return {"pred": np.zeros(test_ids.shape, dtype=bool), "fit_seconds": time.perf_counter() - t0,
                "threshold": None, "note": "splearn computed no automaton"}
    # a word's weight shrinks with its length, so the threshold is chosen per prefix length
    # (on training prefixes; lengths unseen in training use the overall threshold)
    train_scores = _wa_scores(est.automaton, train_ids)
    mask = train_ids >= 0
    thr_all = _best_threshold(train_scores[mask], train_labels[mask])
    thr = np.full(test_ids.shape[1], thr_all)
    for t in range(min(train_ids.shape[1], test_ids.shape[1])):
        m = mask[:, t]
        if m.sum() >= 20:
            thr[t] = _best_threshold(train_scores[m, t], train_labels[m, t])
    pred = (_wa_scores(est.automaton, test_ids) > thr[None, :]) & (test_ids >= 0)
    return {"pred": pred, "fit_seconds": time.perf_counter() - t0, "threshold": thr_all, "rank": int(rank)}
