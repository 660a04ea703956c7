"""Rendering and writing of a synthetic world in the real Ego-Exo4D layout (package docstring)."""

from __future__ import annotations

import csv
import io
import math
import re
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.io import atomic_path, atomic_write_json, atomic_write_text
from pipeline.egoexo.synthetic.graphs import ScenarioDef, confusable_clusters
from pipeline.egoexo.synthetic.world import (
    FPS,
    WINDOW,
    PlannedSegment,
    PlannedTake,
    SynthConfig,
    World,
    WorldSummary,
    _blas_single_thread,
    _window_starts,
    build_world,
)

__all__ = ["generate_world", "render_take_features", "UUID_RE"]

UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


def render_take_features(world: World, take: PlannedTake, view: str = "ego") -> np.ndarray:
    """The window features of one take, ``float32 [N, dim]`` (deterministic per take and view)."""
    cfg = world.config
    dim = cfg.dim
    rng = np.random.default_rng([world.seed, 3, take.index, 0 if view == "ego" else 1])
    starts = _window_starts(take.frames)
    ends = np.minimum(starts + WINDOW / FPS, take.duration_sec)
    wlen = ends - starts
    seg_s = np.array([s.start_time for s in take.segments])
    seg_e = np.array([s.end_time for s in take.segments])
    ov = np.clip(np.minimum(ends[:, None], seg_e[None, :]) - np.maximum(starts[:, None], seg_s[None, :]), 0, None)
    ov = ov / wlen[:, None]
    bg = np.clip(1.0 - ov.sum(axis=1), 0.0, 1.0)
    idx = [world.step_uids.index(s.step.uid) for s in take.segments]
    P = world.bases["proto"]
    inst = (P @ (rng.standard_normal((len(idx) + 1, cfg.proto_rank)) * (cfg.instance_norm / math.sqrt(cfg.proto_rank))).T).T
    inst += rng.standard_normal((len(idx) + 1, dim)) * (cfg.instance_iso_norm / math.sqrt(dim))
    seg_vecs = (world.prototypes[idx].astype(np.float64) + inst[:-1]).astype(np.float32)
    bg_vec = (world.background.astype(np.float64) + inst[-1]).astype(np.float32)
    style_lr = cfg.style_norm + (cfg.exo_extra_style_norm if view != "ego" else 0.0)
    style = world.bases["style"] @ (rng.standard_normal(8) * (style_lr / math.sqrt(8)))
    style += rng.standard_normal(dim) * (cfg.style_iso_norm / math.sqrt(dim))
    centers = (starts + ends) / 2.0
    period = rng.uniform(30.0, 120.0, 4)
    phase = rng.uniform(0.0, 2 * math.pi, 4)
    waves = np.sin(2 * math.pi * centers[:, None] / period[None, :] + phase[None, :])  # [N, 4]
    # low-rank terms first (small), then the dense per-window noise in float32, in place
    x = np.ascontiguousarray(np.hstack([ov, bg[:, None], waves]).astype(np.float32))
    basis = np.vstack([seg_vecs, bg_vec[None, :],
                       (world.bases["drift"] * (cfg.drift_norm / 2.0)).T.astype(np.float32)])
    out = x @ basis
    out += style.astype(np.float32)[None, :]
    noise = rng.standard_normal((len(starts), dim), dtype=np.float32)
    noise *= np.float32(cfg.window_noise_norm / math.sqrt(dim))
    out += noise
    return out


def _tensor_bytes(arr: np.ndarray, rank3: bool = False) -> bytes:
    import torch

    t = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
    if rank3:
        t = t.reshape(t.shape[0], 1, t.shape[1])
    buf = io.BytesIO()  # saving to a BytesIO keeps the archive name fixed ("archive"), so bytes are stable
    torch.save(t, buf)
    return buf.getvalue()


def _write_bytes(path: Path, data: bytes) -> int:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return len(data)


