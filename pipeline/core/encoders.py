"""Task-specific observation encoders (paper eq. 3): an MLP for vectors, a small CNN for images,
and the tile vocabulary that lets a grid world's frames be encoded once per distinct tile."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from pipeline.core.errors import LatmosModelError

__all__ = ["MLPEncoder", "CNNEncoder", "split_tiles", "tile_vocabulary", "build_encoder"]


class MLPEncoder(nn.Module):
    def __init__(self, in_dim: int, out_dim: int, hidden: int = 128, dropout: float = 0.1) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, out_dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class CNNEncoder(nn.Module):
    """Small conv net for images ``[N, C, H, W]``; uint8 input is scaled to [0, 1].

    ``pool="mean"`` averages the last feature map (translation invariant: it cannot say *where*
    things are); ``pool="flatten"`` keeps the spatial layout (for grid worlds, where positions are
    the task state). Without ``patch``: 3x3 stride-2 convs with GroupNorm. With ``patch=P``: a tile
    (patch) embedding, one PxP stride-P conv (each PxP tile of a grid-world frame becomes one
    feature vector, computed from that tile alone), then the further ``channels`` as 1x1 convs.
    """

    def __init__(self, in_shape: list[int], out_dim: int, channels: list[int] | None = None,
                 pool: str = "mean", patch: int | None = None, batch_norm: bool = False,
                 keypoints: bool = False) -> None:
        super().__init__()
        if pool not in ("mean", "flatten"):
            raise LatmosModelError(f"cnn encoder pool must be 'mean' or 'flatten', got {pool!r}")
        layers: list[nn.Module] = []
        c, h, w = in_shape
        if patch is None:
            for width in channels or [16, 32, 64]:
                layers += [nn.Conv2d(c, width, 3, stride=2, padding=1), nn.GroupNorm(1, width), nn.LeakyReLU()]
                c, h, w = width, (h + 1) // 2, (w + 1) // 2
        else:
            # patch (tile) embedding: one PxP stride-P conv maps each tile to a feature vector on its own
            # (like a ViT patch embedding), then 1x1 convs; no normalisation across the frame, so a
            # tile's code does not depend on the rest of the frame
            if isinstance(patch, bool) or not isinstance(patch, int) or patch < 1:
                raise LatmosModelError(f"cnn encoder patch must be a positive int, got {patch!r}")
            if h % patch or w % patch:
                raise LatmosModelError(f"cnn encoder patch {patch} does not divide the image size {h}x{w}")
            for i, width in enumerate(channels or [32, 32]):
                k = patch if i == 0 else 1
                layers += [nn.Conv2d(c, width, k, stride=k), nn.LeakyReLU()]
                c = width
            h, w = h // patch, w // patch
        if not isinstance(batch_norm, bool):
            raise LatmosModelError(f"cnn encoder batch_norm must be true or false, got {batch_norm!r}")
        self.conv = nn.Sequential(*layers)
        self.pool, self.patch = pool, patch
        feat = c if pool == "mean" else c * h * w
        # optional BatchNorm of the pooled features: removes what all frames share (the background,
        # which otherwise dominates the code and, through the input LayerNorm, shrinks the few
        # tiles that change from step to step); running statistics in eval mode
        self.norm = nn.BatchNorm1d(feat) if batch_norm else None
        if not isinstance(keypoints, bool):
            raise LatmosModelError(f"cnn encoder keypoints must be true or false, got {keypoints!r}")
        self.keypoints = keypoints
        if keypoints:  # per channel: the softmax-weighted mean cell position (x, y) in [-1, 1]
            gy, gx = torch.meshgrid(torch.linspace(-1, 1, h), torch.linspace(-1, 1, w), indexing="ij")
            self.register_buffer("grid", torch.stack([gx.flatten(), gy.flatten()], dim=1), persistent=False)
        self.fc = nn.Linear(feat + (2 * c if keypoints else 0), out_dim)

    # below this many frames the tile embedding runs as matrix products over the reshaped tiles: the
    # same function as the convs, without their per-call set-up, which dominates a search step's
    # 3-5 frames (measured 0.43 -> 0.25 ms per step on 32x32 frames); larger batches use the convs
    SMALL_BATCH = 16

    def split_tiles(self, x: torch.Tensor) -> torch.Tensor:
        """Frames ``[N, C, H, W]`` → their tiles, flattened in the conv weights' order ``[N, h*w, C*P*P]``."""
        return split_tiles(x, self.patch)

    def tile_codes(self, tiles: torch.Tensor) -> torch.Tensor:
        """The patch convs as matmuls on flattened tiles ``[..., C*P*P]`` (uint8 or float) → ``[..., C']``."""
        convs = [m for m in self.conv if isinstance(m, nn.Conv2d)]
        w0 = convs[0].weight.flatten(1)
        if tiles.dtype == torch.uint8:  # fold the 1/255 into the first weight
            tiles, w0 = tiles.to(w0.dtype), w0 / 255.0
        y = F.leaky_relu(F.linear(tiles, w0, convs[0].bias))
        for conv in convs[1:]:
            y = F.leaky_relu(F.linear(y, conv.weight.flatten(1), conv.bias))
        return y

    def _head(self, y: torch.Tensor, keypoints: torch.Tensor | None = None) -> torch.Tensor:
        """Feature map ``[N, C', h*w]`` → pool, BatchNorm, (keypoints), output layer."""
        pooled = y.mean(dim=-1) if self.pool == "mean" else y.flatten(1)
        if self.norm is not None:
            pooled = self.norm(pooled)
        if self.keypoints:
            if keypoints is None:  # per channel: softmax over the cells, mean (x, y)
                keypoints = (y.softmax(dim=-1) @ self.grid).flatten(1)
            # fc of [pooled, keypoints] as two products: a concatenation hands the BatchNorm a strided
            # gradient, whose backward was 20x slower
            feat = pooled.shape[1]
            return F.linear(pooled, self.fc.weight[:, :feat], self.fc.bias) + F.linear(keypoints, self.fc.weight[:, feat:])
        return self.fc(pooled)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.patch is not None and x.shape[0] <= self.SMALL_BATCH:
            return self._head(self.tile_codes(self.split_tiles(x)).transpose(1, 2))
        if x.dtype == torch.uint8:
            x = x.to(self.fc.weight.dtype) / 255.0
        return self._head(self.conv(x).flatten(2))

    def encode_tile_ids(self, vocab: torch.Tensor, ids: torch.Tensor) -> torch.Tensor:
        """``forward`` of frames given as tile ids: ``ids [N, h*w]`` index the tile vocabulary
        ``vocab [U, C*P*P]`` (from :func:`tile_vocabulary`). Each tile's code is computed once per
        distinct tile, not once per cell — the training-time shortcut for grid worlds, whose frames
        are made of a few dozen distinct tiles (the same function as ``forward``, tested)."""
        if self.patch is None:
            raise LatmosModelError("encode_tile_ids needs a patch (tile) encoder")
        codes = self.tile_codes(vocab)  # [U, C']
        keypoints = None
        if self.keypoints:
            # the cell softmax per channel from tile counts: sum_p exp(code[ids[n, p]]) (x_p, y_p) is
            # sum_u exp(code[u]) * (sum of the positions of the cells holding tile u); shifted by the
            # largest code among the tiles *present* in each frame, as softmax does (a constant per
            # frame and channel cancels; a shift by absent tiles could underflow to 0/0)
            n, hw = ids.shape
            count = codes.new_zeros(n, len(vocab)).scatter_add_(1, ids, codes.new_ones(n, hw))
            where = codes.new_zeros(n, len(vocab), 2).scatter_add_(1, ids[..., None].expand(n, hw, 2),
                                                                   self.grid[None].expand(n, hw, 2))
            absent = (count == 0)[..., None]
            shift = codes.detach()[None].masked_fill(absent, float("-inf")).amax(dim=1)  # [N, C']
            e = (codes[None] - shift[:, None, :]).masked_fill(absent, float("-inf")).exp()  # [N, U, C'], 0 if absent
            keypoints = (torch.einsum("nuk,nuc->nck", where, e)
                         / torch.einsum("nu,nuc->nc", count, e)[..., None]).flatten(1)
        return self._head(codes[ids].transpose(1, 2), keypoints)


