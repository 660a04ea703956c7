"""``latmos automata``: the sub-verbs run|cell|baselines|tasks, their errors, and the deprecated flat form."""

from __future__ import annotations

import json

import pytest
from automata_helpers import GOOD, write

from pipeline.automata.dfa import load_dfa

TINY = ["--n-train", "40", "--n-test", "20", "--max-len", "5"]


def _last_json(capsys):
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def _one_line_error(capsys, argv, needle):
    from pipeline.cli import main

    try:
        rc = main(argv)
    except SystemExit as e:  # a usage error (argparse): one line, exit 2
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and needle in err and err.count("\n") == 1, err


def test_cell_and_baselines_verbs(tmp_path, capsys):
    from pipeline.cli import main

    assert main(["automata", "cell", "--task", "ltl1", "--variant", "noisy-0.1", "--backbone", "gru",
                 "--hidden-factor", "1", "--seed", "0", *TINY, "--epochs", "1", "--json"]) == 0
    out = _last_json(capsys)
    for k in ("accuracy", "step_accuracy", "protocol", "n_train", "n_test", "train_seconds", "spec", "spec_digest"):
        assert k in out
    assert out["spec"]["train"]["epochs"] == 1 and out["spec"]["dropout"] == 0.1
    # ltl0 holds out 16 of its reachable (state, valuation) pairs at the default 0.25, 6 at 0.1
    assert main(["automata", "cell", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", "--backbone", "gru",
                 "--hidden-factor", "1", *TINY, "--epochs", "1", "--json"]) == 0
    small = _last_json(capsys)
    assert small["novel_frac"] == 0.1 and small["heldout_transitions"] == 6
    assert main(["automata", "baselines", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", *TINY,
                 "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["heldout_transitions"] for r in rows} == {6} and len({r["spec_digest"] for r in rows}) == 1
    # the paper's whole-edge split: the cell and the baselines name the same held-out edge
    assert main(["automata", "cell", "--task", "tomita-3", "--variant", "novel-edge", "--backbone", "gru",
                 "--hidden-factor", "1", *TINY, "--epochs", "1", "--json"]) == 0
    edge = _last_json(capsys)
    assert main(["automata", "baselines", "--task", "tomita-3", "--variant", "novel-edge", *TINY, "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {tuple(r["heldout_edge"]) for r in rows} == {tuple(edge["heldout_edge"])} and edge["heldout_transitions"] >= 1
    # --learner baselines on `cell` is the baselines verb
    assert main(["automata", "cell", "--learner", "baselines", "--task-file", str(write(tmp_path, GOOD, "good.json")),
                 "--n-train", "40", "--n-test", "20", "--max-len", "4", "--json"]) == 0
    assert {r["model"] for r in json.loads(capsys.readouterr().out)} == {"alergia", "spectral", "rpni"}
    # --train-max-len reaches the cell (positive protocol default: 3 x --max-len)
    for extra, want in (([], 12), (["--train-max-len", "7"], 7)):
        assert main(["automata", "cell", "--task", "ltl1", "--protocol", "positive", "--backbone", "gru",
                     "--hidden-factor", "1", "--n-train", "30", "--n-test", "20", "--max-len", "4", *extra,
                     "--epochs", "1", "--json"]) == 0
        cell = _last_json(capsys)
        assert cell["train_max_len"] == want == cell["data"]["train_max_len"] == cell["spec"]["data"]["train_max_len"]
    # --support-weight / --support-power reach a 'next' cell's training (0: plain cross-entropy)
    assert main(["automata", "cell", "--task", "ltl1", "--protocol", "positive", "--objective", "next", "--backbone",
                 "gru", "--hidden-factor", "1", "--n-train", "30", "--n-test", "20", "--max-len", "4", "--epochs", "1",
                 "--support-weight", "0", "--support-power", "2", "--json"]) == 0
    cell = _last_json(capsys)
    assert cell["train_config"]["support_weight"] == 0.0 and cell["spec"]["train"]["support_power"] == 2.0
    # the baselines on the 'next' learner's data (its longer walks: 6 x --max-len), tagged so
    assert main(["automata", "baselines", "--task", "ltl1", "--protocol", "positive", "--objective", "next",
                 "--n-train", "30", "--n-test", "20", "--max-len", "4", "--json"]) == 0
    assert {(r["objective"], r["train_max_len"]) for r in json.loads(capsys.readouterr().out)} == {("next", 24)}
    # --config: a preset's data / train / settings sections apply to one cell, --set overrides them
    assert main(["automata", "cell", "--task", "ltl1", "--backbone", "gru", "--hidden-factor", "1", "--config", "quick",
                 "--set", "data.n_train=30", "--set", "settings.noisy_dropout=0.2", "--variant", "noisy-0.1",
                 "--epochs", "1", "--json"]) == 0
    cell = _last_json(capsys)
    assert cell["spec"]["data"]["n_train"] == 30 and cell["spec"]["data"]["max_len"] == 8
    assert cell["spec"]["dropout"] == 0.2 and cell["spec"]["train"]["max_seconds"] == 10.0


def test_cli_errors_are_one_line(tmp_path, capsys):
    bad = write(tmp_path, {**GOOD, "transitions": {"0": {"0": 0}, "1": {"0": 1, "1": 1}}})
    cell = ["automata", "cell", "--task", "ltl0"]
    for argv, msg in (
            (["automata", "cell", "--task-file", str(bad), "--json"], "state '0' has no transition for key '1'"),
            ([*cell, "--variant", "novel", "--novel-frac", "1.5"], "novel_frac 1.5: the held-out share"),
            ([*cell, "--variant", "novel", "--novel-frac", "0.01"], "novel_frac 0.01 holds out no transition of ltl0"),
            ([*cell, "--novel-frac", "0.1"], "--novel-frac applies to --variant novel only"),
            ([*cell, "--learner", "baselines", "--epochs", "3"], "--epochs: LATMOS settings, not for --learner baselines"),
            ([*cell, "--objective", "next"], "objective 'next' is a positive-protocol learner"),
            ([*cell, "--protocol", "positive", "--support-weight", "2"], "support_weight is a term of the 'next' objective"),
            ([*cell, "--protocol", "positive", "--distil"], "distil trains on the extracted automaton"),
            ([*cell, "--set", "train.lr=1"], "--set needs --config"),
            ([*cell, "--config", "quick", "--set", "train.epochz=1"], "train.epochz: Key 'epochz' not in"),
            ([*cell, "--epochs", "0"], "--epochs: 0 is not >= 1"),
            (["automata", "cell", "--variant", "base"], "one of the arguments --task --task-file --formula is required"),
            (["automata", "run", "--out", str(tmp_path / "q")], "automata run: give --config paper|quick|PATH"),
            (["automata", "run", "--config", "quick", "--out", str(tmp_path / "q"), "--extract"],
             "unrecognized arguments: --extract"),
            (["automata", "run", "--config", "quick", "--out", str(tmp_path / "q"), "--seeds", "3-1"], "bad seed range"),
            (["automata", "run", "--config", "nope", "--out", str(tmp_path / "q")], "unknown config 'nope'"),
            (["automata", "run", "--config", "quick", "--out", str(tmp_path / "q"), "--only", "protocol=postive"],
             "--only protocol=postive: no cell of the quick preset matches"),
            (["automata", "tasks", "--task", "ltl1"], "go with --save FILE"),
            (["automata", "tasks", "--save", str(tmp_path / "s.json")], "--save FILE needs --formula, --task or --task-file"),
            (["automata", "baselines", "--task", "ltl0", "--extract"], "unrecognized arguments: --extract")):
        _one_line_error(capsys, argv, msg)
    assert not (tmp_path / "q").exists() and not (tmp_path / "s.json").exists()
    # a task whose every possible test sequence is a training one: an error, not accuracy 0 on 0 sequences
    _one_line_error(capsys, ["automata", "cell", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--n-train",
                             "40", "--max-len", "1", "--epochs", "1", "--json"], "t: no test sequence is left (all ")


def test_tasks_verb(tmp_path, capsys):
    from pipeline.cli import main

    assert main(["automata", "tasks"]) == 0
    assert capsys.readouterr().out.splitlines()[0].startswith("ltl0\t4 states")
    # --save writes the task and stops (no cell is trained)
    assert main(["automata", "tasks", "--task", "ltl1", "--save", str(tmp_path / "ltl1.json")]) == 0
    io = capsys.readouterr()
    assert io.out == "" and "wrote" in io.err and load_dfa(tmp_path / "ltl1.json").n_states == 7


def test_flat_form_is_rewritten_with_one_deprecation_line(tmp_path, capsys):
    from pipeline.cli import main
    from pipeline.cli.automata import legacy_argv

    assert legacy_argv(["--preset", "paper", "--seeds", "3", "--out", "X", "--only", "baselines_"]) == \
        ["run", "--config", "paper", "--seeds", "0-2", "--out", "X", "--only", "baselines_"]
    capsys.readouterr()
    assert legacy_argv(["--task", "ltl0", "--model", "baselines", "--rank-factor", "4"]) == \
        ["baselines", "--task", "ltl0", "--rank-factor", "4"]
    assert legacy_argv(["--list-tasks"]) == ["tasks"]
    assert legacy_argv(["--formula", "F a", "--save-task", "a.json"]) == ["tasks", "--formula", "F a", "--save", "a.json"]
    assert legacy_argv(["cell", "--task", "ltl0"]) == ["cell", "--task", "ltl0"]  # the new form passes unchanged
    capsys.readouterr()
    assert main(["automata", "--task", "ltl1", "--backbone", "gru", "--hidden-factor", "1", *TINY, "--epochs", "1",
                 "--json"]) == 0
    io = capsys.readouterr()
    assert json.loads(io.out.strip().splitlines()[-1])["model"] == "latmos-gru"
    assert io.err.count("deprecated") == 1 and "latmos automata cell" in io.err
    assert main(["automata", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--model", "baselines",
                 "--n-train", "40", "--n-test", "20", "--max-len", "4", "--json"]) == 0
    assert {r["model"] for r in json.loads(capsys.readouterr().out)} == {"alergia", "spectral", "rpni"}
    with pytest.raises(SystemExit):
        main(["automata", "--preset", "quick", "--out", str(tmp_path / "q"), "--extract"])
    err = capsys.readouterr().err
    assert "deprecated" in err and "unrecognized arguments: --extract" in err and not (tmp_path / "q").exists()


@pytest.mark.slow
def test_run_verb_caches_by_spec_and_takes_overrides(tmp_path, capsys):
    """`run --config quick`: tables, then a rerun reuses every cell; --epochs is part of every LATMOS spec."""
    from pipeline.cli import main

    out = tmp_path / "q"
    small = ["--set", "data.n_train=40", "--set", "data.n_test=20", "--set", "data.max_len=4", "--set", "train.epochs=1"]
    assert main(["automata", "run", "--config", "quick", "--out", str(out), "--no-progress", "--json", *small]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["missing_cells"] == 0 and res["seeds"] == [0] and "LATMOS (gru)" in res["tables"]["table1"]
    files = {f.name for f in (out / "cells").iterdir()}
    assert main(["automata", "run", "--config", "quick", "--out", str(out), "--cached-only", "--json", *small]) == 0
    assert json.loads(capsys.readouterr().out)["missing_cells"] == 0
    assert main(["automata", "run", "--config", "quick", "--out", str(out), "--cached-only", "--json", "--epochs", "2",
                 *small]) == 0
    # every LATMOS cell has another spec under --epochs 2 (missing), the baselines are the same cells
    n_latmos = sum(f.startswith("cell_") for f in files)
    assert json.loads(capsys.readouterr().out)["missing_cells"] == n_latmos > 0
    saved = json.loads((out / "results.json").read_text())
    assert saved["train_overrides"]["epochs"] == 2 and saved["settings"]["guard_max_depth"] == 2