def _taxonomy(scenarios: tuple[ScenarioDef, ...]) -> dict[str, dict[str, dict[str, Any]]]:
    tax: dict[str, dict[str, dict[str, Any]]] = {}
    for sc in scenarios:
        nodes: dict[str, dict[str, Any]] = {"0": {"id": 0, "is_leafnode": False, "name": sc.name, "parent_id": None,
                                                  "parent_name": None}}
        for gi, g in enumerate(sc.groups, start=1):
            nodes[str(gi)] = {"id": gi, "is_leafnode": False, "name": g, "parent_id": 0, "parent_name": sc.name}
        gid = {g: i for i, g in enumerate(sc.groups, start=1)}
        for s in sc.steps:
            nodes[str(s.local_id)] = {"id": s.local_id, "is_leafnode": True, "name": s.name,
                                      "parent_id": gid[s.group], "parent_name": s.group, "unique_id": s.uid}
        tax[sc.name] = nodes
    return tax


def _vocabulary(scenarios: tuple[ScenarioDef, ...]) -> dict[str, str]:
    voc: dict[str, str] = {}
    for sc in scenarios:
        for s in sc.steps:
            voc.setdefault(str(s.uid), s.name)
    return voc


_DESCRIPTIONS = ("{name}", "{name} carefully", "{name} with the right hand", "{name} on the table",
                 "{name}, then look at the camera", "Slowly {lname}")


def _segment_json(t: PlannedTake, seg: PlannedSegment, rng: np.random.Generator) -> dict[str, Any]:
    d = _DESCRIPTIONS[int(rng.integers(len(_DESCRIPTIONS)))]
    return {"start_time": seg.start_time, "end_time": seg.end_time, "step_id": seg.step.local_id,
            "step_name": seg.step.name, "step_description": d.format(name=seg.step.name, lname=seg.step.name.lower()),
            "is_essential": seg.step.is_essential, "step_unique_id": seg.step.uid}


def _take_json(t: PlannedTake) -> dict[str, Any]:
    fav: dict[str, Any] = {t.aria: {}}
    for stream, sid in (("rgb", "214-1"), ("slam-left", "1201-1"), ("slam-right", "1201-2"), ("et", "211-1")):
        fav[t.aria][stream] = {"cam_id": t.aria, "stream_id": sid, "readable_stream_id": stream,
                               "clip_uid": t.clip_uids[t.aria] if stream == "rgb" else None,
                               "relative_path": f"frame_aligned_videos/{t.aria}_{sid}.mp4"}
    for cam in t.exo_cams:
        fav[cam] = {"0": {"cam_id": cam, "stream_id": "0", "readable_stream_id": "0", "clip_uid": t.clip_uids[cam],
                          "relative_path": f"frame_aligned_videos/{cam}.mp4"}}
    ts0 = t.extra["timesync_start_idx"]
    return {"take_uid": t.take_uid, "take_name": t.take_name, "root_dir": f"takes/{t.take_name}",
            "duration_sec": t.duration_sec, "task_start_sec": round(t.lead_in, 5),
            "task_end_sec": round(t.segments[-1].end_time, 5) if t.segments[-1].end_time <= t.duration_sec else None,
            "task_name": t.scenario.name, "task_id": t.scenario.task_id,
            "parent_task_name": t.scenario.parent_task_name, "parent_task_id": t.scenario.parent_task_id,
            "best_exo": t.exo_cams[0], "is_narrated": False, "university_name": t.university,
            "participant_uid": t.extra["participant_uid"], "physical_setting_uid": t.extra["physical_setting_uid"],
            "timesync_start_idx": ts0, "timesync_end_idx": ts0 + t.frames + 1,
            "frame_aligned_videos": fav,
            "capture": {"cameras": [{"cam_id": t.aria, "is_ego": True}]
                        + [{"cam_id": c, "is_ego": False} for c in t.exo_cams]}}


def _clip_name(split: str, t: PlannedTake, seg: PlannedSegment, cam: str) -> str:
    return f"{split}/{t.take_name}/start{seg.start_time!r}_end{seg.end_time!r}_{cam}.mp4"


_CONFIG_YAML = """# Omnivore feature extraction config (stray file, as shipped next to the features)
model_name: omnivore_swinL_imagenet21k
input_type: video
fps: 30
frame_window: 32
stride: 16
dataset_version: egoexo
"""


