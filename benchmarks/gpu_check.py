"""GPU check for a lent accelerator (issue 26): one command, well under ten minutes on one GPU.

    python benchmarks/gpu_check.py             # on a machine with a CUDA GPU
    python benchmarks/gpu_check.py --smoke     # tiny sizes on the CPU: checks the script itself

1. Training throughput of the LATMOS trainer (:func:`pipeline.job.train.fit_acceptance`, the same
   code path as on the CPU) at the paper's batch size 4096 with the paper's model (attention,
   H = 256, 4 layers, 4 heads) on synthetic 1536-d sequences, in ``32-true`` and ``bf16-mixed``
   (autocast) precision: training sequences/s per precision.
2. Extraction: model-only segments/s of a randomly initialised full-size XCLIP built from its
   config (``xclip-base-patch32`` shape, 8 frames of 224 px; no download), fp32 and bf16.

Without a CUDA GPU (and without ``--smoke``) it prints why it has nothing to measure and exits 0.
Prints one JSON line per measurement; nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))  # the sibling benchmarks (run as a script)


def train_throughput(device: str, batch: int, n_takes: int, epochs: int, precision: str, hidden: int,
                     layers: int) -> dict:
    import torch
    from bench_pipeline import train_data

    from pipeline.core.model import TaskModelConfig
    from pipeline.job.train import TrainConfig, fit_acceptance

    emb, tr, va = train_data(n_takes)
    cfg = TaskModelConfig(obs_shape=[1536], hidden_dim=hidden, num_layers=layers, num_heads=4)
    accel = "gpu" if device == "cuda" else "cpu"
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        res = fit_acceptance(emb, tr, va, cfg, TrainConfig(
            max_epochs=epochs, batch_size=batch, accelerator=accel, precision=precision, patience=99,
            deterministic=False, threads=None, warmup_steps=1), tmp, progress=False)
        wall = time.perf_counter() - t0
    out = {"check": "train", "device": device, "precision": precision, "batch": batch, "hidden_dim": hidden,
           "layers": layers, "train_sequences": len(tr), "epochs": res.epochs,
           "fit_s": round(res.seconds, 2), "wall_s": round(wall, 2),
           "train_sequences_per_s": round(res.train_sequences_per_second, 1),
           "val_loss": round(res.val_metrics.get("val/loss", float("nan")), 4)}
    if device == "cuda":
        out["peak_gpu_mem_gb"] = round(torch.cuda.max_memory_allocated() / 2**30, 2)
        torch.cuda.reset_peak_memory_stats()
    return out


def tiny_xclip_config():
    """A tiny XCLIP (the test fixtures' shape, 2 frames of 32 px) for ``--smoke``."""
    from transformers import XCLIPConfig

    return XCLIPConfig(
        text_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 4},
        vision_config={"hidden_size": 32, "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 4,
                       "image_size": 32, "patch_size": 16, "num_frames": 2, "mit_hidden_size": 16,
                       "mit_intermediate_size": 32, "mit_num_hidden_layers": 1, "mit_num_attention_heads": 2},
        projection_dim=16, prompt_layers=1, prompt_num_attention_heads=2)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--smoke", action="store_true", help="tiny sizes on the CPU (no GPU needed)")
    ap.add_argument("--batch", type=int, default=4096)
    ap.add_argument("--takes", type=int, default=2000, help="synthetic takes (about 21 training sequences each)")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--xclip-batch", type=int, default=32)
    ap.add_argument("--xclip-iters", type=int, default=20)
    a = ap.parse_args(argv)
    import torch

    if a.smoke:
        device, a.batch, a.takes, a.epochs, a.xclip_batch, a.xclip_iters = "cpu", 32, 20, 1, 2, 1
        hidden, layers, xclip_cfg = 16, 1, tiny_xclip_config()
    elif torch.cuda.is_available():
        device, hidden, layers, xclip_cfg = "cuda", 256, 4, None
        print(json.dumps({"gpu": torch.cuda.get_device_name(0), "torch": torch.__version__}), flush=True)
    else:
        print("gpu_check: no CUDA GPU on this machine (torch.cuda.is_available() is False); nothing to measure. "
              "Run it where one is lent, or with --smoke for a tiny CPU run of the script.")
        return 0
    for precision in ("32-true", "bf16-mixed"):
        print(json.dumps(train_throughput(device, a.batch, a.takes, a.epochs, precision, hidden, layers)), flush=True)
    from bench_video import bench_full_size

    for row in bench_full_size(device, a.xclip_batch, a.xclip_iters, xclip_cfg):
        print(json.dumps({"check": "xclip_extraction", "full_size": xclip_cfg is None, **row}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
