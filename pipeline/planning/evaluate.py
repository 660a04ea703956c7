"""Evaluate a heuristic on held-out DoorKey layouts: per-seed search counts, replay, summary.

For each seed the env is reset, its layout read, the planner searches from the env's own start,
and the returned plan is replayed in a fresh real env: a plan counts as a success only if the
replay terminates on the goal with a positive reward. The optimal length K* comes from BFS.
Search efficiency is ``E / K''`` (paper §V: expansions over the found plan's length, which flatters
a longer plan); ``E / K*`` (expansions per *optimal* step) is reported next to it.

A model's evaluation is layout-disjoint from its training: seeds whose layout is a training layout
are refused (:class:`~pipeline.planning.layouts.LayoutOverlapError`) unless ``allow_layout_overlap``.
"""

from __future__ import annotations

import warnings
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import LatmosConfigError, LatmosModelError
from pipeline.core.model import TaskModel
from pipeline.core.progress import progress_bar
from pipeline.planning.astar import HEURISTICS, SearchResult, astar, default_regime, make_heuristic, priority_fn
from pipeline.planning.env import check_env_id, load_layout, make_env, optimal_length, replay_plan
from pipeline.planning.layouts import check_disjoint, layout_keys
from pipeline.planning.observations import OBS_TYPES, ObservationFn, default_tile_size
from pipeline.planning.train import PLANNER_KIND

__all__ = ["SeedResult", "EvalReport", "load_planner_model", "evaluate", "summarize", "obs_fn_for",
           "training_layout_keys"]


@dataclass
class SeedResult:
    seed: int
    layout: str
    success: bool
    plan_length: int | None
    optimal_length: int
    expansions: int
    generated: int
    search_efficiency: float | None
    expansions_per_optimal_step: float | None
    wall_seconds: float
    model_seconds: float
    replay_reached_goal: bool
    reason: str


@dataclass
class EvalReport:
    env_id: str
    heuristic: str
    regime: str
    weight: float | None
    obs_type: str | None
    model: str | None
    per_seed: list[SeedResult]
    summary: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "heuristic": self.heuristic, "regime": self.regime, "weight": self.weight,
                "obs_type": self.obs_type, "model": self.model,
                "summary": self.summary, "per_seed": [asdict(r) for r in self.per_seed]}


def load_planner_model(path: str | Path, obs_type: str | None = None) -> TaskModel:
    """Load a planner model; one-line errors for a non-TaskModel directory, a TaskModel that is not a
    planner model, or an observation type other than ``obs_type``."""
    model = TaskModel.from_pretrained(path)
    meta = model.config.meta or {}
    if meta.get("kind") != PLANNER_KIND or meta.get("obs_type") not in OBS_TYPES:
        raise LatmosModelError(f"{path}: a TaskModel but not a planner model (config.meta.kind != {PLANNER_KIND!r})")
    if obs_type is not None and meta["obs_type"] != obs_type:
        raise LatmosModelError(f"{path}: the model takes {meta['obs_type']!r} observations, not --obs {obs_type!r}")
    return model


