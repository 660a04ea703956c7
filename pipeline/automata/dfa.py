"""Complete DFAs over atomic propositions: the task file format, validation, analysis and export.

A task is a complete DFA whose input symbols are *valuations* of its atomic propositions. A
valuation is written as a bit string in atom order (``"101"`` = atom 0 true, atom 1 false, atom 2
true) and, inside the library, as the integer ``int(bits, 2)`` (atom 0 is the most significant
bit). The JSON file format::

    {"name": "ltl0", "formula": "(p0 U p1) & F p2", "atoms": ["p0", "p1", "p2"],
     "initial": 0, "accepting": [1],
     "transitions": {"0": {"000": 0, "100": 0, "010": 1, ...}, "1": {...}, ...}}

Every state maps every valuation (complete; add a sink where needed). :func:`load_dfa` rejects
incomplete maps, unknown states, keys of the wrong width and unreachable accepting sets with a
one-line :class:`~pipeline.core.errors.LatmosDataError` naming the state and key.
"""

from __future__ import annotations

import json
from collections import deque
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.errors import LatmosConfigError, LatmosDataError
from pipeline.core.io import atomic_write_json, atomic_write_text, read_json

__all__ = ["DFA", "load_dfa", "load_task", "shipped_tasks", "random_dfa", "valuation_bits", "TOMITA", "tomita_dfa"]

MAX_ATOMS = 12


def valuation_bits(n_atoms: int) -> np.ndarray:
    """``[2**n_atoms, n_atoms]`` float32 table: row ``v`` is the valuation vector of symbol ``v``."""
    idx = np.arange(2**n_atoms)[:, None]
    shifts = np.arange(n_atoms - 1, -1, -1)[None, :]
    return ((idx >> shifts) & 1).astype(np.float32)


