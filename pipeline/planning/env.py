"""Real MiniGrid DoorKey: the abstract task state, the layout, and a successor function.

The planner searches over :class:`TaskState` — agent cell and direction, key carried, door state —
on a fixed :class:`Layout` read from a real ``MiniGrid-DoorKey-*`` env after ``reset(seed=...)``
(border walls, the splitting wall, the locked door, the key, the goal). :func:`step` reproduces
``env.step`` for the five task actions exactly (a test checks it against ``env.step`` on many random
states), including MiniGrid's semantics: the key cell blocks movement, ``pickup`` only works on
the key in front with empty hands, ``toggle`` unlocks the locked door only while carrying the key
(the key is kept, not consumed), an unlocked door toggles open/closed, and moving onto the goal
terminates the episode. Actions that leave the state unchanged are no-ops and produce no
successor.
"""

from __future__ import annotations

import hashlib
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from pipeline.core.errors import LatmosConfigError, LatmosDataError

__all__ = [
    "LEFT", "RIGHT", "FORWARD", "PICKUP", "TOGGLE", "ACTIONS", "ACTION_NAMES", "DIR_TO_VEC",
    "DOOR_OPEN", "DOOR_CLOSED", "DOOR_LOCKED",
    "TaskState", "Layout", "check_env_id", "make_env", "layout_from_env", "load_layout", "read_state",
    "write_state", "step", "successors", "is_goal", "reachable_states", "distances_to_goal",
    "optimal_plan", "optimal_length", "replay_plan", "ReplayResult", "layout_key",
]

# MiniGrid action indices (minigrid.core.actions.Actions): left 0, right 1, forward 2, pickup 3, toggle 5.
LEFT, RIGHT, FORWARD, PICKUP, TOGGLE = 0, 1, 2, 3, 5
ACTIONS: tuple[int, ...] = (LEFT, RIGHT, FORWARD, PICKUP, TOGGLE)
ACTION_NAMES = {LEFT: "left", RIGHT: "right", FORWARD: "forward", PICKUP: "pickup", TOGGLE: "toggle"}
# minigrid.core.constants.DIR_TO_VEC: 0 east, 1 south, 2 west, 3 north (y grows downwards).
DIR_TO_VEC = ((1, 0), (0, 1), (-1, 0), (0, -1))
# minigrid.core.constants.STATE_TO_IDX
DOOR_OPEN, DOOR_CLOSED, DOOR_LOCKED = 0, 1, 2


class TaskState(NamedTuple):
    """Abstract DoorKey task state (hashable; the layout is held separately).

    Attributes:
        x, y: agent cell. dir: 0 east, 1 south, 2 west, 3 north. has_key: the agent carries the key
        (it is then off the grid). door: ``DOOR_OPEN`` 0, ``DOOR_CLOSED`` 1 (unlocked) or
        ``DOOR_LOCKED`` 2.
    """

    x: int
    y: int
    dir: int
    has_key: bool
    door: int

    @property
    def pos(self) -> tuple[int, int]:
        return (self.x, self.y)

    def front(self) -> tuple[int, int]:
        dx, dy = DIR_TO_VEC[self.dir]
        return (self.x + dx, self.y + dy)


@dataclass(frozen=True)
class Layout:
    """The static part of a DoorKey episode, read from a real env.

    Attributes:
        env_id, seed: where it came from (``env.reset(seed=seed)``).
        width, height: grid size including the border walls.
        walls: ``[width, height]`` bool array, True on wall cells (the door cell is not a wall).
        key_pos, door_pos, goal_pos: object cells; key_color, door_color: their colours.
        start: the task state after ``reset`` (agent start, key on the floor, door locked).
    """

    env_id: str
    seed: int
    width: int
    height: int
    walls: np.ndarray
    key_pos: tuple[int, int]
    door_pos: tuple[int, int]
    goal_pos: tuple[int, int]
    key_color: str
    door_color: str
    start: TaskState

    def __hash__(self) -> int:  # walls is an array; identity of a layout = (env_id, seed)
        return hash((self.env_id, self.seed))

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Layout) and (self.env_id, self.seed) == (other.env_id, other.seed)

    @property
    def key(self) -> str:
        """The layout's identity (:func:`layout_key`): two seeds with equal keys pose the same task."""
        return layout_key(self)

    def is_wall(self, p: tuple[int, int]) -> bool:
        x, y = p
        return not (0 <= x < self.width and 0 <= y < self.height) or bool(self.walls[x, y])


def layout_key(layout: Layout) -> str:
    """Identity of a layout: 16 hex digits of the sha256 of its size, walls, door, key and goal (cells
    and colours). The start state is not part of it: one layout, many starts."""
    h = hashlib.sha256()
    h.update(f"{layout.width}x{layout.height}|".encode())
    h.update(np.ascontiguousarray(layout.walls, dtype=np.uint8).tobytes())
    h.update(f"|door{layout.door_pos}{layout.door_color}|key{layout.key_pos}{layout.key_color}"
             f"|goal{layout.goal_pos}".encode())
    return h.hexdigest()[:16]


