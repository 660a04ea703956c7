"""Negative synthesis in embedding space (paper §III-A) → the sequence table (DESIGN.md §3.2).

A *positive* is a real take: the segment-table rows of the take in time order, every prefix
labelled 1. A *negative* with deviation ``i`` keeps the take's rows ``< i`` and replaces rows
``>= i`` with segments drawn from the **same split's** pool; its labels are 1 before ``i`` and 0
from ``i`` on. For each positive take and each step ``i`` there are ``k`` negatives.

Sampling (``mode``):

* ``uniform`` (default): a replacement is drawn uniformly over the split's step ids, then uniformly
  over that step's segments (rare steps are not drowned out by frequent ones).
* ``scenario``: hard negatives — the step id is drawn among the steps of the take's own scenario.

The first replaced segment must really deviate: the step-id prefix ``s_0..s_{i-1}, x`` must not be
the prefix of any real take of the split (otherwise the "negative" is a valid execution, the
reference's bug #18). Such draws are redrawn (vectorised rejection with prefix hashes). Segments
after the first replaced one are unconstrained: once a prefix is invalid, every extension is.

Sequence table columns: ``sequence_id`` int64, ``take_uid`` str, ``split`` str, ``deviation`` int32
(-1 = positive), ``rows`` list<int64> (indices into the segment table; embeddings are never
copied). Everything is vectorised with numpy (no Python loop over takes or negatives) and seeded:
the same table, seed and arguments give the same sequences.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.errors import LatmosConfigError, LatmosDataError
from pipeline.io import atomic_path

__all__ = ["SequenceSet", "take_sequences", "synthesize", "plan_negatives", "NegativePlan", "write_sequences", "read_sequences", "step_labels",
           "continuation_counts"]

_P = np.uint64(1_000_003)  # rolling-hash multiplier for step-id prefixes


@dataclass
class SequenceSet:
    """Sequences as flat arrays (CSR layout).

    Attributes:
        rows: ``int64 [sum(lengths)]`` segment-table row indices, sequence after sequence.
        offsets: ``int64 [n + 1]``; sequence ``j`` is ``rows[offsets[j]:offsets[j+1]]``.
        deviation: ``int32 [n]``; -1 for positives, else the first replaced position.
        take: ``int64 [n]`` index of the source take (into ``take_uids``).
        take_uids: take uid per take index.
        split: the split every sequence comes from.
    """

    rows: np.ndarray
    offsets: np.ndarray
    deviation: np.ndarray
    take: np.ndarray
    take_uids: np.ndarray
    split: str

    def __len__(self) -> int:
        return len(self.deviation)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(self.offsets)

    def sequence(self, j: int) -> np.ndarray:
        return self.rows[self.offsets[j]: self.offsets[j + 1]]

    def to_frame(self) -> pd.DataFrame:
        return pd.DataFrame({
            "sequence_id": np.arange(len(self), dtype=np.int64),
            "take_uid": self.take_uids[self.take],
            "split": self.split,
            "deviation": self.deviation,
            "rows": [self.sequence(j) for j in range(len(self))],
        })

    def positives(self) -> SequenceSet:
        return self.select(np.flatnonzero(self.deviation < 0))

    def select(self, idx: np.ndarray) -> SequenceSet:
        idx = np.asarray(idx, dtype=np.int64)
        lengths = self.lengths[idx]
        offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        gather = np.repeat(self.offsets[idx], lengths) + _ragged_arange(lengths)
        return SequenceSet(self.rows[gather], offsets, self.deviation[idx], self.take[idx], self.take_uids, self.split)


def _ragged_arange(lengths: np.ndarray) -> np.ndarray:
    """``concatenate([arange(n) for n in lengths])`` without a loop."""
    total = int(lengths.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    starts = np.repeat(np.cumsum(lengths) - lengths, lengths)
    return np.arange(total, dtype=np.int64) - starts


def step_labels(lengths: np.ndarray, deviation: np.ndarray) -> np.ndarray:
    """Flat per-step acceptance labels (1 before the deviation, 0 from it on) for a CSR set."""
    pos = _ragged_arange(lengths)
    dev = np.repeat(np.where(deviation < 0, np.iinfo(np.int32).max, deviation), lengths)
    return (pos < dev).astype(np.int64)


def take_sequences(meta: pd.DataFrame, split: str) -> SequenceSet:
    """The positive sequences (one per take, rows in time order) of ``split`` in a segment table."""
    sel = np.flatnonzero(meta["split"].to_numpy() == split)
    if len(sel) == 0:
        raise LatmosDataError(f"split {split!r} has no segments in the segment table")
    codes, take_uids = pd.factorize(meta["take_uid"].to_numpy()[sel], sort=True)  # hash-based, no string sort
    start = meta["start_time"].to_numpy()[sel]
    perm = np.lexsort((start, codes))
    order = sel[perm]
    counts = np.bincount(codes, minlength=len(take_uids))
    offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    n = len(take_uids)
    return SequenceSet(order.astype(np.int64), offsets, np.full(n, -1, np.int32), np.arange(n, dtype=np.int64),
                       np.asarray(take_uids, dtype=object), split)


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
    mask = _ragged_arange(lengths)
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
    neg_dev = np.repeat(_ragged_arange(lengths), k) if k else np.zeros(0, np.int64)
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


def synthesize(meta: pd.DataFrame, split: str, k: int = 1, mode: str = "uniform", seed: int = 0,
               max_redraws: int = 20, include_positives: bool = True, swap_prob: float = 0.0) -> SequenceSet:
    """Positives of ``split`` plus ``k`` negatives per take and deviation step.

    Args:
        meta: segment-table metadata (needs take_uid, split, start_time, step_unique_id, scenario).
        split: which split to build; negatives draw only from this split's segments.
        k: negatives per (take, deviation step); 0 gives positives only.
        mode: ``uniform`` over step ids, or ``scenario`` (the take's scenario's steps).
        seed: seed of the numpy Generator.
        max_redraws: rejection rounds for replacements that would be valid continuations.
        include_positives: put the positives first in the set.
        swap_prob: instance swapping (training only): each *real* segment (every segment of a
            positive, the kept prefix of a negative) is replaced, with this probability, by another
            segment of the same step from the split. Step sequences and labels are unchanged, so
            validity is preserved, but a model can no longer tell positives from negatives by
            memorising instances or by the take-style consistency that real prefixes have and
            random replacements lack.

    Returns:
        :class:`SequenceSet`: positives first (in take order), then negatives ordered by
        (take, deviation, sample).
    """
    if mode not in ("uniform", "scenario"):
        raise LatmosConfigError(f"unknown negative mode {mode!r}; choose uniform or scenario")
    if k < 0:
        raise LatmosConfigError(f"k must be >= 0, got {k}")
    pos = take_sequences(meta, split)
    if meta["step_unique_id"].iloc[pos.rows].isna().any():
        raise LatmosDataError(f"split {split!r} has segments without step_unique_id; negatives need labelled takes")
    rng = np.random.default_rng(seed)
    steps_all = meta["step_unique_id"].to_numpy(dtype=np.int64, na_value=-1)  # nulls were refused above
    steps = steps_all[pos.rows]
    lengths = pos.lengths
    n_take = len(lengths)

    # Pool of the split: rows grouped by step id (CSR), and step ids grouped by scenario.
    step_order = np.argsort(steps, kind="stable")
    pool_rows = pos.rows[step_order]
    sorted_steps = steps[step_order]
    boundary = np.flatnonzero(np.diff(sorted_steps)) + 1
    step_first = np.concatenate([[0], boundary]).astype(np.int64)
    pool_steps = sorted_steps[step_first]
    step_count = np.diff(np.concatenate([step_first, [len(sorted_steps)]]))
    step_idx_of_row = np.empty(len(steps), np.int64)
    step_idx_of_row[step_order] = np.repeat(np.arange(len(pool_steps)), step_count)
    take_scen_id = np.zeros(n_take, np.int64)
    if mode == "scenario":
        scen_codes, scen_names = pd.factorize(meta["scenario"].to_numpy()[pos.rows[pos.offsets[:-1]]])
        take_scen_id = scen_codes.astype(np.int64)
        # scenario -> its step ids (indices into pool_steps), as sorted unique (scenario, step) codes
        code = np.unique(np.repeat(take_scen_id, lengths) * len(pool_steps) + step_idx_of_row)
        pair = np.stack([code // len(pool_steps), code % len(pool_steps)], 1)
        scen_first = np.searchsorted(pair[:, 0], np.arange(len(scen_names)))
        scen_count = np.bincount(pair[:, 0], minlength=len(scen_names))

    if not 0.0 <= swap_prob <= 1.0:
        raise LatmosConfigError(f"swap_prob must be in [0, 1], got {swap_prob}")

    def draw_steps(take_idx: np.ndarray) -> np.ndarray:
        """Indices into pool_steps, uniform over the split's (or the take's scenario's) steps."""
        if mode == "uniform":  # only the count matters
            return rng.integers(0, len(pool_steps), size=len(take_idx))
        s = take_scen_id[take_idx]
        return pair[scen_first[s] + (rng.random(len(take_idx)) * scen_count[s]).astype(np.int64), 1]

    def draw_rows(step_idx: np.ndarray) -> np.ndarray:
        return pool_rows[step_first[step_idx] + (rng.random(len(step_idx)) * step_count[step_idx]).astype(np.int64)]

    plan = plan_negatives(steps, pos.offsets, pool_steps, k, draw_steps, max_redraws)
    neg_len = np.diff(plan.offsets)
    pos_in_seq = _ragged_arange(neg_len)
    real_rows = pos.rows[np.repeat(pos.offsets[plan.take], neg_len) + pos_in_seq]
    neg_rows = np.where(pos_in_seq < np.repeat(plan.deviation, neg_len), real_rows, draw_rows(plan.choice))
    neg = SequenceSet(neg_rows, plan.offsets, plan.deviation.astype(np.int32), plan.take.astype(np.int64),
                      pos.take_uids, split)
    if plan.keep is not None:
        neg = neg.select(np.flatnonzero(plan.keep))
    if include_positives:
        rows = np.concatenate([pos.rows, neg.rows])
        offsets = np.concatenate([pos.offsets, neg.offsets[1:] + pos.offsets[-1]])
        out = SequenceSet(rows, offsets, np.concatenate([pos.deviation, neg.deviation]),
                          np.concatenate([pos.take, neg.take]), pos.take_uids, split)
    else:
        out = neg
    if swap_prob > 0:
        row_step = np.full(len(meta), -1, np.int64)
        row_step[pos.rows] = step_idx_of_row
        real = step_labels(out.lengths, out.deviation).astype(bool)  # real segments: before the deviation
        swap = real & (rng.random(len(out.rows)) < swap_prob)
        out.rows = out.rows.copy()
        out.rows[swap] = draw_rows(row_step[out.rows[swap]])
    return out


