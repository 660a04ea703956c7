"""The automata benchmark's public face: one cell (:func:`run_cell`, :func:`run_baselines`) or a whole
preset (:func:`run_benchmark`), re-exported from the modules that hold them:

* :mod:`~pipeline.automata.settings` — the tuned constants, :class:`Settings`, the YAML presets;
* :mod:`~pipeline.automata.decision` — decision thresholds and rules, sequence metrics;
* :mod:`~pipeline.automata.spec` — a cell's resolved :class:`CellSpec`, its data settings;
* :mod:`~pipeline.automata.cell` — running a cell: LATMOS, extraction, distillation, the baselines;
* :mod:`~pipeline.automata.grid` — the preset grid, its spec-checked cache, re-extraction;
* :mod:`~pipeline.automata.tables` — the Markdown tables and the plot.

:func:`run_benchmark` runs a preset's grid, caches every finished cell as ``DIR/cells/<id>.json``
(a rerun with the same ``DIR`` reuses a cell only when its resolved spec is unchanged), and writes
``results.json``, ``table1.md`` (base), ``table2.md`` (noisy / novel), ``table_positive.md``
(positive-only vs RPNI), ``table_extraction.md`` and ``accuracy_vs_hidden.png``.
"""

from __future__ import annotations

from pipeline.automata.cell import (
    distil_guards,
    extraction_probes,
    positives,
    reference_sequences,
    run_baselines,
    run_cell,
)
from pipeline.automata.decision import NEXT_DECISION, POSITIVE_DECISION, decision_threshold, next_decision_p
from pipeline.automata.grid import MAX_CELL_ID, cached, cell_id, plan, reextract, run_benchmark, short_id
from pipeline.automata.settings import (
    BASELINE_METHODS,
    DEFAULTS,
    DISTIL_WALKS,
    EXTRACT_PROBES,
    GUARD_MAX_DEPTH,
    NEXT_DROPOUT,
    NEXT_PRIOR_STRENGTH,
    NEXT_RATIO,
    NEXT_TRAIN,
    NEXT_TRAIN_LEN_FACTOR,
    NOISY_DROPOUT,
    NOVEL_INPUT_NOISE,
    POSITIVE_OBJECTIVES,
    POSITIVE_THRESHOLD,
    POSITIVE_TRAIN,
    POSITIVE_TRAIN_LEN_FACTOR,
    POSITIVE_WALK_PREFIXES_LIVE,
    PRESETS,
    Preset,
    Settings,
    load_preset,
    preset_names,
)
from pipeline.automata.spec import CellSpec, cell_data, cell_data_kw, resolve_baselines, resolve_cell, resolve_task
from pipeline.automata.tables import write_tables

__all__ = ["run_cell", "run_baselines", "run_benchmark", "reextract", "write_tables", "resolve_task", "resolve_cell",
           "resolve_baselines", "CellSpec", "cell_data", "cell_data_kw", "positives", "extraction_probes",
           "reference_sequences", "distil_guards", "decision_threshold", "next_decision_p", "cached", "cell_id",
           "short_id", "plan", "MAX_CELL_ID", "PRESETS", "Preset", "Settings", "load_preset", "preset_names",
           "DEFAULTS", "BASELINE_METHODS", "DISTIL_WALKS", "EXTRACT_PROBES", "GUARD_MAX_DEPTH", "NEXT_DECISION",
           "NEXT_DROPOUT", "NEXT_PRIOR_STRENGTH", "NEXT_RATIO", "NEXT_TRAIN", "NEXT_TRAIN_LEN_FACTOR",
           "NOISY_DROPOUT", "NOVEL_INPUT_NOISE", "POSITIVE_DECISION", "POSITIVE_OBJECTIVES", "POSITIVE_THRESHOLD",
           "POSITIVE_TRAIN", "POSITIVE_TRAIN_LEN_FACTOR", "POSITIVE_WALK_PREFIXES_LIVE"]
