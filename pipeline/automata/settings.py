"""The automata benchmark's settings: the tuned constants, their typed form (:class:`Settings`) and the
presets (packaged YAML files in ``pipeline/automata/presets/``, loaded by :func:`load_preset`).

Each constant says what it is and why; how its value was chosen, on which tasks and with which
numbers, is recorded once in ``docs/automata_tuning.md`` (linked from each comment). A cell reads
these values through its resolved :class:`~pipeline.automata.cell.CellSpec`, never from the module
directly, so a changed setting is a changed cell id.
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any

from pipeline.automata.data import parse_variant
from pipeline.automata.train import BACKBONES, OBJECTIVES, TrainConfig
from pipeline.core.config import load_typed, packaged_names
from pipeline.core.errors import LatmosConfigError

__all__ = ["DEFAULTS", "POSITIVE_TRAIN", "POSITIVE_TRAIN_LEN_FACTOR", "NEXT_TRAIN_LEN_FACTOR", "POSITIVE_THRESHOLD",
           "POSITIVE_WALK_PREFIXES_LIVE", "NEXT_TRAIN", "NEXT_DROPOUT", "NEXT_RATIO",
           "NEXT_PRIOR_STRENGTH", "POSITIVE_OBJECTIVES", "NOVEL_INPUT_NOISE", "GUARD_MAX_DEPTH",
           "DISTIL_WALKS", "BASELINE_METHODS", "NOISY_DROPOUT", "EXTRACT_PROBES", "ALERGIA_EPS", "SPECTRAL_BASIS",
           "TrainOverrides", "DataOverrides", "Settings", "Preset", "load_preset", "preset_names", "PRESETS",
           "check_objective", "overrides"]

#: a cell's data: training walks, test sequences, longest walk (the paper's sizes)
DEFAULTS: dict[str, Any] = {"n_train": 1000, "n_test": 1000, "max_len": 12}
#: positive protocol, learner ``accept``: a short cosine schedule with weight decay, so the model does
#: not memorise the training prefix tree (docs/automata_tuning.md#accept-training)
POSITIVE_TRAIN: dict[str, Any] = {"epochs": 20, "weight_decay": 0.1, "max_seconds": 600.0}
#: positive protocol, learner ``accept``: training walks up to this many times ``max_len`` (longer
#: paths show the model its states; docs/automata_tuning.md#walk-length)
POSITIVE_TRAIN_LEN_FACTOR = 3
#: positive protocol, learner ``next``: training walks up to this many times ``max_len`` (every step
#: is a target; docs/automata_tuning.md#next-walk-length)
NEXT_TRAIN_LEN_FACTOR = 6
#: positive protocol, learner ``accept``: a prefix is live iff the running minimum of P(accept) over
#: its prefixes exceeds this (docs/automata_tuning.md#threshold)
POSITIVE_THRESHOLD = 0.02
#: positive protocol, learner ``next``: a prefix of an accepted training walk is live for certain, so
#: its step is called live whatever P says (no parameter; docs/automata_tuning.md#walk-prefixes)
POSITIVE_WALK_PREFIXES_LIVE = "a prefix of an accepted training walk is live"
#: learner ``next``: the next-valuation head on the accepted walks alone, stopped on held-out walks,
#: with the support term (docs/automata_tuning.md#next-learner, #support-term)
NEXT_TRAIN: dict[str, Any] = {"objective": "next", "epochs": 200, "weight_decay": 0.0, "val_frac": 0.1,
                              "patience": 15, "max_seconds": 600.0, "support_weight": 10.0, "support_power": 4.0,
                              "support_in_val": True}
#: learner ``next``: dropout (the GRU memorises random walks fast; docs/automata_tuning.md#next-learner)
NEXT_DROPOUT = 0.5
#: learner ``next``: a step is live iff |valuations| x P(valuation | prefix) exceeds this, i.e. it is
#: no less than this share of a uniform guess (docs/automata_tuning.md#next-learner)
NEXT_RATIO = 0.32
#: learner ``next``: the model's P is a Dirichlet prior of this many walks, updated with the training
#: walks through the same prefix (rare states; docs/automata_tuning.md#prior-strength)
NEXT_PRIOR_STRENGTH = 40.0
#: learners of a positive-protocol cell: ``accept`` (acceptance head on positives + synthesized
#: negatives, the LATMOS claim) and ``next`` (next-observation head on the positives alone)
POSITIVE_OBJECTIVES = OBJECTIVES
#: novel variant: variance of Gaussian noise added to every training batch, a smoothness prior over
#: the valuation space (docs/automata_tuning.md#novel-input-noise)
NOVEL_INPUT_NOISE = 0.05
#: extracted automata, paper protocol: depth of the decision-tree guards that re-decide never-seen
#: (state, valuation) pairs (docs/automata_tuning.md#guards)
GUARD_MAX_DEPTH = 2
#: guard distillation: teacher walks on the guarded automaton per training walk
#: (docs/automata_tuning.md#distillation)
DISTIL_WALKS = 1.0
#: the baselines of :func:`~pipeline.automata.cell.run_baselines` (``rpni-synthesized``: positive protocol only)
BASELINE_METHODS: tuple[str, ...] = ("alergia", "spectral", "rpni", "rpni-synthesized")
#: dropout of the LATMOS cells on noisy variants (noise-free variants fit to zero loss without it;
#: docs/automata_tuning.md#noisy-dropout)
NOISY_DROPOUT = 0.1
#: dropout of the paper-protocol LATMOS cells on noise-free variants (base, novel, novel-edge): none up
#: to protocol v1; a protocol may set it (chosen on its tuning suite, docs/automata_tuning.md#protocol-v2)
CLEAN_DROPOUT = 0.0
#: positive protocol, extraction: candidates are scored against the model on this many training
#: sequences cut to the test length plus as many random ones (docs/automata_tuning.md#extraction-probes)
EXTRACT_PROBES = 4000
#: ALERGIA's merge tolerance (aalpy's default; not tuned, docs/automata_tuning.md#baselines)
ALERGIA_EPS = 0.05
#: Sp-Learn's Hankel basis: prefixes and suffixes up to this length (not tuned)
SPECTRAL_BASIS = 5


def check_objective(objective: str, protocol: str) -> None:
    """A cell's or a baseline run's learner: one of :data:`POSITIVE_OBJECTIVES`, ``next`` only on the
    positive protocol (the paper protocol has one learner and one data set)."""
    if objective not in POSITIVE_OBJECTIVES:
        raise LatmosConfigError(f"objective {objective!r}: choose {' or '.join(POSITIVE_OBJECTIVES)}")
    if objective != "accept" and protocol != "positive":
        raise LatmosConfigError(f"objective {objective!r} is a positive-protocol learner; the paper protocol "
                                "trains 'accept' on its own data")


def _optional(cls) -> list[tuple[str, Any, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f.name, hints[f.name] | None, field(default=None)) for f in dataclasses.fields(cls)]


#: :class:`TrainConfig` overrides: every field optional (None = not set)
TrainOverrides = dataclasses.make_dataclass("TrainOverrides", _optional(TrainConfig), frozen=True)
TrainOverrides.__doc__ = "Overrides of :class:`~pipeline.automata.train.TrainConfig` fields; None = not set."


@dataclass(frozen=True)
class DataOverrides:
    """Overrides of a cell's data settings (:func:`~pipeline.automata.data.make_dataset`); None = default."""

    n_train: int | None = None
    n_test: int | None = None
    max_len: int | None = None
    train_max_len: int | None = None
    novel_frac: float | None = None
    neg_per_step: int | None = None
    neg_tail: str | None = None


