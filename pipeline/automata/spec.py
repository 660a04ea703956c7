"""What a benchmark cell is: its resolved, frozen specification (:class:`CellSpec`) and how a cell's
arguments, the preset's overrides and the tuned :class:`~pipeline.automata.settings.Settings` become
one (:func:`resolve_cell`, :func:`resolve_baselines`); the cell's data settings and task.

Every setting a cell uses goes into its spec — data sizes, the training config after all
overrides, dropout, decision rule, extraction and distillation settings, the baselines' parameters
— so the spec's canonical JSON hash (:meth:`CellSpec.digest`, :func:`pipeline.core.config.config_digest`)
identifies what the cell computes. A protocol file fills a spec through the same functions.
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from pipeline.automata import settings as S
from pipeline.automata.data import BenchmarkData, make_dataset
from pipeline.automata.decision import decision_rule, decision_threshold
from pipeline.automata.dfa import DFA, load_dfa, load_task
from pipeline.automata.train import TrainConfig
from pipeline.core.config import config_digest
from pipeline.core.errors import LatmosConfigError

__all__ = ["CellSpec", "SPEC_VERSION", "resolve_task", "task_digest", "cell_data_kw", "resolved_data", "cell_data",
           "resolve_cell", "resolve_baselines", "DATA_ARGS"]

#: the format of :class:`CellSpec`; a new field or meaning is a new version (and new cell ids)
SPEC_VERSION = 1


@dataclass(frozen=True)
class CellSpec:
    """Everything one cell runs with, resolved (no default left to look up).

    ``learner`` ``latmos`` uses the fields from ``backbone`` to ``distil_walks``; ``baselines`` the
    fields from ``rank_factors`` on. Fields a learner does not use are None. ``data`` holds every
    argument of :func:`~pipeline.automata.data.make_dataset` but the task, variant, protocol and seed
    (None when the data were passed in); ``train`` is :meth:`TrainConfig.to_dict`.
    """

    learner: str
    task: str
    task_digest: str
    variant: str
    protocol: str
    objective: str
    seed: int
    data: dict[str, Any] | None
    backbone: str | None = None
    hidden_factor: float | None = None
    dropout: float | None = None
    train: dict[str, Any] | None = None
    threshold: float | None = None
    decision: str | None = None
    prior_strength: float | None = None
    extract: bool = False
    extract_probes: int | None = None
    guard_max_depth: int | None = None
    distil: bool = False
    distil_walks: float | None = None
    rank_factors: tuple[float, ...] | None = None
    methods: tuple[str, ...] | None = None
    symbolize_modes: tuple[str, ...] | None = None
    alergia_eps: float | None = None
    spectral_basis: int | None = None
    version: int = SPEC_VERSION

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def digest(self) -> str:
        """sha256 of the canonical JSON of :meth:`to_dict` (what a cached cell is checked against)."""
        return config_digest(self.to_dict())

    def train_config(self) -> TrainConfig:
        if self.train is None:
            raise LatmosConfigError(f"cell spec of learner {self.learner!r} has no training config")
        return TrainConfig.from_dict(self.train)


def resolve_task(task: str | DFA | None = None, task_file: str | Path | None = None) -> DFA:
    """A DFA from a shipped/random/pattern task name, a task file, or a DFA object."""
    if isinstance(task, DFA):
        return task
    if task_file is not None:
        return load_dfa(task_file)
    if task is None:
        raise LatmosConfigError("give a task name or a task file")
    if task.startswith("pattern-"):  # a suite's LTLf pattern task (translated with mona)
        from pipeline.automata.suites import pattern_dfa

        return pattern_dfa(task)
    return load_task(task)


def task_digest(dfa: DFA) -> str:
    """Hash of the automaton itself (atoms, initial state, accepting states, transitions), so an
    edited task file is another task whatever its name."""
    obj = dfa.to_json_obj()
    return config_digest({k: obj[k] for k in ("atoms", "initial", "accepting", "transitions")})[:16]


def cell_data_kw(protocol: str, data: dict[str, Any] | None = None, objective: str = "accept",
                 settings: S.Settings | None = None) -> dict[str, Any]:
    """The data settings a cell runs with: :data:`~pipeline.automata.settings.DEFAULTS`, then the
    overrides ``data``; on the positive protocol ``train_max_len`` defaults to
    ``positive_train_len_factor`` × ``max_len`` (learner ``next``: ``next_train_len_factor``)."""
    st = settings or S.Settings()
    kw = {**S.DEFAULTS, **S.overrides(data)}
    if protocol == "positive" and kw.get("train_max_len") is None:
        factor = st.next_train_len_factor if objective == "next" else st.positive_train_len_factor
        kw["train_max_len"] = factor * int(kw["max_len"])
    return kw


DATA_ARGS = {k: p.default for k, p in inspect.signature(make_dataset).parameters.items()
              if k not in ("dfa", "variant", "protocol", "seed")}


def resolved_data(kw: dict[str, Any]) -> dict[str, Any]:
    """``kw`` (:func:`cell_data_kw`) completed with :func:`make_dataset`'s own defaults, so the spec
    names every data setting; an unknown key is refused."""
    unknown = set(kw) - set(DATA_ARGS)
    if unknown:
        raise LatmosConfigError(f"data settings {sorted(unknown)}: choose from {', '.join(DATA_ARGS)}")
    out = {**DATA_ARGS, **kw}
    if out["train_max_len"] is None:
        out["train_max_len"] = out["max_len"]
    return out


def cell_data(dfa: DFA, variant: str, protocol: str, seed: int, data_kw: dict[str, Any] | None = None,
              objective: str = "accept", settings: S.Settings | None = None) -> BenchmarkData:
    """The cell's train/test data (seeded by ``seed``)."""
    return make_dataset(dfa, variant, protocol, seed=seed, **cell_data_kw(protocol, data_kw, objective, settings))


