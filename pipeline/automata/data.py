"""Benchmark data: random walks on a DFA, the base / noisy / novel variants and the two protocols.

Sequences are int arrays ``[N, T]`` of symbols (valuation indices, ``-1`` = padding); the
observations the models see are the valuation vectors ``[N, T, n_atoms]`` (plus Gaussian noise on
the training side of the noisy variants). Every non-empty prefix carries a label:

* ``paper`` protocol: the DFA state after the prefix is accepting (the paper's labels).
* ``positive`` protocol (the LATMOS claim): training sees only accepted traces, every prefix
  labelled 1, plus negatives made by :func:`synthesize_negatives` (keep a real prefix, replace the
  rest by symbols drawn uniformly from the alphabet, label those steps 0). What such a model can
  learn is whether a prefix can still be completed to an accepted trace, so the test labels are the
  *liveness* of the DFA state; the test set is held-out walks plus uniformly random sequences,
  none of which appear in training.

Variants: ``base``; ``noisy-<var>`` (training observations + N(0, var), test exact); ``novel``
(a seeded set of (state, valuation) transitions never occurs in training and every test sequence
takes at least one of them; each held-out valuation belongs to a state-to-state edge that keeps
other valuations in training, so the test asks the model to generalise an edge's guard);
``novel-edge`` (the paper's split: one whole state-to-state edge, every valuation on it, never
occurs in training and every test sequence takes it, so what lies behind it may never have been
seen at all).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from pipeline.automata.dfa import DFA
from pipeline.core.errors import LatmosConfigError

__all__ = ["Split", "BenchmarkData", "not_in", "parse_variant", "random_walks", "random_sequences", "novel_holdout",
           "novel_edge_holdout", "synthesize_negatives", "make_dataset", "sequence_keys", "walks_off_seen", "observations",
           "prefix_of_any"]

PROTOCOLS = ("paper", "positive")


@dataclass
class Split:
    """One data split. ``labels``/``mask``: ``[N, T]``; ``obs``: ``[N, T, n_atoms]`` float32."""

    symbols: np.ndarray
    labels: np.ndarray
    obs: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.symbols >= 0

    @property
    def lengths(self) -> np.ndarray:
        return self.mask.sum(1)

    def __len__(self) -> int:
        return int(self.symbols.shape[0])


@dataclass
class BenchmarkData:
    """Train and test splits of one cell plus what was done to make them (``info``)."""

    dfa: DFA
    variant: str
    protocol: str
    train: Split
    test: Split
    info: dict[str, Any] = field(default_factory=dict)


def parse_variant(variant: str) -> tuple[str, float]:
    """``base`` → (base, 0); ``noisy-0.1`` → (noisy, 0.1); ``novel`` → (novel, 0); ``novel-edge`` →
    (novel-edge, 0)."""
    if variant in ("base", "novel", "novel-edge"):
        return variant, 0.0
    if variant.startswith("noisy-"):
        try:
            var = float(variant[6:])
        except ValueError:
            var = -1.0
        if var > 0:
            return "noisy", var
    raise LatmosConfigError(f"variant {variant!r}: choose base, novel, novel-edge or noisy-<variance> (e.g. noisy-0.1)")


def _walk_table(dfa: DFA, allowed: np.ndarray | None) -> np.ndarray:
    """``[S, V]`` probabilities: successor state uniform, then a valuation uniform on that edge's guard."""
    ok = np.ones(dfa.delta.shape, dtype=bool) if allowed is None else allowed
    p = np.zeros(dfa.delta.shape)
    for s in range(dfa.n_states):
        targets = dfa.delta[s][ok[s]]
        if len(targets) == 0:
            continue
        succ, counts = np.unique(targets, return_counts=True)
        per = dict(zip(succ.tolist(), (1.0 / (len(succ) * counts)).tolist()))
        for v in np.flatnonzero(ok[s]):
            p[s, v] = per[int(dfa.delta[s, v])]
    return p


