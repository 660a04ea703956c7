"""Task graphs of the synthetic worlds: the small hand-written world (``SCENARIOS``), the
procedure world generated from a seed (:func:`procedure_scenarios`), and the ground-truth validity
rule shared by both (:func:`is_valid_order`, vectorised in :class:`TaskGraphs`).

Validity of a step sequence (a prefix of a take is judged the same way): every step belongs to
the scenario; a step the procedure does not repeat occurs at most once; a step's first occurrence
comes after every *essential* ancestor (transitively, over ``after``) and after every present
optional ancestor — i.e. no descendant of it has occurred yet. Repeatable steps may recur anywhere
after their first occurrence. The set of valid sequences is prefix-closed, so the per-step label of
a sequence is 1 up to its first invalid step and 0 from it on.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["StepDef", "ScenarioDef", "SCENARIOS", "WASH_HANDS", "TRASH", "scenario_by_name", "confusable_clusters",
           "is_valid_order", "TaskGraphs", "procedure_scenarios"]


@dataclass(frozen=True)
class StepDef:
    """One step of a scenario's task graph.

    ``key`` is scenario-local; ``uid`` the global ``step_unique_id``; ``local_id`` the taxonomy
    ``id`` (``step_id``); ``p`` the inclusion probability (1.0 = essential); ``after`` the keys of
    steps that must come first when present; ``dur`` the median duration (s); ``cluster`` the
    confusable cluster name; ``val_only`` a step that occurs in exactly one val take; ``repeat``
    the probability of each further repetition (0 = the procedure never repeats the step).
    """

    key: str
    name: str
    uid: int
    local_id: int
    group: str
    p: float = 1.0
    after: tuple[str, ...] = ()
    dur: float = 8.0
    cluster: str | None = None
    val_only: bool = False
    description: str = ""
    repeat: float = 0.0  # > 0: a repeatable step, done again with this probability (each time)

    @property
    def is_essential(self) -> bool:
        return self.p >= 1.0

    @property
    def repeatable(self) -> bool:
        return self.repeat > 0.0


@dataclass(frozen=True)
class ScenarioDef:
    """A scenario: ``name`` (taxonomy key and ``scenario`` field), ``short`` (take names),
    ``parent_task_name`` / ``parent_task_id`` / ``task_id`` (takes.json) and its steps."""

    name: str
    short: str
    parent_task_name: str
    parent_task_id: int
    task_id: int
    groups: tuple[str, ...]
    steps: tuple[StepDef, ...]

    def step(self, key: str) -> StepDef:
        return next(s for s in self.steps if s.key == key)

    def by_uid(self) -> dict[int, StepDef]:
        return {s.uid: s for s in self.steps}

    def ancestors(self) -> dict[str, set[str]]:
        """Transitive closure of ``after``: every step that must precede each step (when present)."""
        return _ancestors(self)


@lru_cache(maxsize=64)
def _ancestors(sc: ScenarioDef) -> dict[str, set[str]]:
    direct = {s.key: set(s.after) for s in sc.steps}
    out: dict[str, set[str]] = {}

    def visit(k: str) -> set[str]:
        if k not in out:
            acc: set[str] = set()
            for a in direct[k]:
                acc |= {a} | visit(a)
            out[k] = acc
        return out[k]

    for k in direct:
        visit(k)
    return out


WASH_HANDS, TRASH = 1043, 1092

SCENARIOS: tuple[ScenarioDef, ...] = (
    ScenarioDef("Cooking an Omelet", "cooking", "Cooking", 1000, 1003, ("Preparation", "Cooking", "Finishing"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 11, "Preparation", 0.6, (), 6.0),
        StepDef("crack", "Crack eggs into a bowl", 1502, 12, "Preparation", 1.0, ("wash",), 9.0),
        StepDef("salt", "Add salt to the eggs", 1587, 13, "Preparation", 1.0, ("crack",), 4.0, "sprinkle"),
        StepDef("whisk", "Whisk the eggs", 1519, 14, "Preparation", 1.0, ("salt",), 14.0),
        StepDef("heat", "Heat oil in the pan", 1534, 15, "Cooking", 1.0, ("wash",), 12.0),
        StepDef("pour", "Pour the eggs into the pan", 1540, 16, "Cooking", 1.0, ("whisk", "heat"), 5.0),
        StepDef("veg", "Add chopped vegetables", 1548, 17, "Cooking", 0.5, ("pour",), 8.0),
        StepDef("fold", "Fold the omelet", 1553, 18, "Cooking", 1.0, ("pour", "veg"), 7.0),
        StepDef("pepper", "Season with black pepper", 1588, 19, "Finishing", 1.0, ("fold",), 4.0, "sprinkle"),
        StepDef("plate", "Plate the omelet", 1557, 20, "Finishing", 1.0, ("pepper",), 6.0),
        StepDef("spill", "Clean the spill", 1566, 21, "Finishing", 0.05, ("crack",), 10.0),
        StepDef("trash", "Throw away the trash", TRASH, 22, "Finishing", 0.5, ("crack",), 5.0),
    )),
    ScenarioDef("Making Chai Tea", "cooking", "Cooking", 1000, 1008, ("Preparation", "Brewing"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 31, "Preparation", 0.5, (), 6.0),
        StepDef("fill", "Fill the kettle with water", 1602, 32, "Preparation", 1.0, ("wash",), 7.0),
        StepDef("boil", "Boil the water", 1605, 33, "Brewing", 1.0, ("fill",), 20.0),
        StepDef("leaves", "Add tea leaves", 1611, 34, "Brewing", 1.0, ("boil",), 4.0, "spoon"),
        StepDef("crush", "Crush cardamom and ginger", 1617, 35, "Preparation", 0.5, ("wash",), 9.0),
        StepDef("spices", "Add spices", 1620, 36, "Brewing", 1.0, ("leaves", "crush"), 4.0, "spoon"),
        StepDef("milk", "Add milk", 1624, 37, "Brewing", 1.0, ("spices",), 5.0),
        StepDef("sugar", "Add sugar", 1629, 38, "Brewing", 1.0, ("milk",), 4.0, "sprinkle"),
        StepDef("strain", "Strain the tea into a cup", 1633, 39, "Brewing", 1.0, ("sugar",), 8.0),
        StepDef("trash", "Throw away the trash", TRASH, 40, "Brewing", 0.4, ("strain",), 5.0),
    )),
    ScenarioDef("Covid-19 Rapid Antigen Test", "covid", "Health", 2000, 2001, ("Preparation", "Testing", "Result"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 51, "Preparation", 0.7, (), 6.0),
        StepDef("unbox", "Unbox the test kit", 843, 52, "Preparation", 1.0, ("wash",), 10.0),
        StepDef("instr", "Read the instructions", 824, 53, "Preparation", 1.0, ("unbox",), 18.0, "read"),
        StepDef("cassette", "Place the test cassette on the table", 829, 54, "Preparation", 1.0, ("unbox",), 3.0),
        StepDef("swabpkg", "Open the swab package", 835, 55, "Testing", 1.0, ("instr",), 4.0, "handheld"),
        StepDef("swab", "Swab both nostrils", 838, 56, "Testing", 1.0, ("swabpkg",), 15.0),
        StepDef("stir", "Stir the swab in the buffer tube", 840, 57, "Testing", 1.0, ("swab",), 12.0),
        StepDef("drops", "Add drops to the test cassette", 846, 58, "Testing", 1.0, ("stir", "cassette"), 6.0),
        StepDef("timer", "Set a timer", 851, 59, "Result", 0.5, ("drops",), 4.0, "handheld"),
        StepDef("result", "Read the test result", 855, 60, "Result", 1.0, ("drops", "timer"), 8.0, "read"),
        StepDef("trash", "Throw away the trash", TRASH, 61, "Result", 0.6, ("result",), 5.0),
    )),
    ScenarioDef("Fix a Flat Tire", "bike", "Bike Repair", 4000, 4002, ("Removal", "Repair", "Installation"), (
        StepDef("loosen", "Loosen the axle nuts", 2020, 71, "Removal", 1.0, (), 8.0, "wrench"),
        StepDef("remove", "Remove the wheel", 2024, 72, "Removal", 1.0, ("loosen",), 10.0),
        StepDef("deflate", "Deflate the tire", 2028, 73, "Repair", 1.0, ("remove",), 6.0, "valve"),
        StepDef("lever", "Lever the tire off the rim", 2031, 74, "Repair", 1.0, ("deflate",), 16.0),
        StepDef("tube", "Replace the inner tube", 2036, 75, "Repair", 1.0, ("lever",), 20.0),
        StepDef("seat", "Seat the tire on the rim", 2040, 76, "Repair", 1.0, ("tube",), 14.0),
        StepDef("inflate", "Inflate the tire", 2044, 77, "Installation", 1.0, ("seat",), 12.0, "valve"),
        StepDef("mount", "Mount the wheel", 2048, 78, "Installation", 1.0, ("seat",), 10.0),
        StepDef("tighten", "Tighten the axle nuts", 2052, 79, "Installation", 1.0, ("mount",), 8.0, "wrench"),
        StepDef("spin", "Spin the wheel to check", 2061, 80, "Installation", 0.6, ("tighten", "inflate"), 5.0),
        StepDef("brakes", "Check the brake pads", 2057, 81, "Installation", 0.0, ("tighten",), 7.0, val_only=True),
        StepDef("wash", "Wash hands", WASH_HANDS, 82, "Installation", 0.4, ("tighten", "inflate", "spin", "brakes"),
                6.0),
    )),
)


def scenario_by_name(name: str) -> ScenarioDef:
    return next(s for s in SCENARIOS if s.name == name)


def confusable_clusters(scenarios: tuple[ScenarioDef, ...] = SCENARIOS) -> dict[str, list[int]]:
    """``{cluster: [step_unique_id, ...]}`` of the visually confusable steps."""
    out: dict[str, list[int]] = {}
    for sc in scenarios:
        for s in sc.steps:
            if s.cluster and s.uid not in out.setdefault(s.cluster, []):
                out[s.cluster].append(s.uid)
    return out




def is_valid_order(scenario: ScenarioDef | str, step_uids: list[int], complete: bool = False) -> bool:
    """Whether ``step_uids`` (in time order) is valid for the scenario's task graph (module docstring).

    A prefix of a valid take is valid. With ``complete`` every essential step must be present (the
    val-only step counts as optional).
    """
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    return TaskGraphs((sc,)).first_invalid([sc.name], [list(step_uids)], complete=complete)[0] < 0


class TaskGraphs:
    """The validity rule over the scenarios of a world, vectorised over many sequences.

    :meth:`first_invalid` takes CSR step-id sequences and their scenarios and returns, per sequence,
    the index of its first invalid step (-1: valid), looping over positions only.
    """

    def __init__(self, scenarios: tuple[ScenarioDef, ...]) -> None:
        self.scenarios = tuple(scenarios)
        self.names = [sc.name for sc in scenarios]
        uids = sorted({s.uid for sc in scenarios for s in sc.steps})
        self.uids = np.asarray(uids, dtype=np.int64)
        v, n_sc = len(uids), len(scenarios)
        col = {u: i for i, u in enumerate(uids)}
        self.member = np.zeros((n_sc, v), bool)
        self.repeatable = np.zeros((n_sc, v), bool)
        self.need = np.zeros((n_sc, v, v), bool)  # need[s, u, a]: a must have occurred before u's first occurrence
        self.after = np.zeros((n_sc, v, v), bool)  # after[s, u, d]: d (a descendant) must not precede u
        self.essential = np.zeros((n_sc, v), bool)
        for si, sc in enumerate(scenarios):
            anc = sc.ancestors()
            for s in sc.steps:
                u = col[s.uid]
                self.member[si, u] = True
                self.repeatable[si, u] = s.repeatable
                self.essential[si, u] = s.is_essential and not s.val_only
                for a in anc[s.key]:
                    sa = sc.step(a)
                    self.after[si, col[sa.uid], u] = True
                    if sa.is_essential:
                        self.need[si, u, col[sa.uid]] = True

    def scenario_index(self, names) -> np.ndarray:
        at = {n: i for i, n in enumerate(self.names)}
        return np.asarray([at.get(str(n), -1) for n in names], dtype=np.int64)

    def columns(self, step_uids: np.ndarray) -> np.ndarray:
        """Column of each step id (-1 for ids of no scenario)."""
        step_uids = np.asarray(step_uids, dtype=np.int64)
        at = np.clip(np.searchsorted(self.uids, step_uids), 0, max(0, len(self.uids) - 1))
        return np.where(self.uids[at] == step_uids, at, -1) if len(self.uids) else np.full(len(step_uids), -1)

    def first_invalid(self, scenarios, sequences=None, *, steps: np.ndarray | None = None,
                      offsets: np.ndarray | None = None, complete: bool = False) -> np.ndarray:
        """First invalid position of each sequence (-1 = valid).

        Args:
            scenarios: scenario name (or index into ``self.scenarios``) per sequence.
            sequences: a list of step-id lists, or ``steps`` + ``offsets`` (CSR) instead.
            complete: also require every essential step by the end (reported at the last position).
        """
        if sequences is not None:
            lengths = np.asarray([len(s) for s in sequences], dtype=np.int64)
            steps = np.asarray([u for s in sequences for u in s], dtype=np.int64)
            offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        lengths = np.diff(offsets)
        n = len(lengths)
        sc = np.asarray(scenarios)
        sc = sc.astype(np.int64) if np.issubdtype(sc.dtype, np.integer) else self.scenario_index(sc)
        out = np.full(n, -1, np.int64)
        cols = self.columns(steps)
        seen = np.zeros((n, len(self.uids)), bool)
        alive = sc >= 0
        out[~alive & (lengths > 0)] = 0
        for j in range(int(lengths.max(initial=0))):
            live = np.flatnonzero(alive & (lengths > j) & (out < 0))
            if not len(live):
                break
            u = cols[offsets[live] + j]
            s = sc[live]
            uc = np.maximum(u, 0)
            first = ~seen[live, uc]
            bad = (u < 0) | ~self.member[s, uc]
            bad |= ~first & ~self.repeatable[s, uc]
            missing = (self.need[s, uc] & ~seen[live]).any(axis=1)
            early = (self.after[s, uc] & seen[live]).any(axis=1)
            bad |= first & (missing | early)
            out[live[bad]] = j
            ok = live[~bad]
            seen[ok, uc[~bad]] = True
        if complete:
            incomplete = (self.essential[np.maximum(sc, 0)] & ~seen).any(axis=1) & (out < 0) & (lengths > 0)
            out[incomplete] = lengths[incomplete] - 1
        return out


# -- the procedure world: task graphs generated from a seed --------------------------------------

# (scenario name, take-name short, parent task, parent id, task id) from the real key-step taxonomy
PROCEDURE_TASKS = (
    ("Cooking Noodles", "cooking", "Cooking", 1000, 1010), ("Covid-19 Rapid Antigen Test", "covid", "Health", 2000, 2001),
    ("Fix a Flat Tire - Replace a Bike Tube", "bike", "Bike Repair", 4000, 4003),
    ("Making Cucumber & Tomato Salad", "cooking", "Cooking", 1000, 1005), ("First Aid - CPR", "cpr", "Health", 2000, 2002),
    ("Cooking Pasta", "cooking", "Cooking", 1000, 1012), ("Clean and Lubricate the Chain", "bike", "Bike Repair", 4000, 4001),
    ("Making Milk Tea", "cooking", "Cooking", 1000, 1007), ("Cooking Tomato & Eggs", "cooking", "Cooking", 1000, 1009),
    ("Making Coffee latte", "cooking", "Cooking", 1000, 1001), ("Remove a Wheel", "bike", "Bike Repair", 4000, 4004),
    ("Making Sesame-Ginger Asian Salad", "cooking", "Cooking", 1000, 1011),
)
_VERBS = ("Add", "Cut", "Rinse", "Place", "Check", "Open", "Pour", "Stir", "Move", "Hold", "Press", "Wipe", "Adjust",
          "Remove", "Attach", "Measure", "Turn", "Shake", "Fold", "Lift")
_OBJECTS = ("the lid", "the bowl", "the tube", "the board", "the cloth", "the cup", "the bag", "the wrench", "the pan",
            "the bottle", "the knife", "the valve", "the chain", "the tray", "the sponge", "the spoon", "the box",
            "the strap", "the pump", "the sheet", "the clip", "the brush")
# steps shared by several scenarios (one step_unique_id, a scenario-local step_id each); floating
# and optional, the first ones repeatable; one name is CSV-quoted (a comma), as in the real mapping
SHARED = ((WASH_HANDS, "Wash hands", 0.35), (TRASH, "Throw away the trash", 0.0), (503, "Set a timer", 0.0),
          (502, "Check paper recipe", 0.4), (1500, "Clean up, put tools away", 0.0))


def procedure_scenarios(seed: int, n_scenarios: int = 8, steps: tuple[int, int] = (15, 40),
                        pair_fraction: float = 0.6, dur_range: tuple[float, float] = (2.0, 9.0)) -> tuple[ScenarioDef, ...]:
    """Task graphs of the procedure world: per scenario a few optional setup steps with no order among
    them, two branches done interleaved (each a chain with some optional steps) whose steps pair up
    into confusable twins (one of each pair per branch, at the same depth), a finishing chain after
    both branches, and floating optional steps (shared ones, some repeatable, possible early or
    late). A twin is told apart only by how far each branch has progressed."""
    rng = np.random.default_rng([seed, 11])
    if not 1 <= n_scenarios <= len(PROCEDURE_TASKS):
        raise ValueError(f"n_scenarios must be in 1..{len(PROCEDURE_TASKS)}")
    names = iter(f"{v} {o}" for v, o in (rng.permutation([(v, o) for v in _VERBS for o in _OBJECTS]).tolist()))
    out = []
    next_uid = 3000
    for si in range(n_scenarios):
        name, short, parent, pid, tid = PROCEDURE_TASKS[si]
        n = int(rng.integers(steps[0], steps[1] + 1))
        n_setup = int(rng.integers(2, 4))
        n_float = int(rng.integers(2, 4))
        n_finish = int(rng.integers(2, 4))
        depth = max(2, (n - n_setup - n_float - n_finish) // 2)
        local = iter(range(10 + si * 100, 100 + si * 100))
        defs: list[StepDef] = []

        def step(key, group, p=1.0, after=(), cluster=None, repeat=0.0, uid=None, title=None, defs=defs, local=local):
            nonlocal next_uid
            if uid is None:
                uid, next_uid = next_uid, next_uid + 1
            dur = float(rng.uniform(*dur_range))
            defs.append(StepDef(key, title or next(names), uid, next(local), group, p, tuple(after), dur, cluster,
                                repeat=repeat))

        for k in range(n_setup):
            step(f"setup{k}", "Preparation", p=float(rng.uniform(0.4, 0.85)))
        for br in ("a", "b"):
            for d in range(depth):
                prev = (f"{br}{d - 1}",) if d else ()
                p = 1.0 if d in (0, depth - 1) or rng.random() < 0.75 else 0.6
                rep = 0.3 if rng.random() < 0.12 else 0.0
                step(f"{br}{d}", f"Branch {br.upper()}", p=p, after=prev, repeat=rep)
        pairs = [d for d in range(depth) if rng.random() < pair_fraction]
        defs[:] = [StepDef(**{**s.__dict__, "cluster": f"{short}{si}-twin{s.key[1:]}"})
                if s.key[0] in "ab" and s.key[1:].isdigit() and int(s.key[1:]) in pairs else s for s in defs]
        for k in range(n_finish):
            after = (f"a{depth - 1}", f"b{depth - 1}") if k == 0 else (f"fin{k - 1}",)
            step(f"fin{k}", "Finishing", after=after, repeat=0.3 if k == 0 and rng.random() < 0.3 else 0.0)
        shared = rng.permutation(len(SHARED))[:n_float]
        for k, j in enumerate(shared):
            uid, title, rep = SHARED[int(j)]
            step(f"float{k}", "Any time", p=float(rng.uniform(0.3, 0.7)), uid=uid, title=title, repeat=rep)
        out.append(ScenarioDef(name, short, parent, pid, tid, ("Preparation", "Branch A", "Branch B", "Finishing",
                                                                "Any time"), tuple(defs)))
    return tuple(out)
