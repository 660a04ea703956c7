"""The configuration mechanism: typed loading and merging, precedence of the layers, validation
rules as one-line errors naming the key, the model section derived from TaskModelConfig."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import pytest

from pipeline.core.backbones import BACKBONES, build_backbone
from pipeline.core.config import config_digest, load_typed, packaged_names, parse_seeds, parse_set, to_yaml
from pipeline.core.errors import LatmosConfigError, require_int
from pipeline.core.model import TaskModel, TaskModelConfig
from pipeline.job.config import ModelSection, RunConfig, load_config


@dataclass
class _Inner:
    width: int = 4
    rate: float = 0.5

    def validate(self) -> None:
        require_int("width", self.width)


@dataclass
class _Outer:
    name: str = "x"
    inner: _Inner = field(default_factory=_Inner)


def _one_line(excinfo) -> str:
    msg = str(excinfo.value)
    assert "\n" not in msg
    return msg


def test_layers_defaults_file_flags_set(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: file\ninner: {width: 5, rate: 0.1}\n")
    assert load_typed(_Outer) == _Outer()
    assert load_typed(_Outer, f) == _Outer("file", _Inner(5, 0.1))
    got = load_typed(_Outer, f, flags={"inner.width": 6, "name": None}, overrides=["inner.width=7", "inner.rate=2e-1"])
    assert got == _Outer("file", _Inner(7, 0.2))  # --set after the flags; a None flag is not given
    assert load_typed(_Outer, f, flags={"inner.width": 6}).inner.width == 6


@pytest.mark.parametrize("text, overrides, match", [
    ("inner: {widht: 3}\n", None, r"c\.yaml: inner\.widht: Key 'widht' not in '_Inner'"),
    ("inner: {width: many}\n", None, r"c\.yaml: inner\.width: Value 'many' of type 'str' could not be converted"),
    ("inner: [1\n", None, r"c\.yaml: invalid YAML"),
    ("- 1\n", None, r"c\.yaml: expected a mapping at the top level"),
    ("", ["inner.width=0"], r"c\.yaml \+ --set: inner\.width must be an integer >= 1, got 0"),
    ("", ["inner.width"], r"--set 'inner.width': expected key=value"),
    ("", ["name.x=1"], r"--set"),
])
def test_errors_are_one_line_naming_file_and_key(tmp_path, text, overrides, match):
    f = tmp_path / "c.yaml"
    f.write_text(text)
    with pytest.raises(LatmosConfigError, match=match) as e:
        load_typed(_Outer, f, overrides=overrides)
    _one_line(e)


def test_unknown_names_and_missing_files(tmp_path):
    with pytest.raises(LatmosConfigError, match="unknown config 'nope'; packaged configs: demo") as e:
        load_typed(RunConfig, "nope")
    _one_line(e)
    with pytest.raises(LatmosConfigError, match="config file not found"):
        load_typed(RunConfig, tmp_path / "absent.yaml")
    assert {"demo", "egoexo-omnivore", "egoexo-egovlpv2"} <= set(packaged_names("pipeline", "configs"))


def test_model_section_is_task_model_config_minus_data_fields():
    ours = {f.name: f for f in dataclasses.fields(ModelSection)}
    theirs = {f.name: f for f in dataclasses.fields(TaskModelConfig)}
    assert set(theirs) - set(ours) == {"obs_shape", "meta", "next_vocab", "step_classes"}
    for name, f in ours.items():
        assert f.default == theirs[name].default, name
    assert ModelSection().max_len == TaskModelConfig(obs_shape=[1]).max_len
    cfg = load_config("demo", ["model.ssm_state=8", "model.encoder_concat=false", "model.input_norm=false",
                               "model.max_len=64", "model.positions=none", "model.encoder={type: mlp, out_dim: 4}"])
    m = cfg.model
    assert (m.ssm_state, m.encoder_concat, m.input_norm, m.max_len, m.positions) == (8, False, False, 64, "none")
    assert m.encoder == {"type": "mlp", "out_dim": 4}


@pytest.mark.parametrize("override, match", [
    ("model.num_heads=3", "model.num_heads: 3 does not divide hidden_dim"),
    ("model.dropout=1.0", r"model.dropout must be in \[0, 1\), got 1.0"),
    ("model.backbone=lstm", "model.backbone: unknown 'lstm'; choose attention, gru, ssm"),
    ("model.positions=learned", "model.positions: unknown 'learned'"),
    ("model.hidden_dim=0", "model.hidden_dim must be an integer >= 1"),
    ("train.max_epochs=0", "train.max_epochs must be an integer >= 1, got 0"),
    ("train.lr=0", "train.lr must be a finite number > 0"),
    ("train.batch_size=-4", "train.batch_size must be an integer >= 1"),
    ("keystep.holdout_fraction=1.0", r"keystep.holdout_fraction must be in \[0, 1\)"),
    ("keystep.max_epochs=0", "keystep.max_epochs must be an integer >= 1"),
    ("augment.swap_prob=1.5", r"augment.swap_prob must be in \[0, 1\]"),
    ("augment.mode=hard", "augment.mode: unknown negative family 'hard'"),
    ("augment.k_train=-1", "augment.k_train: must be >= 0, got -1"),
])
def test_run_config_rules(override, match):
    with pytest.raises(LatmosConfigError, match=match) as e:
        load_config("demo", [override])
    assert _one_line(e).startswith("configs/demo.yaml + --set: ")


def test_heads_rule_only_for_attention():
    load_config("demo", ["model.backbone=gru", "model.num_heads=3"])  # gru has no heads


def test_unknown_backbone_is_a_config_error():
    assert BACKBONES == ("attention", "gru", "ssm")
    with pytest.raises(LatmosConfigError, match="unknown backbone 'lstm'; choose attention, gru, ssm"):
        build_backbone("lstm", 8, 1, 2, None, 0.0, 16)
    with pytest.raises(LatmosConfigError, match="backbone: unknown 'lstm'"):
        TaskModel(TaskModelConfig(obs_shape=[4], backbone="lstm"))


def test_resolved_config_round_trips(tmp_path):
    cfg = load_config("egoexo-omnivore", ["seed=3", "model.ssm_state=4"], flags={"train.max_epochs": 2})
    saved = tmp_path / "config.yaml"
    saved.write_text(to_yaml(cfg))
    again = load_config(saved)
    assert again == cfg and config_digest(again) == config_digest(cfg)
    assert config_digest(load_config(saved, ["seed=4"])) != config_digest(cfg)


def test_parse_set_and_seeds():
    assert parse_set(["a.b=1", "c=x", "d=", "e=[1, 2]"]) == {"a.b": 1, "c": "x", "d": None, "e": [1, 2]}
    assert load_config("demo", ["train.lr=3e-4"]).train.lr == 3e-4  # YAML reads 3e-4 as text; the float field converts
    assert parse_seeds("0-3,7") == [0, 1, 2, 3, 7]
    for bad in ("3-1", "x", ""):
        with pytest.raises(LatmosConfigError):
            parse_seeds(bad)
