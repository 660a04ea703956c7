"""One cell: seeded results, prepared splits, guard distillation."""

from __future__ import annotations

import pytest
from automata_helpers import TINY_TRAIN

from pipeline.automata.dfa import load_task
from pipeline.core.errors import LatmosConfigError


def test_run_cell_same_seed_same_result():
    from pipeline.automata.benchmark import run_cell

    kw = dict(task="ltl1", variant="base", backbone="attention", hidden_factor=1, seed=3,
              data={"n_train": 60, "n_test": 40, "max_len": 5}, train={"epochs": 2})
    a, b = run_cell(**kw), run_cell(**kw)
    for k in ("accuracy", "step_accuracy", "final_loss", "n_train", "n_test"):
        assert a[k] == b[k], k
    assert a["protocol"] == "paper" and a["hidden_dim"] == 7
    # the same data handed in as splits give the same cell; splits of another protocol are refused
    from pipeline.automata.benchmark import cell_data, resolve_task

    bd = cell_data(resolve_task("ltl1"), "base", "paper", 3, kw["data"])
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


def test_distil_guards_teaches_the_network_its_teacher(tmp_path):
    """Guard distillation moves the teacher's reading of never-seen transitions into the network: with
    the true DFA as the teacher, the distilled model gets the novel test set right where the model
    trained on the data alone cannot know it."""
    from pipeline.automata.benchmark import distil_guards
    from pipeline.automata.data import make_dataset
    from pipeline.automata.decision import sequence_metrics
    from pipeline.automata.train import TrainConfig, build_model, model_config, predict_proba, train_model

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
