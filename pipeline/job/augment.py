"""Negative synthesis in embedding space (paper §III-A) → the sequence table (README, "Data contracts").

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

from pipeline.core.errors import LatmosConfigError, LatmosDataError, require_int
from pipeline.core.io import atomic_path
from pipeline.core.negatives import plan_negatives, ragged_arange, step_labels

__all__ = ["SequenceSet", "take_sequences", "synthesize", "build_split_set", "write_sequences", "read_sequences"]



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
        family: ``int8 [n]`` or None; index into :data:`pipeline.job.families.FAMILIES` of each
            negative's family, -1 for positives.
        synthesis_deviation: ``int32 [n]`` or None; the synthesis rule's deviation where
            ``deviation`` comes from ground truth (-1: the rule calls it a valid execution).
    """

    rows: np.ndarray
    offsets: np.ndarray
    deviation: np.ndarray
    take: np.ndarray
    take_uids: np.ndarray
    split: str
    family: np.ndarray | None = None
    synthesis_deviation: np.ndarray | None = None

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
        gather = np.repeat(self.offsets[idx], lengths) + ragged_arange(lengths)
        return SequenceSet(self.rows[gather], offsets, self.deviation[idx], self.take[idx], self.take_uids, self.split,
                           None if self.family is None else self.family[idx],
                           None if self.synthesis_deviation is None else self.synthesis_deviation[idx])

    def truncate_negatives(self, tail: int) -> SequenceSet:
        """Each negative cut ``tail`` steps after its first wrong step (positives unchanged)."""
        keep = np.where(self.deviation >= 0, np.minimum(self.lengths, self.deviation.astype(np.int64) + 1 + tail),
                        self.lengths)
        offsets = np.concatenate([[0], np.cumsum(keep)]).astype(np.int64)
        gather = np.repeat(self.offsets[:-1], keep) + ragged_arange(keep)
        return SequenceSet(self.rows[gather], offsets, self.deviation, self.take, self.take_uids, self.split,
                           self.family, self.synthesis_deviation)

    def families(self) -> np.ndarray:
        """Family index per sequence (-1 for positives), also for sets made without families."""
        return self.family if self.family is not None else np.full(len(self), -1, np.int8)

    def synthesis_deviations(self) -> np.ndarray:
        return self.synthesis_deviation if self.synthesis_deviation is not None else self.deviation

    @staticmethod
    def concat(parts: list[SequenceSet]) -> SequenceSet:
        """Sequences of several sets of one split (same ``take_uids``), in order."""
        first = parts[0]
        offsets = np.concatenate([[0], np.cumsum(np.concatenate([p.lengths for p in parts]))]).astype(np.int64)
        return SequenceSet(np.concatenate([p.rows for p in parts]), offsets,
                           np.concatenate([p.deviation for p in parts]).astype(np.int32),
                           np.concatenate([p.take for p in parts]), first.take_uids, first.split,
                           np.concatenate([p.families() for p in parts]).astype(np.int8),
                           np.concatenate([p.synthesis_deviations() for p in parts]).astype(np.int32))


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
    pos_in_seq = ragged_arange(neg_len)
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


def build_split_set(meta: pd.DataFrame, split: str, weights: dict[str, float], k: float, seed: int,
                    truth=None, swap_prob: float = 0.0, share: bool = True,
                    neg_tail: int | None = None) -> tuple[SequenceSet, dict[str, dict]]:
    """Positives of ``split`` plus negatives of the weighted families (:mod:`pipeline.job.families`).

    With ``share`` (training mix) family ``f`` gets about ``k * w_f / sum(w)`` negatives per take and
    position; without it (evaluation sets) ``k * w_f`` each. ``truth`` (task graphs) labels every
    prefix from the ground truth; ``swap_prob`` swaps real segments as :func:`synthesize` does;
    ``neg_tail`` cuts every negative that many steps after its first wrong step (training: the steps
    further on are all label 0 and teach only that late steps are rejected). Returns the set and
    per-family :class:`~pipeline.job.families.FamilyStats` dicts.
    """
    from pipeline.job.families import FAMILIES, FamilyStats, check_weights, family_negatives

    weights = check_weights(weights)
    pos = take_sequences(meta, split)
    if meta["step_unique_id"].iloc[pos.rows].isna().any():
        raise LatmosDataError(f"split {split!r} has segments without step_unique_id; negatives need labelled takes")
    total = sum(weights.values()) if share else 1.0
    parts, stats = [pos], {}
    for f in FAMILIES:
        w = weights.get(f, 0.0)
        if w <= 0:
            continue
        st = FamilyStats()
        parts.append(family_negatives(meta, pos, f, k * w / total, seed, truth, st))
        stats[f] = st.as_dict()
    out = SequenceSet.concat(parts)
    if swap_prob > 0:
        if not 0.0 <= swap_prob <= 1.0:
            raise LatmosConfigError(f"swap_prob must be in [0, 1], got {swap_prob}")
        out = swap_instances(meta, out, swap_prob, np.random.default_rng([seed, 99]))
    if neg_tail is not None:
        require_int("augment.neg_tail", neg_tail, 0)
        out = out.truncate_negatives(neg_tail)
    return out, stats


def swap_instances(meta: pd.DataFrame, seqs: SequenceSet, swap_prob: float, rng: np.random.Generator) -> SequenceSet:
    """Each real segment (before the synthesis rule's deviation) replaced, with ``swap_prob``, by
    another segment of the same step from the split (step sequences and labels unchanged)."""
    steps = meta["step_unique_id"].to_numpy(dtype=np.int64, na_value=-1)
    pool = take_sequences(meta, seqs.split).rows
    order = pool[np.argsort(steps[pool], kind="stable")]
    sorted_steps = steps[order]
    real = step_labels(seqs.lengths, seqs.synthesis_deviations()).astype(bool)
    swap = np.flatnonzero(real & (rng.random(len(seqs.rows)) < swap_prob))
    s = steps[seqs.rows[swap]]
    lo, hi = np.searchsorted(sorted_steps, s, "left"), np.searchsorted(sorted_steps, s, "right")
    rows = seqs.rows.copy()
    rows[swap] = order[lo + (rng.random(len(swap)) * (hi - lo)).astype(np.int64)]
    return SequenceSet(rows, seqs.offsets, seqs.deviation, seqs.take, seqs.take_uids, seqs.split, seqs.family,
                       seqs.synthesis_deviation)


def write_sequences(path: str | Path, seqs: SequenceSet, meta: dict[str, str] | None = None) -> Path:
    """Write a sequence table (README, "Data contracts") to Parquet, atomically."""
    rows = pa.ListArray.from_arrays(pa.array(seqs.offsets.astype(np.int32)), pa.array(seqs.rows, pa.int64()))
    table = pa.table({
        "sequence_id": pa.array(np.arange(len(seqs), dtype=np.int64)),
        "take_uid": pa.array(seqs.take_uids[seqs.take].astype(str)),
        "split": pa.array([seqs.split] * len(seqs)),
        "deviation": pa.array(seqs.deviation.astype(np.int32)),
        "family": pa.array(seqs.families().astype(np.int8)),
        "synthesis_deviation": pa.array(seqs.synthesis_deviations().astype(np.int32)),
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
    extra = {c: t.column(c).to_numpy() for c in ("family", "synthesis_deviation") if c in t.column_names}
    return SequenceSet(rows, offsets, t.column("deviation").to_numpy().astype(np.int32), take.astype(np.int64),
                       take_uids.astype(object), splits.pop(), extra.get("family"), extra.get("synthesis_deviation"))