@dataclass
class DFA:
    """A complete deterministic finite automaton over valuations of ``atoms``.

    Attributes:
        atoms: atomic proposition names (the bit order of valuations).
        delta: ``[n_states, 2**n_atoms]`` int transition table.
        initial: initial state index.
        accepting: ``[n_states]`` bool.
        name, formula: descriptive (``formula`` may be ``None``).
        state_names: the state keys of the source file (default ``"0".."n-1"``).
    """

    atoms: list[str]
    delta: np.ndarray
    initial: int
    accepting: np.ndarray
    name: str = "dfa"
    formula: str | None = None
    state_names: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.delta = np.asarray(self.delta, dtype=np.int64)
        self.accepting = np.asarray(self.accepting, dtype=bool)
        if not self.state_names:
            self.state_names = [str(i) for i in range(self.n_states)]

    # -- sizes ----------------------------------------------------------------------------
    @property
    def n_states(self) -> int:
        return int(self.delta.shape[0])

    @property
    def n_atoms(self) -> int:
        return len(self.atoms)

    @property
    def n_symbols(self) -> int:
        return int(self.delta.shape[1])

    def valuation_strings(self) -> list[str]:
        """Bit-string name of every symbol, index order."""
        return [format(v, f"0{self.n_atoms}b") if self.n_atoms else "" for v in range(self.n_symbols)]

    def symbol_vectors(self) -> np.ndarray:
        """``[n_symbols, n_atoms]`` valuation vectors (the observations of the benchmark)."""
        return valuation_bits(self.n_atoms)

    # -- running --------------------------------------------------------------------------
    def run(self, symbols: np.ndarray) -> np.ndarray:
        """States visited on ``symbols [N, T]`` (int, ``-1`` = padding): ``[N, T+1]``, column 0 = initial.

        Padding steps keep the state.
        """
        symbols = np.asarray(symbols, dtype=np.int64)
        n, t = symbols.shape
        states = np.empty((n, t + 1), dtype=np.int64)
        states[:, 0] = self.initial
        for i in range(t):
            s = symbols[:, i]
            nxt = self.delta[states[:, i], np.maximum(s, 0)]
            states[:, i + 1] = np.where(s >= 0, nxt, states[:, i])
        return states

    def taken(self, symbols: np.ndarray) -> np.ndarray:
        """``[n_states, n_symbols]`` bool: the (state, valuation) transitions that ``symbols [N, T]``
        (``-1`` = padding) take."""
        symbols = np.asarray(symbols, dtype=np.int64)
        mask = symbols >= 0
        seen = np.zeros(self.delta.shape, dtype=bool)
        seen[self.run(symbols)[:, :-1][mask], symbols[mask]] = True
        return seen

    def live_states(self) -> np.ndarray:
        """``[n_states]`` bool: an accepting state is reachable (in zero or more steps)."""
        live = self.accepting.copy()
        while True:
            new = live | live[self.delta].any(axis=1)
            if (new == live).all():
                return live
            live = new

    def prefix_labels(self, symbols: np.ndarray, kind: str = "accept") -> np.ndarray:
        """Label of every non-empty prefix, ``[N, T]`` bool (padding steps: False).

        Args:
            symbols: ``[N, T]`` int, ``-1`` = padding.
            kind: ``accept`` (the state after the prefix is accepting) or ``live`` (an accepting state
                is still reachable from it).
        """
        if kind not in ("accept", "live"):
            raise LatmosConfigError(f"label kind {kind!r}: choose accept or live")
        table = self.accepting if kind == "accept" else self.live_states()
        states = self.run(symbols)[:, 1:]
        return table[states] & (np.asarray(symbols) >= 0)

    def reachable(self, allowed: np.ndarray | None = None) -> np.ndarray:
        """``[n_states]`` bool: reachable from the initial state (through the transitions that
        ``allowed [n_states, n_symbols]`` bool permits, if given)."""
        seen = np.zeros(self.n_states, dtype=bool)
        seen[self.initial] = True
        frontier = [self.initial]
        while frontier:
            nxt = np.unique(self.delta[frontier].ravel() if allowed is None else self.delta[frontier][allowed[frontier]])
            frontier = [int(s) for s in nxt if not seen[s]]
            seen[frontier] = True
        return seen

    # -- transformations ------------------------------------------------------------------
    def minimize(self) -> DFA:
        """The minimal equivalent DFA (unreachable states dropped, Moore partition refinement).

        States are numbered in breadth-first order from the initial state, so equal languages give
        equal tables.
        """
        keep = np.flatnonzero(self.reachable())
        remap = -np.ones(self.n_states, dtype=np.int64)
        remap[keep] = np.arange(len(keep))
        delta = remap[self.delta[keep]]
        acc = self.accepting[keep]
        cls = acc.astype(np.int64)
        n_cls = len(np.unique(cls))
        while True:
            sig = np.concatenate([cls[:, None], cls[delta]], axis=1)
            _, new = np.unique(sig, axis=0, return_inverse=True)
            new = new.ravel()
            n_new = int(new.max()) + 1
            if n_new == n_cls:
                cls = new
                break
            cls, n_cls = new, n_new
        init = int(cls[remap[self.initial]])
        # class representatives, then BFS renumbering
        rep = np.zeros(n_cls, dtype=np.int64)
        rep[cls] = np.arange(len(cls))
        cdelta = cls[delta[rep]]
        cacc = acc[rep]
        order, pos = [init], {init: 0}
        q = deque([init])
        while q:
            c = q.popleft()
            for d in cdelta[c]:
                d = int(d)
                if d not in pos:
                    pos[d] = len(order)
                    order.append(d)
                    q.append(d)
        perm = np.array([pos[c] for c in range(n_cls)])
        new_delta = perm[cdelta[order]]
        return DFA(list(self.atoms), new_delta, 0, cacc[order], self.name, self.formula)

    def prefix_closed(self) -> DFA:
        """The minimal DFA that accepts a non-empty word iff this one accepts it and every non-empty
        prefix of it (a liveness language: once rejected, rejected for good).

        Rejecting states lead to a fresh rejecting sink; a fresh initial state with the old initial
        state's label and transitions keeps the empty word's label as it is.
        """
        n = self.n_states
        sink, init = n, n + 1
        delta = np.concatenate([self.delta, np.full((1, self.n_symbols), sink), self.delta[self.initial][None]])
        delta[:n][~self.accepting] = sink
        acc = np.concatenate([self.accepting, [False], [self.accepting[self.initial]]])
        return DFA(list(self.atoms), delta, init, acc, self.name, self.formula).minimize()

    def equivalent(self, other: DFA) -> bool:
        """Same language (same atoms assumed)."""
        a, b = self.minimize(), other.minimize()
        return a.n_states == b.n_states and bool((a.delta == b.delta).all()) and bool(
            (a.accepting == b.accepting).all())

    # -- export ---------------------------------------------------------------------------
    def to_json_obj(self) -> dict[str, Any]:
        vals = self.valuation_strings()
        return {
            "name": self.name,
            "formula": self.formula,
            "atoms": list(self.atoms),
            "initial": self.initial,
            "accepting": [int(s) for s in np.flatnonzero(self.accepting)],
            "transitions": {str(s): {vals[v]: int(self.delta[s, v]) for v in range(self.n_symbols)}
                            for s in range(self.n_states)},
        }

    def save_json(self, path: str | Path) -> Path:
        return atomic_write_json(path, self.to_json_obj())

    def to_dot(self) -> str:
        """Graphviz DOT in the dialect ``aalpy.utils.load_automaton_from_file(path, 'dfa')`` reads.

        Input labels are ``v`` + the valuation bits (``v010``): aalpy turns all-digit labels into
        integers, which would lose leading zeros.
        """
        vals = self.valuation_strings()
        lines = ["digraph learnedModel {"]
        for s in range(self.n_states):
            shape = "doublecircle" if self.accepting[s] else "circle"
            lines.append(f's{s} [label="s{s}", shape={shape}];')
        for s in range(self.n_states):
            for v in range(self.n_symbols):
                lines.append(f's{s} -> s{int(self.delta[s, v])} [label="v{vals[v]}"];')
        lines.append('__start0 [label="", shape=none];')
        lines.append(f'__start0 -> s{self.initial} [label=""];')
        lines.append("}")
        return "\n".join(lines) + "\n"

    def save_dot(self, path: str | Path) -> Path:
        return atomic_write_text(path, self.to_dot())

    @staticmethod
    def from_json_obj(obj: Any, source: str = "<dfa>") -> DFA:
        """Validate and build a DFA from the JSON object of the task format (see module docstring)."""
        if not isinstance(obj, dict):
            raise LatmosDataError(f"{source}: a DFA file must hold a JSON object")
        for key in ("atoms", "initial", "accepting", "transitions"):
            if key not in obj:
                raise LatmosDataError(f"{source}: missing key {key!r}")
        atoms = obj["atoms"]
        if not isinstance(atoms, list) or not all(isinstance(a, str) and a for a in atoms):
            raise LatmosDataError(f"{source}: 'atoms' must be a list of non-empty strings")
        if len(set(atoms)) != len(atoms):
            raise LatmosDataError(f"{source}: 'atoms' has duplicates")
        if len(atoms) > MAX_ATOMS:
            raise LatmosDataError(f"{source}: {len(atoms)} atoms; at most {MAX_ATOMS} are supported")
        k = len(atoms)
        trans = obj["transitions"]
        if not isinstance(trans, dict) or not trans:
            raise LatmosDataError(f"{source}: 'transitions' must be a non-empty object state -> {{valuation: state}}")
        names = [str(s) for s in trans]
        index = {n: i for i, n in enumerate(names)}

        def state_ref(value: Any, where: str) -> int:
            key = str(value) if isinstance(value, (int, str)) and not isinstance(value, bool) else None
            if key is None or key not in index:
                raise LatmosDataError(f"{source}: {where} references unknown state {value!r}")
            return index[key]

        initial = state_ref(obj["initial"], "'initial'")
        if not isinstance(obj["accepting"], list):
            raise LatmosDataError(f"{source}: 'accepting' must be a list of states")
        accepting = np.zeros(len(names), dtype=bool)
        for s in obj["accepting"]:
            accepting[state_ref(s, "'accepting'")] = True
        delta = -np.ones((len(names), 2**k), dtype=np.int64)
        for name, row in trans.items():
            if not isinstance(row, dict):
                raise LatmosDataError(f"{source}: state {name!r}: transitions must be an object valuation -> state")
            for key, target in row.items():
                if len(key) != k or any(c not in "01" for c in key):
                    raise LatmosDataError(
                        f"{source}: state {name!r}, key {key!r}: valuation keys must be {k} bits (atoms {atoms})")
                delta[index[str(name)], int(key, 2) if k else 0] = state_ref(target, f"state {name!r}, key {key!r}")
        missing = np.argwhere(delta < 0)
        if len(missing):
            s, v = missing[0]
            key = format(int(v), f"0{k}b") if k else ""
            raise LatmosDataError(
                f"{source}: state {names[s]!r} has no transition for key {key!r} "
                f"({len(missing)} missing in all; the DFA must be complete, add a sink state)")
        dfa = DFA(list(atoms), delta, initial, accepting, str(obj.get("name") or Path(source).stem),
                  obj.get("formula"), names)
        reach = dfa.reachable()
        if not (reach & accepting).any():
            acc_names = [names[i] for i in np.flatnonzero(accepting)]
            raise LatmosDataError(
                f"{source}: no accepting state is reachable from initial state {names[initial]!r} "
                f"(accepting: {acc_names})")
        return dfa


