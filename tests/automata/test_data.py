"""Benchmark data: negative synthesis, variants and test/train overlap, walks off the seen pairs."""

from __future__ import annotations

import numpy as np
import pytest
from automata_helpers import parity_dfa

from pipeline.automata.dfa import load_task
from pipeline.core.errors import LatmosConfigError


def test_negative_synthesis_vectorised_and_seeded():
    from pipeline.automata.data import synthesize_negatives

    seqs = np.array([[1, 2, 3, -1], [0, 1, -1, -1]])
    neg, lab = synthesize_negatives(seqs, 4, np.random.default_rng(0))
    assert neg.shape == (5, 4) and lab.shape == (5, 4)  # one negative per step
    assert lab.tolist()[:3] == [[0, 0, 0, 0], [1, 0, 0, 0], [1, 1, 0, 0]]
    assert (neg[1, :1] == seqs[0, :1]).all() and (neg[2, :2] == seqs[0, :2]).all()
    assert ((neg >= 0) == np.array([[1, 1, 1, 0]] * 3 + [[1, 1, 0, 0]] * 2, bool)).all()
    neg2, _ = synthesize_negatives(seqs, 4, np.random.default_rng(0))
    assert (neg == neg2).all()
    # the main job's rule: the first replaced symbol never continues a real prefix
    prefixes = {tuple(r[r >= 0][:j]) for r in seqs for j in range(1, 5)}
    for seed in range(20):
        neg, lab = synthesize_negatives(seqs, 4, np.random.default_rng(seed), k=3)
        for row, la in zip(neg, lab):
            dev = int(la.sum())
            assert tuple(row[:dev + 1]) not in prefixes
    # tail="first": a negative ends at its deviation
    neg, lab = synthesize_negatives(seqs, 4, np.random.default_rng(0), tail="first")
    assert ((neg >= 0).sum(1) == lab.sum(1) + 1).all()
    # an alphabet whose every symbol continues a real prefix: that negative is dropped
    full = np.array([[0, 0], [1, 1]])
    neg, lab = synthesize_negatives(full, 2, np.random.default_rng(0))
    assert len(neg) == 2 and (lab[:, 0] == 1).all()  # only the cuts after the first step remain
    with pytest.raises(LatmosConfigError, match="tail"):
        synthesize_negatives(seqs, 4, np.random.default_rng(0), tail="half")


def test_dataset_variants_and_no_overlap():
    from pipeline.automata.data import make_dataset, sequence_keys

    d = load_task("ltl2")
    paper = make_dataset(d, "novel", "paper", n_train=300, n_test=200, max_len=8, seed=1)
    allowed_states = d.run(paper.train.symbols)[:, :-1]
    assert "heldout_transitions" in paper.info and paper.info["heldout_transitions"] > 0
    train_keys = set(sequence_keys(paper.train.symbols))
    assert not any(k in train_keys for k in sequence_keys(paper.test.symbols))
    # every test sequence takes a transition no training sequence takes
    used = set(zip(allowed_states[paper.train.mask].tolist(), paper.train.symbols[paper.train.mask].tolist()))
    test_states = d.run(paper.test.symbols)[:, :-1]
    for s_row, v_row, m in zip(test_states, paper.test.symbols, paper.test.mask):
        assert any((s, v) not in used for s, v in zip(s_row[m], v_row[m]))
    noisy = make_dataset(d, "noisy-0.2", "paper", n_train=200, n_test=50, seed=0)
    assert not np.isin(noisy.train.obs[noisy.train.mask], [0.0, 1.0]).all()
    assert np.isin(noisy.test.obs, [0.0, 1.0]).all()
    pos = make_dataset(d, "base", "positive", n_train=100, n_test=100, max_len=8, seed=0)
    n_pos = pos.info["n_train_positive"]
    # positives are accepted traces with every prefix labelled 1
    ends = d.run(pos.train.symbols[:n_pos])[np.arange(n_pos), pos.train.lengths[:n_pos]]
    assert d.accepting[ends].all() and (pos.train.labels[:n_pos][pos.train.mask[:n_pos]] == 1).all()
    assert np.array_equal(pos.test.labels > 0, d.prefix_labels(pos.test.symbols, "live"))
    # longer training walks than test sequences: the test set is still disjoint from training
    long = make_dataset(d, "base", "positive", n_train=100, n_test=100, max_len=4, train_max_len=12, seed=0)
    assert long.train.lengths.max() > 4 >= long.test.lengths.max()
    assert long.info["train_max_len"] == 12 and long.info["max_len"] == 4
    as_tuples = lambda a: {tuple(r[r >= 0].tolist()) for r in a}  # noqa: E731  (independent of sequence_keys)
    assert any(len(t) <= 4 for t in as_tuples(long.train.symbols))  # some training walks could be test sequences ...
    assert not as_tuples(long.train.symbols) & as_tuples(long.test.symbols)  # ... and none is
    # keys ignore the padded width: the same sequence padded to 4 or to 12 columns is one key
    row = np.array([[1, 0, -1, -1]])
    assert sequence_keys(row) == sequence_keys(np.pad(row, ((0, 0), (0, 8)), constant_values=-1))
    from pipeline.automata.benchmark import cell_data_kw

    assert cell_data_kw("positive")["train_max_len"] == 36  # 3 x max_len by default ...
    assert cell_data_kw("positive", {"max_len": 5})["train_max_len"] == 15
    assert cell_data_kw("positive", {"train_max_len": 7})["train_max_len"] == 7  # ... unless given
    assert cell_data_kw("positive", objective="next")["train_max_len"] == 72  # the 'next' learner: 6 x max_len
    assert cell_data_kw("positive", {"train_max_len": 7}, "next")["train_max_len"] == 7
    assert "train_max_len" not in cell_data_kw("paper")
    with pytest.raises(LatmosConfigError, match="train_max_len must be positive"):
        make_dataset(d, "base", "positive", train_max_len=0)
    with pytest.raises(LatmosConfigError, match="variant"):
        make_dataset(d, "noisy-x")


