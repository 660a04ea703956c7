"""Automata benchmark: DFA format and validation, LTLf translation, data, training, baselines,
extraction, benchmark driver and CLI. Tiny settings throughout (the whole file runs in well under a minute)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from pipeline.automata.dfa import DFA, load_dfa, load_task, random_dfa, shipped_tasks, valuation_bits
from pipeline.core.errors import LatmosConfigError, LatmosDataError

TINY_TRAIN = {"epochs": 30, "max_seconds": 15.0, "batch_size": 32, "lr": 1e-2}


def parity_dfa() -> DFA:
    """Accept iff p0 was true an odd number of times (2 states, 1 atom)."""
    return DFA(["p0"], np.array([[0, 1], [1, 0]]), 0, np.array([False, True]), "parity")


def write(tmp_path, obj, name="t.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


GOOD = {"name": "t", "atoms": ["a"], "initial": 0, "accepting": [1],
        "transitions": {"0": {"0": 0, "1": 1}, "1": {"0": 1, "1": 1}}}


# -- DFA file format --------------------------------------------------------------------------

def test_dfa_file_roundtrip(tmp_path):
    d = load_dfa(write(tmp_path, GOOD))
    assert d.n_states == 2 and d.atoms == ["a"]
    d.save_json(tmp_path / "again.json")
    d2 = load_dfa(tmp_path / "again.json")
    assert d2.equivalent(d)
    assert d.prefix_labels(np.array([[0, 1, 0, -1]])).tolist() == [[False, True, True, False]]


@pytest.mark.parametrize("mutate, needle", [
    (lambda o: o["transitions"]["1"].pop("1"), "state '1' has no transition for key '1'"),
    (lambda o: o["transitions"]["0"].update({"1": 7}), "state '0', key '1' references unknown state 7"),
    (lambda o: o["transitions"]["0"].update({"01": 1}), "state '0', key '01': valuation keys must be 1 bits"),
    (lambda o: o.update({"accepting": [2]}), "'accepting' references unknown state 2"),
    (lambda o: o.update({"initial": 5}), "'initial' references unknown state 5"),
    (lambda o: o.pop("atoms"), "missing key 'atoms'"),
])
def test_dfa_file_errors_name_state_and_key(tmp_path, mutate, needle):
    obj = json.loads(json.dumps(GOOD))
    mutate(obj)
    with pytest.raises(LatmosDataError) as e:
        load_dfa(write(tmp_path, obj))
    msg = str(e.value)
    assert needle in msg and "\n" not in msg and "t.json" in msg


def test_dfa_unreachable_accepting_set(tmp_path):
    obj = {"atoms": ["a"], "initial": 0, "accepting": [1],
           "transitions": {"0": {"0": 0, "1": 0}, "1": {"0": 1, "1": 1}}}
    with pytest.raises(LatmosDataError, match="no accepting state is reachable from initial state '0'") as e:
        load_dfa(write(tmp_path, obj))
    assert "\n" not in str(e.value) and "t.json" in str(e.value)


def test_malformed_json_is_one_line(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(LatmosDataError, match="malformed JSON"):
        load_dfa(p)


# -- shipped tasks, LTLf ------------------------------------------------------------------------

def test_shipped_tasks_semantics():
    assert shipped_tasks() == ["ltl0", "ltl1", "ltl2"]
    d = load_task("ltl0")  # (p0 U p1) & GF p2 & GF p3, LTLf: p0 until p1, last step has p2 & p3
    assert d.atoms == ["p0", "p1", "p2", "p3"] and d.n_states == 4
    v = {s: i for i, s in enumerate(d.valuation_strings())}
    seq = np.array([[v["1000"], v["0100"], v["0011"], v["0000"]]])
    assert d.prefix_labels(seq).tolist() == [[False, False, True, False]]
    dead = np.array([[v["0011"], v["1111"]]])  # p0 U p1 violated at step 0: dead from there on
    assert d.prefix_labels(dead, "live").tolist() == [[False, False]]
    for name in shipped_tasks():
        t = load_task(name)
        assert t.minimize().n_states == t.n_states  # shipped minimal


@pytest.mark.skipif(shutil.which("mona") is None, reason="needs the mona binary (apt-get install mona)")
def test_ltlf_translation_matches_shipped_json():
    from pipeline.automata.ltlf import PAPER_FORMULAS, formula_to_dfa

    for name, f in PAPER_FORMULAS.items():
        assert formula_to_dfa(f).equivalent(load_task(name)), name
    # G p0 xor X p1 over finite traces: p0 p0 (no second step with p1 needed) -> G p0 true, X p1 false
    d = formula_to_dfa("G p0 xor X p1")
    v = {s: i for i, s in enumerate(d.valuation_strings())}
    assert d.prefix_labels(np.array([[v["10"], v["10"]]])).tolist() == [[True, True]]
    assert d.prefix_labels(np.array([[v["10"], v["11"]]])).tolist() == [[True, False]]  # both hold


def test_formula_without_mona_says_so(monkeypatch):
    from pipeline.automata import ltlf

    monkeypatch.setattr(ltlf.shutil, "which", lambda name: None)
    with pytest.raises(LatmosConfigError, match="'mona' binary is not on PATH"):
        ltlf.formula_to_dfa("F p0")


def test_formula_parse_error():
    from pipeline.automata.ltlf import to_ltlf2dfa_syntax

    assert to_ltlf2dfa_syntax("a xor b") == "!((a) <-> (b))"
    assert to_ltlf2dfa_syntax("a W b") == "(((a) U (b)) | G(a))"
    assert to_ltlf2dfa_syntax("G a xor X b") == "!((G(a)) <-> (X(b)))"  # unary binds tighter, as in Spot
    with pytest.raises(LatmosConfigError, match="formula"):
        to_ltlf2dfa_syntax("a & (b")


def test_random_dfa_seeded_minimal():
    a, b = random_dfa(10, 2, seed=3), random_dfa(10, 2, seed=3)
    assert (a.delta == b.delta).all() and (a.accepting == b.accepting).all()
    assert a.minimize().n_states == 10 and a.reachable().all()
    assert a.live_states().sum() == 9  # the sink is the only dead state
    assert not (random_dfa(10, 2, seed=4).delta == a.delta).all()


def test_prefix_closed_dfa_and_decision():
    from pipeline.automata.train import prefix_closed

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


def test_long_cell_ids_stay_distinct():
    """A cell id too long for a file name is cut with a digest: the fields at its end still count."""
    from pipeline.automata.benchmark import MAX_CELL_ID, _cell_id, _short_id

    kw = dict(backbone="gru", protocol="positive", seed=0, task="t" * 200)
    a, b = (_short_id(_cell_id("cell", variant=v, **kw)) for v in ("noisy-0.1", "noisy-0.2"))  # at the end
    assert a != b and len(a) == len(b) == MAX_CELL_ID and a.startswith("cell_backbone=gru")
    short = _cell_id("cell", seed=0, task="ltl0")
    assert _short_id(short) == short


def test_next_posterior_counts_by_hand():
    """The ``next`` learner's P updated with the training walks through the same prefix."""
    from pipeline.automata.train import next_posterior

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
    from pipeline.automata.train import walk_prefixes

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
    from pipeline.automata.benchmark import NEXT_PRIOR_STRENGTH, _next_decision_p
    from pipeline.automata.train import next_posterior

    train = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    seqs = np.array([[0, 1, 2], [0, 3, -1], [1, 0, -1]])
    p = np.full(seqs.shape, 1e-4, dtype=np.float32) * (seqs >= 0)  # the model calls every step dead
    q, seen = _next_decision_p(p, seqs, train)
    post = next_posterior(p, seqs, train, NEXT_PRIOR_STRENGTH)
    assert seen.tolist() == [[True, True, True], [True, False, False], [True, False, False]]
    assert np.all(q[seen] == 1.0) and np.allclose(q[~seen], post[~seen])
    assert post[seen].max() < 0.8  # the rule, not the counts, makes those steps certain


