"""The frozen benchmark protocol: a versioned YAML file (``pipeline/automata/protocols/<name>.yaml``)
that fixes every learner's and baseline's settings, the data sizes and variants, the epoch budgets,
the seeds and how the tuning and held-out suites are drawn (:class:`Protocol`, :func:`load_protocol`).

Every learner setting is mandatory (no default): a protocol that leaves one out is refused, naming
the key, so a new default in the code never changes a frozen protocol silently. A run records the
protocol's :func:`protocol_digest`; :func:`protocol_preset` turns the protocol and one suite into the
grid :func:`~pipeline.automata.grid.run_benchmark` runs (each cell cached by its spec hash).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from pipeline.automata import settings as S
from pipeline.automata.data import parse_variant
from pipeline.automata.suites import Suite, SuiteDraw, draw_suites
from pipeline.automata.train import BACKBONES, OBJECTIVES
from pipeline.core.config import config_digest, load_typed, packaged_names
from pipeline.core.errors import LatmosConfigError
from pipeline.core.io import atomic_write_json, read_json

__all__ = ["SUITES", "LatmosLearner", "Baselines", "ProtocolData", "Suites", "Protocol", "load_protocol",
           "protocol_names", "protocol_digest", "protocol_suites", "protocol_preset", "describe",
           "HELDOUT_MARKER", "SUITE_RECORD", "save_suite", "run_protocol"]

#: the suites a protocol draws
SUITES = ("tuning", "heldout")


def _no_wall_clock(name: str, train: S.TrainOverrides) -> None:
    """A budget in epochs, never in seconds: results must not depend on the machine's load."""
    if train.epochs is None:
        raise LatmosConfigError(f"{name}.epochs: the epoch budget must be set")
    if train.max_seconds is None or not math.isinf(train.max_seconds):
        raise LatmosConfigError(f"{name}.max_seconds: must be .inf (budgets are in epochs, not seconds)")


@dataclass(frozen=True)
class LatmosLearner:
    """The LATMOS cells: backbones, the one ``recommended`` (declared before the held-out run), sizes
    (hidden size = factor × the task's states), the learner of the positive protocol, the
    paper-protocol training budget (``train``), whether cells extract, and ``scope``: which
    paper-protocol cells run (a compute budget) — variant (``base`` or one of ``data.variants``) ->
    backbone -> how many of the suite's tasks, the first ones in suite order (0 = every task); a
    variant in ``scope`` runs only the backbones it names, and every variant of ``data.variants``
    must be named (an empty ``scope`` runs everything). ``scope.positive`` likewise narrows the
    positive protocol (with ``data.positive``) to the backbones it names, one number of tasks for all.
    ``variant_train`` (optional): a variant's paper-protocol budget over ``train``, where its tuning
    chose another (epochs only, never seconds)."""

    backbones: list[str] = MISSING
    recommended: str = MISSING
    hidden_factor: float = MISSING
    positive_hidden_factor: float = MISSING
    positive_objectives: list[str] = MISSING
    extract: bool = MISSING
    train: S.TrainOverrides = MISSING
    scope: dict[str, dict[str, int]] = MISSING
    variant_train: dict[str, S.TrainOverrides] = field(default_factory=dict)

    def validate(self) -> None:
        for name, values, allowed in (("backbones", self.backbones, BACKBONES),
                                      ("positive_objectives", self.positive_objectives, OBJECTIVES)):
            bad = [v for v in values if v not in allowed]
            if bad or not values:
                raise LatmosConfigError(f"{name}: {bad[0]!r} is not one of {', '.join(allowed)}" if bad
                                        else f"{name}: empty")
        if self.recommended not in self.backbones:
            raise LatmosConfigError(f"recommended: {self.recommended!r} is not one of the backbones")
        if self.hidden_factor <= 0 or self.positive_hidden_factor <= 0:
            raise LatmosConfigError("hidden_factor: must be > 0")
        for v, by_bb in self.scope.items():
            for bb, n in by_bb.items():
                if bb not in self.backbones:
                    raise LatmosConfigError(f"scope.{v}: {bb!r} is not one of the backbones")
                if n < 0:
                    raise LatmosConfigError(f"scope.{v}.{bb}: a number of tasks, >= 0 (0 = every task)")
        _no_wall_clock("train", self.train)
        for v, t in self.variant_train.items():
            if t.max_seconds is not None and not math.isinf(t.max_seconds):
                raise LatmosConfigError(f"variant_train.{v}.max_seconds: must be .inf (budgets are in epochs)")


