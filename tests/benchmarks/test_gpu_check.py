"""benchmarks/gpu_check.py: a clean exit without a GPU, and its tiny CPU smoke mode."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parents[2] / "benchmarks" / "gpu_check.py"


def _run(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1", "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True, env=env, timeout=600)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU: the script would measure it")
def test_exits_cleanly_without_gpu():
    r = _run()
    assert r.returncode == 0, r.stderr
    assert "no CUDA GPU" in r.stdout and "Traceback" not in r.stderr


@pytest.mark.slow
def test_smoke_mode_on_cpu():
    r = _run("--smoke")
    assert r.returncode == 0, r.stderr
    rows = [json.loads(line) for line in r.stdout.splitlines() if line.startswith("{")]
    assert [(x["check"], x.get("precision")) for x in rows] == [
        ("train", "32-true"), ("train", "bf16-mixed"), ("xclip_extraction", "fp32"), ("xclip_extraction", "bf16")]
    assert all(x["device"] == "cpu" for x in rows)
    assert all(x.get("train_sequences_per_s", x.get("segments_per_s")) > 0 for x in rows)