def random_walks(dfa: DFA, n: int, max_len: int, rng: np.random.Generator, min_len: int = 1,
                 allowed: np.ndarray | None = None) -> np.ndarray:
    """``n`` random walks from the initial state, lengths uniform in ``[min_len, max_len]``.

    Each step picks a successor state uniformly, then a valuation uniformly among those leading
    there (the paper's generator); ``allowed [S, V]`` bool restricts the transitions. A walk stops
    early in a state without allowed transitions. Returns symbols ``[n, max_len]``, ``-1`` padded.
    """
    table = _walk_table(dfa, allowed)
    totals = table.sum(1)
    cum = np.cumsum(table, axis=1) / np.where(totals > 0, totals, 1)[:, None]
    lengths = rng.integers(min_len, max_len + 1, size=n)
    out = -np.ones((n, max_len), dtype=np.int64)
    state = np.full(n, dfa.initial)
    alive = np.ones(n, dtype=bool)
    for t in range(max_len):
        alive &= (t < lengths) & (totals[state] > 0)
        u = rng.random(n)
        v = np.minimum((cum[state] < u[:, None]).sum(1), dfa.n_symbols - 1)
        out[:, t] = np.where(alive, v, -1)
        state = np.where(alive, dfa.delta[state, v], state)
    return out


def random_sequences(n_symbols: int, n: int, max_len: int, rng: np.random.Generator, min_len: int = 1) -> np.ndarray:
    """``n`` sequences of uniformly random symbols, lengths uniform in ``[min_len, max_len]``."""
    lengths = rng.integers(min_len, max_len + 1, size=n)
    seq = rng.integers(0, n_symbols, size=(n, max_len))
    return np.where(np.arange(max_len)[None, :] < lengths[:, None], seq, -1)


def sequence_keys(symbols: np.ndarray) -> list[bytes]:
    """Hashable identity of every row: its symbols up to the trailing ``-1`` padding, so equal keys
    mean equal sequences whatever the arrays' padded widths (training walks may be longer than test
    sequences, ``train_max_len``)."""
    arr = np.ascontiguousarray(np.asarray(symbols, dtype=np.int16))
    lengths = (arr >= 0).sum(1)
    return [row[:n].tobytes() for row, n in zip(arr, lengths)]


def prefix_of_any(train_symbols: np.ndarray, test_symbols: np.ndarray) -> np.ndarray:
    """``[n_test]`` bool: the test sequence is a prefix of (or equal to) some training sequence, so
    every step label it is scored on was a training label (test sets are deduplicated against
    whole training sequences only)."""
    seen: set[bytes] = set()
    arr = np.ascontiguousarray(np.asarray(train_symbols, dtype=np.int16))
    for row, n in zip(arr, (arr >= 0).sum(1)):
        seen.update(row[:k].tobytes() for k in range(1, int(n) + 1))
    return np.fromiter((k in seen for k in sequence_keys(test_symbols)), dtype=bool, count=len(test_symbols))


