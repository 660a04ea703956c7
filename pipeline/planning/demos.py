"""Training data from positive demonstrations on DoorKey layouts (paper §III-A, LATMOS rule).

For every training layout (an env seed) we draw random start states among the states reachable
from the env's start. From each start:

* **positive**: a demonstration — a plan from a planner (BFS, ties broken at random) to the goal;
  every prefix is labelled 1;
* **negatives** (the LATMOS rule): keep the prefix ``s_0..s_k`` (labels 1) and continue with random
  feasible actions (labels 0). Two rules for the first deviating step (``negatives``):

  - ``positive`` (default, the paper's claim): a successor of ``s_k`` that **no demonstration** of
    this layout takes from ``s_k`` — no oracle is asked whether it is optimal (an optimal tie that no
    demonstration took is a negative), only the demonstrations are used;
  - ``oracle``: a successor that does *not* lower the BFS cost-to-go, so a "negative" step is never an
    optimal one and ``P(accept | prefix)`` means "this prefix begins an optimal plan".

  Every later step is labelled 0 too.

Sequences are stored as indices into an observation table of unique (layout, state) pairs, so the
image encoder only runs once per distinct frame in a batch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.core.errors import LatmosConfigError
from pipeline.planning.env import (
    Layout,
    TaskState,
    distances_to_goal,
    is_goal,
    load_layout,
    make_env,
    reachable_states,
    successors,
)
from pipeline.planning.observations import ObservationFn

__all__ = ["DemoDataset", "build_dataset", "load_layouts", "demo_paths", "NEGATIVE_RULES"]

NEGATIVE_RULES = ("positive", "oracle")


@dataclass
class DemoDataset:
    """Index sequences over an observation table.

    Attributes:
        table: ``[N, *obs_shape]`` observations of the distinct (layout, state) pairs.
        sequences: list of int64 arrays of table indices (one observation per step, start included).
        labels: list of int64 0/1 arrays (per-prefix acceptance labels), same lengths.
        is_positive: bool per sequence (a whole positive demonstration).
        obs_shape: the model's ``obs_shape``.
        parent: per sequence, the index of the positive demonstration it branches from (itself for a
            positive): a negative is ``parent``'s first ``branch`` steps, then its own tail.
        branch: per sequence, the length of the prefix shared with ``parent`` (a positive: its length).
    """

    table: np.ndarray
    sequences: list[np.ndarray]
    labels: list[np.ndarray]
    is_positive: np.ndarray
    obs_shape: list[int]
    parent: np.ndarray
    branch: np.ndarray

    def groups(self) -> list[np.ndarray]:
        """Sequence indices per demonstration: the positive first, then the negatives branching from it."""
        order = np.argsort(self.parent, kind="stable")
        cuts = np.flatnonzero(np.diff(self.parent[order])) + 1
        return [g[np.argsort(~self.is_positive[g], kind="stable")] for g in np.split(order, cuts)]

    def __len__(self) -> int:
        return len(self.sequences)

    @property
    def num_steps(self) -> int:
        return int(sum(len(s) for s in self.sequences))


def load_layouts(env_id: str, seeds: list[int]) -> list[Layout]:
    env = make_env(env_id)
    return [load_layout(env_id, s, env) for s in seeds]


def _negative(path: list[TaskState], k: int, wrong: list[TaskState], n_new: int, layout: Layout,
              rng: np.random.Generator) -> tuple[list[TaskState], list[int], bool]:
    """``path[:k+1]`` (labels 1), a deviating successor drawn from ``wrong``, then random feasible steps
    up to ``n_new`` new states in all (labels 0)."""
    neg = list(path[: k + 1])
    cur = wrong[int(rng.integers(len(wrong)))]
    neg.append(cur)
    while len(neg) < k + 1 + n_new:
        succ = successors(layout, cur)
        if not succ:
            break
        cur = succ[int(rng.integers(len(succ)))][1]
        neg.append(cur)
    return neg, [1] * (k + 1) + [0] * (len(neg) - k - 1), False


def demo_paths(layout: Layout, num_starts: int, rng: np.random.Generator, max_neg_len: int | None = None,
               negatives: str = "positive") -> list[tuple[list[TaskState], list[int], bool]]:
    """Positive and negative state paths with labels for one layout.

    Args:
        num_starts: random start states (uniform over reachable non-goal states, the env's own start
            always included).
        max_neg_len: random continuation length after the deviation point, including the deviating
            step (default: the rest of the demonstration's length, as in the paper).
        negatives: ``positive`` (deviate with a step no demonstration takes there) or ``oracle``
            (deviate with a non-optimal step); see the module docstring.

    Returns:
        ``(states, labels, is_positive)`` triples: each positive, then the negatives of its prefixes.
    """
    if negatives not in NEGATIVE_RULES:
        raise LatmosConfigError(f"unknown negative rule {negatives!r}; choose positive or oracle")
    states = reachable_states(layout)
    dist = distances_to_goal(layout, states)
    pool = [s for s in states if s in dist and not is_goal(layout, s)]
    picks = [layout.start] + [pool[i] for i in rng.choice(len(pool), size=max(0, num_starts - 1), replace=True)]

    def demonstrate(s: TaskState) -> list[TaskState]:
        path = [s]
        while not is_goal(layout, s):
            best = [n for _, n, _ in successors(layout, s) if dist.get(n, -1) == dist[s] - 1]
            s = best[int(rng.integers(len(best)))]
            path.append(s)
        return path

    def n_new(path: list[TaskState], k: int) -> int:
        return max(1, len(path) - k - 1 if max_neg_len is None else int(rng.integers(1, max_neg_len + 1)))

    out: list[tuple[list[TaskState], list[int], bool]] = []
    if negatives == "oracle":  # one demonstration, then its negatives, start after start
        for s0 in picks:
            path = demonstrate(s0)
            out.append((path, [1] * len(path), True))
            for k, sk in enumerate(path):
                wrong = [n for _, n, _ in successors(layout, sk) if dist.get(n, -1) != dist[sk] - 1]
                if wrong:  # else the goal (no successors) or every action optimal
                    out.append(_negative(path, k, wrong, n_new(path, k), layout, rng))
        return out
    paths = [demonstrate(s0) for s0 in picks]
    taken: dict[TaskState, set[TaskState]] = {}  # what the demonstrations do from each state they visit
    for path in paths:
        for a, b in zip(path, path[1:]):
            taken.setdefault(a, set()).add(b)
    for path in paths:
        out.append((path, [1] * len(path), True))
        for k, sk in enumerate(path):
            wrong = [n for _, n, _ in successors(layout, sk) if n not in taken.get(sk, ())]
            if wrong:
                out.append(_negative(path, k, wrong, n_new(path, k), layout, rng))
    return out


def build_dataset(layouts: list[Layout], obs_type: str, num_starts: int = 40, seed: int = 0,
                  max_neg_len: int | None = 4, tile_size: int | None = None, negatives: str = "positive") -> DemoDataset:
    """The augmented demonstration set over ``layouts`` (see the module docstring)."""
    rng = np.random.default_rng(seed)
    index: dict[tuple[int, TaskState], int] = {}
    rows: list[np.ndarray] = []
    seqs, labs, pos, parent, branch = [], [], [], [], []
    obs_shape: list[int] | None = None
    for li, layout in enumerate(layouts):
        obs_fn = ObservationFn(layout, obs_type, tile_size)
        if obs_shape is None:
            obs_shape = obs_fn.shape
        for path, labels, positive in demo_paths(layout, num_starts, rng, max_neg_len, negatives):
            ids = []
            for s in path:
                key = (li, s)
                i = index.get(key)
                if i is None:
                    i = index[key] = len(rows)
                    rows.append(obs_fn(s))
                ids.append(i)
            ids = np.asarray(ids, dtype=np.int64)
            if positive:
                parent.append(len(seqs))
                branch.append(len(ids))
            else:  # demo_paths yields a positive, then the negatives that keep its prefixes
                k = int(sum(labels))
                if not np.array_equal(ids[:k], seqs[parent[-1]][:k]):
                    raise AssertionError("a negative does not continue its positive's prefix")
                parent.append(parent[-1])
                branch.append(k)
            seqs.append(ids)
            labs.append(np.asarray(labels, dtype=np.int64))
            pos.append(positive)
    table = np.stack(rows)
    return DemoDataset(table, seqs, labs, np.asarray(pos, dtype=bool), list(obs_shape or []),
                       np.asarray(parent, dtype=np.int64), np.asarray(branch, dtype=np.int64))