def test_support_targets_and_loss():
    """The ``next`` objective's support term: unseen continuations of a prefix, as sure as its count."""
    import torch

    from pipeline.automata.train import TrainConfig, support_loss, support_targets

    walks = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    absent, conf = support_targets(walks, 3, 0.5)
    assert absent.shape == (4, 3, 3) and conf.dtype == np.float32
    assert conf[:, 0].tolist() == [0, 0, 0, 0]  # the empty prefix: fitted to the first valuations
    assert np.allclose(conf[0], [0, 1 - 0.5 ** 3, 0]) and np.allclose(conf[1, 2], 1 - 0.5)
    assert absent[0, 1].tolist() == [True, False, False]  # after (0): 1 and 2 seen, 0 never
    assert not absent[0, 2].any() and not absent[3, 1].any()  # past the end: nothing
    # loss: -log(1 - conf x mass on the absent valuations), mean over real steps
    logits = torch.log(torch.tensor([[[0.5, 0.25, 0.25], [0.6, 0.2, 0.2]]]))
    mask = torch.tensor([[True, True]])
    ab = torch.tensor([[[False, False, False], [True, False, False]]])
    cf = torch.tensor([[0.0, 0.5]])
    want = (0.0 - np.log(1 - 0.5 * 0.6)) / 2
    assert np.isclose(float(support_loss(logits, mask, ab, cf)), want)
    assert float(support_loss(logits, mask, ab, cf * 0)) == 0.0
    # a padded step counts for nothing, whatever its targets
    pad = torch.tensor([[True, True, False]])
    logits3 = torch.cat([logits, logits[:, 1:]], 1)
    ab3, cf3 = torch.cat([ab, ab[:, 1:]], 1), torch.tensor([[0.0, 0.5, 0.9]])
    assert np.isclose(float(support_loss(logits3, pad, ab3, cf3)), want)
    with pytest.raises(LatmosConfigError, match="min_p"):
        support_targets(walks, 3, 1.5)
    # against other walks: only theirs count (the training rows, never the held-out ones)
    absent2, conf2 = support_targets(walks, 3, 0.5, within=walks[:2])
    assert np.allclose(conf2[0], [0, 1 - 0.5 ** 2, 0]) and absent2[0, 1].tolist() == [True, False, True]
    # the power fades the term where few walks continue a prefix: 3 walks 0.875 -> 0.586, 1 walk 0.5 -> 0.0625
    absent4, conf4 = support_targets(walks, 3, 0.5, power=4.0)
    assert np.array_equal(absent4, absent) and conf4.dtype == np.float32
    assert np.allclose(conf4[0], [0, (1 - 0.5 ** 3) ** 4, 0]) and np.allclose(conf4[1, 2], 0.5 ** 4)
    with pytest.raises(LatmosConfigError, match="power"):
        support_targets(walks, 3, 0.5, power=0.5)
    with pytest.raises(LatmosConfigError, match="support_power"):
        TrainConfig(objective="next", support_power=0.9)
    with pytest.raises(LatmosConfigError, match="support_weight"):
        TrainConfig(support_weight=1.0)  # a term of the next objective only
    for bad in (0.0, 1.0, float("nan")):
        with pytest.raises(LatmosConfigError, match="support_min_p"):
            TrainConfig(objective="next", support_min_p=bad)


