"""LTLf formula → complete DFA, through ``ltlf2dfa`` (MONA program) and the ``mona`` binary.

Semantics: formulas are read over **finite traces** (LTLf, De Giacomo & Vardi 2013): ``X`` is the
strong next (a next position must exist), ``G``/``F`` range over the remaining positions of the
trace, ``a W b = (a U b) | G a``, ``a M b = b U (a & b)``. Spot, which the paper used, is not
installable here, and its Büchi automaton for the third formula is not even deterministic; LTLf
gives a DFA for every formula, and "accepting after prefix u" means "u, as a complete finite trace,
satisfies the formula" — exactly the per-prefix label the benchmark needs.

Formulas use Spot's syntax (``!``, ``&``, ``|``, ``xor``, ``->``, ``<->``, ``X F G U W R M``,
``1``/``0``/``true``/``false``); they are rewritten into ltlf2dfa's grammar (which lacks ``xor``,
``W`` and ``M`` and binds ``U`` differently), the MONA program is written to a private temporary
directory (ltlf2dfa's own ``to_dfa`` writes inside its package directory and silently returns a
1-state automaton when ``mona`` is missing) and MONA's transition table is parsed here.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pipeline.automata.dfa import DFA
from pipeline.core.errors import LatmosConfigError, LatmosDataError

__all__ = ["formula_to_dfa", "to_ltlf2dfa_syntax", "mona_available", "formula_atoms", "parse_mona_output",
           "PAPER_FORMULAS", "write_paper_tasks"]

_TOKEN = re.compile(r"\s*(<->|->|xor|[()!&|]|[A-Z]|[a-z][a-z0-9_]*|[01])")
_BINARY = [("<->", "->"), ("xor",), ("|",), ("&",), ("U", "W", "R", "M")]  # loosest first
_UNARY = ("!", "X", "F", "G")


def mona_available() -> bool:
    return shutil.which("mona") is not None


def _tokenize(formula: str) -> list[str]:
    pos, out = 0, []
    s = formula.strip()
    while pos < len(s):
        m = _TOKEN.match(s, pos)
        if not m:
            raise LatmosConfigError(f"formula {formula!r}: cannot read {s[pos:pos + 10]!r} at column {pos + 1}")
        out.append(m.group(1))
        pos = m.end()
        while pos < len(s) and s[pos].isspace():
            pos += 1
    return out


class _Parser:
    """Recursive descent over Spot-style LTL; returns nested tuples ``(op, args...)`` / atom strings."""

    def __init__(self, formula: str) -> None:
        self.formula = formula
        self.toks = _tokenize(formula)
        self.i = 0

    def peek(self) -> str | None:
        return self.toks[self.i] if self.i < len(self.toks) else None

    def take(self) -> str:
        tok = self.peek()
        if tok is None:
            raise LatmosConfigError(f"formula {self.formula!r}: ends too early")
        self.i += 1
        return tok

    def parse(self):
        tree = self.binary(0)
        if self.peek() is not None:
            raise LatmosConfigError(f"formula {self.formula!r}: unexpected {self.peek()!r}")
        return tree

    def binary(self, level: int):
        if level == len(_BINARY):
            return self.unary()
        left = self.binary(level + 1)
        ops = _BINARY[level]
        if self.peek() in ops:
            op = self.take()
            right = self.binary(level)  # right-associative
            return (op, left, right)
        return left

    def unary(self):
        tok = self.take()
        if tok in _UNARY:
            return (tok, self.unary())
        if tok == "(":
            inner = self.binary(0)
            if self.take() != ")":
                raise LatmosConfigError(f"formula {self.formula!r}: missing ')'")
            return inner
        if tok in ("1", "true"):
            return "true"
        if tok in ("0", "false"):
            return "false"
        if re.fullmatch(r"[a-z][a-z0-9_]*", tok):
            return tok
        raise LatmosConfigError(f"formula {self.formula!r}: unexpected {tok!r}")


def _emit(t) -> str:
    if isinstance(t, str):
        return t
    op = t[0]
    if op in _UNARY:
        return f"{op}({_emit(t[1])})"
    a, b = _emit(t[1]), _emit(t[2])
    if op == "xor":
        return f"!(({a}) <-> ({b}))"
    if op == "W":
        return f"((({a}) U ({b})) | G({a}))"
    if op == "M":
        return f"(({b}) U (({a}) & ({b})))"
    return f"(({a}) {op} ({b}))"


def _atoms_of(t, out: list[str]) -> list[str]:
    if isinstance(t, str):
        if t not in ("true", "false") and t not in out:
            out.append(t)
    else:
        for sub in t[1:]:
            _atoms_of(sub, out)
    return out


def formula_atoms(formula: str) -> list[str]:
    """Atomic propositions of ``formula`` sorted by name (``p0, p1, ...``)."""
    return sorted(_atoms_of(_Parser(formula).parse(), []))


def to_ltlf2dfa_syntax(formula: str) -> str:
    """Rewrite a Spot-syntax formula into ltlf2dfa's grammar (fully parenthesised)."""
    return _emit(_Parser(formula).parse())