def test_walks_off_seen_take_an_untaken_pair():
    from pipeline.automata.data import walks_off_seen

    d = load_task("ltl2")
    seen = np.array([[0, 1, 2], [3, 3, -1]])
    walks = walks_off_seen(d, seen, 50, 6, np.random.default_rng(0))
    taken = d.taken(seen)
    states = d.run(walks)[:, :-1]
    assert len(walks) == 50 and walks.shape[1] == 6
    for s_row, v_row in zip(states, walks):
        m = v_row >= 0
        assert (~taken[s_row[m], v_row[m]]).any()
    # walks that are, e.g., test sequences can be left out
    from pipeline.automata.data import sequence_keys

    banned = set(sequence_keys(walks[:25]))
    again = walks_off_seen(d, seen, 50, 6, np.random.default_rng(0), exclude=banned)
    assert len(again) == 50 and not set(sequence_keys(again)) & banned
    # the parity DFA: every reachable pair taken, nothing to walk through; state 1 never left, every walk leaves it
    p = parity_dfa()
    assert len(walks_off_seen(p, np.array([[0, 1, 0, 1, 1]]), 10, 4, np.random.default_rng(0))) == 0
    off = walks_off_seen(p, np.array([[0, 1]]), 10, 4, np.random.default_rng(0))
    assert len(off) == 10 and all((p.run(w[None])[0, :-1][w >= 0] == 1).any() for w in off)


def test_novel_edge_holds_out_one_whole_edge_that_every_test_sequence_takes():
    from pipeline.automata.data import make_dataset, novel_edge_holdout

    d = load_task("random-8-2-s3")
    allowed, (s, t) = novel_edge_holdout(d, np.random.default_rng(0))
    assert s != t and d.reachable()[s]
    assert np.array_equal(~allowed[s], d.delta[s] == t) and allowed[np.arange(d.n_states) != s].all()
    bd = make_dataset(d, "novel-edge", "paper", n_train=300, n_test=200, max_len=8, seed=2)
    s, t = bd.info["heldout_edge"]
    assert bd.info["heldout_transitions"] == int((d.delta[s] == t).sum())
    tr_states = d.run(bd.train.symbols)[:, :-1]
    te_states = d.run(bd.test.symbols)[:, :-1]
    # no training step goes s -> t; every test sequence does
    assert not ((tr_states == s) & (d.delta[tr_states, np.maximum(bd.train.symbols, 0)] == t) & bd.train.mask).any()
    assert ((te_states == s) & (d.delta[te_states, np.maximum(bd.test.symbols, 0)] == t) & bd.test.mask).any(1).all()
    # the edge is drawn by the seed; a DFA whose states each have one successor has no edge to hold out
    assert make_dataset(d, "novel-edge", "paper", n_train=300, n_test=50, max_len=8, seed=2).info["heldout_edge"] == [s, t]
    from pipeline.automata.dfa import DFA

    with pytest.raises(LatmosConfigError, match="novel-edge"):
        novel_edge_holdout(DFA(["p"], [[1, 1], [1, 1]], 0, [False, True]), np.random.default_rng(0))