def split_tiles(frames, patch: int):
    """Frames ``[N, C, H, W]`` (numpy array or tensor) → ``[N, h*w, C*P*P]``: row-major cells, each
    tile flattened channel-major like a conv weight — the one tile order of the patch encoder and
    :func:`tile_vocabulary`."""
    n, c, hh, ww = frames.shape
    h, w = hh // patch, ww // patch
    x = frames.reshape(n, c, h, patch, w, patch)
    x = x.permute(0, 2, 4, 1, 3, 5) if isinstance(x, torch.Tensor) else x.transpose(0, 2, 4, 1, 3, 5)
    return x.reshape(n, h * w, c * patch * patch)


def tile_vocabulary(frames: np.ndarray, patch: int) -> tuple[np.ndarray, np.ndarray]:
    """Split uint8 frames ``[N, C, H, W]`` into ``patch``-sized tiles and index their distinct contents.

    Returns ``(vocab [U, C*P*P] uint8, ids [N, h*w] int64)`` with ``vocab[ids[n]]`` = frame n's tiles
    in :meth:`CNNEncoder.split_tiles` order (row-major cells). Tiles are hashed (64-bit, seeded)
    and factorised; the result is then checked against every tile, and an exact sort-based
    ``np.unique`` is used in the (never yet seen) case of a hash collision.
    """
    import pandas as pd

    n, c, hh, ww = frames.shape
    if hh % patch or ww % patch:
        raise LatmosModelError(f"tile size {patch} does not divide the frame size {hh}x{ww}")
    h, w = hh // patch, ww // patch
    tiles = np.ascontiguousarray(split_tiles(frames, patch).reshape(n * h * w, c * patch * patch))
    k = tiles.shape[1]
    words = np.pad(tiles, ((0, 0), (0, (-k) % 4))).view(np.uint32) if k % 4 else tiles.view(np.uint32)
    coef = np.random.default_rng(0x7A11E5).integers(1, 2**63, words.shape[1], dtype=np.uint64) | np.uint64(1)
    key = np.zeros(len(tiles), dtype=np.uint64)
    for j in range(words.shape[1]):
        key += words[:, j].astype(np.uint64) * coef[j]  # wraps mod 2**64
    codes, uniq = pd.factorize(key)
    first = np.empty(len(uniq), dtype=np.int64)
    first[codes] = np.arange(len(tiles))  # any tile of each code: all are checked below
    vocab = tiles[first]
    if not np.array_equal(vocab[codes], tiles):  # a hash collision: fall back to the exact sort
        vocab, codes = np.unique(tiles, axis=0, return_inverse=True)
    return vocab, np.asarray(codes, dtype=np.int64).reshape(n, h * w)


def build_encoder(spec: dict[str, Any] | None, obs_shape: list[int]) -> tuple[nn.Module | None, int]:
    """Build the task-specific encoder of ``spec`` for observations of ``obs_shape``.

    Returns:
        (module or None, output dimension of the module or 0).
    """
    if not spec:
        return None, 0
    kind = spec.get("type")
    out_dim = int(spec.get("out_dim", 64))
    if kind == "mlp":
        return MLPEncoder(math.prod(obs_shape), out_dim, int(spec.get("hidden", 128))), out_dim
    if kind == "cnn":
        if len(obs_shape) != 3:
            raise LatmosModelError(f"cnn encoder needs image observations [C, H, W], got {obs_shape}")
        return CNNEncoder(list(obs_shape), out_dim, spec.get("channels"), spec.get("pool", "mean"),
                           spec.get("patch"), spec.get("batch_norm", False), spec.get("keypoints", False)), out_dim
    raise LatmosModelError(f"unknown encoder type {kind!r}; choose mlp or cnn")
