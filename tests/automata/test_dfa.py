"""DFA file format and validation, shipped tasks, LTLf translation, random DFAs."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
from automata_helpers import GOOD, write

from pipeline.automata.dfa import load_dfa, load_task, random_dfa, shipped_tasks, valuation_bits
from pipeline.core.errors import LatmosConfigError, LatmosDataError


def test_dfa_file_roundtrip(tmp_path):
    d = load_dfa(write(tmp_path, GOOD))
    assert d.n_states == 2 and d.atoms == ["a"]
    d.save_json(tmp_path / "again.json")
    d2 = load_dfa(tmp_path / "again.json")
    assert d2.equivalent(d)
    assert d.prefix_labels(np.array([[0, 1, 0, -1]])).tolist() == [[False, True, True, False]]


@pytest.mark.parametrize("mutate, needle", [
    (lambda o: o["transitions"]["1"].pop("1"), "state '1' has no transition for key '1'"),
    (lambda o: o["transitions"]["0"].update({"1": 7}), "state '0', key '1' references unknown state 7"),
    (lambda o: o["transitions"]["0"].update({"01": 1}), "state '0', key '01': valuation keys must be 1 bits"),
    (lambda o: o.update({"accepting": [2]}), "'accepting' references unknown state 2"),
    (lambda o: o.update({"initial": 5}), "'initial' references unknown state 5"),
    (lambda o: o.pop("atoms"), "missing key 'atoms'"),
])
def test_dfa_file_errors_name_state_and_key(tmp_path, mutate, needle):
    obj = json.loads(json.dumps(GOOD))
    mutate(obj)
    with pytest.raises(LatmosDataError) as e:
        load_dfa(write(tmp_path, obj))
    msg = str(e.value)
    assert needle in msg and "\n" not in msg and "t.json" in msg


def test_dfa_unreachable_accepting_set(tmp_path):
    obj = {"atoms": ["a"], "initial": 0, "accepting": [1],
           "transitions": {"0": {"0": 0, "1": 0}, "1": {"0": 1, "1": 1}}}
    with pytest.raises(LatmosDataError, match="no accepting state is reachable from initial state '0'") as e:
        load_dfa(write(tmp_path, obj))
    assert "\n" not in str(e.value) and "t.json" in str(e.value)


def test_malformed_json_is_one_line(tmp_path):
    p = tmp_path / "bad.json"
    p.write_text("{not json")
    with pytest.raises(LatmosDataError, match="malformed JSON"):
        load_dfa(p)


def test_shipped_tasks_semantics():
    assert shipped_tasks() == ["ltl0", "ltl1", "ltl2"]
    d = load_task("ltl0")  # (p0 U p1) & GF p2 & GF p3, LTLf: p0 until p1, last step has p2 & p3
    assert d.atoms == ["p0", "p1", "p2", "p3"] and d.n_states == 4
    v = {s: i for i, s in enumerate(d.valuation_strings())}
    seq = np.array([[v["1000"], v["0100"], v["0011"], v["0000"]]])
    assert d.prefix_labels(seq).tolist() == [[False, False, True, False]]
    dead = np.array([[v["0011"], v["1111"]]])  # p0 U p1 violated at step 0: dead from there on
    assert d.prefix_labels(dead, "live").tolist() == [[False, False]]
    for name in shipped_tasks():
        t = load_task(name)
        assert t.minimize().n_states == t.n_states  # shipped minimal


@pytest.mark.skipif(shutil.which("mona") is None, reason="needs the mona binary (apt-get install mona)")
def test_ltlf_translation_matches_shipped_json():
    from pipeline.automata.ltlf import PAPER_FORMULAS, formula_to_dfa

    for name, f in PAPER_FORMULAS.items():
        assert formula_to_dfa(f).equivalent(load_task(name)), name
    # G p0 xor X p1 over finite traces: p0 p0 (no second step with p1 needed) -> G p0 true, X p1 false
    d = formula_to_dfa("G p0 xor X p1")
    v = {s: i for i, s in enumerate(d.valuation_strings())}
    assert d.prefix_labels(np.array([[v["10"], v["10"]]])).tolist() == [[True, True]]
    assert d.prefix_labels(np.array([[v["10"], v["11"]]])).tolist() == [[True, False]]  # both hold


def test_formula_without_mona_says_so(monkeypatch):
    from pipeline.automata import ltlf

    monkeypatch.setattr(ltlf.shutil, "which", lambda name: None)
    with pytest.raises(LatmosConfigError, match="'mona' binary is not on PATH"):
        ltlf.formula_to_dfa("F p0")


def test_formula_parse_error():
    from pipeline.automata.ltlf import to_ltlf2dfa_syntax

    assert to_ltlf2dfa_syntax("a xor b") == "!((a) <-> (b))"
    assert to_ltlf2dfa_syntax("a W b") == "(((a) U (b)) | G(a))"
    assert to_ltlf2dfa_syntax("G a xor X b") == "!((G(a)) <-> (X(b)))"  # unary binds tighter, as in Spot
    with pytest.raises(LatmosConfigError, match="formula"):
        to_ltlf2dfa_syntax("a & (b")


def test_random_dfa_seeded_minimal():
    a, b = random_dfa(10, 2, seed=3), random_dfa(10, 2, seed=3)
    assert (a.delta == b.delta).all() and (a.accepting == b.accepting).all()
    assert a.minimize().n_states == 10 and a.reachable().all()
    assert a.live_states().sum() == 9  # the sink is the only dead state
    assert not (random_dfa(10, 2, seed=4).delta == a.delta).all()


def test_valuation_bits_order():
    assert valuation_bits(2).tolist() == [[0, 0], [0, 1], [1, 0], [1, 1]]
