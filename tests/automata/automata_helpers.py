"""Shared helpers of the automata tests (imported as a sibling module, as tests/features does)."""

from __future__ import annotations

import json

import numpy as np

from pipeline.automata.dfa import DFA

TINY_TRAIN = {"epochs": 30, "max_seconds": 15.0, "batch_size": 32, "lr": 1e-2}


def parity_dfa() -> DFA:
    """Accept iff p0 was true an odd number of times (2 states, 1 atom)."""
    return DFA(["p0"], np.array([[0, 1], [1, 0]]), 0, np.array([False, True]), "parity")


def write(tmp_path, obj, name="t.json"):
    p = tmp_path / name
    p.write_text(json.dumps(obj))
    return p


GOOD = {"name": "t", "atoms": ["a"], "initial": 0, "accepting": [1],
        "transitions": {"0": {"0": 0, "1": 1}, "1": {"0": 1, "1": 1}}}
