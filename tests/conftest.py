"""Shared fixtures: a tiny synthetic world in the real Ego-Exo4D layout and its segment table."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_world(tmp_path_factory) -> Path:
    """A small world (12 takes per scenario) written by the embedded-default generator."""
    from pipeline.egoexo.synthetic import SynthConfig, generate_world

    root = tmp_path_factory.mktemp("world")
    generate_world(root, seed=3, config=SynthConfig.small(takes_per_scenario=12, benchmark_min_instances=2))
    return root


@pytest.fixture(scope="session")
def tiny_table(tiny_world, tmp_path_factory) -> Path:
    """Omnivore segment table of ``tiny_world``."""
    from feature_extractors.job import extract_features

    out = tmp_path_factory.mktemp("features") / "segments.parquet"
    extract_features("omnivore", tiny_world, out, progress=False)
    return out


@pytest.fixture(scope="session")
def tiny_config_yaml(tmp_path_factory) -> Path:
    """A run config with a tiny model and 8 short epochs (fast on a 2-core CPU)."""
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(
        "name: tiny\nseed: 0\n"
        "augment: {k_train: 1, k_val: 1}\n"
        "model: {hidden_dim: 32, num_layers: 2, num_heads: 2, dropout: 0.0}\n"
        "train: {max_epochs: 8, batch_size: 16, lr: 0.003, warmup_steps: 5, accelerator: cpu, devices: 1, patience: 3}\n"
        "keystep: {hidden: 32, max_epochs: 20, patience: 5}\n"
        "baselines: {gru_max_epochs: 2}\n"
    )
    return p
