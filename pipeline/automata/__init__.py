"""Automata benchmark (paper §V-A, Tables I and II): LATMOS vs ALERGIA, spectral learning and RPNI.

Modules:

* :mod:`~pipeline.automata.dfa` — complete DFAs over atomic propositions, the JSON task format,
  validation, liveness, minimisation, random DFAs, DOT export (aalpy-readable).
* :mod:`~pipeline.automata.ltlf` — LTLf formula → DFA with ``ltlf2dfa`` + the ``mona`` binary.
* :mod:`~pipeline.automata.data` — random walks, observation variants (base / noisy / novel), the two
  labelling protocols, negative synthesis for the positive-only protocol.
* :mod:`~pipeline.automata.train` — a small seeded PyTorch loop around :class:`pipeline.core.model.TaskModel`.
* :mod:`~pipeline.automata.baselines` — ALERGIA and RPNI (aalpy), spectral learning (scikit-splearn).
* :mod:`~pipeline.automata.extract` — DFA extraction from a trained model's latent states.
* :mod:`~pipeline.automata.settings` — the tuned constants, typed :class:`Settings`, the YAML presets
  (``presets/paper.yaml``, ``presets/quick.yaml``).
* :mod:`~pipeline.automata.decision` — decision thresholds and rules, the ``next`` walk posterior, metrics.
* :mod:`~pipeline.automata.spec` — a cell's resolved, frozen :class:`CellSpec` (its hash names the cell).
* :mod:`~pipeline.automata.cell` — one cell: LATMOS, extraction, guard distillation, the baselines.
* :mod:`~pipeline.automata.grid` — a preset's grid, the spec-checked cell cache, re-extraction.
* :mod:`~pipeline.automata.tables` — the Markdown tables and the plot.
* :mod:`~pipeline.automata.benchmark` — the public facade re-exporting the above.

The CLI (``latmos automata``) lives in :mod:`pipeline.cli.automata`; library code never imports it.
"""

from pipeline.automata.dfa import DFA, load_dfa, load_task, random_dfa, shipped_tasks

__all__ = ["DFA", "load_dfa", "load_task", "random_dfa", "shipped_tasks"]