@pytest.mark.slow
def test_support_term_moves_mass_off_unseen_continuations(monkeypatch):
    """Trained with the support term, a ``next`` model puts less of its mass on the valuations that
    the walks never took after a well-visited prefix (here the dead steps out of ltl0's start)."""
    import torch

    from pipeline.automata.benchmark import _cell_data, _positives, resolve_task
    from pipeline.automata.train import TrainConfig, build_model, model_config, support_targets, train_model

    dfa = resolve_task("ltl0")
    pos = _positives(_cell_data(dfa, "base", "positive", 0, {"n_train": 300, "n_test": 50, "max_len": 6}, "next"))
    absent, conf = support_targets(pos.symbols, dfa.n_symbols, 0.02)
    sure = conf > 0.2
    assert sure.sum() > 100
    mass = {}
    for weight in (0.0, 1000.0):
        model = build_model(model_config(dfa.n_atoms, dfa.n_states, "gru", 2, pos.symbols.shape[1],
                                         next_vocab=dfa.symbol_vectors()))
        train_model(model, pos.obs, pos.mask, None, TrainConfig(objective="next", epochs=30, patience=30,
                                                                support_weight=weight, support_min_p=0.02))
        with torch.no_grad():
            o, m = torch.as_tensor(pos.obs), torch.as_tensor(pos.mask)
            pr = torch.softmax(model.next_logits(model(o, m).latent)[:, :-1], -1).numpy()
        mass[weight] = float((pr * absent).sum(-1)[sure].mean())
    assert mass[1000.0] < 0.5 * mass[0.0], mass  # 0.21 -> 0.03 when written
    # the held-out walks feed no count: the targets come from the training rows alone
    import pipeline.automata.train as T

    seen = []
    real = T.support_targets

    def spy(symbols, n_values, min_p, within=None, power=1.0):
        seen.append((len(symbols), len(within)))
        return real(symbols, n_values, min_p, within=within, power=power)

    monkeypatch.setattr(T, "support_targets", spy)
    model = build_model(model_config(dfa.n_atoms, dfa.n_states, "gru", 1, pos.symbols.shape[1], next_vocab=dfa.symbol_vectors()))
    fit = train_model(model, pos.obs, pos.mask, None, TrainConfig(objective="next", epochs=1, val_frac=0.2,
                                                                  support_weight=1.0))
    assert seen == [(len(pos), len(pos) - fit["n_val"])]
    # support_in_val: the held-out loss is the training objective (cross-entropy + the term), so it is
    # larger than the cross-entropy alone on the same weights (one epoch: training does not see it)
    monkeypatch.setattr(T, "support_targets", real)
    val = {}
    for in_val in (False, True):
        model = build_model(model_config(dfa.n_atoms, dfa.n_states, "gru", 1, pos.symbols.shape[1],
                                         next_vocab=dfa.symbol_vectors()))
        val[in_val] = train_model(model, pos.obs, pos.mask, None, TrainConfig(
            objective="next", epochs=1, val_frac=0.2, support_weight=10.0, support_min_p=0.02,
            support_in_val=in_val))["val_loss"]
    assert val[True] > val[False] > 0, val
    with pytest.raises(LatmosConfigError, match="support_in_val"):
        TrainConfig(objective="next", support_in_val="yes")


# -- data -----------------------------------------------------------------------------------------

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


# -- model, baselines, extraction ---------------------------------------------------------------

@pytest.fixture(scope="module")
def trained_parity():
    from pipeline.automata.data import make_dataset
    from pipeline.automata.train import TrainConfig, build_model, model_config, train_model

    d = parity_dfa()
    data = make_dataset(d, "base", "paper", n_train=200, n_test=200, max_len=8, seed=0)
    model = build_model(model_config(1, 2, "gru", 8, 8), seed=0)
    fit = train_model(model, data.train.obs, data.train.mask, data.train.labels, TrainConfig(**TINY_TRAIN))
    return d, data, model, fit


def test_latmos_learns_parity_beats_chance(trained_parity):
    from pipeline.automata.train import predict_proba, sequence_metrics

    d, data, model, fit = trained_parity
    m = sequence_metrics(predict_proba(model, data.test.obs, data.test.mask) > 0.5, data.test.labels, data.test.mask)
    # chance on a sequence of up to 8 steps is far below 0.1; a constant predictor gets ~0
    assert m["step_accuracy"] > 0.95 and m["accuracy"] > 0.9, (m, fit)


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

    from pipeline.automata.dfa import valuation_bits
    from pipeline.automata.extract import _batch_accept

    seqs = [np.array(s) for s in itertools.product([0, 1], repeat=3)]
    bits = valuation_bits(1)
    raw = _batch_accept(model, bits, seqs, 0.5)
    closed = _batch_accept(model, bits, seqs, 0.5, closed=True)
    per_prefix = np.array([[_batch_accept(model, bits, [s[:t]], 0.5)[0] for t in (1, 2, 3)] for s in seqs])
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


