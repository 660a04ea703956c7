"""Model-guided best-first search over DoorKey task states (paper §III-C, eq. 4–5) and the baselines.

Search nodes are task states; each node of a model-guided search also carries the sequence model's
incremental state (KV cache / hidden state) for the path that reached it. A node's children are
evaluated with **one** :meth:`TaskModel.step` call: the parent's cached state is repeated for every
child (``BackboneState.index_select``) and the children's observations are fed as one batch — the
path is never re-run.

Every heuristic runs in every search regime (``regime``), unit action costs, ties broken towards
the larger ``g`` and then first-in-first-out:

* ``astar`` — ``f = g + h``; optimal for the admissible baselines.
* ``wastar`` — weighted A*, ``f = g + w·h`` (``weight`` w ≥ 1); with a consistent ``h`` and no
  reopening a plan is at most w × optimal.
* ``greedy`` — greedy best-first, ``f = h + (1 − λ)·g``; with ``h = −P_accept`` this is the paper's
  eq. 5 priority ``g + γ``, ``γ = −λ·k − P_accept`` (λ slightly above 1, default 1.01 as the
  reference: best-first on acceptance with a small bias towards deeper nodes).

The LATMOS heuristics run greedy by default (the paper's search), the baselines A*.

Heuristics (``h``):

* ``latmos`` — ``h = −P_accept(o_{0:k})`` (the acceptance term of eq. 5).
* ``latmos-log`` — ``h = −log P_accept`` (nats; ≥ 0): separates acceptance values close to 1 and
  is a cost-like value for A* and weighted A*.
* ``dijkstra`` (h = 0), ``manhattan`` (agent → goal), ``staged`` (key → door → goal lower bound,
  consistent), ``l2`` (the paper's o-l2: L2 distance between the current observation and the goal
  observation, minimised over the agent's direction at the goal), ``exact`` (h* by BFS; for tests
  and anchors).

Counting: ``expansions`` = pops of nodes whose state was not expanded before (stale heap entries are
skipped and not counted; the goal pop counts, so a perfect heuristic gives plan length + 1);
``generated`` = nodes created and pushed (the root included; children whose state is already
closed, or that do not improve the best known ``g``, are dropped before evaluation). Closed states
are never reopened. The search ends when a node reached by a step that terminates the episode (the
agent enters the goal: a real env event reported by the successor function) is popped.
"""

from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from pipeline.core.errors import LatmosConfigError
from pipeline.core.model import BackboneState, TaskModel
from pipeline.planning.env import (
    DOOR_LOCKED,
    DOOR_OPEN,
    Layout,
    TaskState,
    distances_to_goal,
    is_goal,
    reachable_states,
    successors,
)
from pipeline.planning.observations import ObservationFn, goal_states

__all__ = [
    "HEURISTICS", "Node", "SearchResult", "Heuristic", "ZeroHeuristic", "ManhattanHeuristic", "StagedHeuristic",
    "L2Heuristic", "ExactHeuristic", "LatmosHeuristic", "ModelEvaluator", "astar", "make_heuristic",
    "REGIMES", "default_regime", "priority_fn",
]

HEURISTICS = ("latmos", "latmos-log", "dijkstra", "l2", "manhattan", "staged", "exact")
REGIMES = ("astar", "wastar", "greedy")


def default_regime(heuristic: str) -> str:
    """The regime a heuristic runs in unless told: greedy for LATMOS (the paper's search), A* otherwise."""
    return "greedy" if heuristic.startswith("latmos") else "astar"


