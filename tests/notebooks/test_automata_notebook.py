"""notebooks/02_automata.ipynb runs top to bottom (tiny settings)."""

from __future__ import annotations

import re
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NB = Path(__file__).resolve().parents[2] / "notebooks" / "02_automata.ipynb"


@pytest.mark.slow
def test_automata_notebook_executes(tmp_path):
    nb = nbformat.read(NB, as_version=4)
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    text = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    # the numbers, not just the lines: LATMOS learns the task (1.000 on an idle 2-core box, 30 epochs,
    # no time cap reached), the extracted DFA agrees with the truth and aalpy reads every state back
    latmos = float(re.search(r"LATMOS test: \{'accuracy': ([0-9.]+)", text).group(1))
    rpni = float(re.search(r"^rpni +accuracy ([0-9.]+)", text, re.M).group(1))
    agree = float(re.search(r"ground truth on the test set: \{'agreement': ([0-9.]+)", text).group(1))
    n_ext = int(re.search(r"^extracted (\d+) states", text, re.M).group(1))
    n_aalpy = int(re.search(r"aalpy loaded (\d+) states", text).group(1))
    assert latmos >= 0.95 and rpni >= 0.95 and agree >= 0.95 and n_aalpy == n_ext
