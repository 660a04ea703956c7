"""A small, seeded PyTorch training loop for :class:`pipeline.model.TaskModel` on symbol sequences.

The benchmark's data are tiny (about 1000 sequences of ≤ a few dozen steps), so a plain loop over
padded mini-batches beats a framework: per-step cross-entropy on the acceptance logits, masked to
real steps, AdamW with a cosine schedule, early stop on the training loss, a wall-clock cap.
Same seed → same result (on the same machine and thread count).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.errors import LatmosConfigError, require_int, require_real
from pipeline.model import TaskModel, TaskModelConfig
from pipeline.optim import lr_factor

__all__ = ["TrainConfig", "model_config", "build_model", "train_model", "predict_proba", "prefix_closed", "sequence_metrics"]

BACKBONES = ("attention", "gru", "ssm")
#: layers per backbone, chosen so the three have similar parameter counts at equal hidden size
#: (attention 2 × (8H² ...), GRU 3 × 6H², SSM 2 × ~8.5H²; see docs/automata.md).
LAYERS = {"attention": 2, "gru": 3, "ssm": 2}


@dataclass
class TrainConfig:
    """Optimisation settings of one benchmark cell.

    Attributes:
        epochs: maximum epochs.
        batch_size: sequences per step.
        lr: peak AdamW learning rate (cosine decay to 5 % of it).
        weight_decay: AdamW weight decay.
        neg_weight: loss weight of label-0 steps (< 1 shifts the decision towards acceptance).
        input_noise: variance of Gaussian noise added afresh to the observations of every training
            batch (a smoothness prior over the valuation space; 0 = off).
        patience: stop when the epoch loss has not improved by 1 % for this many epochs.
        max_seconds: wall-clock cap on training.
        grad_clip: gradient-norm clip.
        threads: torch intra-op threads (``None`` = leave as is).
        seed: torch and numpy seed.
    """

    epochs: int = 80
    batch_size: int = 64
    lr: float = 3e-3
    weight_decay: float = 0.0
    neg_weight: float = 1.0
    input_noise: float = 0.0
    patience: int = 10
    max_seconds: float = 55.0
    grad_clip: float = 1.0
    threads: int | None = 1
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "patience"):
            require_int(name, getattr(self, name))
        require_int("seed", self.seed, low=0)
        require_int("threads", self.threads, none_ok=True)
        for name in ("lr", "grad_clip", "neg_weight"):
            require_real(name, getattr(self, name))
        require_real("max_seconds", self.max_seconds, allow_inf=True)
        require_real("weight_decay", self.weight_decay, strict=False)
        require_real("input_noise", self.input_noise, strict=False, kind="a finite variance")

    def to_dict(self) -> dict[str, Any]:
        """Plain data for results files; an unlimited ``max_seconds`` is written as ``None`` (JSON has
        no infinity)."""
        d = asdict(self)
        if math.isinf(d["max_seconds"]):
            d["max_seconds"] = None
        return d


def model_config(obs_dim: int, n_states: int, backbone: str, hidden_factor: float, max_len: int,
                 dropout: float = 0.0) -> TaskModelConfig:
    """The benchmark's model: hidden size = round(hidden_factor × number of DFA states).

    Attention needs the hidden size to be divisible by its heads: 4 heads when possible, else 2, else 1.
    ``input_norm`` is off: a LayerNorm over a 2-atom valuation maps ``00`` and ``11`` to the same vector.
    """
    if backbone not in BACKBONES:
        raise LatmosConfigError(f"backbone {backbone!r}: choose {', '.join(BACKBONES)}")
    if hidden_factor <= 0:
        raise LatmosConfigError(f"hidden factor {hidden_factor}: must be positive")
    h = max(1, int(round(hidden_factor * n_states)))
    heads = 4 if h % 4 == 0 and h >= 8 else (2 if h % 2 == 0 else 1)
    return TaskModelConfig(obs_shape=[obs_dim], hidden_dim=h, backbone=backbone, num_layers=LAYERS[backbone],
                           num_heads=heads, dropout=dropout, max_len=max(max_len, 8), ssm_state=8,
                           input_norm=False, meta={"hidden_factor": hidden_factor, "n_states": n_states,
                                                   "obs_type": "valuation"})


def build_model(cfg: TaskModelConfig, seed: int = 0) -> TaskModel:
    torch.manual_seed(seed)
    return TaskModel(cfg)


def _loss(model: TaskModel, obs: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor, neg_weight: float) -> torch.Tensor:
    logits = model(obs, mask).accept_logits
    ce = F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1).long(), reduction="none")
    w = torch.where(labels.reshape(-1) > 0.5, 1.0, neg_weight) * mask.reshape(-1).float()
    return (ce * w).sum() / w.sum().clamp_min(1e-8)


def train_model(model: TaskModel, obs: np.ndarray, mask: np.ndarray, labels: np.ndarray,
                cfg: TrainConfig, progress: bool = False) -> dict[str, Any]:
    """Train ``model`` in place on per-step labels.

    Args:
        obs: ``[N, T, D]`` float32 observations.
        mask: ``[N, T]`` bool, True on real steps (right padding).
        labels: ``[N, T]`` 0/1 per prefix.
        cfg: :class:`TrainConfig`.

    Returns:
        ``{"train_seconds", "epochs", "final_loss", "stopped"}``.
    """
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    o = torch.as_tensor(obs, dtype=torch.float32)
    m = torch.as_tensor(mask, dtype=torch.bool)
    y = torch.as_tensor(labels, dtype=torch.float32)
    lengths = m.sum(1).numpy()
    n = len(o)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total))
    best, stale, stopped = math.inf, 0, "epochs"
    t0 = time.perf_counter()
    model.train()
    epoch_loss = math.nan
    done = 0
    from pipeline.progress import progress_bar

    with progress_bar(cfg.epochs, "train", unit="epoch", enable=progress) as bar:
        for epoch in range(1, cfg.epochs + 1):
            done = epoch
            perm = rng.permutation(n)
            tot, cnt = 0.0, 0
            for b in range(steps_per_epoch):
                idx = perm[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                t_max = int(lengths[idx].max())
                it = torch.as_tensor(idx)
                ob, mb = o[it, :t_max], m[it, :t_max]
                if cfg.input_noise > 0:
                    ob = ob + torch.randn(ob.shape, generator=gen) * math.sqrt(cfg.input_noise) * mb[..., None]
                loss = _loss(model, ob, mb, y[it, :t_max], cfg.neg_weight)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                tot += float(loss.detach()) * len(idx)
                cnt += len(idx)
            epoch_loss = tot / cnt
            bar.update(1)
            bar.set_postfix(loss=f"{epoch_loss:.4f}")
            if epoch_loss < best * 0.99:
                best, stale = epoch_loss, 0
            else:
                stale += 1
            if epoch_loss < 1e-4:
                stopped = "converged"
                break
            if stale >= cfg.patience:
                stopped = "plateau"
                break
            if time.perf_counter() - t0 > cfg.max_seconds:
                stopped = "time"
                break
    model.eval()
    return {"train_seconds": time.perf_counter() - t0, "epochs": done, "final_loss": epoch_loss,
            "stopped": stopped}


@torch.no_grad()
def predict_proba(model: TaskModel, obs: np.ndarray, mask: np.ndarray, batch_size: int = 1024,
                  return_latent: bool = False):
    """P(accept) per prefix ``[N, T]`` (0 on padding); with ``return_latent`` also ``latent [N, T, H]``."""
    model.eval()
    ps, zs = [], []
    for i in range(0, len(obs), batch_size):
        o = torch.as_tensor(obs[i:i + batch_size], dtype=torch.float32)
        m = torch.as_tensor(mask[i:i + batch_size], dtype=torch.bool)
        out = model(o, m)
        ps.append((out.p_accept * m).numpy())
        if return_latent:
            zs.append(out.latent.numpy())
    p = np.concatenate(ps) if ps else np.zeros(mask.shape, dtype=np.float32)
    if return_latent:
        return p, (np.concatenate(zs) if zs else np.zeros((*mask.shape, model.config.hidden_dim), np.float32))
    return p


def prefix_closed(p: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Running minimum of ``p`` along each sequence (padding ignored): the decision rule for
    liveness, which is prefix-closed — once no completion is possible, none ever is again, so a
    prefix is live only if every one of its prefixes was judged live."""
    return np.minimum.accumulate(np.where(np.asarray(mask, bool), p, 1.0), axis=1) * mask


def sequence_metrics(pred: np.ndarray, labels: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Sequence-level accuracy (every prefix right) and step accuracy of boolean predictions."""
    pred = np.asarray(pred, dtype=bool)
    lab = np.asarray(labels) > 0.5
    mask = np.asarray(mask, dtype=bool)
    right = (pred == lab) | ~mask
    n_steps = max(1, int(mask.sum()))
    valid_rows = mask.any(1)
    return {"accuracy": float(right.all(1)[valid_rows].mean()) if valid_rows.any() else 0.0,
            "step_accuracy": float(((pred == lab) & mask).sum() / n_steps)}