def priority_fn(regime: str, weight: float = 2.0, lam: float = 1.01):
    """``f(g, h)`` of a search regime (see the module docstring); one-line errors for bad settings."""
    if regime == "astar":
        return lambda g, h: g + h
    if regime == "wastar":
        if not (isinstance(weight, (int, float)) and math.isfinite(weight) and weight >= 1):
            raise LatmosConfigError(f"weighted A* needs a weight w >= 1, got {weight!r}")
        w = float(weight)
        return lambda g, h: g + w * h
    if regime == "greedy":
        if not (isinstance(lam, (int, float)) and math.isfinite(lam)):
            raise LatmosConfigError(f"lambda must be a finite number, got {lam!r}")
        depth = 1.0 - float(lam)
        return lambda g, h: h + depth * g
    raise LatmosConfigError(f"unknown search regime {regime!r}; choose one of {', '.join(REGIMES)}")


@dataclass
class Node:
    """One search node (ids are positions in :attr:`SearchResult.nodes`)."""

    state: TaskState
    g: int
    parent: int
    action: int
    terminal: bool
    h: float = 0.0
    p_accept: float | None = None
    latent: np.ndarray | None = None
    cache: tuple[BackboneState, int] | None = None  # (batch state, row) after this node's observation
    expanded: bool = False


@dataclass
class SearchResult:
    success: bool
    actions: list[int]
    states: list[TaskState]
    expansions: int
    generated: int
    wall_seconds: float
    model_seconds: float = 0.0
    model_calls: int = 0
    reason: str = ""
    nodes: list[Node] = field(default_factory=list)
    path_ids: list[int] = field(default_factory=list)

    @property
    def plan_length(self) -> int:
        return len(self.actions)


# -- the incremental model evaluator -----------------------------------------------------------------
class ModelEvaluator:
    """P(accept) and latents of search nodes through :meth:`TaskModel.step` from cached parent states."""

    def __init__(self, model: TaskModel, obs_fn: ObservationFn) -> None:
        if list(model.obs_shape) != list(obs_fn.shape):
            raise LatmosConfigError(f"model observation shape {model.obs_shape} does not match the env's {obs_fn.shape}")
        self.model, self.obs_fn = model.eval(), obs_fn
        self.seconds, self.calls = 0.0, 0

    def _run(self, obs: np.ndarray, state: BackboneState) -> tuple[np.ndarray, np.ndarray, BackboneState]:
        t = time.perf_counter()
        with torch.inference_mode():
            out, new = self.model.step(torch.from_numpy(obs), state)
            p = out.p_accept.float().numpy()
            lat = out.latent.float().numpy()
        self.seconds += time.perf_counter() - t
        self.calls += 1
        return p, lat, new

    def root(self, node: Node) -> None:
        with torch.inference_mode():
            st = self.model.init_state(1)
        p, lat, new = self._run(self.obs_fn.batch([node.state]), st)
        node.p_accept, node.latent, node.cache = float(p[0]), lat[0], (new, 0)

    def children(self, parent: Node, kids: list[Node]) -> None:
        batch, row = parent.cache  # type: ignore[misc]
        with torch.inference_mode():
            st = batch.index_select([row] * len(kids))
        p, lat, new = self._run(self.obs_fn.batch([k.state for k in kids]), st)
        for j, k in enumerate(kids):
            k.p_accept, k.latent, k.cache = float(p[j]), lat[j], (new, j)


# -- heuristics ------------------------------------------------------------------------------------
class Heuristic:
    """``h`` of search nodes; :meth:`children` gets all children of one parent at once."""

    name = "heuristic"
    evaluator: ModelEvaluator | None = None

    def root(self, node: Node) -> float:
        return self.value(node)

    def children(self, parent: Node, kids: list[Node]) -> list[float]:
        return [self.value(k) for k in kids]

    def value(self, node: Node) -> float:
        raise NotImplementedError


class ZeroHeuristic(Heuristic):
    name = "dijkstra"

    def value(self, node: Node) -> float:
        return 0.0


def _md(a: tuple[int, int], b: tuple[int, int]) -> int:
    return abs(a[0] - b[0]) + abs(a[1] - b[1])


class ManhattanHeuristic(Heuristic):
    """Manhattan distance agent → goal (consistent with unit costs)."""

    name = "manhattan"

    def __init__(self, layout: Layout) -> None:
        self.layout = layout

    def value(self, node: Node) -> float:
        return float(_md(node.state.pos, self.layout.goal_pos))


