"""Suite drawing: disjoint by language, minimal, reachable, not trivial, determined by the seeds."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.automata import suites as SU
from pipeline.automata.dfa import load_task, shipped_tasks
from pipeline.automata.ltlf import mona_available
from pipeline.core.errors import LatmosConfigError

TUNING = SU.SuiteDraw(seed=11, n_random=8, n_patterns=0)
HELDOUT = SU.SuiteDraw(seed=12, n_random=12, n_patterns=0)


def _keys(suite):
    return {SU.canonical(d) for d in suite.dfas.values()}


def test_random_suites_are_valid_disjoint_and_seeded():
    a = SU.draw_suites(TUNING, HELDOUT)
    assert [len(a[s].tasks) for s in ("tuning", "heldout")] == [8, 12]
    for suite in a.values():
        assert len(_keys(suite)) == len(suite.tasks)  # no two tasks share a language
        for t in suite.tasks:
            d = suite.dfas[t.name]
            assert d.reachable().all() and d.minimize().n_states == d.n_states == t.n_states
            assert d.accepting.any() and not d.accepting.all()
            assert 3 <= t.n_states <= 16 and 1 <= t.n_atoms <= 3
            assert SU.canonical(load_task(t.name)) == SU.canonical(d)  # the name rebuilds the task
    assert not _keys(a["tuning"]) & _keys(a["heldout"])
    assert not {SU.canonical(load_task(t)) for t in shipped_tasks()} & (_keys(a["tuning"]) | _keys(a["heldout"]))
    b = SU.draw_suites(TUNING, HELDOUT)
    assert a["tuning"].names() == b["tuning"].names() and a["heldout"].names() == b["heldout"].names()
    c = SU.draw_suites(SU.SuiteDraw(seed=13, n_random=8, n_patterns=0), HELDOUT)
    assert c["tuning"].names() != a["tuning"].names()


def test_check_task_rejects_what_a_suite_must_not_hold():
    from pipeline.automata.dfa import DFA

    assert SU.check_task(DFA(["p"], [[1, 1], [1, 1]], 0, [True, True])) is not None          # accepts all
    assert SU.check_task(DFA(["p"], [[0, 0], [1, 1]], 0, [False, True])) == "unreachable state"
    assert SU.check_task(DFA(["p"], [[1, 1], [0, 0]], 0, [False, False])) is not None         # accepts none
    assert SU.check_task(DFA(["p"], [[1, 2], [1, 2], [1, 2]], 0, [False, True, True])) == "not minimal"
    assert SU.check_task(load_task("random-6-2-s0")) is None


def test_same_seed_for_both_suites_is_refused():
    with pytest.raises(LatmosConfigError, match="heldout.seed"):
        SU.draw_suites(TUNING, SU.SuiteDraw(seed=TUNING.seed, n_random=1, n_patterns=0))


def test_patterns_are_skipped_and_counted_without_mona(monkeypatch):
    monkeypatch.setattr(SU, "mona_available", lambda: False)
    s = SU.draw_suites(SU.SuiteDraw(seed=1, n_random=1, n_patterns=3), SU.SuiteDraw(seed=2, n_random=1, n_patterns=4))
    assert s["tuning"].skipped == {"pattern: mona not installed": 3}
    assert s["heldout"].skipped == {"pattern: mona not installed": 4} and len(s["heldout"].tasks) == 1


@pytest.mark.skipif(not mona_available(), reason="mona is not installed")
def test_pattern_suites_split_the_patterns_disjointly():
    from pipeline.automata.spec import resolve_task

    s = SU.draw_suites(SU.SuiteDraw(seed=1, n_random=0, n_patterns=7), SU.SuiteDraw(seed=2, n_random=0, n_patterns=8))
    tune, held = s["tuning"], s["heldout"]
    assert not set(tune.names()) & set(held.names()) and not _keys(tune) & _keys(held)
    assert len(tune.tasks) + len(held.tasks) + sum(tune.skipped.values()) + sum(held.skipped.values()) == 15
    for t in tune.tasks + held.tasks:
        assert t.kind == "pattern" and t.formula == SU.PATTERNS[t.name.removeprefix("pattern-")]
        assert SU.check_task(resolve_task(t.name)) is None


def test_v1_heldout_suite_has_at_least_30_tasks():
    from pipeline.automata.protocol import load_protocol, protocol_suites

    s = protocol_suites(load_protocol("v1"))
    assert len(s["heldout"].tasks) >= 30 and not _keys(s["tuning"]) & _keys(s["heldout"])


def test_prefix_overlap_and_accuracy_on_the_rest():
    import numpy as np

    from pipeline.automata.cell import overlap_metrics
    from pipeline.automata.data import make_dataset, prefix_of_any

    train = np.array([[0, 1, 2, -1], [3, 3, -1, -1]])
    test = np.array([[0, 1, -1], [0, 2, -1], [3, 3, -1], [0, 1, 2]])
    assert prefix_of_any(train, test).tolist() == [True, False, True, True]
    bd = make_dataset(load_task("random-6-2-s0"), "base", "paper", n_train=40, n_test=40, max_len=6, seed=0)
    truth = bd.test.labels > 0.5
    seen = prefix_of_any(bd.train.symbols, bd.test.symbols)
    assert 0 < seen.mean() < 1  # this draw has both kinds
    wrong = truth.copy()
    wrong[~seen, 0] = ~wrong[~seen, 0]  # wrong on every test sequence the training walks do not cover
    m = overlap_metrics(wrong, bd.train.symbols, bd)
    assert m["test_prefix_of_train"] == seen.mean() and m["n_test_unseen_prefix"] == int((~seen).sum())
    assert m["accuracy_unseen_prefix"] == 0.0
    assert overlap_metrics(truth, bd.train.symbols, bd)["accuracy_unseen_prefix"] == 1.0


def _words(n_max):
    import itertools

    for n in range(n_max + 1):
        yield from itertools.product((0, 1), repeat=n)


def _tomita(k, w):
    """Tomita's languages written out independently of the DFAs (regular expressions and counts)."""
    import re

    s = "".join(map(str, w))
    if k == 3:
        runs = [(m.group()[0], len(m.group())) for m in re.finditer(r"0+|1+", s)]
        return not any(a[0] == "1" and a[1] % 2 and b[0] == "0" and b[1] % 2 for a, b in zip(runs, runs[1:]))
    if k == 5:
        return s.count("0") % 2 == 0 and s.count("1") % 2 == 0
    if k == 6:
        return (s.count("0") - s.count("1")) % 3 == 0
    return re.fullmatch({1: "1*", 2: "(10)*", 4: "(?!.*000).*", 7: "0*1*0*1*"}[k], s) is not None


