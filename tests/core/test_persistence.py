"""TaskModel persistence through huggingface_hub's PyTorchModelHubMixin: round trip, the directory
format written before the mixin (tests/core/data/model_format_v1), a Hub repo id read from a local
cache (offline), and one-line errors for bad directories."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from pipeline.core.errors import LatmosModelError
from pipeline.core.model import TaskModel, TaskModelConfig

V1 = Path(__file__).parent / "data" / "model_format_v1"


def _same_weights(model: TaskModel, weights: dict[str, torch.Tensor]) -> bool:
    state = model.state_dict()
    return set(state) == set(weights) and all(torch.equal(state[k], weights[k]) for k in state)


def test_directory_written_before_the_mixin_loads():
    m = TaskModel.from_pretrained(V1)
    raw = json.loads((V1 / "config.json").read_text())
    assert raw["model_type"] == "latmos-task-model"
    assert m.config == TaskModelConfig.from_dict(raw)
    assert m.config.encoder == {"type": "mlp", "out_dim": 4, "hidden": 8} and m.config.meta["source"] == "fixture"
    assert _same_weights(m, load_file(str(V1 / "model.safetensors")))
    assert not m.training


def test_round_trip_keeps_the_format(tmp_path):
    torch.manual_seed(0)
    cfg = TaskModelConfig(obs_shape=[5], hidden_dim=8, backbone="ssm", num_layers=1, num_heads=2, ssm_state=4,
                          input_norm=False, encoder_concat=False, encoder={"type": "mlp", "out_dim": 3, "hidden": 6},
                          meta={"k": [1, 2]})
    m = TaskModel(cfg)
    assert m.save_pretrained(tmp_path / "m") == tmp_path / "m"
    written = json.loads((tmp_path / "m" / "config.json").read_text())
    assert written == {"model_type": "latmos-task-model", **cfg.__dict__}  # today's config.json, model_type first
    assert list(written)[0] == "model_type"
    back = TaskModel.from_pretrained(tmp_path / "m", map_location="cpu")
    assert back.config == cfg and _same_weights(back, m.state_dict())
    assert callable(back.push_to_hub)


def _hub_cache(tmp_path: Path, repo_id: str, src: Path) -> Path:
    """A huggingface_hub cache holding ``repo_id`` at one commit (the layout hf_hub_download reads)."""
    cache = tmp_path / "hub"
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    commit = "0" * 40
    shutil.copytree(src, repo / "snapshots" / commit)
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    return cache


def test_repo_id_from_the_local_cache(tmp_path):
    cache = _hub_cache(tmp_path, "latmos/tiny", V1)
    m = TaskModel.from_pretrained("latmos/tiny", cache_dir=cache, local_files_only=True)
    assert _same_weights(m, load_file(str(V1 / "model.safetensors")))


def test_unknown_repo_id_is_one_line(tmp_path):
    with pytest.raises(LatmosModelError, match="not a TaskModel directory, and no config.json") as e:
        TaskModel.from_pretrained("latmos/absent", cache_dir=tmp_path, local_files_only=True)
    assert "\n" not in str(e.value)
    with pytest.raises(LatmosModelError, match="no/such/dir: not a TaskModel directory"):
        TaskModel.from_pretrained("no/such/dir")


@pytest.mark.parametrize("mutate, match", [
    (lambda d: (d / "config.json").write_text("{"), "invalid JSON"),
    (lambda d: (d / "config.json").write_text(json.dumps({**json.loads((d / "config.json").read_text()),
                                                          "hiden_dim": 3})), r"unknown keys \['hiden_dim'\]"),
    (lambda d: (d / "config.json").write_text(json.dumps({**json.loads((d / "config.json").read_text()),
                                                          "hidden_dim": 16})), "weights do not fit the config"),
    (lambda d: (d / "model.safetensors").unlink(), "not a TaskModel directory"),
])
def test_bad_directories_are_one_line(tmp_path, mutate, match):
    d = tmp_path / "m"
    shutil.copytree(V1, d)
    mutate(d)
    with pytest.raises(LatmosModelError, match=match) as e:
        TaskModel.from_pretrained(d)
    assert "\n" not in str(e.value)
