"""Main-job benchmarks (figures printed, nothing asserted).

1. Negative synthesis: the vectorised :func:`pipeline.job.augment.synthesize` vs a straightforward
   per-take Python loop doing identical work (same pools, same prefix-validity rejection).
2. Loading a 100k × 1536 segment table (``.parquet`` and the ``.arrow`` second format, no side
   file) into a contiguous float32 array and touching every value, vs reading the same bytes raw
   (``np.fromfile``), each in a fresh process, with peak RSS relative to the embeddings' size
   (goals: >= 0.5 x raw speed, peak <= 1.3 x).
3. Training throughput (sequences/s) of the LATMOS trainer vs a bare padded PyTorch loop on the same
   data and the demo architecture, measured in the same run (goal: >= 3x); the machine's load
   average is printed with it, since both figures fall when the machine is shared.
4. The same trainer alone and while a CPU-bound competitor process runs (goal: no more than 2x
   slower when another process shares the machine).
5. ``make demo``: the wall time of ``latmos run`` on the embedded default, in a child process, after
   install (goal: <= 2 minutes).
6. The planner's per-expansion cost, cached ``step()`` vs re-running the path at depths 20 and 60
   (``benchmarks/planning_latent_reuse.py``, goals >= 5x and >= 15x).
7. The scale goal (cost growing no worse than linearly in segments) quoted from ``docs/scale.json``,
   written by ``benchmarks/bench_scale.py`` (tens of minutes; not rerun here).

It ends with one line per goal of issue 26: value, goal, met or missed.

Run: ``python benchmarks/bench_pipeline.py [--rows 100000] [--takes 3000] [--skip-train] [--skip-demo]
[--skip-planner]``.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

ROOT = Path(__file__).resolve().parents[1]


def synthetic_meta(n_takes: int, seed: int = 0) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    lengths = rng.integers(5, 16, n_takes)
    take = np.repeat(np.arange(n_takes), lengths)
    pos = np.concatenate([np.arange(n) for n in lengths])
    scen = take % 3
    step = scen * 100 + (pos + rng.integers(0, 3, len(pos))) % 30
    return pd.DataFrame({"take_uid": [f"t{t:06d}" for t in take], "split": "train", "scenario": scen.astype(str),
                         "start_time": pos * 5.0, "step_unique_id": pd.array(step, dtype="Int32")})


def loop_synthesize(meta: pd.DataFrame, k: int, seed: int) -> list[list[int]]:
    """The straightforward version: Python loops over takes, deviations, samples and positions."""
    import random

    rnd = random.Random(seed)
    takes: dict[str, list[int]] = {}
    for i, u in enumerate(meta["take_uid"]):
        takes.setdefault(u, []).append(i)
    steps = meta["step_unique_id"].tolist()
    by_step: dict[int, list[int]] = {}
    for i, s in enumerate(steps):
        by_step.setdefault(s, []).append(i)
    step_ids = sorted(by_step)
    prefixes = set()
    for rows in takes.values():
        for i in range(len(rows) + 1):
            prefixes.add(tuple(steps[r] for r in rows[:i]))
    out = []
    for rows in takes.values():
        out.append(list(rows))
        for i in range(len(rows)):
            for _ in range(k):
                seq = list(rows[:i])
                for j in range(i, len(rows)):
                    for _ in range(20):
                        s = rnd.choice(step_ids)
                        if j > i or tuple(steps[r] for r in seq) + (s,) not in prefixes:
                            break
                    seq.append(rnd.choice(by_step[s]))
                out.append(seq)
    return out


def bench_augment(n_takes: int) -> dict:
    from pipeline.job.augment import synthesize

    meta = synthetic_meta(n_takes)
    synthesize(meta.iloc[:50], "train", k=2, seed=0)  # warm-up (first-call import and allocation costs)
    t_vec = t_loop = float("inf")
    for _ in range(3):  # best of 3 for both
        t = time.perf_counter()
        v = synthesize(meta, "train", k=2, seed=0)
        t_vec = min(t_vec, time.perf_counter() - t)
        t = time.perf_counter()
        loop = loop_synthesize(meta, 2, 0)
        t_loop = min(t_loop, time.perf_counter() - t)
    assert len(loop) == len(v)
    return {"takes": n_takes, "sequences": len(v), "vectorised_s": round(t_vec, 4), "loop_s": round(t_loop, 3),
            "speedup": round(t_loop / t_vec, 1)}


_LOAD = r"""
import sys, time, json, numpy as np
def hwm():  # peak resident set (kB) of this process so far
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmHWM")).split()[1])
mode, path, n, d = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
if mode == "table":
    from pipeline.egoexo.store import read_segment_table
    import pyarrow, pandas
base = hwm()
t = time.perf_counter()
if mode == "table":
    x = read_segment_table(path).embeddings
