"""The batch collate and the length-bucketed sampler: contents, padding, seeded order."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.core.errors import LatmosConfigError
from pipeline.job.datamodule import IGNORE, BucketBatchSampler, collate_sequences
from pipeline.job.train import TrainConfig, _check_trainer_config


def test_collate_matches_per_item_padding():
    """The vectorised collate equals padding every item by hand (rows, labels, zeroed padding)."""
    rng = np.random.default_rng(0)
    emb = torch.from_numpy(rng.standard_normal((30, 5)).astype(np.float32))
    items = [(j, rng.integers(0, 30, n), dev) for j, (n, dev) in enumerate([(4, -1), (1, 0), (6, 2), (3, -1), (6, 5)])]
    batch = collate_sequences(emb)(items)
    t = max(len(r) for _, r, _ in items)
    assert batch["obs"].shape == (5, t, 5) and batch["n_real"] == sum(len(r) for _, r, _ in items)
    for i, (j, r, dev) in enumerate(items):
        n = len(r)
        assert torch.equal(batch["obs"][i, :n], emb[torch.from_numpy(r)])
        assert not batch["obs"][i, n:].any() and not batch["mask"][i, n:].any() and batch["mask"][i, :n].all()
        assert batch["rows"][i, :n].tolist() == r.tolist() and (batch["rows"][i, n:] == -1).all()
        want = [1 if dev < 0 or k < dev else 0 for k in range(n)] + [IGNORE] * (t - n)
        assert batch["accept"][i].tolist() == want and int(batch["seq"][i]) == j


def test_buckets_are_seeded_and_keep_padding_small():
    lengths = np.random.default_rng(1).integers(1, 40, 500)

    def batches(seed, epoch):
        s = BucketBatchSampler(lengths, 16, shuffle=True, seed=seed, num_replicas=1, rank=0)
        s.set_epoch(epoch)
        return list(s)

    a = batches(3, 2)
    assert a == batches(3, 2) and a != batches(3, 1) and a != batches(4, 2)
    assert sorted(i for b in a for i in b) == list(range(500))
    padded = sum(len(b) * lengths[b].max() for b in a)
    assert padded <= 1.1 * lengths.sum()  # random batches of 16 would pad to ~1.9x here


def test_threads_setting_is_checked():
    for bad in (0, 1.5, "2"):
        with pytest.raises(LatmosConfigError, match="train.threads"):
            _check_trainer_config(TrainConfig(threads=bad))
    _check_trainer_config(TrainConfig(threads=None))


def test_collate_gathers_row_labels_for_the_step_head():
    emb = torch.zeros(6, 2)
    labels = np.array([3, -1, 0, 2, 1, 4])  # row 1 unlabelled
    batch = collate_sequences(emb, labels)([(0, np.array([5, 1, 2]), -1), (1, np.array([3]), 0)])
    assert batch["step"].tolist() == [[4, IGNORE, 0], [2, IGNORE, IGNORE]]
    assert "step" not in collate_sequences(emb)([(0, np.array([5]), -1)])


def test_step_loss_weight_is_checked():
    with pytest.raises(LatmosConfigError, match="train.step_loss_weight"):
        _check_trainer_config(TrainConfig(step_loss_weight=-1.0))


def test_checkpoint_configs_compare_through_the_dataclass(tmp_path):
    """A checkpoint written before a TaskModelConfig field existed compares equal with its default."""
    from pipeline.job.train import _config_fields

    old = {"obs_shape": [4], "hidden_dim": 8, "num_layers": 1, "num_heads": 2}
    assert _config_fields(old, tmp_path) == _config_fields({**old, "step_classes": 0}, tmp_path)
    assert _config_fields(old, tmp_path) != _config_fields({**old, "step_classes": 3}, tmp_path)
