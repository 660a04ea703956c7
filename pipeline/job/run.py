"""The main job, stage by stage: features → negatives → acceptance model → key-step heads → report.

Every stage is a function with typed arguments that reads the previous stage's files and writes
its own into the run directory, so each can run alone (CLI ``latmos augment|train|keystep|evaluate``)
or all together (:func:`run_pipeline`, CLI ``latmos run``)::

    RUNDIR/config.yaml                 resolved run config
    RUNDIR/world/                      the embedded default (only when no --root/--features)
    RUNDIR/features/segments.parquet   segment-feature table (README, "Data contracts")
    RUNDIR/augment/{train,val}.parquet sequence tables (README, "Data contracts")
    RUNDIR/train/                      Lightning checkpoints, CSV logs, model/ (save_pretrained)
    RUNDIR/keystep/                    label_mapping.csv, heads, benchmark predictions
    RUNDIR/metrics.json, report.md, plots/*.png
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from pipeline.core.errors import LatmosDataError
from pipeline.core.io import atomic_path, atomic_write_json, atomic_write_text, read_json
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.egoexo.readers import (
    SkipLog,
    benchmark_dir,
    load_benchmark_segments,
    load_benchmark_takes,
    load_label_mapping,
)
from pipeline.egoexo.store import SegmentTable, read_segment_table, write_segment_table
from pipeline.egoexo.synthetic import SynthConfig, load_task_graphs
from pipeline.job.augment import build_split_set, read_sequences, take_sequences, write_sequences
from pipeline.job.baselines import BaselineConfig
from pipeline.job.config import ModelSection, RunConfig, load_config
from pipeline.job.evaluate import acceptance_metrics, acceptance_scores, by_family
from pipeline.job.families import FAMILIES, check_families, check_weights
from pipeline.job.guards import check_rows, features_digest, guarded
from pipeline.job.keystep import (
    KeystepConfig,
    LabelSpace,
    fit_head,
    keystep_methods,
    latent_features,
    match_benchmark_rows,
    predict_proba,
    topk_accuracy,
    write_predictions,
)
from pipeline.job.train import TrainConfig, fit_acceptance

__all__ = ["RunConfig", "load_config", "augment_stage", "train_stage", "keystep_stage", "evaluate_stage",
           "extract_stage", "run_pipeline"]

WINDOW_SOURCES = ("omnivore", "egovlpv2")


# -- stages -----------------------------------------------------------------------------------

def extract_stage(source: str, root: str | Path, out: str | Path, progress: bool = True,
                  options: dict[str, Any] | None = None, splits: tuple[str, ...] | None = None) -> dict[str, Any]:
    """Segment features of the raw key-step takes (train/val by default) under ``root`` → ``out`` (Parquet)."""
    from feature_extractors.job import extract_features

    summary = extract_features(source, root, out, splits or ("train", "val"), options=options, progress=progress)
    return summary.as_dict()


def _truth(truth_root: str | Path | None, labels: str, where: str):
    """Task graphs for ``labels`` (auto / truth / synthesis); a one-line error when ``truth`` is asked
    of a world without ground truth."""
    if labels == "synthesis":
        return None
    graphs = load_task_graphs(truth_root) if truth_root is not None else None
    if graphs is None and labels == "truth":
        raise LatmosDataError(f"{truth_root or where}: no ground truth (synth_world.json) for {where}=truth; "
                              "real data has only the synthesis rule's labels")
    return graphs


@guarded("augment")
def augment_stage(features: str | Path, out_dir: str | Path, k_train: float = 2, k_val: float = 1,
                  mode: str = "uniform", seed: int = 0, swap_prob: float = 0.5, *,
                  families: dict[str, float] | None = None, eval_families: list[str] | None = None,
                  labels: str = "auto", train_labels: str = "synthesis", neg_tail: int | None = None,
                  truth_root: str | Path | None = None, force: bool = False) -> dict[str, Any]:
    """Synthesize negatives: the training mix, and fixed val / test sets with every evaluation family.

    Training negatives mix ``families`` (``{family: weight}``; default ``{mode: 1}``), drawn with
    ``seed`` and labelled by the synthesis rule (positives only) unless ``train_labels`` is
    ``truth``. Val and test (when the table has labelled test takes) hold the positives plus
    ``k_val`` negatives per take and position of each family in ``eval_families`` (default: all),
    with fixed derived seeds, labelled from the task graphs when ``truth_root`` holds a synthetic
    world's ``synth_world.json`` (``labels``: auto / truth / synthesis). Each split draws only from
    its own takes. ``swap_prob`` (same-step instance swapping) and ``neg_tail`` (negatives cut that
    many steps after their first wrong step) apply to training only.
    """
    table = read_segment_table(features)
    out_dir = Path(out_dir)
    weights = check_weights(families or {mode: 1.0})
    evalf = check_families(eval_families or list(FAMILIES))
    truth = _truth(truth_root, labels, "augment.labels")
    train_truth = _truth(truth_root, train_labels, "augment.train_labels")
    splits = [("train", weights, k_train, seed, swap_prob, train_truth, True, neg_tail),
              ("val", dict.fromkeys(evalf, 1.0), k_val, seed + 10007, 0.0, truth, False, None)]
    test = table.meta["split"] == "test"
    if test.any() and table.meta.loc[test, "step_unique_id"].notna().all():
        splits.append(("test", dict.fromkeys(evalf, 1.0), k_val, seed + 20011, 0.0, truth, False, None))
    stats: dict[str, Any] = {}
    for split, w, k, s, swap, tr, share, tail in splits:
        seqs, fam = build_split_set(table.meta, split, w, k, s, tr, swap, share=share, neg_tail=tail)
        write_sequences(out_dir / f"{split}.parquet", seqs, {"k": str(k), "families": json.dumps(w), "seed": str(s),
                                                             "swap_prob": str(swap)})
        stats[split] = {"sequences": len(seqs), "positives": int((seqs.deviation < 0).sum()),
                        "steps": int(seqs.lengths.sum()), "seed": s, "labels": "truth" if tr is not None else "synthesis",
                        "families": fam}
    atomic_write_json(out_dir / "augment_summary.json", {
        "k_train": k_train, "k_val": k_val, "mode": mode, "swap_prob": swap_prob, "families": weights,
        "eval_families": evalf, "labels": labels, "train_labels": train_labels, "neg_tail": neg_tail,
        "truth_root": str(truth_root) if truth_root is not None else None, **stats})
    return stats


def _model_config(section: ModelSection, dim: int, provenance: dict[str, Any]) -> TaskModelConfig:
    # ModelSection's fields are TaskModelConfig fields (minus obs_shape/meta, which come from the data)
    return TaskModelConfig(obs_shape=[dim], **asdict(section),
                           meta={"feature_source": provenance.get("source"), "modality": provenance.get("modality"),
                                 "feature_model": provenance.get("model"),
                                 "features_sha256": provenance.get("features_sha256")})


@guarded("train")
def train_stage(features: str | Path, augment_dir: str | Path, out_dir: str | Path, model: ModelSection,
                train: TrainConfig, seed: int = 0, ckpt_path: str | Path | None = None,
                progress: bool = True, force: bool = False) -> dict[str, Any]:
    """Train the acceptance model on the sequence tables; the model lands in ``out_dir/model``."""
    table = read_segment_table(features)
    tr = read_sequences(Path(augment_dir) / "train.parquet")
    va = read_sequences(Path(augment_dir) / "val.parquet")
    n = len(table)
    for name, s in (("train", tr), ("val", va)):
        check_rows(s.rows, n, Path(augment_dir) / f"{name}.parquet", features)
    # fresh negatives per epoch use the settings the augment stage recorded; without its summary
    # (a sequence table made elsewhere) the given training negatives are kept for every epoch
    summary = Path(augment_dir) / "augment_summary.json"
    resample = None
    if summary.is_file():
        aug = read_json(summary)
        missing = [key for key in ("k_train", "families", "swap_prob") if key not in aug]
        if missing:
            raise LatmosDataError(f"{summary}: no {', '.join(missing)} (written by another version?); rerun augment")
        k, weights, swap = float(aug["k_train"]), dict(aug["families"]), float(aug["swap_prob"])
        truth = _truth(aug.get("truth_root"), aug.get("train_labels", "synthesis"), "augment.train_labels")

        tail = aug.get("neg_tail")

        def resample(epoch: int):
            return build_split_set(table.meta, "train", weights, k, seed + 1_000_003 * epoch, truth, swap,
                                   neg_tail=tail)[0]

    prov = {**table.provenance, "features_sha256": features_digest(features)}
    model_config, row_labels = _model_config(model, table.dim, prov), None
    if train.step_loss_weight > 0:  # the step head reads the training split's key-step classes
        space = LabelSpace.from_training(table.meta)
        row_labels = space.encode(table.meta["step_unique_id"])
        model_config = replace(model_config, step_classes=space.num_classes,
                               meta={**model_config.meta, "step_ids": space.frame["step_unique_id"].tolist()})
    res = fit_acceptance(table.embeddings, tr, va, model_config, train, out_dir, seed=seed, ckpt_path=ckpt_path,
                         progress=progress, resample_train=resample, row_labels=row_labels)
    return {"model_dir": str(res.model_dir), "val": res.val_metrics, "epochs": res.epochs,
            "resampled_negatives": resample is not None,
            "fit_seconds": round(res.seconds, 1), "train_sequences_per_second": round(res.train_sequences_per_second, 1)}


def _head_eval(train_x: np.ndarray, train_y: np.ndarray, groups: np.ndarray, val_x: np.ndarray, val_y: np.ndarray,
               space: LabelSpace, cfg: KeystepConfig, seed: int):
    fitted = fit_head(train_x, train_y, groups, space.num_classes, cfg, seed)
    proba = predict_proba(fitted.head, val_x)
    return fitted, proba, {"top1": topk_accuracy(proba, val_y, 1), "top5": topk_accuracy(proba, val_y, 5),
                           "epochs": fitted.epochs}


@guarded("keystep")
def keystep_stage(features: str | Path, model_dir: str | Path, out_dir: str | Path, config: KeystepConfig,
                  seed: int = 0, root: str | Path | None = None, progress: bool = True,
                  baselines: BaselineConfig | None = None, force: bool = False) -> dict[str, Any]:
    """Fit the frozen-backbone key-step head and the baselines; evaluate on val (and test when the
    table has labelled test takes).

    Both label spaces: the training split's step ids, and (when ``root`` holds the benchmark files)
    the official ``label_mapping.csv``; benchmark val/test predictions are written keyed by
    ``ego_segment_name``.
    """
    from safetensors.torch import save_file

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    table = read_segment_table(features)
    meta = table.meta
    model = TaskModel.from_pretrained(model_dir)
    for p in model.parameters():
        p.requires_grad_(False)
    if model.obs_shape != [table.dim]:
        raise LatmosDataError(f"{model_dir}: model expects observations {model.obs_shape}, table has dim {table.dim}")
    skips = SkipLog("keystep")
    split = meta["split"].to_numpy()
    takes = meta["take_uid"].to_numpy()
    eval_splits = [s for s in ("val", "test") if meta.loc[split == s, "step_unique_id"].notna().any()]
    positives = {s: take_sequences(meta, s) for s in ("train", *eval_splits)}
    emb = np.asarray(table.embeddings)
    latent = sum(latent_features(model, emb, s) for s in positives.values())
    head_in = np.hstack([latent, emb]) if config.features == "latent+segment" else latent
    results: dict[str, Any] = {}

    def evaluate_space(space: LabelSpace, train_rows: np.ndarray, val_rows: np.ndarray, y_train: np.ndarray,
                       y_val: np.ndarray, tag: str):
        out = {}
        heads = {}
        for kind, feats in (("latent", head_in), ("single", emb)):
            fitted, proba, m = _head_eval(feats[train_rows], y_train, takes[train_rows], feats[val_rows], y_val,
                                          space, config, seed)
            heads[kind] = (fitted, proba)
            out[f"top1_{kind}"], out[f"top5_{kind}"] = m["top1"], m["top5"]
            out[f"epochs_{kind}"] = m["epochs"]
            with atomic_path(out_dir / f"{tag}_{kind}_head.safetensors") as tmp:  # no pickles
                save_file({k: v.contiguous() for k, v in fitted.head.state_dict().items()}, str(tmp))
        out["num_train_segments"], out["num_val_segments"] = int(len(train_rows)), int(len(val_rows))
        out["num_classes"] = space.num_classes
        return out, heads

    # (a) training-split label space: LATMOS, the single segment and the context baselines, val and test
    space = LabelSpace.from_training(meta)
    space.write_csv(out_dir / "label_mapping.csv")
    y = space.encode(meta["step_unique_id"])
    results["keystep"] = keystep_methods(emb, latent, head_in, y, split, takes, positives, eval_splits, space,
                                         config, seed, baselines, skips, out_dir)

    # (b) the official benchmark label space
    bench_info: dict[str, Any] = {"available": False}
    needed = ("label_mapping.csv", "keystep_segment_train.json", "keystep_segment_val.json")
    if root is not None and all((benchmark_dir(root) / f).is_file() for f in needed):
        bspace = LabelSpace.from_benchmark(load_label_mapping(root))
        bspace.write_csv(out_dir / "benchmark_label_mapping.csv")
        rows_by_split, labels_by_split, bench_frames = {}, {}, {}
        for s in ("train", "val"):
            bench = load_benchmark_segments(root, s, skips=skips)
            r = match_benchmark_rows(meta, bench, skips=skips)
            lab = bench["label_id"].to_numpy(dtype=np.int64, na_value=-1)
            ok = (r >= 0) & (lab >= 0)
            rows_by_split[s], labels_by_split[s], bench_frames[s] = r[ok], lab[ok], bench[ok].reset_index(drop=True)
        bres, bheads = evaluate_space(bspace, rows_by_split["train"], rows_by_split["val"], labels_by_split["train"],
                                      labels_by_split["val"], "benchmark")
        write_predictions(out_dir / "benchmark_predictions_val.json", bench_frames["val"]["ego_segment_name"].tolist(),
                          bheads["latent"][1], bspace, "val")
        bench_info = {"available": True, "val_predictions": "benchmark_predictions_val.json"}
        test_info = _benchmark_test_predictions(root, table, model, bheads["latent"][0].head, bspace, out_dir, progress,
                                                config.features)
        bench_info.update(test_info)
        results["keystep_benchmark"] = {"val": bres}
    else:
        bench_info["note"] = f"no {'/'.join(needed)} under annotations/keystep_benchmark"
    results["keystep_benchmark_info"] = bench_info
    results["keystep_skips"] = skips.as_dict()
    atomic_write_json(out_dir / "keystep_summary.json", results)
    return results


def _benchmark_test_predictions(root: str | Path, table: SegmentTable, model: TaskModel, head, space: LabelSpace,
                                out_dir: Path, progress: bool, features: str = "latent") -> dict[str, Any]:
    """Predict the unannotated benchmark test segments (window sources only: they need features)."""
    source = table.provenance.get("source")
    test_file = benchmark_dir(root) / "keystep_segment_test_unannotated.json"
    if not test_file.is_file():
        return {"test_predictions": None, "test_note": "no keystep_segment_test_unannotated.json"}
    if source not in WINDOW_SOURCES:
        return {"test_predictions": None, "test_note": f"test features need re-extraction with source {source}"}
    from feature_extractors.base import get_extractor
    from feature_extractors.job import results_to_table

    takes = load_benchmark_takes(root, "test")
    ex = get_extractor(source)
    res = list(ex.extract(Path(root), takes))
    meta, emb = results_to_table(res)
    if len(meta) == 0:
        return {"test_predictions": None, "test_note": "no test segment had features"}
    write_segment_table(out_dir / "benchmark_test_segments.parquet", meta, emb, ex.provenance())
    lat = latent_features(model, emb, take_sequences(meta, "test"))
    proba = predict_proba(head, np.hstack([lat, np.asarray(emb)]) if features == "latent+segment" else lat)
    bench = load_benchmark_segments(root, "test")
    rows = match_benchmark_rows(meta, bench)
    ok = rows >= 0
    write_predictions(out_dir / "benchmark_predictions_test.json", bench["ego_segment_name"][ok].tolist(),
                      proba[rows[ok]], space, "test")
    return {"test_predictions": "benchmark_predictions_test.json", "test_segments": int(ok.sum()),
            "test_segments_without_features": int((~ok).sum())}


def _single_head_predictions(keystep_dir: Path, emb: np.ndarray):
    """The training-space single-segment head's predicted class per row, and the label space; None
    when the key-step stage did not run."""
    from safetensors.torch import load_file

    from pipeline.job.keystep import KeystepHead

    f, lm = keystep_dir / "train_space_single_head.safetensors", keystep_dir / "label_mapping.csv"
    if not (f.is_file() and lm.is_file()):
        return None
    import pandas as pd

    space = LabelSpace(pd.read_csv(lm), "training-split")
    state = load_file(str(f))
    head = KeystepHead(emb.shape[1], space.num_classes, state["net.0.weight"].shape[0])
    head.load_state_dict(state)
    return predict_proba(head, emb).argmax(1), space


def acceptance_table(table: SegmentTable, scores: dict[str, tuple[Any, np.ndarray]], keystep_dir: Path,
                     baselines: BaselineConfig, gru_model: TaskModel | None) -> dict[str, Any]:
    """Family x method metrics on val and test: LATMOS (threshold 0.5), LATMOS-GRU and the baselines
    (threshold chosen on val, :func:`pipeline.job.baselines.best_threshold`)."""
    from pipeline.core.negatives import step_labels
    from pipeline.job.baselines import acceptance_baselines, best_threshold, bigram_counts

    emb = np.asarray(table.embeddings)
    method_scores: dict[str, dict[str, np.ndarray]] = {s: {"latmos": p} for s, (_, p) in scores.items()}
    thresholds = {"latmos": 0.5}
    if gru_model is not None:
        for s, (seqs, _) in scores.items():
            method_scores[s]["latmos_gru"] = acceptance_scores(gru_model, emb, seqs)
        thresholds["latmos_gru"] = 0.5
    if baselines.enabled:
        single = _single_head_predictions(keystep_dir, emb)
        if single is not None:
            pred, space = single
            tr = take_sequences(table.meta, "train")
            y = space.encode(table.meta["step_unique_id"])
            counts = bigram_counts(y[tr.rows], tr.offsets, space.num_classes)
            for s, (seqs, _) in scores.items():
                method_scores[s].update(acceptance_baselines(table.meta, emb, seqs, pred, space.encode, counts,
                                                             baselines.smoothing))
            if "val" in scores:
                vseqs = scores["val"][0]
                yv = step_labels(vseqs.lengths, vseqs.deviation)
                for name, sc in method_scores["val"].items():
                    thresholds.setdefault(name, best_threshold(sc, yv))
    out: dict[str, Any] = {"thresholds": thresholds}
    for s, (seqs, _) in scores.items():
        out[s] = {name: by_family(sc, seqs, thresholds[name]) for name, sc in method_scores[s].items()
                  if name in thresholds}
    return out


@guarded("evaluate")
def evaluate_stage(features: str | Path, model_dir: str | Path, augment_dir: str | Path, run_dir: str | Path,
                   keystep: dict[str, Any] | None = None, train_dir: str | Path | None = None, *,
                   gru_model_dir: str | Path | None = None, baselines: BaselineConfig | None = None,
                   force: bool = False) -> dict[str, Any]:
    """Acceptance metrics on the val, test and train sequences (overall and per negative family, for
    LATMOS and the baselines), merge key-step results, write the report."""
    from pipeline.job.report import write_report

    run_dir = Path(run_dir)
    baselines = baselines or BaselineConfig()
    table = read_segment_table(features)
    model = TaskModel.from_pretrained(model_dir)
    metrics: dict[str, Any] = {"acceptance": {}}
    scores = {}
    for split in ("val", "test", "train"):
        path = Path(augment_dir) / f"{split}.parquet"
        if not path.is_file():
            continue
        seqs = read_sequences(path)
        check_rows(seqs.rows, len(table), path, features)
        p = acceptance_scores(model, table.embeddings, seqs)
        metrics["acceptance"][split] = acceptance_metrics(p, seqs)
        scores[split] = (seqs, p)
    gru = TaskModel.from_pretrained(gru_model_dir) if gru_model_dir and Path(gru_model_dir).is_dir() else None
    eval_scores = {s: v for s, v in scores.items() if s != "train"}
    metrics["acceptance_by_family"] = acceptance_table(table, eval_scores, run_dir / "keystep", baselines, gru)
    aug_summary = Path(augment_dir) / "augment_summary.json"
    if aug_summary.is_file():
        aug = read_json(aug_summary)
        metrics["negatives"] = {s: {"labels": aug[s]["labels"], "families": aug[s]["families"]}
                                for s in ("train", "val", "test") if s in aug}
        metrics["negatives"]["training_mix"] = aug.get("families")
    if keystep is None and (run_dir / "keystep" / "keystep_summary.json").is_file():
        keystep = read_json(run_dir / "keystep" / "keystep_summary.json")
    if keystep:
        metrics.update(keystep)
    summary_path = Path(train_dir or run_dir / "train") / "train_summary.json"
    if summary_path.is_file():
        ts = read_json(summary_path)
        metrics["training"] = {k: ts[k] for k in ("epochs", "fit_seconds", "train_sequences", "val_sequences",
                                                  "train_sequences_per_second", "parameters") if k in ts}
    metrics["data"] = {"features": str(features), "provenance": table.provenance, "segments": len(table),
                       "takes": {s: int(table.meta.loc[table.meta["split"] == s, "take_uid"].nunique())
                                 for s in ("train", "val", "test") if (table.meta["split"] == s).any()}}
    write_report(run_dir, metrics, table, model, scores, train_dir=Path(train_dir or run_dir / "train"))
    atomic_write_json(run_dir / "metrics.json", metrics)
    return metrics


def read_provenance_checked(features: str | Path, source: str | None) -> dict[str, Any]:
    """The table's provenance; a one-line error if ``source`` is given and differs."""
    from pipeline.egoexo.store import read_provenance

    prov = read_provenance(features)
    if source is not None and prov.get("source") != source:
        raise LatmosDataError(f"{features}: provenance source={prov.get('source')!r} does not match the requested {source!r}")
    return prov


