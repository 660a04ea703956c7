"""Baselines of the main job, on the same sequences and splits as LATMOS.

Acceptance (a score per step, higher = accept; :func:`acceptance_baselines`):

* ``scenario_rule`` — reject once the steps seen so far (true step ids) share no scenario of the
  training takes: the cross-scenario shortcut, no order knowledge.
* ``style_break`` — the take-style shortcut: each segment's residual (embedding minus its step's
  training mean, in the leading principal directions of the training residuals) compared with the
  mean residual of the previous ones (cosine); the score is the running minimum.
* ``position`` — minus the position in the sequence (late steps are rejected more often).
* ``step_bigram`` — the single-segment head's predicted steps; the score is the running minimum of
  the smoothed log-probability of each transition under bigrams counted on the training takes
  (accepts while every transition was seen).

A baseline's threshold (for step accuracy and detection) is the one that maximises step accuracy
on the val set; test uses the val threshold. LATMOS uses 0.5 and, as ``latmos_gru``, the same model
with a GRU backbone.

Key steps (per segment, :func:`keystep_features`, :func:`viterbi_decode`): single segment;
segment + its position (absolute, relative); segment + mean of the previous segments of its take;
the single-segment head's probabilities decoded with training bigrams (Viterbi).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from pipeline.core.negatives import ragged_arange

__all__ = ["BaselineConfig", "ACCEPTANCE_BASELINES", "acceptance_baselines", "best_threshold", "keystep_features",
           "bigram_counts", "viterbi_decode", "dense"]

ACCEPTANCE_BASELINES = ("scenario_rule", "style_break", "position", "step_bigram")


@dataclass
class BaselineConfig:
    """Which baselines run."""

    enabled: bool = True
    gru: bool = True  # LATMOS with a GRU backbone (trains a second acceptance model)
    gru_max_epochs: int | None = None  # None: the train section's max_epochs
    smoothing: float = 0.1  # add-alpha smoothing of the step bigrams


def dense(values: np.ndarray, offsets: np.ndarray, fill=0) -> tuple[np.ndarray, np.ndarray]:
    """CSR ``values`` as a right-padded ``[n, T(, ...)]`` array and its mask."""
    lengths = np.diff(offsets)
    n, t = len(lengths), int(lengths.max(initial=0))
    out = np.full((n, t) + values.shape[1:], fill, dtype=values.dtype)
    seq = np.repeat(np.arange(n), lengths)
    pos = ragged_arange(lengths)
    out[seq, pos] = values
    mask = np.zeros((n, t), bool)
    mask[seq, pos] = True
    return out, mask


def _flat(d: np.ndarray, mask: np.ndarray) -> np.ndarray:
    return d[mask]


def _running_min(d: np.ndarray) -> np.ndarray:
    return np.minimum.accumulate(d, axis=1)


def scenario_rule_scores(step_ids: np.ndarray, offsets: np.ndarray, train_meta: pd.DataFrame) -> np.ndarray:
    """1 while the steps so far share a scenario of the training takes, else 0."""
    tr = train_meta.dropna(subset=["step_unique_id"])
    scen_codes, _ = pd.factorize(tr["scenario"])
    bits = {}
    for u, c in zip(tr["step_unique_id"].astype(np.int64), scen_codes):
        bits[int(u)] = bits.get(int(u), 0) | (1 << int(c))
    uniq, inv = np.unique(step_ids, return_inverse=True)
    code = np.asarray([bits.get(int(u), 0) for u in uniq], dtype=object)[inv]
    d, mask = dense(code, offsets, fill=-1)
    acc = d.copy()
    for j in range(1, d.shape[1]):
        acc[:, j] = acc[:, j - 1] & d[:, j]
    return np.asarray(acc[mask] != 0, dtype=np.float64)


def projected_residuals(emb: np.ndarray, step_ids: np.ndarray, class_mean: dict[int, np.ndarray],
                        global_mean: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """Each row's residual (embedding minus its step's training mean) in the ``basis`` subspace."""
    uniq, inv = np.unique(step_ids, return_inverse=True)
    means = np.stack([class_mean.get(int(u), global_mean) for u in uniq]) if len(uniq) else np.zeros((0, emb.shape[1]))
    return (emb.astype(np.float64) - means[inv]) @ basis


def style_break_scores(r: np.ndarray, offsets: np.ndarray, chunk: int = 512) -> np.ndarray:
    """Running minimum of cos(residual_j, mean of residuals before j), residuals ``r`` flat in CSR
    order (:func:`projected_residuals`, the subspace where a take's style lives); 1 at the first
    step. Sequences are scored in chunks (memory ``chunk x T x rank``)."""
    lengths = np.diff(offsets)
    out = np.empty(len(r))
    for c0 in range(0, len(lengths), chunk):
        c1 = min(len(lengths), c0 + chunk)
        lo, hi = offsets[c0], offsets[c1]
        d, mask = dense(r[lo:hi], offsets[c0:c1 + 1] - lo)
        csum = np.cumsum(d, axis=1)
        prev = np.concatenate([np.zeros_like(csum[:, :1]), csum[:, :-1]], axis=1)
        num = (d * prev).sum(-1)
        den = np.linalg.norm(d, axis=-1) * np.linalg.norm(prev, axis=-1)
        cos = np.where(den > 0, num / np.maximum(den, 1e-12), 1.0)
        cos[:, 0] = 1.0
        cos[~mask] = 1.0
        out[lo:hi] = _running_min(cos)[mask]
    return out


def residual_basis(emb: np.ndarray, steps: np.ndarray, class_mean: dict[int, np.ndarray], rank: int = 32,
                   max_rows: int = 4000, seed: int = 0) -> np.ndarray:
    """``[D, rank]`` leading principal directions of training residuals (embedding minus step mean)."""
    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(emb))[:max_rows]
    r = emb[idx].astype(np.float64) - np.stack([class_mean[int(u)] for u in steps[idx]])
    r -= r.mean(0)
    _, _, vt = np.linalg.svd(r, full_matrices=False)
    return vt[: min(rank, len(vt))].T


def bigram_counts(labels: np.ndarray, offsets: np.ndarray, num_classes: int) -> np.ndarray:
    """``[C + 1, C]`` transition counts of the training takes (row C = the start of a take)."""
    lengths = np.diff(offsets)
    prev = np.concatenate([[num_classes], labels[:-1]]) if len(labels) else labels
    starts = offsets[:-1][lengths > 0]
    prev = prev.copy()
    prev[starts] = num_classes
    ok = (labels >= 0) & (prev >= 0)
    c = np.zeros((num_classes + 1, num_classes))
    np.add.at(c, (prev[ok], labels[ok]), 1.0)
    return c


def bigram_scores(pred: np.ndarray, offsets: np.ndarray, counts: np.ndarray, alpha: float) -> np.ndarray:
    """Running minimum of the smoothed log P(pred_j | pred_{j-1}) (start row for j = 0)."""
    c = counts.shape[1]
    logp = np.log((counts + alpha) / (counts.sum(1, keepdims=True) + alpha * c))
    d, mask = dense(pred, offsets)
    prev = np.concatenate([np.full((len(d), 1), c), d[:, :-1]], axis=1)
    s = logp[prev, d]
    s[~mask] = 0.0
    return _running_min(s)[mask]


def best_threshold(scores: np.ndarray, labels: np.ndarray) -> float:
    """The threshold (accept when score > t) that maximises step accuracy on ``labels``."""
    order = np.argsort(scores, kind="stable")
    s, y = scores[order], labels[order]
    # threshold just below s[i] accepts s[i:]: correct = zeros below + ones from i on
    zeros_below = np.concatenate([[0], np.cumsum(y == 0)])
    ones_from = np.concatenate([np.cumsum((y == 1)[::-1])[::-1], [0]])
    correct = zeros_below + ones_from
    uniq_start = np.concatenate([[True], s[1:] != s[:-1], [True]])
    i = int(np.argmax(np.where(uniq_start, correct, -1)))
    if i == 0:
        return float(s[0] - 1.0) if len(s) else 0.0
    if i == len(s):
        return float(s[-1])
    return float((s[i - 1] + s[i]) / 2.0)


def acceptance_baselines(meta: pd.DataFrame, emb: np.ndarray, seqs, pred_label: np.ndarray, label_of_step,
                         counts: np.ndarray, alpha: float) -> dict[str, np.ndarray]:
    """Flat scores per step of ``seqs`` for every acceptance baseline (module docstring).

    ``pred_label`` is the single-segment head's predicted class per segment-table row;
    ``label_of_step`` maps step ids to classes (-1 outside the label space).
    """
    steps = meta["step_unique_id"].to_numpy(dtype=np.int64, na_value=-1)
    train = meta[meta["split"] == "train"]
    tr_rows = np.flatnonzero(meta["split"].to_numpy() == "train")
    tr_steps = steps[tr_rows]
    known = tr_steps >= 0
    class_mean = {int(u): emb[tr_rows[tr_steps == u]].astype(np.float64).mean(0) for u in np.unique(tr_steps[known])}
    global_mean = emb[tr_rows].astype(np.float64).mean(0)
    basis = residual_basis(emb[tr_rows[known]], tr_steps[known], class_mean)
    r_rows = projected_residuals(emb, steps, class_mean, global_mean, basis)  # once per segment-table row
    step_ids = steps[seqs.rows]
    pos = ragged_arange(seqs.lengths).astype(np.float64)
    return {
        "scenario_rule": scenario_rule_scores(step_ids, seqs.offsets, train),
        "style_break": style_break_scores(r_rows[seqs.rows], seqs.offsets),
        "position": -pos,
        "step_bigram": bigram_scores(pred_label[seqs.rows], seqs.offsets, counts, alpha),
    }


def keystep_features(emb: np.ndarray, positives, kind: str) -> np.ndarray:
    """Per segment-table row (rows of ``positives``; others zero): ``position`` = [x, k / 60, k / L],
    ``prev_mean`` = [x, mean of the previous segments of the take (0 at the first)]."""
    x = emb[positives.rows].astype(np.float32)
    lengths = positives.lengths
    k = ragged_arange(lengths).astype(np.float32)
    if kind == "position":
        feats = np.hstack([x, (k / 60.0)[:, None], (k / np.repeat(lengths, lengths).astype(np.float32))[:, None]])
    elif kind == "prev_mean":
        d, mask = dense(x.astype(np.float64), positives.offsets)
        csum = np.cumsum(d, axis=1)
        prev = np.concatenate([np.zeros_like(csum[:, :1]), csum[:, :-1]], axis=1)
        cnt = np.arange(d.shape[1], dtype=np.float64)[None, :, None]
        mean = np.where(cnt > 0, prev / np.maximum(cnt, 1), 0.0)[mask]
        feats = np.hstack([x, mean.astype(np.float32)])
    else:
        raise ValueError(f"unknown key-step baseline features {kind!r}")
    out = np.zeros((len(emb), feats.shape[1]), np.float32)
    out[positives.rows] = feats
    return out


def viterbi_decode(proba: np.ndarray, offsets: np.ndarray, counts: np.ndarray, prior: np.ndarray,
                   alpha: float) -> np.ndarray:
    """Most likely class sequence per take: emissions ``proba / prior`` (the head's posterior turned
    into a likelihood), transitions from the training bigrams (add-``alpha``). Flat, CSR order."""
    c = proba.shape[1]
    logt = np.log((counts + alpha) / (counts.sum(1, keepdims=True) + alpha * c))
    start, trans = logt[c], logt[:c]
    loge = np.log(np.maximum(proba, 1e-12)) - np.log(np.maximum(prior, 1e-12))[None, :]
    d, mask = dense(loge, offsets)
    n, t = mask.shape
    score = start[None, :] + d[:, 0]
    back = np.zeros((n, t, c), np.int64)
    for j in range(1, t):
        cand = score[:, :, None] + trans[None, :, :]  # [n, from, to]
        arg = cand.argmax(1)
        new = np.take_along_axis(cand, arg[:, None, :], 1)[:, 0] + d[:, j]
        live = mask[:, j]
        back[live, j] = arg[live]
        score = np.where(live[:, None], new, score)
    lengths = mask.sum(1)
    path = np.zeros((n, t), np.int64)
    cur = score.argmax(1)
    for j in range(t - 1, -1, -1):
        at = lengths - 1 == j
        path[at, j] = cur[at]
        if j + 1 < t:
            inside = lengths - 1 > j
            cur = np.where(inside, np.take_along_axis(back[:, j + 1], cur[:, None], 1)[:, 0], cur)
            path[inside, j] = cur[inside]
    return path[mask]
