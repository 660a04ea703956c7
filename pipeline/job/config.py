"""The main job's run configuration: typed sections loaded from a packaged name or a YAML path,
with dotted overrides (``{"data.root": ..., "seed": 1}``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from pipeline.core.config import load_typed
from pipeline.job.baselines import BaselineConfig
from pipeline.job.keystep import KeystepConfig
from pipeline.job.train import TrainConfig

__all__ = ["DataConfig", "AugmentConfig", "ModelSection", "RunConfig", "load_config"]


@dataclass
class DataConfig:
    root: str | None = None  # Ego-Exo4D root; None = generate the embedded default
    source: str = "omnivore"
    features: str | None = None  # an existing segment table (file or directory of parts)
    synth_seed: int = 0
    synth_size: str = "default"  # default (the procedure world) | small (the fast tests' world)

    def validate(self) -> None:
        from pipeline.core.errors import LatmosConfigError

        if self.synth_size not in ("default", "small"):
            raise LatmosConfigError(f"data.synth_size: {self.synth_size!r} is not one of default, small")


@dataclass
class AugmentConfig:
    """Negative synthesis (:mod:`pipeline.job.families`): the training mix and the evaluation sets."""

    k_train: float = 2.0  # training negatives per take and position, shared by the families by weight
    k_val: float = 1.0  # evaluation negatives per take and position, per family (val and test)
    mode: str = "uniform"  # the training family when `families` is empty
    swap_prob: float = 0.5  # training only: same-step instance swapping (see pipeline.job.augment.synthesize)
    families: dict[str, float] = field(default_factory=dict)  # training mix {family: weight}; {} = {mode: 1}
    eval_families: list[str] = field(default_factory=list)  # [] = every family
    labels: str = "auto"  # evaluation labels: auto (ground truth where the world has it) | truth | synthesis
    train_labels: str = "synthesis"  # training labels: synthesis (positives only) | truth

    def validate(self) -> None:
        from pipeline.core.errors import LatmosConfigError
        from pipeline.job.families import check_families, check_weights

        if self.families:
            check_weights(dict(self.families))
        if self.eval_families:
            check_families(list(self.eval_families))
        for key, allowed in (("labels", ("auto", "truth", "synthesis")), ("train_labels", ("synthesis", "truth"))):
            if getattr(self, key) not in allowed:
                raise LatmosConfigError(f"augment.{key}: {getattr(self, key)!r} is not one of {', '.join(allowed)}")
        for key in ("k_train", "k_val"):
            if not getattr(self, key) >= 0:
                raise LatmosConfigError(f"augment.{key}: must be >= 0, got {getattr(self, key)}")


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
    baselines: BaselineConfig = field(default_factory=BaselineConfig)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def load_config(name_or_path: str | Path | None = "demo",
                overrides: dict[str, Any] | list[str] | None = None) -> RunConfig:
    """Load a run config: a packaged name (``demo``, ``egoexo-omnivore``, ...) or a YAML path.

    ``overrides`` are dotted keys, e.g. ``{"data.root": "/data/egoexo", "seed": 1}`` (None values are
    skipped), or ``--set`` strings ``["seed=1"]``; see :func:`pipeline.core.config.load_typed`.
    """
    return load_typed(RunConfig, name_or_path, package="pipeline", folder="configs", overrides=overrides)
