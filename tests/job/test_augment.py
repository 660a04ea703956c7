"""Negative synthesis: labels, kept prefixes, real deviations, no train/val leakage, determinism."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.errors import LatmosConfigError
from pipeline.core.negatives import step_labels
from pipeline.egoexo.store import read_segment_table
from pipeline.job.augment import read_sequences, synthesize, take_sequences, write_sequences


@pytest.fixture(scope="module")
def table(tiny_table):
    return read_segment_table(tiny_table)


def test_positives_are_takes_in_time_order(table):
    pos = take_sequences(table.meta, "train")
    m = table.meta
    for j in range(len(pos)):
        rows = pos.sequence(j)
        assert (m["take_uid"].iloc[rows] == pos.take_uids[pos.take[j]]).all()
        assert np.all(np.diff(m["start_time"].to_numpy()[rows]) >= 0)
    assert len(np.unique(pos.rows)) == len(pos.rows) == (m["split"] == "train").sum()


@pytest.mark.parametrize("mode", ["uniform", "scenario"])
def test_negatives(table, mode):
    m = table.meta
    k = 2
    s = synthesize(m, "val", k=k, mode=mode, seed=5)
    pos = take_sequences(m, "val")
    steps = m["step_unique_id"].to_numpy(dtype=np.int64)
    split = m["split"].to_numpy()
    # no leakage: every row of every val sequence is a val row
    assert (split[s.rows] == "val").all()
    n_pos = len(pos)
    assert (s.deviation[:n_pos] == -1).all()
    assert len(s) == n_pos + k * pos.lengths.sum()
    real_prefixes = {tuple(steps[pos.sequence(j)][:i]) for j in range(n_pos) for i in range(pos.lengths[j] + 1)}
    for j in range(n_pos, len(s)):
        take = s.take[j]
        orig = pos.sequence(take)
        seq = s.sequence(j)
        i = s.deviation[j]
        assert len(seq) == len(orig)
        assert np.array_equal(seq[:i], orig[:i])  # the kept prefix is exactly the real one (bug #16)
        assert tuple(steps[seq[: i + 1]]) not in real_prefixes  # the first replaced step really deviates (#18)
        if mode == "scenario":
            scen = m["scenario"].iloc[orig[0]]
            scen_steps = set(steps[(m["scenario"] == scen).to_numpy() & (split == "val")])
            assert set(steps[seq[i:]]) <= scen_steps  # steps of the take's own scenario (shared ones included)
    y = step_labels(s.lengths, s.deviation)
    for j in (0, n_pos, len(s) - 1):
        lab = y[s.offsets[j]: s.offsets[j + 1]]
        expect = np.ones(s.lengths[j]) if s.deviation[j] < 0 else (np.arange(s.lengths[j]) < s.deviation[j])
        assert np.array_equal(lab, expect.astype(int))


def test_deterministic_and_roundtrip(table, tmp_path):
    a = synthesize(table.meta, "train", k=1, seed=1)
    b = synthesize(table.meta, "train", k=1, seed=1)
    c = synthesize(table.meta, "train", k=1, seed=2)
    assert np.array_equal(a.rows, b.rows) and not np.array_equal(a.rows, c.rows)
    write_sequences(tmp_path / "s.parquet", a)
    r = read_sequences(tmp_path / "s.parquet")
    assert np.array_equal(r.rows, a.rows) and np.array_equal(r.offsets, a.offsets)
    assert np.array_equal(r.deviation, a.deviation)
    assert list(r.take_uids[r.take]) == list(a.take_uids[a.take])
    df = a.to_frame()
    assert list(df.columns) == ["sequence_id", "take_uid", "split", "deviation", "rows"]


def test_bad_arguments(table):
    with pytest.raises(LatmosConfigError):
        synthesize(table.meta, "val", mode="nope")
    with pytest.raises(Exception, match="no segments"):
        synthesize(table.meta, "test")


def test_instance_swapping_keeps_steps_and_split(table):
    m = table.meta
    steps = m["step_unique_id"].to_numpy(dtype=np.int64)
    plain = synthesize(m, "train", k=1, seed=3)
    swapped = synthesize(m, "train", k=1, seed=3, swap_prob=0.5)
    assert np.array_equal(plain.offsets, swapped.offsets) and np.array_equal(plain.deviation, swapped.deviation)
    real = step_labels(plain.lengths, plain.deviation).astype(bool)
    assert np.array_equal(steps[plain.rows[real]], steps[swapped.rows[real]])  # same steps before the deviation
    assert (plain.rows[real] != swapped.rows[real]).mean() > 0.2  # but other instances
    assert (m["split"].to_numpy()[swapped.rows] == "train").all()
    with pytest.raises(LatmosConfigError):
        synthesize(m, "train", swap_prob=1.5)


def test_feature_noise_scale_uses_training_rows_only():
    from pipeline.job.augment import SequenceSet
    from pipeline.job.train import train_feature_std

    emb = np.zeros((6, 2), dtype=np.float32)
    emb[[0, 1, 2], 0] = [0.0, 1.0, 2.0]  # rows the training sequences use
    emb[[3, 4, 5]] = 1e6  # validation / test rows: must not move the scale
    # rows 0 and 1 are reused by two sequences; each segment still counts once
    train = SequenceSet(rows=np.array([0, 1, 0, 1, 2]), offsets=np.array([0, 2, 5]), deviation=np.array([-1, -1]),
                        take=np.array([0, 0]), take_uids=np.array(["t"]), split="train")
    assert np.allclose(train_feature_std(emb, train), [np.std([0.0, 1.0, 2.0]), 0.0])


def test_prefix_hashes_agree_across_layouts_and_count():
    """The flat (negative synthesis) and the right-padded (automata ``next`` posterior) prefix hashes
    are one hash, and ``_hash_counter`` counts occurrences of it."""
    from pipeline.core.negatives import _extend_hash, _hash_counter, _padded_prefix_hashes, _prefix_hashes

    rows = [[0, 1, 2], [0, 1], [], [2, 0, 0, 1]]
    lengths = np.array([len(r) for r in rows])
    flat = _prefix_hashes(np.concatenate([np.array(r, int) for r in rows]), np.concatenate([[0], np.cumsum(lengths)]))
    padded = np.full((len(rows), 4), -1)
    for i, r in enumerate(rows):
        padded[i, :len(r)] = r
    h = _padded_prefix_hashes(padded)
    assert h.shape == (4, 5) and np.array_equal(flat, h[np.arange(5)[None, :] <= lengths[:, None]])
    full = [0, 1, 3]  # the rows with at least two steps: their 1-step prefix extended by the second step
    assert np.array_equal(_extend_hash(h[full, 1], padded[full, 1]), h[full, 2])
    count = _hash_counter(flat)
    assert count(h[:, 0]).tolist() == [4, 4, 4, 4]  # the empty prefix, once per row
    assert count(h[0, 2]) == 2 and count(h[0, 3]) == 1 and count(h[3, 2]) == 1
    assert count(_extend_hash(h[:1, 1], np.array([0]))).tolist() == [0]  # (0, 0) starts no row
    assert _hash_counter(flat[:0])(h[:, 0]).tolist() == [0, 0, 0, 0]


def test_continuation_counts_by_hand():
    """For each prefix a row continues: how many rows of ``within`` continue it, and with which id."""
    from pipeline.core.negatives import continuation_counts

    walks = np.array([[0, 1, -1], [0, 1, 2], [0, 2, -1], [1, -1, -1]])
    n, c = continuation_counts(walks, 3)
    assert n.tolist() == [[4, 3, 0], [4, 3, 1], [4, 3, 0], [4, 0, 0]]  # 0 past a row's end
    assert c[0, 0].tolist() == [3, 1, 0] and c[0, 1].tolist() == [0, 2, 1] and c[1, 2].tolist() == [0, 0, 1]
    assert c[3, 1].tolist() == [0, 0, 0] and c.shape == (4, 3, 3)
    seqs = np.array([[3, 0, -1], [0, 0, -1]])  # against other rows: prefix (3) and (0, 0) start no walk
    n2, c2 = continuation_counts(seqs, 4, within=walks)
    assert n2.tolist() == [[4, 0, 0], [4, 3, 0]] and c2[1, 1].tolist() == [0, 2, 1, 0]
    assert c2[0, 0].tolist() == [3, 1, 0, 0]
    # one id per prefix (the sequences' own): the matching column of the full counts, memory N x T
    n3, own = continuation_counts(seqs, 4, within=walks, values=seqs)
    assert np.array_equal(n3, n2) and own.tolist() == [[0, 0, 0], [3, 0, 0]]
    assert continuation_counts(walks[:, :2], 3, within=walks)[0].tolist() == [[4, 3], [4, 3], [4, 3], [4, 0]]  # widths differ
    for args, msg in (((walks[0], 3), "2-D integer id array"), ((walks, 0), "n_values must be an integer >= 1"),
                      ((walks, 2), "ids outside 0..1"), ((np.array([[0, -1, 1]]), 3), "padding before an id"),
                      ((walks.astype(float), 3), "2-D integer id array")):
        with pytest.raises(LatmosConfigError, match=msg):
            continuation_counts(*args)
    with pytest.raises(LatmosConfigError, match="values"):
        continuation_counts(walks, 3, values=walks[:, :2])
