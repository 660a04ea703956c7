"""notebooks/01_pipeline.ipynb runs top to bottom."""

from __future__ import annotations

import re

import pytest


@pytest.mark.slow
def test_pipeline_notebook_executes(run_notebook):
    text = run_notebook("01_pipeline.ipynb", timeout=600)
    assert "val top-1" in text and "deviation" in text
    nums = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\S+) val top-1 ([0-9.]+)$", text, re.M)}
    assert set(nums) == {"latent+segment", "single", "prev_mean"} and all(0.0 <= v <= 1.0 for v in nums.values())
    assert nums["single"] > 0.5  # most steps are not confusable: the single segment is far above chance
    acc = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+) +step accuracy ([0-9.]+)", text, re.M)}
    assert set(acc) == {"uniform", "scenario", "order", "skip", "repeat"} and acc["uniform"] > 0.6
    valid = {m.group(1): float(m.group(2)) for m in re.finditer(r"^(\w+) +kept +\d+ +synthesis-rule valid negatives ([0-9.]+)",
                                                                 text, re.M)}
    assert valid["uniform"] < 0.05 and all(0.0 <= v <= 1.0 for v in valid.values())
