"""The benchmark protocol file: loading, its checks (one-line errors naming the key), the grid it
makes, and `latmos automata suite|run --protocol` (tiny cells: every run here trains a few words)."""

from __future__ import annotations

import json
import math
from importlib import resources

import pytest
import yaml

from pipeline.automata.protocol import (
    HELDOUT_MARKER,
    load_protocol,
    protocol_digest,
    protocol_preset,
    run_protocol,
)
from pipeline.core.errors import LatmosConfigError


def _v1() -> dict:
    return yaml.safe_load((resources.files("pipeline.automata") / "protocols" / "v1.yaml").read_text())


def _write(tmp_path, raw: dict, name: str = "p.yaml"):
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw))
    return path


def _tiny(n_heldout_states: int = 4) -> dict:
    """v1 cut down to tiny cells: one backbone, one epoch, 24 words, paper protocol base only."""
    raw = _v1()
    raw["seeds"] = [0]
    raw["data"] = {"n_train": 24, "n_test": 24, "max_len": 5, "variants": [], "positive": False}
    raw["latmos"].update(backbones=["gru"], recommended="gru", hidden_factor=1, scope={},
                         train={"epochs": 1, "max_seconds": math.inf})
    raw["baselines"]["methods"] = ["alergia", "rpni"]
    raw["suites"] = {"tuning": {"seed": 5, "n_random": 2, "n_patterns": 0, "max_states": 4},
                     "heldout": {"seed": 6, "n_random": 30, "n_patterns": 0, "max_states": n_heldout_states}}
    return raw


def test_v1_loads_with_epoch_budgets_and_a_stable_digest():
    p = load_protocol("v1")
    assert p.version == 1 and p.latmos.recommended in p.latmos.backbones
    assert protocol_digest(p) == protocol_digest(load_protocol("v1"))
    for train in (p.latmos.train, p.settings.positive_train, p.settings.next_train):
        assert train.epochs >= 1 and math.isinf(train.max_seconds)
    preset = protocol_preset(p, ["random-5-2-s0"])
    assert preset.settings.alergia_eps == p.baselines.alergia_eps and preset.backbones == p.latmos.backbones
    assert preset.positive_tasks == (["random-5-2-s0"] if p.data.positive else [])
    # the recommended backbone runs base on every task of a suite (scope 0 = every task)
    assert p.latmos.scope["base"][p.latmos.recommended] == 0


def test_v1_keeps_the_digest_and_suites_of_its_held_out_run():
    """Schema keys added after v1 (named patterns, grammars) leave v1's digest and draw as recorded."""
    from pathlib import Path

    from pipeline.automata.ltlf import mona_available
    from pipeline.automata.protocol import protocol_suites

    run = json.loads((Path(__file__).parents[2] / "results/automata/heldout_v1_results.json").read_text())
    p = load_protocol("v1")
    assert protocol_digest(p) == run["protocol"]["digest"]
    if mona_available():
        assert protocol_suites(p)["heldout"].names() == [t["name"] for t in run["suite"]["tasks"]]


def test_digest_changes_with_any_setting(tmp_path):
    raw = _v1()
    raw["baselines"]["alergia_eps"] = 0.5
    assert protocol_digest(load_protocol(str(_write(tmp_path, raw)))) != protocol_digest(load_protocol("v1"))


@pytest.mark.parametrize("edit, key", [
    (lambda r: r["latmos"].update(hidden_size=3), "hidden_size"),                     # unknown key
    (lambda r: r.update(extra=1), "extra"),
    (lambda r: r["latmos"].pop("hidden_factor"), "hidden_factor"),                    # a missing learner setting
    (lambda r: r["baselines"].pop("alergia_eps"), "alergia_eps"),
    (lambda r: r["baselines"].pop("spectral_rank_factor"), "spectral_rank_factor"),
    (lambda r: r["suites"]["heldout"].update(seed=r["suites"]["tuning"]["seed"]), "heldout.seed"),  # seed reused
    (lambda r: r["latmos"]["train"].update(max_seconds=55.0), "train.max_seconds"),   # a wall-clock budget
    (lambda r: r["settings"]["positive_train"].update(max_seconds=600.0), "positive_train.max_seconds"),
    (lambda r: r["suites"]["heldout"].update(n_random=5), "heldout.n_random"),         # under 30 held-out tasks
    (lambda r: r["latmos"].update(backbones=["lstm"]), "backbones"),
    (lambda r: r["latmos"].pop("recommended"), "recommended"),                         # declared before the run
    (lambda r: r["latmos"].update(recommended="lstm"), "recommended"),
    (lambda r: r["data"].update(positive=True) or r["latmos"].update(positive_objectives=["accept", "next"]),
     "positive_objectives"),                                                          # one positive learner
    (lambda r: r["latmos"].update(scope={"noisy-0.3": {"gru": 0}}), "scope.noisy-0.3"),  # a variant not run
    (lambda r: r["latmos"].update(scope={"base": {"lstm": 3}}), "scope.base"),
    (lambda r: r["latmos"].update(scope={"base": {"gru": 0}}) or r["data"].update(variants=["noisy-0.1"]),
     "noisy-0.1"),                                                                    # a variant left unsaid
    (lambda r: r["latmos"]["scope"].update(positive={"gru": 2}), "scope.positive"),  # data.positive false
    (lambda r: r["suites"]["heldout"].update(grammars=["tomita-8"]), "grammars"),
    (lambda r: r["suites"]["heldout"].update(patterns=["pattern-absence"]), "patterns"),
    (lambda r: r["suites"]["heldout"].update(grammar=["tomita-1"]), "grammar"),      # an unknown key
    (lambda r: r["latmos"].update(variant_train={"noisy-0.3": {"epochs": 5}}), "variant_train.noisy-0.3"),
    (lambda r: r["latmos"].update(variant_train={"base": {"max_seconds": 30.0}}), "variant_train.base.max_seconds"),
])
def test_bad_protocol_is_one_line_naming_the_key(tmp_path, edit, key):
    raw = _v1()
    edit(raw)
    with pytest.raises(LatmosConfigError) as e:
        load_protocol(str(_write(tmp_path, raw)))
    msg = str(e.value)
    assert key in msg and "\n" not in msg and "p.yaml" in msg, msg


