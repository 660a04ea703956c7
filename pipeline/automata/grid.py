"""The benchmark grid: plan a preset's cells, run them through a cache keyed by their resolved
specification, write ``results.json`` and the tables (:func:`run_benchmark`); redo the extraction
of cached cells from their saved models (:func:`reextract`).

A cached cell is ``DIR/cells/<id>.json``; the id is the readable ``key=value`` part of the plan
(what ``only`` matches) plus ``spec=<hash>``, the first 16 hex digits of the cell's
:meth:`CellSpec.digest <pipeline.automata.cell.CellSpec.digest>`. A cached file is reused only when
the spec stored in it has that same digest; otherwise the cell is recomputed. Cells written before
cell specs (ids without ``spec=``) are never matched.
"""

from __future__ import annotations

import dataclasses
import fnmatch
import hashlib
import json
import multiprocessing
import platform
import re
import time
import warnings
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

from pipeline.automata import settings as S
from pipeline.automata.cell import distil_guards, extract, run_baselines_spec, run_spec
from pipeline.automata.data import make_dataset
from pipeline.automata.spec import CellSpec, resolve_baselines, resolve_cell, resolve_task, task_digest
from pipeline.automata.tables import write_tables
from pipeline.core.config import config_digest
from pipeline.core.errors import LatmosConfigError
from pipeline.core.io import atomic_write_json, read_json

__all__ = ["MAX_CELL_ID", "cell_id", "short_id", "stored_spec", "cached", "plan", "resolve_job", "run_benchmark",
           "reextract"]

#: cell ids (file names) up to this long are used as they are
MAX_CELL_ID = 200


def cell_id(kind: str, **kw: Any) -> str:
    """``<kind>_<key>=<value>_...`` over the sorted keys, reduced to file-name characters."""
    raw = kind + "_" + "_".join(f"{k}={kw[k]}" for k in sorted(kw))
    return re.sub(r"[^A-Za-z0-9=._+-]+", "", raw.replace(", ", "+").replace("/", "-"))


def short_id(cid: str) -> str:
    """``cid``, or when it is longer than :data:`MAX_CELL_ID` its head and a digest of the whole (200
    characters): the keys are sorted, so a plain cut drops the fields at the end, and two cells that
    differ only there would share one cached file."""
    if len(cid) <= MAX_CELL_ID:
        return cid
    return cid[:MAX_CELL_ID - 20] + "_sha" + hashlib.sha256(cid.encode()).hexdigest()[:16]


def stored_spec(obj: Any) -> dict[str, Any] | None:
    """The spec a cached cell was made with: a LATMOS cell's ``spec``, a baselines file's ``spec``."""
    return obj.get("spec") if isinstance(obj, dict) else None


def cached(out: Path, cid: str, fn, force: bool = False, compute: bool = True, spec: dict[str, Any] | None = None):
    """The cell ``cid`` cached as ``out/cells/<cid>.json``, computed by ``fn`` (and written) when it
    is missing or unreadable, when ``force``, or when ``spec`` is given and the file's stored spec has
    another digest. With ``compute=False`` nothing is computed (``force`` is ignored) and a missing,
    unreadable or mismatched cell gives ``None``."""
    path = out / "cells" / f"{cid}.json"
    if path.is_file() and not (force and compute):
        try:
            got = json.loads(path.read_text())
        except json.JSONDecodeError:
            got = None
        if got is not None and (spec is None or (stored_spec(got) is not None
                                                 and config_digest(stored_spec(got)) == config_digest(spec))):
            return got
    if not compute:
        return None
    res = fn()
    atomic_write_json(path, res)
    return res


