"""The planning notebook runs end to end (tiny default settings) in the venv's python3 kernel."""

from __future__ import annotations

import os
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[2] / "notebooks" / "03_doorkey.ipynb"


@pytest.mark.slow
def test_doorkey_notebook_executes(tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("LATMOS_NB_MODEL", raising=False)
    nb = nbformat.read(NOTEBOOK, as_version=4)
    NotebookClient(nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(tmp_path)}}).execute()
    outputs = "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))
    assert "mismatches vs env.step: 0" in outputs
    assert "LATMOS:" in outputs and "success" in outputs
    assert not os.listdir(tmp_path)  # the notebook writes nothing
