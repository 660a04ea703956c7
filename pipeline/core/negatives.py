"""Negative synthesis shared by the applications: rolling prefix hashes of step-id sequences and
the vectorised plan of "keep a real prefix, replace the rest".

A negative with deviation ``i`` keeps a sequence's first ``i`` symbols and replaces the rest; its
first replaced symbol must not continue any real prefix (otherwise it is a valid execution), which
:func:`plan_negatives` ensures by vectorised rejection on prefix hashes. The main job
(:mod:`pipeline.job.augment`) and the automata benchmark (:mod:`pipeline.automata.data`) build on it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import LatmosConfigError

__all__ = ["plan_negatives", "NegativePlan", "step_labels", "continuation_counts", "ragged_arange", "first_unseen_prefix",
           "edit_sequences"]

_P = np.uint64(1_000_003)  # rolling-hash multiplier for step-id prefixes


def ragged_arange(lengths: np.ndarray) -> np.ndarray:
    """``concatenate([arange(n) for n in lengths])`` without a loop."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.arange(total, dtype=np.int64) - starts


def step_labels(lengths: np.ndarray, deviation: np.ndarray) -> np.ndarray:
    """Flat per-step acceptance labels (1 before the deviation, 0 from it on) for a CSR set."""
    pos = ragged_arange(lengths)
    dev = np.repeat(np.where(deviation < 0, np.iinfo(np.int32).max, deviation), lengths)
    return (pos < dev).astype(np.int64)


def _hash_columns(dense: np.ndarray) -> np.ndarray:
    """``[n, L + 1]`` rolling hashes of the rows of ``dense`` (``[n, L]`` uint64 of step id + 1, 0 past
    a row's end): column j hashes the row's first j steps (past its end: no prefix of any row)."""
    h = np.zeros((dense.shape[0], dense.shape[1] + 1), dtype=np.uint64)
    with np.errstate(over="ignore"):
        for j in range(dense.shape[1]):  # loop over positions (≤ the longest row), vectorised over rows
            h[:, j + 1] = h[:, j] * _P + dense[:, j]
    return h