def plan(preset: dict[str, Any], seeds: list[int]) -> list[tuple[str, dict[str, Any]]]:
    """A preset grid's jobs: ``("baselines" | "cell", keyword arguments)``, seed by seed."""
    jobs: list[tuple[str, dict[str, Any]]] = []
    methods = tuple(preset.get("positive_baselines", S.BASELINE_METHODS))
    scope = preset.get("cell_tasks") or {}

    def runs(variant: str, backbone: str, task: str) -> bool:
        """Whether the paper-protocol cell runs: ``cell_tasks`` narrows a variant to the backbones it
        names, each on its listed tasks; a variant it does not name runs everywhere."""
        return variant not in scope or task in scope[variant].get(backbone, ())

    for seed in seeds:
        for task in preset["tasks"]:
            jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="paper",
                                           rank_factors=tuple(preset["rank_factors"]))))
            for v in preset["table2_variants"]:
                if any(runs(v, bb, task) for bb in preset["backbones"]):
                    jobs.append(("baselines", dict(task=task, variant=v, seed=seed, protocol="paper",
                                                   rank_factors=(preset["table2_rank_factor"],))))
            for bb in preset["backbones"]:
                for hf in preset["hidden_factors"] if runs("base", bb, task) else ():
                    jobs.append(("cell", dict(task=task, variant="base", backbone=bb, hidden_factor=hf, seed=seed,
                                              protocol="paper",
                                              extract=bool(preset["extract"]) and hf == max(preset["hidden_factors"]))))
                for v in [v for v in preset["table2_variants"] if runs(v, bb, task)]:
                    ext = bool(preset["extract"]) and bb in preset.get("table2_extract", {}).get(v, ())
                    distil = ext and bb in preset.get("table2_distil", {}).get(v, ())
                    jobs.append(("cell", dict(task=task, variant=v, backbone=bb,
                                              hidden_factor=preset["table2_hidden_factor"], seed=seed,
                                              protocol="paper", extract=ext, distil=distil)))
        for task in preset["positive_tasks"]:
            jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="positive",
                                           rank_factors=(preset["table2_rank_factor"],), methods=methods)))
            if "next" in preset.get("positive_objectives", ()):
                # the upper reference on the ``next`` cells' own data (longer walks, another test draw)
                jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="positive",
                                               rank_factors=(preset["table2_rank_factor"],), methods=("rpni",),
                                               objective="next")))
            for bb in preset["positive_backbones"]:
                for obj in preset.get("positive_objectives", ["accept"]):
                    jobs.append(("cell", dict(task=task, variant="base", backbone=bb,
                                              hidden_factor=preset["positive_hidden_factor"], seed=seed,
                                              protocol="positive", extract=bool(preset["extract"]), objective=obj)))
    return jobs


def resolve_job(kind: str, kw: dict[str, Any], data: dict[str, Any], train: dict[str, Any],
                settings: S.Settings) -> CellSpec:
    """A planned job's :class:`CellSpec` under the preset's data, training overrides and settings."""
    if kind == "cell":
        return resolve_cell(**kw, data=data, train=train, settings=settings)[0]
    return resolve_baselines(**kw, data=data, settings=settings)[0]


def _preset(preset: str | S.Preset | dict[str, Any], overrides: list[str] | None) -> tuple[str, S.Preset | None, dict]:
    if isinstance(preset, S.Preset):
        return "custom", preset, preset.grid()
    if isinstance(preset, dict):
        return "custom", None, preset
    p = S.load_preset(preset, overrides)
    name = preset if preset in S.preset_names() else Path(preset).stem
    return name, p, p.grid()