class StagedHeuristic(Heuristic):
    """Key → door → goal lower bound (consistent): Manhattan legs between the stages plus one action
    each for pickup, toggle and the step into the doorway; an agent can only act on a cell from a
    neighbour, so each leg towards an object is ``max(0, md − 1)``."""

    name = "staged"

    def __init__(self, layout: Layout) -> None:
        self.layout = layout

    def value(self, node: Node) -> float:
        la, s = self.layout, node.state
        door_goal = _md(la.door_pos, la.goal_pos)
        if s.door == DOOR_OPEN or s.x > la.door_pos[0]:
            return float(_md(s.pos, la.goal_pos))
        if s.has_key or s.door != DOOR_LOCKED:  # holding the key (or the door is unlocked but closed): toggle, step in, go
            return float(max(0, _md(s.pos, la.door_pos) - 1) + 2 + door_goal)
        return float(max(0, _md(s.pos, la.key_pos) - 1) + 1 + max(0, _md(la.key_pos, la.door_pos) - 2) + 2 + door_goal)


class ExactHeuristic(Heuristic):
    """h* (exact cost-to-go by BFS)."""

    name = "exact"

    def __init__(self, layout: Layout) -> None:
        self.dist = distances_to_goal(layout, reachable_states(layout))

    def value(self, node: Node) -> float:
        return float(self.dist.get(node.state, math.inf))


class L2Heuristic(Heuristic):
    """o-l2: ``min_d ||o(s) − o(goal_d)||_2`` on the planner's observations (images scaled to [0, 1])."""

    name = "l2"

    def __init__(self, layout: Layout, obs_fn: ObservationFn) -> None:
        self.obs_fn = obs_fn
        self._scale = 1.0 / 255.0 if obs_fn.obs_type == "image" else 1.0
        self.goals = np.stack([obs_fn(g).astype(np.float32).ravel() * self._scale for g in goal_states(layout)])

    def value(self, node: Node) -> float:
        o = self.obs_fn(node.state).astype(np.float32).ravel() * self._scale
        return float(np.sqrt(((self.goals - o) ** 2).sum(1)).min())


class LatmosHeuristic(Heuristic):
    """The LATMOS heuristic from a :class:`ModelEvaluator`: ``−P_accept`` or ``−log P_accept``; the
    depth term ``−λ·k`` of eq. 5 is the greedy regime's (:func:`priority_fn`)."""

    def __init__(self, evaluator: ModelEvaluator, log: bool = False) -> None:
        self.evaluator, self.log = evaluator, bool(log)
        self.name = "latmos-log" if log else "latmos"

    def _h(self, node: Node) -> float:
        p = float(node.p_accept)  # type: ignore[arg-type]
        return -math.log(max(p, 1e-12)) if self.log else -p

    def root(self, node: Node) -> float:
        self.evaluator.root(node)  # type: ignore[union-attr]
        return self._h(node)

    def children(self, parent: Node, kids: list[Node]) -> list[float]:
        self.evaluator.children(parent, kids)  # type: ignore[union-attr]
        return [self._h(k) for k in kids]


def make_heuristic(name: str, layout: Layout, obs_fn: ObservationFn | None = None,
                   model: TaskModel | None = None) -> Heuristic:
    """Heuristic ``name`` (see :data:`HEURISTICS`) for ``layout``."""
    if name in ("latmos", "latmos-log"):
        if model is None or obs_fn is None:
            raise LatmosConfigError(f"heuristic {name!r} needs a model (--model)")
        return LatmosHeuristic(ModelEvaluator(model, obs_fn), log=name == "latmos-log")
    if name == "dijkstra":
        return ZeroHeuristic()
    if name == "manhattan":
        return ManhattanHeuristic(layout)
    if name == "staged":
        return StagedHeuristic(layout)
    if name == "exact":
        return ExactHeuristic(layout)
    if name == "l2":
        if obs_fn is None:
            raise LatmosConfigError("heuristic 'l2' needs an observation type")
        return L2Heuristic(layout, obs_fn)
    raise LatmosConfigError(f"unknown heuristic {name!r}; choose one of {', '.join(HEURISTICS)}")