# -- env access -------------------------------------------------------------------------------------
def check_env_id(env_id: str) -> str:
    """Raise a one-line :class:`LatmosConfigError` unless ``env_id`` is a registered MiniGrid DoorKey env."""
    import gymnasium as gym
    import minigrid  # noqa: F401  (registers the MiniGrid envs)

    if env_id not in gym.registry:
        doorkeys = sorted(k for k in gym.registry if "DoorKey" in k)
        raise LatmosConfigError(f"unknown env id {env_id!r}; choose one of {', '.join(doorkeys)}")
    if "DoorKey" not in env_id:
        raise LatmosConfigError(f"env {env_id!r} is not a DoorKey env (the planner needs one key, one door, one goal)")
    return env_id


def make_env(env_id: str, render_mode: str | None = None) -> Any:
    """``gym.make(env_id)`` for a checked DoorKey id (``render_mode`` e.g. ``"rgb_array"``)."""
    import gymnasium as gym

    check_env_id(env_id)
    return gym.make(env_id, render_mode=render_mode)


def read_state(env: Any) -> TaskState:
    """The abstract task state of a (DoorKey) env right now."""
    u = env.unwrapped
    door = None
    for obj in u.grid.grid:
        if obj is not None and obj.type == "door":
            door = obj
            break
    if door is None:
        raise LatmosDataError(f"{u.spec.id if u.spec else type(u).__name__}: no door on the grid")
    door_state = DOOR_OPEN if door.is_open else (DOOR_LOCKED if door.is_locked else DOOR_CLOSED)
    carrying = u.carrying is not None and u.carrying.type == "key"
    return TaskState(int(u.agent_pos[0]), int(u.agent_pos[1]), int(u.agent_dir), bool(carrying), door_state)


def layout_from_env(env: Any, seed: int) -> Layout:
    """Read the layout of an env that was just ``reset(seed=seed)``."""
    u = env.unwrapped
    w, h = int(u.grid.width), int(u.grid.height)
    walls = np.zeros((w, h), dtype=bool)
    found: dict[str, tuple[tuple[int, int], str]] = {}
    for y in range(h):
        for x in range(w):
            obj = u.grid.get(x, y)
            if obj is None:
                continue
            if obj.type == "wall":
                walls[x, y] = True
            elif obj.type in ("key", "door", "goal"):
                if obj.type in found:
                    raise LatmosDataError(f"seed {seed}: more than one {obj.type} on the grid")
                found[obj.type] = ((x, y), obj.color)
            else:
                raise LatmosDataError(f"seed {seed}: unexpected object {obj.type!r} at ({x}, {y})")
    for kind in ("key", "door", "goal"):
        if kind not in found:
            raise LatmosDataError(f"seed {seed}: no {kind} on the grid")
    env_id = u.spec.id if u.spec is not None else type(u).__name__
    return Layout(env_id, int(seed), w, h, walls, found["key"][0], found["door"][0], found["goal"][0],
                  found["key"][1], found["door"][1], read_state(env))


def load_layout(env_id: str, seed: int, env: Any = None) -> Layout:
    """Reset a real env with ``seed`` and read its layout (pass ``env`` to reuse one)."""
    env = env if env is not None else make_env(env_id)
    env.reset(seed=int(seed))
    return layout_from_env(env, int(seed))


def write_state(env: Any, layout: Layout, state: TaskState) -> None:
    """Put ``state`` into an env holding ``layout`` (agent, carried key, key on grid, door)."""
    from minigrid.core.world_object import Key

    u = env.unwrapped
    u.agent_pos = (int(state.x), int(state.y))
    u.agent_dir = int(state.dir)
    kx, ky = layout.key_pos
    if state.has_key:
        u.carrying = Key(layout.key_color)
        u.carrying.cur_pos = np.array([-1, -1])
        u.grid.set(kx, ky, None)
    else:
        u.carrying = None
        if u.grid.get(kx, ky) is None:
            key = Key(layout.key_color)
            key.init_pos = key.cur_pos = (kx, ky)
            u.grid.set(kx, ky, key)
    door = u.grid.get(*layout.door_pos)
    door.is_open = state.door == DOOR_OPEN
    door.is_locked = state.door == DOOR_LOCKED
    u.step_count = 0


# -- the successor function ------------------------------------------------------------------------
def is_goal(layout: Layout, state: TaskState) -> bool:
    """True when the agent stands on the goal (MiniGrid terminates the episode on entering it)."""
    return state.pos == layout.goal_pos


