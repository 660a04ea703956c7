"""A small, seeded PyTorch training loop for :class:`pipeline.core.model.TaskModel` on symbol sequences.

The benchmark's data are tiny (about 1000 sequences of ≤ a few dozen steps), so a plain loop over
padded mini-batches beats a framework: per-step cross-entropy masked to real steps, AdamW with a
cosine schedule, early stop on the training loss (or on a held-out share, ``val_frac``), a
wall-clock cap. Same seed → same result (on the same machine and thread count).

Two objectives (``TrainConfig.objective``): ``accept`` — the acceptance head on per-prefix labels
(LATMOS); ``next`` — the next-observation head on the sequences alone, no labels (self-supervised;
the positive protocol's ``next`` learner; the start distribution is then set to the empirical
first-observation frequencies, its maximum-likelihood value; ``support_weight`` adds the support term,
:func:`support_loss`), after which :func:`predict_proba` gives each step's P(observation | prefix)
instead of P(accept).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.errors import LatmosConfigError, require_int, require_real
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.core.optim import lr_factor

__all__ = ["BACKBONES", "OBJECTIVES", "TrainConfig", "model_config", "build_model", "train_model", "predict_proba",
           "support_targets", "support_loss"]

BACKBONES = ("attention", "gru", "ssm")
OBJECTIVES = ("accept", "next")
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
        patience: stop when the epoch loss has not improved by 1 % for this many epochs (with
            ``val_frac``: when the held-out loss has not improved at all; the best epoch's weights
            are restored).
        objective: ``accept`` (acceptance head, per-prefix labels) or ``next`` (next-observation
            head, the model needs ``next_vocab``; labels are ignored).
        support_weight: objective ``next``: weight of the *support* term added to the training loss
            (0 = off; see :func:`support_loss`): where the training walks continue a prefix u n(u)
            times and never with some valuations, the model is asked to put no mass on those, as
            confidently as n(u) allows. Only the training rows' walks are counted (not the
            ``val_frac`` held-out ones), and the held-out loss is the plain cross-entropy unless
            ``support_in_val``; the training loss (``final_loss``, and the plateau rule without
            ``val_frac``) includes the term.
        support_min_p: objective ``next``: the smallest P(valuation | prefix) still called live (the
            decision's line); a valuation no walk of n(u) took is dead with confidence
            1 - (1 - support_min_p)^n(u). The benchmark sets it to its decision's line, NEXT_RATIO /
            number of valuations (0.02 is that line for 16 valuations).
        support_power: objective ``next``: that confidence is raised to this power (≥ 1; 1 = as it
            is). Above 1 the term fades on prefixes that few walks continue, where a valuation no
            walk took is often live by chance, and stays near full weight where many do: it lets a
            larger ``support_weight`` teach a rare state without memorising chance absences.
        support_in_val: objective ``next`` with ``val_frac``: the held-out loss that stops training
            and picks the epoch includes the support term too (its counts still from the training
            rows), so it is the training objective on held-out walks. Without it the stop is blind
            to what the term teaches: learning a rare state barely moves the cross-entropy, and
            training can stop on a plateau before the state is learned.
        val_frac: share of the sequences held out (seeded) to stop on and restore the best epoch;
            0 = stop on the training loss.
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
    objective: str = "accept"
    val_frac: float = 0.0
    support_weight: float = 0.0
    support_min_p: float = 0.02
    support_power: float = 1.0
    support_in_val: bool = False

    def __post_init__(self) -> None:
        if self.objective not in OBJECTIVES:
            raise LatmosConfigError(f"objective {self.objective!r}: choose {' or '.join(OBJECTIVES)}")
        require_real("val_frac", self.val_frac, strict=False)
        if not 0.0 <= self.val_frac < 1.0:
            raise LatmosConfigError(f"val_frac {self.val_frac!r}: the held-out share must be in [0, 1)")
        for name in ("epochs", "batch_size", "patience"):
            require_int(name, getattr(self, name))
        require_int("seed", self.seed, low=0)
        require_int("threads", self.threads, none_ok=True)
        for name in ("lr", "grad_clip", "neg_weight"):
            require_real(name, getattr(self, name))
        require_real("max_seconds", self.max_seconds, allow_inf=True)
        require_real("weight_decay", self.weight_decay, strict=False)
        require_real("input_noise", self.input_noise, strict=False, kind="a finite variance")
        require_real("support_weight", self.support_weight, strict=False)
        require_real("support_min_p", self.support_min_p)
        if not self.support_min_p < 1.0:
            raise LatmosConfigError(f"support_min_p {self.support_min_p!r}: a probability in (0, 1)")
        require_real("support_power", self.support_power, low=1.0, strict=False)
        if not isinstance(self.support_in_val, bool):
            raise LatmosConfigError(f"support_in_val must be true or false, got {self.support_in_val!r}")
        if self.support_weight > 0 and self.objective != "next":
            raise LatmosConfigError("support_weight is a term of the 'next' objective")

    def to_dict(self) -> dict[str, Any]:
        """Plain data for results files; an unlimited ``max_seconds`` is written as ``None`` (JSON has
        no infinity)."""
        d = asdict(self)
        if math.isinf(d["max_seconds"]):
            d["max_seconds"] = None
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TrainConfig:
        """The inverse of :meth:`to_dict` (a results file's ``train_config``)."""
        seconds = d.get("max_seconds", cls.max_seconds)
        return cls(**{**d, "max_seconds": math.inf if seconds is None else seconds})


def model_config(obs_dim: int, n_states: int, backbone: str, hidden_factor: float, max_len: int,
                 dropout: float = 0.0, next_vocab: np.ndarray | None = None) -> TaskModelConfig:
    """The benchmark's model: hidden size = round(hidden_factor × number of DFA states).

    Attention needs the hidden size to be divisible by its heads: 4 heads when possible, else 2, else 1.
    ``input_norm`` is off: a LayerNorm over a 2-atom valuation maps ``00`` and ``11`` to the same vector.
    ``next_vocab`` (the valuation vectors, :meth:`DFA.symbol_vectors`) adds the next-observation head.
    """
    if backbone not in BACKBONES:
        raise LatmosConfigError(f"backbone {backbone!r}: choose {', '.join(BACKBONES)}")
    if hidden_factor <= 0:
        raise LatmosConfigError(f"hidden factor {hidden_factor}: must be positive")
    h = max(1, int(round(hidden_factor * n_states)))
    heads = 4 if h % 4 == 0 and h >= 8 else (2 if h % 2 == 0 else 1)
    return TaskModelConfig(obs_shape=[obs_dim], hidden_dim=h, backbone=backbone, num_layers=LAYERS[backbone],
                           num_heads=heads, dropout=dropout, max_len=max(max_len, 8), ssm_state=8,
                           input_norm=False,
                           next_vocab=None if next_vocab is None else np.asarray(next_vocab, dtype=float).tolist(),
                           meta={"hidden_factor": hidden_factor, "n_states": n_states, "obs_type": "valuation"})


def build_model(cfg: TaskModelConfig, seed: int = 0) -> TaskModel:
    torch.manual_seed(seed)
    return TaskModel(cfg)


def support_targets(symbols: np.ndarray, n_values: int, min_p: float,
                    within: np.ndarray | None = None, power: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """The support term's targets for the prefixes of ``symbols`` (``-1`` right-padded ids).

    For row i, position j (the prefix u of its first j ids, j ≥ 1): ``absent[i, j, v]`` is True where
    the walks of ``within`` (default ``symbols``) continue u but never with ``v``, and ``conf[i, j]``
    = 1 - (1 - ``min_p``)^n(u) is how sure that makes a valuation's death: the chance that n(u)
    walks would have shown a continuation of probability ≥ ``min_p``, raised to ``power``
    (:attr:`TrainConfig.support_power`). The empty prefix (j = 0) gets
    confidence 0: its distribution has no input and is fitted to the first valuations' frequencies.
    Returns ``absent [N, T, V]`` bool and ``conf [N, T]`` float32.
    """
    from pipeline.core.negatives import continuation_counts

    require_real("min_p", min_p)
    require_real("power", power, low=1.0, strict=False)
    if not min_p < 1.0:
        raise LatmosConfigError(f"support_targets: min_p {min_p!r} must be a probability in (0, 1)")
    n, c = continuation_counts(symbols, n_values, within=within)
    absent = (c == 0) & (n > 0)[..., None]
    conf = np.where(n > 0, 1.0 - (1.0 - min_p) ** n, 0.0).astype(np.float32) ** power  # float32 throughout
    conf[:, :1] = 0.0
    return absent, conf


def support_loss(logits: torch.Tensor, mask: torch.Tensor, absent: torch.Tensor, conf: torch.Tensor) -> torch.Tensor:
    """Mean over real steps of -log(1 - conf × A), A the probability mass the next-observation head
    puts on the valuations the training walks never took after that prefix (``logits [B, T, V]``
    predicting step t; ``absent``, ``conf`` from :func:`support_targets`).

    It is the log-likelihood of "the next valuation is one the walks were seen to take", each
    unseen valuation counted dead only as far as the counts make it so. Plain cross-entropy rewards
    learning a rare state by its share of all steps (on a task whose walks leave their start state
    after a step or two, such as ltl0: 0.0036 nats of its 2.61 a step); this term rewards it
    wherever the walks' counts show a dead valuation, so the model can learn the state where the
    counts are many and carry it to longer prefixes where they are few. (A step whose mass is
    clamped at 1 - 1e-6 gets no gradient from the term; the cross-entropy still moves it.)
    """
    mass = (torch.softmax(logits, -1) * absent.to(logits.dtype)).sum(-1) * conf
    nll = -torch.log1p(-mass.clamp(max=1.0 - 1e-6))
    m = mask.to(nll.dtype)
    return (nll * m).sum() / m.sum().clamp_min(1)


def _loss(model: TaskModel, obs: torch.Tensor, mask: torch.Tensor, labels: torch.Tensor, neg_weight: float,
          objective: str = "accept", clean_obs: torch.Tensor | None = None,
          support: tuple[torch.Tensor, torch.Tensor, float] | None = None) -> torch.Tensor:
    if objective == "next":  # the targets are the observations before any input noise
        if support is None:
            return model.next_loss(obs, mask, target_obs=clean_obs)
        absent, conf, weight = support
        latent = model(obs, mask).latent
        return (model.next_loss(obs, mask, target_obs=clean_obs, latent=latent)
                + weight * support_loss(model.next_logits(latent)[:, :-1], mask, absent, conf))
    logits = model(obs, mask).accept_logits
    ce = F.cross_entropy(logits.reshape(-1, 2), labels.reshape(-1).long(), reduction="none")
    w = torch.where(labels.reshape(-1) > 0.5, 1.0, neg_weight) * mask.reshape(-1).float()
    return (ce * w).sum() / w.sum().clamp_min(1e-8)


def train_model(model: TaskModel, obs: np.ndarray, mask: np.ndarray, labels: np.ndarray | None,
                cfg: TrainConfig, progress: bool = False) -> dict[str, Any]:
    """Train ``model`` in place.

    Args:
        obs: ``[N, T, D]`` float32 observations.
        mask: ``[N, T]`` bool, True on real steps (right padding).
        labels: ``[N, T]`` 0/1 per prefix (objective ``accept``; ignored, may be None, for ``next``).
        cfg: :class:`TrainConfig`.

    Returns:
        ``{"train_seconds", "epochs", "final_loss", "stopped"}`` (``final_loss``: the last epoch's
        training loss), with ``val_frac`` also ``"best_epoch"``, ``"val_loss"`` (of the restored
        weights) and ``"n_val"`` (held-out sequences, not trained on).
    """
    if cfg.objective == "next" and model.next_head is None:
        raise LatmosConfigError("objective 'next' needs a model with a next-observation head (TaskModelConfig.next_vocab)")
    if cfg.objective == "accept" and labels is None:
        raise LatmosConfigError("objective 'accept' needs per-prefix labels")
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    gen = torch.Generator().manual_seed(cfg.seed)
    o = torch.as_tensor(obs, dtype=torch.float32)
    m = torch.as_tensor(mask, dtype=torch.bool)
    y = torch.as_tensor(labels if labels is not None else np.zeros(mask.shape), dtype=torch.float32)
    lengths = m.sum(1).numpy()
    rows = np.arange(len(o))
    val_rows = np.zeros(0, dtype=np.int64)
    if cfg.val_frac > 0:
        held = np.random.default_rng([cfg.seed, 1]).random(len(o)) < cfg.val_frac
        if held.all() or not held.any():
            raise LatmosConfigError(f"val_frac {cfg.val_frac:g} leaves no training or no held-out sequence of {len(o)}")
        rows, val_rows = np.flatnonzero(~held), np.flatnonzero(held)
    n = len(rows)
    steps_per_epoch = max(1, math.ceil(n / cfg.batch_size))
    total = cfg.epochs * steps_per_epoch
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, total))
    best, stale, stopped = math.inf, 0, "epochs"
    best_state: dict[str, torch.Tensor] | None = None
    best_epoch = 0
    t0 = time.perf_counter()
    model.train()
    epoch_loss = math.nan
    done = 0
    from pipeline.core.progress import progress_bar

    sup_absent = sup_conf = None
    if cfg.objective == "next" and cfg.support_weight > 0:  # targets from the training rows' walks only
        with torch.no_grad():
            sym = torch.where(m, model.vocab_index(o), -1).numpy()
        absent, conf = support_targets(sym, int(model.next_vocab.shape[0]), cfg.support_min_p, within=sym[rows],
                                       power=cfg.support_power)
        sup_absent, sup_conf = torch.as_tensor(absent), torch.as_tensor(conf)

    def batch_loss(idx: np.ndarray, train: bool) -> torch.Tensor:
        t_max = int(lengths[idx].max())
        it = torch.as_tensor(idx)
        clean, mb = o[it, :t_max], m[it, :t_max]
        ob = clean
        if train and cfg.input_noise > 0:
            ob = clean + torch.randn(clean.shape, generator=gen) * math.sqrt(cfg.input_noise) * mb[..., None]
        support = None
        if sup_absent is not None and (train or cfg.support_in_val):
            support = (sup_absent[it, :t_max], sup_conf[it, :t_max], cfg.support_weight)
        return _loss(model, ob, mb, y[it, :t_max], cfg.neg_weight, cfg.objective, clean, support)

    with progress_bar(cfg.epochs, "train", unit="epoch", enable=progress) as bar:
        for epoch in range(1, cfg.epochs + 1):
            done = epoch
            perm = rows[rng.permutation(n)]
            tot, cnt = 0.0, 0
            for b in range(steps_per_epoch):
                idx = perm[b * cfg.batch_size:(b + 1) * cfg.batch_size]
                loss = batch_loss(idx, train=True)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), cfg.grad_clip)
                opt.step()
                sched.step()
                tot += float(loss.detach()) * len(idx)
                cnt += len(idx)
            epoch_loss = tot / cnt
            bar.update(1)
            if len(val_rows):
                model.eval()
                with torch.no_grad():  # sequence-weighted mean over held-out batches
                    parts = [(float(batch_loss(val_rows[i:i + 1024], train=False)), len(val_rows[i:i + 1024]))
                             for i in range(0, len(val_rows), 1024)]
                model.train()
                monitored = sum(v * k for v, k in parts) / len(val_rows)
                bar.set_postfix(loss=f"{epoch_loss:.4f}", val=f"{monitored:.4f}")
                improved = monitored < best
            else:
                monitored = epoch_loss
                bar.set_postfix(loss=f"{epoch_loss:.4f}")
                improved = monitored < best * 0.99
            if improved:
                best, stale, best_epoch = monitored, 0, epoch
                if len(val_rows):
                    best_state = {k: v.detach().clone() for k, v in model.state_dict().items()}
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
    if best_state is not None:
        model.load_state_dict(best_state)
    if cfg.objective == "next":
        model.fit_next_start(o[torch.as_tensor(rows)], m[torch.as_tensor(rows)])
    model.eval()
    fit: dict[str, Any] = {"train_seconds": time.perf_counter() - t0, "epochs": done, "final_loss": epoch_loss,
                           "stopped": stopped}
    if len(val_rows):
        fit.update(best_epoch=best_epoch, val_loss=best, n_val=len(val_rows))
    return fit


