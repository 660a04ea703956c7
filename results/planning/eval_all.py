"""Evaluate every heuristic on held-out DoorKey seeds and draw Fig. 4 / Fig. 5.

    python results/planning/eval_all.py --env MiniGrid-DoorKey-8x8-v0 --seeds 1000-1199 \\
        --model x=runs/x8 --model v=runs/v8 --out runs/eval8

For each ``--model LABEL=DIR`` it runs ``latmos`` and ``latmos-log`` (labels ``LATMOS-LABEL`` and
``LATMOS-LABEL-log``); then the baselines dijkstra, o-l2 (on images), manhattan, staged. Writes one
JSON report per heuristic, ``summary.json``, ``search_efficiency.png`` (Fig. 4) and
``latent_tree.png`` (Fig. 5, the first model's LATMOS tree vs Dijkstra on the first seed), and prints a
Markdown table.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from pipeline.core.config import parse_seeds
from pipeline.core.io import atomic_write_json
from pipeline.planning.astar import ModelEvaluator, ZeroHeuristic, astar, make_heuristic
from pipeline.planning.env import load_layout
from pipeline.planning.evaluate import evaluate, load_planner_model, obs_fn_for
from pipeline.planning.plots import plot_latent_tree, plot_search_efficiency


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="MiniGrid-DoorKey-8x8-v0")
    ap.add_argument("--seeds", default="1000-1199")
    ap.add_argument("--model", action="append", default=[], help="LABEL=DIR (repeatable)")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--lam", type=float, default=1.01)
    ap.add_argument("--max-expansions", type=int, default=20_000)
    ap.add_argument("--baselines", default="dijkstra,l2,manhattan,staged")
    args = ap.parse_args()
    torch.set_num_threads(1)
    seeds = parse_seeds(args.seeds)
    args.out.mkdir(parents=True, exist_ok=True)
    runs: list[tuple[str, str, object]] = []
    models = {}
    for spec in args.model:
        label, _, d = spec.partition("=")
        models[label] = load_planner_model(d)
        runs += [(f"LATMOS-{label}", "latmos", models[label]), (f"LATMOS-{label}-log", "latmos-log", models[label])]
    runs += [(b if b != "l2" else "o-l2", b, None) for b in args.baselines.split(",") if b]
    reports, table = {}, {}
    for label, h, model in runs:
        rep, _ = evaluate(args.env, seeds, h, model=model, obs_type=None if model is not None else "image",
                          lam=args.lam, max_expansions=args.max_expansions)
        reports[label] = rep
        table[label] = rep.summary
        atomic_write_json(args.out / f"{label}.json", rep.to_dict())
        s = rep.summary
        print(f"{label}: success {s['success_rate']:.3f} E {s['mean_expansions']:.1f} "
              f"K'' {s['mean_plan_length']} opt {s['mean_optimal_length']:.2f} eff {s['search_efficiency']}", flush=True)
    atomic_write_json(args.out / "summary.json", table)
    plot_search_efficiency(reports, args.out / "search_efficiency.png", title=f"{args.env}, {len(seeds)} held-out seeds")
    if models:
        label, model = next(iter(models.items()))
        la = load_layout(args.env, seeds[0])
        obs_fn = obs_fn_for(la, model.config.meta["obs_type"], model)
        r1 = astar(la, make_heuristic("latmos", la, obs_fn, model), keep_tree=True)
        r2 = astar(la, ZeroHeuristic(), track=ModelEvaluator(model, obs_fn), keep_tree=True)
        plot_latent_tree({f"LATMOS-{label}": r1, "Dijkstra": r2}, la, args.out / "latent_tree.png")
    print("\n| heuristic | success | mean E | mean K'' | mean optimal | E/K'' | plans optimal | mean K''/K* |")
    print("|---|---|---|---|---|---|---|---|")
    for label, s in table.items():
        print(f"| {label} | {s['success_rate']:.3f} | {s['mean_expansions']:.1f} | {s['mean_plan_length']:.2f} | "
              f"{s['mean_optimal_length']:.2f} | {s['search_efficiency']:.3f} | {s['optimal_plan_rate']:.3f} | "
              f"{s['mean_length_over_optimal']:.4f} |")
    print(json.dumps({k: {"E": v["mean_expansions"], "eff": v["search_efficiency"]} for k, v in table.items()}))


if __name__ == "__main__":
    main()