def synthesize_negatives(seqs: np.ndarray, pool_size: int, rng: np.random.Generator, k: int = 1,
                         tail: str = "full", max_redraws: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """The main job's negative rule (:func:`pipeline.job.augment.plan_negatives`) on symbol sequences.

    For every sequence ``j``, every cut ``i`` in ``0..L_j-1`` and ``k`` samples: copy the real
    prefix ``seqs[j, :i]`` and replace step ``i`` by a symbol drawn uniformly from
    ``range(pool_size)``, redrawn while ``prefix + symbol`` is the prefix of any sequence of
    ``seqs`` (that would be a real execution, not a negative); a negative whose ``max_redraws + 1``
    draws all continue a real prefix is dropped (usually every symbol does). ``tail="full"``: steps after ``i`` are replaced by uniform
    symbols too, up to ``L_j`` (the paper's negatives); ``tail="first"``: the negative ends at
    step ``i``, the one step the rule vouches for (later replaced steps are as often live as not).

    Args:
        seqs: ``[N, T]`` int symbols, ``-1`` padded on the right.
        pool_size: alphabet size.
        rng: numpy Generator (the only randomness).
        k: negatives per (sequence, cut).
        tail: ``full`` or ``first``.
        max_redraws: rejection rounds of the first replaced symbol.

    Returns:
        ``(negatives [M, T] int, labels [M, T] float32)``: labels are 1 on the kept prefix, 0 on the
        replaced steps and on padding.
    """
    from pipeline.core.negatives import plan_negatives

    if tail not in ("full", "first"):
        raise LatmosConfigError(f"negative tail {tail!r}: choose full or first")
    seqs = np.asarray(seqs)
    n, t = seqs.shape
    valid_in = seqs >= 0
    lengths = valid_in.sum(1)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    flat = seqs[valid_in]  # row-major: each sequence's steps in order (right padding)
    plan = plan_negatives(flat, offsets, np.arange(pool_size), k,
                          lambda take_idx: rng.integers(0, pool_size, size=len(take_idx)), max_redraws)
    m = len(plan.take)
    neg_len = np.diff(plan.offsets)
    dense_choice = -np.ones((m, t), dtype=np.int64)
    steps = np.arange(t)[None, :]
    dense_choice[steps < neg_len[:, None]] = plan.choice
    keep = steps < plan.deviation[:, None]
    end = plan.deviation + 1 if tail == "first" else neg_len
    valid = steps < end[:, None]
    neg = np.where(keep, seqs[plan.take], np.where(valid, dense_choice, -1))
    labels = (keep & valid).astype(np.float32)
    if plan.keep is not None:
        neg, labels = neg[plan.keep], labels[plan.keep]
    return neg, labels


def novel_holdout(dfa: DFA, rng: np.random.Generator, frac: float = 0.25) -> np.ndarray:
    """``[S, V]`` bool: the transitions allowed in training for the ``novel`` variant.

    Up to ``frac`` of the reachable (state, valuation) pairs are held out, in random order, keeping
    only pairs whose edge ``s → δ(s, v)`` still has another allowed valuation and whose removal
    keeps every reachable state reachable through allowed transitions.
    """
    reach = dfa.reachable()
    allowed = np.ones(dfa.delta.shape, dtype=bool)
    cand = np.argwhere(reach[:, None] & allowed)
    order = rng.permutation(len(cand))
    budget = int(frac * len(cand))
    held = 0
    for i in order:
        if held >= budget:
            break
        s, v = (int(x) for x in cand[i])
        target = dfa.delta[s, v]
        if ((dfa.delta[s] == target) & allowed[s]).sum() < 2:
            continue
        allowed[s, v] = False
        if not (dfa.reachable(allowed) >= reach).all():
            allowed[s, v] = True
            continue
        held += 1
    return allowed


def novel_edge_holdout(dfa: DFA, rng: np.random.Generator) -> tuple[np.ndarray, tuple[int, int]]:
    """``([S, V] bool, (s, t))``: the transitions allowed in training for ``novel-edge`` — every
    valuation of one edge ``s → t`` held out (the paper's split removed the edge 3 → 1 of its
    novel automaton). The edge is drawn uniformly among those with ``s ≠ t``, ``s`` reachable, and
    another edge out of ``s`` kept, so training walks reach ``s`` and go on from it; what only the
    edge leads to is then never seen in training."""
    reach = dfa.reachable()
    edges = sorted({(s, int(t)) for s in np.flatnonzero(reach) for t in dfa.delta[s]
                    if int(t) != s and (dfa.delta[s] != t).any()})
    if not edges:
        raise LatmosConfigError(f"{dfa.name}: no edge can be held out for novel-edge (no reachable state has an edge "
                                "to another state and a second edge besides it)")
    s, t = edges[int(rng.integers(len(edges)))]
    allowed = np.ones(dfa.delta.shape, dtype=bool)
    allowed[s, dfa.delta[s] == t] = False
    return allowed, (int(s), int(t))


def observations(dfa: DFA, symbols: np.ndarray, noise_var: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    """The valuation vectors ``[N, T, n_atoms]`` of ``symbols`` (zeros on padding), plus N(0, ``noise_var``)
    noise drawn from ``rng`` when ``noise_var`` > 0."""
    bits = dfa.symbol_vectors()
    obs = bits[np.maximum(symbols, 0)]
    if noise_var > 0:
        if rng is None:
            raise ValueError("noisy observations need an rng")
        obs = obs + rng.normal(0.0, math.sqrt(noise_var), size=obs.shape).astype(np.float32)
    return (obs * (symbols >= 0)[..., None]).astype(np.float32)


def not_in(symbols: np.ndarray, exclude: set[bytes]) -> np.ndarray:
    """Bool per sequence: its :func:`sequence_keys` key is not in ``exclude``."""
    return np.array([k not in exclude for k in sequence_keys(symbols)], dtype=bool)


def _dedup(symbols: np.ndarray, exclude: set[bytes]) -> tuple[np.ndarray, int]:
    keep = not_in(symbols, exclude)
    return symbols[keep], int((~keep).sum())


def _uses_heldout(dfa: DFA, symbols: np.ndarray, allowed: np.ndarray) -> np.ndarray:
    states = dfa.run(symbols)[:, :-1]
    valid = symbols >= 0
    return (valid & ~allowed[states, np.maximum(symbols, 0)]).any(1)


def walks_off_seen(dfa: DFA, seen_symbols: np.ndarray, n: int, max_len: int, rng: np.random.Generator,
                   exclude: set[bytes] | None = None, tries: int = 50) -> np.ndarray:
    """Up to ``n`` random walks on ``dfa`` (:func:`random_walks`, lengths 1..``max_len``) that each take
    at least one (state, valuation) transition that the sequences ``seen_symbols`` never take — the
    pairs a model trained on ``seen_symbols`` had to guess — and whose :func:`sequence_keys` key is not
    in ``exclude`` (e.g. the test sequences). Fewer (possibly none) when such walks are rare or no such
    pair is reachable; ``[m, max_len]``, ``-1`` padded."""
    allowed = dfa.taken(seen_symbols)
    if (allowed | ~dfa.reachable()[:, None]).all():
        return -np.ones((0, max_len), dtype=np.int64)
    parts, got = [], 0
    for _ in range(tries):
        cand = random_walks(dfa, 4 * n + 16, max_len, rng)
        cand = cand[_uses_heldout(dfa, cand, allowed)]
        if exclude:
            cand = cand[not_in(cand, exclude)]
        cand = cand[:n - got]
        parts.append(cand)
        got += len(cand)
        if got >= n:
            break
    return np.concatenate(parts)


def make_dataset(dfa: DFA, variant: str = "base", protocol: str = "paper", n_train: int = 1000,
                 n_test: int = 1000, max_len: int = 12, seed: int = 0, novel_frac: float = 0.25,
                 random_test_frac: float = 0.5, neg_per_step: int = 1, neg_tail: str = "first",
                 train_max_len: int | None = None) -> BenchmarkData:
    """Build the train/test splits of one benchmark cell.

    Args:
        dfa: the task.
        variant: ``base``, ``noisy-<var>`` or ``novel``.
        protocol: ``paper`` (every prefix labelled accepting/not) or ``positive`` (accepted traces
            only + synthesized negatives; test labels = liveness).
        n_train: training walks (positive protocol: accepted traces) — the paper uses 1000.
        n_test: test sequences (after removing any that occur in training).
        max_len: longest walk (lengths uniform in 1..max_len; the paper's is |S|).
        train_max_len: longest *training* walk (positive protocol: accepted trace), if not
            ``max_len``; test sequences stay at most ``max_len`` long.
        seed: seeds everything (walks, noise, held-out transitions, negatives).
        novel_frac: share of transitions held out for ``novel``.
        random_test_frac: positive protocol: share of uniformly random test sequences.
        neg_per_step: positive protocol: negatives per (accepted trace, deviation step); 1 = the paper's.
        neg_tail: positive protocol: ``first`` (a negative ends at its first replaced step) or
            ``full`` (replaced to the end of the trace); see :func:`synthesize_negatives`.
    """
    kind, var = parse_variant(variant)
    if protocol not in PROTOCOLS:
        raise LatmosConfigError(f"protocol {protocol!r}: choose {' or '.join(PROTOCOLS)}")
    train_len = max_len if train_max_len is None else train_max_len
    if n_train < 1 or n_test < 1 or max_len < 1 or train_len < 1:
        raise LatmosConfigError("n_train, n_test, max_len and train_max_len must be positive")
    if not 0.0 < novel_frac < 1.0:
        raise LatmosConfigError(f"novel_frac {float(novel_frac):g}: the held-out share of transitions must be in (0, 1)")
    rng = np.random.default_rng(seed)
    allowed = novel_holdout(dfa, rng, novel_frac) if kind == "novel" else None
    info: dict[str, Any] = {"max_len": max_len, "train_max_len": train_len, "noise_var": var}
    if kind == "novel-edge":
        allowed, edge = novel_edge_holdout(dfa, rng)
        info["heldout_edge"] = list(edge)
        info["heldout_transitions"] = int((~allowed).sum())
        info["unseen_states"] = int((dfa.reachable() & ~dfa.reachable(allowed)).sum())
    elif allowed is not None:
        held = int((dfa.reachable()[:, None] & ~allowed).sum())
        if held == 0:
            n_pairs = int(dfa.reachable().sum()) * dfa.n_symbols
            raise LatmosConfigError(f"novel_frac {float(novel_frac):g} holds out no transition of {dfa.name} "
                                    f"({n_pairs} reachable (state, valuation) pairs); give a larger share")
        info["novel_frac"] = float(novel_frac)
        info["heldout_transitions"] = held

    if protocol == "paper":
        train_sym = random_walks(dfa, n_train, train_len, rng, allowed=allowed)
        train_lab = dfa.prefix_labels(train_sym, "accept").astype(np.float32)
        info["n_train_sequences"] = n_train
    else:
        live = dfa.live_states()
        ok = live[dfa.delta] if allowed is None else (allowed & live[dfa.delta])
        pos_parts, got, tries = [], 0, 0
        while got < n_train and tries < 50:
            walks = random_walks(dfa, 2 * n_train, train_len, rng, allowed=ok)
            ends = dfa.run(walks)[np.arange(len(walks)), (walks >= 0).sum(1)]
            walks = walks[dfa.accepting[ends] & ((walks >= 0).sum(1) > 0)]
            pos_parts.append(walks)
            got += len(walks)
            tries += 1
        pos = np.concatenate(pos_parts)[:n_train]
        if len(pos) < n_train:
            raise LatmosConfigError(f"{dfa.name}: could not sample {n_train} accepted walks of length <= {train_len}")
        neg, neg_lab = synthesize_negatives(pos, dfa.n_symbols, rng, neg_per_step, neg_tail)
        train_sym = np.concatenate([pos, neg])
        train_lab = np.concatenate([(pos >= 0).astype(np.float32), neg_lab])
        info["n_train_positive"] = int(len(pos))
        info["n_train_negative"] = int(len(neg))
        info["n_train_sequences"] = int(len(train_sym))
        info["train_label_noise"] = float(  # synthesized 0-labels that are in fact live prefixes
            ((dfa.prefix_labels(neg, "live") > 0) & (neg_lab == 0) & (neg >= 0)).sum() / max(1, ((neg_lab == 0) & (neg >= 0)).sum()))

    seen = set(sequence_keys(train_sym))
    test_parts, dup, raw, tries = [], 0, 0, 0
    need = n_test
    while need > 0 and tries < 50:
        m = 2 * need + 16
        if protocol == "paper":
            cand = random_walks(dfa, m, max_len, rng)
        else:
            n_rand = int(round(m * random_test_frac))
            cand = np.concatenate([random_walks(dfa, m - n_rand, max_len, rng),
                                   random_sequences(dfa.n_symbols, n_rand, max_len, rng)])
            cand = cand[rng.permutation(len(cand))]
        if allowed is not None:
            cand = cand[_uses_heldout(dfa, cand, allowed)]
        raw += len(cand)
        cand, d = _dedup(cand, seen)
        dup += d
        test_parts.append(cand[:need])
        need -= len(test_parts[-1])
        tries += 1
    test_sym = np.concatenate(test_parts) if test_parts else np.zeros((0, max_len), dtype=np.int64)
    if len(test_sym) == 0:
        why = (f"all {raw} sampled candidates also occur in training" if raw else
               "no sampled candidate takes a held-out transition")
        hint = "a larger max_len" + (" or novel_frac" if allowed is not None else "")
        raise LatmosConfigError(f"{dfa.name}: no test sequence is left ({why}; max_len {max_len}, "
                                f"{dfa.n_symbols} valuations); give {hint}")
    if len(test_sym) < n_test:
        info["test_shortfall"] = n_test - len(test_sym)
    info["test_overlap_raw"] = dup / max(1, raw)  # share of sampled test candidates already in training
    info["test_overlap"] = 0.0
    label_kind = "accept" if protocol == "paper" else "live"
    info["label_kind"] = label_kind
    test_lab = dfa.prefix_labels(test_sym, label_kind).astype(np.float32)
    train = Split(train_sym, train_lab, observations(dfa, train_sym, var, rng))
    test = Split(test_sym, test_lab, observations(dfa, test_sym, 0.0, rng))
    info["test_positive_rate"] = float(test_lab[test.mask].mean()) if test.mask.any() else 0.0
    return BenchmarkData(dfa, variant, protocol, train, test, info)
