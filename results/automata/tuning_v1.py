"""Tuning of protocol v1's learners on its tuning suite (never the held-out suite): a small declared
grid with the same number of configurations per method, paper protocol, base variant, run seed 0,
on four tasks of the tuning suite. Cells are cached by their spec hash under ``OUT/cells``; the record
(every cell, the per-configuration means, cell seconds) goes to ``tuning_v1.json`` next to this file;
its ``protocol_digest`` is the protocol file's when the script ran (the committed record: v1 before
it was frozen). The cells depend only on the settings this script fixes, so a rerun reads them back.

    python results/automata/tuning_v1.py [OUT]        # default runs/automata-tuning-v1
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.automata.cell import run_baselines_spec, run_spec
from pipeline.automata.grid import cached, cell_id, short_id
from pipeline.automata.protocol import load_protocol, protocol_digest, protocol_suites
from pipeline.automata.spec import resolve_baselines, resolve_cell, resolve_task
from pipeline.core.io import atomic_write_json

#: four tuning-suite tasks spanning 4-16 states and 1-3 atoms (chosen from the suite listing, before any run)
TASKS = ["random-4-1-s2042843476", "random-9-2-s207383185", "random-12-3-s2141682498", "random-16-1-s605502783"]
SEED = 0
#: four configurations per method
LATMOS_GRID = [(hf, ep) for hf in (4, 8) for ep in (40, 80)]
ALERGIA_EPS = [0.01, 0.05, 0.5, 1.5]
#: ranks stay below the Hankel matrix's smaller dimension (rank factor 4 fails on a 16-state 1-atom task: 64 > 51)
SPECTRAL_RANK_FACTORS = [0.5, 1, 1.5, 2]
#: the backbones tuned. The SSM is left out for compute: one of its cells took 68.5 s against 19.8 s
#: (GRU) and 21.6 s (attention) at the same settings (random-9-2, factor 4, 80 epochs), and the whole
#: study had about one CPU core for 100 minutes (docs/automata_tuning.md#protocol-v1)
BACKBONE_ORDER = ["gru", "attention"]


def main(out: str = "runs/automata-tuning-v1") -> dict:
    torch.set_num_threads(1)
    p = load_protocol("v1")
    base_train, data = study_inputs(p, TASKS)
    out_p = Path(out)
    rows: list[dict] = []
    record_path = Path(__file__).with_name("tuning_v1.json")

    def save() -> None:
        atomic_write_json(record_path, {"protocol": "v1", "protocol_digest": protocol_digest(p), "tasks": TASKS,
                                        "seed": SEED, "variant": "base", "protocol_kind": "paper",
                                        "latmos_grid": LATMOS_GRID, "alergia_eps": ALERGIA_EPS,
                                        "spectral_rank_factors": SPECTRAL_RANK_FACTORS,
                                        "summary": summarise(rows), "rows": rows})

    # baselines: ALERGIA at each eps (a setting), Sp-Learn at each rank factor, RPNI
    for eps in ALERGIA_EPS:
        for task in TASKS:
            for method, cfg, r in baseline_rows(out_p, p, task, "base", eps, data, SPECTRAL_RANK_FACTORS,
                                                eps == ALERGIA_EPS[0]):
                rows.append({"method": method, "config": cfg, **_keep(r)})
    save()
    for bb in BACKBONE_ORDER:
        for hf, ep in LATMOS_GRID:
            for task in TASKS:
                cs, dfa = resolve_cell(task, "base", bb, hf, SEED, "paper", data=data,
                                       train={**base_train, "epochs": ep}, settings=p.settings)
                cid = short_id(cell_id("cell", task=task, backbone=bb, hf=hf, epochs=ep, spec=cs.digest()[:16]))
                row = latmos_row(out_p, cid, cs, dfa, f"{bb} hf={hf} ep={ep} {task}")
                rows.append({"method": f"latmos-{bb}", "config": f"hidden_factor={hf:g},epochs={ep}", **row})
                save()
    save()
    return summarise(rows)


def study_inputs(p, tasks: list[str], also_tuning: tuple[str, ...] = ()) -> tuple[dict, dict]:
    """Protocol ``p``'s training overrides and data sizes for a tuning study on ``tasks``, which must
    all be tuning tasks: of ``p``'s tuning suite or ``also_tuning`` (tasks declared tuning data)."""
    suite = protocol_suites(p)["tuning"]
    assert all(t in suite.names() or t in also_tuning for t in tasks), "a task is in no tuning set"
    base_train = {k: v for k, v in vars(p.latmos.train).items() if v is not None}
    return base_train, {"n_train": p.data.n_train, "n_test": p.data.n_test, "max_len": p.data.max_len}