@guarded("run")
def run_pipeline(config: RunConfig, out: str | Path, progress: bool = True,
                 expect_source: str | None = None, force: bool = False) -> dict[str, Any]:
    """Run every stage into ``out``; with no ``data.root``/``data.features`` generate the embedded
    default world first. Returns the metrics (also in ``out/metrics.json``).

    ``expect_source``: with ``data.features``, refuse a table whose provenance names another source.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    cfg = config
    atomic_write_text(out / "config.yaml", yaml.safe_dump(cfg.to_dict(), sort_keys=False))
    root = cfg.data.root
    timings: dict[str, float] = {}
    features: Path
    summary: dict[str, Any] = {}
    if cfg.data.features:
        features = Path(cfg.data.features)
        read_provenance_checked(features, expect_source)
    else:
        if root is None:
            from pipeline.egoexo.synthetic import generate_world

            t = time.perf_counter()
            root = str(out / "world")
            generate_world(root, seed=cfg.data.synth_seed, config=SynthConfig.named(cfg.data.synth_size))
            timings["synth"] = time.perf_counter() - t
        t = time.perf_counter()
        features = out / "features" / "segments.parquet"
        # a synthetic world annotates its test takes (keystep_test.json); real data has train and val only
        splits = ("train", "val", "test") if (Path(root) / "annotations" / "keystep_test.json").is_file() else None
        summary = extract_stage(cfg.data.source, root, features, progress=progress, splits=splits)
        atomic_write_json(out / "features" / "extract_summary.json", summary)
        timings["extract"] = time.perf_counter() - t
    t = time.perf_counter()
    ag = cfg.augment
    augment_stage(features, out / "augment", ag.k_train, ag.k_val, ag.mode, cfg.seed, ag.swap_prob,
                  families=dict(ag.families) or None, eval_families=list(ag.eval_families) or None, labels=ag.labels,
                  train_labels=ag.train_labels, neg_tail=ag.neg_tail, truth_root=root)
    timings["augment"] = time.perf_counter() - t
    t = time.perf_counter()
    tr = train_stage(features, out / "augment", out / "train", cfg.model, cfg.train, cfg.seed, progress=progress)
    timings["train"] = time.perf_counter() - t
    t = time.perf_counter()
    gru_dir = None
    if cfg.baselines.enabled and cfg.baselines.gru:  # LATMOS with a GRU backbone, same data and protocol
        gru_train = replace(cfg.train, max_epochs=cfg.baselines.gru_max_epochs or cfg.train.max_epochs)
        gru_dir = train_stage(features, out / "augment", out / "train_gru", replace(cfg.model, backbone="gru"),
                              gru_train, cfg.seed, progress=progress)["model_dir"]
        timings["train_gru"] = time.perf_counter() - t
        t = time.perf_counter()
    ks = keystep_stage(features, tr["model_dir"], out / "keystep", cfg.keystep, cfg.seed, root=root, progress=progress,
                       baselines=cfg.baselines)
    timings["keystep"] = time.perf_counter() - t
    t = time.perf_counter()
    metrics = evaluate_stage(features, tr["model_dir"], out / "augment", out, ks, out / "train", gru_model_dir=gru_dir,
                             baselines=cfg.baselines)
    timings["evaluate"] = time.perf_counter() - t
    timings["total"] = time.perf_counter() - t0
    metrics["timings_seconds"] = {k: round(v, 1) for k, v in timings.items()}
    # every stage's counted skips, with examples, in the final summary
    metrics["skips"] = {"extract": summary.get("skipped", {}), "keystep": metrics.get("keystep_skips", {})}
    atomic_write_json(out / "metrics.json", metrics)
    return metrics
