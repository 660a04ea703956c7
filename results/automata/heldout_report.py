"""The held-out run's headline tables and goal lines, read off the ``results.json`` that
``latmos automata run --protocol vN --suite heldout --out DIR`` writes; prints Markdown (the
results README quotes it).

    python results/automata/heldout_report.py DIR/results.json > results/automata/heldout_v2.md
    python results/automata/heldout_report.py DIR [v2]   # an unfinished run: its cached cells only

Every mean is over tasks per seed, then mean ± std over the seeds; a backbone that the protocol's
``scope`` runs on fewer tasks is compared with the others on exactly its tasks. Only the seeds on
which the recommended backbone has every task are averaged; an unfinished seed is named.
"""

from __future__ import annotations

import sys
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from pipeline.automata.tables import avg_over_tasks, mean_std, select
from pipeline.core.io import read_json

BASELINES = [("ALERGIA", dict(model="alergia", symbolize="exact")),
             ("Sp-Learn", dict(model="spectral", symbolize="exact")),
             ("RPNI (true labels; reference)", dict(model="rpni", symbolize="exact"))]
THRESHOLDED = [("ALERGIA, thresholded obs", dict(model="alergia", symbolize="threshold")),
               ("Sp-Learn, thresholded obs", dict(model="spectral", symbolize="threshold")),
               ("RPNI (true labels), thresholded obs", dict(model="rpni", symbolize="threshold"))]


def _on(cells, tasks):
    return [c for c in cells if c["task"] in tasks]


def _per_task_mean(cells) -> dict[str, float]:
    by = defaultdict(list)
    for c in cells:
        by[c["task"]].append(c["accuracy"])
    return {t: float(np.mean(v)) for t, v in by.items()}


def _table(title: str, cells, rows, tasks, keys=("accuracy", "accuracy_unseen_prefix", "test_prefix_of_train")):
    out = []
    for label, sel in rows:
        got = _on(select(cells, **sel), tasks)
        if got:
            vals = [mean_std(avg_over_tasks(got, k)) for k in keys]
            out.append(f"| {label} | {len({c['task'] for c in got})} | " + " | ".join(vals) + " |")
    if not out:
        return []
    return [title, "", "| model | tasks | accuracy | accuracy, test sequences not a prefix of a training walk | "
            "share of test sequences that are such a prefix |", "|---|---|---|---|---|", *out, ""]


def _scoped(cells, model: str, tasks: list[str], seeds: list[int], **sel):
    """The seeds on which ``model`` has a cell on every task of ``tasks`` (with ``sel``), and the cells
    of ``cells`` on those seeds and tasks: a partly run variant is compared on complete seeds only."""
    have = {(c["task"], c["seed"]) for c in select(cells, model=model, **sel)}
    ok = [s for s in seeds if all((t, s) in have for t in tasks)]
    return ok, [c for c in cells if c["seed"] in ok and c["task"] in tasks]


def _seeds_note(ok: list[int], seeds: list[int]) -> str:
    left = [s for s in seeds if s not in ok]
    return f"seeds {', '.join(map(str, ok))}" + (f"; seed {', '.join(map(str, left))} not run: left out" if left else "")


def _from_cache(out: str, protocol: str) -> dict:
    """The results of an unfinished held-out run in ``out``, from its cached cells (nothing computed)."""
    from pipeline.automata.grid import run_benchmark
    from pipeline.automata.protocol import describe, load_protocol, protocol_preset, protocol_suites

    p = load_protocol(protocol)
    s = protocol_suites(p)["heldout"]
    with tempfile.TemporaryDirectory() as tmp:  # the tables go here, the run's directory stays as it is
        (Path(tmp) / "cells").symlink_to(Path(out).resolve() / "cells")
        res = run_benchmark(protocol_preset(p, s.names()), p.seeds, tmp, progress=False, cached_only=True)
    return {**res, "protocol": describe(p), "suite": s.to_dict()}


