"""The committed results: the tables rebuilt from results/automata/results.json are the committed ones,
byte for byte (cells of the old id scheme are read for the tables as they are)."""

from __future__ import annotations

from pathlib import Path

RESULTS = Path(__file__).resolve().parents[2] / "results" / "automata" / "results.json"


def test_committed_tables_reproduce_from_committed_cells(tmp_path):
    from pipeline.automata.tables import write_tables
    from pipeline.core.io import read_json

    res = read_json(RESULTS)
    tables = write_tables(res["cells"], res["spec"], tmp_path)
    assert set(tables) == set(res["tables"])
    for name, text in tables.items():
        assert text == res["tables"][name], name
        assert (tmp_path / f"{name}.md").read_text() == text
    assert (tmp_path / "accuracy_vs_hidden.png").stat().st_size > 0


def test_paper_preset_is_the_committed_grid():
    """The YAML preset, typed, is the grid the committed results were made with (value for value)."""
    from pipeline.automata.settings import PRESETS, load_preset
    from pipeline.core.io import read_json

    grid = read_json(RESULTS)["spec"]
    assert load_preset("paper").grid() == grid and list(PRESETS["paper"]) == list(grid)


def test_a_backbone_run_on_fewer_tasks_says_so():
    """A protocol's scope can run a backbone on some tasks only: its row then names how many."""
    from pipeline.automata.tables import table1

    spec = {"tasks": ["a", "b"], "backbones": ["gru", "attention"], "hidden_factors": [8], "rank_factors": [1]}
    cell = {"variant": "base", "protocol": "paper", "hidden_factor": 8, "seed": 0, "train_seconds": 1.0}
    cells = [{**cell, "task": "a", "model": "latmos-gru", "accuracy": 1.0},
             {**cell, "task": "b", "model": "latmos-gru", "accuracy": 0.5},
             {**cell, "task": "a", "model": "latmos-attention", "accuracy": 0.25}]
    lines = {line.split(" | ")[0]: line for line in table1(cells, spec).splitlines() if line.startswith("| LATMOS")}
    assert lines["| LATMOS (gru), hidden factor"].endswith("| 0.750 |")
    assert lines["| LATMOS (attention), hidden factor (1 of 2 tasks)"].endswith("| 0.250 |")
