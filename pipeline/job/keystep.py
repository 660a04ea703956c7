"""Key-step recognition: a head on the frozen task model's latent states vs a single-segment MLP.

The paper trains the sequence model with the acceptance decoder, then freezes it and trains a
key-step decoder on its latent states ``h_k`` (the acceptance decoder's shape, softmax over the
label space). Here:

* :func:`latent_features` runs the frozen :class:`TaskModel` over the *positive* (real) sequences and
  returns one latent vector per segment-table row (``h_k`` of the segment in its take's context).
* :func:`fit_head` trains a classifier ``Linear → LeakyReLU → Dropout → Linear`` on standardised
  features with AdamW and early stopping on a held-out 10 % of the *training takes* (never on val).
* LATMOS's head reads ``h_k`` together with the segment's own embedding (``features:
  latent+segment``, the paper's encoder concatenation), so the context is added to what the segment
  shows rather than replacing it; ``features: latent`` reads ``h_k`` alone.
* Baselines (:mod:`pipeline.job.baselines`): the same head on the single segment, on the segment
  plus its position, on the segment plus the mean of the previous segments, and the single head's
  probabilities decoded with training bigrams (Viterbi). All are evaluated on the same val and test
  segments (top-1 / top-5).

Label spaces (:class:`LabelSpace`): the training split's ``step_unique_id`` s (LATMOS's 629-style
space, written as ``label_mapping.csv`` with the benchmark's columns), or the official benchmark
``label_mapping.csv`` (278 classes). Segments whose step is outside the label space are counted and
left out of the metrics.

Benchmark predictions (:func:`write_predictions`): ``{"split", "label_space", "num_classes",
"predictions": {ego_segment_name: {"label_id": int, "top5": [[label_id, score], ...]}}}`` where score
is the softmax probability.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F
from torch import nn

from pipeline.core.errors import LatmosDataError
from pipeline.core.io import atomic_path, atomic_write_json
from pipeline.core.model import TaskModel
from pipeline.egoexo.readers import SkipLog
from pipeline.job.augment import SequenceSet
from pipeline.job.datamodule import as_tensor_readonly, collate_sequences

__all__ = ["LabelSpace", "KeystepConfig", "KeystepHead", "latent_features", "fit_head", "predict_proba", "keystep_methods",
           "topk_accuracy", "match_benchmark_rows", "write_predictions", "FittedHead"]


@dataclass
class LabelSpace:
    """Mapping ``step_unique_id`` ↔ class index ``label_id`` (0..C-1)."""

    frame: pd.DataFrame  # label_id, step_unique_id, step_name, scenario_name
    name: str

    @property
    def num_classes(self) -> int:
        return len(self.frame)

    @classmethod
    def from_training(cls, meta: pd.DataFrame, split: str = "train") -> LabelSpace:
        """All step ids of the training split, sorted (the LATMOS-style label space)."""
        tr = meta[meta["split"] == split]
        if len(tr) == 0:
            raise LatmosDataError(f"no {split!r} segments to build the label space from")
        g = (tr.dropna(subset=["step_unique_id"]).groupby("step_unique_id", sort=True)
             .agg(step_name=("step_name", "first"), scenario_name=("scenario", "first")).reset_index())
        g.insert(0, "label_id", np.arange(len(g)))
        g["step_unique_id"] = g["step_unique_id"].astype(int)
        return cls(g[["label_id", "step_unique_id", "step_name", "scenario_name"]], "training-split")

    @classmethod
    def from_benchmark(cls, mapping: pd.DataFrame) -> LabelSpace:
        return cls(mapping[["label_id", "step_unique_id", "step_name", "scenario_name"]].copy()
                   if "scenario_name" in mapping else mapping.assign(scenario_name=None), "benchmark")

    def encode(self, step_ids: pd.Series | np.ndarray) -> np.ndarray:
        """Class index per step id; -1 for ids outside the space (or missing)."""
        ids = pd.array(pd.Series(step_ids), dtype="Int64").to_numpy(dtype=np.int64, na_value=np.iinfo(np.int64).min)
        keys = self.frame["step_unique_id"].to_numpy(dtype=np.int64)
        order = np.argsort(keys)
        at = np.clip(np.searchsorted(keys[order], ids), 0, len(keys) - 1)
        hit = keys[order][at] == ids
        return np.where(hit, self.frame["label_id"].to_numpy(dtype=np.int64)[order][at], -1)

    def write_csv(self, path: str | Path) -> Path:
        with atomic_path(path) as tmp:
            self.frame.to_csv(tmp, index=False)
        return Path(path)


@dataclass
class KeystepConfig:
    """Training settings of the key-step heads."""

    hidden: int = 256
    dropout: float = 0.2
    lr: float = 2e-3
    weight_decay: float = 1e-4
    batch_size: int = 256
    max_epochs: int = 200
    patience: int = 15
    holdout_fraction: float = 0.1
    features: str = "latent+segment"  # LATMOS head input: latent (h_k only) | latent+segment (h_k and the segment)

    def validate(self) -> None:
        from pipeline.core.errors import LatmosConfigError

        if self.features not in ("latent", "latent+segment"):
            raise LatmosConfigError(f"keystep.features: {self.features!r} is not one of latent, latent+segment")


class KeystepHead(nn.Module):
    """Standardise → Linear → LeakyReLU → Dropout → Linear (the acceptance decoder's shape)."""

    def __init__(self, in_dim: int, num_classes: int, hidden: int = 256, dropout: float = 0.2) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(in_dim))
        self.register_buffer("std", torch.ones(in_dim))
        self.net = nn.Sequential(nn.Linear(in_dim, hidden), nn.LeakyReLU(), nn.Dropout(dropout),
                                 nn.Linear(hidden, num_classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.net((x - self.mean) / self.std)


@dataclass
class FittedHead:
    head: KeystepHead
    epochs: int
    holdout_top1: float


@torch.no_grad()
def latent_features(model: TaskModel, embeddings: np.ndarray, positives: SequenceSet, batch_size: int = 128) -> np.ndarray:
    """Latent state ``h_k`` of every row of the positive sequences, ``float32 [N_rows_total, H]``.

    Rows not covered by ``positives`` stay zero. The model is frozen (eval mode, no gradients).
    """
    model.eval()
    emb = as_tensor_readonly(embeddings)
    collate = collate_sequences(emb)
    out = np.zeros((len(embeddings), model.config.hidden_dim), dtype=np.float32)
    order = np.argsort(positives.lengths, kind="stable")
    for i in range(0, len(order), batch_size):
        items = [(int(j), positives.sequence(int(j)), -1) for j in order[i: i + batch_size]]
        b = collate(items)
        lat = model(b["obs"], b["mask"]).latent
        m = b["mask"]
        out[b["rows"][m].numpy()] = lat[m].numpy()
    return out


def _holdout_split(groups: np.ndarray, fraction: float, seed: int) -> np.ndarray:
    """Boolean mask of held-out samples: whole groups (takes), about ``fraction`` of them."""
    uniq = np.unique(groups)
    rng = np.random.default_rng(seed)
    n_hold = max(1, int(round(fraction * len(uniq)))) if len(uniq) > 1 else 0
    held = set(rng.choice(uniq, size=n_hold, replace=False).tolist()) if n_hold else set()
    return np.isin(groups, list(held))


def fit_head(x: np.ndarray, y: np.ndarray, groups: np.ndarray, num_classes: int, config: KeystepConfig,
             seed: int = 0) -> FittedHead:
    """Train a :class:`KeystepHead` on ``x [N, F]`` → ``y [N]`` (class indices ≥ 0).

    Early stopping uses whole held-out training takes (``groups`` = take per sample); the final
    head is the best epoch on that hold-out, retrained weights are not mixed with validation data.
    """
    if len(x) == 0:
        raise LatmosDataError("no training segments inside the label space")
    torch.manual_seed(seed)
    hold = _holdout_split(groups, config.holdout_fraction, seed)
    if hold.all() or not hold.any():
        hold = np.zeros(len(x), bool)
    xt, yt = torch.as_tensor(x[~hold]), torch.as_tensor(y[~hold])
    xh, yh = torch.as_tensor(x[hold]), torch.as_tensor(y[hold])
    head = KeystepHead(x.shape[1], num_classes, config.hidden, config.dropout)
    head.mean.copy_(xt.mean(0))
    head.std.copy_(xt.std(0).clamp_min(1e-6))
    opt = torch.optim.AdamW(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    gen = torch.Generator().manual_seed(seed)
    best, best_state, bad, epoch = -1.0, None, 0, 0
    for epoch in range(1, config.max_epochs + 1):  # noqa: B007 - the count is returned
        head.train()
        perm = torch.randperm(len(xt), generator=gen)
        for i in range(0, len(xt), config.batch_size):
            idx = perm[i: i + config.batch_size]
            loss = F.cross_entropy(head(xt[idx]), yt[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
        if len(xh) == 0:
            continue
        head.eval()
        with torch.no_grad():
            acc = float((head(xh).argmax(1) == yh).float().mean())
        if acc > best:
            best, bad = acc, 0
            best_state = {k: v.clone() for k, v in head.state_dict().items()}
        else:
            bad += 1
            if bad >= config.patience:
                break
    if best_state is not None:
        head.load_state_dict(best_state)
    return FittedHead(head.eval(), epoch, best)


@torch.no_grad()
def predict_proba(head: KeystepHead, x: np.ndarray) -> np.ndarray:
    head.eval()
    return head(torch.as_tensor(x, dtype=torch.float32)).softmax(-1).numpy()


def topk_accuracy(proba: np.ndarray, y: np.ndarray, k: int) -> float:
    if len(y) == 0:
        return float("nan")
    k = min(k, proba.shape[1])
    top = np.argpartition(-proba, k - 1, axis=1)[:, :k]
    return float((top == y[:, None]).any(axis=1).mean())


def match_benchmark_rows(meta: pd.DataFrame, bench: pd.DataFrame, tol: float = 1e-3,
                         skips: SkipLog | None = None) -> np.ndarray:
    """Segment-table row of each benchmark segment (same take, start and end within ``tol`` s); -1
    where none matches (counted in ``skips``)."""
    m = meta[["take_uid", "start_time", "end_time"]].reset_index().rename(columns={"index": "row"})
    b = bench[["take_uid", "start_time", "end_time"]].reset_index().rename(columns={"index": "bi"})
    j = b.merge(m, on="take_uid", suffixes=("", "_t"))
    j = j[((j["start_time"] - j["start_time_t"]).abs() <= tol) & ((j["end_time"] - j["end_time_t"]).abs() <= tol)]
    j = j.drop_duplicates("bi")
    out = np.full(len(bench), -1, dtype=np.int64)
    out[j["bi"].to_numpy()] = j["row"].to_numpy()
    if skips is not None and (out < 0).any():
        skips.add("benchmark segments without a segment-table row", str(bench["take_uid"].iloc[int(np.flatnonzero(out < 0)[0])]),
                  int((out < 0).sum()))
    return out


def write_predictions(path: str | Path, names: list[str], proba: np.ndarray, space: LabelSpace, split: str) -> Path:
    """Write benchmark predictions keyed by ``ego_segment_name`` (format in the module docstring)."""
    labels = space.frame["label_id"].to_numpy()
    k = min(5, proba.shape[1])
    top = np.argsort(-proba, axis=1)[:, :k]
    preds = {n: {"label_id": int(labels[t[0]]), "top5": [[int(labels[c]), round(float(p[c]), 6)] for c in t]}
             for n, t, p in zip(names, top, proba)}
    return atomic_write_json(path, {"split": split, "label_space": space.name, "num_classes": space.num_classes,
                                    "predictions": preds})


def _save_head(head: KeystepHead, path: Path) -> None:
    from safetensors.torch import save_file

    with atomic_path(path) as tmp:  # no pickles
        save_file({k: v.contiguous() for k, v in head.state_dict().items()}, str(tmp))


KEYSTEP_METHODS = ("latmos", "latent_only", "single", "position", "prev_mean", "viterbi")


def keystep_methods(emb: np.ndarray, latent: np.ndarray, head_in: np.ndarray, y: np.ndarray, split: np.ndarray,
                    takes: np.ndarray, positives: dict[str, SequenceSet], eval_splits: list[str], space: LabelSpace,
                    config: KeystepConfig, seed: int, baselines, skips: SkipLog, out_dir: Path) -> dict:
    """Key-step top-1/top-5 of LATMOS's head and the baselines (module docstring) on each split of
    ``eval_splits``, in the training split's label space. Writes the LATMOS and single heads and
    ``val_predictions.npz``. Per split: ``top1_latent`` / ``top1_single`` (LATMOS / single) and
    ``methods`` (every method)."""
    from pipeline.job.baselines import bigram_counts, keystep_features, viterbi_decode

    run_baselines = baselines is None or baselines.enabled
    feats = {"latmos": head_in, "single": emb}
    if run_baselines:
        if head_in is not latent:
            feats["latent_only"] = latent
        for kind in ("position", "prev_mean"):
            feats[kind] = sum(keystep_features(emb, p, kind) for p in positives.values())
    tr_rows = np.flatnonzero((split == "train") & (y >= 0))
    rows = {s: np.flatnonzero((split == s) & (y >= 0)) for s in eval_splits}
    for s in eval_splits:
        n_out = int(((split == s) & (y < 0)).sum())
        if n_out:
            skips.add(f"{s} segments with a step id outside the training label space", "", n_out)
    out: dict[str, dict] = {s: {"methods": {}} for s in eval_splits}
    probas: dict[str, dict[str, np.ndarray]] = {s: {} for s in eval_splits}
    for name, x in feats.items():
        fitted = fit_head(x[tr_rows], y[tr_rows], takes[tr_rows], space.num_classes, config, seed)
        if name in ("latmos", "single"):
            _save_head(fitted.head, out_dir / f"train_space_{'latent' if name == 'latmos' else name}_head.safetensors")
        for s in eval_splits:
            proba = predict_proba(fitted.head, x[positives[s].rows])  # every segment of the takes (Viterbi needs all)
            probas[s][name] = proba
            ok = y[positives[s].rows] >= 0
            out[s]["methods"][name] = {"top1": topk_accuracy(proba[ok], y[positives[s].rows][ok], 1),
                                       "top5": topk_accuracy(proba[ok], y[positives[s].rows][ok], 5),
                                       "epochs": fitted.epochs}
    if run_baselines:
        tr = positives["train"]
        alpha = baselines.smoothing if baselines is not None else 0.1
        counts = bigram_counts(y[tr.rows], tr.offsets, space.num_classes)
        prior = np.bincount(y[tr_rows], minlength=space.num_classes) + 1.0
        prior = prior / prior.sum()
        for s in eval_splits:
            path = viterbi_decode(probas[s]["single"], positives[s].offsets, counts, prior, alpha)
            ok = y[positives[s].rows] >= 0
            out[s]["methods"]["viterbi"] = {"top1": float((path[ok] == y[positives[s].rows][ok]).mean()),
                                            "top5": float("nan")}
    for s in eval_splits:
        m = out[s]["methods"]
        out[s].update(top1_latent=m["latmos"]["top1"], top5_latent=m["latmos"]["top5"],
                      top1_single=m["single"]["top1"], top5_single=m["single"]["top5"],
                      epochs_latent=m["latmos"]["epochs"], epochs_single=m["single"]["epochs"],
                      num_train_segments=int(len(tr_rows)), num_val_segments=int(len(rows[s])),
                      num_classes=space.num_classes, head_features=config.features)
    if "val" in eval_splits:
        pv = positives["val"]
        ok = y[pv.rows] >= 0
        np.savez_compressed(out_dir / "val_predictions.npz", rows=pv.rows[ok], y=y[pv.rows][ok],
                            latent=probas["val"]["latmos"][ok].astype(np.float32),
                            single=probas["val"]["single"][ok].astype(np.float32))
    return out