def load_dfa(path: str | Path) -> DFA:
    """Read and validate a DFA JSON file (one-line :class:`LatmosDataError` on any problem)."""
    return DFA.from_json_obj(read_json(path), str(path))


def shipped_tasks() -> list[str]:
    """Names of the task DFAs shipped in ``pipeline/automata/tasks``."""
    root = resources.files("pipeline.automata") / "tasks"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".json"))


#: Tomita's seven grammars over {0, 1} (Tomita 1982; the regular-language benchmark of the RNN
#: extraction literature, e.g. Weiss et al. 2018): per grammar, the minimal complete DFA as
#: (transitions [state][symbol], accepting states), state 0 initial; symbol 1 is valuation p0 = 1
TOMITA: dict[int, tuple[str, list[list[int]], list[int]]] = {
    1: ("1*", [[1, 0], [1, 1]], [0]),
    2: ("(10)*", [[2, 1], [0, 2], [2, 2]], [0]),
    # no odd run of 1s directly followed by an odd run of 0s: 1 = odd 1s, 2 = odd 1s then odd 0s,
    # 3 = odd 1s then even 0s, 4 = sink
    3: ("no odd 1-run then odd 0-run", [[0, 1], [2, 0], [3, 4], [2, 1], [4, 4]], [0, 1, 3]),
    4: ("no 000", [[1, 0], [2, 0], [3, 0], [3, 3]], [0, 1, 2]),
    5: ("even 0s and even 1s", [[1, 2], [0, 3], [3, 0], [2, 1]], [0]),
    6: ("#0 - #1 = 0 mod 3", [[1, 2], [2, 0], [0, 1]], [0]),
    7: ("0*1*0*1*", [[0, 1], [2, 1], [2, 3], [4, 3], [4, 4]], [0, 1, 2, 3]),
}


