"""Issue 22 tuning harness: tuning world seeds only (100, 101, 102). Prints LATMOS val metrics per family."""
import json, sys, time, os
from dataclasses import replace
from pathlib import Path
import numpy as np, torch
torch.set_num_threads(1)
from pipeline.job.config import load_config
from pipeline.job.run import augment_stage, extract_stage, train_stage
from pipeline.job.evaluate import acceptance_scores, by_family
from pipeline.job.augment import read_sequences
from pipeline.egoexo.store import read_segment_table
from pipeline.egoexo.synthetic import generate_world, SynthConfig
from pipeline.core.model import TaskModel

W = Path("/work/exp22")

def world(seed):
    root, feat = W / f"w{seed}", W / f"w{seed}" / "features" / "segments.parquet"
    if not feat.is_file():
        generate_world(root / "world", seed=seed, config=SynthConfig())
        extract_stage("omnivore", root / "world", feat, progress=False, splits=("train", "val", "test"))
    return root / "world", feat

def run(name, seed, overrides):
    cfg = load_config("demo", overrides)
    root, feat = world(seed)
    out = W / "runs" / f"{name}_s{seed}"
    t = time.time()
    ag = cfg.augment
    if not (out / "augment" / "val.parquet").is_file():
        augment_stage(feat, out / "augment", ag.k_train, ag.k_val, ag.mode, cfg.seed, ag.swap_prob,
                      families=dict(ag.families) or None, eval_families=list(ag.eval_families) or None,
                      labels=ag.labels, train_labels=ag.train_labels, neg_tail=ag.neg_tail, truth_root=root, force=True)
    if (out / "train" / "model" / "config.json").is_file():
        tr = {"model_dir": str(out / "train" / "model"), "epochs": json.load(open(out / "train" / "train_summary.json")).get("epochs")}
    else:
        tr = train_stage(feat, out / "augment", out / "train", cfg.model, cfg.train, cfg.seed, progress=False, force=True)
    table = read_segment_table(feat)
    model = TaskModel.from_pretrained(tr["model_dir"])
    res = {"name": name, "seed": seed, "overrides": overrides, "epochs": tr["epochs"], "sec": round(time.time() - t)}
    for split in ("val",):
        seqs = read_sequences(out / "augment" / f"{split}.parquet")
        p = acceptance_scores(model, table.embeddings, seqs)
        fam = by_family(p, seqs)
        res[split] = {f: {k: round(v, 3) for k, v in m.items() if k in ("step_accuracy", "auroc", "matched_auroc", "detected")} for f, m in fam.items()}
        # positives only: fraction of positive steps accepted
        pos = seqs.deviation < 0
        from pipeline.core.negatives import ragged_arange
        flat = np.repeat(seqs.offsets[:-1][pos], seqs.lengths[pos]) + ragged_arange(seqs.lengths[pos])
        res[split]["pos_accept"] = round(float((p[flat] > 0.5).mean()), 3)
    if model.step_head is not None:
        from pipeline.job.augment import take_sequences
        from pipeline.job.keystep import LabelSpace, latent_features
        space = LabelSpace.from_training(table.meta)
        pv = take_sequences(table.meta, "val")
        lat = latent_features(model, np.asarray(table.embeddings), pv)[pv.rows]
        with torch.no_grad():
            pred = model.step_logits(torch.from_numpy(lat)).argmax(-1).numpy()
        y = space.encode(table.meta["step_unique_id"].iloc[pv.rows])
        res["step_head_top1_val"] = round(float((pred[y >= 0] == y[y >= 0]).mean()), 3)
    sc = np.mean([res["val"][f]["matched_auroc"] for f in ("order", "skip", "repeat")])
    res["score"] = round(float(sc), 4)
    print(json.dumps(res), flush=True)
    with open(W / "log.jsonl", "a") as f:
        f.write(json.dumps(res) + "\n")

if __name__ == "__main__":
    name, seed, ov = sys.argv[1], int(sys.argv[2]), json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    run(name, seed, ov)
