"""Acceptance training with Lightning (paper eq. 2): per-step cross-entropy on accept/reject.

:class:`AcceptanceModule` owns the loss and one set of torchmetrics per stage (step accuracy,
sequence accuracy, AUROC). :func:`fit_acceptance` is the stage function: it builds the Trainer
(checkpointing and early stopping on a *validation* metric, CSV logger, any Lightning strategy —
DDP works unchanged), trains, reloads the best checkpoint and writes the model with
``save_pretrained``. ``ckpt_path`` resumes an interrupted run from a Lightning checkpoint.
"""

from __future__ import annotations

import math
import random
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
from lightning.fabric.utilities.exceptions import MisconfigurationException
from lightning.pytorch.accelerators import CPUAccelerator
from lightning.pytorch.callbacks import EarlyStopping, ModelCheckpoint
from lightning.pytorch.loggers import CSVLogger
from torchmetrics import MeanMetric, MetricCollection
from torchmetrics.classification import BinaryAccuracy, BinaryAUROC

from pipeline.core.errors import LatmosConfigError, LatmosModelError, require_int, require_real
from pipeline.core.io import atomic_path, atomic_write_json
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.core.optim import lr_factor
from pipeline.job.augment import SequenceSet
from pipeline.job.datamodule import IGNORE, SequenceDataModule

__all__ = ["TrainConfig", "TrainResult", "AcceptanceModule", "fit_acceptance", "check_checkpoint", "RNGStateCallback"]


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
    # epochs the LR schedule spans (None: max_epochs). Training in parts (2 epochs, then resumed to
    # 4) equals one 4-epoch run only when the first part already used the 4-epoch schedule.
    schedule_epochs: int | None = None
    # torch intra-op threads while training on the CPU (None: torch's default, one per core). 1 suits
    # the small models here: threading 10^5-element ops costs more than it gains, most of all on a
    # shared machine; raise it for wide models (H >= 512) on an idle multi-core CPU.
    threads: int | None = 1
    # weight of the step head's cross-entropy (key-step class of every segment, read from the latent
    # state) added to the acceptance loss; 0: acceptance only. Needs the rows' labels (train_stage).
    step_loss_weight: float = 0.0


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
    # padding carries the IGNORE label: no boolean indexing (a host sync) per step; no per-step
    # argument validation (it reads the labels back to the host)
    metrics = {"step_accuracy": BinaryAccuracy(ignore_index=IGNORE, validate_args=False)}
    if auroc:  # exact AUROC keeps every prediction: validation only
        metrics["auroc"] = BinaryAUROC()
    return MetricCollection(metrics, prefix=f"{prefix}/")


def _real_steps(batch: dict[str, Any]) -> int:
    """Real steps of a batch: the collate's host-side count (a mask sum would sync with the device)."""
    n = batch.get("n_real")
    return int(n) if isinstance(n, int) else int(batch["mask"].sum())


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
                 feature_std: list[float] | None = None, step_loss_weight: float = 0.0) -> None:
        super().__init__()
        self.save_hyperparameters(ignore=["feature_std"])
        dim = int(TaskModelConfig.from_dict(model_config).obs_shape[-1])
        self.register_buffer("feature_std", torch.tensor(feature_std if feature_std is not None else [1.0] * dim))
        self.model = TaskModel(TaskModelConfig.from_dict(model_config))
        self.train_metrics = _stage_metrics("train", auroc=False)
        self.val_metrics = _stage_metrics("val")
        self.val_seq_acc = MeanMetric()

    def _shared(self, batch: dict[str, torch.Tensor], stage: str):
        out = self.model(batch["obs"], batch["mask"])
        logits = out.accept_logits
        loss = F.cross_entropy(logits.reshape(-1, 2), batch["accept"].reshape(-1), ignore_index=IGNORE)
        total = loss
        w = self.hparams.get("step_loss_weight", 0.0)
        if w > 0 and "step" in batch:
            step_logits = self.model.step_logits(out.latent)
            # summed over the labelled rows (a host-side count): a batch without any gives 0, not NaN
            step_loss = F.cross_entropy(step_logits.reshape(-1, step_logits.shape[-1]), batch["step"].reshape(-1),
                                        ignore_index=IGNORE, reduction="sum") / max(1, batch["n_step"])
            self.log(f"{stage}/step_loss", step_loss, on_epoch=True, batch_size=_real_steps(batch), sync_dist=True)
            total = loss + w * step_loss
        return out, loss, total

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        if self.hparams.feature_noise > 0 and batch["obs"].dim() == 3:
            noise = torch.randn_like(batch["obs"]) * (self.hparams.feature_noise * self.feature_std)
            batch = {**batch, "obs": batch["obs"] + noise * batch["mask"][..., None]}
        out, loss, total = self._shared(batch, "train")
        self.train_metrics.update(out.p_accept.detach(), batch["accept"])
        self.log("train/loss", loss, on_step=True, on_epoch=True, batch_size=_real_steps(batch), sync_dist=True)
        return total

    def on_train_epoch_end(self) -> None:
        self.log_dict(self.train_metrics.compute(), sync_dist=False)
        self.train_metrics.reset()

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        out, loss, _ = self._shared(batch, "val")  # val/loss (the monitor) is the acceptance loss alone
        m = batch["mask"]
        p = out.p_accept
        self.val_metrics.update(p[m], batch["accept"][m])
        correct = ((p > 0.5).long() == batch["accept"]) | ~m
        self.val_seq_acc.update(correct.all(dim=1).float())
        self.log("val/loss", loss, on_epoch=True, batch_size=_real_steps(batch), sync_dist=True)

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


