"""LATMOS: Latent Automaton Task Model from Observation Sequences.

Layers, each importing only those before it:

* :mod:`pipeline.core` — the task model, encoders, backbones, negative synthesis, errors, I/O;
* :mod:`pipeline.egoexo` — the Ego-Exo4D readers, the segment store, the synthetic world;
* :mod:`pipeline.automata`, :mod:`pipeline.planning` — the automata benchmark and the DoorKey planner;
* :mod:`feature_extractors` (a sibling package) — segment features from precomputed windows or video;
* :mod:`pipeline.job` — the main job's stages (augment, train, keystep, evaluate, run);
* :mod:`pipeline.cli` — the ``latmos`` command line, a thin layer over these functions.
"""

__version__ = "0.1.0"
