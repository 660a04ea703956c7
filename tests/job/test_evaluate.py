"""Acceptance metrics: the position-matched AUROC against a by-hand computation."""

from __future__ import annotations

import numpy as np

from pipeline.job.augment import SequenceSet
from pipeline.job.evaluate import acceptance_metrics, matched_auroc


def _set(lengths, deviation, take):
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    return SequenceSet(np.arange(offsets[-1]), offsets, np.asarray(deviation, np.int32), np.asarray(take, np.int64),
                       np.array(["a", "b"]), "val")


def test_matched_auroc_by_hand():
    # take 0: positive (len 4), negatives deviating at 1 and 3; take 1: positive (len 2), a negative
    # deviating at 2 (longer than its positive: left out) and one at 1
    seqs = _set([4, 3, 4, 2, 3, 3], [-1, 1, 3, -1, 2, 1], [0, 0, 0, 1, 1, 1])
    p = np.zeros(int(seqs.lengths.sum()))
    o = seqs.offsets
    p[o[0]: o[0] + 4] = [0.9, 0.8, 0.7, 0.6]  # positive of take 0
    p[o[1] + 1], p[o[2] + 3] = 0.85, 0.1  # pair (0.8, 0.85): wrong order; pair (0.6, 0.1): right
    p[o[3]: o[3] + 2] = [0.9, 0.5]  # positive of take 1
    p[o[5] + 1] = 0.5  # pair (0.5, 0.5): a tie
    auc, n = matched_auroc(p, seqs)
    # positives {0.8, 0.6, 0.5} vs negatives {0.85, 0.1, 0.5}: pairwise wins 1+0+0 + 1+1+0 + ... by hand
    pos, neg = np.array([0.8, 0.6, 0.5]), np.array([0.85, 0.1, 0.5])
    ref = np.mean([(a > b) + 0.5 * (a == b) for a in pos for b in neg])
    assert n == 3 and np.isclose(auc, ref)
    assert acceptance_metrics(p, seqs)["matched_pairs"] == 3


def test_position_scores_are_at_chance_matched_but_not_pooled():
    # scores that only know the position: pooled AUROC rewards them, the matched one does not
    rng = np.random.default_rng(0)
    lengths, dev, take = [], [], []
    for t in range(40):
        n = int(rng.integers(4, 12))
        lengths.append(n), dev.append(-1), take.append(t)
        for d in rng.integers(1, n, 3):
            lengths.append(n), dev.append(int(d)), take.append(t)
    seqs = _set(lengths, dev, take)
    seqs.take_uids = np.array([f"t{i}" for i in range(40)])
    p = -(np.arange(int(seqs.lengths.sum())) - np.repeat(seqs.offsets[:-1], seqs.lengths)).astype(float)
    m = acceptance_metrics(p, seqs)
    assert m["auroc"] > 0.7 and m["matched_auroc"] == 0.5


def test_matched_auroc_without_pairs_is_nan():
    seqs = _set([3, 3], [-1, -1], [0, 1])
    auc, n = matched_auroc(np.ones(6), seqs)
    assert n == 0 and np.isnan(auc)


def test_matched_auroc_refuses_two_positives_of_one_take():
    import pytest

    from pipeline.core.errors import LatmosDataError

    with pytest.raises(LatmosDataError, match="more than one positive"):
        matched_auroc(np.ones(9), _set([3, 3, 3], [-1, -1, 1], [0, 0, 0]))