def main(path: str, protocol: str = "v2") -> int:
    res = _from_cache(path, protocol) if Path(path).is_dir() else read_json(path)
    positive = [c for c in res["cells"] if c.get("protocol") == "positive"]
    cells = [c for c in res["cells"] if c.get("protocol") == "paper"]
    proto = res["protocol"]["protocol"]
    lt = proto["latmos"]
    rec, hf = lt["recommended"], lt["hidden_factor"]
    info = {t["name"]: t for t in res["suite"]["tasks"]}
    tasks = list(info)
    done = [s for s in proto["seeds"] if len({c["task"] for c in cells if c["seed"] == s
                                              and c["model"] == f"latmos-{rec}" and c["variant"] == "base"}) == len(tasks)]
    partial = [s for s in proto["seeds"] if s not in done]
    if not done:
        print(f"no seed has every task of the recommended backbone {rec} yet", file=sys.stderr)
        return 1
    cells = [c for c in cells if c["seed"] in done]
    base = select(cells, variant="base")
    latmos_rows = [(f"LATMOS ({bb}), hidden factor {hf:g}", dict(model=f"latmos-{bb}")) for bb in lt["backbones"]]
    out = [f"# Held-out run: protocol v{proto['version']} (digest {res['protocol']['digest'][:12]}), "
           f"suite heldout ({len(tasks)} tasks), seeds {', '.join(map(str, done))}"
           + (f" (seed {', '.join(map(str, partial))} unfinished: left out)" if partial else ""), "",
           f"Recommended backbone (declared in the protocol before the run): {rec}. Sequence-level accuracy, "
           "paper protocol; mean over tasks per seed, mean ± std over seeds. Overlap columns: "
           "`accuracy_unseen_prefix` and `test_prefix_of_train` (per cell, then averaged the same way).", ""]
    out += _table(f"## Base, every task of the suite ({rec} and the baselines)", base,
                  [r for r in latmos_rows if r[1]["model"] == f"latmos-{rec}"] + BASELINES, tasks)
    for kind in dict.fromkeys(info[t]["kind"] for t in tasks):
        sub = [t for t in tasks if info[t]["kind"] == kind]
        out += _table(f"### Base, the {kind} tasks only ({len(sub)})", base,
                      [r for r in latmos_rows if r[1]["model"] == f"latmos-{rec}"] + BASELINES, sub)
    for n_atoms in sorted({info[t]["n_atoms"] for t in tasks}):
        sub = [t for t in tasks if info[t]["n_atoms"] == n_atoms and info[t]["kind"] == "random"]
        out += _table(f"### Base, the random tasks over {n_atoms} atom(s) ({len(sub)}: {2 ** n_atoms} valuations)",
                      base, [r for r in latmos_rows if r[1]["model"] == f"latmos-{rec}"] + BASELINES, sub)
    grid = res["spec"]  # the run's resolved grid: which tasks each variant and backbone ran on

    def scoped_tasks(v: str, bb: str) -> list[str]:
        """The tasks the grid runs (variant ``v``, backbone ``bb``) on, as ``grid.plan`` does."""
        if v == "positive":
            return list(grid["positive_tasks"]) if bb in grid["positive_backbones"] else []
        scope = grid.get("cell_tasks") or {}
        return list(scope[v].get(bb, [])) if v in scope else list(tasks)

    for bb in lt["backbones"]:
        if bb == rec or not (sub := scoped_tasks("base", bb)):
            continue
        ok, sc = _scoped(base, f"latmos-{bb}", sub, done)
        if ok:
            out += _table(f"## Base, the backbones compared on the {len(sub)} tasks {bb} runs on "
                          f"({', '.join(sub)}; {_seeds_note(ok, done)})", sc, latmos_rows + BASELINES, sub)
    variant_cells: dict[str, list] = {}
    for v in proto["data"]["variants"]:
        if not (sub := scoped_tasks(v, rec)):
            continue
        ok, sc = _scoped(select(cells, variant=v), f"latmos-{rec}", sub, done)
        variant_cells[v] = select(sc, model=f"latmos-{rec}")
        if ok:
            out += _table(f"## {v}, on the {len(sub)} tasks the protocol runs it on ({_seeds_note(ok, done)})", sc,
                          latmos_rows + BASELINES + THRESHOLDED, sub)
    # per task, the recommended backbone against RPNI
    pt = _per_task_mean(select(base, model=f"latmos-{rec}"))
    pr = _per_task_mean(select(base, model="rpni", symbolize="exact"))
    out += [f"## Per task, base ({rec} mean over seeds; RPNI)", "", "| task | kind | states | atoms | "
            f"{rec} | RPNI |", "|---|---|---|---|---|---|"]
    for t in tasks:
        if t in pt:
            i = info[t]
            out.append(f"| {t} | {i['kind']} | {i['n_states']} | {i['n_atoms']} | {pt[t]:.3f} | {pr.get(t, float('nan')):.3f} |")
    # the positive-only protocol: the declared learner against RPNI on the true labels of the same data
    pos_rows: dict[str, list] = {}
    pos_tasks = scoped_tasks("positive", rec)
    if positive and pos_tasks:
        learner = proto["latmos"]["positive_objectives"][0]
        model = f"latmos-{rec}" + ("-next" if learner == "next" else "")
        ref = dict(model="rpni", symbolize="exact", objective=learner) if learner == "next" else dict(
            model="rpni", symbolize="exact")
        pos_sel = [(f"LATMOS ({rec}), learner `{learner}` (declared before the run)", dict(model=model)),
                   ("RPNI on the true (liveness) labels of the same walks — the goal's reference", ref)]
        # (ALERGIA and Sp-Learn run on the `accept` learner's data, other walks: `table_positive` has them)
        ok_l, pos_cells = _scoped(positive, model, pos_tasks, done)
        ok_r, _ = _scoped(positive, "rpni", pos_tasks, done, symbolize="exact", **(
            {"objective": learner} if learner == "next" else {}))
        pos_cells = [c for c in pos_cells if c["seed"] in ok_r]
        out += _table(f"## Positive-only protocol (test labels = liveness), on the {len(pos_tasks)} tasks the "
                      f"protocol runs it on ({', '.join(pos_tasks)}; {_seeds_note([s for s in ok_l if s in ok_r], done)})",
                      [c for c in pos_cells if c.get("objective", "accept") == learner or c["model"] != "rpni"],
                      pos_sel, pos_tasks)
        pos_rows = {"learner": select(pos_cells, **pos_sel[0][1]),
                    "rpni": [c for c in select(pos_cells, model="rpni", symbolize="exact")
                             if c.get("objective", "accept") == learner]}
    secs = [c["train_seconds"] for c in cells if c["model"].startswith("latmos")]
    out += ["", f"LATMOS train seconds per cell (one torch thread per cell; the machine's load is in the README): median "
            f"{np.median(secs):.1f}, max {np.max(secs):.1f}, {len(secs)} cells; by backbone: " + ", ".join(
                f"{bb} median {np.median(s):.1f} / max {np.max(s):.1f}" for bb in lt["backbones"]
                if (s := [c["train_seconds"] for c in cells if c["model"] == f"latmos-{bb}"])), ""]
    # the goals, plainly
    rb = select(base, model=f"latmos-{rec}")
    mean_base = float(np.mean(avg_over_tasks(rb))) if rb else float("nan")
    small = {t: a for t, a in pt.items() if info[t]["n_states"] <= 10}
    worst = min(small, key=small.get) if small else None
    below = sorted(t for t, a in small.items() if a < 0.95)
    noisy = variant_cells.get("noisy-0.1", [])
    mean_noisy = float(np.mean(avg_over_tasks(noisy))) if noisy else None
    over = [c for c in rb if c["train_seconds"] > 60]
    met = lambda ok: "met" if ok else "missed"  # noqa: E731
    def mean_of(sel_cells):
        return float(np.mean(avg_over_tasks(sel_cells))) if sel_cells else None

    edge, val_split = (variant_cells.get(v, []) for v in ("novel-edge", "novel"))
    goal_lines = []
    if pos_rows.get("learner"):
        a, b = mean_of(pos_rows["learner"]), mean_of(pos_rows["rpni"])
        goal_lines.append(f"- positive-only, the declared learner within 0.02 of RPNI on the true labels: {a:.3f} "
                          f"against {b:.3f} ({a - b:+.3f}) — {met(a >= b - 0.02)};")
    else:
        goal_lines.append("- positive-only protocol: not run;")
    if edge:
        e = mean_of(edge)
        goal_lines.append(f"- novel, the paper's whole-edge split, the network alone above the paper's 0.864 "
                          f"(on the {len({c['task'] for c in edge})} tasks run): {e:.3f} — {met(e > 0.864)};")
    if val_split:
        goal_lines.append(f"- novel, the valuation split (reported beside it): {mean_of(val_split):.3f};")
    out += ["## Goals (issue 24), on this held-out run", "",
            f"- base, {rec}, mean ≥ 0.99: {mean_base:.3f} — {met(mean_base >= 0.99)};",
            f"- base, {rec}, ≥ 0.95 on every DFA with ≤ 10 states (mean over seeds): worst {worst} "
            f"{small[worst]:.3f}, {len(below)} of {len(small)} below 0.95 — {met(not below)};" if worst else
            "- ≤ 10-state DFAs: none",
            (f"- noisy-0.1, {rec}, mean ≥ 0.95 (on the {len({c['task'] for c in noisy})} tasks run): "
             f"{mean_noisy:.3f} — {met(mean_noisy >= 0.95)};") if noisy else "- noisy-0.1: not run;",
            f"- each cell ≤ 60 s: {len(over)} of {len(rb)} base {rec} cells over 60 s of training (one thread, "
            f"see the README for the machine's load) — {met(not over)};", *goal_lines]
    out.append("")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(*sys.argv[1:]))
