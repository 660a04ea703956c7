"""Protocol v2's backbones on the held-out specification patterns and grammars: attention, the SSM
and the GRU on the base cells of the 10 patterns and 4 Tomita grammars of v2's held-out suite, at
v2's frozen settings (nothing chosen here), seeds 0-2, with the baselines on the same cells.

v2's ``scope`` ran attention and the SSM on the suite's first tasks only, which are all random DFAs,
so the held-out run said nothing of them on the other kinds. This study was declared after that run's
results had been read (results/automata/README.md says so) and only adds cells: every cell has the
spec the protocol would give it, so its result is the one a wider ``scope`` would have cached.

    python results/automata/backbones_v2.py [OUT] [--jobs N] [--reuse HELDOUT_RUN_DIR] [--only TEXT]

Cells are cached by their spec hash under ``OUT/cells`` (default ``runs/automata-backbones-v2``);
the record (every base cell, and the means by kind) goes to ``backbones_v2.json`` next to this
file, and the tables are printed as Markdown.
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import statistics
import sys
from pathlib import Path

from pipeline.automata.grid import run_benchmark
from pipeline.automata.protocol import Protocol, load_protocol, protocol_digest, protocol_preset, protocol_suites
from pipeline.automata.tables import avg_over_tasks, mean_std, select
from pipeline.core.io import atomic_path, atomic_write_json

PROTOCOL = "v2"
#: the held-out suite's kinds this study covers (v2's scope had run every backbone on random DFAs)
KINDS = ("pattern", "grammar")
ROWS = [("LATMOS (GRU)", "latmos-gru"), ("LATMOS (attention)", "latmos-attention"), ("LATMOS (SSM)", "latmos-ssm"),
        ("ALERGIA", "alergia"), ("Sp-Learn", "spectral"), ("RPNI (true labels; reference)", "rpni")]


def protocol_cells(p: Protocol, tasks: list[str], cell_tasks: dict[str, dict[str, list[str]]], out: str | Path,
                   jobs: int = 1, only: str | None = None, progress: bool = True) -> dict:
    """Protocol ``p``'s paper-protocol cells on ``tasks`` as far as ``cell_tasks`` says (variant ->
    backbone -> tasks; the variants it names beside ``base``), with the baselines on each cell's
    data, through :func:`~pipeline.automata.grid.run_benchmark`: every cell has the spec the
    protocol gives it. No positive-protocol cell."""
    preset = protocol_preset(p, tasks)
    variants = [v for v in preset.table2_variants if v in cell_tasks]
    preset = dataclasses.replace(preset, table2_variants=variants, positive_tasks=[], cell_tasks=cell_tasks,
                                 variant_train={v: t for v, t in preset.variant_train.items() if v in ["base", *variants]})
    preset.validate()
    return run_benchmark(preset, p.seeds, out, progress=progress, jobs=jobs, only=only)


def _reuse(src: Path, out: Path, tasks: list[str]) -> int:
    """Copy the held-out run's base cells of ``tasks`` from ``src/cells`` into ``out/cells`` (the GRU's
    and the baselines': same spec, same file); the cache still checks each one's spec digest."""
    if not (src / "cells").is_dir():
        raise SystemExit(f"--reuse {src}: no cells/ folder there (give a held-out run's --out directory)")
    n = 0
    (out / "cells").mkdir(parents=True, exist_ok=True)
    for t in tasks:
        for f in (src / "cells").glob(f"*_protocol=paper_*_task={t}_variant=base.json"):
            if not (out / "cells" / f.name).exists():
                with atomic_path(out / "cells" / f.name) as tmp:
                    shutil.copyfile(f, tmp)
                n += 1
    return n


def study(out: str | Path = "runs/automata-backbones-v2", jobs: int = 1, progress: bool = True,
          reuse: str | Path | None = None, only: str | None = None) -> dict:
    """Run (or read back) the study's cells into ``out`` (first copying what ``reuse``, a held-out run
    directory of the protocol, already holds) and return its record; ``only`` as in
    :func:`~pipeline.automata.grid.run_benchmark` (the record is written only when no cell is missing)."""
    p = load_protocol(PROTOCOL)
    suite = protocol_suites(p)["heldout"]
    info = {t.name: t for t in suite.tasks}
    tasks = [t.name for t in suite.tasks if t.kind in KINDS]
    if reuse is not None:
        print(f"reused {_reuse(Path(reuse), Path(out), tasks)} cells from {reuse}", file=sys.stderr)
    res = protocol_cells(p, tasks, {"base": {bb: list(tasks) for bb in p.latmos.backbones}}, out, jobs=jobs,
                         only=only, progress=progress)
    cells = sorted((c for c in select(res["cells"], variant="base", protocol="paper")
                    if c.get("symbolize", "exact") == "exact"), key=lambda c: c["seed"])  # lists in seed order
    by_kind = {}
    for kind in KINDS:
        sub = [t for t in tasks if info[t].kind == kind]
        by_kind[kind] = {model: avg_over_tasks([c for c in select(cells, model=model) if c["task"] in sub])
                         for _, model in ROWS}
    per_task = {t: {model: [c["accuracy"] for c in select(cells, model=model, task=t)] for _, model in ROWS}
                for t in tasks}
    train_s = {model: [c["train_seconds"] for c in select(cells, model=model) if "train_seconds" in c]
               for _, model in ROWS[:3]}
    record = {"protocol": PROTOCOL, "protocol_digest": protocol_digest(p), "suite": "heldout", "kinds": list(KINDS),
              "tasks": tasks, "n_tasks": {k: sum(info[t].kind == k for t in tasks) for k in KINDS}, "seeds": p.seeds, "missing_cells": res["missing_cells"], "by_kind": by_kind,
              "per_task": per_task, "train_seconds": train_s,
              "cells": [{k: c.get(k) for k in ("task", "model", "seed", "accuracy", "accuracy_unseen_prefix",
                                               "train_seconds")} for c in cells]}
    if not res["missing_cells"]:
        atomic_write_json(Path(__file__).with_name("backbones_v2.json"), record)
    return record


def markdown(record: dict) -> str:
    """The record's tables: by kind (mean over tasks per seed, mean ± std over seeds), then per task."""
    head = "| model | " + " | ".join(f"{k}s ({record['n_tasks'][k]})" for k in record["kinds"]) + " |"
    lines = [f"Protocol {record['protocol']} (digest {record['protocol_digest'][:12]}), held-out suite, base, "
             f"seeds {', '.join(map(str, record['seeds']))}; missing cells: {record['missing_cells']}.", "",
             head, "|---|" + "---|" * len(record["kinds"])]
    for label, model in ROWS:
        lines.append(f"| {label} | " + " | ".join(mean_std(record["by_kind"][k][model]) for k in record["kinds"]) + " |")
    lines += ["", "| task | " + " | ".join(label for label, _ in ROWS) + " |", "|---|" + "---|" * len(ROWS)]
    for t, by in record["per_task"].items():
        lines.append(f"| {t} | " + " | ".join(mean_std(by[m]) for _, m in ROWS) + " |")
    lines += ["", "Training seconds per cell (one torch thread; median / max): " + "; ".join(
        f"{m.removeprefix('latmos-')} {statistics.median(v):.1f} / {max(v):.1f}"
        for m, v in record["train_seconds"].items() if v)]
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", nargs="?", default="runs/automata-backbones-v2")
    ap.add_argument("--jobs", type=int, default=1, help="cells side by side (one torch thread each)")
    ap.add_argument("--reuse", metavar="DIR", help="a v2 held-out run directory: copy its GRU and baseline cells")
    ap.add_argument("--only", help="compute only the cells whose id holds this text (e.g. backbone=ssm)")
    args = ap.parse_args()
    print(markdown(study(args.out, jobs=args.jobs, reuse=args.reuse, only=args.only)))
