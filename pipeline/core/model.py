"""The LATMOS task model: encoder slot → input projection → causal backbone → heads.

This is the seam shared by the trainer, the key-step head, the planner and the automata benchmark
(README, "Data contracts")::

    model = TaskModel(TaskModelConfig(obs_shape=[1536], hidden_dim=256))
    out = model(obs, mask)                 # obs [B, T, *obs_shape], mask [B, T] bool (True = real)
    out.latent                             # [B, T, H]  latent task states h_0..h_T
    out.accept_logits                      # [B, T, 2]  logits of (reject, accept) per prefix
    state = model.init_state(B)
    out_t, state = model.step(obs[:, t], state)   # incremental; equals forward on the prefix
    model.save_pretrained(dir); TaskModel.from_pretrained(dir or repo_id)   # config.json + model.safetensors
    model.push_to_hub("user/repo")         # huggingface_hub's PyTorchModelHubMixin
    model.obs_likelihood(obs, mask)        # [B, T]  P(obs_t | obs_<t), models with a next-observation head
    model.fit_next_start(obs, mask)        # its start distribution = first observations' frequencies

Observations are either vectors (frozen pretrained embeddings, symbol valuations, explicit state
vectors) or images. The optional *task-specific encoder* (paper eq. 3) maps each observation to a
vector; with ``encoder_concat`` its output is concatenated to the flattened observation, otherwise
it replaces it (images). The acceptance head is the paper's: one hidden layer of width H/2,
LeakyReLU, dropout, 2 logits (softmax gives P(accept)).

Optionally (``next_vocab``: a discrete observation vocabulary, e.g. the valuations of an automaton's
atoms) a *next-observation head* reads each latent state as a distribution over the next
observation, and a learned start distribution gives the first one; trained on demonstrations alone
(self-supervised), ``obs_likelihood`` then says how plausible each step is after its prefix. The
automata benchmark's positive-only learner ``next`` decides liveness with it.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch
from huggingface_hub import PyTorchModelHubMixin
from torch import nn

from pipeline.core.backbones import BACKBONES, POSITIONS, BackboneState, build_backbone
from pipeline.core.encoders import CNNEncoder, build_encoder
from pipeline.core.errors import LatmosConfigError, LatmosModelError, require_int, require_real

__all__ = ["TaskModelConfig", "TaskModel", "TaskOutput", "BackboneState"]

MODEL_TYPE = "latmos-task-model"
CONFIG_NAME, WEIGHTS_NAME = "config.json", "model.safetensors"


@dataclass
class TaskModelConfig:
    """Architecture of a :class:`TaskModel` (serialised as ``config.json``).

    Attributes:
        obs_shape: shape of one observation, e.g. ``[1536]`` (embedding) or ``[3, 64, 64]`` (image).
        hidden_dim: width H of the latent task state.
        backbone: ``attention`` (paper), ``gru`` or ``ssm``.
        num_layers, num_heads, ff_dim: backbone depth, attention heads, feed-forward width.
        dropout: dropout in backbone and heads.
        max_len: longest sequence (attention positions).
        ssm_state: SSM state size per channel.
        positions: attention position encoding, ``sinusoidal`` or ``none`` (NoPE).
        encoder: task-specific encoder spec or ``None``: ``{"type": "mlp", "out_dim": 64,
            "hidden": 128}`` for vectors, ``{"type": "cnn", "out_dim": 64, "channels": [16, 32, 64],
            "pool": "mean" | "flatten"}`` for images ``[C, H, W]`` (uint8 0..255 or float 0..1): 3x3
            stride-2 convs; with ``"patch": P`` the first conv is a PxP stride-P tile (patch) embedding
            and the further ``channels`` are 1x1 convs (P must divide H and W; for grid worlds, P = the
            tile size, with ``pool="flatten"`` to keep each tile's position); ``"batch_norm": true``
            adds a BatchNorm of the pooled features before the output layer (running statistics in
            eval mode, so ``step()`` equals ``forward()`` there); ``"keypoints": true`` also feeds the
            output layer each channel's soft-argmax cell position (x, y in [-1, 1]).
        encoder_concat: concatenate the encoder output to the flattened observation (eq. 3) instead
            of replacing it.
        input_norm: LayerNorm the (encoded) observation before the input projection; evens out the
            scale differences between feature sources. Turn it off for tiny observations (a
            LayerNorm over a 2-atom valuation maps ``00`` and ``11`` to the same vector).
        step_classes: width of an optional *step head* (a linear read-out of the latent state over
            the training split's key-step classes), trained alongside the acceptance head when
            ``TrainConfig.step_loss_weight > 0`` so that the state keeps which step each segment is
            (0: no step head; set from the data by the main job).
        next_vocab: optional discrete observation vocabulary ``[V, *obs_shape]`` (nested lists): adds
            the next-observation head (``V`` logits per latent state plus a learned start
            distribution); an observation is read as its nearest vocabulary entry.
        meta: free-form metadata carried with the model (feature source, label space, obs type...).
    """

    obs_shape: list[int]
    hidden_dim: int = 256
    backbone: str = "attention"
    num_layers: int = 4
    num_heads: int = 4
    ff_dim: int | None = None
    dropout: float = 0.1
    max_len: int = 1024
    ssm_state: int = 16
    positions: str = "sinusoidal"
    encoder: dict[str, Any] | None = None
    encoder_concat: bool = True
    input_norm: bool = True
    step_classes: int = 0
    next_vocab: list[Any] | None = None
    meta: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"model_type": MODEL_TYPE, **asdict(self)}

    def validate(self) -> None:
        """The architecture's rules, one :class:`LatmosConfigError` naming the field (checked when a
        :class:`TaskModel` is built and when a config file is loaded)."""
        if self.backbone not in BACKBONES:
            raise LatmosConfigError(f"backbone: unknown {self.backbone!r}; choose {', '.join(BACKBONES)}")
        for name in ("hidden_dim", "num_layers", "num_heads", "max_len", "ssm_state"):
            require_int(name, getattr(self, name))
        require_int("ff_dim", self.ff_dim, none_ok=True)
        require_int("step_classes", self.step_classes, low=0)
        if self.backbone == "attention" and self.hidden_dim % self.num_heads:
            raise LatmosConfigError(f"num_heads: {self.num_heads} does not divide hidden_dim {self.hidden_dim}")
        require_real("dropout", self.dropout, 0.0, strict=False)
        if self.dropout >= 1:
            raise LatmosConfigError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.positions not in POSITIONS:
            raise LatmosConfigError(f"positions: unknown {self.positions!r}; choose {', '.join(POSITIONS)}")

    @classmethod
    def from_json_file(cls, path: str | Path) -> TaskModelConfig:
        """Read a ``config.json`` written by :meth:`TaskModel.save_pretrained` (``model_type`` checked)."""
        try:
            raw = json.loads(Path(path).read_text())
        except (OSError, UnicodeDecodeError) as e:
            raise LatmosModelError(f"{path}: cannot read ({e.__class__.__name__})") from None
        except json.JSONDecodeError as e:
            raise LatmosModelError(f"{path}: invalid JSON ({e.msg} at line {e.lineno})") from None
        if not isinstance(raw, dict) or raw.get("model_type") != MODEL_TYPE:
            raise LatmosModelError(f"{path}: not a LATMOS TaskModel config (model_type != {MODEL_TYPE!r})")
        try:
            config = cls.from_dict(raw)
            config.validate()
        except (LatmosModelError, LatmosConfigError) as e:
            raise LatmosModelError(f"{path}: {e}") from None
        return config

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> TaskModelConfig:
        d = dict(d)
        d.pop("model_type", None)
        known = set(cls.__dataclass_fields__)
        unknown = set(d) - known
        if unknown:
            raise LatmosModelError(f"config has unknown keys {sorted(unknown)}")
        return cls(**d)


class TaskOutput(NamedTuple):
    """Outputs of :meth:`TaskModel.forward` (``[B, T, ...]``) or :meth:`TaskModel.step` (``[B, ...]``)."""

    latent: torch.Tensor
    accept_logits: torch.Tensor

    @property
    def p_accept(self) -> torch.Tensor:
        """P(accept) per prefix: softmax of the logits, channel 1."""
        return self.accept_logits.softmax(-1)[..., 1]


MODEL_CARD = """---
{{ card_data }}
---

A LATMOS task model (latent automaton task model): `config.json` holds its `TaskModelConfig`
(`model_type: latmos-task-model`), `model.safetensors` its weights. Load it with the `latmos`
package: `from pipeline.core.model import TaskModel; TaskModel.from_pretrained(DIR_OR_REPO_ID)`.
"""


class TaskModel(nn.Module, PyTorchModelHubMixin, library_name="latmos", tags=["latmos", "task-model"],
                model_card_template=MODEL_CARD):
    """Latent automaton task model (see the module docstring for the API). Persistence is
    huggingface_hub's :class:`~huggingface_hub.PyTorchModelHubMixin`: ``save_pretrained``,
    ``from_pretrained`` (a directory or a Hub repo id) and ``push_to_hub``."""

    def __init__(self, config: TaskModelConfig) -> None:
        super().__init__()
        config.validate()
        self.config = config
        c = config
        self.obs_shape = [int(s) for s in c.obs_shape]
        self.encoder, enc_dim = build_encoder(c.encoder, self.obs_shape)
        flat = math.prod(self.obs_shape)
        if self.encoder is None:
            in_dim = flat
        else:
            in_dim = enc_dim + (flat if c.encoder_concat else 0)
            if c.encoder_concat and len(self.obs_shape) != 1:
                raise LatmosModelError("encoder_concat needs vector observations; set encoder_concat=false for images")
        self.input_norm = nn.LayerNorm(in_dim) if c.input_norm else nn.Identity()
        self.input_proj = nn.Linear(in_dim, c.hidden_dim)
        self.backbone = build_backbone(c.backbone, c.hidden_dim, c.num_layers, c.num_heads, c.ff_dim,
                                       c.dropout, c.max_len, c.ssm_state, c.positions)
        h = c.hidden_dim
        self.accept_head = nn.Sequential(nn.Linear(h, max(1, h // 2)), nn.LeakyReLU(), nn.Dropout(c.dropout),
                                         nn.Linear(max(1, h // 2), 2))
        self.step_head = nn.Linear(h, c.step_classes) if c.step_classes else None
        self.next_head: nn.Linear | None = None
        if c.next_vocab is not None:
            vocab = torch.as_tensor(np.asarray(c.next_vocab, dtype=np.float32))
            if vocab.dim() < 1 or len(vocab) < 2 or list(vocab.shape[1:]) != self.obs_shape:
                raise LatmosModelError(f"next_vocab must hold >= 2 observations of shape {self.obs_shape}, "
                                       f"got shape {list(vocab.shape)}")
            self.register_buffer("next_vocab", vocab.reshape(len(vocab), -1), persistent=False)
            self.next_head = nn.Linear(h, len(vocab))
            self.next_start = nn.Parameter(torch.zeros(len(vocab)))

    # -- observation encoding -------------------------------------------------------------
    def embed_obs(self, obs: torch.Tensor) -> torch.Tensor:
        """Observations ``[..., *obs_shape]`` → backbone inputs ``[..., H]``."""
        lead = obs.shape[: obs.dim() - len(self.obs_shape)]
        if list(obs.shape[len(lead):]) != self.obs_shape:
            raise LatmosModelError(
                f"observation shape {list(obs.shape[len(lead):])} does not match the model's {self.obs_shape}"
            )
        flat_obs = obs.reshape(-1, *self.obs_shape)
        dtype = self.input_proj.weight.dtype  # the model's float type (float32 unless cast)
        parts = []
        if self.encoder is None or self.config.encoder_concat:
            parts.append(flat_obs.reshape(flat_obs.shape[0], -1).to(dtype))
        if self.encoder is not None:
            parts.append(self.encoder(flat_obs if len(self.obs_shape) > 1 else flat_obs.to(dtype)))
        x = torch.cat(parts, dim=-1) if len(parts) > 1 else parts[0]
        return self.input_proj(self.input_norm(x)).reshape(*lead, -1)

    def embed_tile_ids(self, vocab: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """:meth:`embed_obs` of image frames given as tile ids (see :func:`tile_vocabulary`): ``[N, H]``.

        Needs a patch (tile) encoder without ``encoder_concat``; equal to ``embed_obs`` of the frames.
        """
        if not isinstance(self.encoder, CNNEncoder) or self.encoder.patch is None or self.config.encoder_concat:
            raise LatmosModelError("embed_tile_ids needs a patch (tile) image encoder with encoder_concat=false")
        return self.input_proj(self.input_norm(self.encoder.encode_tile_ids(vocab, ids)))

    # -- full sequences -------------------------------------------------------------------
    def forward(self, obs: torch.Tensor, mask: torch.Tensor | None = None) -> TaskOutput:
        """Evaluate whole sequences.

        Args:
            obs: ``[B, T, *obs_shape]``, right-padded.
            mask: optional ``[B, T]`` bool, True on real steps. The backbone is causal and padding is
                on the right, so outputs at real steps never see padding; padded outputs are zeroed.
                (An encoder with BatchNorm in training mode is run on the real frames only, so its
                batch statistics do not see padding either; ``step()`` in training mode then needs
                more than one sequence — search and evaluation run in eval mode.)

        Returns:
            :class:`TaskOutput` with ``latent [B, T, H]`` and ``accept_logits [B, T, 2]``.
        """
        if mask is not None and self.training and isinstance(getattr(self.encoder, "norm", None), nn.BatchNorm1d):
            # batch statistics must come from real frames only (else real steps would see padding)
            emb = self.embed_obs(obs[mask])
            x = emb.new_zeros(*mask.shape, emb.shape[-1])
            x[mask] = emb
        else:
            x = self.embed_obs(obs)
        latent = self.backbone(x)
        if mask is not None:
            latent = latent * mask[..., None].to(latent.dtype)
        return TaskOutput(latent, self.accept_head(latent))

    def step_logits(self, latent: torch.Tensor) -> torch.Tensor:
        """Step-head logits of latent states ``[..., H]`` → ``[..., step_classes]``."""
        if self.step_head is None:
            raise LatmosModelError("this model has no step head (TaskModelConfig.step_classes = 0)")
        return self.step_head(latent)

    # -- next-observation head ------------------------------------------------------------------
    def _need_next_head(self) -> nn.Linear:
        if self.next_head is None:
            raise LatmosModelError("this model has no next-observation head (TaskModelConfig.next_vocab)")
        return self.next_head

    def vocab_index(self, obs: torch.Tensor) -> torch.Tensor:
        """Index of the nearest ``next_vocab`` entry of every observation ``[..., *obs_shape]`` → ``[...]``."""
        self._need_next_head()
        lead = obs.shape[: obs.dim() - len(self.obs_shape)]
        flat = obs.reshape(-1, self.next_vocab.shape[1]).float()
        return torch.cdist(flat, self.next_vocab).argmin(1).reshape(lead)

    def next_logits(self, latent: torch.Tensor) -> torch.Tensor:
        """Logits of the observation that follows each prefix: ``latent [B, T, H]`` → ``[B, T + 1, V]``,
        position 0 the learned start distribution (before any observation), position t the one after
        the t-th observation."""
        head = self._need_next_head()
        start = self.next_start.expand(latent.shape[0], 1, -1)
        return torch.cat([start, head(latent)], dim=1)

    def obs_log_likelihood(self, obs: torch.Tensor, mask: torch.Tensor | None = None,
                           latent: torch.Tensor | None = None, target_obs: torch.Tensor | None = None) -> torch.Tensor:
        """log P(obs_t | obs_<t) under the next-observation head, ``[B, T]`` (0 on padding).

        ``latent``: ``self(obs, mask).latent`` if the caller has it already (not recomputed);
        ``target_obs``: the observations to score, if not ``obs`` (e.g. ``obs`` before input noise).
        """
        if latent is None:
            latent = self(obs, mask).latent
        logp = torch.log_softmax(self.next_logits(latent)[:, :-1], dim=-1)
        ll = logp.gather(-1, self.vocab_index(obs if target_obs is None else target_obs)[..., None])[..., 0]
        return ll if mask is None else ll * mask.to(ll.dtype)

    def next_loss(self, obs: torch.Tensor, mask: torch.Tensor, target_obs: torch.Tensor | None = None,
                  latent: torch.Tensor | None = None) -> torch.Tensor:
        """Mean cross-entropy of every real observation given its prefix (the self-supervised
        objective of the next-observation head; the last latent state predicts nothing).
        ``latent``, ``target_obs``: as for :meth:`obs_log_likelihood`."""
        ll = self.obs_log_likelihood(obs, mask, latent, target_obs=target_obs)
        return -ll.sum() / mask.sum().clamp_min(1).to(ll.dtype)

    def obs_likelihood(self, obs: torch.Tensor, mask: torch.Tensor | None = None,
                       latent: torch.Tensor | None = None) -> torch.Tensor:
        """P(obs_t | obs_<t) under the next-observation head, ``[B, T]`` (0 on padding)."""
        p = self.obs_log_likelihood(obs, mask, latent).exp()
        return p if mask is None else p * mask.to(p.dtype)

    @torch.no_grad()
    def fit_next_start(self, obs: torch.Tensor, mask: torch.Tensor) -> None:
        """Set the start distribution to its maximum-likelihood value, the empirical distribution of
        the sequences' first observations (floored at 1e-6). It has no input, so gradient steps only
        approach that value: after 138 epochs an automata model (ltl0) still gave first valuations
        that no training walk starts with P ≈ 0.03, above its decision threshold."""
        self._need_next_head()
        first = self.vocab_index(obs[mask[:, 0], 0])
        freq = torch.bincount(first, minlength=self.next_start.numel()).float() / max(1, len(first))
        self.next_start.copy_(freq.clamp_min(1e-6).log())

    # -- incremental evaluation -------------------------------------------------------------
    def init_state(self, batch_size: int) -> BackboneState:
        """Empty incremental state for ``batch_size`` sequences."""
        device = self.input_proj.weight.device
        return self.backbone.init_state(batch_size, device)

    def step(self, obs_t: torch.Tensor, state: BackboneState) -> tuple[TaskOutput, BackboneState]:
        """Consume one observation per sequence.

        Args:
            obs_t: ``[B, *obs_shape]``.
            state: from :meth:`init_state` or a previous :meth:`step` (``state.batch_size == B``).

        Returns:
            (:class:`TaskOutput` with ``latent [B, H]``, ``accept_logits [B, 2]``; the new state).
        """
        y, new_state = self.backbone.step(self.embed_obs(obs_t), state)
        return TaskOutput(y, self.accept_head(y)), new_state

    # -- persistence (huggingface_hub's PyTorchModelHubMixin) ---------------------------------
    def save_pretrained(self, save_directory: str | Path, **hub_kwargs: Any) -> Path | str:
        """Write ``config.json`` (with ``model_type``), ``model.safetensors`` and a model card
        ``README.md`` to ``save_directory`` (each file atomically); returns the directory, or the
        commit URL with ``push_to_hub=True, repo_id=...`` (the mixin's keywords)."""
        url = super().save_pretrained(save_directory, **hub_kwargs)
        return url if hub_kwargs.get("push_to_hub") else Path(save_directory)

    def _save_pretrained(self, save_directory: Path) -> None:
        from safetensors.torch import save_file

        from pipeline.core.io import atomic_path, atomic_write_text

        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        with atomic_path(Path(save_directory) / WEIGHTS_NAME) as tmp:
            save_file(state, str(tmp))
        # written here, so the mixin keeps it (its own config.json would lack model_type)
        atomic_write_text(Path(save_directory) / CONFIG_NAME, json.dumps(self.config.to_dict(), indent=2))

    @classmethod
    def from_pretrained(cls, pretrained_model_name_or_path: str | Path, *, map_location: str | torch.device = "cpu",
                        **hub_kwargs: Any) -> TaskModel:
        """Load a model from a directory written by :meth:`save_pretrained` or a Hub repo id
        (``hub_kwargs``: the mixin's ``revision``, ``cache_dir``, ``local_files_only``, ``token``...).
        Safetensors only (no unpickling); the config's keys and the weights' names must match exactly."""
        name = str(pretrained_model_name_or_path)
        config = TaskModelConfig.from_json_file(cls._fetch(name, CONFIG_NAME, hub_kwargs))
        return super().from_pretrained(name, config=config, map_location=map_location, **hub_kwargs)

    @classmethod
    def _fetch(cls, name: str, filename: str, hub_kwargs: dict[str, Any]) -> Path:
        """The local path of ``filename`` of a model directory or a Hub repo (downloaded to the cache)."""
        d = Path(name)
        if d.is_dir():
            if not (d / CONFIG_NAME).is_file() or not (d / WEIGHTS_NAME).is_file():
                raise LatmosModelError(f"{d}: not a TaskModel directory (needs {CONFIG_NAME} and {WEIGHTS_NAME})")
            return d / filename
        from huggingface_hub import hf_hub_download

        keys = ("revision", "cache_dir", "force_download", "token", "local_files_only")
        try:
            return Path(hf_hub_download(repo_id=name, filename=filename,
                                        **{k: hub_kwargs[k] for k in keys if k in hub_kwargs}))
        except Exception as e:  # the Hub client's validation, network and cache errors
            reason = str(e).splitlines()[0] if str(e) else e.__class__.__name__
            raise LatmosModelError(f"{name}: not a TaskModel directory, and no {filename} in a Hub repo of that "
                                   f"name ({reason})") from None

    @classmethod
    def _from_pretrained(cls, *, model_id: str, config: TaskModelConfig, map_location: str | torch.device = "cpu",
                         **hub_kwargs: Any) -> TaskModel:
        from safetensors.torch import load_file

        weights_path = cls._fetch(model_id, WEIGHTS_NAME, hub_kwargs)
        model = cls(config)
        try:
            weights = load_file(str(weights_path), device=str(map_location))
        except Exception as e:  # safetensors raises its own error types
            raise LatmosModelError(f"{weights_path}: unreadable weights ({e})") from None
        state = model.state_dict()
        missing = [k for k in state if k not in weights]
        unexpected = [k for k in weights if k not in state]
        reshaped = [k for k in state if k in weights and weights[k].shape != state[k].shape]
        if missing or unexpected or reshaped:
            raise LatmosModelError(f"{weights_path}: weights do not fit the config (missing {missing[:3]}, "
                                   f"unexpected {unexpected[:3]}, other shape {reshaped[:3]})")
        model.load_state_dict(weights, strict=True)
        return model.eval()

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