def step(layout: Layout, state: TaskState, action: int) -> tuple[TaskState, bool]:
    """MiniGrid's ``env.step`` on the abstract state: ``(next_state, terminated)``."""
    x, y, d, has_key, door = state
    if action == LEFT:
        return TaskState(x, y, (d - 1) % 4, has_key, door), False
    if action == RIGHT:
        return TaskState(x, y, (d + 1) % 4, has_key, door), False
    front = state.front()
    if action == FORWARD:
        if layout.is_wall(front):
            return state, False
        if front == layout.door_pos and door != DOOR_OPEN:
            return state, False
        if front == layout.key_pos and not has_key:  # the key does not overlap
            return state, False
        return TaskState(front[0], front[1], d, has_key, door), front == layout.goal_pos
    if action == PICKUP:
        if front == layout.key_pos and not has_key:
            return TaskState(x, y, d, True, door), False
        return state, False
    if action == TOGGLE:
        if front == layout.door_pos:
            if door == DOOR_LOCKED:
                if has_key and layout.key_color == layout.door_color:
                    return TaskState(x, y, d, has_key, DOOR_OPEN), False
                return state, False
            return TaskState(x, y, d, has_key, DOOR_CLOSED if door == DOOR_OPEN else DOOR_OPEN), False
        return state, False
    raise LatmosConfigError(f"unknown action {action!r}; the planner uses {sorted(ACTION_NAMES)}")


def successors(layout: Layout, state: TaskState) -> list[tuple[int, TaskState, bool]]:
    """``(action, next_state, terminated)`` for every action that changes ``state``; none from the goal."""
    if is_goal(layout, state):
        return []
    out = []
    for a in ACTIONS:
        nxt, term = step(layout, state, a)
        if nxt != state:
            out.append((a, nxt, term))
    return out


def reachable_states(layout: Layout, start: TaskState | None = None) -> list[TaskState]:
    """Every state reachable from ``start`` (default: the layout's start), in BFS order."""
    start = start if start is not None else layout.start
    seen = {start}
    order = [start]
    queue = deque([start])
    while queue:
        s = queue.popleft()
        for _, n, _ in successors(layout, s):
            if n not in seen:
                seen.add(n)
                order.append(n)
                queue.append(n)
    return order


def distances_to_goal(layout: Layout, states: Iterable[TaskState] | None = None) -> dict[TaskState, int]:
    """Exact cost-to-go h* (unit action costs) for every reachable state; unreachable-goal states are left out."""
    states = list(states) if states is not None else reachable_states(layout)
    preds: dict[TaskState, list[TaskState]] = {s: [] for s in states}
    for s in states:
        for _, n, _ in successors(layout, s):
            preds.setdefault(n, []).append(s)
    dist = {s: 0 for s in preds if is_goal(layout, s)}
    queue = deque(dist)
    while queue:
        s = queue.popleft()
        for p in preds.get(s, ()):
            if p not in dist:
                dist[p] = dist[s] + 1
                queue.append(p)
    return dist


def optimal_plan(layout: Layout, start: TaskState | None = None, dist: dict[TaskState, int] | None = None,
                 rng: np.random.Generator | None = None) -> list[int]:
    """An optimal action sequence from ``start`` to the goal (ties broken at random with ``rng``, else
    by action order). Raises :class:`LatmosDataError` if the goal is unreachable."""
    s = start if start is not None else layout.start
    dist = dist if dist is not None else distances_to_goal(layout, reachable_states(layout, s))
    if s not in dist:
        raise LatmosDataError(f"seed {layout.seed}: the goal is unreachable from {tuple(s)}")
    plan = []
    while not is_goal(layout, s):
        best = [(a, n) for a, n, _ in successors(layout, s) if dist.get(n, -1) == dist[s] - 1]
        a, s = best[int(rng.integers(len(best)))] if rng is not None else best[0]
        plan.append(a)
    return plan


def optimal_length(layout: Layout, start: TaskState | None = None) -> int:
    """Length of a shortest plan (BFS) from ``start`` (default: the layout's start)."""
    s = start if start is not None else layout.start
    dist = distances_to_goal(layout, reachable_states(layout, s))
    if s not in dist:
        raise LatmosDataError(f"seed {layout.seed}: the goal is unreachable")
    return dist[s]


class ReplayResult(NamedTuple):
    reached_goal: bool
    steps: int
    reward: float
    final_state: TaskState


def replay_plan(env_id: str, seed: int, actions: Sequence[int], env: Any = None) -> ReplayResult:
    """Replay ``actions`` in a fresh real env ``reset(seed=seed)``; success = terminated with reward > 0."""
    env = env if env is not None else make_env(env_id)
    env.reset(seed=int(seed))
    reward, terminated, n = 0.0, False, 0
    for a in actions:
        _, r, terminated, truncated, _ = env.step(int(a))
        n += 1
        reward += float(r)
        if terminated or truncated:
            break
    return ReplayResult(bool(terminated and reward > 0 and n == len(actions)), n, reward, read_state(env))
