"""The planner's committed results: tuning, the frozen held-out protocol, the tables and Fig. 4 / Fig. 5.

    python results/planning/eval_all.py tune --size 8x8       # settings chosen on the tuning layouts
    python results/planning/eval_all.py heldout --size 8x8    # the frozen protocol, run once
    python results/planning/eval_all.py scaling --size 8x8    # 36 / 72 / 150 training layouts
    python results/planning/eval_all.py tables                # Markdown tables from the JSON files

Layouts (:func:`pipeline.planning.layouts.protocol_seeds`, fixed before any result): training = the
first 36 distinct layouts from seed 0, tuning = the other distinct layouts of seeds 5000-5049,
held-out = the first 200 distinct layouts from seed 10000 that are neither. ``tune`` trains the
candidate models (cached under ``--runs``) and evaluates every heuristic in every regime over a small
grid of λ (greedy) and w (weighted A*) on the tuning layouts; it picks, per heuristic and regime, the
setting with the fewest expansions per optimal step among those whose plans are at most 1.05 ×
optimal on average (else the shortest plans), and per model family the number of starts the same
way. ``heldout`` runs the chosen settings once on the held-out layouts. One torch thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from pipeline.core.io import atomic_write_json, atomic_write_text, read_json
from pipeline.planning.astar import ModelEvaluator, ZeroHeuristic, astar, make_heuristic
from pipeline.planning.env import load_layout
from pipeline.planning.evaluate import evaluate, load_planner_model, obs_fn_for
from pipeline.planning.layouts import layout_keys, protocol_seeds
from pipeline.planning.plots import plot_latent_tree, plot_search_efficiency
from pipeline.planning.train import PlannerTrainConfig, train_planner

HERE = Path(__file__).resolve().parent
ENVS = {"8x8": "MiniGrid-DoorKey-8x8-v0", "16x16": "MiniGrid-DoorKey-16x16-v0"}
BASELINES = ("staged", "manhattan", "l2", "dijkstra")
LATMOS = ("latmos", "latmos-log")
VARIANT = {"vector": "x", "image": "v"}
# the regime grid searched on the tuning layouts: (regime, parameter)
GRID = [("astar", None)] + [("wastar", w) for w in (1.5, 2.0, 3.0, 5.0)] + [("greedy", lam) for lam in (1.0, 1.01, 1.1)]
# a smaller grid for the model heuristics (each node costs a model step)
LATMOS_GRID = [("astar", None), ("wastar", 2.0), ("wastar", 5.0), ("greedy", 1.0), ("greedy", 1.01)]
# candidate numbers of starts per training layout, per (size, observation)
STARTS = {("8x8", "vector"): (15, 40, 80), ("8x8", "image"): (15, 40), ("16x16", "vector"): (15, 40),
          ("16x16", "image"): (15, 40)}
EPOCHS = {"vector": 14, "image": 14}
MAX_EXPANSIONS = 5000
PLAN_LIMIT = 1.05  # plans at most this × optimal on average to qualify


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def model_cfg(size: str, obs: str, starts: int, negatives: str, layouts: int) -> PlannerTrainConfig:
    return PlannerTrainConfig(env_id=ENVS[size], obs_type=obs, train_seeds=list(range(1000)), train_layouts=layouts,
                              negatives=negatives, num_starts=starts, epochs=EPOCHS[obs])


def trained(runs: Path, size: str, obs: str, starts: int, negatives: str = "positive", layouts: int = 36):
    """The model of these settings, trained once and cached in ``runs``; returns (name, model)."""
    name = f"{size}-{obs}-{negatives}-L{layouts}-s{starts}"
    d = runs / name
    cfg = model_cfg(size, obs, starts, negatives, layouts)
    if (d / "config.json").is_file():
        m = load_planner_model(d)
        if m.config.meta.get("train_config", {}).get("num_starts") == starts:
            return name, m
    log(f"train {name}")
    res = train_planner(cfg, d, threads=1)
    t = res.model.config.meta["training"]
    log(f"trained {name}: {res.num_sequences} sequences, {t['train_seconds']} s wall, {t['train_cpu_seconds']} s CPU, "
        f"final loss {t['final']['loss']:.4f}")
    return name, res.model


def run(env_id: str, seeds: list[int], heuristic: str, model, regime: str, param, seen: bool = False) -> dict:
    """One evaluation; ``seen``: on training layouts (allowed only to measure generalisation)."""
    kw = {"weight": param} if regime == "wastar" else ({"lam": param} if regime == "greedy" else {})
    rep, _ = evaluate(env_id, seeds, heuristic, model=model, obs_type=None if model is not None else "image",
                      regime=regime, max_expansions=MAX_EXPANSIONS, allow_layout_overlap=seen, **kw)
    return rep.to_dict()


def score(s: dict) -> tuple:
    """Smaller is better: plans within PLAN_LIMIT first, then expansions per optimal step."""
    ratio = s["mean_length_over_optimal"] if s["mean_length_over_optimal"] is not None else float("inf")
    ok = s["success_rate"] == 1.0 and ratio <= PLAN_LIMIT
    return (0, s["expansions_per_optimal_step"], ratio) if ok else (1, ratio, s["expansions_per_optimal_step"] or 0)


def sweep(env_id: str, seeds: list[int], heuristic: str, model) -> dict[str, dict]:
    """Summaries of ``heuristic`` over GRID (LATMOS_GRID with a model) on ``seeds``, keyed ``regime`` or
    ``regime:param``."""
    out = {}
    for regime, param in (GRID if model is None else LATMOS_GRID):
        key = regime if param is None else f"{regime}:{param:g}"
        out[key] = run(env_id, seeds, heuristic, model, regime, param)["summary"]
    return out


def best_per_regime(table: dict[str, dict]) -> dict[str, str]:
    """For each regime the grid key of the best setting (:func:`score`)."""
    best: dict[str, str] = {}
    for key, s in table.items():
        regime = key.split(":")[0]
        if regime not in best or score(s) < score(table[best[regime]]):
            best[regime] = key
    return best


def cmd_tune(args) -> None:
    env_id = ENVS[args.size]
    p = protocol_seeds(env_id)
    tune = p["tune"]
    log(f"{args.size}: {len(p['train'])} training, {len(tune)} tuning, {len(p['heldout'])} held-out layouts")
    result: dict = {"env_id": env_id, "seeds": p, "baselines": {}, "models": {}, "chosen": {}}
    target = args.out / f"tune_{args.size}_{'_'.join(args.obs or ['baselines'])}.json"

    def save() -> None:  # after every step: a run stopped for time keeps what it measured
        atomic_write_json(target, result)

    for h in args.baselines:
        result["baselines"][h] = sweep(env_id, tune, h, None)
        result["chosen"].setdefault("baselines", {})[h] = best_per_regime(result["baselines"][h])
        log(f"tuned {h}: {result['chosen']['baselines'][h]}")
        save()
    for obs in args.obs:
        cands = result["models"].setdefault(obs, {})
        for starts in args.starts or STARTS[(args.size, obs)]:
            name, model = trained(args.runs, args.size, obs, starts)
            cands[name] = {h: sweep(env_id, tune, h, model) for h in LATMOS}
            cands[name]["training"] = model.config.meta["training"]
            log(f"tuned {name}: " + ", ".join(
                f"{h} {k} E/K* {cands[name][h][k]['expansions_per_optimal_step']:.3f} "
                f"K''/K* {cands[name][h][k]['mean_length_over_optimal']:.3f}"
                for h in LATMOS for k in best_per_regime(cands[name][h]).values()))
            best = min(cands, key=lambda n: min(score(cands[n][h][k]) for h in LATMOS for k in cands[n][h]))
            result["chosen"][obs] = {"model": best, "starts": model_cfg_starts(best),
                                     "regimes": {h: best_per_regime(cands[best][h]) for h in LATMOS}}
            log(f"chosen {obs} so far: {result['chosen'][obs]}")
            save()


def _merged(out: Path, pattern: str, keys: tuple[str, ...]) -> dict:
    """The result files ``out/pattern`` (one per run) merged: each of ``keys`` is a dict updated file
    by file; ``seeds`` and ``env_id`` come from the last file."""
    merged: dict = {k: {} for k in keys}
    for f in sorted(out.glob(pattern)):
        d = read_json(f)
        merged["seeds"], merged["env_id"] = d["seeds"], d["env_id"]
        for k in keys:
            merged[k].update(d[k])
    return merged


def read_tuning(out: Path, size: str) -> dict:
    """The tuning results of ``size`` merged over their files (one per tuning run)."""
    return _merged(out, f"tune_{size}_*.json", ("chosen", "baselines", "models"))


def model_cfg_starts(name: str) -> int:
    return int(name.rsplit("-s", 1)[1])


def _settings(key: str) -> tuple[str, float | None]:
    regime, _, param = key.partition(":")
    return regime, float(param) if param else None


def cmd_heldout(args) -> None:
    env_id = ENVS[args.size]
    tuned = read_tuning(args.out, args.size)
    heldout = tuned["seeds"]["heldout"]
    rows: dict[str, dict] = {}
    seen: dict[str, dict] = {}
    reports: dict[str, dict] = {}

    def save() -> None:
        per_seed = {k: [{f: r[f] for f in ("seed", "search_efficiency", "expansions_per_optimal_step")}
                        for r in rep["per_seed"]] for k, rep in reports.items()}
        atomic_write_json(args.out / f"heldout_{args.size}_{'_'.join(args.obs or ['baselines'])}.json",
                          {"env_id": env_id, "seeds": heldout, "summary": rows, "training_layouts": seen,
                           "per_seed": per_seed})

    for h, chosen in tuned["chosen"].get("baselines", {}).items():
        if h not in args.baselines:
            continue
        for key in chosen.values():
            label = f"{h} | {key}"
            rep = run(env_id, heldout, h, None, *_settings(key))
            rows[label], reports[label] = rep["summary"], rep
            log(f"held-out {label}: {_short(rep['summary'])}")
        save()
    models = {}
    for obs in args.obs:
        # a size without its own model tuning takes the settings chosen on the tuning layouts of another
        chosen = tuned["chosen"].get(obs) or read_tuning(args.out, args.settings_from)["chosen"][obs]
        starts = args.starts[0] if args.starts else model_cfg_starts(chosen["model"])
        for negatives in args.negatives:
            name, model = trained(args.runs, args.size, obs, starts, negatives)
            models[name] = model
            for h in LATMOS:
                # the oracle-labelled variant in the paper's regime only (compute)
                regimes = {r: k for r, k in chosen["regimes"][h].items()
                           if r in args.latmos_regimes and (negatives == "positive" or r == "greedy")}
                for key in regimes.values():
                    label = f"LATMOS-{VARIANT[obs]} {negatives} {h} | {key}"
                    rep = run(env_id, heldout, h, model, *_settings(key))
                    rep["training"] = model.config.meta["training"]
                    rows[label], reports[label] = rep["summary"], rep
                    log(f"held-out {label}: {_short(rep['summary'])}")
                    save()
            # the same model on its own training layouts (greedy, latmos): seen vs unseen layouts
            key = chosen["regimes"]["latmos"]["greedy"]
            rep = run(env_id, tuned["seeds"]["train"], "latmos", model, *_settings(key), seen=True)
            seen[f"LATMOS-{VARIANT[obs]} {negatives} latmos | {key}"] = rep["summary"]
            log(f"training layouts LATMOS-{VARIANT[obs]} {negatives}: {_short(rep['summary'])}")
            save()
    save()
    if "vector" in models_obs(models) and args.size == "8x8":
        name, model = next((n, m) for n, m in models.items() if m.config.meta["obs_type"] == "vector")
        la = load_layout(env_id, heldout[0])
        obs_fn = obs_fn_for(la, model.config.meta["obs_type"], model)
        r1 = astar(la, make_heuristic("latmos", la, obs_fn, model), keep_tree=True)
        r2 = astar(la, ZeroHeuristic(), track=ModelEvaluator(model, obs_fn), keep_tree=True)
        plot_latent_tree({f"LATMOS ({name})": r1, "Dijkstra": r2}, la, args.out / "fig5_latent_tree_8x8.png")


def models_obs(models: dict) -> set[str]:
    return {m.config.meta["obs_type"] for m in models.values()}


def read_heldout(out: Path, size: str) -> dict:
    """The held-out results of ``size`` merged over their files (one per run)."""
    return _merged(out, f"heldout_{size}_*.json", ("summary", "training_layouts", "per_seed"))


def cmd_scaling(args) -> None:
    """36 / 72 / 150 training layouts (LATMOS-x, positive-only, the settings chosen at 36) on the held-out
    layouts that are not training layouts of the larger set."""
    env_id = ENVS[args.size]
    tuned = read_tuning(args.out, args.size)
    chosen = tuned["chosen"]["vector"]
    starts = model_cfg_starts(chosen["model"])
    rows = {}
    for n in args.layouts:
        name, model = trained(args.runs, args.size, "vector", starts, "positive", n)
        train_keys = set(model.config.meta["train_layout_keys"])
        keys = layout_keys(env_id, tuned["seeds"]["heldout"])
        seeds = [s for s, k in keys.items() if k not in train_keys]
        for h in LATMOS:
            key = chosen["regimes"][h]["greedy"]
            rep = run(env_id, seeds, h, model, *_settings(key))
            rows[f"{n} | {h} | {key}"] = {**rep["summary"], "training": model.config.meta["training"]}
            log(f"scaling {n} {h}: {len(seeds)} layouts, {_short(rep['summary'])}")
            atomic_write_json(args.out / f"scaling_{args.size}_s{starts}.json", {"env_id": env_id, "summary": rows})


def _short(s: dict) -> str:
    return (f"success {s['success_rate']:.3f} E {s['mean_expansions']:.1f} K''/K* {s['mean_length_over_optimal']:.3f} "
            f"E/K'' {s['search_efficiency']:.3f} E/K* {s['expansions_per_optimal_step']:.3f} "
            f"optimal {s['optimal_plan_rate']:.3f}")


def _fmt(v, f=".3f") -> str:
    return "–" if v is None else format(v, f)


def cmd_tables(args) -> None:
    out = []
    for size in ENVS:
        d = read_heldout(args.out, size)
        if not d["summary"]:
            continue
        for regime in ("astar", "wastar", "greedy"):  # Fig. 4 compares within a regime
            sel = {k.replace(" | ", "\n"): {"per_seed": v} for k, v in d["per_seed"].items()
                   if k.split(" | ")[1].split(":")[0] == regime}
            if sel:
                plot_search_efficiency(sel, args.out / f"fig4_search_efficiency_{size}_{regime}.png",
                                       title=f"{d['env_id']}, {len(d['seeds'])} held-out layouts, {regime}",
                                       key="expansions_per_optimal_step")
        out.append(f"### {size}: {len(d['seeds'])} held-out layouts\n")
        out.append("| heuristic | regime | success | E | K''/K* | plans optimal | E/K'' | E/K* |")
        out.append("|---|---|---|---|---|---|---|---|")
        for label, s in sorted(d["summary"].items(), key=lambda kv: (kv[0].split(" | ")[1].split(":")[0],
                                                                      kv[1]["expansions_per_optimal_step"] or 0)):
            name, key = label.split(" | ")
            out.append(f"| {name} | {key} | {s['success_rate']:.3f} | {s['mean_expansions']:.1f} | "
                       f"{_fmt(s['mean_length_over_optimal'])} | {_fmt(s['optimal_plan_rate'])} | "
                       f"{_fmt(s['search_efficiency'])} | {_fmt(s['expansions_per_optimal_step'])} |")
        out.append("")
        if d["training_layouts"]:
            out.append(f"### {size}: the same models on their own training layouts (greedy, `latmos`)\n")
            out.append("| model | regime | layouts | K''/K* | plans optimal | E/K* |")
            out.append("|---|---|---|---|---|---|")
            for label, s in d["training_layouts"].items():
                name, key = label.split(" | ")
                out.append(f"| {name} | {key} | {s['num_layouts']} | {_fmt(s['mean_length_over_optimal'])} | "
                           f"{_fmt(s['optimal_plan_rate'])} | {_fmt(s['expansions_per_optimal_step'])} |")
            out.append("")
        for f in sorted(args.out.glob(f"scaling_{size}_s*.json")):
            starts = f.stem.rsplit("_s", 1)[1]
            out.append(f"### {size}: training layouts (LATMOS-x, positive-only, greedy, {starts} starts)\n")
            out.append("| layouts | heuristic | held-out layouts | E/K* | K''/K* | plans optimal | train s (wall, under load) |")
            out.append("|---|---|---|---|---|---|---|")
            for label, s in read_json(f)["summary"].items():
                n, h, key = label.split(" | ")
                out.append(f"| {n} | {h} ({key}) | {s['num_layouts']} | {_fmt(s['expansions_per_optimal_step'])} | "
                           f"{_fmt(s['mean_length_over_optimal'])} | {_fmt(s['optimal_plan_rate'])} | "
                           f"{s['training']['train_seconds']:.0f} |")
            out.append("")
    text = "\n".join(out)
    atomic_write_text(args.out / "tables.md", text + "\n")
    print(text)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("stage", choices=["tune", "heldout", "scaling", "tables"])
    ap.add_argument("--size", choices=list(ENVS), default="8x8")
    ap.add_argument("--obs", nargs="*", default=["vector", "image"], choices=["vector", "image"])
    ap.add_argument("--layouts", nargs="+", type=int, default=[36, 72, 150])
    ap.add_argument("--baselines", nargs="*", default=list(BASELINES), help="tune/heldout: baseline heuristics")
    ap.add_argument("--latmos-regimes", nargs="+", default=["astar", "wastar", "greedy"],
                    help="heldout: regimes of the LATMOS rows (the oracle variant: greedy only)")
    ap.add_argument("--settings-from", choices=list(ENVS), default="8x8",
                    help="heldout: model settings from this size's tuning when the size has none")
    ap.add_argument("--negatives", nargs="+", default=["positive", "oracle"], choices=["positive", "oracle"])
    ap.add_argument("--starts", nargs="+", type=int, default=None, help="tune: candidate starts (default STARTS); heldout: the starts (default: the tuned)")
    ap.add_argument("--runs", type=Path, default=Path("runs/planning"), help="trained models (cache)")
    ap.add_argument("--out", type=Path, default=HERE)
    args = ap.parse_args()
    torch.set_num_threads(1)
    {"tune": cmd_tune, "heldout": cmd_heldout, "scaling": cmd_scaling, "tables": cmd_tables}[args.stage](args)


if __name__ == "__main__":
    main()