def resolve_cell(task: str | DFA | None = None, variant: str = "base", backbone: str = "attention",
                 hidden_factor: float = 12, seed: int = 0, protocol: str = "paper",
                 task_file: str | Path | None = None, data: dict[str, Any] | None = None,
                 train: dict[str, Any] | None = None, extract: bool = False, objective: str = "accept",
                 distil: bool = False, settings: S.Settings | None = None,
                 splits: BenchmarkData | None = None) -> tuple[CellSpec, DFA]:
    """The :class:`CellSpec` of a LATMOS cell (arguments as :func:`run_cell`) and its DFA."""
    st = settings or S.Settings()
    dfa = resolve_task(task, task_file)
    S.check_objective(objective, protocol)
    if distil and protocol != "paper":
        raise LatmosConfigError("distil trains on the extracted automaton with Boolean guards, which only the "
                                "paper protocol has (on the positive protocol an untaken transition is evidence of a dead step)")
    extract = extract or distil
    nxt = objective == "next"
    threshold = decision_threshold(protocol, objective, dfa.n_symbols, st)
    tcfg = TrainConfig(seed=seed)
    if protocol == "positive":
        tcfg = replace(tcfg, **S.overrides(st.next_train if nxt else st.positive_train))
    if nxt:  # the support term calls a valuation dead below the decision's line
        tcfg = replace(tcfg, support_min_p=threshold)
    if variant.startswith("novel"):  # both novel splits
        tcfg = replace(tcfg, input_noise=st.novel_input_noise)
    tcfg = replace(tcfg, **S.overrides(train))
    # noisy training observations get their own dropout (noise-free ones fit to zero loss without any)
    dropout = (st.next_dropout if nxt else st.noisy_dropout if variant.startswith("noisy")
               else st.clean_dropout if protocol == "paper" else 0.0)
    spec = CellSpec(
        learner="latmos", task=dfa.name, task_digest=task_digest(dfa), variant=variant, protocol=protocol,
        objective=objective, seed=int(seed),
        data=None if splits is not None else resolved_data(cell_data_kw(protocol, data, objective, st)),
        backbone=backbone, hidden_factor=float(hidden_factor), dropout=dropout, train=tcfg.to_dict(),
        threshold=threshold, decision=decision_rule(protocol, objective, st),
        prior_strength=st.next_prior_strength if nxt else None, extract=bool(extract),
        extract_probes=st.extract_probes if extract and protocol == "positive" else None,
        guard_max_depth=st.guard_max_depth if extract and protocol == "paper" else None,
        distil=bool(distil), distil_walks=st.distil_walks if distil else None)
    return spec, dfa


def resolve_baselines(task: str | DFA | None = None, variant: str = "base", seed: int = 0, protocol: str = "paper",
                      rank_factors: list[float] | tuple[float, ...] = (1,), task_file: str | Path | None = None,
                      data: dict[str, Any] | None = None, symbolize_modes: tuple[str, ...] = ("exact", "threshold"),
                      methods: tuple[str, ...] = S.BASELINE_METHODS, objective: str = "accept",
                      settings: S.Settings | None = None) -> tuple[CellSpec, DFA]:
    """The :class:`CellSpec` of a baselines cell (arguments as :func:`run_baselines`) and its DFA."""
    st = settings or S.Settings()
    unknown = set(methods) - set(S.BASELINE_METHODS)
    if unknown:
        raise LatmosConfigError(f"baseline methods {sorted(unknown)}: choose from {', '.join(S.BASELINE_METHODS)}")
    S.check_objective(objective, protocol)
    dfa = resolve_task(task, task_file)
    spec = CellSpec(learner="baselines", task=dfa.name, task_digest=task_digest(dfa), variant=variant,
                    protocol=protocol, objective=objective, seed=int(seed),
                    data=resolved_data(cell_data_kw(protocol, data, objective, st)),
                    rank_factors=tuple(float(r) for r in rank_factors), methods=tuple(methods),
                    symbolize_modes=tuple(symbolize_modes), alergia_eps=st.alergia_eps,
                    spectral_basis=st.spectral_basis)
    return spec, dfa