def run_benchmark(preset: str | S.Preset | dict[str, Any] = "quick", seeds: int | list[int] = 1,
                  out: str | Path = "automata-out", force: bool = False, progress: bool = True,
                  only: str | list[str] | None = None, train: dict[str, Any] | None = None,
                  cached_only: bool = False, overrides: list[str] | None = None, jobs: int = 1) -> dict[str, Any]:
    """Run a preset's grid and write the tables, ``results.json`` and the plot into ``out``.

    Args:
        preset: a packaged preset name (``paper``, ``quick``), a YAML path, a :class:`Preset`, or a
            dict shaped like :meth:`Preset.grid` (with the default :class:`Settings`).
        seeds: number of seeds (``0..n-1``) or explicit seeds.
        out: output directory (cells are cached under ``out/cells``).
        force: recompute cached cells.
        progress: show a progress bar.
        only: run only jobs whose readable id contains this substring (e.g. ``protocol=positive``); a
            comma-separated string requires all its parts; a list means any of its entries. The
            tables and ``results.json`` still cover the whole preset: the other jobs are read from
            the cache (as ``cached_only``), and those not there are counted as missing.
        train: extra :class:`TrainConfig` overrides for every LATMOS cell (part of each cell's spec).
        cached_only: compute nothing; build the tables from the cells already in ``out/cells``
            (missing cells are counted in ``results.json["missing_cells"]``).
        overrides: ``--set`` overrides of a named or YAML preset (``train.epochs=5``).
        jobs: cells computed side by side in this many worker processes (each cell trains on one
            torch thread, as in a serial run, so the results are the same); 1 = in this process.

    Returns:
        The ``results.json`` object (``{"preset", "seeds", "spec", "settings", "cells": [...], "tables": {...}}``).
    """
    name, typed, spec = _preset(preset, overrides)
    settings = typed.settings if typed is not None else S.Settings()
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    out = Path(out)
    data_kw = S.overrides(spec.get("data", {}))
    train_kw = {**S.overrides(spec.get("train", {})), **S.overrides(train)}
    # a variant's own budget sits between the preset's ``train`` and the caller's ``train``
    per_variant = {v: {**S.overrides(spec.get("train", {})), **S.overrides(t), **S.overrides(train)}
                   for v, t in (spec.get("variant_train") or {}).items()}
    plan_jobs = plan(spec, seed_list)
    alts = ([only] if isinstance(only, str) else list(only)) if only else []
    if not isinstance(jobs, int) or isinstance(jobs, bool) or jobs < 1:
        raise LatmosConfigError(f"jobs {jobs!r}: a number of worker processes, >= 1")

    def chosen(kind: str, kw: dict[str, Any]) -> bool:
        return not alts or any(all(part in cell_id(kind, **kw) for part in alt.split(",")) for alt in alts)

    if alts and not any(chosen(kind, kw) for kind, kw in plan_jobs):
        raise LatmosConfigError(f"--only {' / '.join(alts)}: no cell of the {name} preset matches")
    resolved = [(kind, kw, resolve_job(kind, kw, data_kw, per_variant.get(kw["variant"], train_kw)
                                       if kind == "cell" and kw["protocol"] == "paper" else train_kw, settings))
                for kind, kw in plan_jobs]
    out.mkdir(parents=True, exist_ok=True)
    cells: list[dict[str, Any]] = []
    missing = 0
    from pipeline.core.progress import progress_bar

    t0 = time.perf_counter()
    ids = [short_id(cell_id(kind, **kw, spec=cs.digest()[:16])) for kind, kw, cs in resolved]
    # unselected cells (``only``) and ``cached_only`` runs are read from the cache, never computed
    compute = [chosen(kind, kw) and not cached_only for kind, kw, _ in resolved]
    done: dict[str, Any] = {}  # jobs > 1: the cells read from the cache before the workers start
    with progress_bar(len(plan_jobs), f"automata {name}", unit="cell", enable=progress) as bar:
        if jobs > 1:
            if not force:
                done = {cid: got for (_, _, cs), cid in zip(resolved, ids)
                        if (got := cached(out, cid, None, compute=False, spec=cs.to_dict())) is not None}
            todo = [(kind, cs, cid) for (kind, _, cs), cid, c in zip(resolved, ids, compute) if c and cid not in done]
            # the longest first (positive-protocol cells, then LATMOS cells), so no worker is left with one at the end
            todo.sort(key=lambda j: (j[1].protocol != "positive", j[0] != "cell"))
            bar.update(len(resolved) - len(todo))
            with ProcessPoolExecutor(jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
                for f in as_completed([pool.submit(_compute_cell, out, kind, cs, cid) for kind, cs, cid in todo]):
                    f.result()
                    bar.update(1)
        for (kind, _, cs), cid, c in zip(resolved, ids, compute):
            got = done[cid] if cid in done else cached(out, cid, _cell_fn(out, kind, cs, cid), force and jobs == 1,
                                                       compute=c, spec=cs.to_dict())
            if got is None:
                missing += 1
            else:
                cells.extend([got] if kind == "cell" else got["rows"])
            if jobs == 1:
                bar.update(1)
    tables = write_tables(cells, spec, out)
    result = {"preset": name, "seeds": seed_list, "spec": spec, "settings": dataclasses.asdict(settings),
              "train_overrides": train_kw, "wall_seconds": time.perf_counter() - t0,
              "machine": {"platform": platform.platform(), "processor": platform.processor()},
              "missing_cells": missing, "tables": tables, "cells": cells}
    atomic_write_json(out / "results.json", result)
    return result


def _cell_fn(out: Path, kind: str, cs: CellSpec, cid: str):
    """What computes cell ``cid``: a LATMOS cell (its model saved under ``out/models`` when it
    extracts) or a baselines cell."""
    if kind == "cell":
        d = out / "models" / cid
        return lambda: run_spec(cs, resolve_task(cs.task), out_dir=d if cs.extract else None)
    return lambda: {"spec": cs.to_dict(), "spec_digest": cs.digest(), "rows": run_baselines_spec(cs, resolve_task(cs.task))}


def _compute_cell(out: Path, kind: str, cs: CellSpec, cid: str) -> None:
    """A worker process of ``run_benchmark(jobs > 1)``: compute cell ``cid`` into the cache."""
    cached(out, cid, _cell_fn(out, kind, cs, cid), force=True, spec=cs.to_dict())


def reextract(out: str | Path, pattern: str = "*") -> int:
    """Redo the automaton extraction of every cached extraction cell from its saved model.

    Data are regenerated from the cell's spec (deterministic), so only the extraction changes (and
    a cell's guard distillation, redone from the saved model on the new extraction). Cells without
    a spec (made before cell specs) or whose task no longer resolves to the same automaton are left
    as they are, with a warning. ``pattern`` narrows the cells (a glob on the cell file's name).
    Returns the number of cells updated.
    """
    from pipeline.core.model import TaskModel

    out = Path(out)
    n = 0
    skipped: list[str] = []
    for path in sorted((out / "cells").glob("cell_*extract=True*.json")):
        if not fnmatch.fnmatch(path.stem, pattern):
            continue
        cell = read_json(path)
        model_dir = out / "models" / path.stem / "model"
        if "extraction" not in cell or not model_dir.is_dir():
            continue
        raw = cell.get("spec")
        if raw is None:
            skipped.append(path.stem)
            continue
        cs = CellSpec(**{**raw, **{k: tuple(raw[k]) for k in ("rank_factors", "methods", "symbolize_modes")
                                   if raw.get(k) is not None}})
        dfa = resolve_task(cs.task)
        if task_digest(dfa) != cs.task_digest:
            skipped.append(path.stem)
            continue
        bd = make_dataset(dfa, cs.variant, cs.protocol, seed=cs.seed, **cs.data)
        model = TaskModel.from_pretrained(model_dir)
        cell["extraction"], guarded = extract(model, dfa, bd, cs, model_dir.parent)
        if "distilled" in cell:  # taught by the old extraction: distil again from the same trained model
            cell["distilled"] = distil_guards(model, guarded, bd, cs.train_config(), cs.seed, model_dir.parent,
                                              cs.distil_walks)
        atomic_write_json(path, cell)
        n += 1
    if skipped:
        warnings.warn(f"reextract: {len(skipped)} cell(s) have no cell spec or another task than their spec's and "
                      f"were left as they are (rerun them): {', '.join(skipped[:3])}"
                      + (" ..." if len(skipped) > 3 else ""), stacklevel=2)
    return n
