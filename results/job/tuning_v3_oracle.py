"""Protocol v3's diagnostic (issue 22): the main job's training on one-hot TRUE step ids instead of
the embeddings (ground-truth labels), on tuning world seed 100 (made by tuning_v3.py), for the
families given: can the model learn the rule when perception is perfect?

    PYTHONPATH=$PWD python results/job/tuning_v3_oracle.py NAME '{"model.backbone": "gru"}' uniform
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from pipeline.core.model import TaskModel
from pipeline.egoexo.store import read_segment_table
from pipeline.egoexo.synthetic import load_task_graphs
from pipeline.job.augment import build_split_set
from pipeline.job.config import load_config
from pipeline.job.evaluate import acceptance_metrics, acceptance_scores, by_family
from pipeline.job.run import _model_config
from pipeline.job.train import fit_acceptance

W = Path(os.environ.get("TUNE_DIR", "runs/tuning_v3"))


def main(name: str, overrides: dict, families: list[str]) -> dict:
    cfg = load_config("demo", overrides)
    table = read_segment_table(W / "w100/features/segments.parquet")
    truth = load_task_graphs(W / "w100/world")
    _, inv = np.unique(table.meta["step_unique_id"].astype("int64").to_numpy(), return_inverse=True)
    emb = np.eye(inv.max() + 1, dtype=np.float32)[inv]
    w = dict.fromkeys(families, 1.0)
    k = cfg.augment.k_train
    tr, _ = build_split_set(table.meta, "train", w, k, 0, truth)
    va, _ = build_split_set(table.meta, "val", w, 0.5, 10007, truth, share=False)

    def resample(epoch: int):
        return build_split_set(table.meta, "train", w, k, 1_000_003 * epoch, truth)[0]

    mc = replace(_model_config(cfg.model, emb.shape[1], {}), input_norm=False)
    with tempfile.TemporaryDirectory() as tmp:
        res = fit_acceptance(emb, tr, va, mc, replace(cfg.train, feature_noise=0.0), tmp, progress=False,
                             resample_train=resample)
        model = TaskModel.from_pretrained(res.model_dir)
        p, p_train = acceptance_scores(model, emb, va), acceptance_scores(model, emb, tr)
    out = {"name": name, "epochs": res.epochs,
           "train_acc": round(acceptance_metrics(p_train, tr)["step_accuracy"], 3),
           **{f: {key: round(m[key], 3) for key in ("step_accuracy", "auroc", "matched_auroc")}
              for f, m in by_family(p, va).items()}}
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(sys.argv[1], json.loads(sys.argv[2]), sys.argv[3].split(","))
