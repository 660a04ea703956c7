"""``latmos automata run|suite|cell|baselines|tasks``: the automata benchmark from the command line (a thin
layer over :mod:`pipeline.automata.benchmark`).

Examples::

    latmos automata run --config paper --seeds 0-2 --out runs/automata    # Tables I, II + results.json + plot
    latmos automata run --config quick --out /tmp/q                         # CI-sized
    latmos automata suite --protocol v1 --suite tuning --list              # a frozen protocol's suites
    latmos automata run --protocol v1 --suite tuning --out runs/tune       # choose settings on tuning only
    latmos automata run --protocol v1 --suite heldout --out runs/heldout   # once per protocol version
    latmos automata run --config paper --set train.epochs=5 --out /tmp/p5  # an override is part of every cell's spec
    latmos automata cell --task ltl0 --variant noisy-0.1 --backbone attention --hidden-factor 12 --seed 0 --json
    latmos automata cell --task-file my_dfa.json --protocol positive --objective next --json
    latmos automata baselines --task ltl0 --variant novel --json          # ALERGIA / Sp-Learn / RPNI, same data
    latmos automata tasks                                                   # list the shipped tasks
    latmos automata tasks --formula "F(a & X F b)" --save b_after_a.json   # LTLf -> DFA (needs mona)

``--config NAME|PATH`` is a preset (``pipeline/automata/presets/*.yaml``) or a YAML file of that
shape; ``--set KEY=VALUE`` overrides one of its values (``train.epochs=5``,
``settings.guard_max_depth=3``). For ``cell`` and ``baselines`` the config's ``data``, ``train`` and
``settings`` sections apply (flags override them). The flat form of earlier releases
(``latmos automata --preset paper --seeds 3``, ``--model baselines``, ``--list-tasks``) still works
for one release and prints one deprecation line.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from pipeline.cli.common import (
    add_config,
    add_epochs,
    add_json,
    add_out,
    add_progress,
    add_seed,
    add_seeds,
    progress_enabled,
)

__all__ = ["add_subparser", "legacy_argv"]

VERBS = ("run", "suite", "cell", "baselines", "tasks")


def _task_source(p: argparse.ArgumentParser, required: bool) -> None:
    src = p.add_mutually_exclusive_group(required=required)
    src.add_argument("--task", help="shipped task (ltl0, ltl1, ltl2) or random-<states>-<atoms>-s<seed>")
    src.add_argument("--task-file", type=Path, help="a DFA JSON file in the task format")
    src.add_argument("--formula", help="an LTLf formula (Spot syntax) translated with ltlf2dfa + mona")


def _cell_data(p: argparse.ArgumentParser) -> None:
    p.add_argument("--variant", default="base", help="base, noisy-<variance> (e.g. noisy-0.1), novel (held-out valuations of "
                   "edges that keep others) or novel-edge (the paper's split: one whole edge held out)")
    p.add_argument("--protocol", default="paper", choices=["paper", "positive"])
    p.add_argument("--objective", default="accept", choices=["accept", "next"],
                   help="--protocol positive: the learner 'accept' (acceptance head on positives + synthesized "
                        "negatives) or 'next' (next-valuation head on the positives alone); baselines: on its data")
    add_seed(p)
    p.add_argument("--n-train", type=int, help="training walks (default 1000); --protocol positive: accepted walks, "
                                               "and the result's n_train also counts the synthesized negatives")
    p.add_argument("--n-test", type=int, help="test sequences (default 1000)")
    p.add_argument("--max-len", type=int, help="longest walk (default 12)")
    p.add_argument("--train-max-len", type=int,
                   help="longest training walk, if not --max-len (test sequences stay <= --max-len; "
                        "default: --max-len; with --protocol positive 3 x --max-len, 6 x with --objective next)")
    p.add_argument("--novel-frac", type=float,
                   help="--variant novel: share of the reachable (state, valuation) transitions held out of training "
                        "(default 0.25)")
    add_config(p, None, help="a preset name or YAML path whose data, train and settings sections apply")
    add_json(p, help="print the result as JSON")


def _train_flags(p: argparse.ArgumentParser) -> None:
    add_epochs(p, help="maximum training epochs (>= 1)", old=None)
    p.add_argument("--max-seconds", type=float, help="training wall-clock cap")


def add_subparser(subparsers) -> None:
    p = subparsers.add_parser(
        "automata", help="automata benchmark: LATMOS vs ALERGIA / spectral / RPNI (paper Tables I, II)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    base = p.__class__
    sub = p.add_subparsers(dest="verb", required=True, metavar="{run,suite,cell,baselines,tasks}", parser_class=base)
    p.__class__ = type("AutomataParser", (_LegacyForm, base), {})  # the flat form, rewritten on parsing

    r = sub.add_parser("run", help="run a preset grid or a protocol's suite into --out (cells cached by their spec) "
                                   "and write the tables")
    add_config(r, None, help="preset name (paper, quick) or YAML path (this or --protocol)")
    _protocol_flags(r)
    r.add_argument("--suite", choices=["tuning", "heldout"], help="with --protocol: the suite to run")
    add_seeds(r, "0", help="seeds, a range: 0-2 or 0,3 (default 0)")
    add_out(r, help="output directory (cells, models, results.json, tables)")
    r.add_argument("--only", action="append",
                   help="run only cells whose id contains this text (comma = and; repeat = or), e.g. "
                        "protocol=positive or backbone=attention,hidden_factor=12; the tables still cover the "
                        "whole preset, from the cells already in --out")
    r.add_argument("--cached-only", action="store_true", help="compute nothing, build the tables from --out's cells")
    r.add_argument("--jobs", type=int, default=1,
                   help="cells computed side by side in this many processes (one torch thread each, so the "
                        "results equal a serial run's; default 1)")
    r.add_argument("--force", action="store_true", help="recompute cached cells; with --protocol (cells still come "
                                                        "from the cache): allow a second held-out run into --out")
    _train_flags(r)
    add_progress(r)
    add_json(r, help="print {out, preset, seeds, missing_cells, tables} as JSON")
    r.set_defaults(func=_run)

    su = sub.add_parser("suite", help="list (--list) or save (--out DIR) a protocol's tuning or held-out suite")
    _protocol_flags(su, required=True)
    su.add_argument("--suite", choices=["tuning", "heldout"], required=True)
    su.add_argument("--list", action="store_true", help="print the suite's tasks (the default without --out)")
    add_out(su, help="write suite.json and tasks/<name>.json here", required=False)
    add_json(su, help="print the suite as JSON")
    su.set_defaults(func=_suite)

    c = sub.add_parser("cell", help="train and test LATMOS on one cell")
    _task_source(c, required=True)
    _cell_data(c)
    c.add_argument("--learner", default="latmos", choices=["latmos", "baselines"],
                   help="latmos (default) or the baselines on the same data (as `automata baselines`)")
    c.add_argument("--backbone", default="attention", choices=["attention", "gru", "ssm"])
    c.add_argument("--hidden-factor", type=float, default=12.0, help="hidden size / number of DFA states")
    _train_flags(c)
    c.add_argument("--support-weight", type=float,
                   help="--objective next: weight of the support term in its loss (default 10; 0 = plain cross-entropy)")
    c.add_argument("--support-power", type=float,
                   help="--objective next: the support term's confidence is raised to this power (>= 1; default 4)")
    c.add_argument("--extract", action="store_true", help="extract a DFA from the trained model (DOT/JSON into --out)")
    c.add_argument("--distil", action="store_true",
                   help="paper protocol: also extract the DFA with Boolean guards and train the network further on it "
                        "(guard distillation; the distilled model into --out if given)")
    add_out(c, help="where the model and the extracted DFA go (optional)", required=False)
    add_progress(c)
    c.set_defaults(func=_cell)

    b = sub.add_parser("baselines", help="ALERGIA / Sp-Learn / RPNI on one cell's data")
    _task_source(b, required=True)
    _cell_data(b)
    b.add_argument("--rank-factor", type=float, action="append", help="Sp-Learn rank factor(s) (default 1)")
    b.set_defaults(func=_baselines)

    t = sub.add_parser("tasks", help="list the shipped tasks, or save one task (--save FILE)")
    _task_source(t, required=False)
    t.add_argument("--save", type=Path, help="write the selected task (--formula, --task or --task-file) as JSON")
    t.set_defaults(func=_tasks)


def _protocol_flags(p: argparse.ArgumentParser, required: bool = False) -> None:
    p.add_argument("--protocol", dest="protocol_file", required=required, metavar="NAME|PATH",
                   help="a packaged benchmark protocol (v1) or a YAML file of that shape")


# ---- the flat form of earlier releases -------------------------------------------------------------

class _LegacyForm:
    """Rewrites the flat form (``latmos automata --preset paper --seeds 3 ...``) into the sub-verbs,
    with one deprecation line; argv that starts with a sub-verb or ``-h`` passes unchanged."""

    def parse_known_args(self, args=None, namespace=None):
        args = list(sys.argv[1:] if args is None else args)
        return super().parse_known_args(legacy_argv(args), namespace)


def legacy_argv(argv: list[str]) -> list[str]:
    """The sub-verb form of a flat ``latmos automata`` argument list (unchanged if it is not flat)."""
    if not argv or argv[0] in VERBS or argv[0] in ("-h", "--help"):
        return argv
    out: list[str] = []
    verb = "cell"
    i = 0
    while i < len(argv):
        a, nxt = argv[i], (argv[i + 1] if i + 1 < len(argv) else None)
        if a == "--preset" and nxt is not None:
            verb, i = "run", i + 2
            out += ["--config", nxt]
            continue
        if a == "--seeds" and nxt is not None and nxt.isdigit() and "--preset" in argv:  # a count n: seeds 0..n-1
            out += ["--seeds", f"0-{int(nxt) - 1}" if int(nxt) >= 1 else "none"]
            i += 2
            continue
        if a == "--model" and nxt in ("latmos", "baselines"):
            verb = "baselines" if nxt == "baselines" and verb != "run" else verb
            i += 2
            continue
        if a == "--list-tasks":
            verb, i = "tasks", i + 1
            continue
        if a == "--save-task":
            verb = "tasks"
            a = "--save"
        out.append(a)
        i += 1
    print(f"warning: the flat form `latmos automata {' '.join(argv[:3])}{' ...' if len(argv) > 3 else ''}` is "
          f"deprecated; use `latmos automata {verb} ...` (see latmos automata -h)", file=sys.stderr)
    return [verb, *out]


# ---- handlers ------------------------------------------------------------------------------------

def _config(args):
    """The typed preset of ``--config`` / ``--set`` (None without ``--config``)."""
    from pipeline.automata.settings import load_preset
    from pipeline.core.errors import LatmosConfigError

    if args.config is None:
        if args.overrides:
            raise LatmosConfigError("--set needs --config NAME|PATH (the preset whose values it overrides)")
        return None
    return load_preset(args.config, args.overrides)


def _data_kw(args, preset) -> dict:
    from pipeline.automata.settings import overrides
    from pipeline.core.errors import LatmosConfigError

    if args.novel_frac is not None and args.variant != "novel":
        raise LatmosConfigError("--novel-frac applies to --variant novel only")
    kw = overrides(preset.data) if preset is not None else {}
    for name in ("n_train", "n_test", "max_len", "train_max_len", "novel_frac"):
        if getattr(args, name) is not None:
            kw[name] = getattr(args, name)
    return kw


def _train_kw(args, preset=None) -> dict:
    from pipeline.automata.settings import overrides

    kw = overrides(preset.train) if preset is not None else {}
    for name in ("epochs", "max_seconds", "support_weight", "support_power"):
        if getattr(args, name, None) is not None:
            kw[name] = getattr(args, name)
    return kw


def _dfa(args):
    from pipeline.automata.benchmark import resolve_task

    if args.formula:
        from pipeline.automata.ltlf import formula_to_dfa

        save = getattr(args, "save", None)
        return formula_to_dfa(args.formula, name=save.stem if save else "formula")
    return resolve_task(args.task, args.task_file)


def _run(args) -> int:
    from pipeline.automata import benchmark
    from pipeline.core.errors import LatmosConfigError

    if args.protocol_file is not None:
        return _run_protocol(args)
    if args.suite is not None:
        raise LatmosConfigError("--suite: needs --protocol NAME|PATH")
    if args.config is None:
        raise LatmosConfigError(f"automata run: give --config {'|'.join(benchmark.preset_names())}|PATH "
                                "or --protocol NAME --suite tuning|heldout")
    res = benchmark.run_benchmark(args.config, args.seeds, args.out, force=args.force,
                                  progress=progress_enabled(args) and not args.json, only=args.only,
                                  train=_train_kw(args) or None, cached_only=args.cached_only,
                                  overrides=args.overrides, jobs=args.jobs)
    if args.json:
        print(json.dumps({k: res[k] for k in ("preset", "seeds", "missing_cells", "tables")} | {"out": str(args.out)}))
        return 0
    for name in ("table1", "table2", "table_positive", "table_extraction"):
        print(res["tables"][name])
    print(f"wrote {args.out}/results.json, table*.md and accuracy_vs_hidden.png")
    return 0


def _run_protocol(args) -> int:
    from pipeline.automata.protocol import run_protocol
    from pipeline.core.errors import LatmosConfigError

    if args.suite is None:
        raise LatmosConfigError("--protocol: give --suite tuning|heldout")
    for flag, given in (("--config", args.config), ("--set", args.overrides), ("--cached-only", args.cached_only),
                        ("--epochs", getattr(args, "epochs", None)),
                        ("--max-seconds", getattr(args, "max_seconds", None))):
        if given:
            raise LatmosConfigError(f"{flag}: a protocol is frozen; write a new protocol file instead")
    if args.seeds != [0]:
        raise LatmosConfigError("--seeds: a protocol fixes its seeds")
    res = run_protocol(args.protocol_file, args.suite, args.out, force=args.force,
                       progress=progress_enabled(args) and not args.json, only=args.only, jobs=args.jobs)
    if args.json:
        print(json.dumps({"out": str(args.out), "suite": args.suite, "protocol_digest": res["protocol"]["digest"],
                          "seeds": res["seeds"], "missing_cells": res["missing_cells"], "tables": res["tables"]}))
        return 0
    for name in ("table1", "table2", "table_positive"):
        print(res["tables"][name])
    print(f"wrote {args.out}/results.json (protocol {res['protocol']['digest'][:12]}, suite {args.suite})")
    return 0


def _suite(args) -> int:
    from pipeline.automata.protocol import load_protocol, protocol_digest, protocol_suites, save_suite

    p = load_protocol(args.protocol_file)
    s = protocol_suites(p)[args.suite]
    if args.out is not None:
        save_suite(s, args.out, p)
    if args.json:
        print(json.dumps({**s.to_dict(), "protocol_digest": protocol_digest(p)}))
    elif args.list or args.out is None:
        for t in s.tasks:
            print(f"{t.name}\t{t.kind}\tstates={t.n_states}\tatoms={t.n_atoms}" + (f"\t{t.formula}" if t.formula else ""))
        for why, n in s.skipped.items():
            print(f"skipped {n}: {why}")
    if args.out is not None:
        print(f"wrote {args.out}/suite.json and {len(s.tasks)} task files", file=sys.stderr)
    return 0


_LATMOS_ONLY = ("extract", "distil", "epochs", "max_seconds", "support_weight", "support_power", "out")


def _cell(args) -> int:
    from pipeline.automata import benchmark
    from pipeline.core.errors import LatmosConfigError

    if args.learner == "baselines":
        given = [f"--{k.replace('_', '-')}" for k in _LATMOS_ONLY if getattr(args, k) not in (None, False)]
        if given:
            raise LatmosConfigError(f"{', '.join(given)}: LATMOS settings, not for --learner baselines")
        args.rank_factor = None
        return _baselines(args)
    preset = _config(args)
    res = benchmark.run_cell(_dfa(args), args.variant, args.backbone, args.hidden_factor, args.seed, args.protocol,
                             data=_data_kw(args, preset), train=_train_kw(args, preset), extract=args.extract,
                             out_dir=args.out, progress=progress_enabled(args) and not args.json,
                             objective=args.objective, distil=args.distil,
                             settings=preset.settings if preset is not None else None)
    if args.json:
        print(json.dumps(res, default=float))
        return 0
    print(f"{res['task']} {res['variant']} {res['protocol']} {res['model']} hidden {res['hidden_dim']}: "
          f"accuracy {res['accuracy']:.3f}  step {res['step_accuracy']:.3f}  "
          f"train {res['train_seconds']:.1f} s  (n_train {res['n_train']}, n_test {res['n_test']}; "
          f"spec {res['spec_digest'][:12]})")
    if "extraction" in res:
        e = res["extraction"]
        print(f"extracted DFA: {e['n_states']} states (true {e['n_states_true']}), agreement {e['agreement']:.3f}"
              + (f"; with Boolean guards {e['guards']['agreement']:.3f}" if "guards" in e else ""))
    if "distilled" in res:
        d = res["distilled"]
        print(f"guard-distilled network: accuracy {d['accuracy']:.3f}  step {d['step_accuracy']:.3f}  "
              f"train {d['train_seconds']:.1f} s  ({d['n_walks']} walks on the guarded DFA)")
    return 0


def _baselines(args) -> int:
    from pipeline.automata import benchmark

    preset = _config(args)
    rows = benchmark.run_baselines(_dfa(args), args.variant, args.seed, args.protocol,
                                   tuple(args.rank_factor or [1.0]), data=_data_kw(args, preset),
                                   objective=args.objective, settings=preset.settings if preset is not None else None)
    if args.json:
        print(json.dumps(rows))
        return 0
    for r in rows:
        extra = f" rank {r['rank']}" if "rank" in r else ""
        print(f"{r['model']}{extra} [{r['symbolize']}]: accuracy {r['accuracy']:.3f}  "
              f"step {r['step_accuracy']:.3f}  ({r['train_seconds']:.2f} s)")
    return 0


def _tasks(args) -> int:
    from pipeline.automata.dfa import load_task, shipped_tasks
    from pipeline.core.errors import LatmosConfigError

    chosen = args.task or args.task_file or args.formula
    if args.save is None:
        if chosen:
            raise LatmosConfigError("automata tasks: --task, --task-file or --formula go with --save FILE")
        for name in shipped_tasks():
            d = load_task(name)
            print(f"{name}\t{d.n_states} states\t{d.n_atoms} atoms\t{d.formula}")
        return 0
    if not chosen:
        raise LatmosConfigError("--save FILE needs --formula, --task or --task-file")
    dfa = _dfa(args)
    dfa.save_json(args.save)
    print(f"wrote {args.save} ({dfa.n_states} states, atoms {dfa.atoms})", file=sys.stderr)
    return 0