@dataclass(frozen=True)
class Baselines:
    """The baselines, on every cell's data: which run on the positive protocol (the paper protocol
    runs ALERGIA, Sp-Learn and RPNI, as the grid does), ALERGIA's merge tolerance, Sp-Learn's rank
    (factor × the task's states) and Hankel basis length; RPNI has no parameter."""

    methods: list[str] = MISSING
    alergia_eps: float = MISSING
    spectral_rank_factor: float = MISSING
    spectral_basis: int = MISSING

    def validate(self) -> None:
        bad = [m for m in self.methods if m not in S.BASELINE_METHODS]
        if bad:
            raise LatmosConfigError(f"methods: {bad[0]!r} is not one of {', '.join(S.BASELINE_METHODS)}")
        if self.alergia_eps <= 0 or self.spectral_rank_factor <= 0 or self.spectral_basis < 1:
            raise LatmosConfigError("alergia_eps / spectral_rank_factor / spectral_basis: must be > 0")


@dataclass(frozen=True)
class ProtocolData:
    """Every cell's data: sizes and the paper-protocol variants beside ``base``; ``positive``: also
    run the positive-only protocol on every task."""

    n_train: int = MISSING
    n_test: int = MISSING
    max_len: int = MISSING
    variants: list[str] = MISSING
    positive: bool = MISSING

    def validate(self) -> None:
        for name in ("n_train", "n_test", "max_len"):
            if getattr(self, name) < 1:
                raise LatmosConfigError(f"{name}: must be >= 1")
        for v in self.variants:
            parse_variant(v)


@dataclass(frozen=True)
class Suites:
    tuning: SuiteDraw = MISSING
    heldout: SuiteDraw = MISSING

    def validate(self) -> None:
        if self.tuning.seed == self.heldout.seed:
            raise LatmosConfigError(f"heldout.seed: {self.heldout.seed} is also tuning.seed (the suites must "
                                    "be drawn from different seeds)")
        if self.heldout.n_random < 30:
            raise LatmosConfigError("heldout.n_random: the held-out suite needs at least 30 random DFAs")


@dataclass(frozen=True)
class Protocol:
    """A frozen protocol (``protocols/<name>.yaml``): every key is mandatory but ``settings``, the
    remaining tuned constants of :class:`~pipeline.automata.settings.Settings`; a key left out there
    is the code's constant, and the digest is over the resolved values, so a changed constant is a
    changed digest (a results directory of the old one is then refused). ALERGIA's eps and
    Sp-Learn's basis come from ``baselines``; the positive learners' budgets must be in epochs too."""

    version: int = MISSING
    seeds: list[int] = MISSING
    data: ProtocolData = MISSING
    latmos: LatmosLearner = MISSING
    baselines: Baselines = MISSING
    suites: Suites = MISSING
    settings: S.Settings = field(default_factory=S.Settings)

    def validate(self) -> None:
        if self.version < 1:
            raise LatmosConfigError("version: must be >= 1")
        if not self.seeds or len(set(self.seeds)) != len(self.seeds) or min(self.seeds) < 0:
            raise LatmosConfigError("seeds: distinct non-negative run seeds, at least one")
        _no_wall_clock("settings.positive_train", self.settings.positive_train)
        _no_wall_clock("settings.next_train", self.settings.next_train)
        if self.data.positive and len(self.latmos.positive_objectives) != 1:
            raise LatmosConfigError("latmos.positive_objectives: name the one positive-protocol learner the goal is "
                                    "judged on (declared before the run)")
        if self.latmos.scope:
            for v in self.latmos.scope:
                if v == "positive":
                    if not self.data.positive:
                        raise LatmosConfigError("latmos.scope.positive: data.positive is false")
                    if len(set(self.latmos.scope[v].values())) > 1:
                        raise LatmosConfigError("latmos.scope.positive: one number of tasks for every backbone")
                elif v != "base" and v not in self.data.variants:
                    raise LatmosConfigError(f"latmos.scope.{v}: neither base, positive nor one of data.variants")
            left = [v for v in self.data.variants if v not in self.latmos.scope]
            if left:
                raise LatmosConfigError(f"latmos.scope: says nothing of variant {left[0]!r} (name every variant "
                                        "of data.variants, with the backbones that run it)")
        for v in self.latmos.variant_train:
            if v != "base" and v not in self.data.variants:
                raise LatmosConfigError(f"latmos.variant_train.{v}: neither base nor one of data.variants")


