"""Decision rules: the prefix-closed decision, the ``next`` walk posterior and walk-prefix rule."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.automata.dfa import load_task
from pipeline.core.errors import LatmosConfigError


def test_prefix_closed_dfa_and_decision():
    from pipeline.automata.decision import prefix_closed

    d = load_task("ltl0")
    closed = d.prefix_closed()
    rng = np.random.default_rng(0)
    seqs = rng.integers(0, d.n_symbols, size=(300, 6))
    acc = d.prefix_labels(seqs, "accept") > 0
    want = np.logical_and.accumulate(acc, axis=1)  # accepted with every non-empty prefix
    assert np.array_equal(closed.prefix_labels(seqs, "accept") > 0, want)
    assert closed.prefix_closed().equivalent(closed)
    # the liveness DFA is already prefix-closed
    live = load_task("ltl2")
    from pipeline.automata.extract import label_dfa

    assert label_dfa(live, "live").prefix_closed().equivalent(label_dfa(live, "live"))
    # the decision rule: running minimum over real steps, 0 on padding
    p = np.array([[0.9, 0.1, 0.8, 0.0], [0.7, 0.6, 0.0, 0.0]])
    m = np.array([[1, 1, 1, 0], [1, 1, 0, 0]], bool)
    assert np.allclose(prefix_closed(p, m), [[0.9, 0.1, 0.1, 0.0], [0.7, 0.6, 0.0, 0.0]])


def test_next_posterior_counts_by_hand():
    """The ``next`` learner's P updated with the training walks through the same prefix."""
    from pipeline.automata.decision import next_posterior

    train = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    seqs = np.array([[0, 1, 2], [0, 3, -1], [3, 0, -1], [1, 0, -1]])
    p = np.array([[0.5, 0.4, 0.2], [0.5, 0.1, 0.0], [0.2, 0.3, 0.0], [0.5, 0.6, 0.0]])
    q = next_posterior(p, seqs, train, 2.0)
    # empty prefix: 4 walks continue it, 3 with 0 and 1 with 1; prefix (0): 3 walks, 2 with 1, none with 3;
    # prefix (0, 1): 1 walk continues it, with 2; prefix (1): no walk continues it; prefix (3): none has it
    want = [[(3 + 2 * .5) / 6, (2 + 2 * .4) / 5, (1 + 2 * .2) / 3],
            [(3 + 2 * .5) / 6, (0 + 2 * .1) / 5, 0.0],
            [(0 + 2 * .2) / 6, 0.3, 0.0],
            [(1 + 2 * .5) / 6, 0.6, 0.0]]
    assert q.dtype == np.float32 and np.allclose(q, want)
    assert np.allclose(next_posterior(p, seqs, train, 0.0)[0], [3 / 4, 2 / 3, 1.0])  # the counts alone where seen
    assert np.allclose(next_posterior(p, seqs, train[:0], 5.0), p)  # no training walk: the model unchanged
    empty = -np.ones((2, 3), int)  # no valuation at all: nothing to score
    assert next_posterior(np.zeros((2, 3)), empty, empty, 1.0).tolist() == [[0.0] * 3] * 2
    for bad in (-1.0, float("nan"), "2"):
        with pytest.raises(LatmosConfigError, match="strength"):
            next_posterior(p, seqs, train, bad)
    with pytest.raises(LatmosConfigError, match="same"):
        next_posterior(p[:, :2], seqs, train, 1.0)
    with pytest.raises(LatmosConfigError, match="train_symbols has -1 padding before"):
        next_posterior(p, seqs, np.array([[0, -1, 1]]), 1.0)


def test_walk_prefixes_by_hand():
    """Steps whose prefix starts a training walk (live for certain in the positive protocol)."""
    from pipeline.automata.decision import walk_prefixes

    train = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    seqs = np.array([[0, 1, 2], [0, 3, -1], [3, 0, -1], [1, 0, -1], [0, 1, 2]])
    want = [[True, True, True],  # (0), (0, 1), (0, 1, 2) all start the second walk
            [True, False, False],  # (0, 3) starts no walk; padding is never a prefix
            [False, False, False],  # no walk starts with 3, so no longer prefix does either
            [True, False, False],  # (1) is a whole walk; (1, 0) goes past it
            [True, True, True]]
    got = walk_prefixes(seqs, train)
    assert got.dtype == bool and got.tolist() == want
    assert not walk_prefixes(seqs, train[:0]).any()  # no training walk: nothing known
    assert not walk_prefixes(-np.ones((2, 3), int), train).any()
    with pytest.raises(LatmosConfigError, match="walk_prefixes: .*must be 2-D"):
        walk_prefixes(seqs[0], train)
    for bad in (seqs, -np.ones((2, 3), int)):  # checked before the early return on all-padding input
        with pytest.raises(LatmosConfigError, match="walk_prefixes: train_symbols has -1 padding before"):
            walk_prefixes(bad, np.array([[0, -1, 1]]))


def test_next_decision_p():
    """The ``next`` decision's P: the posterior, and 1 wherever the prefix starts a training walk."""
    from pipeline.automata.benchmark import NEXT_PRIOR_STRENGTH
    from pipeline.automata.decision import next_decision_p, next_posterior

    train = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    seqs = np.array([[0, 1, 2], [0, 3, -1], [1, 0, -1]])
    p = np.full(seqs.shape, 1e-4, dtype=np.float32) * (seqs >= 0)  # the model calls every step dead
    q, seen = next_decision_p(p, seqs, train)
    post = next_posterior(p, seqs, train, NEXT_PRIOR_STRENGTH)
    assert seen.tolist() == [[True, True, True], [True, False, False], [True, False, False]]
    assert np.all(q[seen] == 1.0) and np.allclose(q[~seen], post[~seen])
    assert post[seen].max() < 0.8  # the rule, not the counts, makes those steps certain
