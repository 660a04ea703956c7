"""The main job's run configuration: typed sections loaded from a packaged name or a YAML path,
with dotted overrides (``{"data.root": ..., "seed": 1}``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.core.config import load_typed
from pipeline.job.keystep import KeystepConfig
from pipeline.job.train import TrainConfig

__all__ = ["DataConfig", "AugmentConfig", "ModelSection", "RunConfig", "load_config"]


@dataclass
class DataConfig:
    root: str | None = None  # Ego-Exo4D root; None = generate the embedded default
    source: str = "omnivore"
    features: str | None = None  # an existing segment table (file or directory of parts)
    synth_seed: int = 0
    synth_size: str = "default"


@dataclass
class AugmentConfig:
    k_train: int = 2
    k_val: int = 1
    mode: str = "uniform"
    swap_prob: float = 0.5  # training only: same-step instance swapping (see pipeline.job.augment.synthesize)


@dataclass
class ModelSection:
    """The ``model`` section: a subset of :class:`pipeline.core.model.TaskModelConfig`'s fields."""

    hidden_dim: int = 256
    backbone: str = "attention"
    num_layers: int = 4
    num_heads: int = 4
    ff_dim: int | None = None
    dropout: float = 0.1
    max_len: int = 512
    positions: str = "sinusoidal"
    encoder: dict[str, Any] | None = None


@dataclass
class RunConfig:
    """A whole run; YAML files in ``pipeline/configs/`` hold these sections."""

    name: str = "demo"
    seed: int = 0
    data: DataConfig = field(default_factory=DataConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    model: ModelSection = field(default_factory=ModelSection)
    train: TrainConfig = field(default_factory=TrainConfig)
    keystep: KeystepConfig = field(default_factory=KeystepConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_config(name_or_path: str | Path | None = "demo",
                overrides: dict[str, Any] | list[str] | None = None) -> RunConfig:
    """Load a run config: a packaged name (``demo``, ``egoexo-omnivore``, ...) or a YAML path.

    ``overrides`` are dotted keys, e.g. ``{"data.root": "/data/egoexo", "seed": 1}`` (None values are
    skipped), or ``--set`` strings ``["seed=1"]``; see :func:`pipeline.core.config.load_typed`.
    """
    return load_typed(RunConfig, name_or_path, package="pipeline", folder="configs", overrides=overrides)
