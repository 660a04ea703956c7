"""Replace one LATMOS learner's rows of a committed ``results.json`` with rerun cells, and rebuild the tables.

How the automata results are kept current when one learner is rerun: the cells are run
with ``latmos automata run --config paper --seeds 0-2 --out DIR --only cell_,objective=next`` (several
folders may split the work), and this script puts them in place of the rows they rerun — matched
by task, variant, protocol, seed and hidden factor; every old row must be replaced exactly once and
every new cell used — then rewrites ``results.json`` (atomically) and the tables with the
benchmark's own :func:`write_tables` into ``--tables`` (the Markdown and the plot; pasting them into
``results/automata/pre_protocol.md`` stays a hand step). It prints the positive-only table (with ``--variant``, which
replaces only that variant's rows of the learner, Table II).

    python results/automata/replace_cells.py --model latmos-gru-next --tables /tmp/tables DIR1 DIR2
    python results/automata/replace_cells.py --model latmos-attention --variant novel --tables /tmp/tables DIR
"""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.automata.benchmark import PRESETS, write_tables
from pipeline.core.io import atomic_write_json, read_json

KEY = ("task", "variant", "protocol", "seed", "hidden_factor")


def replace_cells(results: dict, model: str, new_cells: list[dict], variant: str | None = None) -> dict:
    """``results`` with its ``model`` rows (of ``variant`` only, if given) replaced by ``new_cells``
    (same keys, same order)."""
    new = {}
    for c in new_cells:
        k = tuple(c[f] for f in KEY)
        if k in new:
            raise SystemExit(f"two new cells for {dict(zip(KEY, k))}")
        new[k] = c
    cells, used = [], set()
    for c in results["cells"]:
        if c.get("model") == model and variant in (None, c.get("variant")):
            k = tuple(c[f] for f in KEY)
            if k not in new:
                raise SystemExit(f"no new cell for the {model} row {dict(zip(KEY, k))}")
            c = new[k]
            used.add(k)
        cells.append(c)
    if used != set(new):
        raise SystemExit(f"new cells without a {model} row to replace: {sorted(set(new) - used)}")
    return {**results, "cells": cells}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--results", type=Path, default=Path(__file__).with_name("results.json"))
    ap.add_argument("--model", required=True, help="the rows to replace, e.g. latmos-gru-next")
    ap.add_argument("--variant", help="replace only the rows of this variant, e.g. novel")
    ap.add_argument("--tables", type=Path, required=True, help="folder for the rebuilt tables and plot")
    ap.add_argument("outs", nargs="+", type=Path, help="preset output folders holding the rerun cells (OUT/cells)")
    args = ap.parse_args()
    fresh = [c for out in args.outs for f in sorted((out / "cells").glob("cell_*.json"))
             if (c := read_json(f)).get("model") == args.model and args.variant in (None, c.get("variant"))]
    res = replace_cells(read_json(args.results), args.model, fresh, args.variant)
    if res.get("preset") in PRESETS:  # the grid the new cells were run with: new or changed preset keys reach the file
        grid = PRESETS[res["preset"]]
        res["spec"] = {**res["spec"], **{k: v for k, v in grid.items() if res["spec"].get(k) != v}}
    args.tables.mkdir(parents=True, exist_ok=True)
    res["tables"] = write_tables(res["cells"], res["spec"], args.tables)
    atomic_write_json(args.results, res)
    print(f"replaced {len(fresh)} {args.model} rows in {args.results}; tables in {args.tables}")
    print(res["tables"]["table2" if args.variant else "table_positive"])


if __name__ == "__main__":
    main()