def tomita_dfa(k: int) -> DFA:
    """Tomita grammar ``k`` (1..7) as a one-atom DFA named ``tomita-<k>``."""
    if k not in TOMITA:
        raise LatmosConfigError(f"task tomita-{k}: Tomita grammars are 1..7")
    formula, delta, acc = TOMITA[k]
    accepting = np.zeros(len(delta), dtype=bool)
    accepting[acc] = True
    return DFA(["p0"], np.array(delta), 0, accepting, f"tomita-{k}", formula)


def load_task(name: str) -> DFA:
    """A shipped task (``ltl0``, ``ltl1``, ``ltl2``), ``random-<states>[-<atoms>][-s<seed>]`` or
    ``tomita-<1..7>``."""
    if name.startswith("tomita-"):
        try:
            k = int(name[7:])
        except ValueError:
            raise LatmosConfigError(f"task {name!r}: write tomita-<1..7>, e.g. tomita-3") from None
        return tomita_dfa(k)
    if name.startswith("random-"):
        parts = name.split("-")[1:]
        try:
            n = int(parts[0])
            atoms = int(parts[1]) if len(parts) > 1 and not parts[1].startswith("s") else 2
            seed = next((int(p[1:]) for p in parts if p.startswith("s")), 0)
        except (ValueError, IndexError):
            raise LatmosConfigError(f"task {name!r}: write random-<states>[-<atoms>][-s<seed>], e.g. random-10-2-s0") from None
        return random_dfa(n, atoms, seed=seed)
    root = resources.files("pipeline.automata") / "tasks"
    f = root / f"{name}.json"
    if not f.is_file():
        raise LatmosConfigError(f"unknown task {name!r}; shipped: {shipped_tasks()}, or random-<states>-<atoms>-s<seed>")
    return DFA.from_json_obj(json.loads(f.read_text()), f"tasks/{name}.json")


