"""Layout identity and layout-disjoint evaluation, search regimes, positive-only negative synthesis."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from pipeline.core.errors import LatmosConfigError
from pipeline.planning.astar import astar, default_regime, make_heuristic, priority_fn
from pipeline.planning.demos import demo_paths
from pipeline.planning.env import distances_to_goal, load_layout, make_env, optimal_length, replay_plan, successors
from pipeline.planning.layouts import (
    LayoutOverlapError,
    check_disjoint,
    distinct_seeds,
    draw_distinct_seeds,
    layout_keys,
    protocol_seeds,
)
from pipeline.planning.observations import ObservationFn

ENV8 = "MiniGrid-DoorKey-8x8-v0"


@pytest.fixture(scope="module")
def keys200():
    return layout_keys(ENV8, range(200))


# -- layout identity -------------------------------------------------------------------------------
def test_layout_key_is_walls_door_key_goal(keys200):
    env = make_env(ENV8)
    layouts = {s: load_layout(ENV8, s, env) for s in range(200)}
    by_key: dict[str, list[int]] = {}
    for s, k in keys200.items():
        by_key.setdefault(k, []).append(s)
    shared = [ss for ss in by_key.values() if len(ss) > 1]
    assert shared, "8x8 has 300 layouts: 200 seeds share some"
    for ss in shared:  # equal keys: equal walls, door, key, goal (the start may differ)
        a, b = layouts[ss[0]], layouts[ss[1]]
        assert np.array_equal(a.walls, b.walls) and (a.door_pos, a.key_pos, a.goal_pos) == (b.door_pos, b.key_pos,
                                                                                            b.goal_pos)
    fields = {(la.walls.tobytes(), la.door_pos, la.key_pos, la.goal_pos) for la in layouts.values()}
    assert len(fields) == len(by_key)  # different layouts: different keys
    la = layouts[0]
    assert dataclasses.replace(la, seed=999, start=la.start._replace(dir=(la.start.dir + 1) % 4)).key == la.key
    assert dataclasses.replace(la, key_pos=(la.key_pos[0], la.key_pos[1] + 1)).key != la.key
    walls = la.walls.copy()
    walls[la.door_pos[0], la.door_pos[1] - 1] = False
    assert dataclasses.replace(la, walls=walls).key != la.key


def test_distinct_seeds_and_exclusion(keys200):
    seeds = distinct_seeds(ENV8, list(range(200)))
    assert len(seeds) == len(set(keys200.values())) and len({keys200[s] for s in seeds}) == len(seeds)
    assert all(keys200[s] not in {keys200[t] for t in range(s)} for s in seeds)  # the first seed of each
    first = distinct_seeds(ENV8, list(range(200)), 10)
    rest = draw_distinct_seeds(ENV8, 20, 0, exclude={keys200[s] for s in first})
    assert not {keys200[s] for s in first} & set(layout_keys(ENV8, rest).values())
    with pytest.raises(LatmosConfigError, match="only .* distinct layouts"):
        distinct_seeds(ENV8, list(range(5)), 10)


def test_protocol_sets_are_layout_disjoint():
    p = protocol_seeds(ENV8, n_train=36, n_heldout=200)
    keys = {name: set(layout_keys(ENV8, seeds).values()) for name, seeds in p.items()}
    assert len(keys["train"]) == 36 and len(keys["heldout"]) == len(p["heldout"]) == 200
    assert len(keys["tune"]) == len(p["tune"]) > 20
    assert not keys["train"] & keys["tune"] and not keys["train"] & keys["heldout"] and not keys["tune"] & keys["heldout"]


def test_disjointness_check_refuses_with_count_and_flag(keys200):
    train = {keys200[s] for s in range(36)}
    shared = [s for s in range(100, 200) if keys200[s] in train]
    eval_keys = {s: keys200[s] for s in range(100, 200)}
    with pytest.raises(LayoutOverlapError) as e:
        check_disjoint(eval_keys, train)
    msg = str(e.value)
    assert msg.startswith(f"{len(shared)} of the 100 evaluation seeds") and "--allow-layout-overlap" in msg
    assert len(msg.splitlines()) == 1
    assert check_disjoint(eval_keys, train, allow=True) == shared
    assert check_disjoint({s: keys200[s] for s in range(100, 200) if s not in shared}, train) == []


# -- search regimes --------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["staged", "manhattan", "exact"])
def test_astar_is_optimal_and_weighted_astar_within_w(name):
    env = make_env(ENV8)
    for seed in range(1000, 1012):
        la = load_layout(ENV8, seed, env)
        opt = optimal_length(la)
        res = astar(la, make_heuristic(name, la), regime="astar")
        assert res.success and res.plan_length == opt
        for w in (1.5, 2.0, 5.0):
            wa = astar(la, make_heuristic(name, la), regime="wastar", weight=w)
            assert wa.success and opt <= wa.plan_length <= w * opt
            assert replay_plan(ENV8, seed, wa.actions).reached_goal


def test_weighted_astar_expands_no_more_than_astar_on_average():
    env = make_env(ENV8)
    e_a, e_w = [], []
    for seed in range(1000, 1012):
        la = load_layout(ENV8, seed, env)
        e_a.append(astar(la, make_heuristic("manhattan", la), regime="astar").expansions)
        e_w.append(astar(la, make_heuristic("manhattan", la), regime="wastar", weight=5.0).expansions)
    assert np.mean(e_w) < np.mean(e_a)


def test_greedy_follows_the_heuristic():
    env = make_env(ENV8)
    for seed in range(1000, 1006):
        la = load_layout(ENV8, seed, env)
        ex = astar(la, make_heuristic("exact", la), regime="greedy", lam=1.0)  # h* greedy: one branch
        assert ex.plan_length == optimal_length(la) and ex.expansions == ex.plan_length + 1
        for name in ("staged", "l2"):
            res = astar(la, make_heuristic(name, la, ObservationFn(la, "image", 4)), regime="greedy")
            assert res.success and replay_plan(ENV8, seed, res.actions).reached_goal
            assert res.plan_length >= optimal_length(la)


def test_regime_settings():
    assert default_regime("latmos") == default_regime("latmos-log") == "greedy" and default_regime("staged") == "astar"
    assert priority_fn("astar")(3, 2.5) == 5.5 and priority_fn("wastar", 2.0)(3, 2.5) == 8.0
    assert priority_fn("greedy", lam=1.5)(4, -0.25) == -0.25 - 0.5 * 4
    for bad, kw in (("wastar", {"weight": 0.5}), ("wastar", {"weight": float("nan")}), ("greedy", {"lam": float("inf")}),
                    ("bfs", {})):
        with pytest.raises(LatmosConfigError):
            priority_fn(bad, **kw)


# -- positive-only negatives -----------------------------------------------------------------------
def test_positive_only_negatives_never_continue_a_demonstration():
    env = make_env(ENV8)
    for seed in (0, 3, 7):
        la = load_layout(ENV8, seed, env)
        paths = demo_paths(la, 12, np.random.default_rng(seed), max_neg_len=3)
        pos = [p for p, _, ok in paths if ok]
        neg = [(p, y) for p, y, ok in paths if not ok]
        taken: dict = {}
        for p in pos:
            for a, b in zip(p, p[1:]):
                taken.setdefault(a, set()).add(b)
        prefixes = {tuple(p[: i + 1]) for p in pos for i in range(len(p))}
        assert len(pos) == 12 and len(neg) > 50
        for p, y in neg:
            k = y.index(0)
            assert all(y[:k]) and not any(y[k:]) and 1 <= len(y) - k <= 3
            assert tuple(p[:k]) in prefixes  # a kept demonstration prefix
            assert p[k] not in taken.get(p[k - 1], set())  # no demonstration takes this step there
            assert tuple(p[: k + 1]) not in prefixes  # so no negative is a demonstration's prefix continuation
            for a, b in zip(p, p[1:]):
                assert b in [n for _, n, _ in successors(la, a)]


def test_positive_only_negatives_are_seeded_and_use_no_oracle():
    env = make_env(ENV8)
    la = load_layout(ENV8, 5, env)
    a = demo_paths(la, 8, np.random.default_rng(1), max_neg_len=4)
    b = demo_paths(la, 8, np.random.default_rng(1), max_neg_len=4)
    c = demo_paths(la, 8, np.random.default_rng(2), max_neg_len=4)
    assert a == b and a != c
    # unlike the oracle rule, an optimal step that no demonstration took can start a negative
    dist = distances_to_goal(la)
    starts_optimal = [p for p, y, ok in demo_paths(la, 30, np.random.default_rng(0), max_neg_len=2)
                      if not ok and dist.get(p[y.index(0)], -1) == dist[p[y.index(0) - 1]] - 1]
    assert starts_optimal
    for p, y, ok in demo_paths(la, 30, np.random.default_rng(0), max_neg_len=2, negatives="oracle"):
        if not ok:
            assert dist.get(p[y.index(0)], -1) != dist[p[y.index(0) - 1]] - 1
    with pytest.raises(LatmosConfigError, match="unknown negative rule"):
        demo_paths(la, 2, np.random.default_rng(0), negatives="random")


# -- the CLI dialect -------------------------------------------------------------------------------
def _main(capsys, *args: str) -> tuple[int, str, str]:
    from pipeline.cli import main

    rc = main(["plan", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_config_out_dir_layouts_and_aliases(tmp_path, capsys):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text("num_starts: 2\nhidden_dim: 8\nnum_layers: 1\nepochs: 1\ntrain_layouts: 3\n")
    m = tmp_path / "m"
    rc, so, err = _main(capsys, "train", "--config", str(cfg), "--set", "lr=0.01", "--obs", "vector", "--seeds",
                        "0-9", "--out", str(m), "--no-progress", "--json")
    assert rc == 0, err
    assert json.loads(so)["num_sequences"] > 0
    meta = json.loads((m / "config.json").read_text())["meta"]
    assert len(meta["train_layout_keys"]) == 3 and meta["train_config"]["lr"] == 0.01
    assert "lr: 0.01" in (m / "config.yaml").read_text()
    rc, _, err = _main(capsys, "eval", "--model", str(m), "--seeds", "0-9", "--layouts", "0")
    assert rc == 2 and err.startswith("error: ") and "--allow-layout-overlap" in err and len(err.splitlines()) == 1
    out = tmp_path / "ev"
    rc, so, err = _main(capsys, "eval", "--model", str(m), "--seeds", "0-40", "--layouts", "4", "--heuristic",
                        "staged", "--regime", "wastar", "--weight", "2", "--out", str(out), "--json")
    assert rc == 0, err
    d = json.loads(so)
    assert json.loads((out / "report.json").read_text()) == d and d["regime"] == "wastar" and d["weight"] == 2.0
    train_keys = set(meta["train_layout_keys"])
    assert len({r["layout"] for r in d["per_seed"]}) == 4 and not {r["layout"] for r in d["per_seed"]} & train_keys
    assert {"expansions_per_optimal_step", "num_layouts", "search_efficiency"} <= set(d["summary"])
    rc, so, err = _main(capsys, "eval", "--seeds", "1000-1001", "--layouts", "0", "--heuristic", "staged", "--quiet",
                        "--out", str(tmp_path / "old.json"))
    assert rc == 0 and "--quiet is deprecated" in err and "a file) is deprecated" in err
    assert json.loads((tmp_path / "old.json").read_text())["summary"]["num_seeds"] == 2
    rc, _, err = _main(capsys, "train", "--set", "negatives=random", "--out", str(tmp_path / "x"))
    assert rc == 2 and "unknown negatives" in err and len(err.splitlines()) == 1
    rc, _, err = _main(capsys, "eval", "--heuristic", "staged", "--regime", "wastar", "--weight", "0.5", "--seeds",
                       "1000", "--layouts", "0")
    assert rc == 2 and "weight w >= 1" in err


@pytest.mark.parametrize("name", ["latmos-x-8x8", "latmos-v-8x8", "latmos-v-16x16"])
def test_packaged_planner_configs_load(name):
    from pipeline.core.config import load_typed
    from pipeline.planning.train import PlannerTrainConfig

    cfg = load_typed(PlannerTrainConfig, name, folder="configs/planning", overrides=["seed=3"])
    assert cfg.train_layouts == 36 and cfg.negatives == "positive" and cfg.seed == 3
