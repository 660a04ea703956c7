"""Acceptance training with Lightning (paper eq. 2): per-step cross-entropy on accept/reject.

:class:`AcceptanceModule` owns the loss and one set of torchmetrics per stage (step accuracy,
sequence accuracy, AUROC). :func:`fit_acceptance` is the stage function: it builds the Trainer
(checkpointing and early stopping on a *validation* metric, CSV logger, any Lightning strategy —
DDP works unchanged), trains, reloads the best checkpoint and writes the model with
``save_pretrained``. ``ckpt_path`` resumes an interrupted run from a Lightning checkpoint.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import lightning as L
import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torchmetrics import MeanMetric, MetricCollection
from torchmetrics.classification import BinaryAccuracy, BinaryAUROC

from pipeline.core.errors import LatmosConfigError
from pipeline.core.io import atomic_path, atomic_write_json
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.core.optim import lr_factor
from pipeline.job.augment import SequenceSet
from pipeline.job.datamodule import IGNORE, SequenceDataModule

__all__ = ["TrainConfig", "TrainResult", "AcceptanceModule", "fit_acceptance"]


@dataclass
class TrainConfig:
    """Optimisation and Trainer settings of the acceptance stage."""

    max_epochs: int = 40
    batch_size: int = 64
    lr: float = 1e-3
    weight_decay: float = 0.01
    warmup_steps: int = 100
    gradient_clip: float = 1.0
    patience: int = 6
    monitor: str = "val/loss"
    accelerator: str = "auto"
    devices: int | str = 1
    strategy: str = "auto"
    precision: str = "32-true"
    num_workers: int = 0
    log_every_n_steps: int = 10
    deterministic: bool = True
    resample_negatives: bool = True  # fresh training negatives every epoch (validation stays fixed)
    feature_noise: float = 0.0  # training only: add N(0, (feature_noise * per-dim std)^2) to observations


@dataclass
class TrainResult:
    """What the acceptance stage produced."""

    model_dir: Path
    best_checkpoint: Path | None
    val_metrics: dict[str, float]
    epochs: int
    seconds: float
    train_sequences_per_second: float
    log_dir: Path
    extra: dict[str, Any] = field(default_factory=dict)


def _stage_metrics(prefix: str, auroc: bool = True) -> MetricCollection:
    metrics = {"step_accuracy": BinaryAccuracy()}
    if auroc:  # exact AUROC keeps every prediction: validation only
        metrics["auroc"] = BinaryAUROC()
    return MetricCollection(metrics, prefix=f"{prefix}/")


class AcceptanceModule(L.LightningModule):
    """LightningModule around a :class:`TaskModel` trained on accept/reject labels per prefix.

    Args:
        model_config: the TaskModel architecture (a dict of :class:`TaskModelConfig` fields, so
            checkpoints hold plain data).
        lr, weight_decay, warmup_steps: AdamW with linear warm-up then cosine decay.
        total_steps: optimiser steps of the whole run (for the schedule).
    """

    def __init__(self, model_config: dict[str, Any], lr: float = 1e-3, weight_decay: float = 0.01,
                 warmup_steps: int = 100, total_steps: int = 1000, feature_noise: float = 0.0,
                 feature_std: list[float] | None = None) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["feature_std"])
        dim = int(TaskModelConfig.from_dict(model_config).obs_shape[-1])
        self.register_buffer("feature_std", torch.tensor(feature_std if feature_std is not None else [1.0] * dim))
        self.model = TaskModel(TaskModelConfig.from_dict(model_config))
        self.train_metrics = _stage_metrics("train", auroc=False)
        self.val_metrics = _stage_metrics("val")
        self.val_seq_acc = MeanMetric()

    def _shared(self, batch: dict[str, torch.Tensor]):
        out = self.model(batch["obs"], batch["mask"])
        logits = out.accept_logits
        loss = F.cross_entropy(logits.reshape(-1, 2), batch["accept"].reshape(-1), ignore_index=IGNORE)
        return out, loss

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        if self.hparams.feature_noise > 0 and batch["obs"].dim() == 3:
            noise = torch.randn_like(batch["obs"]) * (self.hparams.feature_noise * self.feature_std)
            batch = {**batch, "obs": batch["obs"] + noise * batch["mask"][..., None]}
        out, loss = self._shared(batch)
        m = batch["mask"]
        self.train_metrics.update(out.p_accept.detach()[m], batch["accept"][m])
        self.log("train/loss", loss, on_step=True, on_epoch=True, batch_size=int(m.sum()), sync_dist=True)
        return loss

    def on_train_epoch_end(self) -> None:
        self.log_dict(self.train_metrics.compute(), sync_dist=False)
        self.train_metrics.reset()

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        out, loss = self._shared(batch)
        m = batch["mask"]
        p = out.p_accept
        self.val_metrics.update(p[m], batch["accept"][m])
        correct = ((p > 0.5).long() == batch["accept"]) | ~m
        self.val_seq_acc.update(correct.all(dim=1).float())
        self.log("val/loss", loss, on_epoch=True, batch_size=int(m.sum()), sync_dist=True)

    def on_validation_epoch_end(self) -> None:
        self.log_dict(self.val_metrics.compute())
        self.log("val/sequence_accuracy", self.val_seq_acc.compute())
        self.val_metrics.reset()
        self.val_seq_acc.reset()

    def configure_optimizers(self):
        hp = self.hparams
        opt = torch.optim.AdamW(self.parameters(), lr=hp.lr, weight_decay=hp.weight_decay)

        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, hp.total_steps, hp.warmup_steps))
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "step"}}


def _merge_resumed_log(log_csv: Path, previous: pd.DataFrame) -> None:
    """Lightning's CSVLogger rewrites metrics.csv on resume; put the epochs before the resume back."""
    new = pd.read_csv(log_csv) if log_csv.is_file() else previous.iloc[:0]
    start = new["epoch"].min() if len(new) else np.inf
    merged = pd.concat([previous[previous["epoch"] < start], new], ignore_index=True)
    with atomic_path(log_csv) as tmp:
        merged.to_csv(tmp, index=False)


