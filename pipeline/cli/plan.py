"""``latmos plan train|eval``: a thin command line over :mod:`pipeline.planning`.

Examples::

    latmos plan train --obs vector --layouts 36 --out runs/x8
    latmos plan eval --model runs/x8 --seeds 10000-19999 --layouts 200 --exclude-seeds 5000-5049 --json
    latmos plan eval --model runs/x8 --heuristic staged --regime wastar --weight 2 --out runs/eval
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from pipeline.cli.common import (
    add_config,
    add_deprecated_alias,
    add_epochs,
    add_json,
    add_progress,
    add_seed,
    add_seeds,
    non_negative_int,
    positive_int,
    progress_enabled,
)
from pipeline.core.errors import LatmosConfigError

__all__ = ["add_subparser"]

HEURISTIC_CHOICES = ["latmos", "latmos-log", "dijkstra", "l2", "manhattan", "staged", "exact"]

# flag dest -> PlannerTrainConfig field; the flags are shorthands for --set FIELD=VALUE
_TRAIN_FLAGS = {"env": "env_id", "obs": "obs_type", "train_seeds": "train_seeds", "layouts": "train_layouts",
                "negatives": "negatives", "epochs": "epochs", "starts": "num_starts", "hidden_dim": "hidden_dim",
                "backbone": "backbone", "num_layers": "num_layers", "batch_size": "batch_size", "lr": "lr",
                "image_size": "image_size", "image_encoder": "image_encoder", "batching": "batching",
                "keypoints": "keypoints", "max_neg_len": "max_neg_len", "seed": "seed"}


def add_subparser(subparsers) -> None:
    """Register ``plan`` (with ``train`` and ``eval``) on the ``latmos`` subparsers."""
    plan = subparsers.add_parser("plan", help="DoorKey planning with a learned task model (train, eval)",
                                 description=__doc__.splitlines()[0])
    sub = plan.add_subparsers(dest="plan_command", required=True, metavar="{train,eval}")

    tr = sub.add_parser("train", help="train a LATMOS-x (vector) or LATMOS-v (image) planner model")
    add_config(tr, None, help="planner config: a packaged name (pipeline/configs/planning) or a YAML path; "
                              "flags and --set override it; the resolved config is saved as OUT/config.yaml")
    tr.add_argument("--env", default=None, help="MiniGrid DoorKey env id (default MiniGrid-DoorKey-8x8-v0)")
    tr.add_argument("--obs", choices=["vector", "image"], default=None, help="vector = LATMOS-x, image = LATMOS-v")
    add_seeds(tr, None, dest="train_seeds",
              help="env seeds the training layouts come from, a range (default 0-999)")
    add_deprecated_alias(tr, "--train-seeds", "--seeds", "train_seeds", type=_seed_list)
    tr.add_argument("--layouts", type=non_negative_int, default=None,
                    help="train on the first N distinct layouts among --seeds (default 36, the paper's budget; "
                         "0 = every seed)")
    tr.add_argument("--negatives", choices=["positive", "oracle"], default=None,
                    help="positive (default): negatives deviate with a step no demonstration takes there; "
                         "oracle: with a step the BFS oracle calls non-optimal")
    tr.add_argument("--out", required=True, type=Path, help="output model directory")
    tr.add_argument("--force", action="store_true",
                    help="clear an output directory that holds another stage's or config's output")
    add_epochs(tr, old=None)
    tr.add_argument("--starts", type=positive_int, default=None, help="random start states per layout")
    tr.add_argument("--hidden-dim", type=positive_int, default=None)
    tr.add_argument("--backbone", choices=["attention", "gru", "ssm"], default=None)
    tr.add_argument("--num-layers", type=positive_int, default=None)
    tr.add_argument("--batch-size", type=positive_int, default=None)
    tr.add_argument("--lr", type=float, default=None)
    tr.add_argument("--image-size", type=positive_int, default=None, help="LATMOS-v frame width in pixels (default 32)")
    tr.add_argument("--image-encoder", choices=["patch", "cnn", "linear"], default=None,
                    help="LATMOS-v task-specific encoder: patch (default) = tile embedding (a conv with kernel = "
                         "stride = tile size, 1x1 conv, flatten, BatchNorm, linear); cnn = 3x3 stride-2 convs down "
                         "to 1x1 with a mean pool; linear = no conv, the input projection of the flattened frame")
    tr.add_argument("--cnn-channels", default=None, metavar="C1,C2",
                    help="LATMOS-v encoder channels (patch: tile embedding, 1x1 conv; default 32,32 on 8x8, "
                         "32,8 on 16x16)")
    tr.add_argument("--keypoints", action="store_true", default=None,
                    help="LATMOS-v patch encoder: add per-channel soft-argmax cell coordinates to the code")
    tr.add_argument("--batching", choices=["bucket", "tree"], default=None,
                    help="bucket (default): random batches of similar-length sequences; tree (gru): whole "
                         "demonstrations per batch, evaluated on their prefix tree (same loss, less work)")
    tr.add_argument("--max-neg-len", type=positive_int, default=None, help="random steps after each deviation point")
    add_seed(tr, default=None, help="random seed (default 0)")
    tr.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    add_json(tr, help="print one JSON object (output, sizes, training times)")
    add_progress(tr, old="--quiet")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("eval", help="plan on held-out layouts with one heuristic in one search regime")
    ev.add_argument("--model", type=Path, default=None,
                    help="planner model directory (needed for latmos*; with a baseline heuristic it only fixes "
                         "the training layouts to keep out)")
    ev.add_argument("--env", default="MiniGrid-DoorKey-8x8-v0")
    add_seeds(ev, "10000-19999", help="evaluation env seeds, a range (default 10000-19999)")
    ev.add_argument("--layouts", type=non_negative_int, default=200,
                    help="evaluate the first N distinct layouts among --seeds that are neither the model's "
                         "training layouts nor layouts of --exclude-seeds (default 200); 0 = every seed as given")
    ev.add_argument("--exclude-seeds", type=_seed_list, default=None,
                    help="keep the layouts of these seeds out (e.g. the tuning layouts, 5000-5049)")
    ev.add_argument("--allow-layout-overlap", action="store_true",
                    help="evaluate seeds whose layout is a training layout (refused by default)")
    ev.add_argument("--heuristic", default="latmos", choices=HEURISTIC_CHOICES)
    ev.add_argument("--regime", choices=["astar", "wastar", "greedy"], default=None,
                    help="astar: f = g + h; wastar: f = g + w*h; greedy: f = h + (1 - lambda)*g "
                         "(default: greedy for latmos*, the paper's search; astar for the baselines)")
    ev.add_argument("--weight", type=float, default=2.0, help="w of weighted A* (--regime wastar; default 2)")
    ev.add_argument("--obs", choices=["vector", "image"], default=None,
                    help="observation type: must match the model's; for l2 without a model (default image)")
    ev.add_argument("--lambda", dest="lam", type=float, default=1.01,
                    help="lambda of the greedy regime (eq. 5; default 1.01)")
    ev.add_argument("--max-expansions", type=positive_int, default=20_000)
    add_json(ev, help="print one JSON object (per_seed, summary)")
    ev.add_argument("--out", type=Path, default=None,
                    help="output directory: the JSON report goes to OUT/report.json (a path ending in .json is "
                         "the deprecated file form)")
    ev.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    add_progress(ev, old="--quiet")
    ev.set_defaults(func=_eval)


def _seed_list(text: str) -> list[int]:
    from pipeline.cli.common import seed_range

    return seed_range(text)


def _int_list(text: str, flag: str) -> list[int]:
    """Comma-separated integers (checked further by the config's ``validate``)."""
    try:
        return [int(v) for v in text.split(",")]
    except ValueError:
        raise LatmosConfigError(f"{flag} expects comma-separated integers, got {text!r}") from None


def _threads(n: int | None) -> None:
    if n:
        import torch

        torch.set_num_threads(int(n))


def _train(args: argparse.Namespace) -> int:
    from pipeline.core.config import load_typed, to_dict, to_yaml
    from pipeline.core.io import atomic_write_text
    from pipeline.core.outdir import stage_output
    from pipeline.planning.train import PlannerTrainConfig, train_planner

    flags = {field: getattr(args, dest) for dest, field in _TRAIN_FLAGS.items() if getattr(args, dest, None) is not None}
    if flags.get("train_layouts") == 0:
        flags["train_layouts"] = None  # every seed
    if args.cnn_channels is not None:
        flags["cnn_channels"] = _int_list(args.cnn_channels, "--cnn-channels")
    # the flags are --set shorthands: written as key=JSON (a YAML scalar or list), then the --set items
    sets = [f"{k}={json.dumps(v)}" for k, v in flags.items()] + list(args.overrides)
    cfg = load_typed(PlannerTrainConfig, args.config, folder="configs/planning", overrides=sets)
    if args.cnn_channels is not None and not (cfg.obs_type == "image" and cfg.image_encoder in ("patch", "cnn")):
        raise LatmosConfigError("--cnn-channels needs --obs image and the patch or cnn image encoder")
    quiet = not progress_enabled(args)
    log = None if quiet else (lambda m: print(m, file=sys.stderr))
    # a manifest and a lock as the main job's stages have: never over another stage's output
    with stage_output(args.out, "plan-train", {}, to_dict(cfg), force=args.force):
        res = train_planner(cfg, args.out, progress=not quiet, log=log, threads=args.threads)
        atomic_write_text(Path(args.out) / "config.yaml", to_yaml(cfg))  # the resolved config beside the model
    final = res.history[-1] if res.history else {}
    if args.json:
        print(json.dumps({"out": str(args.out), "num_parameters": res.model.num_parameters(),
                          "num_sequences": res.num_sequences, "train_layout_keys": res.model.config.meta[
                              "train_layout_keys"], "training": res.model.config.meta["training"]}))
    else:
        print(f"saved {args.out} ({res.model.num_parameters()} parameters; {res.num_sequences} sequences; "
              f"train {res.train_seconds:.1f} s; final loss {final.get('loss', float('nan')):.4f}, "
              f"step accuracy {final.get('step_accuracy', float('nan')):.4f})")
    return 0


def _report_path(out: Path | None) -> Path | None:
    """OUT/report.json; a path ending in .json is the old file form (deprecated, still written)."""
    if out is None:
        return None
    if out.suffix == ".json":
        print(f"warning: --out {out} (a file) is deprecated; use --out DIR (writes DIR/report.json)", file=sys.stderr)
        return out
    return out / "report.json"


def _eval(args: argparse.Namespace) -> int:
    from pipeline.core.io import atomic_write_json
    from pipeline.planning.env import check_env_id
    from pipeline.planning.evaluate import evaluate, load_planner_model, training_layout_keys
    from pipeline.planning.layouts import distinct_seeds, layout_keys

    _threads(args.threads)
    check_env_id(args.env)
    model = load_planner_model(args.model, args.obs) if args.model is not None else None
    seeds = list(args.seeds)
    if args.layouts:
        keep_out = set(layout_keys(args.env, args.exclude_seeds).values()) if args.exclude_seeds else set()
        if model is not None and (model.config.meta or {}).get("env_id") == args.env:
            keep_out |= training_layout_keys(model)
        seeds = distinct_seeds(args.env, seeds, args.layouts, keep_out)
    elif args.exclude_seeds:
        raise LatmosConfigError("--exclude-seeds needs --layouts N (it selects layouts, --layouts 0 keeps every seed)")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        rep, _ = evaluate(args.env, seeds, args.heuristic, model=model, obs_type=args.obs, lam=args.lam,
                          max_expansions=args.max_expansions, regime=args.regime, weight=args.weight,
                          allow_layout_overlap=args.allow_layout_overlap,
                          progress=progress_enabled(args) and not args.json)
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    rep.model = str(args.model) if args.model is not None else None
    d = rep.to_dict()
    target = _report_path(args.out)
    if target is not None:
        atomic_write_json(target, d)
    if args.json:
        print(json.dumps(d))
    else:
        s = rep.summary

        held = "" if model is None else (" (training layouts allowed)" if args.allow_layout_overlap
                                          else " (none a training layout)")

        def num(v, fmt):
            return format(v, fmt) if v is not None else "nan"

        print(f"{args.heuristic} ({rep.regime}{f', w={rep.weight:g}' if rep.weight else ''}) on {args.env}, "
              f"{s['num_seeds']} seeds / {s['num_layouts']} distinct layouts{held}: "
              f"success {s['success_rate']:.3f}, mean expansions {s['mean_expansions']:.1f}, "
              f"mean plan length {num(s['mean_plan_length'], '.2f')} (optimal {s['mean_optimal_length']:.2f}, "
              f"{num(s['optimal_plan_rate'], '.3f')} of plans optimal), E/K'' {num(s['search_efficiency'], '.3f')}, "
              f"E/K* {num(s['expansions_per_optimal_step'], '.3f')}")
    return 0