else:
    x = np.fromfile(path, dtype=np.float32).reshape(n, d)
s = float(x[:, 0].sum() + x[-1].sum())  # touch the data as a consumer would
s += float(x.sum())
dt = time.perf_counter() - t
assert x.shape == (n, d) and x.flags.c_contiguous
print(json.dumps({"seconds": dt, "peak_rss_mb": (hwm() - base) / 1024}))
"""


def bench_load(n: int, d: int = 1536) -> dict:
    from pipeline.egoexo.store import write_segment_table

    with tempfile.TemporaryDirectory() as tmp:
        rng = np.random.default_rng(0)
        emb = (rng.standard_normal((n, 32)).astype(np.float32) @ rng.standard_normal((32, d)).astype(np.float32))
        emb += 0.1 * rng.standard_normal((n, d)).astype(np.float32)
        meta = pd.DataFrame({"take_uid": [f"t{i // 10:06d}" for i in range(n)], "take_name": "x", "scenario": "s",
                             "split": "train", "segment_index": np.arange(n, dtype=np.int32) % 10,
                             "start_time": np.arange(n) * 1.0, "end_time": np.arange(n) * 1.0 + 0.5,
                             "step_unique_id": pd.array(np.arange(n) % 300, dtype="Int32"), "step_name": None,
                             "step_description": None, "is_essential": pd.array([True] * n, dtype="boolean")})
        raw = Path(tmp) / "raw.f32"
        tables = {fmt: Path(tmp) / f"t.{fmt}" for fmt in ("parquet", "arrow")}
        write_s = {}
        for fmt, table in tables.items():
            t = time.perf_counter()
            write_segment_table(table, meta, emb, {"source": "bench"})
            write_s[fmt] = round(time.perf_counter() - t, 2)
        emb.tofile(raw)
        data_mb = emb.nbytes / 2**20
        del emb
        res = {}
        for key, mode, path in (("raw", "raw", raw), *((f, "table", tables[f]) for f in tables)):
            runs = [json.loads(subprocess.run([sys.executable, "-c", _LOAD, mode, str(path), str(n), str(d)],
                                              capture_output=True, text=True, check=True).stdout) for _ in range(3)]
            res[key] = min(runs, key=lambda r: r["seconds"])
        out = {"rows": n, "dim": d, "data_mb": round(data_mb, 1), "raw_read_s": round(res["raw"]["seconds"], 3),
               "raw_peak_rss_over_data": round(res["raw"]["peak_rss_mb"] / data_mb, 2)}
        for fmt, table in tables.items():
            r = res[fmt]
            out[fmt] = {"file_mb": round(table.stat().st_size / 2**20, 1), "write_s": write_s[fmt],
                        "read_s": round(r["seconds"], 3),
                        "vs_raw_speed": round(res["raw"]["seconds"] / r["seconds"], 2), "goal_speed": ">= 0.5",
                        "peak_rss_over_data": round(r["peak_rss_mb"] / data_mb, 2), "goal_peak": "<= 1.3"}
        return out


def train_data(n_takes: int):
    """Random 1536-d embeddings of a synthetic world's segments and its train / val sequence sets
    (positives and synthesized negatives; takes ending in 0 or 1 are the val split)."""
    from pipeline.job.augment import synthesize

    meta = synthetic_meta(n_takes)
    meta["split"] = np.where(meta["take_uid"].str[-1].isin(list("01")), "val", "train")
    emb = np.random.default_rng(0).standard_normal((len(meta), 1536)).astype(np.float32)
    return emb, synthesize(meta, "train", k=2, seed=0), synthesize(meta, "val", k=1, seed=1)


def _bare_batches(emb, seqs, batch_size: int, rng):
    """Random batches, each padded to its longest sequence (what a plain PyTorch loop does)."""
    import torch

    order = rng.permutation(len(seqs))
    for i in range(0, len(order), batch_size):
        idx = order[i: i + batch_size]
        t = max(len(seqs.sequence(j)) for j in idx)
        obs = torch.zeros(len(idx), t, emb.shape[1])
        accept = torch.full((len(idx), t), -100, dtype=torch.long)
        for b, j in enumerate(idx):
            r = seqs.sequence(j)
            obs[b, : len(r)] = emb[torch.from_numpy(np.asarray(r, dtype=np.int64))]
            lab = torch.ones(len(r), dtype=torch.long)
            if seqs.deviation[j] >= 0:
                lab[seqs.deviation[j]:] = 0
            accept[b, : len(r)] = lab
        yield obs, accept != -100, accept


def bare_loop(emb: np.ndarray, tr, va, model_config, epochs: int, batch_size: int, seed: int = 0) -> float:
    """Training sequences/s of a bare PyTorch loop on the same data and architecture: random padded
    batches, AdamW, gradient clipping, one validation pass per epoch, torch's default threads."""
    import torch
    import torch.nn.functional as F

    from pipeline.core.model import TaskModel

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model, e = TaskModel(model_config), torch.from_numpy(emb)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    t0 = time.perf_counter()
    for _ in range(epochs):
        model.train()
        for obs, mask, accept in _bare_batches(e, tr, batch_size, rng):
            loss = F.cross_entropy(model(obs, mask).accept_logits.reshape(-1, 2), accept.reshape(-1), ignore_index=-100)
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
        model.eval()
        with torch.no_grad():
            for obs, mask, _ in _bare_batches(e, va, batch_size * 2, rng):
                model(obs, mask)
    return len(tr) * epochs / (time.perf_counter() - t0)


