"""The main job's run configuration: typed sections loaded from a packaged name or a YAML path,
with dotted overrides (``{"data.root": ..., "seed": 1}``)."""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields, make_dataclass
from pathlib import Path
from typing import Any, get_type_hints

from pipeline.core.config import load_typed
from pipeline.core.errors import LatmosConfigError, require_int, require_real
from pipeline.core.model import TaskModelConfig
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
    synth_size: str = "default"  # default (procedure world) | small (fast tests) | eighth..full (keystep scale)

    def validate(self) -> None:
        from pipeline.core.errors import LatmosConfigError
        from pipeline.egoexo.synthetic import SIZES

        if self.synth_size not in SIZES:
            raise LatmosConfigError(f"data.synth_size: {self.synth_size!r} is not one of {', '.join(SIZES)}")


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
    neg_tail: int | None = None  # training negatives end this many steps after their first wrong step (None: whole)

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
        if self.neg_tail is not None:
            require_int("augment.neg_tail", self.neg_tail, 0)
        for key in ("k_train", "k_val"):
            if not getattr(self, key) >= 0:
                raise LatmosConfigError(f"augment.{key}: must be >= 0, got {getattr(self, key)}")


# Set from the data (observation shape, feature provenance, a discrete vocabulary), not from a config.
_FROM_DATA = ("obs_shape", "meta", "next_vocab", "step_classes")


def _model_section() -> type:
    """ModelSection: :class:`TaskModelConfig`'s fields (types and defaults) minus :data:`_FROM_DATA`,
    derived so that the two cannot drift; validated by TaskModelConfig's own rules."""
    hints = get_type_hints(TaskModelConfig)
    specs = []
    for f in fields(TaskModelConfig):
        if f.name in _FROM_DATA:
            continue
        kw = {"default": f.default} if f.default is not MISSING else {"default_factory": f.default_factory}
        specs.append((f.name, hints[f.name], field(**kw)))

    def validate(self) -> None:
        TaskModelConfig(obs_shape=[1], **asdict(self)).validate()

    doc = "The ``model`` section: every field of :class:`pipeline.core.model.TaskModelConfig` but " + \
          ", ".join(_FROM_DATA) + " (those come from the data)."
    return make_dataclass("ModelSection", specs, namespace={"validate": validate, "__doc__": doc,
                                                            "__module__": __name__})


ModelSection = _model_section()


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

    def validate(self) -> None:
        """The rules of the sections defined elsewhere (train, keystep) and of augment, by their keys."""
        _check_train(self.train)
        _check_keystep(self.keystep)
        from pipeline.job.families import check_families

        a = self.augment  # its own rules (families, weights, k) in AugmentConfig.validate
        _check_fraction("augment.swap_prob", a.swap_prob, closed=True)
        check_families([a.mode], where="augment.mode")


def _check_fraction(name: str, value: object, closed: bool = False) -> None:
    """A share in [0, 1) (``closed``: [0, 1])."""
    require_real(name, value, 0.0, strict=False)
    if value > 1 or (value == 1 and not closed):  # type: ignore[operator]
        raise LatmosConfigError(f"{name} must be in [0, {'1]' if closed else '1)'}, got {value!r}")


def _check_train(t: TrainConfig) -> None:
    for name in ("max_epochs", "batch_size", "log_every_n_steps"):
        require_int(f"train.{name}", getattr(t, name))
    for name in ("warmup_steps", "patience", "num_workers"):
        require_int(f"train.{name}", getattr(t, name), low=0)
    require_real("train.lr", t.lr)
    for name in ("weight_decay", "gradient_clip", "feature_noise"):
        require_real(f"train.{name}", getattr(t, name), 0.0, strict=False)


def _check_keystep(k: KeystepConfig) -> None:
    for name in ("hidden", "batch_size", "max_epochs"):
        require_int(f"keystep.{name}", getattr(k, name))
    require_int("keystep.patience", k.patience, low=0)
    require_real("keystep.lr", k.lr)
    require_real("keystep.weight_decay", k.weight_decay, 0.0, strict=False)
    _check_fraction("keystep.dropout", k.dropout)
    _check_fraction("keystep.holdout_fraction", k.holdout_fraction)


def load_config(name_or_path: str | Path | None = "demo",
                overrides: dict[str, Any] | list[str] | None = None,
                flags: dict[str, Any] | None = None) -> RunConfig:
    """Load a run config: a packaged name (``demo``, ``egoexo-omnivore``, ...) or a YAML path.

    ``overrides`` are dotted keys, e.g. ``{"data.root": "/data/egoexo", "seed": 1}`` (None values are
    skipped), or ``--set`` strings ``["seed=1"]``; ``flags`` the values of shortcut flags, applied
    before ``overrides`` (see :func:`pipeline.core.config.load_typed`).
    """
    return load_typed(RunConfig, name_or_path, package="pipeline", folder="configs", overrides=overrides,
                      flags=flags)
