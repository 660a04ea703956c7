"""The main-job subcommands of ``latmos``: synth, extract, augment, train, keystep, evaluate, run."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.cli.common import non_negative_int, positive_int

__all__ = ["add_subparser"]


def _print(obj) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _cmd_synth(args: argparse.Namespace) -> int:
    from pipeline.core.outdir import stage_output
    from pipeline.egoexo.synthetic import generate_world

    with stage_output(args.out, "synth", {}, {"seed": args.seed}, force=args.force):  # never over another data set
        summary = generate_world(args.out, seed=args.seed)
    _print(summary.as_dict() if hasattr(summary, "as_dict") else summary.__dict__)
    return 0


def _cmd_extract(args: argparse.Namespace) -> int:
    from pipeline.cli import extract

    summary = extract.run_extract_from_args(args)
    _print(summary.as_dict())
    return 0


def _cmd_augment(args: argparse.Namespace) -> int:
    from pipeline.job.run import augment_stage

    _print(augment_stage(args.features, args.out, args.k_train, args.k_val, args.mode, args.seed, args.swap_prob,
                        force=args.force))
    return 0


def _load(args: argparse.Namespace):
    from pipeline.job.run import load_config

    return load_config(args.config, {"seed": getattr(args, "seed", None)})


def _cmd_train(args: argparse.Namespace) -> int:
    from pipeline.job.run import train_stage

    cfg = _load(args)
    if args.max_epochs is not None:
        cfg.train.max_epochs = args.max_epochs
    for key in ("accelerator", "strategy", "precision"):
        if getattr(args, key) is not None:
            setattr(cfg.train, key, getattr(args, key))
    if args.devices is not None:
        cfg.train.devices = int(args.devices) if str(args.devices).isdigit() else args.devices
    res = train_stage(args.features, args.augment, args.out, cfg.model, cfg.train, cfg.seed, ckpt_path=args.ckpt_path,
                      progress=not args.no_progress, force=args.force)
    _print(res)
    return 0


def _cmd_keystep(args: argparse.Namespace) -> int:
    from pipeline.job.run import keystep_stage

    cfg = _load(args)
    res = keystep_stage(args.features, args.model, args.out, cfg.keystep, cfg.seed, root=args.root, force=args.force)
    _print({k: v for k, v in res.items() if k in ("keystep", "keystep_benchmark", "keystep_benchmark_info")})
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pipeline.job.run import evaluate_stage

    m = evaluate_stage(args.features, args.model, args.augment, args.out, train_dir=args.train_dir, force=args.force)
    _print({"acceptance": m["acceptance"], **{k: m[k] for k in ("keystep", "keystep_benchmark") if k in m}})
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from pipeline.job.run import load_config, run_pipeline

    cfg = load_config(args.config, {"seed": args.seed, "data.root": args.root, "data.source": args.source,
                                    "data.features": args.features, "train.max_epochs": args.max_epochs})
    m = run_pipeline(cfg, args.out, progress=not args.no_progress,
                     expect_source=args.source if args.features else None, force=args.force)
    acc = m["acceptance"]["val"]
    short = {"acceptance.val.step_accuracy": acc["step_accuracy"], "acceptance.val.auroc": acc["auroc"],
             "acceptance.val.sequence_accuracy": acc["sequence_accuracy"]}
    for key in ("keystep", "keystep_benchmark"):
        if key in m:
            short[f"{key}.val.top1_latent"] = m[key]["val"]["top1_latent"]
            short[f"{key}.val.top1_single"] = m[key]["val"]["top1_single"]
    short["report"] = str(Path(args.out) / "report.md")
    short["skipped"] = {stage: sk for stage, sk in m.get("skips", {}).items() if sk}
    short["seconds"] = m["timings_seconds"]["total"]
    _print(short)
    return 0


def _add_force(p: argparse.ArgumentParser) -> None:
    p.add_argument("--force", action="store_true",
                   help="clear an output directory that holds another stage's, input's or config's output")


def add_subparser(sub) -> None:
    p = sub.add_parser("synth", help="write the embedded default world in the Ego-Exo4D layout")
    p.add_argument("--out", required=True, help="output root directory")
    p.add_argument("--seed", type=int, default=0)
    _add_force(p)
    p.set_defaults(func=_cmd_synth)

    from pipeline.cli.extract import add_extract_arguments

    p = sub.add_parser("extract", help="segment features from an Ego-Exo4D root → Parquet segment table")
    add_extract_arguments(p, common=True)  # --source --root --out --split --no-progress + source/shard options
    p.set_defaults(func=_cmd_extract)

    p = sub.add_parser("augment", help="synthesize negatives → sequence tables (train/val)")
    p.add_argument("--features", required=True, help="segment table")
    p.add_argument("--out", required=True, help="output directory (train.parquet, val.parquet)")
    p.add_argument("--k-train", type=non_negative_int, default=2, help="negatives per take and step (train)")
    p.add_argument("--k-val", type=non_negative_int, default=1, help="negatives per take and step (val, fixed)")
    p.add_argument("--mode", default="uniform", choices=["uniform", "scenario"])
    p.add_argument("--swap-prob", type=float, default=0.5,
                   help="training only: probability of swapping a real segment for another of the same step")
    p.add_argument("--seed", type=int, default=0)
    _add_force(p)
    p.set_defaults(func=_cmd_augment)

    p = sub.add_parser("train", help="train the acceptance model (Lightning)")
    p.add_argument("--features", required=True)
    p.add_argument("--augment", required=True, help="directory of the augment stage")
    p.add_argument("--out", required=True, help="stage directory (checkpoints, logs, model/)")
    p.add_argument("--config", default="demo", help="packaged config name or YAML path (model/train sections)")
    p.add_argument("--seed", type=int)
    p.add_argument("--max-epochs", type=positive_int)
    p.add_argument("--accelerator"), p.add_argument("--devices"), p.add_argument("--strategy")
    p.add_argument("--precision")
    p.add_argument("--ckpt-path", help="resume from this Lightning checkpoint (e.g. OUT/checkpoints/last.ckpt)")
    p.add_argument("--no-progress", action="store_true")
    _add_force(p)
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("keystep", help="frozen-backbone key-step head + single-segment baseline")
    p.add_argument("--features", required=True)
    p.add_argument("--model", required=True, help="TaskModel directory (train stage's model/)")
    p.add_argument("--out", required=True)
    p.add_argument("--root", help="Ego-Exo4D root with annotations/keystep_benchmark (278-class benchmark)")
    p.add_argument("--config", default="demo"), p.add_argument("--seed", type=int)
    _add_force(p)
    p.set_defaults(func=_cmd_keystep)

    p = sub.add_parser("evaluate", help="acceptance metrics + report (merges keystep results in OUT/keystep)")
    p.add_argument("--features", required=True), p.add_argument("--model", required=True)
    p.add_argument("--augment", required=True), p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--train-dir", help="train stage directory (for curves); default OUT/train")
    _add_force(p)
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("run", help="every stage end to end (embedded default when --root/--features are absent)")
    p.add_argument("--config", default="demo", help="packaged config name or YAML path")
    p.add_argument("--root", help="Ego-Exo4D root (real layout); omitted: generate the embedded default")
    p.add_argument("--source", help="omnivore | egovlpv2 (precomputed features under ROOT/features)")
    p.add_argument("--features", help="start from an existing segment table (e.g. from `latmos extract`)")
    p.add_argument("--out", required=True, help="run directory")
    p.add_argument("--seed", type=int)
    p.add_argument("--max-epochs", type=positive_int)
    p.add_argument("--no-progress", action="store_true")
    _add_force(p)
    p.set_defaults(func=_cmd_run)
