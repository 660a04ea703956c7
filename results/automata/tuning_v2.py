"""Tuning of protocol v2's learners on its tuning suite (never its held-out suite): a grid declared
before it ran (four configurations for the recommended backbone and each baseline, two for attention and
the SSM), paper protocol, run seed 0, on six tuning tasks
(docs/automata_tuning.md#protocol-v2). Base: every backbone and both baselines; noisy-0.1: the GRU
and both baselines. Cells are cached by their spec hash under ``OUT/cells``; the record (every cell,
the per-configuration means, train seconds) goes to ``tuning_v2.json`` next to this file.

    python results/automata/tuning_v2.py [OUT] [--part base-gru|base-attention|base-ssm|noisy|baselines]

``--part`` runs one share of the cells (two parts can run side by side on two cores); without it
every cell is computed or read back and the record is written.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import torch
from tuning_v1 import _keep, baseline_rows, latmos_row, study_inputs
from tuning_v1 import summarise as _summarise

from pipeline.automata.grid import cell_id, short_id
from pipeline.automata.protocol import load_protocol, protocol_digest
from pipeline.automata.spec import resolve_cell
from pipeline.core.io import atomic_write_json

#: v1's four tuning tasks (4-16 states, 1-3 atoms), a Tomita grammar of the v2 tuning suite, and the
#: 3-atom DFA v1's held-out run scored worst on (that suite has been seen: it is tuning data now)
TASKS = ["random-4-1-s2042843476", "random-9-2-s207383185", "random-12-3-s2141682498", "random-16-1-s605502783",
         "tomita-4", "random-9-3-s494885885"]
SEEDS_FROM_V1_HELDOUT = ["random-9-3-s494885885"]
SEED = 0
#: configurations on base: (hidden factor, dropout, epochs, patience); the first is v1's. The
#: recommended backbone's four; attention and the SSM get the first two only (compute: an SSM cell
#: takes about three times a GRU cell's time, docs/automata_tuning.md#protocol-v2)
CLEAN_GRID = [(8, 0.0, 80, 10), (8, 0.1, 80, 10), (8, 0.1, 200, 30), (12, 0.1, 80, 10)]
GRIDS = {"gru": CLEAN_GRID, "attention": CLEAN_GRID[:2], "ssm": CLEAN_GRID[:2]}
#: configurations of the recommended backbone (GRU) on noisy-0.1, its dropout; the first is v1's (a
#: fourth, dropout 0.2 for 200 epochs, was cut for compute before the noisy cells ran)
NOISY_GRID = [(8, 0.1, 80, 10), (8, 0.2, 80, 10), (8, 0.3, 80, 10)]
ALERGIA_EPS = [0.5, 1.0, 1.5, 1.9]  # the Hoeffding bound needs eps < 2; v1 chose 1.5 at its grid's edge
SPECTRAL_RANK_FACTORS = [0.5, 1, 1.5, 2]
PARTS = ("base-gru", "base-attention", "base-ssm", "noisy", "baselines")


def main(out: str = "runs/automata-tuning-v2", part: str | None = None) -> list[dict]:
    torch.set_num_threads(1)
    p = load_protocol("v2")
    base_train, data = study_inputs(p, TASKS, tuple(SEEDS_FROM_V1_HELDOUT))
    out_p = Path(out)
    rows: list[dict] = []
    record_path = Path(__file__).with_name("tuning_v2.json")

    def save() -> None:
        if part is None:
            atomic_write_json(record_path, {
                "protocol": "v2", "protocol_digest": protocol_digest(p), "tasks": TASKS, "seed": SEED,
                "protocol_kind": "paper", "clean_grids": GRIDS, "noisy_grid": NOISY_GRID,
                "alergia_eps": ALERGIA_EPS, "spectral_rank_factors": SPECTRAL_RANK_FACTORS,
                "summary": summarise(rows), "rows": rows})

    if part in (None, "baselines"):
        for variant in ("base", "noisy-0.1"):
            for eps in ALERGIA_EPS:
                for task in TASKS:
                    for method, cfg, r in baseline_rows(out_p, p, task, variant, eps, data, SPECTRAL_RANK_FACTORS,
                                                        eps == ALERGIA_EPS[0], variant_in_id=True, seed=SEED):
                        if r.get("symbolize", "exact") != "exact" and variant == "base":
                            continue
                        rows.append({"method": method, "variant": f"{variant}/{r.get('symbolize', 'exact')}",
                                     "config": cfg, **_keep(r)})
        save()
    runs = [("base", bb, GRIDS[bb]) for bb in ("gru", "attention", "ssm")] + [("noisy-0.1", "gru", NOISY_GRID)]
    for variant, bb, grid in runs:
        if part is not None and part != ("noisy" if variant != "base" else f"base-{bb}"):
            continue
        for hf, drop, ep, pat in grid:
            key = "noisy_dropout" if variant != "base" else "clean_dropout"
            st = dataclasses.replace(p.settings, **{key: drop})
            for task in TASKS:
                cs, dfa = resolve_cell(task, variant, bb, hf, SEED, "paper", data=data,
                                       train={**base_train, "epochs": ep, "patience": pat}, settings=st)
                cid = short_id(cell_id("cell", task=task, variant=variant, backbone=bb, hf=hf, dropout=drop,
                                       epochs=ep, spec=cs.digest()[:16]))
                row = latmos_row(out_p, cid, cs, dfa, f"{variant} {bb} hf={hf} drop={drop} ep={ep} {task}")
                rows.append({"method": f"latmos-{bb}", "variant": variant,
                             "config": f"hidden_factor={hf:g},dropout={drop:g},epochs={ep},patience={pat}", **row})
        save()
    save()
    return summarise(rows)


def summarise(rows: list[dict]) -> list[dict]:
    """Mean sequence accuracy (and mean train seconds) per method, variant and configuration over the tasks."""
    return _summarise(rows, by=("method", "variant", "config"))


if __name__ == "__main__":
    args = sys.argv[1:]
    part = None
    if "--part" in args:
        i = args.index("--part")
        part = args[i + 1]
        if part not in PARTS:
            raise SystemExit(f"error: --part {part!r}: choose one of {', '.join(PARTS)}")
        del args[i:i + 2]
    for s in main(*args, part=part):
        print(f"{s['method']:18s} {s['variant']:16s} {s['config']:50s} mean {s['mean_accuracy']:.3f} "
              f"min {s['min_accuracy']:.3f} train {s['mean_train_seconds']:.1f}s  {s['per_task']}")
