"""Protocol v3's tuning harness (issue 22): one candidate on one tuning world seed (100, 101 or 102),
LATMOS's val metrics per family, appended to ``$TUNE_DIR/log.jsonl`` (records: tuning_v3_runs.jsonl).

    PYTHONPATH=$PWD python results/job/tuning_v3.py NAME SEED '{"train.max_epochs": 30, ...}'
"""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.core.model import TaskModel
from pipeline.core.negatives import ragged_arange
from pipeline.egoexo.store import read_segment_table
from pipeline.egoexo.synthetic import SynthConfig, generate_world
from pipeline.job.augment import read_sequences, take_sequences
from pipeline.job.config import load_config
from pipeline.job.evaluate import acceptance_scores, by_family
from pipeline.job.keystep import LabelSpace, latent_features
from pipeline.job.run import augment_stage, extract_stage, train_stage

W = Path(os.environ.get("TUNE_DIR", "runs/tuning_v3"))
KEYS = ("step_accuracy", "auroc", "matched_auroc", "detected")


def world(seed: int) -> tuple[Path, Path]:
    root, feat = W / f"w{seed}", W / f"w{seed}" / "features" / "segments.parquet"
    if not feat.is_file():
        generate_world(root / "world", seed=seed, config=SynthConfig())
        extract_stage("omnivore", root / "world", feat, progress=False, splits=("train", "val", "test"))
    return root / "world", feat


def run(name: str, seed: int, overrides: dict) -> dict:
    cfg = load_config("demo", overrides)
    root, feat = world(seed)
    out = W / "runs" / f"{name}_s{seed}"
    t = time.time()
    ag = cfg.augment
    if not (out / "augment" / "val.parquet").is_file():
        augment_stage(feat, out / "augment", ag.k_train, ag.k_val, ag.mode, cfg.seed, ag.swap_prob,
                      families=dict(ag.families) or None, eval_families=list(ag.eval_families) or None,
                      labels=ag.labels, train_labels=ag.train_labels, neg_tail=ag.neg_tail, truth_root=root, force=True)
    model_dir = out / "train" / "model"
    if not (model_dir / "config.json").is_file():
        train_stage(feat, out / "augment", out / "train", cfg.model, cfg.train, cfg.seed, progress=False, force=True)
    epochs = json.loads((out / "train" / "train_summary.json").read_text()).get("epochs")
    table = read_segment_table(feat)
    model = TaskModel.from_pretrained(model_dir)
    res = {"name": name, "seed": seed, "overrides": overrides, "epochs": epochs, "sec": round(time.time() - t)}
    seqs = read_sequences(out / "augment" / "val.parquet")
    p = acceptance_scores(model, table.embeddings, seqs)
    res["val"] = {f: {k: round(v, 3) for k, v in m.items() if k in KEYS} for f, m in by_family(p, seqs).items()}
    pos = seqs.deviation < 0
    flat = np.repeat(seqs.offsets[:-1][pos], seqs.lengths[pos]) + ragged_arange(seqs.lengths[pos])
    res["val"]["pos_accept"] = round(float((p[flat] > 0.5).mean()), 3)  # positives' steps accepted
    if model.step_head is not None:  # the step head's own key-step top-1 on the val takes
        space = LabelSpace.from_training(table.meta)
        pv = take_sequences(table.meta, "val")
        lat = latent_features(model, np.asarray(table.embeddings), pv)[pv.rows]
        with torch.no_grad():
            pred = model.step_logits(torch.from_numpy(lat)).argmax(-1).numpy()
        y = space.encode(table.meta["step_unique_id"].iloc[pv.rows])
        res["step_head_top1_val"] = round(float((pred[y >= 0] == y[y >= 0]).mean()), 3)
    res["score"] = round(float(np.mean([res["val"][f]["matched_auroc"] for f in ("order", "skip", "repeat")])), 4)
    print(json.dumps(res), flush=True)
    W.mkdir(parents=True, exist_ok=True)
    with open(W / "log.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")
    return res


if __name__ == "__main__":
    torch.set_num_threads(1)
    seed = int(sys.argv[2])
    if seed not in (100, 101, 102):
        sys.exit("error: SEED: tuning world seeds are 100, 101, 102")
    run(sys.argv[1], seed, json.loads(sys.argv[3]) if len(sys.argv) > 3 else {})
