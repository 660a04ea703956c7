"""Exact resume of ``latmos train``: 2 + 2 epochs == 4 epochs, and SIGKILL mid-run + resume ==
uninterrupted, bit for bit on CPU (weights, optimizer and scheduler state); logs continue."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest
import torch

from pipeline.cli import main


@pytest.fixture(scope="module")
def resume_setup(tiny_table, tmp_path_factory):
    """Augment tables and a config with dropout and resampled negatives (RNG in every epoch)."""
    d = tmp_path_factory.mktemp("resume")
    assert main(["augment", "--features", str(tiny_table), "--out", str(d / "aug"), "--k-train", "1"]) == 0
    cfg = d / "cfg.yaml"
    cfg.write_text("name: r\nseed: 0\n"
                   "model: {hidden_dim: 16, num_layers: 1, num_heads: 2, dropout: 0.1}\n"
                   "train: {max_epochs: 4, schedule_epochs: 4, batch_size: 16, lr: 0.003, warmup_steps: 3,"
                   " accelerator: cpu, devices: 1, patience: 99, feature_noise: 0.1}\n")
    return d, cfg


def _train(tiny_table, d: Path, cfg: Path, out: Path, *extra: str) -> int:
    return main(["train", "--features", str(tiny_table), "--augment", str(d / "aug"), "--out", str(out),
                 "--config", str(cfg), "--no-progress", *extra])


def _state(out: Path) -> dict:
    ck = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    return {"weights": ck["state_dict"], "optimizer": ck["optimizer_states"], "scheduler": ck["lr_schedulers"],
            "epoch": ck["epoch"], "step": ck["global_step"]}


def _assert_same(a: dict, b: dict) -> None:
    assert a["epoch"] == b["epoch"] and a["step"] == b["step"] and a["scheduler"] == b["scheduler"]
    assert a["weights"].keys() == b["weights"].keys()
    for k in a["weights"]:
        assert torch.equal(a["weights"][k], b["weights"][k]), k
    for sa, sb in zip(a["optimizer"], b["optimizer"]):
        for p in sa["state"]:
            for k, v in sa["state"][p].items():
                assert torch.equal(v, sb["state"][p][k]), (p, k)


@pytest.fixture(scope="module")
def four_epochs(resume_setup, tiny_table):
    d, cfg = resume_setup
    out = d / "four"
    assert _train(tiny_table, d, cfg, out) == 0
    return out


def test_two_plus_two_epochs_equal_four(resume_setup, tiny_table, four_epochs, capsys):
    d, cfg = resume_setup
    out = d / "parts"
    assert _train(tiny_table, d, cfg, out, "--max-epochs", "2") == 0
    assert _train(tiny_table, d, cfg, out, "--max-epochs", "4", "--ckpt-path",
                  str(out / "checkpoints" / "last.ckpt")) == 0
    assert "will be deleted" not in capsys.readouterr().err
    _assert_same(_state(out), _state(four_epochs))
    assert (out / "model" / "model.safetensors").read_bytes() == (four_epochs / "model" / "model.safetensors").read_bytes()
    # the logs continue: both parts kept, the merged log holds every epoch once
    assert sorted(p.parent.name for p in (out / "logs").glob("part-*/metrics.csv")) == ["part-0", "part-1"]
    log = pd.read_csv(out / "logs" / "metrics.csv")
    assert sorted(log.dropna(subset=["val/loss"])["epoch"].tolist()) == [0, 1, 2, 3]


@pytest.mark.slow
def test_sigkill_mid_run_and_resume_equals_uninterrupted(resume_setup, tiny_table, four_epochs):
    d, cfg = resume_setup
    out = d / "killed"
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
           "train", "--features", str(tiny_table), "--augment", str(d / "aug"), "--out", str(out), "--config",
           str(cfg), "--no-progress"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    last = out / "checkpoints" / "last.ckpt"
    t0 = time.time()
    while not last.is_file() and proc.poll() is None and time.time() - t0 < 300:
        time.sleep(0.05)
    time.sleep(0.3)  # into the next epoch
    assert proc.poll() is None, "training ended before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    # the killed run's directory is marked unfinished, and its lock (dead pid) is taken over
    assert '"status": "running"' in (out / "MANIFEST.json").read_text()
    assert _train(tiny_table, d, cfg, out, "--ckpt-path", str(last)) == 0
    _assert_same(_state(out), _state(four_epochs))
    assert (out / "model" / "model.safetensors").read_bytes() == (four_epochs / "model" / "model.safetensors").read_bytes()
