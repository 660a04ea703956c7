"""LightningDataModule for sequence training: gathers embeddings by index, pads, masks, buckets.

The embeddings live once in memory (a ``float32 [N, D]`` tensor from the segment table); every
sequence is a list of row indices (:class:`pipeline.job.augment.SequenceSet`), so negatives cost no
copies. Batches are built by :class:`BucketBatchSampler`: sequences are grouped by length so
padding stays small, the batch order is shuffled per epoch (seeded), and under DDP every rank gets a
disjoint share of the batches — training pads the batch list by repeating a few batches so all
ranks step together; validation never duplicates a sequence, so metrics synchronised across ranks
(torchmetrics) are exact.

A batch is a dict::

    obs    float32 [B, T, D]   embeddings, zero-padded
    mask   bool    [B, T]      True on real steps
    accept int64   [B, T]      1 before the deviation, 0 from it on, -100 on padding
    rows   int64   [B, T]      segment-table rows, -1 on padding
    step   int64   [B, T]      key-step class of each row, -100 on padding and unlabelled rows
                               (only with ``row_labels``; ``n_step`` counts the labelled ones)
    seq    int64   [B]         sequence index in its set
    n_real int                 real steps in the batch (a Python int: no device sync to read it)
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from typing import Any

import lightning as L
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, Sampler

from pipeline.job.augment import SequenceSet

__all__ = ["as_tensor_readonly", "SequenceDataset", "BucketBatchSampler", "SequenceDataModule", "collate_sequences", "IGNORE"]

IGNORE = -100


def as_tensor_readonly(x: np.ndarray | torch.Tensor) -> torch.Tensor:
    """A float32 tensor sharing memory with ``x`` (Arrow gives read-only arrays; we never write)."""
    if isinstance(x, torch.Tensor):
        return x.float()
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="The given NumPy array is not writable")
        return torch.as_tensor(np.asarray(x, dtype=np.float32))


class SequenceDataset(Dataset):
    """Index-only dataset over a :class:`SequenceSet`; items are ``(seq index, rows, deviation)``."""

    def __init__(self, seqs: SequenceSet) -> None:
        self.seqs = seqs

    def __len__(self) -> int:
        return len(self.seqs)

    def __getitem__(self, j: int) -> tuple[int, np.ndarray, int]:
        return j, self.seqs.sequence(j), int(self.seqs.deviation[j])


class collate_sequences:  # noqa: N801 - used like a function
    """Collate ``(j, rows, deviation)`` items into a padded batch, gathering ``embeddings`` (and the
    rows' key-step classes from ``row_labels``, ``int64 [N]`` with -1 for unlabelled rows)."""

    def __init__(self, embeddings: torch.Tensor, row_labels: np.ndarray | None = None) -> None:
        self.embeddings = embeddings
        self.row_labels = None if row_labels is None else np.where(np.asarray(row_labels) < 0, IGNORE,
                                                                   np.asarray(row_labels, dtype=np.int64))

    def __call__(self, items: list[tuple[int, np.ndarray, int]]) -> dict[str, Any]:
        """Vectorised over the batch (no per-item tensor work: a batch of 4096 collates in one
        gather); ``n_real`` is the number of real steps as a Python int, so the training step can
        weight its logged loss without a device-to-host sync."""
        lens = np.fromiter((len(r) for _, r, _ in items), dtype=np.int64, count=len(items))
        dev = np.fromiter((d for _, _, d in items), dtype=np.int64, count=len(items))
        pos = np.arange(int(lens.max()))
        mask = pos[None, :] < lens[:, None]
        rows = np.full(mask.shape, -1, dtype=np.int64)
        flat = np.concatenate([np.asarray(r, dtype=np.int64) for _, r, _ in items])
        rows[mask] = flat  # row-major order of the mask = the items' rows one after another
        label = ((dev[:, None] < 0) | (pos[None, :] < dev[:, None])).astype(np.int64)
        accept = np.where(mask, label, IGNORE)
        mask_t = torch.from_numpy(mask)
        obs = self.embeddings.new_zeros(*mask.shape, self.embeddings.shape[1])
        obs[mask_t] = self.embeddings[torch.from_numpy(flat)]
        batch = {"obs": obs, "mask": mask_t, "accept": torch.from_numpy(accept), "rows": torch.from_numpy(rows),
                 "seq": torch.tensor([j for j, _, _ in items], dtype=torch.long), "n_real": int(lens.sum())}
        if self.row_labels is not None:
            step = np.where(mask, self.row_labels[np.maximum(rows, 0)], IGNORE)
            batch["step"], batch["n_step"] = torch.from_numpy(step), int((step != IGNORE).sum())
        return batch


class BucketBatchSampler(Sampler[list[int]]):
    """Length-bucketed batches, shuffled per epoch, split across DDP ranks.

    Args:
        lengths: sequence lengths.
        batch_size: sequences per batch.
        shuffle: shuffle sequences within buckets and the batch order (per epoch, seeded).
        seed: base seed; epoch ``e`` uses ``seed + e``.
        pad_to_equal: repeat batches so every rank gets the same count (training under DDP).
        num_replicas, rank: DDP world; read from ``torch.distributed`` when None.
    """

    def __init__(self, lengths: np.ndarray, batch_size: int, shuffle: bool, seed: int = 0,
                 pad_to_equal: bool = True, num_replicas: int | None = None, rank: int | None = None) -> None:
        self.lengths = np.asarray(lengths)
        self.batch_size, self.shuffle, self.seed, self.pad = batch_size, shuffle, seed, pad_to_equal
        dist = torch.distributed
        initialized = dist.is_available() and dist.is_initialized()
        self.num_replicas = num_replicas if num_replicas is not None else (dist.get_world_size() if initialized else 1)
        self.rank = rank if rank is not None else (dist.get_rank() if initialized else 0)
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def _all_batches(self) -> list[list[int]]:
        rng = np.random.default_rng(self.seed + self.epoch)
        idx = np.arange(len(self.lengths))
        if self.shuffle:
            idx = rng.permutation(idx)
        idx = idx[np.argsort(self.lengths[idx], kind="stable")]  # group by length, random within length
        batches = [idx[i: i + self.batch_size].tolist() for i in range(0, len(idx), self.batch_size)]
        if self.shuffle:
            batches = [batches[i] for i in rng.permutation(len(batches))]
        return batches

    def __iter__(self) -> Iterator[list[int]]:
        # Lightning does not call set_epoch on custom batch samplers; track epochs ourselves.
        batches = self._all_batches()
        self.epoch += 1
        if self.num_replicas > 1:
            if self.pad:
                per = math.ceil(len(batches) / self.num_replicas)
                batches = batches + batches[: per * self.num_replicas - len(batches)]
            batches = batches[self.rank:: self.num_replicas]
        yield from batches

    def __len__(self) -> int:
        n = math.ceil(len(self.lengths) / self.batch_size)
        if self.num_replicas > 1:
            if self.pad:
                return math.ceil(n / self.num_replicas)
            return len(range(self.rank, n, self.num_replicas))
        return n


class SequenceDataModule(L.LightningDataModule):
    """Owns the embeddings and the train/val sequence sets.

    Args:
        embeddings: ``float32 [N, D]`` segment embeddings (the segment table's).
        train, val: sequence sets (indices into ``embeddings``).
        batch_size: sequences per batch.
        seed: seed of the batch order.
        num_workers: DataLoader workers (0 = in-process; gathering is cheap).
        row_labels: optional key-step class per embedding row (-1: none), for the step head's loss.
    """

    def __init__(self, embeddings: np.ndarray | torch.Tensor, train: SequenceSet, val: SequenceSet,
                 batch_size: int = 64, seed: int = 0, num_workers: int = 0,
                 resample_train: Callable[[int], SequenceSet] | None = None,
                 row_labels: np.ndarray | None = None) -> None:
        super().__init__()
        self.embeddings = as_tensor_readonly(embeddings)
        self.row_labels = row_labels
        self.train_set, self.val_set = train, val
        self.batch_size, self.seed, self.num_workers = batch_size, seed, num_workers
        self.resample_train = resample_train

    def _loader(self, seqs: SequenceSet, train: bool, epoch: int = 0) -> DataLoader:
        sampler = BucketBatchSampler(seqs.lengths, self.batch_size if train else self.batch_size * 2, shuffle=train,
                                     seed=self.seed + 7919 * epoch, pad_to_equal=train)
        return DataLoader(SequenceDataset(seqs), batch_sampler=sampler,
                          collate_fn=collate_sequences(self.embeddings, self.row_labels),
                          num_workers=self.num_workers, persistent_workers=False)

    def train_dataloader(self) -> DataLoader:
        """Epoch 0 uses the augment stage's training set; with ``resample_train`` every later epoch
        draws fresh negatives, seeded by the epoch. The Trainer rebuilds this loader every epoch
        (``reload_dataloaders_every_n_epochs=1``), so the batch order and the negatives are functions
        of the epoch alone and a resumed run sees the data of an uninterrupted one."""
        epoch = self.trainer.current_epoch if self.trainer is not None else 0
        seqs = self.train_set if self.resample_train is None or epoch == 0 else self.resample_train(epoch)
        return self._loader(seqs, train=True, epoch=epoch)

    def val_dataloader(self) -> DataLoader:
        return self._loader(self.val_set, train=False)

    def predict_loader(self, seqs: SequenceSet) -> DataLoader:
        """Ordered, unshuffled, single-process loader for inference over ``seqs``."""
        sampler = BucketBatchSampler(seqs.lengths, self.batch_size * 2, shuffle=False, pad_to_equal=False,
                                     num_replicas=1, rank=0)
        return DataLoader(SequenceDataset(seqs), batch_sampler=sampler, collate_fn=collate_sequences(self.embeddings))