def overrides(obj: Any) -> dict[str, Any]:
    """The set fields of a :class:`TrainOverrides` / :class:`DataOverrides` (or a dict) as a dict."""
    if obj is None:
        return {}
    d = dict(obj) if isinstance(obj, dict) else dataclasses.asdict(obj)
    return {k: v for k, v in d.items() if v is not None}


@dataclass(frozen=True)
class Settings:
    """Every tuned setting of the LATMOS cells and the baselines (defaults: the constants above). A
    preset or a protocol file may set them (section ``settings:``); a cell records the ones it used."""

    positive_train: TrainOverrides = TrainOverrides(**POSITIVE_TRAIN)
    next_train: TrainOverrides = TrainOverrides(**NEXT_TRAIN)
    positive_train_len_factor: int = POSITIVE_TRAIN_LEN_FACTOR
    next_train_len_factor: int = NEXT_TRAIN_LEN_FACTOR
    positive_threshold: float = POSITIVE_THRESHOLD
    next_ratio: float = NEXT_RATIO
    next_prior_strength: float = NEXT_PRIOR_STRENGTH
    next_dropout: float = NEXT_DROPOUT
    noisy_dropout: float = NOISY_DROPOUT
    clean_dropout: float = CLEAN_DROPOUT
    novel_input_noise: float = NOVEL_INPUT_NOISE
    guard_max_depth: int = GUARD_MAX_DEPTH
    distil_walks: float = DISTIL_WALKS
    extract_probes: int = EXTRACT_PROBES
    alergia_eps: float = ALERGIA_EPS
    spectral_basis: int = SPECTRAL_BASIS

    def validate(self) -> None:
        for name in ("positive_threshold", "next_ratio", "novel_input_noise", "distil_walks", "next_dropout",
                     "noisy_dropout", "clean_dropout", "next_prior_strength", "alergia_eps"):
            if getattr(self, name) < 0:
                raise LatmosConfigError(f"settings.{name}: must be >= 0")
        for name in ("positive_train_len_factor", "next_train_len_factor", "guard_max_depth", "extract_probes",
                     "spectral_basis"):
            if getattr(self, name) < 1:
                raise LatmosConfigError(f"settings.{name}: must be >= 1")


