"""Planning stage with a model: cached step() vs re-running paths, training, evaluation, CLI."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.core.encoders import tile_vocabulary
from pipeline.core.errors import LatmosConfigError, LatmosModelError
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.planning.astar import LatmosHeuristic, ModelEvaluator, astar, make_heuristic
from pipeline.planning.demos import build_dataset, load_layouts
from pipeline.planning.env import load_layout
from pipeline.planning.evaluate import evaluate, load_planner_model
from pipeline.planning.layouts import LayoutOverlapError
from pipeline.planning.observations import ObservationFn
from pipeline.planning.train import PlannerTrainConfig, _loss, build_model, sequence_logits, train_planner, tree_loss

ENV8 = "MiniGrid-DoorKey-8x8-v0"
LATMOS = Path(sys.executable).with_name("latmos")
TINY = dict(train_seeds=[0, 1, 2], train_layouts=None, num_starts=2, hidden_dim=16, num_layers=1, num_heads=2, epochs=1,
            batch_size=64, cnn_channels=[4, 8], cnn_out=16)


def _random_model(obs_type: str, backbone: str, la) -> tuple[TaskModel, ObservationFn]:
    torch.manual_seed(0)
    obs_fn = ObservationFn(la, obs_type, 4)
    cfg = PlannerTrainConfig(obs_type=obs_type, backbone=backbone, **TINY)
    return build_model(cfg, obs_fn.shape, 4 if obs_type == "image" else None).eval(), obs_fn


@pytest.mark.parametrize("obs_type,backbone", [("vector", "attention"), ("vector", "gru"), ("image", "attention"),
                                               ("vector", "ssm")])
def test_cached_step_equals_rerunning_the_path(obs_type, backbone):
    la = load_layout(ENV8, 1001)
    model, obs_fn = _random_model(obs_type, backbone, la)
    res = astar(la, make_heuristic("latmos", la, obs_fn, model), keep_tree=True,
                max_expansions=25 if obs_type == "image" else 50)
    assert res.generated > 15
    # one batched step() per expansion that has children, plus the root
    with_kids = {n.parent for n in res.nodes if n.parent >= 0}
    assert res.model_calls == 1 + len(with_kids)
    rng = np.random.default_rng(0)
    for i in rng.choice(len(res.nodes), 10, replace=False):
        path, j = [], int(i)
        while j >= 0:
            path.append(res.nodes[j].state)
            j = res.nodes[j].parent
        obs = torch.from_numpy(obs_fn.batch(path[::-1]))[None]
        with torch.no_grad():
            out = model(obs)
        np.testing.assert_allclose(res.nodes[i].latent, out.latent[0, -1].numpy(), atol=1e-4, rtol=1e-4)
        assert abs(res.nodes[i].p_accept - float(out.p_accept[0, -1])) < 1e-5


def test_latmos_heuristic_values():
    la = load_layout(ENV8, 1002)
    model, obs_fn = _random_model("vector", "gru", la)
    h = LatmosHeuristic(ModelEvaluator(model, obs_fn))
    res = astar(la, h, keep_tree=True, max_expansions=20, lam=1.5)
    for n in res.nodes:
        assert n.h == -n.p_accept
    hl = LatmosHeuristic(ModelEvaluator(model, obs_fn), log=True)
    res = astar(la, hl, keep_tree=True, max_expansions=20)
    for n in res.nodes:
        assert n.h == pytest.approx(-np.log(n.p_accept), rel=1e-12)


def test_greedy_regime_is_the_papers_eq5_priority():
    """greedy with h = -P searches exactly as A* with eq. 5's gamma = -lambda*k - P as its heuristic."""

    class Eq5(LatmosHeuristic):
        def _h(self, node):
            return -1.5 * node.g - float(node.p_accept)

    la = load_layout(ENV8, 1002)
    model, obs_fn = _random_model("vector", "gru", la)
    greedy = astar(la, make_heuristic("latmos", la, obs_fn, model), max_expansions=300, lam=1.5)
    h = Eq5(ModelEvaluator(model, obs_fn))
    h.name = "eq5"  # not a latmos name: runs in the astar regime, f = g + h
    eq5 = astar(la, h, max_expansions=300)
    assert greedy.expansions == eq5.expansions and greedy.actions == eq5.actions and greedy.generated == eq5.generated


