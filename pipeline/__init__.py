"""LATMOS: Latent Automaton Task Model from Observation Sequences.

The library: model API (:mod:`pipeline.model`), Ego-Exo4D readers (:mod:`pipeline.egoexo`),
the segment-feature store (:mod:`pipeline.store`), negative synthesis (:mod:`pipeline.augment`),
training (:mod:`pipeline.train`), the frozen-backbone key-step head (:mod:`pipeline.keystep`),
evaluation and reporting (:mod:`pipeline.evaluate`, :mod:`pipeline.report`), the end-to-end job
(:mod:`pipeline.run`), the automata benchmark (:mod:`pipeline.automata`) and the MiniGrid planner
(:mod:`pipeline.planning`). The CLI (:mod:`pipeline.cli`) is a thin layer over these functions.
"""

__version__ = "0.1.0"