def random_dfa(n_states: int, n_atoms: int = 2, seed: int = 0, n_accepting: int | None = None,
               sink: bool = True, max_tries: int = 1000) -> DFA:
    """A seeded random complete DFA that is minimal with exactly ``n_states`` states, all reachable.

    Args:
        n_states: number of states (including the sink when ``sink``).
        n_atoms: atomic propositions (``2**n_atoms`` symbols).
        seed: numpy seed; equal arguments give equal DFAs.
        n_accepting: accepting states (default ``max(1, n_states // 3)``).
        sink: the last state is a rejecting sink (so liveness is not trivial).
    """
    if n_states < 2 or n_atoms < 1 or n_atoms > MAX_ATOMS:
        raise LatmosConfigError(f"random DFA needs n_states >= 2 and 1 <= n_atoms <= {MAX_ATOMS}")
    rng = np.random.default_rng(seed)
    n_sym = 2**n_atoms
    n_acc = n_accepting or max(1, n_states // 3)
    live = n_states - 1 if sink else n_states
    if n_acc > live:
        raise LatmosConfigError(f"random DFA: {n_acc} accepting states do not fit {live} non-sink states")
    for _ in range(max_tries):
        delta = rng.integers(0, n_states, size=(n_states, n_sym))
        if sink:
            # keep the sink reachable but not dominant: each symbol goes to the sink with p = 1/n_sym/2
            to_sink = rng.random((n_states, n_sym)) < 0.5 / n_sym
            delta = np.where(to_sink, n_states - 1, rng.integers(0, live, size=(n_states, n_sym)))
            delta[n_states - 1] = n_states - 1
        acc = np.zeros(n_states, dtype=bool)
        acc[rng.choice(live, size=n_acc, replace=False)] = True
        dfa = DFA([f"p{i}" for i in range(n_atoms)], delta, 0, acc, f"random-{n_states}-{n_atoms}-s{seed}")
        if not dfa.reachable().all() or dfa.minimize().n_states != n_states:
            continue
        if sink and dfa.live_states().sum() != live:
            continue
        return dfa
    raise LatmosConfigError(f"no minimal random DFA with {n_states} states found in {max_tries} tries")
