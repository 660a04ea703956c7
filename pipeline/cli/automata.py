"""``latmos automata``: the automata benchmark from the command line (a thin layer over benchmark.py).

Examples::

    latmos automata --preset paper --seeds 3 --out runs/automata      # Tables I, II + results.json + plot
    latmos automata --preset quick --out /tmp/q                         # CI-sized
    latmos automata --task ltl0 --variant noisy-0.1 --backbone attention --hidden-factor 12 --seed 0 --json
    latmos automata --task-file my_dfa.json --protocol positive --json
    latmos automata --formula "F(a & X F b)" --save-task b_after_a.json  # LTLf -> DFA (needs mona)
    latmos automata --list-tasks
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "automata", help="automata benchmark: LATMOS vs ALERGIA / spectral / RPNI (paper Tables I, II)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = p.add_argument_group("whole benchmark")
    g.add_argument("--preset", choices=["paper", "quick"], help="run a preset grid and write tables into --out")
    g.add_argument("--seeds", type=int, help="number of seeds (0..n-1) for --preset (default 1)")
    g.add_argument("--out", type=Path, help="output directory (--preset: required; a cell: model + extracted DFA)")
    g.add_argument("--only", action="append",
                   help="--preset: run only cells whose id contains this text (comma = and; repeat = or), "
                        "e.g. protocol=positive or backbone=attention,hidden_factor=12; the tables still "
                        "cover the whole preset, from the cells already in --out")
    g.add_argument("--cached-only", action="store_true",
                   help="--preset: compute nothing, build the tables from the cells already in --out")
    g.add_argument("--force", action="store_true", help="--preset: recompute cached cells")
    c = p.add_argument_group("one cell")
    src = c.add_mutually_exclusive_group()
    src.add_argument("--task", help="shipped task (ltl0, ltl1, ltl2) or random-<states>-<atoms>-s<seed>")
    src.add_argument("--task-file", type=Path, help="a DFA JSON file in the task format")
    src.add_argument("--formula", help="an LTLf formula (Spot syntax) translated with ltlf2dfa + mona")
    c.add_argument("--variant", default="base", help="base, noisy-<variance> (e.g. noisy-0.1) or novel")
    c.add_argument("--protocol", default="paper", choices=["paper", "positive"])
    c.add_argument("--backbone", default="attention", choices=["attention", "gru", "ssm"])
    c.add_argument("--model", default="latmos", choices=["latmos", "baselines"],
                   help="latmos (default) or the baselines ALERGIA / Sp-Learn / RPNI on the same data")
    c.add_argument("--objective", default="accept", choices=["accept", "next"],
                   help="--protocol positive: 'accept' (LATMOS: acceptance head on positives + synthesized negatives) "
                        "or 'next' (next-valuation head on the positives alone)")
    c.add_argument("--hidden-factor", type=float, default=12.0, help="hidden size / number of DFA states")
    c.add_argument("--rank-factor", type=float, action="append", help="Sp-Learn rank factor(s) (default 1)")
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--n-train", type=int, help="training walks (default 1000); --protocol positive: accepted walks, "
                                               "and the result's n_train also counts the synthesized negatives")
    c.add_argument("--n-test", type=int, help="test sequences (default 1000)")
    c.add_argument("--max-len", type=int, help="longest walk (default 12)")
    c.add_argument("--train-max-len", type=int,
                   help="longest training walk, if not --max-len (test sequences stay <= --max-len; "
                        "default: --max-len; with --protocol positive 3 x --max-len, 6 x with --objective next)")
    c.add_argument("--novel-frac", type=float,
                   help="--variant novel: share of the reachable (state, valuation) transitions held out of training (default 0.25)")
    c.add_argument("--epochs", type=int, help="maximum training epochs")
    c.add_argument("--max-seconds", type=float, help="training wall-clock cap")
    c.add_argument("--support-weight", type=float,
                   help="--objective next: weight of the support term in its training loss (default 10; 0 = plain "
                        "cross-entropy)")
    c.add_argument("--support-power", type=float,
                   help="--objective next: the support term's confidence is raised to this power (>= 1; default 4)")
    c.add_argument("--extract", action="store_true", help="extract a DFA from the trained model (DOT/JSON into --out)")
    c.add_argument("--distil", action="store_true",
                   help="paper protocol: also extract the DFA with Boolean guards and train the network further on it "
                        "(guard distillation; the distilled model into --out if given)")
    c.add_argument("--json", action="store_true", help="print the result as one JSON object")
    o = p.add_argument_group("tasks")
    o.add_argument("--list-tasks", action="store_true", help="list the shipped tasks")
    o.add_argument("--save-task", type=Path, help="write the selected task (--formula, --task or --task-file) as JSON and stop")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=handle)


def _data_kw(args) -> dict:
    kw = {}
    for name, key in (("n_train", "n_train"), ("n_test", "n_test"), ("max_len", "max_len"), ("train_max_len", "train_max_len"),
                      ("novel_frac", "novel_frac")):
        v = getattr(args, name)
        if v is not None:
            kw[key] = v
    return kw


def _train_kw(args) -> dict:
    kw = {}
    if args.epochs is not None:
        kw["epochs"] = args.epochs
    if args.max_seconds is not None:
        kw["max_seconds"] = args.max_seconds
    if args.support_weight is not None:
        kw["support_weight"] = args.support_weight
    if args.support_power is not None:
        kw["support_power"] = args.support_power
    return kw


def handle(args) -> int:
    from pipeline.automata import benchmark
    from pipeline.automata.dfa import load_task, shipped_tasks
    from pipeline.core.errors import LatmosConfigError

    if args.list_tasks:
        for name in shipped_tasks():
            d = load_task(name)
            print(f"{name}\t{d.n_states} states\t{d.n_atoms} atoms\t{d.formula}")
        return 0
    if args.train_max_len is not None and args.preset:
        raise LatmosConfigError("--train-max-len applies to one cell; a preset sets its own walk lengths")
    if args.novel_frac is not None and (args.preset or args.variant != "novel"):
        raise LatmosConfigError("--novel-frac applies to one cell with --variant novel only")
    if args.seeds is not None and (not args.preset or args.seeds < 1):
        raise LatmosConfigError("--seeds N (N >= 1) applies to --preset only; one cell takes --seed N")
    for flag, value in (("--support-weight", args.support_weight), ("--support-power", args.support_power)):
        if value is not None and (args.preset or args.objective != "next" or args.model != "latmos"):
            raise LatmosConfigError(f"{flag} applies to one LATMOS cell with --objective next")
    if args.objective != "accept" and (args.preset or args.protocol != "positive"):
        raise LatmosConfigError("--objective applies to one cell with --protocol positive (with --model baselines: "
                                "the baselines on that learner's data)")
    if args.rank_factor is not None and (args.preset or args.model != "baselines"):
        raise LatmosConfigError("--rank-factor applies to one cell with --model baselines (Sp-Learn's rank)")
    if args.extract and args.preset:
        raise LatmosConfigError("--extract applies to one cell; a preset chooses its own extraction cells")
    if args.extract and args.model != "latmos":
        raise LatmosConfigError("--extract applies to one LATMOS cell, not to --model baselines")
    if args.extract and args.out is None:
        raise LatmosConfigError("--extract needs --out DIR (where the extracted DFA goes, as DOT and JSON)")
    if args.distil and (args.preset or args.model != "latmos" or args.protocol != "paper"):
        raise LatmosConfigError("--distil applies to one LATMOS cell on the paper protocol (a preset chooses its own "
                                "distillation cells)")
    if args.save_task is not None and (args.preset or (args.task is None and args.task_file is None
                                                       and args.formula is None)):
        raise LatmosConfigError("--save-task FILE needs --formula, --task or --task-file (and no --preset)")
    if args.save_task is not None and (args.extract or args.distil or args.model != "latmos"):
        raise LatmosConfigError("--save-task only writes the task; run the cell (--extract, --distil, --model baselines) "
                                "separately")
    if args.model == "baselines" and not args.preset and (args.epochs is not None or args.max_seconds is not None):
        raise LatmosConfigError("--epochs and --max-seconds apply to LATMOS training, not to --model baselines")
    if args.preset:
        if args.out is None:
            raise LatmosConfigError("--preset needs --out DIR")
        res = benchmark.run_benchmark(args.preset, 1 if args.seeds is None else args.seeds, args.out, force=args.force,
                                      progress=not args.no_progress, only=args.only, train=_train_kw(args) or None,
                                      cached_only=args.cached_only)
        for name in ("table1", "table2", "table_positive", "table_extraction"):
            print(res["tables"][name])
        print(f"wrote {args.out}/results.json, table*.md and accuracy_vs_hidden.png")
        return 0
    if args.formula:
        from pipeline.automata.ltlf import formula_to_dfa

        dfa = formula_to_dfa(args.formula, name=args.save_task.stem if args.save_task else "formula")
    else:
        if args.task is None and args.task_file is None:
            raise LatmosConfigError("give --preset, --task, --task-file or --formula (see latmos automata -h)")
        dfa = benchmark.resolve_task(args.task, args.task_file)
    if args.save_task:
        dfa.save_json(args.save_task)
        print(f"wrote {args.save_task} ({dfa.n_states} states, atoms {dfa.atoms})", file=sys.stderr)
        return 0
    if args.model == "baselines":
        rows = benchmark.run_baselines(dfa, args.variant, args.seed, args.protocol,
                                       tuple(args.rank_factor or [1.0]), data=_data_kw(args), objective=args.objective)
        if args.json:
            print(json.dumps(rows))
        else:
            for r in rows:
                extra = f" rank {r['rank']}" if "rank" in r else ""
                print(f"{r['model']}{extra} [{r['symbolize']}]: accuracy {r['accuracy']:.3f}  "
                      f"step {r['step_accuracy']:.3f}  ({r['train_seconds']:.2f} s)")
        return 0
    res = benchmark.run_cell(dfa, args.variant, args.backbone, args.hidden_factor, args.seed, args.protocol,
                             data=_data_kw(args), train=_train_kw(args), extract=args.extract,
                             out_dir=args.out, progress=not args.no_progress and not args.json,
                             objective=args.objective, distil=args.distil)
    if args.json:
        print(json.dumps(res, default=float))
    else:
        print(f"{res['task']} {res['variant']} {res['protocol']} {res['model']} hidden {res['hidden_dim']}: "
              f"accuracy {res['accuracy']:.3f}  step {res['step_accuracy']:.3f}  "
              f"train {res['train_seconds']:.1f} s  (n_train {res['n_train']}, n_test {res['n_test']})")
        if "extraction" in res:
            e = res["extraction"]
            print(f"extracted DFA: {e['n_states']} states (true {e['n_states_true']}), agreement {e['agreement']:.3f}"
                  + (f"; with Boolean guards {e['guards']['agreement']:.3f}" if "guards" in e else ""))
        if "distilled" in res:
            d = res["distilled"]
            print(f"guard-distilled network: accuracy {d['accuracy']:.3f}  step {d['step_accuracy']:.3f}  "
                  f"train {d['train_seconds']:.1f} s  ({d['n_walks']} walks on the guarded DFA)")
    return 0