def test_scope_narrows_the_grid_to_the_first_tasks(tmp_path):
    """``latmos.scope``: a variant runs the backbones it names, each on the suite's first n tasks (0 = all)."""
    from pipeline.automata.grid import plan

    raw = _tiny()
    raw["data"]["variants"] = ["noisy-0.1"]
    raw["latmos"].update(backbones=["gru", "attention"], scope={"base": {"gru": 0, "attention": 1},
                                                                "noisy-0.1": {"gru": 2}})
    tasks = ["random-4-2-s0", "random-5-2-s1", "random-6-2-s2"]
    preset = protocol_preset(load_protocol(str(_write(tmp_path, raw))), tasks)
    assert preset.cell_tasks == {"base": {"gru": tasks, "attention": tasks[:1]}, "noisy-0.1": {"gru": tasks[:2]}}
    jobs = plan(preset.grid(), [0])
    cells = {(kw["variant"], kw["backbone"], kw["task"]) for kind, kw in jobs if kind == "cell"}
    assert cells == {("base", "gru", t) for t in tasks} | {("base", "attention", tasks[0])} | {
        ("noisy-0.1", "gru", t) for t in tasks[:2]}
    noisy_rows = [kw["task"] for kind, kw in jobs if kind == "baselines" and kw["variant"] == "noisy-0.1"]
    assert noisy_rows == tasks[:2]  # baselines where some LATMOS cell has that data
    assert sum(kind == "baselines" and kw["variant"] == "base" for kind, kw in jobs) == 3
    # scope.positive: the positive protocol for the backbones it names, on the first n tasks
    raw["data"]["positive"] = True
    raw["latmos"].update(positive_objectives=["next"])
    raw["latmos"]["scope"]["positive"] = {"gru": 2}
    jobs = plan(protocol_preset(load_protocol(str(_write(tmp_path, raw))), tasks).grid(), [0])
    pos = {(kw["backbone"], kw["task"]) for kind, kw in jobs if kind == "cell" and kw["protocol"] == "positive"}
    assert pos == {("gru", t) for t in tasks[:2]}
    # latmos.train is the paper protocol's budget (variant_train over it); positive cells keep settings.next_train
    from pipeline.automata.grid import resolve_job
    from pipeline.automata.settings import Settings

    raw["latmos"]["train"] = {"epochs": 7, "patience": 3, "max_seconds": math.inf}
    raw["latmos"]["variant_train"] = {"noisy-0.1": {"epochs": 5}}
    p = load_protocol(str(_write(tmp_path, raw)))
    g = protocol_preset(p, tasks).grid()
    specs = {(kw["protocol"], kw["variant"]): resolve_job(kind, kw, g["data"], g["variant_train"].get(kw["variant"], g["train"])
                                                          if kw["protocol"] == "paper" else g["train"], p.settings)
             for kind, kw in plan(g, [0]) if kind == "cell"}
    assert specs[("paper", "base")].train["epochs"] == 7 and specs[("paper", "noisy-0.1")].train["epochs"] == 5
    assert specs[("paper", "noisy-0.1")].train["patience"] == 3
    assert specs[("positive", "base")].train["epochs"] == Settings().next_train.epochs


