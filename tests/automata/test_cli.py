"""``latmos automata``: sub-verbs, errors, the deprecated flat form."""

from __future__ import annotations

import json

from automata_helpers import GOOD, write

from pipeline.automata.dfa import load_dfa


def test_cli_cell_json_and_errors(tmp_path, capsys):
    from pipeline.cli import main

    rc = main(["automata", "--task", "ltl1", "--variant", "noisy-0.1", "--backbone", "gru", "--hidden-factor", "1",
               "--seed", "0", "--n-train", "40", "--n-test", "20", "--max-len", "5", "--epochs", "1", "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("accuracy", "step_accuracy", "protocol", "n_train", "n_test", "train_seconds"):
        assert k in out
    bad = write(tmp_path, {**GOOD, "transitions": {"0": {"0": 0}, "1": {"0": 1, "1": 1}}})
    rc = main(["automata", "--task-file", str(bad), "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "state '0' has no transition for key '1'" in err and err.count("\n") == 1
    rc = main(["automata", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", "--backbone", "gru",
               "--hidden-factor", "1", "--n-train", "40", "--n-test", "20", "--max-len", "5", "--epochs", "1", "--json"])
    small = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    # ltl0 holds out 16 of its reachable (state, valuation) pairs at the default 0.25, 6 at 0.1
    assert rc == 0 and small["novel_frac"] == 0.1 and small["heldout_transitions"] == 6
    rc = main(["automata", "--task", "ltl0", "--variant", "novel", "--novel-frac", "0.1", "--model", "baselines",
               "--n-train", "40", "--n-test", "20", "--max-len", "5", "--json"])
    assert rc == 0 and {r["heldout_transitions"] for r in json.loads(capsys.readouterr().out)} == {6}
    for bad_args, msg in ((["--variant", "novel", "--novel-frac", "1.5"], "novel_frac 1.5: the held-out share"),
                          (["--variant", "novel", "--novel-frac", "0.01"], "novel_frac 0.01 holds out no transition of ltl0"),
                          (["--variant", "base", "--novel-frac", "0.1"], "--novel-frac applies to one cell"),
                          (["--seeds", "3"], "--seeds N (N >= 1) applies to --preset only"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--seeds", "0"], "--seeds N (N >= 1)"),
                          (["--model", "baselines", "--epochs", "3"], "--epochs and --max-seconds apply to LATMOS"),
                          (["--objective", "next"], "--objective applies to one cell with --protocol positive"),
                          (["--protocol", "positive", "--support-weight", "2"],
                           "--support-weight applies to one LATMOS cell with --objective next"),
                          (["--protocol", "positive", "--support-power", "2"],
                           "--support-power applies to one LATMOS cell with --objective next"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--train-max-len", "20"],
                           "--train-max-len applies to one cell"),
                          (["--rank-factor", "4"], "--rank-factor applies to one cell with --model baselines"),
                          (["--extract"], "--extract needs --out DIR"),
                          (["--extract", "--model", "baselines", "--out", str(tmp_path / "x")],
                           "--extract applies to one LATMOS cell, not to --model baselines"),
                          (["--save-task", str(tmp_path / "s.json"), "--extract", "--out", str(tmp_path / "x")],
                           "--save-task only writes the task"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--extract"],
                           "--extract applies to one cell; a preset"),
                          (["--protocol", "positive", "--distil"], "--distil applies to one LATMOS cell on the paper"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--distil"],
                           "--distil applies to one LATMOS cell on the paper"),
                          (["--model", "baselines", "--distil"], "--distil applies to one LATMOS cell on the paper"),
                          (["--save-task", str(tmp_path / "s.json"), "--distil"], "--save-task only writes the task"),
                          (["--preset", "quick", "--out", str(tmp_path / "q"), "--save-task", str(tmp_path / "s.json")],
                           "--save-task FILE needs --formula, --task or --task-file")):
        rc = main(["automata", "--task", "ltl0", *bad_args, "--json"])
        err = capsys.readouterr().err
        assert rc == 2 and msg in err and err.count("\n") == 1
    assert not (tmp_path / "q").exists() and not (tmp_path / "s.json").exists()
    # --save-task writes the task and stops, whatever its source (no cell is trained)
    rc = main(["automata", "--task", "ltl1", "--save-task", str(tmp_path / "ltl1.json"), "--json"])
    io = capsys.readouterr()
    assert rc == 0 and io.out == "" and "wrote" in io.err and load_dfa(tmp_path / "ltl1.json").n_states == 7
    rc = main(["automata", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--model", "baselines",
               "--n-train", "40", "--n-test", "20", "--max-len", "4", "--json"])
    assert rc == 0 and {r["model"] for r in json.loads(capsys.readouterr().out)} == {"alergia", "spectral", "rpni"}
    # --train-max-len reaches the cell (positive protocol default: 3 x --max-len)
    for extra, want in (([], 12), (["--train-max-len", "7"], 7)):
        rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--backbone", "gru", "--hidden-factor", "1",
                   "--n-train", "30", "--n-test", "20", "--max-len", "4", *extra, "--epochs", "1", "--json"])
        cell = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
        assert rc == 0 and cell["train_max_len"] == want == cell["data"]["train_max_len"] and cell["max_len"] == 4
    # --support-weight reaches a 'next' cell's training (0: plain cross-entropy)
    rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--objective", "next", "--backbone", "gru",
               "--hidden-factor", "1", "--n-train", "30", "--n-test", "20", "--max-len", "4", "--epochs", "1",
               "--support-weight", "0", "--support-power", "2", "--json"])
    cell = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert rc == 0 and cell["train_config"]["support_weight"] == 0.0 and cell["train_config"]["support_power"] == 2.0
    # the baselines on the 'next' learner's data (its longer walks: 6 x --max-len), tagged so
    rc = main(["automata", "--task", "ltl1", "--protocol", "positive", "--model", "baselines", "--objective", "next",
               "--n-train", "30", "--n-test", "20", "--max-len", "4", "--json"])
    rows = json.loads(capsys.readouterr().out)
    assert rc == 0 and {(r["objective"], r["train_max_len"]) for r in rows} == {("next", 24)}
    # a task whose every possible test sequence is a training one: an error, not accuracy 0 on 0 sequences
    rc = main(["automata", "--task-file", str(write(tmp_path, GOOD, "good.json")), "--n-train", "40",
               "--max-len", "1", "--epochs", "1", "--json"])
    err = capsys.readouterr().err
    assert rc == 2 and "t: no test sequence is left (all " in err and err.count("\n") == 1