def protocol_names() -> list[str]:
    """The packaged protocols (``pipeline/automata/protocols/*.yaml``)."""
    return packaged_names("pipeline.automata", "protocols")


def load_protocol(name_or_path: str = "v1") -> Protocol:
    """A packaged protocol name or a YAML path, checked (one-line :class:`LatmosConfigError` naming the key)."""
    return load_typed(Protocol, name_or_path, package="pipeline.automata", folder="protocols")


#: keys added to the schema after protocol v1 was frozen, with the value that means "not used": left
#: out of the digest while they hold it, so the digest v1 recorded stays its digest
_ADDED_AFTER_V1: dict[tuple[str, ...], Any] = {("suites", s, k): [] for s in ("tuning", "heldout")
                                               for k in ("patterns", "grammars")} | {
                                                   ("settings", "clean_dropout"): 0.0, ("latmos", "variant_train"): {}}


def protocol_digest(p: Protocol) -> str:
    """sha256 of the protocol's canonical JSON: what a run records and the held-out marker holds."""
    data = dataclasses.asdict(p)
    for path, unused in _ADDED_AFTER_V1.items():
        *parents, key = path
        node = data
        for k in parents:
            node = node[k]
        if node.get(key) == unused:
            del node[key]
    return config_digest(data)


def protocol_suites(p: Protocol) -> dict[str, Suite]:
    """The protocol's tuning and held-out suites."""
    return draw_suites(p.suites.tuning, p.suites.heldout)


def protocol_preset(p: Protocol, tasks: list[str]) -> S.Preset:
    """The grid of protocol ``p`` on ``tasks`` (one suite's, in suite order): the backbones on base and
    the variants at ``latmos.hidden_factor`` as far as ``latmos.scope`` says, the positive protocol
    (if ``data.positive``) with its learner, the baselines on every cell's data, with the protocol's
    settings."""
    lt, bl, d = p.latmos, p.baselines, p.data
    settings = dataclasses.replace(p.settings, alergia_eps=bl.alergia_eps, spectral_basis=bl.spectral_basis)
    cell_tasks = {v: {bb: list(tasks[:n] if n else tasks) for bb, n in by_bb.items()} for v, by_bb in lt.scope.items()
                  if v != "positive"}
    pos_scope = lt.scope.get("positive")
    n_pos = next(iter(pos_scope.values())) if pos_scope else 0
    positive_tasks = (list(tasks[:n_pos] if n_pos else tasks)) if d.positive else []
    positive_backbones = list(pos_scope) if pos_scope else list(lt.backbones)
    preset = S.Preset(
        tasks=list(tasks), backbones=list(lt.backbones), hidden_factors=[lt.hidden_factor],
        rank_factors=[bl.spectral_rank_factor], table2_variants=list(d.variants),
        table2_hidden_factor=lt.hidden_factor, table2_rank_factor=bl.spectral_rank_factor,
        positive_tasks=positive_tasks, positive_backbones=positive_backbones,
        positive_hidden_factor=lt.positive_hidden_factor, positive_objectives=list(lt.positive_objectives),
        positive_baselines=list(bl.methods), extract=lt.extract, cell_tasks=cell_tasks,
        data=S.DataOverrides(n_train=d.n_train, n_test=d.n_test, max_len=d.max_len),
        # ``latmos.train`` is the paper protocol's budget: the positive learners keep their own
        # (``settings.positive_train`` / ``next_train``)
        variant_train={v: S.TrainOverrides(**{**S.overrides(lt.train), **S.overrides(lt.variant_train.get(v))})
                       for v in ["base", *d.variants]}, settings=settings)
    preset.validate()
    return preset


