"""Train a LATMOS planner model (LATMOS-x or LATMOS-v) on DoorKey demonstrations.

A plain, seeded PyTorch loop (same config and seed → same weights on the same machine): Adam with
a cosine schedule, the paper's per-sequence mean cross-entropy (eq. 1/3), random batches of padded
index sequences. The image encoder (LATMOS-v) is trained jointly with the sequence model; it is
run once per *distinct* frame in a batch (:func:`sequence_logits`), which equals
``TaskModel.forward`` on the padded batch at every real step (a test checks it); the tile encoder
gets the frames as ids into their distinct tiles (:func:`pipeline.core.encoders.tile_vocabulary`), and
``batching="tree"`` evaluates whole demonstrations on their prefix tree (:func:`tree_loss`). The model is saved
with :meth:`TaskModel.save_pretrained`; ``config.meta`` records the observation type, env id,
training seeds and image size so that ``plan eval`` can check them.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from pipeline.core.backbones import GRUBackbone
from pipeline.core.encoders import tile_vocabulary
from pipeline.core.errors import LatmosConfigError, is_int, require_int
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.core.progress import progress_bar
from pipeline.planning.demos import NEGATIVE_RULES, DemoDataset, build_dataset, load_layouts
from pipeline.planning.env import check_env_id
from pipeline.planning.layouts import distinct_seeds
from pipeline.planning.observations import OBS_TYPES, default_tile_size

__all__ = ["PlannerTrainConfig", "TrainResult", "train_planner", "build_model", "sequence_logits", "PLANNER_KIND",
           "IMAGE_ENCODERS"]

PLANNER_KIND = "latmos-planner"
IMAGE_ENCODERS = ("patch", "cnn", "linear")
BATCHINGS = ("bucket", "tree")


@dataclass
class PlannerTrainConfig:
    """Everything that determines a trained planner model.

    Attributes:
        env_id, obs_type (``vector`` = LATMOS-x, ``image`` = LATMOS-v).
        train_seeds: env seeds the training layouts come from (default 0-999, a pool).
        train_layouts: train on the first this many *distinct* layouts among ``train_seeds`` (one seed
            each; default 36, the paper's budget); None: every seed, duplicates of a layout included.
        negatives: ``positive`` (default: negatives deviate with a step no demonstration takes there)
            or ``oracle`` (negatives deviate with a step the BFS oracle calls non-optimal); see
            :mod:`pipeline.planning.demos`.
        num_starts: random start states per layout (one positive demonstration each).
        max_neg_len: random steps after each deviation point (deviation included).
        image_size: target frame width in pixels (LATMOS-v); the tile size is ``image_size / width``.
        hidden_dim, backbone, num_layers, num_heads, dropout: the sequence model.
        image_encoder: the task-specific encoder of LATMOS-v. ``patch`` (default): a tile embedding —
            a conv with kernel = stride = the tile size maps every grid cell to a feature vector on
            its own, 1x1 convs follow, the map is flattened (it keeps *where* the agent, key and
            door are) and BatchNorm-ed (removes the background all frames share, without which the
            model stayed at the base-rate loss); ``cnn``: the model's 3x3 stride-2 convs down to a 1×1 map with a mean pool
            (the earlier default, which did not learn); ``linear``: no conv, the LayerNorm + input
            projection of the flattened frame.
        cnn_channels, cnn_out: channels and output width of the encoder. Default channels: ``patch``
            32 (tile embedding), then a 1x1 conv to 32 on 8x8 and 8 on 16x16
            (:func:`patch_channels_for`); ``cnn`` enough stride-2 layers (16, 32, 64, 64, ...) to
            bring the frame down to 1×1.
        keypoints: ``patch`` encoder only: also feed the output layer, per channel of the tile map,
            the softmax-weighted mean cell position (x, y) — object coordinates, as LATMOS-x is given.
        epochs, batch_size, lr, weight_decay, seed: optimisation.
        batching: ``bucket`` (default): random batches of ``batch_size`` sequences of similar length;
            ``tree`` (GRU, dropout 0): batches of whole demonstrations — a positive with all its negatives,
            about ``batch_size`` sequences — evaluated on their prefix tree (:func:`tree_loss`): the
            same per-sequence loss for several times less GRU work on long plans (16x16).
    """

    env_id: str = "MiniGrid-DoorKey-8x8-v0"
    obs_type: str = "vector"
    train_seeds: list[int] = field(default_factory=lambda: list(range(1000)))
    train_layouts: int | None = 36
    negatives: str = "positive"
    num_starts: int = 15
    max_neg_len: int = 4
    image_size: int = 32
    hidden_dim: int = 64
    backbone: str = "gru"
    num_layers: int = 2
    num_heads: int = 4
    dropout: float = 0.0
    image_encoder: str = "patch"
    cnn_channels: list[int] | None = None
    cnn_out: int = 64
    epochs: int = 14
    batch_size: int = 128
    lr: float = 2e-3
    weight_decay: float = 0.0
    seed: int = 0
    batching: str = "bucket"
    keypoints: bool = False

    def validate(self) -> None:
        check_env_id(self.env_id)
        if self.obs_type not in OBS_TYPES:
            raise LatmosConfigError(f"unknown --obs {self.obs_type!r}; choose vector or image")
        if self.image_encoder not in IMAGE_ENCODERS:
            raise LatmosConfigError(f"unknown image encoder {self.image_encoder!r}; choose patch, cnn or linear")
        if self.batching not in BATCHINGS:
            raise LatmosConfigError(f"unknown batching {self.batching!r}; choose bucket or tree")
        if self.batching == "tree" and self.backbone != "gru":
            raise LatmosConfigError("prefix-tree batches (batching='tree') need the gru backbone")
        if self.batching == "tree" and self.dropout > 0:
            # sequences sharing a prefix would share its dropout mask: no longer the per-sequence loss
            raise LatmosConfigError("prefix-tree batches (batching='tree') need dropout 0")
        if self.cnn_channels is not None:
            if not self.cnn_channels or not all(is_int(c) for c in self.cnn_channels):
                raise LatmosConfigError(f"cnn_channels must be a non-empty list of positive ints, got {self.cnn_channels!r}")
        if self.keypoints and not (self.obs_type == "image" and self.image_encoder == "patch"):
            raise LatmosConfigError("keypoints need image observations and the patch image encoder")
        if not self.train_seeds:
            raise LatmosConfigError("no training seeds")
        if self.negatives not in NEGATIVE_RULES:
            raise LatmosConfigError(f"unknown negatives {self.negatives!r}; choose {' or '.join(NEGATIVE_RULES)}")
        require_int("train_layouts", self.train_layouts, none_ok=True)
        for name in ("num_starts", "max_neg_len", "hidden_dim", "num_layers", "epochs", "batch_size", "image_size"):
            require_int(name, getattr(self, name))


@dataclass
class TrainResult:
    model: TaskModel
    out_dir: Path | None
    train_seconds: float
    data_seconds: float
    history: list[dict[str, float]]
    num_sequences: int
    num_steps: int


def build_model(cfg: PlannerTrainConfig, obs_shape: list[int], tile_size: int | None,
                layouts: list | None = None) -> TaskModel:
    """The TaskModel of ``cfg`` with planning metadata in ``config.meta`` (``layouts``: the training
    layouts, whose seeds and keys are recorded; default: every seed of ``cfg.train_seeds``)."""
    meta: dict[str, Any] = {
        "kind": PLANNER_KIND,
        "obs_type": cfg.obs_type,
        "env_id": cfg.env_id,
        "train_seeds": [int(la.seed) for la in layouts] if layouts is not None else [int(s) for s in cfg.train_seeds],
        "train_layout_keys": sorted({la.key for la in layouts}) if layouts is not None else None,
        "tile_size": tile_size,
        "image_size": list(obs_shape[1:]) if cfg.obs_type == "image" else None,
        "train_config": asdict(cfg),
    }
    common = dict(obs_shape=list(obs_shape), hidden_dim=cfg.hidden_dim, backbone=cfg.backbone,
                  num_layers=cfg.num_layers, num_heads=cfg.num_heads, dropout=cfg.dropout, max_len=512, meta=meta)
    if cfg.obs_type == "image" and cfg.image_encoder == "linear":
        # no conv encoder: the LayerNorm + input projection of the flattened frame is a jointly trained
        # one-layer full-frame encoder that keeps every pixel's position
        mc = TaskModelConfig(**common, encoder=None, input_norm=True)
    elif cfg.obs_type == "image" and cfg.image_encoder == "patch":
        if not tile_size:
            raise LatmosConfigError("the patch image encoder needs the tile size")
        mc = TaskModelConfig(**common, encoder={"type": "cnn", "out_dim": cfg.cnn_out, "patch": int(tile_size),
                                                "channels": list(cfg.cnn_channels or patch_channels_for(obs_shape, tile_size)),
                                                "pool": "flatten", "batch_norm": True,
                                                **({"keypoints": True} if cfg.keypoints else {})},
                             encoder_concat=False, input_norm=True)
    elif cfg.obs_type == "image":
        mc = TaskModelConfig(**common, encoder={"type": "cnn", "out_dim": cfg.cnn_out,
                                                "channels": list(cfg.cnn_channels or cnn_channels_for(obs_shape))},
                             encoder_concat=False, input_norm=True)
    else:  # LATMOS-x: the explicit vector goes straight into the sequence model
        mc = TaskModelConfig(**common, encoder=None, input_norm=False)
    return TaskModel(mc)


def patch_channels_for(obs_shape: list[int], tile_size: int, max_code: int = 2048) -> list[int]:
    """Default channels of the tile encoder: a 32-d tile embedding, then a 1x1 conv to as many
    channels (8 to 32) as keep the flattened code at most ``max_code`` wide where 8 channels allow
    it (grids of up to 256 cells) — 32 on 8x8 (64 cells), 8 on 16x16 (256 cells), where a
    32-channel map (8192 features per frame) made training 3x slower."""
    cells = (obs_shape[1] // tile_size) * (obs_shape[2] // tile_size)
    return [32, max(8, min(32, max_code // max(1, cells)))]


def cnn_channels_for(obs_shape: list[int]) -> list[int]:
    """Channels of stride-2 conv layers that bring a ``[C, H, W]`` frame down to 1×1."""
    n = max(1, math.ceil(math.log2(max(obs_shape[1:]))))
    return [min(64, 16 * 2 ** i) for i in range(n)]


def sequence_logits(model: TaskModel, table: torch.Tensor, idx: torch.Tensor, mask: torch.Tensor,
                    tiles: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Acceptance logits ``[B, T, 2]`` of index sequences ``idx [B, T]`` over an observation table.

    Encodes each distinct observation of the batch once, then runs the backbone and head; equal to
    ``model(table[idx], mask).accept_logits`` at real steps in eval mode (padding is on the right,
    the backbone is causal). In training mode a BatchNorm encoder normalises over the batch's
    distinct frames here (over all real frames in ``forward``). ``tiles = (vocab, ids)`` (from
    :func:`pipeline.core.encoders.tile_vocabulary` of the table) encodes the frames from their tile ids,
    each distinct tile once (patch encoders; the same function, several times faster).
    """
    (x,) = _embed_distinct(model, table, tiles, (idx, mask))
    latent = model.backbone(x) * mask[..., None].to(x.dtype)
    return model.accept_head(latent)


def _embed_distinct(model: TaskModel, table: torch.Tensor, tiles: tuple[torch.Tensor, torch.Tensor] | None,
                    *padded: tuple[torch.Tensor, torch.Tensor]) -> list[torch.Tensor]:
    """Backbone inputs ``[B, T, H]`` for each padded ``(idx, mask)``, encoding every distinct
    observation of all of them once, in one call (so a BatchNorm sees each frame once)."""
    uniq, inv = torch.unique(torch.cat([idx[mask] for idx, mask in padded]), return_inverse=True)
    emb = model.embed_obs(table[uniq]) if tiles is None else model.embed_tile_ids(tiles[0], tiles[1][uniq])
    out, start = [], 0
    for idx, mask in padded:
        mask = mask.to(emb.device)
        n = int(mask.sum())
        x = emb.new_zeros(*idx.shape, emb.shape[-1])
        x[mask] = emb[inv[start:start + n].to(emb.device)]
        out.append(x)
        start += n
    return out


def _padded(seqs: list[np.ndarray], labels: list[np.ndarray]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Right-padded ``idx``, ``lab`` and ``mask`` ``[len(seqs), longest]`` of index sequences."""
    t = max((len(q) for q in seqs), default=1)
    idx = torch.zeros(len(seqs), t, dtype=torch.long)
    lab = torch.zeros(len(seqs), t, dtype=torch.long)
    mask = torch.zeros(len(seqs), t, dtype=torch.bool)
    for r, (q, y) in enumerate(zip(seqs, labels)):
        idx[r, :len(q)] = torch.from_numpy(q)
        lab[r, :len(q)] = torch.from_numpy(y)
        mask[r, :len(q)] = True
    return idx, lab, mask


def tree_loss(model: TaskModel, table: torch.Tensor, data: DemoDataset, group_list: list[np.ndarray],
              tiles: tuple[torch.Tensor, torch.Tensor] | None = None) -> tuple[torch.Tensor, int, int]:
    """The per-sequence mean cross-entropy of whole demonstrations, computed on their prefix tree.

    A demonstration's negatives repeat its positive's prefix, so the GRU runs once over each positive
    (keeping every layer's state at every step, :meth:`GRUBackbone.layer_states`) and each negative
    only over its own tail, continued from the positive's state at its branch point. A prefix step
    of the positive is weighted by the sum of ``1 / len`` of the sequences that contain it, so the
    loss equals the mean over these sequences of their mean step loss, as in ``_loss`` (tested);
    the GRU work drops from the sum of all sequence lengths to the size of the tree.

    Returns:
        (loss, correct steps, steps), steps counted per sequence as in ``_loss``.
    """
    if not isinstance(model.backbone, GRUBackbone):
        raise LatmosConfigError("prefix-tree batches (batching='tree') need the gru backbone")
    negs = [(gi, j) for gi, g in enumerate(group_list) for j in g[1:]]
    branch = [int(data.branch[j]) for _, j in negs]
    p_idx, p_lab, p_mask = _padded([data.sequences[g[0]] for g in group_list], [data.labels[g[0]] for g in group_list])
    t_idx, t_lab, t_mask = _padded([data.sequences[j][k:] for (_, j), k in zip(negs, branch)],
                                   [data.labels[j][k:] for (_, j), k in zip(negs, branch)])
    # per-step weights: 1/len of every sequence that contains the step (a positive's prefix step is in
    # the positive and in each negative branching after it); multiplicities count steps as _loss does
    # (vectorised: +1/n and +1 on [0, k) of the positive's row, as differences at 0 and k, then cumsum)
    g_of = np.array([gi for gi, _ in negs], dtype=np.int64)
    k_of = np.array(branch, dtype=np.int64)
    inv_n = 1.0 / np.array([len(data.sequences[j]) for _, j in negs], dtype=np.float64)
    n_groups, width = p_mask.shape
    d_w, d_m = np.zeros((n_groups, width + 1)), np.zeros((n_groups, width + 1), dtype=np.int64)
    np.add.at(d_w, (g_of, 0), inv_n)
    np.add.at(d_w, (g_of, k_of), -inv_n)
    np.add.at(d_m, (g_of, 0), 1)
    np.add.at(d_m, (g_of, k_of), -1)
    w_pos = p_mask.double() / p_mask.sum(1, keepdim=True) + torch.from_numpy(np.cumsum(d_w, 1)[:, :width])
    mult = p_mask.long() + torch.from_numpy(np.cumsum(d_m, 1)[:, :width])
    w_tail = t_mask.double() * torch.from_numpy(inv_n)[:, None]
    x_pos, x_tail = _embed_distinct(model, table, tiles, (p_idx, p_mask), (t_idx, t_mask))
    dev = x_pos.device
    p_lab, t_lab, t_mask = p_lab.to(dev), t_lab.to(dev), t_mask.to(dev)
    s_pos = model.backbone.layer_states(x_pos)  # [G, L, layers, H]
    rows = torch.tensor([gi for gi, _ in negs], dtype=torch.long, device=dev)
    cols = torch.tensor(branch, dtype=torch.long, device=dev) - 1
    s_tail = model.backbone.layer_states(x_tail, s_pos[rows, cols])
    logit_pos, logit_tail = model.accept_head(s_pos[:, :, -1]), model.accept_head(s_tail[:, :, -1])
    # a negative's prefix is its positive's (build_dataset checks the ids; both are labelled 1 there);
    # padded entries have weight 0
    ce_pos = F.cross_entropy(logit_pos.reshape(-1, 2), p_lab.reshape(-1), reduction="none")
    ce_tail = F.cross_entropy(logit_tail.reshape(-1, 2), t_lab.reshape(-1), reduction="none")
    loss = ((ce_pos * w_pos.to(dev, ce_pos.dtype).reshape(-1)).sum()
            + (ce_tail * w_tail.to(dev, ce_tail.dtype).reshape(-1)).sum()) / (len(group_list) + len(negs))
    ok_pos = (logit_pos.argmax(-1) == p_lab).cpu()
    ok_tail = ((logit_tail.argmax(-1) == t_lab) & t_mask).cpu()
    correct = int((ok_pos.long() * mult).sum() + ok_tail.sum())
    return loss, correct, int(mult.sum() + t_mask.sum())


def _tree_batches(groups: list[np.ndarray], order: np.ndarray, per_batch: int):
    for i in range(0, len(order), per_batch):
        yield [groups[g] for g in order[i:i + per_batch]]


def _batches(data: DemoDataset, order: np.ndarray, batch_size: int):
    for i in range(0, len(order), batch_size):
        sel = order[i:i + batch_size]
        yield _padded([data.sequences[j] for j in sel], [data.labels[j] for j in sel])


def _bucketed_order(data: DemoDataset, rng: np.random.Generator, batch_size: int, pool: int = 32) -> np.ndarray:
    """A random order whose consecutive ``batch_size`` chunks hold sequences of similar length
    (sorted within random pools of ``pool`` batches, batch order shuffled): less padding."""
    order = rng.permutation(len(data))
    lengths = np.array([len(s) for s in data.sequences])
    chunks = []
    for i in range(0, len(order), pool * batch_size):
        part = order[i:i + pool * batch_size]
        part = part[np.argsort(lengths[part], kind="stable")]
        chunks += [part[j:j + batch_size] for j in range(0, len(part), batch_size)]
    return np.concatenate([chunks[i] for i in rng.permutation(len(chunks))])


def _loss(logits: torch.Tensor, lab: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    ce = F.cross_entropy(logits.reshape(-1, 2), lab.reshape(-1), reduction="none").view_as(lab)
    m = mask.to(ce.dtype)
    per_seq = (ce * m).sum(1) / m.sum(1).clamp(min=1)  # 1/K_j sum_k H(.), then the mean over sequences
    correct = ((logits.argmax(-1) == lab) & mask).sum()
    return per_seq.mean(), correct


def train_planner(cfg: PlannerTrainConfig, out_dir: str | Path | None = None, progress: bool = False,
                  log=None, threads: int | None = 1) -> TrainResult:
    """Build the demonstration set of ``cfg``, train the model, save it to ``out_dir`` (if given).

    ``threads`` sets ``torch.set_num_threads`` (default 1: these models are small, and on a shared
    2-core machine two threads were measured 3–10× slower than one).
    """
    cfg.validate()
    if threads:
        torch.set_num_threads(int(threads))
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    t0 = time.perf_counter()
    seeds = list(cfg.train_seeds)
    if cfg.train_layouts is not None:
        seeds = distinct_seeds(cfg.env_id, seeds, cfg.train_layouts)
    layouts = load_layouts(cfg.env_id, seeds)
    widths = {la.width for la in layouts}
    tile = default_tile_size(layouts[0].width, cfg.image_size) if cfg.obs_type == "image" else None
    if len(widths) != 1:
        raise LatmosConfigError(f"training layouts have different sizes {sorted(widths)}")
    data = build_dataset(layouts, cfg.obs_type, cfg.num_starts, cfg.seed, cfg.max_neg_len, tile_size=tile,
                         negatives=cfg.negatives)
    data_seconds = time.perf_counter() - t0
    if log:
        log(f"data: {len(layouts)} layouts ({len({la.key for la in layouts})} distinct), {cfg.negatives} negatives, {len(data)} sequences ({int(data.is_positive.sum())} positive), "
            f"{data.num_steps} steps, {len(data.table)} distinct observations ({data_seconds:.1f} s)")
    model = build_model(cfg, data.obs_shape, tile, layouts)
    table = torch.from_numpy(data.table)
    tiles = None
    if cfg.obs_type == "image" and cfg.image_encoder == "patch":
        # frames as ids into their few dozen distinct tiles: each tile is embedded once per batch
        t2 = time.perf_counter()
        vocab, ids = tile_vocabulary(data.table, int(tile))
        tiles = (torch.from_numpy(vocab), torch.from_numpy(ids))
        data_seconds += time.perf_counter() - t2
        if log:
            log(f"tiles: {len(vocab)} distinct {tile}x{tile} tiles in {ids.size} cells ({time.perf_counter() - t2:.1f} s)")
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    if cfg.batching == "tree":
        groups = data.groups()
        per_batch = max(1, round(cfg.batch_size * len(groups) / len(data)))  # demonstrations per batch
        n_batches = math.ceil(len(groups) / per_batch)
    else:
        n_batches = math.ceil(len(data) / cfg.batch_size)
    total = cfg.epochs * n_batches
    # the schedule of pipeline.core.optim.lr_factor(i, total), written with pi * i / total instead of
    # pi * (i / total): they differ in the last bit, and this form reproduces the documented models
    # (docs/planning.md) bit for bit
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda i: 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * min(i, total) / max(1, total))))
    history: list[dict[str, float]] = []
    t1, c1 = time.perf_counter(), time.process_time()
    model.train()
    with progress_bar(total, desc=f"train {cfg.obs_type}", unit="batch", enable=progress) as bar:
        for epoch in range(cfg.epochs):
            tot_loss, tot_correct, tot_steps = 0.0, 0, 0
            if cfg.batching == "tree":
                batches = ((*tree_loss(model, table, data, gl, tiles), sum(len(g) for g in gl))
                           for gl in _tree_batches(groups, rng.permutation(len(groups)), per_batch))
            else:
                batches = ((*_loss(sequence_logits(model, table, idx, mask, tiles), lab, mask), int(mask.sum()), len(idx))
                           for idx, lab, mask in _batches(data, _bucketed_order(data, rng, cfg.batch_size),
                                                          cfg.batch_size))
            for loss, correct, steps, n_seq in batches:
                opt.zero_grad(set_to_none=True)
                loss.backward()
                torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
                opt.step()
                sched.step()
                tot_loss += float(loss.detach()) * n_seq
                tot_correct += int(correct)
                tot_steps += int(steps)
                bar.update(1)
            rec = {"epoch": epoch + 1, "loss": tot_loss / len(data), "step_accuracy": tot_correct / tot_steps,
                   "seconds": time.perf_counter() - t1}
            history.append(rec)
            if log:
                log(f"epoch {epoch + 1}/{cfg.epochs}: loss {rec['loss']:.4f}, step accuracy {rec['step_accuracy']:.4f}, "
                    f"{rec['seconds']:.0f} s")
    model.eval()
    train_seconds = time.perf_counter() - t1
    # CPU seconds of this process next to the wall time: on a shared machine the wall time depends on the load
    model.config.meta["training"] = {"train_seconds": round(train_seconds, 2),
                                     "train_cpu_seconds": round(time.process_time() - c1, 2),
                                     "data_seconds": round(data_seconds, 2),
                                     "torch_threads": torch.get_num_threads(), "final": history[-1] if history else None,
                                     "num_sequences": len(data), "num_steps": data.num_steps}
    out = None
    if out_dir is not None:
        out = model.save_pretrained(out_dir)
    return TrainResult(model, out, train_seconds, data_seconds, history, len(data), data.num_steps)