@pytest.mark.slow
def test_baselines_run_and_rpni_is_exact():
    from pipeline.automata.benchmark import run_baselines

    rows = run_baselines(parity_dfa(), "base", 0, "paper", rank_factors=(1,),
                         data={"n_train": 200, "n_test": 100, "max_len": 6})
    by = {r["model"]: r for r in rows}
    assert set(by) == {"alergia", "spectral", "rpni"}
    assert by["rpni"]["accuracy"] == 1.0
    for r in rows:
        assert 0.0 <= r["accuracy"] <= 1.0 and r["n_test"] == 100
    noisy = run_baselines(parity_dfa(), "noisy-0.1", 0, "paper", rank_factors=(1,),
                          data={"n_train": 200, "n_test": 50, "max_len": 6})
    exact = [r for r in noisy if r["symbolize"] == "exact"]
    assert exact and all("no test symbol was seen" in r.get("note", "") for r in exact)
    assert any(r["symbolize"] == "threshold" for r in noisy)
    # positive protocol: RPNI (the upper reference) learns liveness from the full random tails
    with pytest.raises(LatmosConfigError, match=r"baseline methods \['rpny'\]: choose from alergia"):
        run_baselines("ltl1", methods=("rpny",))
    pos = run_baselines("ltl1", "base", 0, "positive", methods=("rpni", "rpni-synthesized"),
                        data={"n_train": 200, "n_test": 100, "max_len": 6})
    assert [r["model"] for r in pos] == ["rpni", "rpni-synthesized"]
    assert pos[0]["train_negatives"] == "full random tails" and pos[0]["accuracy"] == 1.0
    from pipeline.automata.baselines import run_rpni
    from pipeline.automata.benchmark import _cell_data, reference_sequences, resolve_task
    from pipeline.automata.data import sequence_keys
    from pipeline.automata.train import prefix_closed, sequence_metrics

    bd = _cell_data(resolve_task("ltl1"), "base", "positive", 0, {"n_train": 200, "n_test": 100, "max_len": 6})
    ref, dropped = reference_sequences(bd, 0, {"n_train": 200, "n_test": 100, "max_len": 6})
    assert not set(sequence_keys(ref.symbols)) & set(sequence_keys(bd.test.symbols))  # no test copies
    assert pos[0]["n_train"] == len(ref) and pos[0]["dropped_test_copies"] == dropped
    # like for like: RPNI on LATMOS's own training set and synthesized labels, prefix-closed decision
    syn = pos[1]
    assert syn["labels"] == "synthesized" and syn["decision"] == "prefix-closed"
    raw = run_rpni(bd.train.symbols, bd.train.labels, bd.test.symbols, bd.dfa.n_symbols)["pred"]
    closed = prefix_closed(raw.astype(np.float32), bd.test.mask) > 0.5
    assert (closed != raw).any()  # the decision rule matters on this cell ...
    assert syn["accuracy"] == sequence_metrics(closed, bd.test.labels, bd.test.mask)["accuracy"]  # ... and is applied


def test_splearn_numpy2_alias_only_inside_adapter():
    from pipeline.automata.baselines import _splearn

    Spectral, _ = _splearn()
    assert Spectral is not None and hasattr(np, "float_")


# -- cells, benchmark, CLI ------------------------------------------------------------------------

def test_run_cell_same_seed_same_result():
    from pipeline.automata.benchmark import run_cell

    kw = dict(task="ltl1", variant="base", backbone="attention", hidden_factor=1, seed=3,
              data={"n_train": 60, "n_test": 40, "max_len": 5}, train={"epochs": 2})
    a, b = run_cell(**kw), run_cell(**kw)
    for k in ("accuracy", "step_accuracy", "final_loss", "n_train", "n_test"):
        assert a[k] == b[k], k
    assert a["protocol"] == "paper" and a["hidden_dim"] == 7
    # the same data handed in as splits give the same cell; splits of another protocol are refused
    from pipeline.automata.benchmark import _cell_data, resolve_task

    bd = _cell_data(resolve_task("ltl1"), "base", "paper", 3, kw["data"])
    c = run_cell(**{**kw, "data": None}, splits=bd)
    assert all(a[k] == c[k] for k in ("accuracy", "step_accuracy", "final_loss", "n_train", "n_test"))
    with pytest.raises(LatmosConfigError, match="splits are paper/base, the cell is positive/base"):
        run_cell(**{**kw, "protocol": "positive"}, splits=bd)
    with pytest.raises(LatmosConfigError, match="splits were made on task 'ltl1', the cell's task is 'ltl0'"):
        run_cell(**{**kw, "task": "ltl0"}, splits=bd)
    with pytest.raises(LatmosConfigError, match="not both"):
        run_cell(**{**kw, "data": {"n_train": 5}}, splits=bd)
    assert run_cell(**{**kw, "data": None}, splits=bd)["data"] == "splits passed in"
    with pytest.raises(LatmosConfigError, match="distil trains on the extracted automaton with Boolean guards"):
        run_cell(**{**kw, "protocol": "positive"}, distil=True)


