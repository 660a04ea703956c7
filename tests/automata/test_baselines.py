"""The baselines: ALERGIA, Sp-Learn and RPNI on a cell's data."""

from __future__ import annotations

import numpy as np
import pytest
from automata_helpers import parity_dfa

from pipeline.core.errors import LatmosConfigError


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
    from pipeline.automata.benchmark import cell_data, reference_sequences, resolve_task
    from pipeline.automata.data import sequence_keys
    from pipeline.automata.decision import prefix_closed, sequence_metrics

    bd = cell_data(resolve_task("ltl1"), "base", "positive", 0, {"n_train": 200, "n_test": 100, "max_len": 6})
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
