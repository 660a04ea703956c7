"""Planning stage: env abstraction vs real MiniGrid, observations, A* optimality and counting."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.core.config import parse_seeds
from pipeline.core.errors import LatmosConfigError
from pipeline.planning.astar import astar, make_heuristic
from pipeline.planning.demos import build_dataset, demo_paths
from pipeline.planning.env import (
    ACTIONS,
    DOOR_LOCKED,
    check_env_id,
    distances_to_goal,
    is_goal,
    load_layout,
    make_env,
    optimal_length,
    optimal_plan,
    reachable_states,
    read_state,
    replay_plan,
    step,
    successors,
    write_state,
)
from pipeline.planning.observations import VECTOR_DIM, ImageRenderer, ObservationFn, vector_obs

ENV8 = "MiniGrid-DoorKey-8x8-v0"
ENV16 = "MiniGrid-DoorKey-16x16-v0"


@pytest.fixture(scope="module")
def env8():
    return make_env(ENV8, render_mode="rgb_array")


@pytest.fixture(scope="module")
def layouts8(env8):
    return [load_layout(ENV8, s, env8) for s in range(6)]


@pytest.mark.parametrize("env_id,seeds,per_seed", [(ENV8, range(8), 30), (ENV16, range(2), 30)])
def test_successor_function_matches_env_step(env_id, seeds, per_seed):
    env = make_env(env_id)
    rng = np.random.default_rng(0)
    checked = changed = 0
    for seed in seeds:
        layout = load_layout(env_id, seed, env)
        states = reachable_states(layout)
        assert len(set(states)) == len(states)
        picks = [states[i] for i in rng.choice(len(states), size=min(per_seed, len(states)), replace=False)]
        # make sure the interesting cases are in: facing the key, facing the door with/without key
        picks += [s for s in states if s.front() in (layout.key_pos, layout.door_pos)][:20]
        for s in picks:
            for a in ACTIONS:
                env.reset(seed=seed)
                write_state(env, layout, s)
                assert read_state(env) == s
                _, reward, terminated, _, _ = env.step(a)
                expected, term = step(layout, s, a)
                assert read_state(env) == expected, (seed, s, a)
                assert terminated == term and (reward > 0) == term
                checked += 1
                changed += expected != s
    assert checked > 250 and changed > 100


def test_successors_skip_noops_and_goal(layouts8):
    la = layouts8[0]
    for s in reachable_states(la)[:200]:
        succ = successors(la, s)
        assert all(n != s for _, n, _ in succ)
        if is_goal(la, s):
            assert succ == []
    goal = next(s for s in reachable_states(la) if is_goal(la, s))
    assert successors(la, goal) == []


def test_layout_reads_real_doorkey(layouts8):
    for la in layouts8:
        assert la.walls[0, :].all() and la.walls[-1, :].all() and la.walls[:, 0].all()  # real border walls
        assert la.goal_pos == (la.width - 2, la.height - 2)
        assert la.start.door == DOOR_LOCKED and not la.start.has_key
        assert not la.walls[la.door_pos] and la.walls[la.door_pos[0], 0]
    assert len({(la.key_pos, la.door_pos) for la in layouts8}) > 1  # seeds give different layouts


def test_optimal_plans_replay_in_real_env(env8):
    for seed in range(1000, 1010):
        la = load_layout(ENV8, seed, env8)
        plan = optimal_plan(la)
        assert len(plan) == optimal_length(la)
        r = replay_plan(ENV8, seed, plan)
        assert r.reached_goal and r.steps == len(plan)
        assert not replay_plan(ENV8, seed, plan[:-1]).reached_goal


def test_vector_observation(layouts8):
    la = layouts8[1]
    for s in reachable_states(la)[:100]:
        v = vector_obs(la, s)
        assert v.shape == (VECTOR_DIM,) and v.dtype == np.float32
        assert v.min() >= 0 and v.max() <= 1
        assert v[2:6].sum() == 1 and v[2 + s.dir] == 1
    # different states give different vectors (the vector determines the task state)
    vs = {vector_obs(la, s).tobytes() for s in reachable_states(la)}
    assert len(vs) == len(reachable_states(la))


def test_image_observation_is_minigrid_frame(env8, layouts8):
    la = layouts8[2]
    rng = np.random.default_rng(1)
    states = reachable_states(la)
    for tile in (4, 8):
        rend = ImageRenderer(la, tile)
        for i in rng.choice(len(states), 15, replace=False):
            s = states[i]
            env8.reset(seed=la.seed)
            write_state(env8, la, s)
            ref = env8.unwrapped.get_frame(highlight=False, tile_size=tile)
            np.testing.assert_array_equal(rend.frame_hwc(s), ref)
            assert rend(s).shape == (3, la.height * tile, la.width * tile) and rend(s).dtype == np.uint8


def test_oracle_demonstrations_follow_the_latmos_rule(layouts8):
    la = layouts8[3]
    dist = distances_to_goal(la)
    paths = demo_paths(la, 4, np.random.default_rng(0), max_neg_len=3, negatives="oracle")
    pos = [p for p in paths if p[2]]
    neg = [p for p in paths if not p[2]]
    assert len(pos) == 4 and len(neg) > 10
    assert pos[0][0][0] == la.start
    for states, labels, _ in pos:
        assert len(states) == dist[states[0]] + 1 and is_goal(la, states[-1]) and all(labels)
        assert all(dist[b] == dist[a] - 1 for a, b in zip(states, states[1:]))
    for states, labels, _ in neg:
        k = labels.index(0)
        assert all(labels[:k]) and not any(labels[k:]) and 1 <= len(labels) - k <= 3
        assert dist[states[k]] != dist[states[k - 1]] - 1  # the deviating step is never optimal
        assert all(dist[b] == dist[a] - 1 for a, b in zip(states[:k], states[1:k]))
        for a, b in zip(states, states[1:]):  # every step is a feasible transition
            assert b in [n for _, n, _ in successors(la, a)]
    ds = build_dataset(layouts8[:2], "vector", num_starts=3, seed=0)
    assert ds.table.shape[1:] == (VECTOR_DIM,) and len(ds.sequences) == len(ds.labels)
    assert max(max(s) for s in ds.sequences) == len(ds.table) - 1


@pytest.mark.parametrize("name", ["exact", "staged", "manhattan", "dijkstra"])
def test_astar_admissible_heuristics_return_optimal_plans(env8, name):
    for seed in range(1000, 1008):
        la = load_layout(ENV8, seed, env8)
        res = astar(la, make_heuristic(name, la))
        assert res.success and res.plan_length == optimal_length(la)
        assert replay_plan(ENV8, seed, res.actions).reached_goal
        if name == "exact":  # perfect heuristic, ties towards deeper nodes: a single branch
            assert res.expansions == res.plan_length + 1


def test_heuristics_are_admissible_and_consistent(layouts8):
    for la in layouts8[:3]:
        states = reachable_states(la)
        dist = distances_to_goal(la, states)
        for name in ("staged", "manhattan"):
            h = make_heuristic(name, la)
            hv = {s: h.value(type("N", (), {"state": s})()) for s in states}
            for s in states:
                assert hv[s] <= dist[s]
                for _, n, _ in successors(la, s):
                    assert hv[s] <= 1 + hv[n], (name, s, n)


def test_heuristic_ordering_in_expansions(env8):
    means = {}
    for name in ("exact", "staged", "manhattan", "dijkstra"):
        e = []
        for seed in range(1000, 1010):
            la = load_layout(ENV8, seed, env8)
            e.append(astar(la, make_heuristic(name, la)).expansions)
        means[name] = np.mean(e)
    assert means["exact"] < means["staged"] < means["manhattan"] < means["dijkstra"]


def test_expansion_and_generation_counting(env8):
    la = load_layout(ENV8, 1003, env8)
    for name in ("dijkstra", "staged", "l2"):
        res = astar(la, make_heuristic(name, la, ObservationFn(la, "image", 4)), keep_tree=True)
        expanded = [n for n in res.nodes if n.expanded]
        assert res.expansions == len(expanded)
        assert len({n.state for n in expanded}) == len(expanded)  # no re-expansion counted
        assert res.generated == len(res.nodes)  # every generated node, the root included
        assert all(res.nodes[n.parent].expanded for n in res.nodes if n.parent >= 0)
        assert res.nodes[res.path_ids[-1]].terminal and res.nodes[res.path_ids[0]].parent == -1
        # generated = root + children kept from each expansion (closed / non-improving ones dropped)
        kids = {}
        for n in res.nodes[1:]:
            kids[n.parent] = kids.get(n.parent, 0) + 1
        assert res.generated == 1 + sum(kids.values())
    small = astar(la, make_heuristic("dijkstra", la), max_expansions=10)
    assert not small.success and small.expansions == 10 and "gave up" in small.reason


def test_unknown_env_and_bad_seeds():
    with pytest.raises(LatmosConfigError, match="unknown env id"):
        check_env_id("MiniGrid-NoSuchEnv-v0")
    with pytest.raises(LatmosConfigError, match="not a DoorKey"):
        check_env_id("MiniGrid-Empty-8x8-v0")
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    for bad in ("a-b", "5-1", ""):
        with pytest.raises(LatmosConfigError):
            parse_seeds(bad)
    with pytest.raises(LatmosConfigError, match="unknown heuristic"):
        make_heuristic("nope", None)