def write_sequences(path: str | Path, seqs: SequenceSet, meta: dict[str, str] | None = None) -> Path:
    """Write a sequence table (DESIGN.md §3.2) to Parquet, atomically."""
    rows = pa.ListArray.from_arrays(pa.array(seqs.offsets.astype(np.int32)), pa.array(seqs.rows, pa.int64()))
    table = pa.table({
        "sequence_id": pa.array(np.arange(len(seqs), dtype=np.int64)),
        "take_uid": pa.array(seqs.take_uids[seqs.take].astype(str)),
        "split": pa.array([seqs.split] * len(seqs)),
        "deviation": pa.array(seqs.deviation.astype(np.int32)),
        "rows": rows,
    }).replace_schema_metadata({b"latmos_sequences": __import__("json").dumps(meta or {}).encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd")
    return Path(path)


def read_sequences(path: str | Path) -> SequenceSet:
    """Read a sequence table written by :func:`write_sequences`."""
    path = Path(path)
    if not path.is_file():
        raise LatmosDataError(f"{path}: sequence table not found")
    try:
        t = pq.read_table(path)
    except Exception as e:
        raise LatmosDataError(f"{path}: unreadable Parquet ({e})") from None
    need = {"take_uid", "split", "deviation", "rows"}
    if not need <= set(t.column_names):
        raise LatmosDataError(f"{path}: not a sequence table (needs columns {sorted(need)})")
    rows_col = t.column("rows").combine_chunks()
    offsets = rows_col.offsets.to_numpy().astype(np.int64)
    offsets = offsets - offsets[0]
    rows = rows_col.flatten().to_numpy().astype(np.int64)
    uids = t.column("take_uid").to_numpy(zero_copy_only=False)
    take_uids, take = np.unique(uids, return_inverse=True)
    splits = set(t.column("split").to_pylist())
    if len(splits) != 1:
        raise LatmosDataError(f"{path}: holds several splits {sorted(splits)}")
    return SequenceSet(rows, offsets, t.column("deviation").to_numpy().astype(np.int32), take.astype(np.int64),
                       take_uids.astype(object), splits.pop())
