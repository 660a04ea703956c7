"""Automaton extraction: latent and signature extraction, probes, Boolean guards."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.automata.dfa import DFA, load_dfa, load_task, valuation_bits


def test_extraction_exports_aalpy_dot(trained_parity, tmp_path):
    from aalpy.utils import load_automaton_from_file

    from pipeline.automata.extract import agreement, extract_dfa, label_dfa

    d, data, model, _ = trained_parity
    ex = extract_dfa(model, d.atoms, data.train.symbols, ks=(2, 3, 4, 6))
    ag = agreement(ex.dfa, data.test.labels, data.test.symbols)
    assert ag["step_agreement"] > 0.95
    ex.dfa.save_dot(tmp_path / "x.dot")
    ex.dfa.save_json(tmp_path / "x.json")
    aut = load_automaton_from_file(str(tmp_path / "x.dot"), "dfa")
    assert len(aut.states) == ex.dfa.n_states
    assert sorted(aut.get_input_alphabet()) == ["v0", "v1"]
    # the aalpy automaton computes the same labels as ours
    seq = data.test.symbols[0][data.test.symbols[0] >= 0]
    aut.reset_to_initial()
    outs = [aut.step(f"v{int(s)}") for s in seq]
    assert outs == ex.dfa.prefix_labels(seq[None])[0].tolist()
    assert load_dfa(tmp_path / "x.json").equivalent(ex.dfa)
    assert label_dfa(d).n_states == 2  # the fresh rejecting initial merges with parity state 0


def test_sample_prefixes_keeps_the_rare_short_ones():
    """A state that only two short prefixes reach is in the sample (a uniform one missed it on ltl1)."""
    from pipeline.automata.extract import sample_prefixes

    rng = np.random.default_rng(0)
    walks = np.full((400, 30), -1)
    walks[:, :] = rng.integers(0, 4, size=(400, 30))
    walks[:200, 0] = 0  # most walks start with 0; the rare first steps 3 then 1 or 2 occur once each
    walks[200:, 0] = 1
    walks[0, :2] = [3, 1]
    walks[1, :2] = [3, 2]
    walks[2, 10:] = -1  # padding is not a step
    got = sample_prefixes(walks, 25, 100, np.random.default_rng(1))
    keys = {tuple(u.tolist()) for u in got}
    assert len(got) == len(keys) == 100
    assert {(0,), (1,), (3,), (3, 1), (3, 2)} <= keys
    assert [len(u) for u in got] == sorted(len(u) for u in got) and max(map(len, got)) <= 25
    assert all((u >= 0).all() for u in got)
    again = sample_prefixes(walks, 25, 100, np.random.default_rng(1))
    assert [u.tolist() for u in again] == [u.tolist() for u in got]  # seeded
    few = sample_prefixes(walks[:2, :3], 25, 100, np.random.default_rng(1))
    assert [u.tolist() for u in few] == [[3], [3, 1], [3, 2], [3, 1, walks[0, 2]], [3, 2, walks[1, 2]]]


def test_signature_extraction_recovers_parity(trained_parity):
    from pipeline.automata.extract import agreement, extract_best, extract_dfa_signature, label_dfa

    d, data, model, _ = trained_parity
    ex = extract_dfa_signature(model, d.atoms, data.train.symbols, max_prefixes=200)
    assert ex.dfa.equivalent(label_dfa(d)) and ex.model_agreement > 0.99
    one = extract_dfa_signature(model, d.atoms, data.train.symbols, max_prefixes=200, min_class_sizes=(1,))
    assert one.min_class_size == 1 and list(one.candidates) == [one.n_clusters]
    # a repeated size, or one that merges nothing, is not a second candidate
    many = extract_dfa_signature(model, d.atoms, data.train.symbols, max_prefixes=200, min_class_sizes=(1, 1, 3))
    assert 1 <= len(many.candidates) <= 2 and many.model_agreement >= max(many.candidates.values()) - 0.002
    with pytest.raises(ValueError, match="min_class_sizes"):
        extract_dfa_signature(model, d.atoms, data.train.symbols, min_class_sizes=())
    best, scores = extract_best(model, d.atoms, data.train.symbols)
    assert set(scores) == {"latent", "signature"} and best.model_agreement == max(scores.values())
    assert agreement(best.dfa, data.test.labels, data.test.symbols)["agreement"] > 0.9
    # closed (the positive protocol's reading): a sequence is accepted only if every prefix is
    import itertools

    from pipeline.automata.extract import batch_accept

    seqs = [np.array(s) for s in itertools.product([0, 1], repeat=3)]
    bits = valuation_bits(1)
    raw = batch_accept(model, bits, seqs, 0.5)
    closed = batch_accept(model, bits, seqs, 0.5, closed=True)
    per_prefix = np.array([[batch_accept(model, bits, [s[:t]], 0.5)[0] for t in (1, 2, 3)] for s in seqs])
    assert np.array_equal(closed, per_prefix.all(1)) and (raw & ~closed).any()
    ex_c = extract_dfa_signature(model, d.atoms, data.train.symbols, max_prefixes=200, closed=True)
    assert ex_c.dfa.prefix_closed().equivalent(label_dfa(d).prefix_closed())  # "1" then only "0"s


def test_extraction_scores_candidates_on_given_sequences(trained_parity, monkeypatch):
    from pipeline.automata import extract as X

    d, data, model, _ = trained_parity
    probes = np.random.default_rng(3).integers(0, 2, size=(50, 5))
    probes[::2, 3:] = -1  # mixed lengths
    for fn in (X.extract_dfa, X.extract_dfa_signature):
        default = fn(model, d.atoms, data.train.symbols)
        same = fn(model, d.atoms, data.train.symbols, score_symbols=data.train.symbols)
        assert same.model_agreement == default.model_agreement and same.dfa.equivalent(default.dfa)
    # a model whose verdict on the score sequences is "reject everything": the agreement a candidate
    # reports is then the share of the probes' steps it rejects, not its (~1.0) agreement on training
    real = X._model_decisions
    monkeypatch.setattr(X, "_model_decisions", lambda m, b, sym, t, c: (sym >= 0, np.zeros(int((sym >= 0).sum()), bool)))
    for fn, kw in ((X.extract_dfa, {"ks": (2, 3)}), (X.extract_dfa_signature, {})):
        ex = fn(model, d.atoms, data.train.symbols, score_symbols=probes, **kw)
        rejected = float((~ex.dfa.prefix_labels(probes)[probes >= 0]).mean())
        assert ex.model_agreement == pytest.approx(rejected) and ex.model_agreement < 0.9
    _, scores = X.extract_best(model, d.atoms, data.train.symbols, score_symbols=probes)
    assert max(scores.values()) < 0.9  # extract_best hands the probes to both extractors
    monkeypatch.setattr(X, "_model_decisions", real)
    # closed: candidates are closed before they are scored, and the result is the closed automaton
    ex_c = X.extract_dfa(model, d.atoms, data.train.symbols, ks=(2, 3), closed=True, score_symbols=probes)
    assert ex_c.dfa.equivalent(ex_c.dfa.prefix_closed())


def test_positive_extraction_probes_look_like_test_inputs():
    from pipeline.automata.benchmark import extraction_probes
    from pipeline.automata.data import make_dataset, sequence_keys

    bd = make_dataset(load_task("ltl1"), "base", "positive", n_train=60, n_test=50, max_len=6, seed=0,
                      train_max_len=18)
    probes = extraction_probes(bd, seed=0, n=40)
    assert probes.shape[1] == 6 and np.array_equal(probes, extraction_probes(bd, seed=0, n=40))
    assert not np.array_equal(probes, extraction_probes(bd, seed=1, n=40))
    test_keys = set(sequence_keys(bd.test.symbols))
    keys = sequence_keys(probes)
    # no probe is a test sequence (the probes are unlabelled, but they are not the test inputs either)
    assert not set(keys) & test_keys and 60 <= len(probes) <= 80
    lengths = (probes >= 0).sum(1)
    assert lengths.min() >= 1 and lengths.max() <= 6 and probes.max() < bd.dfa.n_symbols
    # the first part: distinct training sequences cut to the test length, all of them when n allows
    train_cut = set(sequence_keys(bd.train.symbols[:, :6]))
    many = extraction_probes(bd, seed=0, n=10**4)
    many_keys = sequence_keys(many)
    n_cut = len(train_cut - test_keys)
    assert len(set(many_keys[:n_cut])) == n_cut and set(many_keys[:n_cut]) == train_cut - test_keys
    assert len(set(keys[:30])) == 30 and set(keys[:30]) <= train_cut  # n = 40 cut ones, a few dropped as test
    short = make_dataset(load_task("ltl1"), "base", "positive", n_train=30, n_test=20, max_len=6, seed=0,
                         train_max_len=3)  # training walks shorter than the test sequences
    short_probes = extraction_probes(short, seed=0, n=10)
    assert short_probes.shape[1] == 6 and (short_probes[:5, 3:] == -1).all()  # padded, not zero-filled


def test_merge_small_signature_classes():
    from pipeline.automata.extract import merge_small_classes

    classes = np.array([[1, 1, 1, 1], [0, 0, 0, 0], [1, 0, 0, 0], [0, 0, 1, 1]], dtype=bool)
    cls = np.array([0, 0, 0, 1, 2, 3, 3, 3])  # classes 1 and 2 have a single prefix each
    kept, new = merge_small_classes(classes, cls, 3)
    # class 1 (0000) is 2 bits from class 3 and 4 from class 0: it joins class 3, not the class before it;
    # class 2 (1000) is 1 bit from the small class 1 but joins a large one: 3 bits from both, the first wins
    assert kept.tolist() == classes[[0, 3]].tolist() and new.tolist() == [0, 0, 0, 1, 0, 1, 1, 1]
    assert merge_small_classes(classes, cls, 1)[1].tolist() == cls.tolist()  # nothing is that small
    assert merge_small_classes(classes, cls, 9)[1].tolist() == cls.tolist()  # no class is that large


def test_generalise_guards_decides_unseen_valuations_by_boolean_guards():
    from pipeline.automata.extract import generalise_guards

    # atoms (p, q); symbol v has bits valuation_bits(2)[v]: 0 = 00, 1 = 01, 2 = 10, 3 = 11.
    # State 0 goes to 1 iff p; state 1 goes to 2 iff q, else stays; state 2 is an accepting sink.
    truth = DFA(["p", "q"], np.array([[0, 0, 1, 1], [1, 2, 1, 2], [2, 2, 2, 2]]), 0, np.array([False, False, True]))
    # training never takes (0, 11), (1, 01) nor anything out of 2 but 00
    train = np.array([[0, 1, 2, 0, 3, 0], [2, 2, 2, -1, -1, -1]])  # 0 -00-> 0 -01-> 0 -10-> 1 -00-> 1 -11-> 2 -00-> 2
    wrong = truth.delta.copy()
    wrong[0, 3], wrong[1, 1], wrong[2, 1:] = 0, 1, 0  # what a model might have guessed
    guessed = DFA(["p", "q"], wrong, 0, truth.accepting.copy())
    for how in ("tree", "linear"):
        fixed = generalise_guards(guessed, train, how)
        assert np.array_equal(fixed.delta, truth.delta), how  # guards p, q; 2's one seen target for all
    nn = generalise_guards(guessed, train, "nn").delta
    assert nn[2].tolist() == [2, 2, 2, 2] and nn[0, 3] in (0, 1)  # 11 is as near to 01 as to 10
    assert np.array_equal(generalise_guards(guessed, np.zeros((0, 6), dtype=np.int64)).delta, wrong)  # nothing seen
    with pytest.raises(ValueError, match="unknown guard learner"):
        generalise_guards(guessed, train, "forest")
    # depth-limited: the one-atom guards p and q fit in depth 1, so the result is the same ...
    assert np.array_equal(generalise_guards(guessed, train, "tree", max_depth=1).delta, truth.delta)
    # ... but a guard that needs two atoms (00 -> 0; 01, 10 -> 1: an 'or') does not fit, and the
    # unseen 11 keeps the given (model's) transition
    orlike = DFA(["p", "q"], np.array([[0, 1, 1, 2], [1, 1, 1, 1], [2, 2, 2, 2]]), 0, np.array([False, True, False]))
    seqs = np.array([[0, 0], [1, -1], [2, -1]])
    assert generalise_guards(orlike, seqs, "tree", max_depth=1).delta[0, 3] == 2
    assert generalise_guards(orlike, seqs, "tree").delta[0, 3] == 1
    with pytest.raises(ValueError, match="max_depth"):
        generalise_guards(guessed, train, "nn", max_depth=2)