def formula_to_dfa(formula: str, atoms: list[str] | None = None, name: str = "ltlf",
                   timeout_s: float = 60.0) -> DFA:
    """Translate an LTLf formula into a complete, minimal DFA.

    Args:
        formula: Spot-syntax LTL formula, read over finite traces.
        atoms: atom order of the valuations (default: the formula's atoms sorted); atoms the formula
            does not mention are don't-cares.
        name: the DFA's name.

    Raises:
        LatmosConfigError: ``mona`` is not on PATH (instead of returning a wrong automaton), the
            formula does not parse, or MONA fails.
    """
    if not mona_available():
        raise LatmosConfigError(
            f"formula {formula!r}: the 'mona' binary is not on PATH (apt-get install mona); "
            "without it ltlf2dfa returns a wrong 1-state automaton, so use a shipped task JSON instead")
    try:
        from ltlf2dfa.base import MonaProgram
        from ltlf2dfa.parser.ltlf import LTLfParser
    except ImportError:
        raise LatmosConfigError("formula translation needs the 'ltlf2dfa' package (pip install latmos[automata])") from None
    tree = _Parser(formula).parse()
    used = sorted(_atoms_of(tree, []))
    atoms = list(atoms) if atoms is not None else used
    unknown = [a for a in used if a not in atoms]
    if unknown:
        raise LatmosConfigError(f"formula {formula!r}: atoms {unknown} are not in the atom list {atoms}")
    try:
        parsed = LTLfParser()(_emit(tree))
    except Exception as e:  # lark raises many types
        raise LatmosConfigError(f"formula {formula!r}: ltlf2dfa cannot parse it ({type(e).__name__})") from None
    program = MonaProgram(parsed).mona_program()
    with tempfile.TemporaryDirectory(prefix="latmos-mona-") as d:
        path = Path(d) / "automaton.mona"
        path.write_text(program)
        try:
            proc = subprocess.run(["mona", "-q", "-u", "-w", str(path)], capture_output=True, text=True,
                                  timeout=timeout_s)
        except subprocess.TimeoutExpired:
            raise LatmosConfigError(f"formula {formula!r}: mona took longer than {timeout_s:.0f} s") from None
    return parse_mona_output(proc.stdout, atoms, formula=formula, name=name).minimize()


def parse_mona_output(text: str, atoms: list[str], formula: str | None = None, name: str = "ltlf") -> DFA:
    """Build a complete DFA from MONA's ``-w`` output (its dummy state 0 is skipped, state 1 is initial)."""
    k = len(atoms)
    if "Formula is unsatisfiable" in text:
        delta = np.zeros((1, 2**k), dtype=np.int64)
        return DFA(list(atoms), delta, 0, np.array([False]), name, formula)
    m_vars = re.search(r"DFA for formula with free variables:[ \t]*(.*?)\n", text)
    m_acc = re.search(r"Accepting states:[ \t]*(.*?)\n", text)
    m_n = re.search(r"Automaton has (\d+) states", text)
    if not (m_vars and m_acc and m_n):
        first = text.strip().splitlines()[:1]
        raise LatmosDataError(f"formula {formula!r}: unexpected mona output ({first[0] if first else 'empty'!r})")
    free = [v.lower() for v in m_vars.group(1).split()]
    col = {a: free.index(a) for a in atoms if a in free}
    n = int(m_n.group(1))
    accepting = np.zeros(n, dtype=bool)
    for s in m_acc.group(1).split():
        accepting[int(s)] = True
    delta = -np.ones((n, 2**k), dtype=np.int64)
    bits = ((np.arange(2**k)[:, None] >> np.arange(k - 1, -1, -1)[None, :]) & 1).astype(str) if k else None
    for m in re.finditer(r"^State (\d+): ?([01X]*) -> state (\d+)", text, re.MULTILINE):
        src, guard, dst = int(m.group(1)), m.group(2), int(m.group(3))
        if src == 0:
            continue
        ok = np.ones(2**k, dtype=bool)
        if free and guard:
            for a, j in col.items():
                if guard[j] != "X":
                    ok &= bits[:, atoms.index(a)] == guard[j]
        delta[src, ok & (delta[src] < 0)] = dst
    delta[0] = 1  # dummy state, unreachable from the initial state 1
    if (delta[1:] < 0).any():
        raise LatmosDataError(f"formula {formula!r}: mona output is not a complete transition table")
    return DFA(list(atoms), delta, 1, accepting, name, formula)


#: The paper's three formulas (§V-A), shipped as ``tasks/<name>.json`` (regenerate with
#: :func:`write_paper_tasks`).
PAPER_FORMULAS = {
    "ltl0": "(p0 U p1) & GF p2 & GF p3",
    "ltl1": "G p0 xor X p1",
    "ltl2": "p1 xor (p2 xor (X(1 U p0) W p1))",
}


def write_paper_tasks(directory: str | Path) -> list[Path]:
    """Translate :data:`PAPER_FORMULAS` with mona and write ``<name>.json`` files into ``directory``."""
    out = []
    for name, formula in PAPER_FORMULAS.items():
        out.append(formula_to_dfa(formula, name=name).save_json(Path(directory) / f"{name}.json"))
    return out