@dataclass(frozen=True)
class Preset:
    """A benchmark grid (``pipeline/automata/presets/<name>.yaml``): which cells :func:`run_benchmark`
    runs and tables, the data and training overrides of every cell, and the settings they use.
    The fields up to ``cell_tasks`` are the grid (:meth:`grid`, stored as ``results.json["spec"]``)."""

    tasks: list[str]
    backbones: list[str]
    hidden_factors: list[float]
    rank_factors: list[float]
    table2_variants: list[str]
    table2_hidden_factor: float
    table2_rank_factor: float
    positive_tasks: list[str]
    positive_backbones: list[str]
    positive_hidden_factor: float
    #: Table II cells that also extract an automaton (with and without Boolean guards): variant -> backbones
    table2_extract: dict[str, list[str]] = field(default_factory=dict)
    positive_objectives: list[str] = field(default_factory=lambda: ["accept"])
    positive_baselines: list[str] = field(default_factory=lambda: list(BASELINE_METHODS))
    extract: bool = True
    data: DataOverrides = DataOverrides()
    train: TrainOverrides = TrainOverrides()
    #: of the extraction cells, those that also train the model on the guarded automaton (guard distillation)
    table2_distil: dict[str, list[str]] = field(default_factory=dict)
    #: paper-protocol cells narrowed to a subset (a compute budget): variant (``base`` or a Table II
    #: variant) -> backbone -> the tasks it runs on; a variant named here runs only the backbones it
    #: names, a variant not named runs every backbone on every task
    cell_tasks: dict[str, dict[str, list[str]]] = field(default_factory=dict)
    #: training overrides of one variant's paper-protocol LATMOS cells (``base`` or a Table II
    #: variant), over ``train`` (the budget tuned for that variant)
    variant_train: dict[str, TrainOverrides] = field(default_factory=dict)
    settings: Settings = Settings()

    def validate(self) -> None:
        for name, values, allowed in (("backbones", self.backbones, BACKBONES),
                                      ("positive_backbones", self.positive_backbones, BACKBONES),
                                      ("positive_objectives", self.positive_objectives, OBJECTIVES),
                                      ("positive_baselines", self.positive_baselines, BASELINE_METHODS)):
            bad = [v for v in values if v not in allowed]
            if bad:
                raise LatmosConfigError(f"{name}: {bad[0]!r} is not one of {', '.join(allowed)}")
        for v in self.table2_variants:
            parse_variant(v)
        for name, table in (("table2_extract", self.table2_extract), ("table2_distil", self.table2_distil)):
            for v in table:
                if v not in self.table2_variants:
                    raise LatmosConfigError(f"{name}: variant {v!r} is not in table2_variants")
        for v, by_bb in self.cell_tasks.items():
            if v != "base" and v not in self.table2_variants:
                raise LatmosConfigError(f"cell_tasks: variant {v!r} is neither base nor in table2_variants")
            for bb, tasks in by_bb.items():
                if bb not in self.backbones:
                    raise LatmosConfigError(f"cell_tasks.{v}: {bb!r} is not one of the backbones")
                bad = [t for t in tasks if t not in self.tasks]
                if bad:
                    raise LatmosConfigError(f"cell_tasks.{v}.{bb}: {bad[0]!r} is not one of the tasks")
        TrainConfig(**overrides(self.train))  # the overrides make a valid training config
        for v, t in self.variant_train.items():
            if v != "base" and v not in self.table2_variants:
                raise LatmosConfigError(f"variant_train: variant {v!r} is neither base nor in table2_variants")
            TrainConfig(**{**overrides(self.train), **overrides(t)})

    def grid(self) -> dict[str, Any]:
        """The grid as plain data, in the order ``results.json`` keeps it (the tables read it)."""
        d = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "settings"}
        order = ["tasks", "backbones", "hidden_factors", "rank_factors", "table2_variants", "table2_hidden_factor",
                 "table2_rank_factor", "table2_extract", "positive_tasks", "positive_backbones",
                 "positive_hidden_factor", "positive_objectives", "positive_baselines", "extract", "data", "train",
                 "table2_distil"] + (["cell_tasks"] if self.cell_tasks else []) + (
                     ["variant_train"] if self.variant_train else [])
        out = {k: d[k] for k in order}
        out["data"], out["train"] = overrides(self.data), overrides(self.train)
        if self.variant_train:
            out["variant_train"] = {v: overrides(t) for v, t in self.variant_train.items()}
        return {k: (dict(v) if isinstance(v, dict) else list(v) if isinstance(v, list) else v) for k, v in out.items()}


def preset_names() -> list[str]:
    """The packaged presets (``pipeline/automata/presets/*.yaml``)."""
    return packaged_names("pipeline.automata", "presets")


def load_preset(name_or_path: str = "quick", overrides: list[str] | dict[str, Any] | None = None) -> Preset:
    """A packaged preset name or a YAML path, with ``--set`` style overrides (``train.epochs=5``)."""
    return load_typed(Preset, name_or_path, package="pipeline.automata", folder="presets", overrides=overrides)


#: the packaged presets' grids by name (what ``results.json["spec"]`` holds)
PRESETS: dict[str, dict[str, Any]] = {name: load_preset(name).grid() for name in preset_names()}
