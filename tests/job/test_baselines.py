"""Baselines: each against a by-hand or brute-force computation on small inputs."""

from __future__ import annotations

import itertools

import numpy as np
import pandas as pd

from pipeline.job.augment import take_sequences
from pipeline.job.baselines import (
    best_threshold,
    bigram_counts,
    bigram_scores,
    keystep_features,
    scenario_rule_scores,
    style_break_scores,
    viterbi_decode,
)


def _brute_viterbi(proba, counts, prior, alpha):
    c = proba.shape[1]
    logt = np.log((counts + alpha) / (counts.sum(1, keepdims=True) + alpha * c))
    loge = np.log(proba) - np.log(prior)
    best, arg = -np.inf, None
    for path in itertools.product(range(c), repeat=len(proba)):
        s = logt[c, path[0]] + loge[0, path[0]]
        s += sum(logt[path[j - 1], path[j]] + loge[j, path[j]] for j in range(1, len(path)))
        if s > best:
            best, arg = s, path
    return list(arg)


def test_viterbi_equals_brute_force():
    rng = np.random.default_rng(0)
    c = 3
    labels = np.array([0, 1, 2, 0, 1, 2, 1, 0, 2])
    counts = bigram_counts(labels, np.array([0, 3, 6, 9]), c)
    assert counts.sum() == 9 and counts[c].sum() == 3  # 3 starts, 6 transitions
    prior = np.array([0.3, 0.3, 0.4])
    lengths = [4, 1, 3]
    proba = rng.dirichlet(np.ones(c), sum(lengths))
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    got = viterbi_decode(proba, offsets, counts, prior, 0.1)
    want = sum((_brute_viterbi(proba[offsets[i]:offsets[i + 1]], counts, prior, 0.1) for i in range(3)), [])
    assert got.tolist() == want


def test_best_threshold_maximises_accuracy():
    rng = np.random.default_rng(1)
    scores, labels = rng.normal(size=200), rng.integers(0, 2, 200)
    t = best_threshold(scores, labels)
    acc = ((scores > t) == labels).mean()
    cands = np.concatenate([[scores.min() - 1], np.sort(scores)])
    assert acc == max(((scores > c) == labels).mean() for c in cands)


def test_scenario_rule_and_bigram_by_hand():
    train = pd.DataFrame({"step_unique_id": [1, 2, 3, 3, 4], "scenario": ["a", "a", "a", "b", "b"]})
    steps = np.array([1, 2, 4, 3, 4, 1])  # seq 0: a, a, b-only -> reject at 2; seq 1: {a,b}, b, a -> reject at 2
    out = scenario_rule_scores(steps, np.array([0, 3, 6]), train)
    assert out.tolist() == [1, 1, 0, 1, 1, 0]
    counts = bigram_counts(np.array([0, 1, 0, 1]), np.array([0, 2, 4]), 2)
    s = bigram_scores(np.array([0, 1, 1]), np.array([0, 3]), counts, alpha=0.5)
    logp = np.log((counts + 0.5) / (counts.sum(1, keepdims=True) + 1.0))
    assert np.allclose(s, np.minimum.accumulate([logp[2, 0], logp[0, 1], logp[1, 1]]))


def test_style_break_detects_a_foreign_segment():
    rng = np.random.default_rng(2)
    style_a, style_b = rng.normal(size=8) * 3, rng.normal(size=8) * 3
    r = np.vstack([style_a + rng.normal(size=(4, 8)) * 0.1, style_b[None] + rng.normal(size=(1, 8)) * 0.1])
    s = style_break_scores(r, np.array([0, 5]), chunk=1)
    assert s[0] == 1.0 and s[3] > 0.9 and s[4] < s[3]
    assert np.all(np.diff(s) <= 0)  # a running minimum


def test_keystep_features_prev_mean_in_float64():
    meta = pd.DataFrame({"take_uid": ["t", "t", "t", "u"], "split": "train", "start_time": [0.0, 1.0, 2.0, 0.0]})
    emb = np.arange(8, dtype=np.float64).reshape(4, 2)
    pos = take_sequences(meta, "train")
    f = keystep_features(emb, pos, "prev_mean")
    np.testing.assert_array_equal(f[:, 2:], [[0, 0], [0, 1], [1, 2], [0, 0]])
    g = keystep_features(emb, pos, "position")
    np.testing.assert_allclose(g[:, 2:], [[0, 0], [1 / 60, 1 / 3], [2 / 60, 2 / 3], [0, 0]],
                               rtol=4 * np.finfo(np.float32).eps)  # the features are float32
