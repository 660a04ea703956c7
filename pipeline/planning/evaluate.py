"""Evaluate a heuristic on held-out DoorKey layouts: per-seed search counts, replay, summary.

For each seed the env is reset, its layout read, the planner searches from the env's own start,
and the returned plan is replayed in a fresh real env: a plan counts as a success only if the
replay terminates on the goal with a positive reward. The optimal length comes from BFS.
Search efficiency is ``E / K''`` (paper §V): expansions over plan length.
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
from pipeline.planning.astar import HEURISTICS, SearchResult, astar, make_heuristic
from pipeline.planning.env import check_env_id, load_layout, make_env, optimal_length, replay_plan
from pipeline.planning.observations import OBS_TYPES, ObservationFn, default_tile_size
from pipeline.planning.train import PLANNER_KIND

__all__ = ["SeedResult", "EvalReport", "load_planner_model", "evaluate", "summarize",
           "SeedOverlapWarning", "obs_fn_for"]


class SeedOverlapWarning(UserWarning):
    """Evaluation seeds overlap the model's training seeds."""


@dataclass
class SeedResult:
    seed: int
    success: bool
    plan_length: int | None
    optimal_length: int
    expansions: int
    generated: int
    search_efficiency: float | None
    wall_seconds: float
    model_seconds: float
    replay_reached_goal: bool
    reason: str


@dataclass
class EvalReport:
    env_id: str
    heuristic: str
    obs_type: str | None
    model: str | None
    per_seed: list[SeedResult]
    summary: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"env_id": self.env_id, "heuristic": self.heuristic, "obs_type": self.obs_type, "model": self.model,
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
        "success_rate": len(ok) / len(rows) if rows else 0.0,
        "mean_expansions": mean([r.expansions for r in rows]),
        "mean_generated": mean([r.generated for r in rows]),
        "mean_plan_length": mean([r.plan_length for r in ok]),
        "mean_optimal_length": mean([r.optimal_length for r in rows]),
        "search_efficiency": mean([r.search_efficiency for r in ok]),
        "search_efficiency_of_means": (float(np.mean([r.expansions for r in ok]) / np.mean([r.plan_length for r in ok]))
                                       if ok else None),
        "optimal_plan_rate": mean([float(r.plan_length == r.optimal_length) for r in ok]),
        "mean_length_over_optimal": mean(opt_ratio),
        "max_length_over_optimal": float(max(opt_ratio)) if opt_ratio else None,
        "mean_wall_seconds": mean([r.wall_seconds for r in rows]),
        "mean_model_seconds": mean([r.model_seconds for r in rows]),
    }


def evaluate(env_id: str, seeds: list[int], heuristic: str, model: TaskModel | None = None,
             obs_type: str | None = None, lam: float = 1.01, max_expansions: int = 20_000, image_size: int = 32,
             progress: bool = False, keep_results: bool = False) -> tuple[EvalReport, list[SearchResult]]:
    """Search every seed's layout with ``heuristic``; returns the report (and the search results if
    ``keep_results``). Warns with :class:`SeedOverlapWarning` when ``seeds`` meet the training seeds."""
    check_env_id(env_id)
    if heuristic not in HEURISTICS:
        raise LatmosConfigError(f"unknown heuristic {heuristic!r}; choose one of {', '.join(HEURISTICS)}")
    if model is not None:
        meta = model.config.meta or {}
        if obs_type is not None and meta.get("obs_type") != obs_type:
            raise LatmosModelError(f"the model takes {meta.get('obs_type')!r} observations, not {obs_type!r}")
        obs_type = meta.get("obs_type")
        overlap = sorted(set(seeds) & {int(s) for s in meta.get("train_seeds", [])})
        if overlap:
            warnings.warn(f"{len(overlap)} evaluation seed(s) are training seeds (e.g. {overlap[:5]}); "
                          "those results are not held-out", SeedOverlapWarning, stacklevel=2)
        if meta.get("env_id") not in (None, env_id):
            warnings.warn(f"the model was trained on {meta.get('env_id')}, evaluating on {env_id}", stacklevel=2)
    elif heuristic.startswith("latmos"):
        raise LatmosConfigError(f"heuristic {heuristic!r} needs a model (--model)")
    obs_type = obs_type or "image"
    env, replay_env = make_env(env_id), make_env(env_id)
    rows: list[SeedResult] = []
    results: list[SearchResult] = []
    with progress_bar(len(seeds), desc=f"plan {heuristic}", unit="seed", enable=progress) as bar:
        for seed in seeds:
            layout = load_layout(env_id, seed, env)
            obs_fn = obs_fn_for(layout, obs_type, model, image_size)
            h = make_heuristic(heuristic, layout, obs_fn, model, lam)
            res = astar(layout, h, max_expansions=max_expansions)
            opt = optimal_length(layout)
            replay = replay_plan(env_id, seed, res.actions, replay_env) if res.success else None
            ok = bool(res.success and replay is not None and replay.reached_goal)
            reason = res.reason if (res.success == ok) else "plan did not reach the goal in the real env"
            rows.append(SeedResult(
                seed=int(seed), success=ok, plan_length=res.plan_length if res.success else None, optimal_length=opt,
                expansions=res.expansions, generated=res.generated,
                search_efficiency=(res.expansions / res.plan_length) if ok and res.plan_length else None,
                wall_seconds=round(res.wall_seconds, 6), model_seconds=round(res.model_seconds, 6),
                replay_reached_goal=bool(replay.reached_goal) if replay else False, reason=reason))
            if keep_results:
                results.append(res)
            bar.update(1)
    rep = EvalReport(env_id, heuristic, obs_type, None, rows, summarize(rows))
    return rep, results
