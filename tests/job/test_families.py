"""Negative families: validity against the task graph, the synthesis rule, leak-freeness, seeds, bad input."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from pipeline.core.errors import LatmosConfigError, LatmosDataError
from pipeline.core.negatives import edit_sequences, first_unseen_prefix
from pipeline.egoexo.store import read_segment_table
from pipeline.egoexo.synthetic import is_valid_order, load_task_graphs, scenario_by_name
from pipeline.job.augment import build_split_set, read_sequences, take_sequences, write_sequences
from pipeline.job.config import load_config
from pipeline.job.families import FAMILIES, FamilyStats, check_weights, family_negatives, label_noise
from pipeline.job.run import augment_stage

ALL = dict.fromkeys(FAMILIES, 1.0)


@pytest.fixture(scope="module")
def table(tiny_table):
    return read_segment_table(tiny_table)


@pytest.fixture(scope="module")
def truth(tiny_world):
    return load_task_graphs(tiny_world)


def _steps(meta):
    return meta["step_unique_id"].to_numpy(dtype=np.int64)


def test_edit_plans_by_hand():
    lengths = np.array([4])
    src, off = edit_sequences(lengths, "order", np.array([0]), np.array([1]), np.array([3]))
    assert src.tolist() == [0, 3, 1, 2] and off.tolist() == [0, 4]
    src, _ = edit_sequences(lengths, "skip", np.array([0]), np.array([2]), np.array([2]))
    assert src.tolist() == [0, 1, 3]
    src, _ = edit_sequences(lengths, "repeat", np.array([0]), np.array([3]), np.array([1]))
    assert src.tolist() == [0, 1, 2, 1, 3]
    ref = np.array([1, 2, 3, 1, 4])
    steps = np.array([1, 2, 9, 1, 4, 5, 1, 2])
    assert first_unseen_prefix(steps, np.array([0, 3, 5, 6, 8]), ref, np.array([0, 3, 5])).tolist() == [2, -1, 0, -1]


@pytest.mark.parametrize("family", FAMILIES)
def test_family_with_ground_truth(table, truth, family):
    """Every negative: rows of the same split, the edit as the family defines it, labels that are
    exactly the task graph's (valid up to the deviation, invalid at it)."""
    meta = table.meta
    pos = take_sequences(meta, "val")
    stats = FamilyStats()
    neg = family_negatives(meta, pos, family, 1.0, seed=4, truth=truth, stats=stats)
    assert len(neg) > 10 and stats.kept == len(neg)
    assert (meta["split"].to_numpy()[neg.rows] == "val").all()  # leak-free
    steps = _steps(meta)
    for j in range(0, len(neg), max(1, len(neg) // 40)):
        seq, orig = neg.sequence(j), pos.sequence(neg.take[j])
        sc = scenario_by_name(meta["scenario"].iloc[orig[0]])
        d = int(neg.deviation[j])
        assert is_valid_order(sc, list(steps[seq[:d]])) and not is_valid_order(sc, list(steps[seq[: d + 1]]))
        if family == "order":
            assert sorted(seq) == sorted(orig) and len(seq) == len(orig)
        elif family == "skip":
            assert len(seq) == len(orig) - 1 and set(seq) < set(orig)
        elif family == "repeat":
            assert len(seq) == len(orig) + 1 and set(seq) == set(orig)
    assert 0.0 <= stats.noise["step_label_noise"] <= 1.0


@pytest.mark.parametrize("family", ["order", "skip", "repeat"])
def test_family_without_ground_truth_keeps_the_rule(table, family):
    meta = table.meta
    pos = take_sequences(meta, "val")
    neg = family_negatives(meta, pos, family, 1.0, seed=4)
    steps = _steps(meta)
    real = {tuple(steps[pos.sequence(t)][:i]) for t in range(len(pos)) for i in range(pos.lengths[t] + 1)}
    for j in range(len(neg)):
        s = steps[neg.sequence(j)]
        d = int(neg.deviation[j])
        assert tuple(s[:d]) in real and tuple(s[: d + 1]) not in real
    assert np.array_equal(neg.deviation, neg.synthesis_deviation)


def test_mix_seeded_and_roundtrip(table, truth, tmp_path):
    a, _ = build_split_set(table.meta, "train", {"uniform": 1, "order": 2}, 1.0, seed=3, swap_prob=0.5)
    b, _ = build_split_set(table.meta, "train", {"uniform": 1, "order": 2}, 1.0, seed=3, swap_prob=0.5)
    c, _ = build_split_set(table.meta, "train", {"uniform": 1, "order": 2}, 1.0, seed=4, swap_prob=0.5)
    assert np.array_equal(a.rows, b.rows) and np.array_equal(a.deviation, b.deviation)
    assert not np.array_equal(a.rows, c.rows)
    fam = a.families()
    assert set(np.unique(fam)) == {-1, 0, 2}
    assert 1.2 < (fam == 2).sum() / max(1, (fam == 0).sum()) < 3.0  # weights 2 : 1
    write_sequences(tmp_path / "s.parquet", a)
    back = read_sequences(tmp_path / "s.parquet")
    assert np.array_equal(back.family, fam) and np.array_equal(back.synthesis_deviation, a.synthesis_deviations())


def test_bad_families_and_weights():
    with pytest.raises(LatmosConfigError, match="unknown negative family 'swap'"):
        check_weights({"swap": 1.0})
    for bad in (-1.0, float("nan"), "x", True):
        with pytest.raises(LatmosConfigError, match="augment.families.order: weight"):
            check_weights({"order": bad})
    with pytest.raises(LatmosConfigError, match="every weight is 0"):
        check_weights({"order": 0})
    with pytest.raises(LatmosConfigError, match="augment.families.*unknown negative family 'nope'"):
        load_config("demo", ["augment.families.nope=1.0"])
    with pytest.raises(LatmosConfigError, match="eval_families.*unknown negative family 'oops'"):
        load_config("demo", ["augment.eval_families=[order,oops]"])
    with pytest.raises(LatmosConfigError, match="augment.families.skip: weight"):
        load_config("demo", ["augment.families.skip=-2"])


def test_short_takes_counted():
    meta = pd.DataFrame({"take_uid": ["a", "b", "b", "c", "c", "c"], "split": "val", "start_time": [0, 0, 1, 0, 1, 2],
                         "step_unique_id": [1, 1, 2, 1, 2, 3], "scenario": "s", "is_essential": True})
    pos = take_sequences(meta, "val")
    for family, short in (("order", 1), ("skip", 1), ("repeat", 0)):
        st = FamilyStats()
        family_negatives(meta, pos, family, 1.0, seed=0, stats=st)
        assert st.takes_too_short == short


def test_truth_required_but_absent(tiny_table, tmp_path):
    with pytest.raises(LatmosDataError, match="no ground truth"):
        augment_stage(tiny_table, tmp_path / "aug", labels="truth", truth_root=tmp_path)


def test_label_noise_by_hand():
    n = label_noise(np.array([4, 4]), np.array([1, 2]), np.array([1, -1]))
    assert n["valid_negatives"] == 0.5 and n["step_label_noise"] == pytest.approx(2 / 8)


def test_neg_tail_cuts_negatives_after_their_first_wrong_step(table, truth):
    full, _ = build_split_set(table.meta, "train", ALL, 1.0, 5, truth)
    cut, _ = build_split_set(table.meta, "train", ALL, 1.0, 5, truth, neg_tail=2)
    assert np.array_equal(cut.deviation, full.deviation) and np.array_equal(cut.take, full.take)
    for j in range(len(full)):
        a, b, d = full.sequence(j), cut.sequence(j), int(full.deviation[j])
        want = a if d < 0 else a[: d + 3]
        assert np.array_equal(b, want), j
    assert cut.lengths.sum() < full.lengths.sum()
    with pytest.raises(LatmosConfigError, match="augment.neg_tail"):
        build_split_set(table.meta, "train", ALL, 1.0, 5, truth, neg_tail=-1)
    with pytest.raises(LatmosConfigError, match="augment.neg_tail"):
        load_config("demo", ["augment.neg_tail=-2"])
