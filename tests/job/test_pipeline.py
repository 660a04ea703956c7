"""The main job end to end: CLI, stages alone, resume, DDP, bad input."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main

REQUIRED = [("acceptance", "val", "step_accuracy"), ("acceptance", "val", "auroc"), ("keystep", "val", "top1_latent"),
            ("keystep", "val", "top1_single"), ("keystep_benchmark", "val", "top1_latent"),
            ("keystep_benchmark", "val", "top1_single")]


def _get(d, path):
    for p in path:
        d = d[p]
    return d


def test_run_end_to_end(tiny_world, tiny_config_yaml, tmp_path, capsys):
    run = tmp_path / "run"
    assert main(["run", "--config", str(tiny_config_yaml), "--root", str(tiny_world), "--out", str(run),
                 "--no-progress", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    m = json.loads((run / "metrics.json").read_text())
    for path in REQUIRED:
        v = _get(m, path)
        assert 0.0 <= v <= 1.0, path
    assert printed["acceptance.val.step_accuracy"] == m["acceptance"]["val"]["step_accuracy"]
    assert m["acceptance"]["val"]["step_accuracy"] > 0.6  # a few epochs of a tiny model beat chance (0.5)
    for f in ("config.yaml", "report.md", "features/segments.parquet", "augment/train.parquet", "augment/val.parquet",
              "train/model/config.json", "train/model/model.safetensors", "train/logs/metrics.csv",
              "keystep/label_mapping.csv", "keystep/benchmark_predictions_val.json",
              "keystep/benchmark_predictions_test.json"):
        assert (run / f).is_file(), f
    for png in ("training_curves", "p_accept_val", "latent_pca"):
        assert (run / "plots" / f"{png}.png").stat().st_size > 1000
    report = (run / "report.md").read_text()
    assert "plots/p_accept_val.png" in report and "Key-step recognition" in report
    preds = json.loads((run / "keystep" / "benchmark_predictions_test.json").read_text())
    name, p = next(iter(preds["predictions"].items()))
    assert name.startswith("test/") and name.endswith(".mp4")
    assert len(p["top5"]) == min(5, preds["num_classes"]) and p["top5"][0][0] == p["label_id"]
    # the world's val-only step id is counted, not silently mislabelled
    assert any("outside the training label space" in r for r in m["keystep_skips"])
    # every family x method on val, ground-truth labels (the small world has synth_world.json)
    fam = m["acceptance_by_family"]["val"]
    assert set(fam) == {"latmos", "latmos_gru", "scenario_rule", "style_break", "position", "step_bigram"}
    assert set(fam["latmos"]) == {"uniform", "scenario", "order", "skip", "repeat"}
    assert m["negatives"]["val"]["labels"] == "truth"
    assert set(m["keystep"]["val"]["methods"]) == {"latmos", "latent_only", "single", "position", "prev_mean", "viterbi"}
    assert (run / "plots" / "p_accept_order.png").stat().st_size > 1000
    assert "Acceptance by negative family and method (val)" in report and "Key-step top-1 by method" in report


def test_stages_alone_and_resume(tiny_world, tiny_table, tiny_config_yaml, tmp_path, capsys):
    aug, tr = tmp_path / "aug", tmp_path / "train"
    assert main(["augment", "--features", str(tiny_table), "--out", str(aug), "--k-train", "1"]) == 0
    base = ["train", "--features", str(tiny_table), "--augment", str(aug), "--out", str(tr), "--config",
            str(tiny_config_yaml), "--no-progress"]
    assert main(base + ["--epochs", "1"]) == 0
    first = json.loads((tr / "train_summary.json").read_text())
    assert first["epochs"] == 1
    assert main(base + ["--epochs", "2", "--ckpt-path", str(tr / "checkpoints" / "last.ckpt")]) == 0
    second = json.loads((tr / "train_summary.json").read_text())
    assert second["epochs"] == 2  # resumed: one more epoch, not two from scratch
    import pandas as pd

    log = pd.read_csv(tr / "logs" / "metrics.csv")
    assert sorted(log.dropna(subset=["val/loss"])["epoch"].unique().tolist()) == [0, 1]
    capsys.readouterr()
    assert main(["keystep", "--features", str(tiny_table), "--model", str(tr / "model"), "--out",
                 str(tmp_path / "run" / "keystep"), "--config", str(tiny_config_yaml)]) == 0
    assert main(["evaluate", "--features", str(tiny_table), "--model", str(tr / "model"), "--augment", str(aug),
                 "--out", str(tmp_path / "run"), "--train-dir", str(tr)]) == 0
    m = json.loads((tmp_path / "run" / "metrics.json").read_text())
    assert "keystep" in m and "acceptance" in m
    # each stage's directory holds the resolved config it ran with
    import yaml

    assert yaml.safe_load((aug / "config.yaml").read_text())["augment"]["k_train"] == 1
    assert yaml.safe_load((tr / "config.yaml").read_text())["train"]["max_epochs"] == 2
    assert yaml.safe_load((tmp_path / "run" / "keystep" / "config.yaml").read_text())["name"] == "tiny"
    run_config = (tmp_path / "run" / "config.yaml").read_text()  # evaluate's, the run directory had none
    assert yaml.safe_load(run_config)["data"]["features"] == str(tiny_table)
    assert main(["evaluate", "--features", str(tiny_table), "--model", str(tr / "model"), "--augment", str(aug),
                 "--out", str(tmp_path / "run"), "--train-dir", str(tr), "--set", "seed=7"]) == 0
    # a rerun of the stage replaces its whole output (MANIFEST rule), the resolved config included
    assert yaml.safe_load((tmp_path / "run" / "config.yaml").read_text())["seed"] == 7


@pytest.mark.slow
def test_ddp_two_processes_metrics_exact(tiny_table, tiny_config_yaml, tmp_path):
    """2-process CPU DDP trains unchanged, and its validation metric equals a 1-process evaluation
    of the same model on the same sequences (no sampler padding in validation)."""
    from pipeline.core.model import TaskModel
    from pipeline.egoexo.store import read_segment_table
    from pipeline.job.augment import read_sequences
    from pipeline.job.evaluate import acceptance_metrics, acceptance_scores
    from pipeline.job.run import augment_stage

    aug, tr = tmp_path / "aug", tmp_path / "train"
    augment_stage(tiny_table, aug, k_train=1, k_val=1)
    latmos = str(Path(sys.executable).with_name("latmos"))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([latmos, "train", "--features", str(tiny_table), "--augment", str(aug), "--out", str(tr),
                        "--config", str(tiny_config_yaml), "--epochs", "1", "--devices", "2", "--strategy", "ddp",
                        "--accelerator", "cpu", "--no-progress"], capture_output=True, text=True, env=env, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    summary = json.loads((tr / "train_summary.json").read_text())
    table = read_segment_table(tiny_table)
    val = read_sequences(aug / "val.parquet")
    ref = acceptance_metrics(acceptance_scores(TaskModel.from_pretrained(tr / "model"), table.embeddings, val), val)
    assert summary["val"]["val/step_accuracy"] == pytest.approx(ref["step_accuracy"], abs=1e-6)
    assert summary["val"]["val/sequence_accuracy"] == pytest.approx(ref["sequence_accuracy"], abs=1e-6)
    assert np.isfinite(summary["val"]["val/auroc"])


def test_bad_input_one_line_errors(tiny_world, tiny_table, tmp_path, capsys):
    assert main(["run", "--root", str(tmp_path / "nowhere"), "--out", str(tmp_path / "r"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "keystep_train.json: file not found" in err and "\n" not in err
    assert main(["run", "--features", str(tiny_table), "--source", "egovlpv2", "--out", str(tmp_path / "r2")]) == 2
    assert "does not match the requested 'egovlpv2'" in capsys.readouterr().err
    assert main(["run", "--config", "no-such-config", "--out", str(tmp_path / "r3")]) == 2
    assert "unknown config" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {max_epoch: 3}\n")
    assert main(["run", "--config", str(bad), "--out", str(tmp_path / "r4")]) == 2
    assert "bad.yaml: train.max_epoch: Key 'max_epoch' not in 'TrainConfig'" in capsys.readouterr().err


def test_train_stage_rejects_an_incomplete_augment_summary(tiny_table, tmp_path, capsys):
    from pipeline.job.run import augment_stage

    aug = tmp_path / "aug"
    augment_stage(tiny_table, aug, k_train=1, k_val=1)
    s = json.loads((aug / "augment_summary.json").read_text())
    del s["swap_prob"]
    (aug / "augment_summary.json").write_text(json.dumps(s))
    assert main(["train", "--features", str(tiny_table), "--augment", str(aug), "--out", str(tmp_path / "t"),
                 "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and "augment_summary.json: no swap_prob" in err and "\n" not in err


@pytest.mark.slow
def test_run_on_a_small_procedure_world(tmp_path, tiny_config_yaml):
    """The procedure world end to end: annotated test takes, val selects, metrics report val and test."""
    from pipeline.egoexo.synthetic import SynthConfig, generate_world

    root = tmp_path / "world"
    generate_world(root, seed=5, config=SynthConfig(takes_per_scenario=6, n_scenarios=2, benchmark_min_instances=2))
    run = tmp_path / "run"
    assert main(["run", "--config", str(tiny_config_yaml), "--root", str(root), "--out", str(run), "--no-progress"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert {"val", "test"} <= set(m["acceptance"]) and {"val", "test"} <= set(m["keystep"])
    assert m["negatives"]["test"]["labels"] == "truth" and "test" in m["acceptance_by_family"]
    assert "Acceptance by negative family and method (test)" in (run / "report.md").read_text()


def test_step_head_trains_alongside_acceptance(tiny_table, tmp_path):
    """train.step_loss_weight > 0: the model gets a step head over the training split's classes and
    its logged step loss falls; the latent state then names the step of most training segments."""
    import csv

    import torch

    from pipeline.core.model import TaskModel
    from pipeline.egoexo.store import read_segment_table
    from pipeline.job.augment import take_sequences
    from pipeline.job.config import ModelSection
    from pipeline.job.keystep import LabelSpace, latent_features
    from pipeline.job.run import augment_stage, train_stage
    from pipeline.job.train import TrainConfig

    augment_stage(tiny_table, tmp_path / "aug", k_train=1, k_val=1)
    cfg = TrainConfig(max_epochs=4, batch_size=16, lr=3e-3, warmup_steps=5, accelerator="cpu", patience=9,
                      step_loss_weight=1.0)
    res = train_stage(tiny_table, tmp_path / "aug", tmp_path / "tr", ModelSection(hidden_dim=32, num_layers=1,
                                                                                  num_heads=2, dropout=0.0), cfg,
                      progress=False)
    model = TaskModel.from_pretrained(res["model_dir"]).eval()
    table = read_segment_table(tiny_table)
    space = LabelSpace.from_training(table.meta)
    assert model.config.step_classes == space.num_classes
    assert model.config.meta["step_ids"] == space.frame["step_unique_id"].tolist()
    rows = [r for r in csv.DictReader(open(tmp_path / "tr" / "logs" / "metrics.csv")) if r.get("train/step_loss_epoch")]
    losses = [float(r["train/step_loss_epoch"]) for r in rows]
    assert len(losses) == 4 and losses[-1] < 0.7 * losses[0]
    pos = take_sequences(table.meta, "train")
    latent = latent_features(model, np.asarray(table.embeddings), pos)[pos.rows]
    with torch.no_grad():
        pred = model.step_logits(torch.from_numpy(latent)).argmax(-1).numpy()
    y = space.encode(table.meta["step_unique_id"].iloc[pos.rows])
    assert (pred == y).mean() > 0.5  # chance is 1 / num_classes