def _log_parts(log_dir: Path) -> list[Path]:
    return sorted(log_dir.glob("part-*/metrics.csv"), key=lambda f: int(f.parent.name.split("-")[1]))


def _merge_log_parts(log_dir: Path) -> None:
    """``logs/metrics.csv`` from every (re)start's ``logs/part-<k>/metrics.csv``: a later part
    replaces the epochs it ran again (a resume restarts the interrupted epoch)."""
    merged = None
    for f in _log_parts(log_dir):
        try:
            part = pd.read_csv(f)
        except (pd.errors.EmptyDataError, pd.errors.ParserError):
            continue  # a part killed before its first row
        if merged is None or not len(part):
            merged = part if merged is None else merged
            continue
        merged = pd.concat([merged[merged["epoch"] < part["epoch"].min()], part], ignore_index=True)
    if merged is not None:
        with atomic_path(log_dir / "metrics.csv") as tmp:
            merged.to_csv(tmp, index=False)


class RNGStateCallback(L.Callback):
    """Saves the torch / numpy / python RNG states in every checkpoint and restores them on resume,
    so a resumed run draws what the uninterrupted one would (dropout, feature noise)."""

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        kind, keys, pos, has_gauss, gauss = np.random.get_state()
        checkpoint["latmos_rng"] = {
            "torch": torch.get_rng_state(), "numpy": [kind, torch.from_numpy(keys.astype(np.int64)), pos, has_gauss, gauss],
            "python": list(random.getstate()[1]), "python_version": random.getstate()[0],
            "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else []}

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        st = checkpoint.get("latmos_rng")
        if st is None:
            return
        torch.set_rng_state(st["torch"])
        kind, keys, pos, has_gauss, gauss = st["numpy"]
        np.random.set_state((kind, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
        random.setstate((st["python_version"], tuple(st["python"]), None))
        if st["cuda"] and torch.cuda.is_available():
            torch.cuda.set_rng_state_all(st["cuda"])


def _config_fields(d: dict[str, Any], where: Path) -> dict[str, Any]:
    try:
        return asdict(TaskModelConfig.from_dict(dict(d)))
    except (LatmosModelError, TypeError) as e:
        raise LatmosModelError(f"{where}: its model config is unreadable ({str(e).splitlines()[0]})") from None


def check_checkpoint(ckpt_path: str | Path, module: L.LightningModule) -> None:
    """Before Lightning sees it: the checkpoint exists, loads with ``weights_only=True`` (no pickled
    code) and holds this module's architecture (same config, same parameter names and shapes)."""
    import pickle

    ckpt = Path(ckpt_path)
    if not ckpt.is_file():
        raise LatmosModelError(f"{ckpt}: checkpoint not found")
    try:
        state = torch.load(ckpt, map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, AttributeError, TypeError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise LatmosModelError(f"{ckpt}: not a loadable Lightning checkpoint (weights_only load refused: {first[:200]})") from None
    if not isinstance(state, dict) or "state_dict" not in state:
        raise LatmosModelError(f"{ckpt}: not a Lightning checkpoint (no state_dict)")
    # through the dataclass, so a checkpoint written before a field existed reads with its default
    theirs = _config_fields((state.get("hyper_parameters") or {}).get("model_config") or {}, ckpt)
    ours = _config_fields(module.hparams["model_config"], ckpt)
    their_meta, our_meta = theirs.pop("meta", None) or {}, ours.pop("meta", None) or {}
    if theirs != ours:
        diff = sorted(k for k in set(ours) | set(theirs) if theirs.get(k) != ours.get(k))
        raise LatmosModelError(f"{ckpt}: a checkpoint of another architecture (differs in {', '.join(diff[:5])})")
    mine, other = our_meta.get("features_sha256"), their_meta.get("features_sha256")
    if mine and other and mine != other:  # an older checkpoint without the record is accepted
        raise LatmosModelError(f"{ckpt}: a checkpoint trained on another segment table")
    steps = (state.get("hyper_parameters") or {}).get("total_steps")
    if steps is not None and steps != module.hparams["total_steps"]:
        import sys

        print(f"warning: {ckpt}: its LR schedule spans {steps} steps, this run's {module.hparams['total_steps']}; "
              "the resumed run follows the new schedule (set train.schedule_epochs to train in parts exactly)",
              file=sys.stderr)
    want = {k: tuple(v.shape) for k, v in module.state_dict().items()}
    got = {k: tuple(v.shape) for k, v in state["state_dict"].items() if isinstance(v, torch.Tensor)}
    if want != got:
        raise LatmosModelError(f"{ckpt}: parameters do not match the model (names or shapes differ)")


def _check_trainer_config(config: TrainConfig) -> None:
    require_int("train.max_epochs", config.max_epochs, 1)
    require_int("train.batch_size", config.batch_size, 1)
    require_int("train.schedule_epochs", config.schedule_epochs, 1, none_ok=True)
    require_int("train.threads", config.threads, 1, none_ok=True)
    require_real("train.step_loss_weight", config.step_loss_weight, 0.0, strict=False)
    if str(config.accelerator).lower() in ("gpu", "cuda") and not torch.cuda.is_available():
        raise LatmosConfigError(f"train.accelerator: {config.accelerator!r} asked for, but this machine has no "
                                "CUDA GPU (torch.cuda.is_available() is False); use cpu or auto")
    if str(config.accelerator).lower() == "mps" and not torch.backends.mps.is_available():
        raise LatmosConfigError("train.accelerator: 'mps' asked for, but MPS is not available here")


def train_feature_std(embeddings: np.ndarray, train: SequenceSet) -> list[float]:
    """Per-dimension std of the segments that the training sequences use — the scale of
    ``feature_noise``. Only training rows count (no statistics of validation or test rows), each
    segment once however many sequences reuse it."""
    return embeddings[np.unique(train.rows)].std(axis=0).astype(np.float64).tolist()


def fit_acceptance(embeddings: np.ndarray, train: SequenceSet, val: SequenceSet, model_config: TaskModelConfig,
                   config: TrainConfig, out_dir: str | Path, seed: int = 0, ckpt_path: str | Path | None = None,
                   progress: bool = True, resample_train: Callable[[int], SequenceSet] | None = None,
                   row_labels: np.ndarray | None = None) -> TrainResult:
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
        row_labels: key-step class per embedding row (-1: unlabelled), for the step head's loss
            (``config.step_loss_weight > 0``; ``model_config.step_classes`` classes).

    Returns:
        :class:`TrainResult` (on every rank; only rank 0 writes the model).
    """
    if list(model_config.obs_shape) != [int(embeddings.shape[1])]:
        raise LatmosConfigError(f"model obs_shape {model_config.obs_shape} does not match embedding dim {embeddings.shape[1]}")
    if len(train) == 0 or len(val) == 0:
        raise LatmosConfigError("training needs non-empty train and val sequence sets")
    _check_trainer_config(config)
    if config.step_loss_weight > 0:
        if row_labels is None or model_config.step_classes < 1:
            raise LatmosConfigError("train.step_loss_weight > 0 needs the rows' key-step labels and a model with a "
                                    "step head (step_classes)")
        if len(row_labels) != len(embeddings) or int(np.max(row_labels)) >= model_config.step_classes:
            raise LatmosConfigError(f"row_labels: {len(row_labels)} labels in 0..{int(np.max(row_labels))} for "
                                    f"{len(embeddings)} rows and {model_config.step_classes} step classes")
    out_dir = Path(out_dir)
    L.seed_everything(seed, workers=True, verbose=False)
    resample = resample_train if config.resample_negatives else None
    dm = SequenceDataModule(embeddings, train, val, config.batch_size, seed, config.num_workers, resample,
                            row_labels if config.step_loss_weight > 0 else None)
    world = config.devices if isinstance(config.devices, int) else 1
    steps_per_epoch = math.ceil(math.ceil(len(train) / config.batch_size) / max(1, world))
    feature_std = train_feature_std(embeddings, train) if config.feature_noise > 0 else None
    module = AcceptanceModule(model_config.__dict__ | {"meta": dict(model_config.meta)}, config.lr,
                              config.weight_decay, config.warmup_steps,
                              steps_per_epoch * (config.schedule_epochs or config.max_epochs),
                              config.feature_noise, feature_std, config.step_loss_weight)
    if ckpt_path:
        check_checkpoint(ckpt_path, module)
    ckpt_cb = ModelCheckpoint(dirpath=out_dir / "checkpoints", filename="best", monitor=config.monitor,
                              mode="min" if config.monitor.endswith("loss") else "max", save_last=True)
    early = EarlyStopping(monitor=config.monitor, mode=ckpt_cb.mode, patience=config.patience)
    # every (re)start logs into its own part; logs/metrics.csv is their merge (no log is ever deleted)
    log_dir = out_dir / "logs"
    parts = _log_parts(log_dir) if ckpt_path else []
    logger = CSVLogger(out_dir, name="logs", version=f"part-{len(parts)}")
    try:
        # the data order is a function of the epoch (dataloaders rebuilt every epoch), so a resumed
        # run sees the batches and resampled negatives of an uninterrupted one
        trainer = L.Trainer(max_epochs=config.max_epochs, accelerator=config.accelerator, devices=config.devices,
                            strategy=config.strategy, precision=config.precision, logger=logger,
                            callbacks=[ckpt_cb, early, RNGStateCallback()], gradient_clip_val=config.gradient_clip,
                            log_every_n_steps=config.log_every_n_steps, deterministic=config.deterministic,
                            enable_progress_bar=progress, enable_model_summary=False, use_distributed_sampler=False,
                            default_root_dir=out_dir, num_sanity_val_steps=0, reload_dataloaders_every_n_epochs=1)
    except (MisconfigurationException, ValueError, TypeError) as e:
        raise LatmosConfigError(f"train: invalid Trainer settings ({str(e).splitlines()[0]})") from None
    threads_before = torch.get_num_threads()
    if config.threads is not None and isinstance(trainer.accelerator, CPUAccelerator):
        torch.set_num_threads(config.threads)
    try:
        t0 = time.perf_counter()
        trainer.fit(module, datamodule=dm, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
        fit_seconds = time.perf_counter() - t0
        if trainer.is_global_zero:
            _merge_log_parts(log_dir)
        best = Path(ckpt_cb.best_model_path) if ckpt_cb.best_model_path else None
        # Final validation of the best weights, outside the training logger (so curves stay per epoch).
        evaluator = L.Trainer(accelerator=config.accelerator, devices=config.devices, strategy=config.strategy,
                              precision=config.precision, logger=False, enable_progress_bar=False,
                              enable_model_summary=False, use_distributed_sampler=False, default_root_dir=out_dir)
        final = evaluator.validate(module, datamodule=dm, ckpt_path=str(best) if best else None, verbose=False)[0]
    finally:
        torch.set_num_threads(threads_before)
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