def obs_fn_for(layout, obs_type: str, model: TaskModel | None = None, image_size: int = 32) -> ObservationFn:
    """The observation function of ``layout`` that fits ``model`` (its image size) or ``image_size``."""
    if obs_type == "image":
        if model is not None:
            shape = model.obs_shape
            if shape[1] % layout.height or shape[2] % layout.width:
                raise LatmosModelError(f"the model's image size {shape[1:]} does not fit a "
                                       f"{layout.width}x{layout.height} grid")
            return ObservationFn(layout, "image", shape[2] // layout.width)
        return ObservationFn(layout, "image", default_tile_size(layout.width, image_size))
    return ObservationFn(layout, "vector")


def summarize(rows: list[SeedResult]) -> dict[str, Any]:
    ok = [r for r in rows if r.success]

    def mean(xs):
        return float(np.mean(xs)) if len(xs) else None

    opt_ratio = [r.plan_length / r.optimal_length for r in ok if r.optimal_length > 0]
    return {
        "num_seeds": len(rows),
        "num_layouts": len({r.layout for r in rows}),
        "success_rate": len(ok) / len(rows) if rows else 0.0,
        "mean_expansions": mean([r.expansions for r in rows]),
        "mean_generated": mean([r.generated for r in rows]),
        "mean_plan_length": mean([r.plan_length for r in ok]),
        "mean_optimal_length": mean([r.optimal_length for r in rows]),
        "search_efficiency": mean([r.search_efficiency for r in ok]),
        "search_efficiency_of_means": (float(np.mean([r.expansions for r in ok]) / np.mean([r.plan_length for r in ok]))
                                       if ok else None),
        "expansions_per_optimal_step": mean([r.expansions_per_optimal_step for r in ok]),
        "expansions_per_optimal_step_of_means": (float(np.mean([r.expansions for r in ok])
                                                       / np.mean([r.optimal_length for r in ok])) if ok else None),
        "optimal_plan_rate": mean([float(r.plan_length == r.optimal_length) for r in ok]),
        "mean_length_over_optimal": mean(opt_ratio),
        "max_length_over_optimal": float(max(opt_ratio)) if opt_ratio else None,
        "mean_wall_seconds": mean([r.wall_seconds for r in rows]),
        "mean_model_seconds": mean([r.model_seconds for r in rows]),
    }


def training_layout_keys(model: TaskModel) -> set[str]:
    """The layout keys of a planner model's training layouts (read from the seeds for older models)."""
    meta = model.config.meta or {}
    if meta.get("train_layout_keys"):
        return set(meta["train_layout_keys"])
    seeds = [int(s) for s in meta.get("train_seeds", [])]
    return set(layout_keys(meta["env_id"], seeds).values()) if seeds and meta.get("env_id") else set()


def evaluate(env_id: str, seeds: list[int], heuristic: str, model: TaskModel | None = None,
             obs_type: str | None = None, lam: float = 1.01, max_expansions: int = 20_000, image_size: int = 32,
             progress: bool = False, keep_results: bool = False, regime: str | None = None, weight: float = 2.0,
             allow_layout_overlap: bool = False) -> tuple[EvalReport, list[SearchResult]]:
    """Search every seed's layout with ``heuristic`` in ``regime`` (default: the heuristic's, see
    :func:`~pipeline.planning.astar.default_regime`; ``weight`` for ``wastar``, ``lam`` for ``greedy``);
    returns the report (and the search results if ``keep_results``). Refuses evaluation seeds whose
    layout is one of the model's training layouts unless ``allow_layout_overlap``."""
    check_env_id(env_id)
    if heuristic not in HEURISTICS:
        raise LatmosConfigError(f"unknown heuristic {heuristic!r}; choose one of {', '.join(HEURISTICS)}")
    regime = regime or default_regime(heuristic)
    priority_fn(regime, weight, lam)  # bad regime settings fail before any search
    if model is not None:
        meta = model.config.meta or {}
        if obs_type is not None and meta.get("obs_type") != obs_type:
            raise LatmosModelError(f"the model takes {meta.get('obs_type')!r} observations, not {obs_type!r}")
        obs_type = meta.get("obs_type")
        if meta.get("env_id") not in (None, env_id):
            warnings.warn(f"the model was trained on {meta.get('env_id')}, evaluating on {env_id}", stacklevel=2)
        elif not allow_layout_overlap:
            check_disjoint(layout_keys(env_id, seeds), training_layout_keys(model))
    elif heuristic.startswith("latmos"):
        raise LatmosConfigError(f"heuristic {heuristic!r} needs a model (--model)")
    obs_type = obs_type or "image"
    env, replay_env = make_env(env_id), make_env(env_id)
    rows: list[SeedResult] = []
    results: list[SearchResult] = []
    with progress_bar(len(seeds), desc=f"plan {heuristic} ({regime})", unit="seed", enable=progress) as bar:
        for seed in seeds:
            layout = load_layout(env_id, seed, env)
            obs_fn = obs_fn_for(layout, obs_type, model, image_size)
            h = make_heuristic(heuristic, layout, obs_fn, model)
            res = astar(layout, h, max_expansions=max_expansions, regime=regime, weight=weight, lam=lam)
            opt = optimal_length(layout)
            replay = replay_plan(env_id, seed, res.actions, replay_env) if res.success else None
            ok = bool(res.success and replay is not None and replay.reached_goal)
            reason = res.reason if (res.success == ok) else "plan did not reach the goal in the real env"
            rows.append(SeedResult(
                seed=int(seed), layout=layout.key, success=ok, plan_length=res.plan_length if res.success else None,
                optimal_length=opt, expansions=res.expansions, generated=res.generated,
                search_efficiency=(res.expansions / res.plan_length) if ok and res.plan_length else None,
                expansions_per_optimal_step=(res.expansions / opt) if ok and opt else None,
                wall_seconds=round(res.wall_seconds, 6), model_seconds=round(res.model_seconds, 6),
                replay_reached_goal=bool(replay.reached_goal) if replay else False, reason=reason))
            if keep_results:
                results.append(res)
            bar.update(1)
    rep = EvalReport(env_id, heuristic, regime, float(weight) if regime == "wastar" else None, obs_type, None,
                     rows, summarize(rows))
    return rep, results