def latmos_row(out_p: Path, cid: str, cs, dfa, label: str) -> dict:
    """LATMOS cell ``cs`` (cached under ``out_p`` as ``cid``) as a record row; prints ``label`` and its result."""
    t0 = time.perf_counter()
    r = cached(out_p, cid, lambda: run_spec(cs, dfa), spec=cs.to_dict())
    print(f"{label}: acc {r['accuracy']:.3f} train {r['train_seconds']:.1f}s (lookup {time.perf_counter() - t0:.1f}s)",
          flush=True)
    return {**_keep(r), "epochs_run": r["epochs"], "stopped": r["stopped"], "final_loss": r["final_loss"]}


def baseline_rows(out_p: Path, p, task: str, variant: str, eps: float, data: dict, rank_factors: list[float],
                  with_others: bool, variant_in_id: bool = False, seed: int = SEED) -> list[tuple[str, str, dict]]:
    """One tuning task's baselines cell at ALERGIA tolerance ``eps`` (cached under ``out_p``), as
    (method, configuration, row) for run seed ``seed``: ALERGIA's row, and with ``with_others`` Sp-Learn's (one per rank
    factor) and RPNI's, which do not depend on ``eps``. ``variant_in_id``: the variant is part of the
    cell's file name (v1's study ran base only and left it out)."""
    st = dataclasses.replace(p.settings, alergia_eps=eps, spectral_basis=p.baselines.spectral_basis)
    cs, _ = resolve_baselines(task, variant, seed, "paper", tuple(rank_factors), data=data,
                              methods=("alergia", "spectral", "rpni"), settings=st)
    id_kw = {"variant": variant} if variant_in_id else {}
    cid = short_id(cell_id("baselines", task=task, eps=eps, **id_kw, spec=cs.digest()[:16]))
    got = cached(out_p, cid, lambda: {"spec": cs.to_dict(), "rows": run_baselines_spec(cs, resolve_task(cs.task))},
                 spec=cs.to_dict())
    out = []
    for r in got["rows"]:
        if r["model"] == "alergia":
            out.append(("alergia", f"eps={eps}", r))
        elif with_others:
            out.append((r["model"], f"rank_factor={r['rank_factor']:g}" if r["model"] == "spectral" else "-", r))
    return out


def _keep(r: dict) -> dict:
    return {k: r.get(k) for k in ("task", "accuracy", "step_accuracy", "accuracy_unseen_prefix",
                                  "test_prefix_of_train", "train_seconds")}


def summarise(rows: list[dict], by: tuple[str, ...] = ("method", "config")) -> list[dict]:
    """Mean sequence accuracy (and mean train seconds) per group of rows (``by``: method and
    configuration) over the tasks."""
    out = []
    for key in dict.fromkeys(tuple(r[k] for k in by) for r in rows):
        rs = [r for r in rows if tuple(r[k] for k in by) == key]
        out.append({**dict(zip(by, key)), "n_tasks": len(rs),
                    "mean_accuracy": float(np.mean([r["accuracy"] for r in rs])),
                    "min_accuracy": float(np.min([r["accuracy"] for r in rs])),
                    "mean_train_seconds": float(np.mean([r["train_seconds"] or 0.0 for r in rs])),
                    "per_task": {r["task"]: round(r["accuracy"], 4) for r in rs}})
    return out


if __name__ == "__main__":
    for s in main(*sys.argv[1:]):
        print(f"{s['method']:18s} {s['config']:28s} mean {s['mean_accuracy']:.3f} min {s['min_accuracy']:.3f} "
              f"train {s['mean_train_seconds']:.1f}s  {s['per_task']}")