def _latmos_fit(emb, tr, va, cfg, epochs: int) -> float:
    """Training sequences/s of the LATMOS trainer (``fit_acceptance``, its default threads)."""
    from pipeline.job.train import TrainConfig, fit_acceptance

    with tempfile.TemporaryDirectory() as tmp:
        res = fit_acceptance(emb, tr, va, cfg, TrainConfig(max_epochs=epochs, batch_size=64, accelerator="cpu",
                                                           patience=99), tmp, progress=False)
    return res.train_sequences_per_second


_COMPETITOR = "while True: pass"  # one CPU-bound process: a core taken by someone else's job


def bench_train(epochs: int = 2, n_takes: int = 150) -> tuple[dict, dict]:
    """The LATMOS trainer (``fit_acceptance``: length-bucketed batches, Lightning, train.threads = 1)
    vs :func:`bare_loop`, in the same process on the same data (demo architecture: attention,
    H = 128, 4 layers, 4 heads, batch 64). Goal: >= 3x. Then the trainer again while a CPU-bound
    competitor process runs: the slowdown (goal: <= 2x)."""
    import torch

    from pipeline.core.model import TaskModelConfig

    emb, tr, va = train_data(n_takes)
    cfg = TaskModelConfig(obs_shape=[1536], hidden_dim=128, num_layers=4, num_heads=4, dropout=0.2)
    default_threads = torch.get_num_threads()
    bare = bare_loop(emb, tr, va, cfg, epochs, 64)
    torch.set_num_threads(1)  # the same loop on one thread: how much of the gain is the thread count
    bare1 = bare_loop(emb, tr, va, cfg, epochs, 64)
    torch.set_num_threads(default_threads)
    load = os.getloadavg()[0]
    alone = _latmos_fit(emb, tr, va, cfg, epochs)
    ratio = alone / bare
    train = {"train_sequences": len(tr), "mean_length": round(float(tr.lengths.mean()), 1),
             "max_length": int(tr.lengths.max()), "epochs": epochs, "latmos_sequences_per_s": round(alone, 1),
             "bare_loop_sequences_per_s": round(bare, 1), "bare_loop_threads": default_threads,
             "bare_loop_1_thread_sequences_per_s": round(bare1, 1),
             "ratio": round(ratio, 2), "goal": ">= 3", "met": ratio >= 3,
             "ratio_vs_1_thread_loop": round(alone / bare1, 2),
             "load_average_1min": round(load, 2), "cores": os.cpu_count()}
    competitor = subprocess.Popen([sys.executable, "-c", _COMPETITOR])
    try:
        time.sleep(1.0)  # let it take its core
        load_shared = os.getloadavg()[0]
        shared = _latmos_fit(emb, tr, va, cfg, epochs)
    finally:
        competitor.kill()
        competitor.wait()
    slowdown = alone / shared
    shared_res = {"latmos_alone_sequences_per_s": round(alone, 1), "latmos_shared_sequences_per_s": round(shared, 1),
                  "competitor": "one CPU-bound process", "slowdown": round(slowdown, 2), "goal": "<= 2",
                  "met": slowdown <= 2, "load_average_1min": round(load_shared, 2), "cores": os.cpu_count()}
    return train, shared_res