def test_sequence_logits_equal_forward():
    layouts = load_layouts(ENV8, [0, 1])
    for obs_type in ("vector", "image"):
        ds = build_dataset(layouts, obs_type, num_starts=2, seed=0, tile_size=4)
        model = build_model(PlannerTrainConfig(obs_type=obs_type, **TINY), ds.obs_shape, 4).eval().double()
        sel = list(range(0, len(ds), max(1, len(ds) // 6)))[:6]
        t = max(len(ds.sequences[j]) for j in sel)
        idx = torch.zeros(len(sel), t, dtype=torch.long)
        mask = torch.zeros(len(sel), t, dtype=torch.bool)
        for r, j in enumerate(sel):
            idx[r, : len(ds.sequences[j])] = torch.from_numpy(ds.sequences[j])
            mask[r, : len(ds.sequences[j])] = True
        table = torch.from_numpy(ds.table)
        table = table.double() if table.is_floating_point() else table  # float64: equal to rounding on any CPU
        with torch.no_grad():
            a = sequence_logits(model, table, idx, mask)
            b = model(table[idx], mask).accept_logits
        np.testing.assert_allclose(a[mask].numpy(), b[mask].numpy(), rtol=1e-10, atol=1e-12)
        if obs_type == "image":  # frames as tile ids: the same logits, in eval and in training mode
            vocab, ids = tile_vocabulary(ds.table, 4)
            tiles = (torch.from_numpy(vocab), torch.from_numpy(ids))
            for train in (False, True):
                model.train(train)
                with torch.no_grad():
                    c = sequence_logits(model, table, idx, mask, tiles)
                    d = sequence_logits(model, table, idx, mask)
                np.testing.assert_allclose(c[mask].numpy(), d[mask].numpy(), rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("obs_type", ["vector", "image"])
def test_prefix_tree_loss_equals_the_sequence_loss(obs_type):
    """batching='tree': the loss, its gradients and the step counts equal the padded per-sequence loss
    (in float64, so the two summation orders agree to rounding on any CPU)."""
    ds = build_dataset(load_layouts(ENV8, [0, 1]), obs_type, num_starts=3, seed=0, tile_size=4)
    groups = ds.groups()
    assert sum(len(g) for g in groups) == len(ds) and all(ds.is_positive[g[0]] and not ds.is_positive[g[1:]].any()
                                                          for g in groups)
    for g in groups:  # every negative continues its positive's prefix
        for j in g[1:]:
            k = ds.branch[j]
            assert ds.parent[j] == g[0] and np.array_equal(ds.sequences[j][:k], ds.sequences[g[0]][:k])
    torch.manual_seed(0)
    model = build_model(PlannerTrainConfig(obs_type=obs_type, hidden_dim=16, num_layers=2, cnn_channels=[4, 8]),
                        ds.obs_shape, 4).train().double()
    table = torch.from_numpy(ds.table)
    table = table.double() if table.is_floating_point() else table
    tiles = None
    if obs_type == "image":
        vocab, ids = tile_vocabulary(ds.table, 4)
        tiles = (torch.from_numpy(vocab), torch.from_numpy(ids))
    sel = groups[:4]
    loss_t, correct_t, steps_t = tree_loss(model, table, ds, sel, tiles)
    rows = np.concatenate(sel)
    t = max(len(ds.sequences[j]) for j in rows)
    idx, lab = torch.zeros(len(rows), t, dtype=torch.long), torch.zeros(len(rows), t, dtype=torch.long)
    mask = torch.zeros(len(rows), t, dtype=torch.bool)
    for r, j in enumerate(rows):
        n = len(ds.sequences[j])
        idx[r, :n], lab[r, :n], mask[r, :n] = torch.from_numpy(ds.sequences[j]), torch.from_numpy(ds.labels[j]), True
    loss_b, correct_b = _loss(sequence_logits(model, table, idx, mask, tiles), lab, mask)
    assert loss_t.dtype == torch.float64
    assert abs(float(loss_t.detach()) - float(loss_b.detach())) <= 1e-12 * max(1.0, abs(float(loss_b.detach())))
    assert correct_t == int(correct_b) and steps_t == int(mask.sum())
    params = list(model.parameters())
    for a, b in zip(torch.autograd.grad(loss_t, params), torch.autograd.grad(loss_b, params)):
        assert torch.allclose(a, b, rtol=1e-9, atol=1e-12 * max(1.0, float(b.abs().max())))


def test_prefix_tree_training_is_seeded_and_needs_gru():
    cfg = dict(obs_type="vector", batching="tree", seed=5, **TINY)
    r1, r2 = train_planner(PlannerTrainConfig(**cfg)), train_planner(PlannerTrainConfig(**cfg))
    assert all(torch.equal(a, b) for a, b in zip(r1.model.state_dict().values(), r2.model.state_dict().values()))
    assert r1.history[-1]["loss"] > 0
    with pytest.raises(LatmosConfigError, match="need the gru backbone"):
        train_planner(PlannerTrainConfig(**{**cfg, "backbone": "attention"}))
    with pytest.raises(LatmosConfigError, match="unknown batching"):
        train_planner(PlannerTrainConfig(**{**cfg, "batching": "sorted"}))
    with pytest.raises(LatmosConfigError, match="need dropout 0"):
        train_planner(PlannerTrainConfig(**{**cfg, "dropout": 0.1}))
    with pytest.raises(LatmosConfigError, match="non-empty list of positive ints"):
        PlannerTrainConfig(obs_type="image", cnn_channels=[]).validate()


def test_keypoints_need_the_patch_image_encoder():
    with pytest.raises(LatmosConfigError, match="keypoints need image observations"):
        PlannerTrainConfig(obs_type="vector", keypoints=True).validate()
    with pytest.raises(LatmosConfigError, match="keypoints need image observations"):
        PlannerTrainConfig(obs_type="image", image_encoder="cnn", keypoints=True).validate()
    PlannerTrainConfig(obs_type="image", keypoints=True).validate()


def test_training_is_seeded_and_saves_planning_meta(tmp_path):
    r1 = train_planner(PlannerTrainConfig(obs_type="vector", seed=3, **TINY), tmp_path / "a")
    r2 = train_planner(PlannerTrainConfig(obs_type="vector", seed=3, **TINY))
    r3 = train_planner(PlannerTrainConfig(obs_type="vector", seed=4, **TINY))
    s1, s2, s3 = r1.model.state_dict(), r2.model.state_dict(), r3.model.state_dict()
    assert all(torch.equal(s1[k], s2[k]) for k in s1)
    assert not all(torch.equal(s1[k], s3[k]) for k in s1)
    m = load_planner_model(tmp_path / "a", "vector")
    meta = m.config.meta
    assert meta["obs_type"] == "vector" and meta["env_id"] == ENV8 and meta["train_seeds"] == [0, 1, 2]
    assert meta["training"]["train_seconds"] > 0 and meta["training"]["train_cpu_seconds"] > 0
    with pytest.raises(LatmosModelError, match="not --obs 'image'"):
        load_planner_model(tmp_path / "a", "image")


def test_image_model_learns_two_layouts():
    """The default LATMOS-v encoder (tile embedding + BatchNorm) fits 2 layouts far below the base-rate
    loss (~0.54, where the earlier stride-2/mean-pool encoder stayed)."""
    base = dict(obs_type="image", train_seeds=[0, 1], train_layouts=None, num_starts=15, epochs=12, batch_size=32, hidden_dim=32)
    res = train_planner(PlannerTrainConfig(**base))
    assert res.history[-1]["loss"] < 0.3 and res.history[-1]["step_accuracy"] > 0.9
    enc = res.model.config.encoder
    assert enc["patch"] == res.model.config.meta["tile_size"] == 4 and enc["pool"] == "flatten" and enc["batch_norm"]


def test_evaluate_replays_and_refuses_training_layouts(tmp_path):
    res = train_planner(PlannerTrainConfig(obs_type="image", **TINY))
    with pytest.raises(LayoutOverlapError, match="1 of the 2 evaluation seeds .*--allow-layout-overlap"):
        evaluate(ENV8, [2, 1000], "latmos", model=res.model, max_expansions=400)
    rep, results = evaluate(ENV8, [2, 1000], "latmos", model=res.model, max_expansions=400, keep_results=True,
                            allow_layout_overlap=True)
    assert [r.seed for r in rep.per_seed] == [2, 1000] and len(results) == 2
    for row, sr in zip(rep.per_seed, results):
        assert row.success == (sr.success and row.replay_reached_goal)
        if row.success:
            assert row.plan_length >= row.optimal_length and row.search_efficiency == row.expansions / row.plan_length
    rep2, _ = evaluate(ENV8, [1000, 1001], "staged")
    assert rep2.summary["success_rate"] == 1.0
    assert rep2.summary["mean_plan_length"] == rep2.summary["mean_optimal_length"]
    with pytest.raises(LatmosModelError, match="not 'vector'"):
        evaluate(ENV8, [1000], "latmos", model=res.model, obs_type="vector")


def test_non_taskmodel_dir_is_rejected(tmp_path):
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "model.safetensors").write_bytes(b"")
    with pytest.raises(LatmosModelError):
        load_planner_model(tmp_path)
    other = TaskModel(TaskModelConfig(obs_shape=[4], hidden_dim=8, num_layers=1, num_heads=2))
    other.save_pretrained(tmp_path / "other")
    with pytest.raises(LatmosModelError, match="not a planner model"):
        load_planner_model(tmp_path / "other")


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, HF_HUB_OFFLINE="1")
    return subprocess.run([str(LATMOS), "plan", *args], capture_output=True, text=True, env=env, timeout=300)


def test_cli_end_to_end(tmp_path, capsys):
    """``latmos plan train`` as a real console-script subprocess, then ``plan eval --json`` on its model."""
    out = tmp_path / "m"
    r = _cli("train", "--env", ENV8, "--obs", "vector", "--seeds", "0-2", "--layouts", "0", "--out", str(out),
             "--epochs", "1", "--starts", "3", "--hidden-dim", "16", "--num-layers", "1", "--no-progress")
    assert r.returncode == 0, r.stderr
    assert (out / "config.json").is_file() and "saved" in r.stdout
    rc, so, err = _main(capsys, "eval", "--model", str(out), "--env", ENV8, "--seeds", "1000-1002", "--layouts", "0",
                        "--heuristic", "latmos", "--json", "--max-expansions", "300", "--out", str(tmp_path / "rep"))
    assert rc == 0, err
    d = json.loads(so)
    assert {"seed", "success", "plan_length", "optimal_length", "expansions"} <= set(d["per_seed"][0])
    assert {"success_rate", "mean_expansions", "mean_plan_length", "mean_optimal_length",
            "search_efficiency"} <= set(d["summary"])
    assert len(d["per_seed"]) == 3 and json.loads((tmp_path / "rep" / "report.json").read_text()) == d


def _main(capsys, *args: str) -> tuple[int, str, str]:
    from pipeline.cli import main

    rc = main(["plan", *args])
    cap = capsys.readouterr()
    return rc, cap.out, cap.err


def test_cli_in_process_bad_input(tmp_path, capsys):
    """The same ``latmos`` entry point in-process (subprocesses are slow on a loaded machine)."""
    out = tmp_path / "m"
    train_planner(PlannerTrainConfig(obs_type="vector", **TINY), out)
    rc, so, _ = _main(capsys, "eval", "--env", ENV8, "--seeds", "1000-1001", "--layouts", "0", "--heuristic", "staged")
    assert rc == 0 and "success 1.000" in so and "E/K*" in so
    rc, _, err = _main(capsys, "eval", "--model", str(out), "--env", "MiniGrid-Nope-v0", "--seeds", "1000")
    assert rc == 2 and err.strip().startswith("error: unknown env id") and len(err.strip().splitlines()) == 1
    rc, _, err = _main(capsys, "eval", "--model", str(out), "--obs", "image", "--seeds", "1000")
    assert rc == 2 and "not --obs 'image'" in err and len(err.strip().splitlines()) == 1
    rc, _, err = _main(capsys, "eval", "--model", str(tmp_path), "--seeds", "1000")
    assert rc == 2 and "not a TaskModel directory" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(SystemExit) as e:  # a usage error: argparse's one line, exit 2
        _main(capsys, "eval", "--model", str(out), "--seeds", "1-x")
    err = capsys.readouterr().err
    assert e.value.code == 2 and "bad seed range" in err and len(err.strip().splitlines()) == 1
    rc, so, err = _main(capsys, "eval", "--model", str(out), "--seeds", "1-2", "--layouts", "0", "--max-expansions",
                        "50", "--json")
    assert rc == 2 and "2 of the 2 evaluation seeds" in err and "--allow-layout-overlap" in err
    rc, so, err = _main(capsys, "eval", "--model", str(out), "--seeds", "1-2", "--layouts", "0", "--max-expansions",
                        "50", "--json", "--allow-layout-overlap")
    assert rc == 0 and json.loads(so)["summary"]["num_seeds"] == 2
    rc, _, err = _main(capsys, "train", "--env", "MiniGrid-Nope-v0", "--obs", "vector", "--out", str(tmp_path / "x"))
    assert rc == 2 and "unknown env id" in err
    for channels, msg in (("0,4", "non-empty list of positive ints"), ("8,x", "expects comma-separated integers")):
        rc, _, err = _main(capsys, "train", "--obs", "image", "--cnn-channels", channels, "--out", str(tmp_path / "y"))
        assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1
    rc, _, err = _main(capsys, "train", "--obs", "vector", "--cnn-channels", "8,8", "--out", str(tmp_path / "z"))
    assert rc == 2 and "--cnn-channels needs --obs image" in err and len(err.strip().splitlines()) == 1
    with pytest.raises(LatmosConfigError, match="non-empty list of positive ints"):  # a JSON/YAML 2.5 is not cut to 2
        PlannerTrainConfig(obs_type="image", cnn_channels=[8, 2.5]).validate()


def test_plan_train_never_over_another_stage_output(tmp_path, capsys):
    """A directory holding the main job's training output (its MANIFEST) is refused, untouched; --force clears it."""
    out = tmp_path / "m"
    out.mkdir()
    (out / "MANIFEST.json").write_text(json.dumps({"stage": "train", "status": "complete", "inputs": {},
                                                   "config_digest": "x"}))
    (out / "model.safetensors").write_bytes(b"acceptance model")
    args = ("train", "--env", ENV8, "--obs", "vector", "--seeds", "0-1", "--layouts", "0", "--out", str(out),
            "--epochs", "1", "--starts", "2", "--hidden-dim", "16", "--num-layers", "1", "--no-progress")
    rc, _, err = _main(capsys, *args)
    assert rc == 2 and err.count("\n") == 1 and str(out) in err and "--force" in err
    assert (out / "model.safetensors").read_bytes() == b"acceptance model"
    rc, _, err = _main(capsys, *args, "--force")
    assert rc == 0, err
    assert json.loads((out / "MANIFEST.json").read_text())["stage"] == "plan-train" and (out / "config.json").is_file()
