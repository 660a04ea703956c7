"""Issue 22's goals on the embedded default (the procedure world): the main job (``latmos run``, demo
config) once per world seed, numbers from the test split.

Protocol (fixed before any number was looked at): tuning world seeds 100, 101, 102; held-out world
seeds per protocol in ``HELD_OUT`` (v1, v2: 0, 1, 2; v3: 300, 301, 302). Settings are chosen with
``--tuning`` runs only; the held-out seeds run once per frozen protocol (a named config) and this
script writes ``procedure.json`` (v1) or ``procedure_<protocol>.json`` and the protocol's section of
``README.md`` next to it.

    python results/job/procedure_goals.py                       # v1: demo config, held-out seeds 0 1 2
    python results/job/procedure_goals.py --config procedure-v2 --protocol v2
    python results/job/procedure_goals.py --tuning --seeds 100 --set train.max_epochs=10 --split val
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.core.io import atomic_write_json, atomic_write_text
from pipeline.job.run import load_config, run_pipeline

HERE = Path(__file__).resolve().parent
TUNING = (100, 101, 102)
# held-out world seeds per protocol, fixed before its run; once a protocol's held-out run has been
# looked at, its seeds count as tuning data for every later protocol
HELD_OUT = {"v1": (0, 1, 2), "v2": (0, 1, 2), "v3": (300, 301, 302)}
SHORTCUTS = ("style_break", "scenario_rule", "position")
CONTEXT_BASELINES = ("position", "prev_mean", "viterbi")
FIELDS = ("step_accuracy", "auroc", "matched_auroc", "detected", "detection_delay")


def _mean_std(values: list[float]) -> list[float]:
    a = np.asarray(values, dtype=float)
    return [round(float(np.nanmean(a)), 4), round(float(np.nanstd(a)), 4)]


def summarise(per_seed: dict[int, dict], split: str = "test") -> dict:
    """Means (± std over seeds) of the family x method table, the key-step methods and the goals."""
    fam = {s: m["acceptance_by_family"][split] for s, m in per_seed.items()}
    first = next(iter(fam.values()))
    table = {f: {meth: {k: _mean_std([fam[s][meth][f].get(k, np.nan) for s in fam]) for k in FIELDS}
                 for meth in first} for f in next(iter(first.values()))}
    ks = {meth: _mean_std([per_seed[s]["keystep"][split]["methods"][meth]["top1"] for s in per_seed])
          for meth in next(iter(per_seed.values()))["keystep"][split]["methods"]}
    noise = {f: {k: _mean_std([m["negatives"][split]["families"][f]["noise"].get(k, np.nan) for m in per_seed.values()])
                 for k in ("valid_negatives", "step_label_noise")}
             for f in next(iter(per_seed.values()))["negatives"][split]["families"]}
    secs = [m.get("timings_seconds", {}).get("total", float("nan")) for m in per_seed.values()]

    def a(f, meth, k="auroc"):
        return table[f][meth][k][0]

    best_shortcut = max(SHORTCUTS, key=lambda b: a("order", b))
    best_context = max(CONTEXT_BASELINES, key=lambda b: ks[b][0])
    best_matched = max(SHORTCUTS, key=lambda b: np.nan_to_num(a("order", b, "matched_auroc")))
    goals = {
        "order_auroc>=0.95": [a("order", "latmos"), a("order", "latmos") >= 0.95],
        "order_step_accuracy>=0.90": [a("order", "latmos", "step_accuracy"),
                                      a("order", "latmos", "step_accuracy") >= 0.90],
        "order_best_shortcut_auroc<=0.75": [best_shortcut, a("order", best_shortcut), a("order", best_shortcut) <= 0.75],
        "order_matched_auroc>=0.95": [a("order", "latmos", "matched_auroc"),
                                      a("order", "latmos", "matched_auroc") >= 0.95],
        "order_best_shortcut_matched_auroc<=0.75": [best_matched, a("order", best_matched, "matched_auroc"),
                                                    a("order", best_matched, "matched_auroc") <= 0.75],
        "skip_auroc>=0.90": [a("skip", "latmos"), a("skip", "latmos") >= 0.90],
        "skip_matched_auroc>=0.90": [a("skip", "latmos", "matched_auroc"), a("skip", "latmos", "matched_auroc") >= 0.90],
        "repeat_matched_auroc>=0.90": [a("repeat", "latmos", "matched_auroc"),
                                       a("repeat", "latmos", "matched_auroc") >= 0.90],
        "repeat_auroc>=0.90": [a("repeat", "latmos"), a("repeat", "latmos") >= 0.90],
        "uniform_step_accuracy>=0.95": [a("uniform", "latmos", "step_accuracy"),
                                        a("uniform", "latmos", "step_accuracy") >= 0.95],
        "keystep_latmos>=best_context+0.05": [ks["latmos"][0], best_context, ks[best_context][0],
                                              ks["latmos"][0] >= ks[best_context][0] + 0.05],
        "keystep_single<=0.75": [ks["single"][0], ks["single"][0] <= 0.75],
        "keystep_latmos>=single": [ks["latmos"][0], ks["single"][0], ks["latmos"][0] >= ks["single"][0]],
        "main_job_seconds<=300": [max(secs), max(secs) <= 300],
    }
    return {"split": split, "seeds": list(per_seed), "acceptance": table, "keystep_top1": ks, "label_noise": noise,
            "seconds": secs, "goals": goals}


def _write_section(readme: Path, protocol: str, text: str) -> None:
    """Replace (or append) the protocol's section of the README, between its two marker lines."""
    begin, end = f"<!-- protocol {protocol} -->", f"<!-- end protocol {protocol} -->"
    old = readme.read_text() if readme.exists() else ""
    block = f"{begin}\n{text}{end}\n"
    if begin in old and end in old:
        new = old[:old.index(begin)] + block + old[old.index(end) + len(end) + 1:]
    else:
        new = old.rstrip("\n") + "\n\n" + block
    atomic_write_text(readme, new)