def bench_demo() -> dict:
    """``make demo`` after install: ``latmos run`` on the embedded default in a child process (its
    config's threads), wall time and the run's stage times. Goal: <= 120 s."""
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    with tempfile.TemporaryDirectory() as tmp:
        load = os.getloadavg()[0]
        t = time.perf_counter()
        subprocess.run([sys.executable, "-c", "from pipeline.cli import main; raise SystemExit(main())", "run",
                        "--out", str(Path(tmp) / "demo"), "--no-progress"], cwd=ROOT, env=env, check=True,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        wall = time.perf_counter() - t
        stages = json.loads((Path(tmp) / "demo" / "metrics.json").read_text()).get("timings_seconds", {})
    return {"wall_s": round(wall, 1), "stages_s": stages, "goal_s": "<= 120", "met": wall <= 120,
            "load_average_1min_before": round(load, 2), "load_average_1min_after": round(os.getloadavg()[0], 2)}


def scale_goal(path: Path | None = None) -> dict | None:
    """The scale benchmark's growth of wall time with segments from its last run: the log-log slope over
    all sizes and the exponent between the two largest (the verdict: a fixed start-up cost flattens the
    overall slope)."""
    path = path or ROOT / "docs" / "scale.json"
    if not path.is_file():
        return None
    saved = json.loads(path.read_text())
    fit = saved.get("fit", {}).get("wall_s")
    if not fit:
        return None
    ran = [r for r in saved["results"] if r.get("rc") == 0]
    return {"loglog_slope": round(fit["loglog_slope"], 2), "last_step_exponent": round(fit["last_step_exponent"], 2),
            "sizes": [r["size"] for r in ran], "largest_segments": max(r["segments"] for r in ran),
            "largest_wall_min": round(max(r["wall_s"] for r in ran) / 60, 1),
            "largest_peak_rss_gib": round(max(r["peak_rss_mb"] for r in ran) / 1024, 2)}


def _goal(name: str, value: str, goal: str | None, met: bool | None) -> str:
    verdict = "(no goal)" if goal is None else "not measured" if met is None else "met" if met else "MISSED"
    goal = goal or "none"
    return f"  {name:<50} {value:<28} goal {goal:<22} {verdict}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rows", type=int, default=100_000)
    ap.add_argument("--takes", type=int, default=3000)
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--train-only", action="store_true", help="only the training comparison")
    ap.add_argument("--skip-planner", action="store_true")
    ap.add_argument("--skip-demo", action="store_true", help="do not time latmos run on the embedded default")
    a = ap.parse_args()
    goals: list[str] = []
    if not a.train_only:
        aug = bench_augment(a.takes)
        print("negative synthesis:", json.dumps(aug), flush=True)
        goals.append(_goal("negative synthesis (vs plain loop)", f"{aug['vectorised_s']} s, {aug['speedup']}x",
                           None, None))
        load = bench_load(a.rows)
        print("segment table load:", json.dumps(load), flush=True)
        for fmt in ("parquet", "arrow"):
            r = load[fmt]
            goals.append(_goal(f"table read {fmt}, no side file (vs np.fromfile)", f"{r['vs_raw_speed']}x raw speed",
                               ">= 0.5x", r["vs_raw_speed"] >= 0.5))
            goals.append(_goal(f"table read {fmt}, peak memory / embeddings", f"{r['peak_rss_over_data']}x",
                               "<= 1.3x", r["peak_rss_over_data"] <= 1.3))
    if not a.skip_train:
        train, shared = bench_train()
        print("training throughput:", json.dumps(train), flush=True)
        print("training with a competitor process:", json.dumps(shared), flush=True)
        goals.append(_goal("training vs bare padded loop", f"{train['ratio']}x (load {train['load_average_1min']})",
                           ">= 3x", train["met"]))
        goals.append(_goal("training slowdown, CPU-bound competitor", f"{shared['slowdown']}x slower", "<= 2x",
                           shared["met"]))
    if not a.train_only and not a.skip_demo:
        demo = bench_demo()
        print("make demo (latmos run, embedded default):", json.dumps(demo), flush=True)
        goals.append(_goal("make demo after install", f"{demo['wall_s']:.0f} s (load {demo['load_average_1min_before']})",
                           "<= 120 s", demo["met"]))
    if not a.train_only and not a.skip_planner:
        out = subprocess.run([sys.executable, str(Path(__file__).with_name("planning_latent_reuse.py")), "--repeats",
                              "50"], check=True, capture_output=True, text=True).stdout
        print(out, end="", flush=True)
        for m in re.finditer(r"random-init (\w+)/attention H=256 L=4 depth (\d+):.*speed-up\s+([\d.]+)x "
                             r"\(goal >= (\d+)x: (\w+)\)", out):
            goals.append(_goal(f"planner step vs re-run, {m[1]}, depth {m[2]}", f"{m[3]}x", f">= {m[4]}x",
                               m[5] == "met"))
    if not a.train_only:
        sc = scale_goal()
        goals.append(_goal("main job growth vs segments (docs/scale.md)",
                           f"exponent {sc['last_step_exponent']} ({sc['sizes'][-2]}->{sc['sizes'][-1]}; all "
                           f"{sc['loglog_slope']})" if sc else "no docs/scale.json",
                           "<= 1 (linear)", None if sc is None else sc["last_step_exponent"] <= 1.0))
    print(f"goals of issue 26 ({os.cpu_count()} cores, load average now {os.getloadavg()[0]:.2f}):")
    print("\n".join(goals))


if __name__ == "__main__":
    main()