def test_suite_verb_lists_and_saves(tmp_path, capsys):
    from pipeline.automata.dfa import load_dfa, load_task
    from pipeline.cli import main

    path = _write(tmp_path, _tiny())
    assert main(["automata", "suite", "--protocol", str(path), "--suite", "tuning", "--json"]) == 0
    got = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert len(got["tasks"]) == 2 and got["protocol_digest"] == protocol_digest(load_protocol(str(path)))
    assert main(["automata", "suite", "--protocol", str(path), "--suite", "tuning", "--out", str(tmp_path / "s")]) == 0
    name = got["tasks"][0]["name"]
    assert load_dfa(tmp_path / "s" / "tasks" / f"{name}.json").equivalent(load_task(name))


def test_heldout_run_is_marked_and_not_repeated(tmp_path, capsys):
    from pipeline.cli import main

    path = _write(tmp_path, _tiny())
    out = tmp_path / "heldout"
    first = run_protocol(str(path), "heldout", out, progress=False, only="task=" + _first_task(path, "heldout"))
    assert first["protocol"]["digest"] == protocol_digest(load_protocol(str(path)))
    assert first["missing_cells"] > 0 and any(c.get("model") == "rpni" for c in first["cells"])
    assert all("test_prefix_of_train" in c and "accuracy_unseen_prefix" in c for c in first["cells"])
    assert {c["model"] for c in first["cells"]} >= {"latmos-gru", "alergia", "rpni"}
    marker = json.loads((out / HELDOUT_MARKER).read_text())
    assert marker["complete"] is False  # a partial run (--only) may be resumed
    marker["complete"] = True  # as a finished run leaves it
    (out / HELDOUT_MARKER).write_text(json.dumps(marker))
    argv = ["automata", "run", "--protocol", str(path), "--suite", "heldout", "--out", str(out), "--no-progress",
            "--only", "task=" + _first_task(path, "heldout"), "--json"]
    try:
        rc = main(argv)
    except SystemExit as e:
        rc = e.code
    err = capsys.readouterr().err
    assert rc == 2 and "already run" in err and err.count("\n") == 1, err
    assert main([*argv, "--force"]) == 0  # the cells come from the cache
    marker = json.loads((out / HELDOUT_MARKER).read_text())
    assert marker["complete"] is True and marker["forced_reruns"] == 1  # a forced partial rerun unmarks nothing
    with pytest.raises(LatmosConfigError, match="already run"):
        run_protocol(str(path), "heldout", out, progress=False)
    # the same directory never takes another suite's results
    with pytest.raises(LatmosConfigError, match="holds the 'heldout' suite"):
        run_protocol(str(path), "tuning", out, progress=False)


def test_run_refuses_what_a_protocol_fixes(tmp_path, capsys):
    from pipeline.cli import main

    path = _write(tmp_path, _tiny())
    for extra, needle in ((["--epochs", "3"], "--epochs"), (["--seeds", "0-2"], "--seeds"), ([], "--suite")):
        argv = ["automata", "run", "--protocol", str(path), "--out", str(tmp_path / "o"), *extra]
        if extra:
            argv += ["--suite", "tuning"]
        try:
            rc = main(argv)
        except SystemExit as e:
            rc = e.code
        err = capsys.readouterr().err
        assert rc == 2 and needle in err and err.count("\n") == 1, err


def _first_task(path, suite: str) -> str:
    from pipeline.automata.protocol import protocol_suites

    return protocol_suites(load_protocol(str(path)))[suite].names()[0]


def test_v2_suites_hold_grammars_and_patterns_no_earlier_suite_held():
    """v2: the held-out suite has a new seed, the between/until patterns and Tomita 3, 5, 6, 7; tuning the rest."""
    from pipeline.automata.ltlf import mona_available
    from pipeline.automata.protocol import protocol_suites

    p = load_protocol("v2")
    assert p.latmos.recommended == "gru" and set(p.data.variants) == {"noisy-0.1", "novel", "novel-edge"}
    v1 = load_protocol("v1")
    assert p.suites.heldout.seed not in (v1.suites.tuning.seed, v1.suites.heldout.seed)
    s = protocol_suites(p)
    kinds = {name: [t.kind for t in s[name].tasks] for name in ("tuning", "heldout")}
    assert kinds["heldout"].count("random") == 30 and kinds["heldout"].count("grammar") == 4
    assert [t for t in s["heldout"].names() if t.startswith("tomita")] == ["tomita-3", "tomita-5", "tomita-6", "tomita-7"]
    assert not set(s["tuning"].names()) & set(s["heldout"].names())
    if mona_available():
        assert kinds["heldout"].count("pattern") == 10 and kinds["tuning"].count("pattern") == 15
        old = {t for t in protocol_suites(v1)["tuning"].names() + protocol_suites(v1)["heldout"].names()
               if t.startswith("pattern")}
        assert not old & set(s["heldout"].names())  # no held-out pattern was in a v1 suite
