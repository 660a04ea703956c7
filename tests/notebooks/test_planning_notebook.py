"""The planning notebook runs end to end (tiny default settings) in the venv's python3 kernel."""

from __future__ import annotations

import os

import pytest


@pytest.mark.slow
def test_doorkey_notebook_executes(run_notebook, tmp_path, monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.delenv("LATMOS_NB_MODEL", raising=False)
    outputs = run_notebook("03_doorkey.ipynb", timeout=300)
    assert "mismatches vs env.step: 0" in outputs
    assert "LATMOS:" in outputs and "success" in outputs
    assert not os.listdir(tmp_path)  # the notebook writes nothing
