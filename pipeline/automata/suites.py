"""The benchmark's task suites: a *tuning* suite (every setting is chosen on it) and a *held-out*
suite (run once per protocol version), drawn from seeds fixed in the protocol file.

A suite holds random minimal DFAs (each named ``random-<states>-<atoms>-s<seed>``, so the name
alone rebuilds it, :func:`~pipeline.automata.dfa.load_task`) and LTLf specification patterns (Dwyer,
Avrunin & Corbett, 1999: absence, existence, universality, precedence, response, each in the
global / before-``r`` / after-``q`` / between-``q``-and-``r`` / after-``q``-until-``r`` scope), named ``pattern-<kind>-<scope>`` and translated with
ltlf2dfa + mona (where mona is not installed the patterns are skipped and counted), and the grammar
benchmarks of the RNN extraction literature the protocol names (Tomita's seven, ``tomita-<k>``;
each grammar in one suite only). Every task is
checked: minimal, every state reachable, accepts and rejects some word; and no two tasks of the
two suites (nor a paper task) share a language (canonical form: the minimal DFA's table).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from functools import cache
from typing import Any

import numpy as np

from pipeline.automata.dfa import DFA, TOMITA, load_task, shipped_tasks
from pipeline.automata.ltlf import formula_to_dfa, mona_available
from pipeline.core.errors import LatmosConfigError

__all__ = ["PATTERNS", "DRAWN_PATTERNS", "SuiteDraw", "Suite", "SuiteTask", "pattern_dfa", "canonical", "check_task", "draw_suites"]

#: Dwyer et al.'s patterns in LTLf (Spot syntax); P = p, S = s, scope delimiters Q = q (after), R = r (before)
PATTERNS: dict[str, str] = {
    "absence-global": "G !p",
    "absence-before": "F r -> (!p U r)",
    "absence-after": "G(q -> G !p)",
    "existence-global": "F p",
    "existence-before": "!r W (p & !r)",
    "existence-after": "G !q | F(q & F p)",
    "universality-global": "G p",
    "universality-before": "F r -> (p U r)",
    "universality-after": "G(q -> G p)",
    "precedence-global": "!p W s",
    "precedence-before": "F r -> (!p U (s | r))",
    "precedence-after": "G !q | F(q & (!p W s))",
    "response-global": "G(p -> F s)",
    "response-before": "F r -> ((p -> (!r U (s & !r))) U r)",
    "response-after": "G(q -> G(p -> F s))",
    # the scopes between q and r, and after q until r (named by a protocol, never drawn by n_patterns)
    "absence-between": "G((q & !r & F r) -> (!p U r))",
    "absence-until": "G((q & !r) -> (!p W r))",
    "existence-between": "G((q & !r) -> (!r W (p & !r)))",
    "existence-until": "G((q & !r) -> (!r U (p & !r)))",
    "universality-between": "G((q & !r & F r) -> (p U r))",
    "universality-until": "G((q & !r) -> (p W r))",
    "precedence-between": "G((q & !r & F r) -> (!p U (s | r)))",
    "precedence-until": "G((q & !r) -> (!p W (s | r)))",
    "response-between": "G((q & !r & F r) -> ((p -> (!r U (s & !r))) U r))",
    "response-until": "G((q & !r) -> ((p -> (!r U (s & !r))) W r))",
}
#: the patterns ``n_patterns`` draws from (the global, before and after scopes; protocol v1's pool)
DRAWN_PATTERNS: list[str] = list(PATTERNS)[:15]


@dataclass(frozen=True)
class SuiteDraw:
    """How one suite is drawn: ``seed`` draws the random DFAs (``n_random`` of them, states and atoms
    uniform in the ranges) and ``n_patterns`` of :data:`DRAWN_PATTERNS` (see :func:`draw_suites`);
    ``patterns``: pattern tasks it holds besides, by name (``pattern-<kind>-<scope>``, any of
    :data:`PATTERNS`); ``grammars``: the grammar tasks it holds, by name (``tomita-<1..7>``)."""

    seed: int
    n_random: int
    n_patterns: int
    min_states: int = 3
    max_states: int = 16
    min_atoms: int = 1
    max_atoms: int = 3
    patterns: list[str] = field(default_factory=list)
    grammars: list[str] = field(default_factory=list)

    def validate(self) -> None:
        if self.seed < 0:
            raise LatmosConfigError("seed: must be >= 0")
        if self.n_random < 0 or self.n_patterns < 0:
            raise LatmosConfigError("n_random / n_patterns: must be >= 0")
        if not 3 <= self.min_states <= self.max_states:
            raise LatmosConfigError(f"min_states: need 3 <= min_states <= max_states, got {self.min_states}..{self.max_states}")
        if not 1 <= self.min_atoms <= self.max_atoms <= 3:
            raise LatmosConfigError(f"min_atoms: need 1 <= min_atoms <= max_atoms <= 3, got {self.min_atoms}..{self.max_atoms}")
        for key, names, known in (("grammars", self.grammars, [f"tomita-{k}" for k in TOMITA]),
                                  ("patterns", self.patterns, [f"pattern-{k}" for k in PATTERNS])):
            for g in names:
                if g not in known:
                    raise LatmosConfigError(f"{key}: {g!r} is not one of {', '.join(known)}")
            if len(set(names)) != len(names):
                raise LatmosConfigError(f"{key}: a task is named twice")


@dataclass(frozen=True)
class SuiteTask:
    name: str
    kind: str  # "random", "pattern" or "grammar"
    n_states: int
    n_atoms: int
    formula: str | None = None


@dataclass
class Suite:
    """A drawn suite: its tasks (names resolve with :func:`pipeline.automata.spec.resolve_task`),
    their automata, and the counted skips and rejected draws."""

    name: str
    tasks: list[SuiteTask]
    dfas: dict[str, DFA] = field(repr=False)
    skipped: dict[str, int] = field(default_factory=dict)

    def names(self) -> list[str]:
        return [t.name for t in self.tasks]

    def to_dict(self) -> dict[str, Any]:
        return {"suite": self.name, "skipped": dict(self.skipped),
                "tasks": [asdict(t) for t in self.tasks]}


@cache
def pattern_dfa(name: str) -> DFA:
    """The DFA of pattern task ``pattern-<kind>-<scope>`` (needs mona; translated once per process,
    the result is shared: do not modify it)."""
    key = name.removeprefix("pattern-")
    if key not in PATTERNS:
        raise LatmosConfigError(f"unknown pattern task {name!r}; patterns: {', '.join(PATTERNS)}")
    return formula_to_dfa(PATTERNS[key], name=name)


def canonical(dfa: DFA) -> bytes:
    """The language's canonical form: the minimal DFA's atoms, table and accepting states (BFS order)."""
    m = dfa.minimize()
    return b"|".join([",".join(m.atoms).encode(), m.delta.tobytes(), m.accepting.tobytes()])


def check_task(dfa: DFA) -> str | None:
    """Why ``dfa`` is not a valid suite task (None = valid): not minimal, a state unreachable, or it
    accepts every reachable word or none (valid means it accepts and rejects some word)."""
    if not dfa.reachable().all():
        return "unreachable state"
    if dfa.minimize().n_states != dfa.n_states:
        return "not minimal"
    if not dfa.accepting.any() or dfa.accepting.all():
        return "trivial (accepts every word or none)"
    return None


def _draw_random(draw: SuiteDraw, taken: set[bytes], skipped: dict[str, int]) -> list[tuple[SuiteTask, DFA]]:
    rng = np.random.default_rng([draw.seed, 0])
    out: list[tuple[SuiteTask, DFA]] = []
    tries = 0
    while len(out) < draw.n_random:
        tries += 1
        if tries > 100 * max(1, draw.n_random):
            raise LatmosConfigError(f"suite seed {draw.seed}: could not draw {draw.n_random} distinct random DFAs")
        n = int(rng.integers(draw.min_states, draw.max_states + 1))
        a = int(rng.integers(draw.min_atoms, draw.max_atoms + 1))
        s = int(rng.integers(0, 2**31 - 1))
        name = f"random-{n}-{a}-s{s}"
        try:
            dfa = load_task(name)
        except LatmosConfigError:  # no minimal DFA of that size from that seed
            skipped["random: no minimal DFA"] = skipped.get("random: no minimal DFA", 0) + 1
            continue
        key = canonical(dfa)
        if check_task(dfa) is not None or key in taken:
            skipped["random: invalid or duplicate"] = skipped.get("random: invalid or duplicate", 0) + 1
            continue
        taken.add(key)
        out.append((SuiteTask(name, "random", dfa.n_states, dfa.n_atoms), dfa))
    return out


def _named(kind: str, names: list[str], build, formula, taken: set[bytes],
           skipped: dict[str, int]) -> list[tuple[SuiteTask, DFA]]:
    """The named tasks of one kind (``build(name)`` their DFA, ``formula(name, dfa)`` their formula),
    each valid and of a language no earlier task has (else skipped and counted)."""
    out: list[tuple[SuiteTask, DFA]] = []
    for name in names:
        dfa = build(name)
        key = canonical(dfa)
        if check_task(dfa) is not None or key in taken:
            skipped[f"{kind}: invalid or duplicate"] = skipped.get(f"{kind}: invalid or duplicate", 0) + 1
            continue
        taken.add(key)
        out.append((SuiteTask(name, kind, dfa.n_states, dfa.n_atoms, formula(name, dfa)), dfa))
    return out


def _draw_patterns(names: list[str], taken: set[bytes], skipped: dict[str, int]) -> list[tuple[SuiteTask, DFA]]:
    if names and not mona_available():
        skipped["pattern: mona not installed"] = len(names)
        return []
    return _named("pattern", names, pattern_dfa, lambda n, _: PATTERNS[n.removeprefix("pattern-")], taken, skipped)


def _grammars(names: list[str], taken: set[bytes], skipped: dict[str, int]) -> list[tuple[SuiteTask, DFA]]:
    return _named("grammar", names, load_task, lambda _, d: d.formula, taken, skipped)


def draw_suites(tuning: SuiteDraw, heldout: SuiteDraw) -> dict[str, Suite]:
    """Draw both suites, tuning first; a held-out task never shares a language with a tuning task or
    a shipped (paper) task. The patterns are split between the suites by the two seeds: the list is
    shuffled with ``[tuning.seed, heldout.seed]``, tuning takes the first ``tuning.n_patterns``, held-out
    the next ``heldout.n_patterns``, then each suite's named ``patterns``; each suite's named grammars come last (their languages are
    reserved before any random draw). Equal draws give equal suites."""
    if tuning.seed == heldout.seed:
        raise LatmosConfigError(f"suites.heldout.seed: {heldout.seed} is also suites.tuning.seed")
    if tuning.n_patterns + heldout.n_patterns > len(DRAWN_PATTERNS):
        raise LatmosConfigError(f"suites: n_patterns {tuning.n_patterns} + {heldout.n_patterns} exceed the "
                                f"{len(DRAWN_PATTERNS)} patterns")
    both = sorted(set(tuning.grammars) & set(heldout.grammars))
    if both:
        raise LatmosConfigError(f"suites.heldout.grammars: {both[0]!r} is also in suites.tuning.grammars")
    order = list(DRAWN_PATTERNS)
    np.random.default_rng([tuning.seed, heldout.seed]).shuffle(order)
    drawn = {"tuning": [f"pattern-{p}" for p in order[:tuning.n_patterns]],
             "heldout": [f"pattern-{p}" for p in order[tuning.n_patterns:tuning.n_patterns + heldout.n_patterns]]}
    split = {"tuning": drawn["tuning"] + list(tuning.patterns), "heldout": drawn["heldout"] + list(heldout.patterns)}
    both = sorted(set(split["tuning"]) & set(split["heldout"]))
    if both:
        raise LatmosConfigError(f"suites.heldout.patterns: {both[0]!r} is also in the tuning suite")
    for name in ("tuning", "heldout"):
        twice = sorted(set(drawn[name]) & set(split[name][len(drawn[name]):]))
        if twice:
            raise LatmosConfigError(f"suites.{name}.patterns: {twice[0]!r} is also drawn by n_patterns")
    taken = {canonical(load_task(t)) for t in shipped_tasks()}
    # the named grammars first, so no random or pattern task of either suite takes their language
    skips: dict[str, dict[str, int]] = {"tuning": {}, "heldout": {}}
    grammars = {name: _grammars(list(draw.grammars), taken, skips[name])
                for name, draw in (("tuning", tuning), ("heldout", heldout))}
    suites: dict[str, Suite] = {}
    for name, draw in (("tuning", tuning), ("heldout", heldout)):
        skipped = skips[name]
        got = _draw_random(draw, taken, skipped)
        got += _draw_patterns(split[name], taken, skipped)
        got += grammars[name]
        suites[name] = Suite(name, [t for t, _ in got], {t.name: d for t, d in got}, skipped)
    return suites