@pytest.mark.slow
def test_benchmark_writes_tables(tmp_path):
    from pipeline.automata.benchmark import run_benchmark

    spec = {"tasks": ["ltl1"], "backbones": ["attention"], "hidden_factors": [1], "rank_factors": [1],
            "table2_variants": ["noisy-0.1", "novel"], "table2_hidden_factor": 1, "table2_rank_factor": 1,
            "table2_extract": {"novel": ["attention"]}, "table2_distil": {"novel": ["attention"]},
            "positive_tasks": ["ltl1"], "positive_backbones": ["gru"], "positive_hidden_factor": 1,
            "positive_objectives": ["accept", "next"],
            "extract": True, "data": {"n_train": 40, "n_test": 30, "max_len": 5}, "train": {"epochs": 1}}
    res = run_benchmark(spec, 1, tmp_path, progress=False)
    for f in ("results.json", "table1.md", "table2.md", "table_positive.md", "table_extraction.md",
              "accuracy_vs_hidden.png"):
        assert (tmp_path / f).is_file(), f
    assert "LATMOS (attention)" in res["tables"]["table1"]
    # novel attention cells extract too, with and without Boolean guards for never-seen pairs
    assert "LATMOS (attention) → extracted DFA, Boolean guards" in res["tables"]["table2"]
    assert "paper, novel" in res["tables"]["table_extraction"]
    assert "thresholded obs" in res["tables"]["table2"]  # noisy: the baselines with the bit denoiser too
    ex_cells = [c for c in res["cells"] if "extraction" in c]
    assert {c["variant"] for c in ex_cells if c["protocol"] == "paper"} == {"base", "novel"}
    for c in ex_cells:  # the positive protocol keeps "never taken = dead", so no guards there
        assert ("guards" in c["extraction"]) == (c["protocol"] == "paper")
        if c["protocol"] == "paper":
            assert 0.0 <= c["extraction"]["guards"]["agreement"] <= 1.0
        # the novel cell also trains its network on the guarded DFA (guard distillation), a row of its own
        assert ("distilled" in c) == (c["variant"] == "novel")
    novel_cell = next(c for c in ex_cells if c["variant"] == "novel")
    dist = novel_cell["distilled"]
    # (this tiny cell's guarded DFA may take every reachable pair in training: then nothing is taught)
    assert 0.0 <= dist["accuracy"] <= 1.0 and (dist["n_walks"] > 0) == (dist["epochs"] > 0)
    assert "LATMOS (attention), guard-distilled" in res["tables"]["table2"]
    novel_id = next(f.stem for f in (tmp_path / "cells").glob("cell_*distil=True*.json"))
    assert (tmp_path / "models" / novel_id / "model_distilled").is_dir()
    assert json.loads((tmp_path / "results.json").read_text())["cells"]
    n_cells = len(list((tmp_path / "cells").iterdir()))
    run_benchmark(spec, 1, tmp_path, progress=False)  # cached: nothing recomputed
    assert len(list((tmp_path / "cells").iterdir())) == n_cells
    from pipeline.automata.benchmark import reextract

    before = [c["extraction"] for c in res["cells"] if "extraction" in c]
    distilled_dir = tmp_path / "models" / novel_id / "model_distilled"
    stamp_distilled = max(f.stat().st_mtime_ns for f in distilled_dir.iterdir())
    assert reextract(tmp_path) == len(before) >= 1  # same models, same data -> same extraction
    assert max(f.stat().st_mtime_ns for f in distilled_dir.iterdir()) > stamp_distilled  # distilled again
    again = run_benchmark(spec, 1, tmp_path, progress=False, cached_only=True)
    assert [c["extraction"]["agreement"] for c in again["cells"] if "extraction" in c] == \
        [e["agreement"] for e in before]
    # ... and the same distillation, redone from the saved model on that extraction
    assert [c["distilled"]["accuracy"] for c in again["cells"] if "distilled" in c] == [novel_cell["distilled"]["accuracy"]]
    assert again["missing_cells"] == 0
    # a positive cell decided by another threshold is left alone (its accuracy would not match), said so
    # both positive learners are cells of their own (the 'next' one under its own decision rule), with rows
    from pipeline.automata.benchmark import NEXT_DECISION, NEXT_PRIOR_STRENGTH, NEXT_RATIO

    nxt = [c for c in res["cells"] if c.get("objective") == "next" and c["model"].startswith("latmos")]
    assert len(nxt) == 1 and nxt[0]["decision"] == NEXT_DECISION and "extraction" in nxt[0]
    # it calls a prefix of a training walk live (the rule itself: test_next_decision_p), and says so
    assert "a prefix of an accepted training walk is live" in nxt[0]["decision"]
    assert 0 < nxt[0]["test_walk_prefix_share"] < 1
    assert "prefixes of training walks live" in res["tables"]["table_positive"]
    # the cell id carries its decision (past 200 characters the file name ends in a digest, so match
    # on the full id: --only raises when no cell matches)
    run_benchmark(spec, 1, tmp_path, progress=False, cached_only=True,
                  only=[f"objective=next,threshold={NEXT_RATIO},walk_prefixes=live,support=10.0,support_power=4.0,"
                        "val=ce+support"])
    assert "next-valuation head on the positives alone" in res["tables"]["table_positive"]
    assert "support term weight 10 (confidence ^ 4)" in res["tables"]["table_positive"]
    next_file = next((tmp_path / "cells").glob("cell_*objective=next*.json"))
    assert f"prior={NEXT_PRIOR_STRENGTH}" in next_file.name
    assert "P updated with the training walks" in res["tables"]["table_positive"]
    assert "the same model's P alone" in res["tables"]["table_positive"]
    # its longer walks (NEXT_TRAIN_LEN_FACTOR x max_len), and the RPNI reference on the same data
    from pipeline.automata.benchmark import NEXT_TRAIN_LEN_FACTOR

    assert nxt[0]["train_max_len"] == NEXT_TRAIN_LEN_FACTOR * 5 and f"train_max_len{NEXT_TRAIN_LEN_FACTOR * 5}" in next_file.name
    ref = [c for c in res["cells"] if c["model"] == "rpni" and c.get("objective") == "next"]
    assert len(ref) == 1 and ref[0]["train_max_len"] == nxt[0]["train_max_len"] and ref[0]["n_test"] == nxt[0]["n_test"]
    assert "RPNI, true liveness labels, on the `next` cells' data" in res["tables"]["table_positive"]
    rpni_rows = [line for line in res["tables"]["table_positive"].splitlines() if line.startswith("| RPNI, true")]
    assert len(rpni_rows) == 2 and not any("±" in line for line in rpni_rows)  # 1 seed: one cell each, not the two mixed
    ref_accept = [c for c in res["cells"] if c["model"] == "rpni" and c["protocol"] == "positive" and "objective" not in c]
    assert [c["train_max_len"] for c in ref_accept] == [15] and ref[0]["train_max_len"] == 30
    pos_ex = next(f for f in (tmp_path / "cells").glob("cell_*extract=True*protocol=positive*.json")
                  if "objective" not in f.name)
    old_rule = {**json.loads(pos_ex.read_text()), "decision": "running min of P(accept) > 0.2"}
    pos_ex.write_text(json.dumps(old_rule))
    with pytest.warns(UserWarning, match="1 positive-protocol cell.*another rule"):
        assert reextract(tmp_path) == len(before) - 1
    assert json.loads(pos_ex.read_text()) == old_rule
    # --only runs a subset (forced: recomputed) and still tables the whole preset from the cache
    pos_cell = next(f for f in (tmp_path / "cells").glob("cell_*protocol=positive*.json") if "objective" not in f.name)
    # cell ids carry the data a cell runs with: the positive protocol's longer training walks too
    assert "train_max_len15" in pos_cell.name
    from pipeline.automata.benchmark import POSITIVE_THRESHOLD

    # ... and the positive protocol's decision threshold (a cell decided by another is not reused)
    assert f"threshold={POSITIVE_THRESHOLD}" in pos_cell.name
    assert not any("threshold" in f.name for f in (tmp_path / "cells").glob("baselines_*"))
    assert not any("threshold" in f.name for f in (tmp_path / "cells").glob("*protocol=paper*"))
    assert not any("train_max_len" in f.name for f in (tmp_path / "cells").glob("*protocol=paper*"))
    stamp = pos_cell.stat().st_mtime_ns
    other = {f: f.stat().st_mtime_ns for f in (tmp_path / "cells").iterdir() if "protocol=positive" not in f.name}
    sub = run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=positive", force=True)
    assert pos_cell.stat().st_mtime_ns != stamp
    assert {f: f.stat().st_mtime_ns for f in other} == other  # nothing else recomputed
    assert len(sub["cells"]) == len(again["cells"]) and sub["missing_cells"] == 0
    assert sub["tables"]["table1"] == again["tables"]["table1"]
    (tmp_path / "cells" / pos_cell.name).unlink()
    part = run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=paper")
    assert part["missing_cells"] == 1 and not pos_cell.exists()  # the unselected, uncached cell: missing
    with pytest.raises(LatmosConfigError, match="--only protocol=postive: no cell of the custom preset matches"):
        run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=postive")
    # Table II footnotes only where their rows are: thresholded baselines (noisy), extracted DFAs (novel)
    from pipeline.automata.benchmark import write_tables

    noisy = write_tables(res["cells"], {**spec, "table2_variants": ["noisy-0.1"]}, tmp_path / "t_noisy")["table2"]
    novel = write_tables(res["cells"], {**spec, "table2_variants": ["novel"]}, tmp_path / "t_novel")["table2"]
    assert "Thresholded rows" in noisy and "Extracted rows" not in noisy
    assert "Extracted rows" in novel and "Thresholded rows" not in novel
    assert "Guard-distilled rows" in novel and "Guard-distilled rows" not in noisy