def generate_world(out: str | Path, seed: int = 0, config: SynthConfig | None = None) -> WorldSummary:
    """Write the synthetic world under ``out`` in the real Ego-Exo4D layout (see the module docstring).

    Args:
        out: the root directory (created if needed; existing files of the same names are replaced
            atomically, other files are left alone).
        seed: the seed; the same ``(seed, config)`` gives byte-identical files.
        config: sizes and noise levels (``SynthConfig()``, the embedded default, if None).

    Returns:
        :class:`WorldSummary` with the counts of what was written.
    """
    with _blas_single_thread():
        return _generate(Path(out), seed, config or SynthConfig())


def _generate(root: Path, seed: int, cfg: SynthConfig) -> WorldSummary:
    t0 = time.perf_counter()
    world = build_world(seed, cfg)
    takes = world.takes
    jrng = np.random.default_rng([seed, 4])
    nbytes = 0

    def wjson(path: Path, obj: Any) -> None:
        nonlocal nbytes
        atomic_write_json(path, obj)
        nbytes += path.stat().st_size

    # takes.json and splits.json
    wjson(root / "takes.json", [_take_json(t) for t in takes])
    splits = ("train", "val", "test")
    wjson(root / "annotations" / "splits.json", {
        "split_to_take_uids": {sp: [t.take_uid for t in takes if t.split == sp] for sp in splits},
        "take_uid_to_split": {t.take_uid: t.split for t in takes},
        "take_uid_to_benchmark": {t.take_uid: ["keystep"] for t in takes}})

    # raw key-step annotations (train, val; test too when the config annotates it: synthetic only)
    scenarios = world.scenarios
    tax, voc = _taxonomy(scenarios), _vocabulary(scenarios)
    raw: dict[str, dict[str, Any]] = {}
    for sp in ("train", "val", "test") if cfg.annotate_test else ("train", "val"):
        ann = {}
        for t in sorted((t for t in takes if t.split == sp), key=lambda t: t.take_uid):
            segs = [_segment_json(t, s, jrng) for s in t.segments]
            if t.unsorted:
                segs = segs[::2] + segs[1::2]
            ann[t.take_uid] = {"take_uid": t.take_uid, "take_name": t.take_name, "scenario": t.scenario.name,
                               "annotation_meta": {k: t.extra[k] for k in ("annotation_uid", "annotator_id",
                                                                            "response_time", "job_id",
                                                                            "response_id")},
                               "segments": segs}
        raw[sp] = ann
        wjson(root / "annotations" / f"keystep_{sp}.json", {"annotations": ann, "taxonomy": tax, "vocabulary": voc})

    # benchmark files
    counts: dict[int, int] = {}
    first_seen: list[int] = []
    for sp in ("train", "val"):
        for a in raw[sp].values():
            for s in sorted(a["segments"], key=lambda s: s["start_time"]):
                counts[s["step_unique_id"]] = counts.get(s["step_unique_id"], 0) + 1
                if s["step_unique_id"] not in first_seen:
                    first_seen.append(s["step_unique_id"])
    families: dict[int, set[str]] = {}
    for sc in scenarios:
        for s in sc.steps:
            families.setdefault(s.uid, set()).add(sc.parent_task_name.lower().split()[0])
    # a step of several scenario families is named after all of them, as the real "health_cooking"
    family = {u: "_".join(sorted(f, reverse=True)) for u, f in families.items()}
    kept = [u for u in first_seen if counts[u] >= cfg.benchmark_min_instances]
    label_of = {u: i for i, u in enumerate(kept)}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["label_id", "step_unique_id", "step_name", "scenario_name"])
    for u in kept:
        w.writerow([label_of[u], u, voc[str(u)], family[u]])
    bdir = root / "annotations" / "keystep_benchmark"
    atomic_write_text(bdir / "label_mapping.csv", buf.getvalue())
    nbytes += (bdir / "label_mapping.csv").stat().st_size
    bench_counts: dict[str, int] = {}
    for sp in splits:
        rows = []
        for t in sorted((t for t in takes if t.split == sp), key=lambda t: t.take_uid):
            for seg in t.segments:
                if sp != "test" and seg.step.uid not in label_of:
                    continue
                ego = _clip_name(sp, t, seg, f"{t.aria}_214-1")
                row: dict[str, Any] = {"segment_name_list": [ego] + [_clip_name(sp, t, seg, c) for c in t.exo_cams],
                                       "ego_segment_name": ego, "take_uid": t.take_uid, "take_name": t.take_name,
                                       "start_time": seg.start_time, "end_time": seg.end_time}
                if sp != "test":
                    row.update(step_unique_id=seg.step.uid, label_id=label_of[seg.step.uid], step_name=seg.step.name)
                rows.append(row)
        bench_counts[sp] = len(rows)
        name = "test_unannotated" if sp == "test" else sp
        wjson(bdir / f"keystep_segment_{name}.json", {"date": "04/02/2024",
                                                       "description": "EgoExo4D Fine-grained Keystep Recognition",
                                                       "splits": sp, "segments": rows})

    # features (an earlier synthetic world in the same root leaves no stale take files behind)
    fdir = root / "features" / "omnivore_video"
    if (root / "synth_world.json").is_file() and fdir.is_dir():
        mine = {f"{t.take_uid}_{t.aria}_rgb.pt" for t in takes if t.has_features}
        mine |= {f"{t.take_uid}_cam01_0.pt" for t in takes if t.exo_file}
        for p in fdir.glob("*.pt"):
            if UUID_RE.match(p.name.split("_")[0]) and p.name not in mine:
                p.unlink()
    n_files = n_windows = 0
    for t in takes:
        if not t.has_features:
            continue
        arr = render_take_features(world, t)
        nbytes += _write_bytes(fdir / f"{t.take_uid}_{t.aria}_rgb.pt", _tensor_bytes(arr, t.rank3))
        n_files += 1
        n_windows += len(arr)
        if t.exo_file:
            nbytes += _write_bytes(fdir / f"{t.take_uid}_cam01_0.pt", _tensor_bytes(render_take_features(world, t, "exo")))
            n_files += 1
    if cfg.edge_cases:
        atomic_write_text(fdir / "config.yaml", _CONFIG_YAML)

    clusters = confusable_clusters(scenarios)
    conf_uids = {u for us in clusters.values() for u in us}
    ann_segs = [s for t in takes if t.split != "test" for s in t.segments]
    shared = sorted(u for u in world.step_uids if sum(u in sc.by_uid() for sc in scenarios) > 1)
    summary = WorldSummary(
        root=str(root), seed=seed, num_takes=len(takes),
        takes_by_split={sp: sum(t.split == sp for t in takes) for sp in splits},
        annotated_takes=sum(t.split != "test" for t in takes),
        segments_by_split={sp: sum(len(t.segments) for t in takes if t.split == sp) for sp in splits},
        num_steps=len({s.step.uid for t in takes if t.split != "test" for s in t.segments}),
        steps_by_split={sp: len({s.step.uid for t in takes if t.split == sp for s in t.segments}) for sp in splits},
        num_feature_files=n_files, num_windows=n_windows, benchmark_labels=len(kept),
        benchmark_segments=bench_counts, confusable_clusters=clusters, shared_steps=shared,
        confusable_fraction=round(sum(s.step.uid in conf_uids for s in ann_segs) / max(1, len(ann_segs)), 4),
        edge_cases=world.edge_cases)
    truth = {"generator": "pipeline.egoexo.synthetic", "seed": seed, "config": asdict(cfg),
             "note": "ground truth of the synthetic world; not part of the real Ego-Exo4D layout",
             "scenarios": [{"name": sc.name, "parent_task_name": sc.parent_task_name,
                            "steps": [{"key": s.key, "name": s.name, "step_unique_id": s.uid, "step_id": s.local_id,
                                       "is_essential": s.is_essential, "p": s.p,
                                       "after": [sc.step(a).uid for a in s.after], "cluster": s.cluster,
                                       "val_only": s.val_only, "repeatable": s.repeatable}
                                      for s in sc.steps]} for sc in scenarios],
             "confusable_clusters": clusters, "shared_steps": shared, "edge_cases": world.edge_cases,
             "validity": "pipeline.egoexo.synthetic.graphs (module docstring): a step's first occurrence follows every "
                         "essential ancestor and no descendant; only repeatable steps recur",
             "takes": {t.take_uid: {"split": t.split, "scenario": t.scenario.name,
                                    "steps": [s.step.uid for s in t.segments if not s.degenerate]} for t in takes}}
    wjson(root / "synth_world.json", truth)
    summary.bytes_written = nbytes
    summary.seconds = round(time.perf_counter() - t0, 3)
    return summary