# -- the search -------------------------------------------------------------------------------------
def astar(layout: Layout, heuristic: Heuristic, start: TaskState | None = None, max_expansions: int = 100_000,
          track: ModelEvaluator | None = None, keep_tree: bool = False, regime: str | None = None,
          weight: float = 2.0, lam: float = 1.01) -> SearchResult:
    """Best-first graph search from ``start`` (default: the layout's start) to the goal.

    Args:
        heuristic: from :func:`make_heuristic`.
        regime: ``astar``, ``wastar`` (with ``weight``) or ``greedy`` (with ``lam``); default
            :func:`default_regime` of the heuristic.
        max_expansions: give up (``success=False``) after this many expansions.
        track: for a heuristic without a model, also compute the model's latents of every generated
            node (through the same cached ``step`` calls; used for the latent-tree plots).
        keep_tree: keep all nodes in the result (for plots); otherwise only the path's.

    Returns:
        :class:`SearchResult` (``actions``/``states`` of the plan, counts, timings).
    """
    t0 = time.perf_counter()
    prio = priority_fn(regime or default_regime(heuristic.name), weight, lam)
    start = start if start is not None else layout.start
    ev = heuristic.evaluator or track
    root = Node(start, 0, -1, -1, is_goal(layout, start))
    if track is not None and heuristic.evaluator is None:
        track.root(root)
    root.h = heuristic.root(root)
    nodes = [root]
    best_g: dict[TaskState, int] = {start: 0}
    closed: set[TaskState] = set()
    counter = 0
    heap: list[tuple[float, int, int, int]] = [(prio(root.g, root.h), 0, counter, 0)]
    expansions, generated = 0, 1
    goal_id, reason = -1, "open list exhausted"
    while heap:
        _, _, _, nid = heapq.heappop(heap)
        node = nodes[nid]
        if node.state in closed or node.g > best_g[node.state]:
            continue  # stale entry
        closed.add(node.state)
        node.expanded = True
        expansions += 1
        if node.terminal:
            goal_id = nid
            break
        if expansions >= max_expansions:
            reason = f"gave up after {expansions} expansions"
            break
        g = node.g + 1
        kids = [Node(n, g, nid, a, term) for a, n, term in successors(layout, node.state)
                if n not in closed and g < best_g.get(n, math.inf)]
        if not kids:
            node.cache = None
            continue
        if track is not None and heuristic.evaluator is None:
            track.children(node, kids)
        hs = heuristic.children(node, kids)
        for k, h in zip(kids, hs):
            k.h = float(h)
            best_g[k.state] = g
            nodes.append(k)
            counter += 1
            heapq.heappush(heap, (prio(g, k.h), -g, counter, len(nodes) - 1))
        generated += len(kids)
        node.cache = None  # a closed node is never expanded again; its children hold their own states
    path_ids: list[int] = []
    if goal_id >= 0:
        i = goal_id
        while i >= 0:
            path_ids.append(i)
            i = nodes[i].parent
        path_ids.reverse()
        reason = "goal reached"
    actions = [nodes[i].action for i in path_ids[1:]]
    states = [nodes[i].state for i in path_ids]
    for n in nodes:  # drop the (large) model caches from what is returned
        n.cache = None
    return SearchResult(goal_id >= 0, actions, states, expansions, generated, time.perf_counter() - t0,
                        ev.seconds if ev is not None else 0.0, ev.calls if ev is not None else 0, reason,
                        nodes if keep_tree else [nodes[i] for i in path_ids],
                        path_ids if keep_tree else list(range(len(path_ids))))
