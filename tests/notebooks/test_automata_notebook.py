"""notebooks/02_automata.ipynb runs top to bottom (tiny settings)."""

from __future__ import annotations

import re

import pytest


@pytest.mark.slow
def test_automata_notebook_executes(run_notebook):
    text = run_notebook("02_automata.ipynb", timeout=600)
    # the numbers, not just the lines: LATMOS learns the held-out task (protocol v2's first random DFA
    # of at most 4 states over 2 atoms), the extracted DFA agrees with the truth and aalpy reads it back
    latmos = float(re.search(r"LATMOS test: \{'accuracy': ([0-9.]+)", text).group(1))
    rpni = float(re.search(r"^rpni +accuracy ([0-9.]+)", text, re.M).group(1))
    agree = float(re.search(r"ground truth on the test set: \{'agreement': ([0-9.]+)", text).group(1))
    n_ext = int(re.search(r"^extracted (\d+) states", text, re.M).group(1))
    n_aalpy = int(re.search(r"aalpy loaded (\d+) states", text).group(1))
    assert latmos >= 0.95 and rpni >= 0.95 and agree >= 0.95 and n_aalpy == n_ext
    assert re.search(r"^random-\d+-2-s\d+ \| held-out suite, \d+ tasks", text, re.M)  # a held-out DFA