def _prefix_hashes(steps: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Rolling hashes of all step-id prefixes: ``out[offsets[t] + t + j]`` hashes ``steps[t][:j]``,
    j = 0..L_t (so each take has L_t + 1 entries)."""
    lengths = np.diff(offsets)
    n, max_len = len(lengths), int(lengths.max(initial=0))
    dense = np.zeros((n, max_len), dtype=np.uint64)
    mask = ragged_arange(lengths)
    take_of = np.repeat(np.arange(n), lengths)
    dense[take_of, mask] = steps.astype(np.uint64) + np.uint64(1)
    keep = np.arange(max_len + 1)[None, :] <= lengths[:, None]
    return _hash_columns(dense)[keep]


def _padded_prefix_hashes(symbols: np.ndarray) -> np.ndarray:
    """The same hashes for ``[n, T]`` ids padded with ``-1`` on the right: ``[n, T + 1]``, column j
    hashing a row's first j ids (j ≤ its length; columns past its end hash no prefix of any row)."""
    symbols = np.asarray(symbols)
    return _hash_columns(np.where(symbols >= 0, symbols.astype(np.int64) + 1, 0).astype(np.uint64))


def _hash_counter(hashes: np.ndarray):
    """``count(keys)``: how many times each of ``keys`` occurs in ``hashes`` (sorted once, looked up by
    binary search; any shapes)."""
    uniq, n = np.unique(hashes, return_counts=True)

    def count(keys: np.ndarray) -> np.ndarray:
        if not len(uniq):
            return np.zeros(np.shape(keys), dtype=np.int64)
        at = np.minimum(np.searchsorted(uniq, keys), len(uniq) - 1)
        return np.where(uniq[at] == keys, n[at], 0)

    return count


def _extend_hash(h: np.ndarray, step: np.ndarray) -> np.ndarray:
    """The hash of each prefix ``h`` extended by one ``step``."""
    with np.errstate(over="ignore"):
        return h * _P + step.astype(np.uint64) + np.uint64(1)


def continuation_counts(symbols: np.ndarray, n_values: int, within: np.ndarray | None = None,
                        values: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """How the rows of ``within`` continue each prefix of the rows of ``symbols``.

    Both are ``[rows, T]`` id arrays padded with ``-1`` on the right (``within`` defaults to
    ``symbols``; its width may differ). For row i and position j < its length, u = ``symbols[i, :j]``:
    ``n[i, j]`` counts the rows of ``within`` that continue u (are longer than j and start with u), and
    ``c`` those that continue it with a given id: ``c[i, j, v]`` for every id 0 ≤ v < ``n_values``
    (``values`` None; ``[N, T, V]``), or ``c[i, j]`` for the one id ``values[i, j]`` (an ``[N, T]``
    array, e.g. ``symbols`` itself: memory ``N × T``). Counts are 0 past a row's end; exact
    prefixes, by the same rolling hash as negative synthesis. Returns ``n`` and ``c``, int64.
    """
    symbols = np.asarray(symbols)
    same = within is None
    within = symbols if same else np.asarray(within)
    if isinstance(n_values, bool) or not isinstance(n_values, (int, np.integer)) or n_values < 1:
        raise LatmosConfigError(f"continuation_counts: n_values must be an integer >= 1, got {n_values!r}")
    for name, sym in (("symbols", symbols), ("within", within)):
        if sym.ndim != 2 or (sym.size and not np.issubdtype(sym.dtype, np.integer)):
            raise LatmosConfigError(f"continuation_counts: {name} must be a 2-D integer id array, got shape {sym.shape}")
        if sym.size and (sym.max() >= n_values or sym.min() < -1):
            raise LatmosConfigError(f"continuation_counts: {name} has ids outside 0..{n_values - 1} (and -1 padding)")
        if ((sym[:, 1:] >= 0) & (sym[:, :-1] < 0)).any():
            raise LatmosConfigError(f"continuation_counts: {name} has -1 padding before an id (pad on the right only)")
    if values is not None and np.shape(values) != symbols.shape:
        raise LatmosConfigError(f"continuation_counts: values {np.shape(values)} must be shaped like symbols {symbols.shape}")
    mask, wmask = symbols >= 0, within >= 0
    full = _padded_prefix_hashes(symbols)
    h, wh = full[:, :-1], full if same else _padded_prefix_hashes(within)
    n = np.where(mask, _hash_counter(wh[:, :-1][wmask])(h), 0)
    if values is None:
        ext, m = _extend_hash(h[..., None], np.arange(n_values, dtype=np.int64)), mask[..., None]
    else:
        ext, m = _extend_hash(h, np.maximum(np.asarray(values), 0)), mask
    c = np.where(m, _hash_counter(wh[:, 1:][wmask])(ext), 0)
    return n, c


@dataclass
class NegativePlan:
    """Where the negatives of a set of positive step sequences deviate, and what replaces them.

    Attributes:
        take: ``[M]`` source positive of each negative.
        deviation: ``[M]`` first replaced position (the kept real prefix is ``[0, deviation)``).
        offsets: ``[M + 1]`` CSR offsets; a negative is as long as its source.
        choice: flat ``[offsets[-1]]`` replacement per position, an index into ``pool_steps``
            (positions before the deviation carry a draw too, to be ignored).
        keep: ``[M]`` bool, or None when every negative is kept: False where no draw in
            ``max_redraws + 1`` rounds left every real prefix (usually: every choice continues one).
    """

    take: np.ndarray
    deviation: np.ndarray
    offsets: np.ndarray
    choice: np.ndarray
    keep: np.ndarray | None


def plan_negatives(steps: np.ndarray, offsets: np.ndarray, pool_steps: np.ndarray, k: int, draw,
                   max_redraws: int = 20) -> NegativePlan:
    """The LATMOS negative rule on step-id sequences (shared by the main job and the automata benchmark).

    For every positive ``t`` (``steps[offsets[t]:offsets[t+1]]``), every deviation step ``i`` and
    ``k`` samples, a negative keeps ``s_0..s_{i-1}`` and replaces every later step by a draw. The
    first replacement is redrawn (up to ``max_redraws`` rounds, vectorised with prefix hashes)
    while ``s_0..s_{i-1}, x`` is the prefix of any positive — otherwise the "negative" is a valid
    execution (the reference's bug #18).

    Args:
        steps: flat step ids of the positives; ``offsets`` their CSR offsets.
        pool_steps: step id of each replacement choice.
        k: negatives per (positive, deviation step).
        draw: ``draw(take_idx) -> choice indices`` (one per entry of ``take_idx``, the source
            positive of the position being drawn); the only randomness.
        max_redraws: rejection rounds.
    """
    lengths = np.diff(offsets)
    n_take = len(lengths)
    neg_take = np.repeat(np.arange(n_take), lengths * k)
    neg_dev = np.repeat(ragged_arange(lengths), k) if k else np.zeros(0, np.int64)
    neg_len = lengths[neg_take]
    n_neg = len(neg_take)
    # Flat layout of all negatives: position j of negative n sits at neg_offsets[n] + j. A
    # replacement is drawn for every position (cheaper than masking out the kept ones).
    neg_offsets = np.concatenate([[0], np.cumsum(neg_len)]).astype(np.int64)
    neg_of_pos = np.repeat(np.arange(n_neg), neg_len)
    choice = draw(neg_take[neg_of_pos])

    # Reject first replacements that continue a real prefix.
    hashes = _prefix_hashes(steps, offsets)
    count = _hash_counter(hashes)

    def is_valid(h: np.ndarray) -> np.ndarray:
        return count(h) > 0

    base = offsets[:-1] + np.arange(n_take)  # index of the empty-prefix hash of each positive
    first_idx = neg_offsets[:-1] + neg_dev  # flat position of each negative's first replaced step
    prefix_h = hashes[base[neg_take] + neg_dev]  # hash of s_0..s_{i-1} per negative
    bad = is_valid(_extend_hash(prefix_h, pool_steps[choice[first_idx]]))
    rounds = 0
    while bad.any() and rounds < max_redraws:
        redo = first_idx[bad]
        choice[redo] = draw(neg_take[bad])
        bad[bad] = is_valid(_extend_hash(prefix_h[bad], pool_steps[choice[redo]]))
        rounds += 1
    keep = None
    if bad.any():  # no deviating draw found (usually: every choice continues a real prefix): drop those
        keep = np.ones(n_neg, bool)
        keep[bad.nonzero()[0]] = False
    return NegativePlan(neg_take, neg_dev, neg_offsets, choice, keep)


def first_unseen_prefix(steps: np.ndarray, offsets: np.ndarray, ref_steps: np.ndarray,
                        ref_offsets: np.ndarray) -> np.ndarray:
    """Per sequence (CSR ``steps``/``offsets``), the first position j whose prefix ``s_0..s_j`` is
    the prefix of no reference sequence (the synthesis rule without ground truth); -1 when the
    whole sequence is a prefix of a reference sequence."""
    lengths = np.diff(offsets)
    count = _hash_counter(_prefix_hashes(ref_steps, ref_offsets))
    h = _prefix_hashes(steps, offsets)
    # drop each sequence's empty-prefix hash: entry offsets[t] + j hashes the prefix s_0..s_j
    keep = np.ones(len(h), bool)
    keep[offsets[:-1] + np.arange(len(lengths))] = False
    unseen = count(h[keep]) == 0
    pos = ragged_arange(lengths)
    seq_of = np.repeat(np.arange(len(lengths)), lengths)
    out = np.full(len(lengths), -1, np.int64)
    idx = np.flatnonzero(unseen)[::-1]  # reversed so the earliest wins on assignment
    out[seq_of[idx]] = pos[idx]
    return out


def edit_sequences(lengths: np.ndarray, family: str, seq: np.ndarray, at: np.ndarray,
                   other: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gather plans of the same-sequence edits: for each candidate (source ``seq``, position ``at``,
    second position ``other``), the source positions of its elements, flat with CSR offsets.

    * ``order``: element ``other`` (> ``at``) brought forward to position ``at``;
    * ``skip``: element ``at`` removed;
    * ``repeat``: element ``other`` (< ``at``) done again, inserted at position ``at``.

    Returns ``(src, offsets)``: ``src`` indexes positions of the source sequence (0-based).
    """
    n = lengths[seq]
    new_len = n + {"order": 0, "skip": -1, "repeat": 1}[family]
    offsets = np.concatenate([[0], np.cumsum(new_len)]).astype(np.int64)
    p = ragged_arange(new_len)
    a, o = np.repeat(at, new_len), np.repeat(other, new_len)
    if family == "order":
        src = np.where(p < a, p, np.where(p == a, o, np.where(p <= o, p - 1, p)))
    elif family == "skip":
        src = np.where(p < a, p, p + 1)
    else:
        src = np.where(p < a, p, np.where(p == a, o, p - 1))
    return src.astype(np.int64), offsets
