"""The main job's run configuration: typed sections loaded from a packaged name or a YAML path,
with dotted overrides (``{"data.root": ..., "seed": 1}``)."""

from __future__ import annotations

import copy
from dataclasses import asdict, dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

import yaml

from pipeline.core.errors import LatmosConfigError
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


_SECTIONS = {"data": DataConfig, "augment": AugmentConfig, "model": ModelSection, "train": TrainConfig,
             "keystep": KeystepConfig}


def _from_dict(d: dict[str, Any], origin: str) -> RunConfig:
    cfg = RunConfig()
    for key, value in d.items():
        if key in _SECTIONS:
            if not isinstance(value, dict):
                raise LatmosConfigError(f"{origin}: section {key!r} must be a mapping")
            cls = _SECTIONS[key]
            names = {f.name for f in fields(cls)}
            bad = set(value) - names
            if bad:
                raise LatmosConfigError(f"{origin}: unknown keys {sorted(bad)} in section {key!r}")
            setattr(cfg, key, cls(**{**asdict(getattr(cfg, key)), **value}))
        elif key in ("name", "seed"):
            setattr(cfg, key, value)
        else:
            raise LatmosConfigError(f"{origin}: unknown top-level key {key!r}")
    return cfg


def load_config(name_or_path: str | Path | None = "demo", overrides: dict[str, Any] | None = None) -> RunConfig:
    """Load a run config: a packaged name (``demo``, ``egoexo-omnivore``, ...) or a YAML path.

    ``overrides`` are dotted keys, e.g. ``{"data.root": "/data/egoexo", "seed": 1}``.
    """
    raw: dict[str, Any] = {}
    origin = "defaults"
    if name_or_path:
        p = Path(name_or_path)
        if p.suffix in (".yaml", ".yml") or p.exists():
            if not p.is_file():
                raise LatmosConfigError(f"{p}: config file not found")
            text, origin = p.read_text(), str(p)
        else:
            res = resources.files("pipeline") / "configs" / f"{name_or_path}.yaml"
            if not res.is_file():
                avail = sorted(f.name[:-5] for f in (resources.files("pipeline") / "configs").iterdir()
                               if f.name.endswith(".yaml"))
                raise LatmosConfigError(f"unknown config {name_or_path!r}; packaged configs: {', '.join(avail)}")
            text, origin = res.read_text(), f"configs/{name_or_path}.yaml"
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            raise LatmosConfigError(f"{origin}: invalid YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(raw, dict):
            raise LatmosConfigError(f"{origin}: expected a mapping at the top level")
    raw = copy.deepcopy(raw)
    for key, value in (overrides or {}).items():
        if value is None:
            continue
        node = raw
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    return _from_dict(raw, origin)
