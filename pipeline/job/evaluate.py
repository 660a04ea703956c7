"""Acceptance evaluation: per-step accuracy (the paper's metric), per-sequence accuracy, AUROC.

* ``step_accuracy`` — over every step of every sequence (positives and negatives) of the set,
  prediction ``P(accept) > 0.5`` vs the label (1 before the deviation, 0 from it on).
* ``sequence_accuracy`` — fraction of sequences whose every step is predicted correctly.
* ``auroc`` — ROC AUC of ``P(accept)`` over all steps. Pooled over positions, so it rewards a
  position prior: late steps are mostly label 0 (every negative is wrong from its deviation on).
* ``matched_auroc`` — ROC AUC of ``P(accept)`` at each negative's first wrong step against the
  same take's intact execution at the same step (``matched_pairs`` such pairs; a negative whose
  intact take is shorter is left out). Both classes have the same positions, so a position
  prior scores exactly 0.5; on the same-take families (order, skip, repeat) they also share take,
  scenario and style, so those shortcuts score about 0.5: what is left is what the step breaks.
* ``positive_step_accuracy`` / ``negative_step_accuracy`` — accuracy on label-1 / label-0 steps.
* ``detection_delay`` — mean number of steps after the deviation until the first rejection
  (over negatives that are rejected at all), and ``detected`` — the fraction rejected by the end.

Per family (:func:`by_family`): the positives of the set together with one family's negatives.
"""

from __future__ import annotations

import numpy as np
import torch
from sklearn.metrics import roc_auc_score

from pipeline.core.errors import LatmosDataError
from pipeline.core.model import TaskModel
from pipeline.core.negatives import step_labels
from pipeline.job.augment import SequenceSet
from pipeline.job.datamodule import as_tensor_readonly, collate_sequences

__all__ = ["acceptance_scores", "acceptance_metrics", "matched_auroc", "family_subset", "by_family"]


@torch.no_grad()
def acceptance_scores(model: TaskModel, embeddings: np.ndarray, seqs: SequenceSet, batch_size: int = 256) -> np.ndarray:
    """``P(accept)`` at every step of ``seqs``, flat in the set's CSR order (``float64 [sum L]``)."""
    model.eval()
    collate = collate_sequences(as_tensor_readonly(embeddings))
    out = np.zeros(int(seqs.lengths.sum()), dtype=np.float64)
    order = np.argsort(seqs.lengths, kind="stable")
    for i in range(0, len(order), batch_size):
        idx = order[i: i + batch_size]
        b = collate([(int(j), seqs.sequence(int(j)), int(seqs.deviation[j])) for j in idx])
        p = model(b["obs"], b["mask"]).p_accept.numpy()
        for r, j in enumerate(idx):
            n = int(seqs.lengths[j])
            out[seqs.offsets[j]: seqs.offsets[j] + n] = p[r, :n]
    return out


def acceptance_metrics(p: np.ndarray, seqs: SequenceSet, threshold: float = 0.5) -> dict[str, float]:
    """Metrics of flat scores ``p`` (from :func:`acceptance_scores`) on ``seqs``; a step is accepted
    when its score is above ``threshold``."""
    lengths = seqs.lengths
    y = step_labels(lengths, seqs.deviation)
    pred = (p > threshold).astype(np.int64)
    correct = pred == y
    seq_of = np.repeat(np.arange(len(seqs)), lengths)
    seq_wrong = np.bincount(seq_of, weights=~correct, minlength=len(seqs))
    m = {
        "step_accuracy": float(correct.mean()),
        "sequence_accuracy": float((seq_wrong == 0).mean()),
        "auroc": float(roc_auc_score(y, p)) if 0 < y.sum() < len(y) else float("nan"),
        "positive_step_accuracy": float(correct[y == 1].mean()) if (y == 1).any() else float("nan"),
        "negative_step_accuracy": float(correct[y == 0].mean()) if (y == 0).any() else float("nan"),
        "num_sequences": int(len(seqs)),
        "num_steps": int(len(y)),
    }
    neg = np.flatnonzero(seqs.deviation >= 0)
    if len(neg):
        pos_in_seq = np.arange(len(y)) - np.repeat(seqs.offsets[:-1], lengths)
        dev = np.repeat(seqs.deviation, lengths)
        rejected_after = (pred == 0) & (pos_in_seq >= dev) & np.repeat(seqs.deviation >= 0, lengths)
        first = np.full(len(seqs), -1)
        idx = np.flatnonzero(rejected_after)[::-1]  # reversed so the earliest wins on assignment
        first[seq_of[idx]] = pos_in_seq[idx]
        det = first[neg] >= 0
        m["detected"] = float(det.mean())
        m["detection_delay"] = float((first[neg][det] - seqs.deviation[neg][det]).mean()) if det.any() else float("nan")
    m["matched_auroc"], m["matched_pairs"] = matched_auroc(p, seqs)
    return m


def matched_auroc(p: np.ndarray, seqs: SequenceSet) -> tuple[float, int]:
    """ROC AUC of flat scores ``p`` at each negative's deviation vs its take's positive at the same
    step, and the number of such pairs (module docstring); NaN when there is none."""
    neg, pos = np.flatnonzero(seqs.deviation >= 0), np.flatnonzero(seqs.deviation < 0)
    if not len(neg) or not len(pos):
        return float("nan"), 0
    if len(np.unique(seqs.take[pos])) < len(pos):
        raise LatmosDataError("matched AUROC: a take has more than one positive in the set")
    positive_of = np.full(int(seqs.take.max()) + 1, -1, dtype=np.int64)
    positive_of[seqs.take[pos]] = pos
    twin = positive_of[seqs.take[neg]]
    d = seqs.deviation[neg].astype(np.int64)
    ok = (twin >= 0) & (d < seqs.lengths[np.maximum(twin, 0)])
    if not ok.any():
        return float("nan"), 0
    s_pos, s_neg = p[seqs.offsets[twin[ok]] + d[ok]], p[seqs.offsets[neg[ok]] + d[ok]]
    n = int(ok.sum())
    y = np.concatenate([np.ones(n), np.zeros(n)])
    return float(roc_auc_score(y, np.concatenate([s_pos, s_neg]))), n


def family_subset(seqs: SequenceSet, code: int) -> np.ndarray:
    """Indices of the positives and of the negatives of family ``code`` (flat steps follow)."""
    fam = seqs.families()
    return np.flatnonzero((seqs.deviation < 0) | (fam == code))


def by_family(p: np.ndarray, seqs: SequenceSet, threshold: float = 0.5) -> dict[str, dict[str, float]]:
    """:func:`acceptance_metrics` of the positives plus each family's negatives, per family present."""
    from pipeline.core.negatives import ragged_arange
    from pipeline.job.families import FAMILIES

    fam = seqs.families()
    out = {}
    for code in np.unique(fam[(seqs.deviation >= 0)]):
        idx = family_subset(seqs, int(code))
        sub = seqs.select(idx)
        flat = np.repeat(seqs.offsets[idx], seqs.lengths[idx]) + ragged_arange(seqs.lengths[idx])
        name = FAMILIES[int(code)] if code >= 0 else "unlabelled"
        out[name] = acceptance_metrics(p[flat], sub, threshold)
    return out