@pytest.mark.parametrize("k", range(1, 8))
def test_tomita_grammars_are_their_languages_and_valid_tasks(k):
    d = load_task(f"tomita-{k}")
    assert SU.check_task(d) is None  # minimal, reachable, not trivial
    words = [w for w in _words(10) if w]
    width = max(map(len, words))
    sym = np.array([list(w) + [-1] * (width - len(w)) for w in words])
    ends = d.run(sym)[np.arange(len(words)), [len(w) for w in words]]
    assert [bool(d.accepting[e]) for e in ends] == [_tomita(k, w) for w in words]
    assert bool(d.accepting[d.initial]) == _tomita(k, ())


def test_grammars_join_their_suite_last_and_stay_in_one_suite():
    s = SU.draw_suites(SU.SuiteDraw(seed=11, n_random=3, n_patterns=0, grammars=["tomita-1", "tomita-4"]),
                       SU.SuiteDraw(seed=12, n_random=3, n_patterns=0, grammars=["tomita-3"]))
    assert s["tuning"].names()[-2:] == ["tomita-1", "tomita-4"] and s["heldout"].names()[-1] == "tomita-3"
    assert [t.kind for t in s["heldout"].tasks] == ["random"] * 3 + ["grammar"]
    with pytest.raises(LatmosConfigError, match="tomita-3"):
        SU.draw_suites(SU.SuiteDraw(seed=11, n_random=1, n_patterns=0, grammars=["tomita-3"]),
                       SU.SuiteDraw(seed=12, n_random=1, n_patterns=0, grammars=["tomita-3"]))
    with pytest.raises(LatmosConfigError, match="tomita-9"):
        SU.SuiteDraw(seed=1, n_random=1, n_patterns=0, grammars=["tomita-9"]).validate()


def test_named_patterns_are_checked_and_kept_out_of_the_other_suite():
    with pytest.raises(LatmosConfigError, match="pattern-nope"):
        SU.SuiteDraw(seed=1, n_random=1, n_patterns=0, patterns=["pattern-nope"]).validate()
    both = ["pattern-absence-between"]
    with pytest.raises(LatmosConfigError, match="absence-between"):
        SU.draw_suites(SU.SuiteDraw(seed=1, n_random=1, n_patterns=0, patterns=both),
                       SU.SuiteDraw(seed=2, n_random=1, n_patterns=0, patterns=both))
    drawn = SU.draw_suites(SU.SuiteDraw(seed=1, n_random=0, n_patterns=15), SU.SuiteDraw(seed=2, n_random=0, n_patterns=0))
    if not mona_available():
        return
    again = drawn["tuning"].names()[0]
    with pytest.raises(LatmosConfigError, match="also drawn"):
        SU.draw_suites(SU.SuiteDraw(seed=1, n_random=0, n_patterns=15, patterns=[again]),
                       SU.SuiteDraw(seed=2, n_random=0, n_patterns=0))
    s = SU.draw_suites(SU.SuiteDraw(seed=1, n_random=0, n_patterns=0),
                       SU.SuiteDraw(seed=2, n_random=0, n_patterns=0, patterns=["pattern-response-until"]))
    assert s["heldout"].names() == ["pattern-response-until"] and s["heldout"].tasks[0].n_atoms == 4