@torch.no_grad()
def predict_proba(model: TaskModel, obs: np.ndarray, mask: np.ndarray, batch_size: int = 1024,
                  return_latent: bool = False):
    """P(accept) per prefix ``[N, T]`` (0 on padding); with ``return_latent`` also ``latent [N, T, H]``.

    A model with a next-observation head (``next`` objective) gives P(obs_t | obs_<t) instead: how
    plausible each step is after its prefix; its running minimum (:func:`pipeline.automata.decision.prefix_closed`) above a
    threshold is that learner's liveness decision.
    """
    model.eval()
    ps, zs = [], []
    nxt = model.next_head is not None
    for i in range(0, len(obs), batch_size):
        o = torch.as_tensor(obs[i:i + batch_size], dtype=torch.float32)
        m = torch.as_tensor(mask[i:i + batch_size], dtype=torch.bool)
        out = model(o, m)
        ps.append((model.obs_likelihood(o, m, out.latent) if nxt else out.p_accept * m).numpy())
        if return_latent:
            zs.append(out.latent.numpy())
    p = np.concatenate(ps) if ps else np.zeros(mask.shape, dtype=np.float32)
    if return_latent:
        return p, (np.concatenate(zs) if zs else np.zeros((*mask.shape, model.config.hidden_dim), np.float32))
    return p