def _md(summary: dict, title: str, level: int = 1) -> str:
    lines = [f"{'#' * level} {title}", "", f"World seeds {summary['seeds']}, {summary['split']} split, mean ± std over seeds. "
             "Machine: 2 shared CPU cores under load (other jobs running), torch threads = 1.", "",
             "| family | method | step acc. | AUROC | matched AUROC | detected | delay |", "|---|---|---|---|---|---|---|"]
    for f, per in summary["acceptance"].items():
        for meth, m in per.items():
            lines.append(f"| {f} | {meth} | " + " | ".join(f"{m[k][0]:.3f} ± {m[k][1]:.3f}" for k in FIELDS) + " |")
    lines += ["", "Key-step top-1 (training-split label space):", "", "| method | top-1 |", "|---|---|"]
    lines += [f"| {k} | {v[0]:.3f} ± {v[1]:.3f} |" for k, v in summary["keystep_top1"].items()]
    lines += ["", "Synthesis rule vs ground truth (fraction of the rule's negatives that are valid executions; "
              "fraction of their steps labelled wrongly):", "", "| family | valid negatives | step label noise |",
              "|---|---|---|"]
    lines += [f"| {f} | {v['valid_negatives'][0]:.3f} | {v['step_label_noise'][0]:.3f} |" for f, v in summary["label_noise"].items()]
    lines += ["", "Goals (value(s), met):", ""]
    lines += [f"- `{k}`: {v[:-1]} → {'met' if v[-1] else 'MISSED'}" for k, v in summary["goals"].items()]
    lines += ["", f"Main job seconds per seed: {summary['seconds']}", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=None)
    ap.add_argument("--tuning", action="store_true", help="tuning seeds: results go to --out only")
    ap.add_argument("--out", default="runs/procedure_goals")
    ap.add_argument("--set", dest="sets", action="append", default=[], help="config override key=value")
    ap.add_argument("--collect", action="store_true", help="only summarise OUT/seed*/metrics.json of --seeds "
                                                          "(seeds run as separate processes)")
    ap.add_argument("--no-summary", action="store_true", help="run the seeds, summarise later with --collect")
    ap.add_argument("--config", default="demo", help="packaged config name or YAML path (the frozen protocol)")
    ap.add_argument("--protocol", default="v1", help="protocol name: v1 writes procedure.json and README.md as "
                                                       "before, another name its own JSON and README section")
    ap.add_argument("--split", default="test", choices=("val", "test"), help="split summarised")
    args = ap.parse_args(argv)
    if args.protocol not in HELD_OUT:
        sys.exit(f"error: --protocol: {args.protocol!r} has no held-out seeds (HELD_OUT: {', '.join(HELD_OUT)})")
    held_out = HELD_OUT[args.protocol]
    seeds = tuple(args.seeds or (TUNING if args.tuning else held_out))
    if not args.tuning and set(seeds) - set(held_out):
        sys.exit(f"error: --seeds: protocol {args.protocol}'s held-out seeds are {held_out}; others are --tuning runs")
    if args.tuning and set(seeds) & set(held_out):
        sys.exit("error: --seeds: held-out seeds never run with --tuning")
    torch.set_num_threads(1)
    out = Path(args.out)
    per_seed = {}
    for s in seeds:
        if args.collect:
            per_seed[s] = json.loads((out / f"seed{s}" / "metrics.json").read_text())
            continue
        cfg = load_config(args.config, [f"data.synth_seed={s}", f"seed={s}", *args.sets])
        t0 = time.perf_counter()
        per_seed[s] = run_pipeline(cfg, out / f"seed{s}", progress=False)
        print(f"seed {s}: {time.perf_counter() - t0:.0f} s", flush=True)
    if args.no_summary:
        return 0
    summary = summarise(per_seed, args.split)
    summary.update(overrides=args.sets, config=args.config, protocol=args.protocol)
    suffix = "" if args.protocol == "v1" else f"_{args.protocol}"
    if args.tuning:
        atomic_write_json(out / "tuning_summary.json", summary)
        atomic_write_json(HERE / f"tuning_seeds_{'_'.join(map(str, seeds))}{suffix}.json", summary)
        print(_md(summary, "Tuning run"))
    elif args.protocol != "v1":
        atomic_write_json(HERE / f"procedure{suffix}.json", summary)
        _write_section(HERE / "README.md", args.protocol,
                       _md(summary, f"Protocol {args.protocol} (`{args.config}`): held-out world seeds", level=2) +
                       f"\nRegenerate: `PYTHONPATH=$PWD python results/job/procedure_goals.py --config {args.config} "
                       f"--protocol {args.protocol}`.\n")
        print(json.dumps(summary["goals"], indent=1))
    else:
        atomic_write_json(HERE / "procedure.json", summary)
        atomic_write_text(HERE / "README.md", _md(summary, "Main job on the procedure world: held-out world seeds") +
                          "\nRegenerate: `PYTHONPATH=$PWD python results/job/procedure_goals.py` (tuning seeds "
                          "100-102 with `--tuning`; see docs/procedure.md for what was tuned).\n")
        print(json.dumps(summary["goals"], indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
