"""Negative families: how a real take of a split is broken, and how each broken step is labelled.

Every family draws only from the positives (real takes) of the split it builds, with a seeded
numpy Generator, vectorised over takes and candidates:

* ``uniform`` — the paper's: keep a real prefix, replace the rest by segments of any step.
* ``scenario`` — the same with steps of the take's own scenario (no cross-scenario cue).
* ``order`` — one of the take's *own* later segments brought forward (same take: no style break).
* ``skip`` — one of the take's steps removed (an essential one where ``is_essential`` is known).
* ``repeat`` — one of the take's earlier segments done again (the same instance, inserted later).

Labels. Without ground truth (real data) the synthesis rule is all there is: a candidate is kept
only if its step sequence is not a prefix of any real take of the split, and its label is 1 up to
the first step whose prefix is no real take's prefix, 0 from there on. With ground truth (a
synthetic world's task graphs, :class:`pipeline.egoexo.synthetic.TaskGraphs`) the label of every
prefix comes from the task graph and candidates that are valid executions are dropped; the rule's
label is kept alongside (``synthesis_deviation``) so its label noise can be reported.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pandas as pd

from pipeline.core.errors import LatmosConfigError
from pipeline.core.negatives import edit_sequences, first_unseen_prefix, ragged_arange, step_labels

__all__ = ["FAMILIES", "EDIT_FAMILIES", "check_weights", "check_families", "FamilyStats", "family_negatives",
           "label_noise"]

FAMILIES = ("uniform", "scenario", "order", "skip", "repeat")
EDIT_FAMILIES = ("order", "skip", "repeat")
_MIN_LEN = {"order": 2, "skip": 2, "repeat": 1}


def check_families(names: Any, where: str = "augment.eval_families") -> list[str]:
    """A list of family names; a one-line :class:`LatmosConfigError` naming an unknown one."""
    if isinstance(names, str) or not hasattr(names, "__iter__"):
        raise LatmosConfigError(f"{where}: expected a list of negative families, got {names!r}")
    out = [str(n) for n in names]
    for n in out:
        if n not in FAMILIES:
            raise LatmosConfigError(f"{where}: unknown negative family {n!r}; choose from {', '.join(FAMILIES)}")
    if not out:
        raise LatmosConfigError(f"{where}: needs at least one negative family")
    return out


def check_weights(weights: Any, where: str = "augment.families") -> dict[str, float]:
    """``{family: weight}`` with known families and non-negative finite weights, not all zero."""
    if not isinstance(weights, Mapping):
        raise LatmosConfigError(f"{where}: expected a mapping family -> weight, got {weights!r}")
    out: dict[str, float] = {}
    for name, w in weights.items():
        check_families([name], where)
        if isinstance(w, bool) or not isinstance(w, (int, float)) or not math.isfinite(w) or w < 0:
            raise LatmosConfigError(f"{where}.{name}: weight must be a non-negative number, got {w!r}")
        out[str(name)] = float(w)
    if not any(v > 0 for v in out.values()):
        raise LatmosConfigError(f"{where}: every weight is 0; give at least one family a positive weight")
    return out


@dataclass
class FamilyStats:
    """Counts of one family on one split (reported in ``augment_summary.json``)."""

    candidates: int = 0
    kept: int = 0
    dropped_prefix_of_real_take: int = 0  # synthesis rule: the candidate is a real take's prefix
    dropped_valid_by_truth: int = 0  # ground truth: the candidate is a valid execution
    takes_too_short: int = 0  # takes with too few segments for the family (counted, skipped)
    noise: dict[str, float] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def label_noise(lengths: np.ndarray, synth_dev: np.ndarray, true_dev: np.ndarray) -> dict[str, float]:
    """How the synthesis rule's labels compare with the ground truth on the rule's candidates
    (``synth_dev >= 0``): the fraction of their steps it labels wrongly, and the fraction of them
    that are valid executions (every label should be 1)."""
    sel = synth_dev >= 0
    if not sel.any():
        return {"step_label_noise": float("nan"), "valid_negatives": float("nan"), "rule_candidates": 0}
    a = step_labels(lengths[sel], synth_dev[sel])
    b = step_labels(lengths[sel], true_dev[sel])
    return {"step_label_noise": float((a != b).mean()), "valid_negatives": float((true_dev[sel] < 0).mean()),
            "rule_candidates": int(sel.sum())}


def _subsample(rng: np.random.Generator, n: int, fraction: float) -> np.ndarray:
    return np.flatnonzero(rng.random(n) < fraction) if fraction < 1.0 else np.arange(n)


def family_negatives(meta: pd.DataFrame, pos, family: str, k: float, seed: int, truth=None,
                     stats: FamilyStats | None = None):
    """Negatives of one family for the positives ``pos`` (a :class:`~pipeline.job.augment.SequenceSet`
    of one split), about ``k`` per take and position.

    Returns a SequenceSet (no positives) whose ``family`` is the family's index in
    :data:`FAMILIES` and whose ``synthesis_deviation`` holds the rule's label; ``deviation`` is the
    ground truth's when ``truth`` is given, else the rule's.
    """
    from pipeline.job.augment import SequenceSet, synthesize

    stats = stats if stats is not None else FamilyStats()
    code = FAMILIES.index(family)
    rng = np.random.default_rng([seed, 7, code])
    steps_all = meta["step_unique_id"].to_numpy(dtype=np.int64, na_value=-1)
    pos_steps = steps_all[pos.rows]
    lengths = pos.lengths
    m = max(1, math.ceil(k))
    if family in ("uniform", "scenario"):
        neg = synthesize(meta, pos.split, k=m, mode=family, seed=int(rng.integers(2**31)), include_positives=False)
        neg = neg.select(_subsample(rng, len(neg), k / m))
        rows, offsets, take, synth_dev = neg.rows, neg.offsets, neg.take, neg.deviation.astype(np.int64)
        stats.candidates += len(neg)
    else:
        short = lengths < _MIN_LEN[family]
        stats.takes_too_short += int(short.sum())
        n_at = np.where(short, 0, lengths - 1 if family == "order" else lengths)  # edit positions per take
        seq = np.repeat(np.arange(len(lengths)), n_at)
        at = ragged_arange(n_at) + (1 if family == "repeat" else 0)
        if family == "skip":
            ess = meta["is_essential"].to_numpy()[pos.rows] if "is_essential" in meta else None
            if ess is not None and not pd.isna(ess).all():
                flat = pos.offsets[seq] + at
                keep = pd.Series(ess[flat]).fillna(True).to_numpy(dtype=bool)
                seq, at = seq[keep], at[keep]
        else:
            seq, at = np.repeat(seq, m), np.repeat(at, m)
        if family == "order":  # a later element, uniform over (at, L)
            hi = lengths[seq] - at - 1
            other = at + 1 + (rng.random(len(seq)) * hi).astype(np.int64)
        elif family == "repeat":  # an earlier element, uniform over [0, at)
            other = (rng.random(len(seq)) * at).astype(np.int64)
        else:
            other = at
        pick = _subsample(rng, len(seq), k / m if family != "skip" else min(1.0, k))
        seq, at, other = seq[pick], at[pick], other[pick]
        src, offsets = edit_sequences(lengths, family, seq, at, other)
        rows = pos.rows[np.repeat(pos.offsets[seq], np.diff(offsets)) + src]
        take = pos.take[seq]
        stats.candidates += len(seq)
        synth_dev = first_unseen_prefix(steps_all[rows], offsets, pos_steps, pos.offsets)
    if truth is not None:
        scen = meta["scenario"].to_numpy()[pos.rows[pos.offsets[:-1]]][take] if len(take) else np.zeros(0, object)
        true_dev = truth.first_invalid(truth.scenario_index(scen), steps=steps_all[rows], offsets=offsets)
        stats.noise = label_noise(np.diff(offsets), synth_dev, true_dev)
        keep = true_dev >= 0
        stats.dropped_valid_by_truth += int((~keep).sum())
        dev = true_dev
    else:
        keep = synth_dev >= 0
        stats.dropped_prefix_of_real_take += int((~keep).sum())
        dev = synth_dev
    out = SequenceSet(rows, offsets, dev.astype(np.int32), take.astype(np.int64), pos.take_uids, pos.split,
                      family=np.full(len(dev), code, np.int8), synthesis_deviation=synth_dev.astype(np.int32))
    out = out.select(np.flatnonzero(keep))
    stats.kept += len(out)
    return out