def train_feature_std(embeddings: np.ndarray, train: SequenceSet) -> list[float]:
    """Per-dimension std of the segments that the training sequences use — the scale of
    ``feature_noise``. Only training rows count (no statistics of validation or test rows), each
    segment once however many sequences reuse it."""
    return embeddings[np.unique(train.rows)].std(axis=0).astype(np.float64).tolist()


def fit_acceptance(embeddings: np.ndarray, train: SequenceSet, val: SequenceSet, model_config: TaskModelConfig,
                   config: TrainConfig, out_dir: str | Path, seed: int = 0, ckpt_path: str | Path | None = None,
                   progress: bool = True, resample_train: Callable[[int], SequenceSet] | None = None) -> TrainResult:
    """Train the acceptance model and write it to ``out_dir/model`` (``save_pretrained``).

    Args:
        embeddings: ``float32 [N, D]`` segment embeddings; sequences index into it.
        train, val: sequence sets (positives + synthesized negatives) of the train and val splits.
        model_config: architecture; ``obs_shape`` must be ``[D]``.
        config: optimisation / Trainer settings.
        out_dir: stage directory: ``checkpoints/``, ``logs/`` (CSV), ``model/``, ``train_summary.json``.
        seed: seeds Lightning, torch, numpy and the batch order.
        ckpt_path: a Lightning checkpoint to resume from (``out_dir/checkpoints/last.ckpt``).
        progress: show Lightning's progress bar.
        resample_train: ``epoch -> SequenceSet`` drawing fresh training negatives for epochs ≥ 1
            (used when ``config.resample_negatives``); ``train`` serves epoch 0.

    Returns:
        :class:`TrainResult` (on every rank; only rank 0 writes the model).
    """
    if list(model_config.obs_shape) != [int(embeddings.shape[1])]:
        raise LatmosConfigError(f"model obs_shape {model_config.obs_shape} does not match embedding dim {embeddings.shape[1]}")
    if len(train) == 0 or len(val) == 0:
        raise LatmosConfigError("training needs non-empty train and val sequence sets")
    out_dir = Path(out_dir)
    L.seed_everything(seed, workers=True, verbose=False)
    resample = resample_train if config.resample_negatives else None
    dm = SequenceDataModule(embeddings, train, val, config.batch_size, seed, config.num_workers, resample)
    world = config.devices if isinstance(config.devices, int) else 1
    steps_per_epoch = math.ceil(math.ceil(len(train) / config.batch_size) / max(1, world))
    feature_std = train_feature_std(embeddings, train) if config.feature_noise > 0 else None
    module = AcceptanceModule(model_config.__dict__ | {"meta": dict(model_config.meta)}, config.lr,
                              config.weight_decay, config.warmup_steps, steps_per_epoch * config.max_epochs,
                              config.feature_noise, feature_std)
    ckpt_cb = ModelCheckpoint(dirpath=out_dir / "checkpoints", filename="best", monitor=config.monitor,
                              mode="min" if config.monitor.endswith("loss") else "max", save_last=True)
    early = EarlyStopping(monitor=config.monitor, mode=ckpt_cb.mode, patience=config.patience)
    logger = CSVLogger(out_dir, name="logs", version="")
    trainer = L.Trainer(max_epochs=config.max_epochs, accelerator=config.accelerator, devices=config.devices,
                        strategy=config.strategy, precision=config.precision, logger=logger,
                        callbacks=[ckpt_cb, early], gradient_clip_val=config.gradient_clip,
                        log_every_n_steps=config.log_every_n_steps, deterministic=config.deterministic,
                        enable_progress_bar=progress, enable_model_summary=False, use_distributed_sampler=False,
                        default_root_dir=out_dir, num_sanity_val_steps=0,
                        reload_dataloaders_every_n_epochs=1 if resample else 0)
    log_csv = out_dir / "logs" / "metrics.csv"
    previous = pd.read_csv(log_csv) if ckpt_path and log_csv.is_file() else None
    t0 = time.perf_counter()
    trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt_path) if ckpt_path else None)
    fit_seconds = time.perf_counter() - t0
    if previous is not None and trainer.is_global_zero:
        _merge_resumed_log(log_csv, previous)
    best = Path(ckpt_cb.best_model_path) if ckpt_cb.best_model_path else None
    # Final validation of the best weights, outside the training logger (so curves stay per epoch).
    evaluator = L.Trainer(accelerator=config.accelerator, devices=config.devices, strategy=config.strategy,
                          precision=config.precision, logger=False, enable_progress_bar=False,
                          enable_model_summary=False, use_distributed_sampler=False, default_root_dir=out_dir)
    final = evaluator.validate(module, datamodule=dm, ckpt_path=str(best) if best else None, verbose=False)[0]
    metrics = {k: float(v) for k, v in final.items()}
    epochs_run = trainer.current_epoch
    seq_per_s = len(train) * max(1, epochs_run) / max(fit_seconds, 1e-9)
    model_dir = out_dir / "model"
    if trainer.is_global_zero:
        module.model.save_pretrained(model_dir)
        atomic_write_json(out_dir / "train_summary.json", {
            "val": metrics, "epochs": epochs_run, "fit_seconds": round(fit_seconds, 2),
            "train_sequences": len(train), "val_sequences": len(val),
            "train_sequences_per_second": round(seq_per_s, 1), "best_checkpoint": str(best) if best else None,
            "parameters": module.model.num_parameters(), "config": asdict(config), "seed": seed})
    return TrainResult(model_dir, best, metrics, epochs_run, fit_seconds, seq_per_s, out_dir / "logs")
