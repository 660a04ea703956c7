"""The training loop: the support term, learning a parity DFA, config checks, the ``next`` learner."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.core.errors import LatmosConfigError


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

    from pipeline.automata.benchmark import cell_data, positives, resolve_task
    from pipeline.automata.train import TrainConfig, build_model, model_config, support_targets, train_model

    dfa = resolve_task("ltl0")
    pos = positives(cell_data(dfa, "base", "positive", 0, {"n_train": 300, "n_test": 50, "max_len": 6}, "next"))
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


def test_latmos_learns_parity_beats_chance(trained_parity):
    from pipeline.automata.decision import sequence_metrics
    from pipeline.automata.train import predict_proba

    d, data, model, fit = trained_parity
    m = sequence_metrics(predict_proba(model, data.test.obs, data.test.mask) > 0.5, data.test.labels, data.test.mask)
    # chance on a sequence of up to 8 steps is far below 0.1; a constant predictor gets ~0
    assert m["step_accuracy"] > 0.95 and m["accuracy"] > 0.9, (m, fit)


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

    from pipeline.automata.benchmark import cell_data, positives, resolve_task
    from pipeline.automata.train import TrainConfig, build_model, model_config, train_model

    dfa = resolve_task("ltl1")
    pos = positives(cell_data(dfa, "base", "positive", 0, kw["data"]))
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
