"""``latmos plan train|eval``: a thin command line over :mod:`pipeline.planning`.

Examples::

    latmos plan train --env MiniGrid-DoorKey-8x8-v0 --obs vector --train-seeds 0-35 --out runs/x8
    latmos plan eval --model runs/x8 --env MiniGrid-DoorKey-8x8-v0 --seeds 1000-1199 --heuristic latmos --json
    latmos plan eval --env MiniGrid-DoorKey-8x8-v0 --seeds 1000-1199 --heuristic staged
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from pathlib import Path

from pipeline.core.errors import LatmosConfigError

__all__ = ["add_subparser"]


def add_subparser(subparsers) -> None:
    """Register ``plan`` (with ``train`` and ``eval``) on the ``latmos`` subparsers."""
    plan = subparsers.add_parser("plan", help="DoorKey planning with a learned task model (train, eval)",
                                 description=__doc__.splitlines()[0])
    sub = plan.add_subparsers(dest="plan_command", required=True, metavar="{train,eval}")

    tr = sub.add_parser("train", help="train a LATMOS-x (vector) or LATMOS-v (image) planner model")
    tr.add_argument("--env", default="MiniGrid-DoorKey-8x8-v0", help="MiniGrid DoorKey env id")
    tr.add_argument("--obs", choices=["vector", "image"], required=True, help="vector = LATMOS-x, image = LATMOS-v")
    tr.add_argument("--train-seeds", default="0-149",
                    help="env seeds of the training layouts (default 0-149; the paper used 36: 0-35)")
    tr.add_argument("--out", required=True, type=Path, help="output model directory")
    tr.add_argument("--epochs", type=int, default=None)
    tr.add_argument("--starts", type=int, default=None, help="random start states per layout")
    tr.add_argument("--hidden-dim", type=int, default=None)
    tr.add_argument("--backbone", choices=["attention", "gru", "ssm"], default=None)
    tr.add_argument("--num-layers", type=int, default=None)
    tr.add_argument("--batch-size", type=int, default=None)
    tr.add_argument("--lr", type=float, default=None)
    tr.add_argument("--image-size", type=int, default=None, help="LATMOS-v frame width in pixels (default 32)")
    tr.add_argument("--image-encoder", choices=["patch", "cnn", "linear"], default=None,
                    help="LATMOS-v task-specific encoder: patch (default) = tile embedding (a conv with kernel = "
                         "stride = tile size, 1x1 conv, flatten, BatchNorm, linear); cnn = 3x3 stride-2 convs down "
                         "to 1x1 with a mean pool (the earlier default; did not learn); linear = no conv, the "
                         "input projection of the flattened frame")
    tr.add_argument("--cnn-channels", default=None, metavar="C1,C2",
                    help="LATMOS-v encoder channels (patch: tile embedding, 1x1 conv; default 32,32 on 8x8, "
                         "32,8 on 16x16)")
    tr.add_argument("--keypoints", action="store_true", default=None,
                    help="LATMOS-v patch encoder: add per-channel soft-argmax cell coordinates to the code")
    tr.add_argument("--batching", choices=["bucket", "tree"], default=None,
                    help="bucket (default): random batches of similar-length sequences; tree (gru): whole "
                         "demonstrations per batch, evaluated on their prefix tree (same loss, less work)")
    tr.add_argument("--max-neg-len", type=int, default=None, help="random steps after each deviation point")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=None, help="torch CPU threads (default 1)")
    tr.add_argument("--quiet", action="store_true", help="no progress bar or log lines")
    tr.set_defaults(func=_train)

    ev = sub.add_parser("eval", help="plan on held-out seeds with one heuristic and report per seed")
    ev.add_argument("--model", type=Path, default=None, help="planner model directory (needed for latmos*)")
    ev.add_argument("--env", default="MiniGrid-DoorKey-8x8-v0")
    ev.add_argument("--seeds", default="1000-1199", help="evaluation env seeds")
    ev.add_argument("--heuristic", default="latmos",
                    choices=["latmos", "latmos-log", "dijkstra", "l2", "manhattan", "staged", "exact"])
    ev.add_argument("--obs", choices=["vector", "image"], default=None,
                    help="observation type: must match the model's; for l2 without a model (default image)")
    ev.add_argument("--lambda", dest="lam", type=float, default=1.01, help="λ of the LATMOS heuristic")
    ev.add_argument("--max-expansions", type=int, default=20_000)
    ev.add_argument("--json", action="store_true", help="print one JSON object (per_seed, summary)")
    ev.add_argument("--out", type=Path, default=None, help="also write the JSON report here")
    ev.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=_eval)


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
    from pipeline.core.config import parse_seeds
    from pipeline.planning.train import PlannerTrainConfig, train_planner

    cfg = PlannerTrainConfig(env_id=args.env, obs_type=args.obs, train_seeds=parse_seeds(args.train_seeds),
                             seed=args.seed)
    for arg, name in [("epochs", "epochs"), ("starts", "num_starts"), ("hidden_dim", "hidden_dim"),
                      ("backbone", "backbone"), ("num_layers", "num_layers"), ("batch_size", "batch_size"),
                      ("lr", "lr"), ("image_size", "image_size"),
                      ("image_encoder", "image_encoder"), ("batching", "batching"), ("keypoints", "keypoints"),
                      ("max_neg_len", "max_neg_len")]:
        if getattr(args, arg) is not None:
            setattr(cfg, name, getattr(args, arg))
    if args.cnn_channels is not None:
        cfg.cnn_channels = _int_list(args.cnn_channels, "--cnn-channels")
        if not (cfg.obs_type == "image" and cfg.image_encoder in ("patch", "cnn")):  # else silently unused
            raise LatmosConfigError("--cnn-channels needs --obs image and the patch or cnn image encoder")
    log = None if args.quiet else (lambda m: print(m, file=sys.stderr))
    res = train_planner(cfg, args.out, progress=not args.quiet, log=log, threads=args.threads or 1)
    final = res.history[-1] if res.history else {}
    print(f"saved {args.out} ({res.model.num_parameters()} parameters; {res.num_sequences} sequences; "
          f"train {res.train_seconds:.1f} s; final loss {final.get('loss', float('nan')):.4f}, "
          f"step accuracy {final.get('step_accuracy', float('nan')):.4f})")
    return 0


def _eval(args: argparse.Namespace) -> int:
    from pipeline.core.config import parse_seeds
    from pipeline.core.io import atomic_write_json
    from pipeline.planning.evaluate import SeedOverlapWarning, evaluate, load_planner_model

    _threads(args.threads)
    from pipeline.planning.env import check_env_id

    check_env_id(args.env)
    seeds = parse_seeds(args.seeds)
    model = load_planner_model(args.model, args.obs) if args.model is not None else None
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", SeedOverlapWarning)
        rep, _ = evaluate(args.env, seeds, args.heuristic, model=model, obs_type=args.obs, lam=args.lam,
                          max_expansions=args.max_expansions, progress=not (args.quiet or args.json))
    for w in caught:
        print(f"warning: {w.message}", file=sys.stderr)
    rep.model = str(args.model) if args.model is not None else None
    d = rep.to_dict()
    if args.out is not None:
        atomic_write_json(args.out, d)
    if args.json:
        print(json.dumps(d))
    else:
        s = rep.summary
        eff = s["search_efficiency"]
        print(f"{args.heuristic} on {args.env}, {s['num_seeds']} seeds: success {s['success_rate']:.3f}, "
              f"mean expansions {s['mean_expansions']:.1f}, mean plan length {s['mean_plan_length'] or float('nan'):.2f} "
              f"(optimal {s['mean_optimal_length']:.2f}), search efficiency {eff if eff is not None else float('nan'):.3f}")
    return 0
