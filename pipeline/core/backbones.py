"""Causal sequence backbones with incremental evaluation.

Every backbone maps ``x[B, T, H]`` to ``y[B, T, H]`` causally (``y[:, t]`` depends on ``x[:, :t+1]``
only) and offers ``init_state(batch_size)`` / ``step(x_t[B, H], state) -> (y_t[B, H], state)`` whose
outputs equal ``forward`` on the same prefix. States are :class:`BackboneState` objects: a dict of
tensors whose first dimension is the batch, so a planner can gather (``index_select``) and
concatenate states of different search nodes.

Backbones:

* ``attention`` — pre-LayerNorm causal transformer (the paper's choice: 4 layers, 4 heads) with
  sinusoidal positions; ``step`` writes into a preallocated key/value cache in place.
* ``gru`` — multi-layer GRU; the state is the hidden state.
* ``ssm`` — a pure-PyTorch selective state-space model (Mamba-style: causal depthwise conv,
  input-dependent step size, diagonal state matrix, gated output) that runs on the CPU; the state is
  the conv buffer plus the SSM state.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch
import torch.nn.functional as F
from torch import nn

from pipeline.core.errors import LatmosConfigError

__all__ = ["BACKBONES", "POSITIONS", "BackboneState", "AttentionBackbone", "GRUBackbone", "SSMBackbone",
           "build_backbone"]

BACKBONES = ("attention", "gru", "ssm")  # the names build_backbone knows (CLI choices import this)
POSITIONS = ("sinusoidal", "none")  # attention position encodings


@dataclass
class BackboneState:
    """Incremental state of a backbone for a batch of sequences.

    Attributes:
        tensors: name -> tensor with the batch as its first dimension (the attention backbone's
            preallocated KV cache ``kv [B, layers, 2, heads, capacity, dh]``, hidden states
            ``[B, layers, H]``, ...).
        length: number of steps consumed so far (the same for the whole batch).
        cursor: shared by the states that use one KV buffer: how far it is written. ``step`` writes
            in place only when the buffer ends at this state's length, so stepping one state twice
            copies the buffer instead of overwriting the first branch.
    """

    tensors: dict[str, torch.Tensor] = field(default_factory=dict)
    length: int = 0
    cursor: list[int] | None = field(default=None, repr=False, compare=False)

    @property
    def batch_size(self) -> int:
        for t in self.tensors.values():
            return int(t.shape[0])
        return 0

    def index_select(self, index: torch.Tensor | list[int]) -> BackboneState:
        """The states of the batch entries ``index`` (repeats allowed), as a new state: one gather
        per tensor (the attention backbone keeps all layers' keys and values in one tensor)."""
        idx = torch.as_tensor(index, dtype=torch.long)
        return BackboneState(
            {k: v.index_select(0, idx.to(v.device)) for k, v in self.tensors.items()}, self.length
        )

    @staticmethod
    def cat(states: list[BackboneState]) -> BackboneState:
        """Concatenate states of equal ``length`` along the batch dimension (KV caches of different
        capacities are zero-padded to the largest)."""
        lengths = {s.length for s in states}
        if len(lengths) != 1:
            raise ValueError(f"cannot concatenate states of different lengths {sorted(lengths)}")
        out = {}
        for k in states[0].tensors:
            parts = [s.tensors[k] for s in states]
            shape = [max(p.shape[d] for p in parts) for d in range(1, parts[0].dim())]
            padded = []
            for p in parts:
                if list(p.shape[1:]) != shape:
                    q = p.new_zeros(p.shape[0], *shape)
                    q[tuple(slice(0, n) for n in p.shape)] = p
                    p = q
                padded.append(p)
            out[k] = torch.cat(padded)
        return BackboneState(out, states[0].length)

    def detach(self) -> BackboneState:
        return BackboneState({k: v.detach() for k, v in self.tensors.items()}, self.length, self.cursor)


def sinusoidal_positions(max_len: int, dim: int) -> torch.Tensor:
    """Fixed sinusoidal position table ``[max_len, dim]`` (Vaswani et al.)."""
    pos = torch.arange(max_len, dtype=torch.float32)[:, None]
    div = torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))
    pe = torch.zeros(max_len, dim)
    pe[:, 0::2] = torch.sin(pos * div)
    pe[:, 1::2] = torch.cos(pos * div)[:, : dim // 2]
    return pe


class _AttentionLayer(nn.Module):
    def __init__(self, dim: int, heads: int, ff_dim: int, dropout: float) -> None:
        super().__init__()
        if dim % heads:
            raise ValueError(f"hidden_dim {dim} must be divisible by num_heads {heads}")
        self.heads, self.dh = heads, dim // heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)
        self.ff = nn.Sequential(nn.Linear(dim, ff_dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ff_dim, dim))
        self.drop = nn.Dropout(dropout)
        self.attn_dropout = dropout

    def _split(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        b, t, _ = x.shape
        q, k, v = self.qkv(self.norm1(x)).chunk(3, dim=-1)
        return tuple(z.view(b, t, self.heads, self.dh).transpose(1, 2) for z in (q, k, v))  # type: ignore[return-value]

    def _finish(self, x: torch.Tensor, att: torch.Tensor) -> torch.Tensor:
        b, _, t, _ = att.shape
        x = x + self.drop(self.out(att.transpose(1, 2).reshape(b, t, -1)))
        return x + self.drop(self.ff(self.norm2(x)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        q, k, v = self._split(x)
        p = self.attn_dropout if self.training else 0.0
        att = F.scaled_dot_product_attention(q, k, v, is_causal=True, dropout_p=p)
        return self._finish(x, att)

    def step(self, x: torch.Tensor, kv: torch.Tensor, t: int) -> torch.Tensor:
        """One position: ``x [B, H]``; writes its key and value into ``kv [B, 2, heads, cap, dh]``
        at ``t`` (one copy) and attends over ``kv[..., :t + 1, :]``."""
        b = x.shape[0]
        z = self.qkv(self.norm1(x)).view(b, 3, self.heads, self.dh)
        kv[:, :, :, t] = z[:, 1:]
        att = F.scaled_dot_product_attention(z[:, 0, :, None], kv[:, 0, :, : t + 1], kv[:, 1, :, : t + 1])
        x = x + self.drop(self.out(att.reshape(b, -1)))
        return x + self.drop(self.ff(self.norm2(x)))


class AttentionBackbone(nn.Module):
    """Pre-LN causal transformer encoder with a key/value cache for :meth:`step`.

    Args:
        dim: model width H.
        num_layers, num_heads: depth and heads (paper: 4 and 4).
        ff_dim: feed-forward width (default ``2 * dim``).
        dropout: dropout inside the layers (off in eval mode).
        max_len: longest sequence the position table covers.
        positions: ``sinusoidal`` (added after the input projection) or ``none`` (NoPE: the causal
            mask alone orders the sequence, so no absolute-position prior can be learnt).
    """

    def __init__(self, dim: int, num_layers: int = 4, num_heads: int = 4, ff_dim: int | None = None,
                 dropout: float = 0.1, max_len: int = 1024, positions: str = "sinusoidal") -> None:
        super().__init__()
        if positions not in POSITIONS:
            raise LatmosConfigError(f"positions must be one of {', '.join(POSITIONS)}, got {positions!r}")
        self.dim, self.max_len = dim, max_len
        pe = sinusoidal_positions(max_len, dim) if positions == "sinusoidal" else torch.zeros(max_len, dim)
        self.register_buffer("pos", pe, persistent=False)
        self.layers = nn.ModuleList(
            _AttentionLayer(dim, num_heads, ff_dim or 2 * dim, dropout) for _ in range(num_layers)
        )
        self.norm = nn.LayerNorm(dim)

    def _check_len(self, t: int) -> None:
        if t > self.max_len:
            raise ValueError(f"sequence length {t} exceeds the model's max_len {self.max_len}")

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self._check_len(x.shape[1])
        x = x + self.pos[: x.shape[1]]
        for layer in self.layers:
            x = layer(x)
        return self.norm(x)

    def init_state(self, batch_size: int, device: torch.device | str = "cpu", capacity: int = 16) -> BackboneState:
        """An empty KV cache with room for ``capacity`` steps (it doubles when full, up to ``max_len``)."""
        first = self.layers[0]
        kv = torch.zeros(batch_size, len(self.layers), 2, first.heads, max(1, min(capacity, self.max_len)), first.dh,
                         device=device, dtype=self.norm.weight.dtype)
        return BackboneState({"kv": kv}, 0)

    def step(self, x: torch.Tensor, state: BackboneState) -> tuple[torch.Tensor, BackboneState]:
        t = state.length
        self._check_len(t + 1)
        kv, cursor = state.tensors["kv"], state.cursor
        cap = kv.shape[4]
        if t >= cap:  # full: double the capacity (one copy per doubling, not per step)
            grown = kv.new_zeros(*kv.shape[:4], min(self.max_len, max(t + 1, 2 * cap)), kv.shape[5])
            grown[:, :, :, :, :t] = kv[:, :, :, :, :t]
            kv, cursor = grown, None
        elif cursor is not None and cursor[0] != t:  # another step from this state wrote position t
            kv, cursor = kv.clone(), None
        h = x + self.pos[t]
        if torch.is_grad_enabled():  # autograd saves the buffers it attends over: one fresh copy per layer
            layers = [kv[:, i].clone() for i in range(len(self.layers))]
            for layer, buf in zip(self.layers, layers, strict=True):
                h = layer.step(h, buf, t)
            return self.norm(h), BackboneState({"kv": torch.stack(layers, 1)}, t + 1)
        if cursor is None:
            cursor = [t]
        for i, layer in enumerate(self.layers):
            h = layer.step(h, kv[:, i], t)
        cursor[0] = t + 1
        return self.norm(h), BackboneState({"kv": kv}, t + 1, cursor)


class GRUBackbone(nn.Module):
    """Multi-layer GRU (4 layers by default, as in the paper's original code); state = hidden ``[B, layers, H]``."""

    def __init__(self, dim: int, num_layers: int = 4, dropout: float = 0.0) -> None:
        super().__init__()
        self.num_layers = num_layers
        self.gru = nn.GRU(dim, dim, num_layers=num_layers, batch_first=True,
                          dropout=dropout if num_layers > 1 else 0.0)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.gru(x)[0]

    def init_state(self, batch_size: int, device: torch.device | str = "cpu") -> BackboneState:
        return BackboneState({"h": torch.zeros(batch_size, self.num_layers, self.gru.hidden_size, device=device,
                                               dtype=self.gru.weight_ih_l0.dtype)})

    def _cells(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """One step through every layer: ``x [B, H]``, states ``h [B, layers, H]`` → new states.

        One fused ``torch.gru_cell`` per layer: the same arithmetic as ``nn.GRU`` on one step
        (bit-identical on the CPU, tested) without its sequence set-up, which dominates a search
        step (150 → 112 µs); the same inter-layer dropout in training mode.
        """
        g, hs = self.gru, []
        for layer in range(self.num_layers):
            if layer:
                x = F.dropout(x, g.dropout, self.training)
            x = torch.gru_cell(x, h[:, layer], getattr(g, f"weight_ih_l{layer}"), getattr(g, f"weight_hh_l{layer}"),
                               getattr(g, f"bias_ih_l{layer}"), getattr(g, f"bias_hh_l{layer}"))
            hs.append(x)
        return torch.stack(hs, dim=1)

    def layer_states(self, x: torch.Tensor, h0: torch.Tensor | None = None) -> torch.Tensor:
        """Hidden states of every layer after every step: ``x [B, T, H]`` → ``[B, T, layers, H]``.

        ``h0 [B, layers, H]`` continues from a given state (default zeros). The last layer's states
        are ``forward(x)``; any step's states are the state to continue a branch from (prefix-tree
        training, :mod:`pipeline.planning.train`).
        """
        h = x.new_zeros(x.shape[0], self.num_layers, self.gru.hidden_size) if h0 is None else h0
        out = []
        for t in range(x.shape[1]):
            h = self._cells(x[:, t], h)
            out.append(h)
        return torch.stack(out, dim=1) if out else x.new_zeros(x.shape[0], 0, self.num_layers, self.gru.hidden_size)

    def step(self, x: torch.Tensor, state: BackboneState) -> tuple[torch.Tensor, BackboneState]:
        h = self._cells(x, state.tensors["h"])
        return h[:, -1], BackboneState({"h": h}, state.length + 1)


class _SSMLayer(nn.Module):
    """One selective SSM block (Mamba-1 style), residual and pre-norm, scanned sequentially."""

    def __init__(self, dim: int, d_state: int, expand: int, d_conv: int) -> None:
        super().__init__()
        inner = expand * dim
        self.inner, self.d_state, self.d_conv = inner, d_state, d_conv
        self.dt_rank = max(1, math.ceil(dim / 16))
        self.norm = nn.LayerNorm(dim)
        self.in_proj = nn.Linear(dim, 2 * inner)
        self.conv = nn.Conv1d(inner, inner, d_conv, groups=inner, padding=0)
        self.x_proj = nn.Linear(inner, self.dt_rank + 2 * d_state, bias=False)
        self.dt_proj = nn.Linear(self.dt_rank, inner)
        a = torch.arange(1, d_state + 1, dtype=torch.float32).repeat(inner, 1)
        self.A_log = nn.Parameter(torch.log(a))  # A = -exp(A_log): stable decay rates 1..d_state
        self.D = nn.Parameter(torch.ones(inner))
        self.out_proj = nn.Linear(inner, dim)
        with torch.no_grad():  # step sizes initialised in [1e-3, 1e-1] as in Mamba
            dt = torch.exp(torch.rand(inner) * (math.log(0.1) - math.log(1e-3)) + math.log(1e-3))
            self.dt_proj.bias.copy_(dt + torch.log(-torch.expm1(-dt)))

    def _ssm_inputs(self, u: torch.Tensor):
        dbc = self.x_proj(u)
        dt, b, c = dbc.split([self.dt_rank, self.d_state, self.d_state], dim=-1)
        return F.softplus(self.dt_proj(dt)), b, c

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        bsz, t, _ = x.shape
        u, z = self.in_proj(self.norm(x)).chunk(2, dim=-1)
        u = F.pad(u.transpose(1, 2), (self.d_conv - 1, 0))
        u = F.silu(self.conv(u)).transpose(1, 2)  # [B, T, inner]
        dt, b, c = self._ssm_inputs(u)
        a = -torch.exp(self.A_log)  # [inner, N]
        h = x.new_zeros(bsz, self.inner, self.d_state)
        ys = []
        for i in range(t):
            h = torch.exp(dt[:, i, :, None] * a) * h + (dt[:, i, :, None] * b[:, i, None, :]) * u[:, i, :, None]
            ys.append((h * c[:, i, None, :]).sum(-1))
        y = torch.stack(ys, dim=1) + u * self.D
        return x + self.out_proj(y * F.silu(z))

    def step(self, x: torch.Tensor, conv_buf: torch.Tensor, h: torch.Tensor):
        u, z = self.in_proj(self.norm(x)).chunk(2, dim=-1)  # [B, inner]
        conv_buf = torch.cat([conv_buf[:, :, 1:], u[:, :, None]], dim=2)  # [B, inner, d_conv]
        u = F.silu((conv_buf * self.conv.weight[:, 0, :]).sum(-1) + self.conv.bias)
        dt, b, c = self._ssm_inputs(u)
        a = -torch.exp(self.A_log)
        h = torch.exp(dt[:, :, None] * a) * h + (dt[:, :, None] * b[:, None, :]) * u[:, :, None]
        y = (h * c[:, None, :]).sum(-1) + u * self.D
        return x + self.out_proj(y * F.silu(z)), conv_buf, h


class SSMBackbone(nn.Module):
    """Stack of selective SSM blocks in pure PyTorch (CPU-capable; no ``mamba_ssm``)."""

    def __init__(self, dim: int, num_layers: int = 2, d_state: int = 16, expand: int = 2, d_conv: int = 4) -> None:
        super().__init__()
        self.layers = nn.ModuleList(_SSMLayer(dim, d_state, expand, d_conv) for _ in range(num_layers))
        self.norm = nn.LayerNorm(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            x = layer(x)
        return self.norm(x)

    def init_state(self, batch_size: int, device: torch.device | str = "cpu") -> BackboneState:
        tensors, dtype = {}, self.norm.weight.dtype
        for i, layer in enumerate(self.layers):
            tensors[f"conv{i}"] = torch.zeros(batch_size, layer.inner, layer.d_conv, device=device, dtype=dtype)
            tensors[f"h{i}"] = torch.zeros(batch_size, layer.inner, layer.d_state, device=device, dtype=dtype)
        return BackboneState(tensors, 0)

    def step(self, x: torch.Tensor, state: BackboneState) -> tuple[torch.Tensor, BackboneState]:
        new = {}
        for i, layer in enumerate(self.layers):
            x, new[f"conv{i}"], new[f"h{i}"] = layer.step(x, state.tensors[f"conv{i}"], state.tensors[f"h{i}"])
        return self.norm(x), BackboneState(new, state.length + 1)


def build_backbone(name: str, dim: int, num_layers: int, num_heads: int, ff_dim: int | None,
                   dropout: float, max_len: int, ssm_state: int = 16, positions: str = "sinusoidal") -> nn.Module:
    """Build a backbone by name (one of :data:`BACKBONES`)."""
    if name == "attention":
        return AttentionBackbone(dim, num_layers, num_heads, ff_dim, dropout, max_len, positions)
    if name == "gru":
        return GRUBackbone(dim, num_layers, dropout)
    if name == "ssm":
        return SSMBackbone(dim, num_layers, d_state=ssm_state)
    raise LatmosConfigError(f"unknown backbone {name!r}; choose {', '.join(BACKBONES)}")