def describe(p: Protocol) -> dict[str, Any]:
    """The protocol as plain data with its digest (what a run records)."""
    return {"version": p.version, "digest": protocol_digest(p), "protocol": dataclasses.asdict(p)}


#: the held-out marker in a results directory: which protocol's held-out suite was run there
HELDOUT_MARKER = "HELDOUT_RUN.json"
#: which suite of which protocol a results directory holds (a directory holds one suite's results)
SUITE_RECORD = "suite.json"


def save_suite(suite: Suite, out: str | Path, p: Protocol) -> Path:
    """Write ``suite``'s task list (``suite.json``) and every task's DFA (``tasks/<name>.json``) into ``out``."""
    out = Path(out)
    for t in suite.tasks:
        suite.dfas[t.name].save_json(out / "tasks" / f"{t.name}.json")
    return atomic_write_json(out / SUITE_RECORD, {**suite.to_dict(), "protocol_version": p.version,
                                                  "protocol_digest": protocol_digest(p)})


def _claim(out: Path, suite: str, p: Protocol, force: bool) -> None:
    """Refuse a directory that holds another suite's or protocol's results, and a second held-out run
    of the same protocol version (unless ``force``); an interrupted held-out run may be resumed."""
    digest = protocol_digest(p)
    rec = out / SUITE_RECORD
    if rec.is_file():
        got = read_json(rec)
        if got.get("suite") != suite or got.get("protocol_digest") != digest:
            raise LatmosConfigError(f"{out}: holds the {got.get('suite')!r} suite of protocol "
                                    f"{str(got.get('protocol_digest'))[:12]}; use another --out")
    marker = out / HELDOUT_MARKER
    if suite == "heldout" and marker.is_file():
        m = read_json(marker)
        if m.get("complete") and m.get("version") == p.version and not force:
            raise LatmosConfigError(f"{marker}: the held-out suite of protocol version {p.version} was already run "
                                    "here (run held-out once per protocol version; --force to run it again)")


def run_protocol(protocol: str | Protocol, suite: str, out: str | Path, force: bool = False, progress: bool = True,
                 only: str | list[str] | None = None, jobs: int = 1) -> dict[str, Any]:
    """Run protocol ``protocol``'s grid on suite ``suite`` (``tuning`` | ``heldout``) into ``out``
    through :func:`~pipeline.automata.grid.run_benchmark` (cells cached by their spec hash). The
    results (``results.json``) record the protocol, its digest and the suite; a held-out run writes
    :data:`HELDOUT_MARKER` (started, then complete; a forced rerun is counted and leaves it
    complete) and refuses to run again into ``out`` unless ``force``. ``only`` and ``jobs`` as in
    :func:`run_benchmark` (a partial run is not marked complete)."""
    from pipeline.automata.grid import run_benchmark

    if suite not in SUITES:
        raise LatmosConfigError(f"--suite {suite!r}: choose {' or '.join(SUITES)}")
    p = protocol if isinstance(protocol, Protocol) else load_protocol(protocol)
    out = Path(out)
    _claim(out, suite, p, force)
    s = protocol_suites(p)[suite]
    if not s.tasks:
        raise LatmosConfigError(f"suite {suite}: no task (skipped: {s.skipped})")
    save_suite(s, out, p)
    digest = protocol_digest(p)
    marker = {"version": p.version, "protocol_digest": digest, "suite": suite, "complete": False, "forced_reruns": 0}
    if suite == "heldout":
        prev = read_json(out / HELDOUT_MARKER) if (out / HELDOUT_MARKER).is_file() else {}
        if prev.get("complete"):  # a forced rerun: the suite stays marked as run
            marker.update(complete=True, forced_reruns=int(prev.get("forced_reruns", 0)) + 1)
        atomic_write_json(out / HELDOUT_MARKER, marker)
    res = run_benchmark(protocol_preset(p, s.names()), p.seeds, out, progress=progress, only=only, jobs=jobs)
    res.update({"preset": f"protocol-v{p.version}-{suite}", "protocol": describe(p), "suite": s.to_dict()})
    atomic_write_json(out / "results.json", res)
    if suite == "heldout" and not only and res["missing_cells"] == 0:
        atomic_write_json(out / HELDOUT_MARKER, {**marker, "complete": True})
    return res
