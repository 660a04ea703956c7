"""The main-job subcommands of ``latmos``: synth, extract, augment, train, keystep, evaluate, run.

Each takes ``--config NAME|PATH`` and ``--set KEY=VALUE`` (the run config, :mod:`pipeline.job.config`);
a flag that duplicates a config key (``--seed``, ``--epochs``, ``--k-train``, ``--features``, ...) is a
shortcut for it. Layers, a later one winning: the config file, the shortcut flags, ``--set``. The
resolved config is written as ``config.yaml`` beside the command's output (``evaluate``, whose output
is the run directory, adds it only where the run left none). Output on stdout follows
:mod:`pipeline.cli.common` (a short summary, or one JSON object with ``--json``).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from pipeline.cli.common import (
    add_config,
    add_epochs,
    add_json,
    add_out,
    add_progress,
    add_seed,
    config_from_args,
    emit,
    non_negative_float,
    progress_enabled,
    save_config,
)
from pipeline.core.errors import LatmosConfigError

__all__ = ["add_subparser", "resolve_config"]


def resolve_config(args: argparse.Namespace, flags: dict[str, Any] | None = None):
    """The run config of a command: ``--config``, then the shortcut ``flags`` (dotted keys, None =
    not given), then ``--set``."""
    from pipeline.job.config import RunConfig

    return config_from_args(RunConfig, args, flags)


def _required(value: Any, what: str) -> Any:
    if value is None:
        raise LatmosConfigError(f"{what} is required (the flag, or its key in --config/--set)")
    return value


def _cmd_synth(args: argparse.Namespace) -> int:
    from pipeline.core.outdir import stage_output
    from pipeline.egoexo.synthetic import SynthConfig, generate_world

    # --seed is the world's seed here, --size its named size
    cfg = resolve_config(args, {"data.synth_seed": args.seed, "data.synth_size": args.size})
    key = {"seed": cfg.data.synth_seed}  # the default world's manifest key as before; other sizes add theirs
    if cfg.data.synth_size != "default":
        key["size"] = cfg.data.synth_size
    with stage_output(args.out, "synth", {}, key, force=args.force):  # never over another data set
        summary = generate_world(args.out, seed=cfg.data.synth_seed, config=SynthConfig.named(cfg.data.synth_size))
        save_config(cfg, args.out)
    emit(args, summary.as_dict(), keys=("root", "seed", "num_takes", "annotated_takes", "segments_by_split",
                                        "num_steps", "seconds"))
    return 0


def _cmd_extract(args: argparse.Namespace) -> int:
    from pipeline.cli import extract

    cfg = resolve_config(args, {"data.source": args.source, "data.root": args.root})
    args.source = cfg.data.source
    args.root = Path(_required(cfg.data.root, "--root"))
    summary = extract.run_extract_from_args(args)
    out = Path(args.out)
    save_config(cfg, out.with_name(out.stem + ".config.yaml") if out.suffix == ".parquet" else out)
    emit(args, summary.as_dict(), keys=("out", "takes", "done", "failed", "segments", "parts", "seconds"))
    return 0


def _features(args: argparse.Namespace, cfg) -> str:
    return _required(cfg.data.features, "--features")


def _cmd_augment(args: argparse.Namespace) -> int:
    from pipeline.job.run import augment_stage

    cfg = resolve_config(args, {"seed": args.seed, "data.features": args.features, "data.root": args.root,
                                "augment.k_train": args.k_train, "augment.k_val": args.k_val,
                                "augment.mode": args.mode, "augment.swap_prob": args.swap_prob})
    a = cfg.augment
    res = augment_stage(_features(args, cfg), args.out, a.k_train, a.k_val, a.mode, cfg.seed, a.swap_prob,
                        families=dict(a.families) or None, eval_families=list(a.eval_families) or None,
                        labels=a.labels, train_labels=a.train_labels, neg_tail=a.neg_tail, truth_root=cfg.data.root,
                        force=args.force)
    save_config(cfg, args.out)
    emit(args, res)
    return 0


def _devices(text: str | None) -> int | str | None:
    return int(text) if text is not None and text.isdigit() else text


def _cmd_train(args: argparse.Namespace) -> int:
    from pipeline.job.run import train_stage

    cfg = resolve_config(args, {"seed": args.seed, "data.features": args.features, "train.max_epochs": args.epochs,
                                "train.accelerator": args.accelerator, "train.devices": _devices(args.devices),
                                "train.strategy": args.strategy, "train.precision": args.precision})
    res = train_stage(_features(args, cfg), args.augment, args.out, cfg.model, cfg.train, cfg.seed,
                      ckpt_path=args.ckpt_path, progress=progress_enabled(args), force=args.force)
    save_config(cfg, args.out)
    emit(args, res)
    return 0


def _cmd_keystep(args: argparse.Namespace) -> int:
    from pipeline.job.run import keystep_stage

    cfg = resolve_config(args, {"seed": args.seed, "data.features": args.features, "data.root": args.root})
    res = keystep_stage(_features(args, cfg), args.model, args.out, cfg.keystep, cfg.seed, root=cfg.data.root,
                        progress=progress_enabled(args), baselines=cfg.baselines, force=args.force)
    save_config(cfg, args.out)
    emit(args, {k: v for k, v in res.items() if k in ("keystep", "keystep_benchmark", "keystep_benchmark_info")})
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from pipeline.job.run import evaluate_stage

    cfg = resolve_config(args, {"data.features": args.features})
    m = evaluate_stage(_features(args, cfg), args.model, args.augment, args.out, train_dir=args.train_dir,
                       gru_model_dir=args.gru_model, baselines=cfg.baselines, force=args.force)
    if not (Path(args.out) / "config.yaml").is_file():  # a run directory keeps the config of its run
        save_config(cfg, args.out)
    emit(args, {"acceptance": m["acceptance"], **{k: m[k] for k in ("keystep", "keystep_benchmark") if k in m}})
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    from pipeline.job.run import run_pipeline

    cfg = resolve_config(args, {"seed": args.seed, "data.root": args.root, "data.source": args.source,
                                "data.features": args.features, "train.max_epochs": args.epochs})
    m = run_pipeline(cfg, args.out, progress=progress_enabled(args),
                     expect_source=args.source if cfg.data.features else None, force=args.force)  # writes OUT/config.yaml
    acc = m["acceptance"]["val"]
    short = {"acceptance.val.step_accuracy": acc["step_accuracy"], "acceptance.val.auroc": acc["auroc"],
             "acceptance.val.sequence_accuracy": acc["sequence_accuracy"]}
    for key in ("keystep", "keystep_benchmark"):
        if key in m:
            short[f"{key}.val.top1_latent"] = m[key]["val"]["top1_latent"]
            short[f"{key}.val.top1_single"] = m[key]["val"]["top1_single"]
    # counted skips per stage and reason (examples are in metrics.json)
    short["skipped"] = {stage: {why: (v.get("count", v) if isinstance(v, dict) else v) for why, v in sk.items()}
                        for stage, sk in m.get("skips", {}).items() if sk}
    short["report"] = str(Path(args.out) / "report.md")
    short["seconds"] = m["timings_seconds"]["total"]
    emit(args, short)
    return 0


def _common(p: argparse.ArgumentParser, out_help: str, progress: bool = True, seed: bool = True,
            force: bool = True) -> None:
    """The flags every main-job command has."""
    add_out(p, help=out_help)
    add_config(p, default="demo", help="packaged run config name or YAML path (default demo)")
    if seed:
        add_seed(p, default=None, help="random seed (key seed)")
    if progress:
        add_progress(p)
    add_json(p)
    if force:
        p.add_argument("--force", action="store_true",
                       help="clear an output directory that holds another stage's, input's or config's output")


def add_subparser(sub) -> None:
    p = sub.add_parser("synth", help="write a synthetic world (the embedded default unless --size) in the "
                                     "Ego-Exo4D layout")
    _common(p, "output root directory", progress=False, seed=False)
    add_seed(p, default=None, help="the world's seed (key data.synth_seed)")
    p.add_argument("--size", help="named world: default, small, or the keystep-scale eighth, quarter, half, full "
                                  "(about 1,000 takes) (key data.synth_size)")
    p.set_defaults(func=_cmd_synth)

    from pipeline.cli.extract import add_extract_arguments

    p = sub.add_parser("extract", help="segment features from an Ego-Exo4D root → Parquet segment table")
    add_extract_arguments(p, common=True)  # --source --root --out --split --no-progress + source/shard options
    add_config(p, default="demo", help="packaged run config name or YAML path (keys data.source, data.root)")
    add_json(p)  # no --seed: extraction draws nothing at random
    p.set_defaults(func=_cmd_extract)

    p = sub.add_parser("augment", help="synthesize negatives → sequence tables (train/val)")
    _common(p, "output directory (train.parquet, val.parquet)", progress=False)
    p.add_argument("--features", help="segment table (key data.features)")
    p.add_argument("--root", help="the synthetic world's root (synth_world.json): ground-truth labels for "
                                  "val/test (key data.root)")
    p.add_argument("--k-train", type=non_negative_float, help="negatives per take and position, train (key augment.k_train)")
    p.add_argument("--k-val", type=non_negative_float, help="negatives per take, position and family, val/test, fixed "
                                                "(key augment.k_val)")
    p.add_argument("--mode", help="training family when augment.families is empty: uniform, scenario, order, "
                                  "skip or repeat (key augment.mode)")
    p.add_argument("--swap-prob", type=float,
                   help="training only: probability of swapping a real segment for another of the same step "
                        "(key augment.swap_prob)")
    p.set_defaults(func=_cmd_augment)

    p = sub.add_parser("train", help="train the acceptance model (Lightning)")
    _common(p, "stage directory (checkpoints, logs, model/)")
    p.add_argument("--features", help="segment table (key data.features)")
    p.add_argument("--augment", required=True, help="directory of the augment stage")
    add_epochs(p, help="training epochs, >= 1 (key train.max_epochs)")
    p.add_argument("--accelerator", help="Lightning accelerator (key train.accelerator)")
    p.add_argument("--devices", help="Lightning devices, a count or 'auto' (key train.devices)")
    p.add_argument("--strategy", help="Lightning strategy, e.g. ddp (key train.strategy)")
    p.add_argument("--precision", help="Lightning precision, e.g. bf16-mixed (key train.precision)")
    p.add_argument("--ckpt-path", help="resume from this Lightning checkpoint (e.g. OUT/checkpoints/last.ckpt)")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("keystep", help="frozen-backbone key-step head + single-segment baseline")
    _common(p, "output directory (heads, label_mapping.csv, predictions)")
    p.add_argument("--features", help="segment table (key data.features)")
    p.add_argument("--model", required=True, help="TaskModel directory (train stage's model/) or Hub repo id")
    p.add_argument("--root", help="Ego-Exo4D root with annotations/keystep_benchmark, for the 278-class "
                                  "benchmark (key data.root)")
    p.set_defaults(func=_cmd_keystep)

    p = sub.add_parser("evaluate", help="acceptance metrics + report (merges keystep results in OUT/keystep)")
    _common(p, "run directory (metrics.json, report.md, plots/)", progress=False, seed=False)
    p.add_argument("--features", help="segment table (key data.features)")
    p.add_argument("--model", required=True, help="TaskModel directory (train stage's model/) or Hub repo id")
    p.add_argument("--augment", required=True, help="directory of the augment stage")
    p.add_argument("--train-dir", help="train stage directory (for curves); default OUT/train")
    p.add_argument("--gru-model", help="a GRU-backbone TaskModel directory: the LATMOS-GRU baseline's column")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("run", help="every stage end to end (embedded default when --root/--features are absent)")
    _common(p, "run directory")
    p.add_argument("--root", help="Ego-Exo4D root, real layout; omitted: generate the embedded default (key data.root)")
    p.add_argument("--source", help="omnivore | egovlpv2, precomputed features under ROOT/features (key data.source)")
    p.add_argument("--features", help="start from an existing segment table, e.g. from `latmos extract` "
                                      "(key data.features)")
    add_epochs(p, help="training epochs, >= 1 (key train.max_epochs)")
    p.set_defaults(func=_cmd_run)
