"""Run a notebook of notebooks/ top to bottom in the venv's python3 kernel, in a scratch directory."""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOKS = Path(__file__).resolve().parents[2] / "notebooks"


@pytest.fixture
def run_notebook(tmp_path):
    """``run_notebook(name, timeout)`` executes ``notebooks/<name>`` with ``tmp_path`` as its working
    directory and returns the text its code cells printed."""

    def run(name: str, timeout: int = 600) -> str:
        nb = nbformat.read(NOTEBOOKS / name, as_version=4)
        NotebookClient(nb, timeout=timeout, kernel_name="python3",
                       resources={"metadata": {"path": str(tmp_path)}}).execute()
        return "".join(o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", []))

    return run
