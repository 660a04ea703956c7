"""Per-expansion model cost at depths 20 and 60: cached ``step()`` from the parent's state vs re-running the path.

Expanding a node at depth ``d`` evaluates all its children (typically 3 on DoorKey) in one batch.
With latent reuse this is one ``TaskModel.step`` on the children's observations from the parent's
cached state (``BackboneState.index_select``); without it (the reference implementation) the model
is re-run on every child's whole path, ``forward`` on ``[children, d + 1, *obs_shape]``. Observations
are rendered beforehand in both cases, so only model time is compared.

    python benchmarks/planning_latent_reuse.py                      # tiny random-init models, all variants
    python benchmarks/planning_latent_reuse.py --model runs/x8 --model runs/v8   # trained planner models

Prints one line per model and depth: median microseconds per expansion for both, the speed-up and
its goal (issue 26: >= 5x at depth 20, >= 15x at depth 60, for the paper's attention model, H = 256,
4 layers, 4 heads, vector and image observations).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
import torch

from pipeline.planning.env import load_layout, successors
from pipeline.planning.evaluate import load_planner_model, obs_fn_for
from pipeline.planning.train import PlannerTrainConfig, build_model

ENV = "MiniGrid-DoorKey-8x8-v0"
GOALS = {20: 5.0, 60: 15.0}  # speed-up goals by depth


def path_of_depth(layout, depth: int, seed: int = 0):
    """A random walk of ``depth`` feasible steps from the start (avoiding the goal)."""
    rng = np.random.default_rng(seed)
    states = [layout.start]
    while len(states) < depth + 1:
        succ = [n for _, n, term in successors(layout, states[-1]) if not term]
        states.append(succ[int(rng.integers(len(succ)))])
    return states


def bench(model, layout, depth: int, repeats: int) -> tuple[float, float, int]:
    obs_fn = obs_fn_for(layout, model.config.meta.get("obs_type", "vector"), model)
    path = path_of_depth(layout, depth)
    kids = [n for _, n, _ in successors(layout, path[-1])]
    path_obs = torch.from_numpy(obs_fn.batch(path))
    kid_obs = torch.from_numpy(obs_fn.batch(kids))
    rerun_obs = torch.cat([path_obs[None].expand(len(kids), *path_obs.shape), kid_obs[:, None]], dim=1)
    with torch.inference_mode():
        st = model.init_state(1)
        for o in path_obs:
            _, st = model.step(o[None], st)

        def reuse():
            model.step(kid_obs, st.index_select([0] * len(kids)))

        def rerun():
            model(rerun_obs)

        times = {}
        for name, fn in (("reuse", reuse), ("rerun", rerun)):
            for _ in range(5):
                fn()
            ts = []
            for _ in range(repeats):
                t = time.perf_counter()
                fn()
                ts.append(time.perf_counter() - t)
            times[name] = statistics.median(ts) * 1e6
    return times["reuse"], times["rerun"], len(kids)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", action="append", default=[], help="planner model directory (repeatable)")
    ap.add_argument("--depth", type=int, action="append", default=[], help="path depth (repeatable; default 20 and 60)")
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--all", action="store_true", help="also the small random-init variants (H = 64, GRU)")
    args = ap.parse_args()
    depths = args.depth or [20, 60]
    torch.set_num_threads(args.threads)
    layout = load_layout(ENV, 1000)
    models = []
    if args.model:
        models = [(m, load_planner_model(m)) for m in args.model]
    else:
        variants = [("vector", "attention", 256, 4), ("image", "attention", 256, 4)]
        if args.all:
            variants += [("vector", "attention", 64, 2), ("vector", "gru", 64, 2), ("image", "attention", 64, 2),
                         ("image", "gru", 64, 2)]
        for obs, bb, hid, layers in variants:
            torch.manual_seed(0)
            cfg = PlannerTrainConfig(obs_type=obs, backbone=bb, hidden_dim=hid, num_layers=layers)
            fn = obs_fn_for(layout, obs, None, cfg.image_size)
            tile = fn.renderer.tile if fn.renderer is not None else None
            models.append((f"random-init {obs}/{bb} H={hid} L={layers}", build_model(cfg, fn.shape, tile).eval()))
    print(f"per-expansion model cost (DoorKey-8x8 seed 1000, {args.threads} thread(s), median of {args.repeats})")
    for name, model in models:
        for depth in depths:
            reuse, rerun, n = bench(model.eval(), layout, depth, args.repeats)
            goal = GOALS.get(depth)
            verdict = "" if goal is None else f" (goal >= {goal:.0f}x: {'met' if rerun / reuse >= goal else 'MISSED'})"
            print(f"{name} depth {depth}: {n} children; cached step {reuse:8.0f} us, re-run path {rerun:8.0f} us, "
                  f"speed-up {rerun / reuse:5.1f}x{verdict}")


if __name__ == "__main__":
    main()