def test_cli_cell_json_and_errors(tmp_path, capsys):
    from pipeline.cli import main

    rc = main(["automata", "--task", "ltl1", "--variant", "noisy-0.1", "--backbone", "gru", "--hidden-factor", "1",
               "--seed", "0", "--n-train", "40", "--n-test", "20", "--max-len", "5", "--epochs", "1", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("accuracy", "step_accuracy", "protocol", "n_train", "n_test", "train_seconds"):
        assert k in out
    bad = write(tmp_path, {**GOOD, "transitions": {"0": {"0": 0}, "1": {"0": 1, "1": 1}}})
    rc = main(["automata", "--task-file", str(bad), "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "state '0' has no transition for key '1'" in err and err.count("\n") == 1
    rc = main(["automata", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", "--backbone", "gru",
               "--hidden-factor", "1", "--n-train", "40", "--n-test", "20", "--max-len", "5", "--epochs", "1", "--json"])
    small = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # ltl0 holds out 16 of its reachable (state, valuation) pairs at the default 0.25, 6 at 0.1
    assert rc == 0 and small["novel_frac"] == 0.1 and small["heldout_transitions"] == 6
    rc = main(["automata", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", "--model", "baselines",
               "--n-train", "40", "--n-test", "20", "--max-len", "5", "--json"])
    assert rc == 0 and {r["heldout_transitions"] for r in json.loads(capsys.readouterr().out)} == {6}
    for bad_args, msg in ((["--variant", "novel", "--novel-frac", "1.5"], "novel_frac 1.5: the held-out share"),
                          (["--variant", "novel", "--novel-frac", "0.01"], "novel_frac 0.01 holds out no transition of ltl0"),
                          (["--variant", "base", "--novel-frac", "0.1"], "--novel-frac applies to one cell"),
                          (["--seeds", "3"], "--seeds N (N >= 1) applies to --preset only"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--seeds", "0"], "--seeds N (N >= 1)"),
                          (["--model", "baselines", "--epochs", "3"], "--epochs and --max-seconds apply to LATMOS"),
                          (["--objective", "next"], "--objective applies to one cell with --protocol positive"),
                          (["--protocol", "positive", "--support-weight", "2"],
                           "--support-weight applies to one LATMOS cell with --objective next"),
                          (["--protocol", "positive", "--support-power", "2"],
                           "--support-power applies to one LATMOS cell with --objective next"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--train-max-len", "20"],
                           "--train-max-len applies to one cell"),
                          (["--rank-factor", "4"], "--rank-factor applies to one cell with --model baselines"),
                          (["--extract"], "--extract needs --out DIR"),
                          (["--extract", "--model", "baselines", "--out", str(tmp_path / "x")],
                           "--extract applies to one LATMOS cell, not to --model baselines"),
                          (["--save-task", str(tmp_path / "s.json"), "--extract", "--out", str(tmp_path / "x")],
                           "--save-task only writes the task"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--extract"],
                           "--extract applies to one cell; a preset"),
                          (["--protocol", "positive", "--distil"], "--distil applies to one LATMOS cell on the paper"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--distil"],
                           "--distil applies to one LATMOS cell on the paper"),
                          (["--model", "baselines", "--distil"], "--distil applies to one LATMOS cell on the paper"),
                          (["--save-task", str(tmp_path / "s.json"), "--distil"], "--save-task only writes the task"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--save-task", str(tmp_path / "s.json")],
                           "--save-task FILE needs --formula, --task or --task-file")):
        rc = main(["automata", "--task", "ltl0", *bad_args, "--json"])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and err.count("\n") == 1
    assert not (tmp_path / "q").exists() and not (tmp_path / "s.json").exists()
    # --save-task writes the task and stops, whatever its source (no cell is trained)
    rc = main(["automata", "--task", "ltl1", "--save-task", str(tmp_path / "ltl1.json"), "--json"])
    io = capsys.readouterr()
    assert rc == 0 and io.out == "" and "wrote" in io.err and load_dfa(tmp_path / "ltl1.json").n_states == 7
    rc = main(["automata", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--model", "baselines",
               "--n-train", "40", "--n-test", "20", "--max-len", "4", "--json"])
    assert rc == 0 and {r["model"] for r in json.loads(capsys.readouterr().out)} == {"alergia", "spectral", "rpni"}
    # --train-max-len reaches the cell (positive protocol default: 3 x --max-len)
    for extra, want in (([], 12), (["--train-max-len", "7"], 7)):
        rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--backbone", "gru", "--hidden-factor", "1",
                   "--n-train", "30", "--n-test", "20", "--max-len", "4", *extra, "--epochs", "1", "--json"])
        cell = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 0 and cell["train_max_len"] == want == cell["data"]["train_max_len"] and cell["max_len"] == 4
    # --support-weight reaches a 'next' cell's training (0: plain cross-entropy)
    rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--objective", "next", "--backbone", "gru",
               "--hidden-factor", "1", "--n-train", "30", "--n-test", "20", "--max-len", "4", "--epochs", "1",
               "--support-weight", "0", "--support-power", "2", "--json"])
    cell = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and cell["train_config"]["support_weight"] == 0.0 and cell["train_config"]["support_power"] == 2.0
    # the baselines on the 'next' learner's data (its longer walks: 6 x --max-len), tagged so
    rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--model", "baselines", "--objective", "next",
               "--n-train", "30", "--n-test", "20", "--max-len", "4", "--json"])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 0 and {(r["objective"], r["train_max_len"]) for r in rows} == {("next", 24)}
    # a task whose every possible test sequence is a training one: an error, not accuracy 0 on 0 sequences
    rc = main(["automata", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--n-train", "40",
               "--max-len", "1", "--epochs", "1", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "t: no test sequence is left (all " in err and err.count("\n") == 1


def test_valuation_bits_order():
    assert valuation_bits(2).tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]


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


@pytest.mark.parametrize("field,value,needle", [
    ("epochs", 0, "epochs must be an integer >= 1"), ("batch_size", 2.5, "batch_size must be an integer"),
    ("patience", True, "patience must be an integer"), ("lr", 0.0, "lr must be a finite number > 0"),
    ("lr", float("nan"), "lr must be"), ("weight_decay", -0.1, "weight_decay must be a finite number >= 0"),
    ("neg_weight", 0, "neg_weight must be"), ("grad_clip", float("inf"), "grad_clip must be"),
    ("max_seconds", 0, "max_seconds must be > 0 (inf = no cap)"), ("seed", -1, "seed must be an integer >= 0"),
    ("input_noise", -1.0, "input_noise must be a finite variance >= 0"), ("threads", 0, "threads must be None"),
    ("objective", "nxt", "objective 'nxt': choose accept or next"),
    ("val_frac", 1.0, "val_frac 1.0: the held-out share must be in"), ("val_frac", "0.1", "val_frac must be"),
])
def test_automata_train_config_is_checked(field, value, needle):
    from pipeline.automata.train import TrainConfig

    with pytest.raises(LatmosConfigError, match=needle.replace("(", r"\(").replace(")", r"\)")):
        TrainConfig(**{field: value})
    TrainConfig(max_seconds=float("inf"), threads=None, weight_decay=0.0, input_noise=0.0)  # the edges that are fine
    TrainConfig(epochs=np.int64(3), lr=np.float32(1e-3))  # numpy scalars (from arrays, JSON round trips) too
    assert json.loads(json.dumps(TrainConfig(max_seconds=float("inf")).to_dict(), allow_nan=False))["max_seconds"] is None
    for cfg in (TrainConfig(max_seconds=float("inf"), input_noise=0.05), TrainConfig(seed=3)):  # a results file's copy reads back
        assert TrainConfig.from_dict(json.loads(json.dumps(cfg.to_dict()))) == cfg


@pytest.mark.slow
def test_next_learner_positive_only():
    """The ``next`` learner: the next-valuation head on the accepted walks alone decides liveness."""
    from pipeline.automata.benchmark import NEXT_DECISION, run_cell

    kw = dict(task="ltl1", backbone="gru", hidden_factor=4, seed=0, protocol="positive", objective="next",
              data={"n_train": 400, "n_test": 200, "max_len": 6}, train={"epochs": 150, "max_seconds": 600.0})
    a = run_cell(**kw)
    assert a["model"] == "latmos-gru-next" and a["objective"] == "next" and a["decision"] == NEXT_DECISION
    # the support term is on, its line the decision's (NEXT_RATIO / 4 valuations)
    assert a["train_config"]["support_weight"] == 10.0 and a["train_config"]["support_power"] == 4.0
    assert a["train_config"]["support_in_val"] is True  # the stop watches the whole objective
    assert a["train_config"]["support_min_p"] == pytest.approx(0.08)
    assert a["n_train"] == 400  # the accepted walks only: no synthesized negatives
    assert 1 <= a["best_epoch"] <= a["epochs"] and a["val_loss"] > 0 and 0 < a["n_val"] < 400
    # 1.000 when written (10 s); about a third of this test set's prefixes are dead
    assert a["accuracy"] >= 0.95, {k: a[k] for k in ("accuracy", "stopped", "epochs", "best_epoch", "train_seconds")}
    assert set(a["model_only"]) == {"accuracy", "step_accuracy"}  # the model's P without the walks' evidence
    b = run_cell(**kw)
    assert (a["accuracy"], a["final_loss"], a["best_epoch"]) == (b["accuracy"], b["final_loss"], b["best_epoch"])
    # the start distribution is set to its maximum-likelihood value: the first valuations' frequencies
    import torch

    from pipeline.automata.benchmark import _cell_data, _positives, resolve_task
    from pipeline.automata.train import TrainConfig, build_model, model_config, train_model

    dfa = resolve_task("ltl1")
    pos = _positives(_cell_data(dfa, "base", "positive", 0, kw["data"]))
    model = build_model(model_config(dfa.n_atoms, dfa.n_states, "gru", 1, 18, next_vocab=dfa.symbol_vectors()))
    train_model(model, pos.obs, pos.mask, None, TrainConfig(objective="next", epochs=1))
    freq = np.bincount(pos.symbols[:, 0], minlength=dfa.n_symbols) / len(pos)
    assert np.allclose(torch.softmax(model.next_start, 0).detach().numpy(), np.maximum(freq, 1e-6), atol=1e-5)
    # misuse of train_model: one-line errors, nothing trained
    plain = build_model(model_config(dfa.n_atoms, dfa.n_states, "gru", 1, 18))
    with pytest.raises(LatmosConfigError, match=r"objective 'next' needs a model with a next-observation head"):
        train_model(plain, pos.obs, pos.mask, None, TrainConfig(objective="next", epochs=1))
    with pytest.raises(LatmosConfigError, match="objective 'accept' needs per-prefix labels"):
        train_model(plain, pos.obs, pos.mask, None, TrainConfig(epochs=1))
    with pytest.raises(LatmosConfigError, match="val_frac 0.5 leaves no training or no held-out sequence of 1"):
        train_model(model, pos.obs[:1], pos.mask[:1], None, TrainConfig(objective="next", epochs=1, val_frac=0.5))
    with pytest.raises(LatmosConfigError, match="objective 'next' is a positive-protocol learner"):
        run_cell(**{**kw, "protocol": "paper"})
    with pytest.raises(LatmosConfigError, match="objective 'nxt': choose accept or next"):
        run_cell(**{**kw, "objective": "nxt"})
    from pipeline.automata.benchmark import run_baselines

    with pytest.raises(LatmosConfigError, match="objective 'next' is a positive-protocol learner; the paper protocol trains 'accept' on its own data"):
        run_baselines("ltl1", protocol="paper", objective="next", data=kw["data"])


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


def test_distil_guards_teaches_the_network_its_teacher(tmp_path):
    """Guard distillation moves the teacher's reading of never-seen transitions into the network: with
    the true DFA as the teacher, the distilled model gets the novel test set right where the model
    trained on the data alone cannot know it."""
    from pipeline.automata.benchmark import distil_guards
    from pipeline.automata.data import make_dataset
    from pipeline.automata.train import (
        TrainConfig,
        build_model,
        model_config,
        predict_proba,
        sequence_metrics,
        train_model,
    )

    d = load_task("ltl2")
    bd = make_dataset(d, "novel", "paper", n_train=300, n_test=200, max_len=8, seed=1)
    model = build_model(model_config(3, d.n_states, "gru", 4, 8), seed=0)
    cfg = TrainConfig(**{**TINY_TRAIN, "max_seconds": float("inf")})  # epochs only: the same on a busy machine
    train_model(model, bd.train.obs, bd.train.mask, bd.train.labels, cfg)
    before = sequence_metrics(predict_proba(model, bd.test.obs, bd.test.mask) > 0.5, bd.test.labels, bd.test.mask)
    res = distil_guards(model, d, bd, cfg, seed=0, out_dir=tmp_path)
    assert res["n_walks"] == len(bd.train) and res["epochs"] >= 1
    assert res["accuracy"] >= 0.95 > before["accuracy"], (before, res)
    assert (tmp_path / "model_distilled").is_dir()


def test_run_cell_distil_same_seed_same_result():
    """The benchmark's own path: the cell's extracted DFA with guards is the teacher; seeded."""
    from pipeline.automata.benchmark import run_cell

    kw = dict(task="ltl1", variant="novel", backbone="gru", hidden_factor=4, seed=0, distil=True,
              data={"n_train": 200, "n_test": 50, "max_len": 8}, train={"epochs": 10, "max_seconds": float("inf")})
    a, b = run_cell(**kw), run_cell(**kw)
    assert "extraction" in a and "guards" in a["extraction"]  # distil implies extract
    da, db = ({k: v for k, v in r["distilled"].items() if k != "train_seconds"} for r in (a, b))
    assert da == db and da["n_walks"] == 200 and da["epochs"] >= 1
