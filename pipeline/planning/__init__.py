"""MiniGrid DoorKey planning with a learned LATMOS task model (paper §III-C, §V-C).

* :mod:`.env` — the abstract task state read from a real ``MiniGrid-DoorKey-*`` env and a successor
  function that matches ``env.step``; BFS optimal plans; replay in the real env.
* :mod:`.observations` — LATMOS-x vectors and LATMOS-v bird's-eye RGB frames.
* :mod:`.demos` — positive demonstrations and LATMOS-rule negatives.
* :mod:`.train` — training a planner :class:`~pipeline.core.model.TaskModel`.
* :mod:`.astar` — model-guided A* with cached incremental latents, and the baseline heuristics.
* :mod:`.evaluate` — per-seed evaluation with replay and summaries.
* :mod:`.plots` — search efficiency per heuristic (Fig. 4) and the latent search tree (Fig. 5).

The CLI (``latmos plan train|eval``) lives in :mod:`pipeline.cli.plan`; nothing here imports it.
"""
