"""Fixtures of the automata tests."""

from __future__ import annotations

import pytest
from automata_helpers import TINY_TRAIN, parity_dfa


@pytest.fixture(scope="session")
def trained_parity():
    from pipeline.automata.data import make_dataset
    from pipeline.automata.train import TrainConfig, build_model, model_config, train_model

    d = parity_dfa()
    data = make_dataset(d, "base", "paper", n_train=200, n_test=200, max_len=8, seed=0)
    model = build_model(model_config(1, 2, "gru", 8, 8), seed=0)
    fit = train_model(model, data.train.obs, data.train.mask, data.train.labels, TrainConfig(**TINY_TRAIN))
    return d, data, model, fit

