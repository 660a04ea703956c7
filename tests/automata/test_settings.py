"""Settings and presets: the YAML presets load through the shared typed loader; bad keys and values
fail in one line naming the key."""

from __future__ import annotations

import pytest

from pipeline.core.errors import LatmosConfigError


def test_presets_load_typed_with_overrides(tmp_path):
    from pipeline.automata.settings import Preset, Settings, load_preset, preset_names

    assert {"paper", "quick"} <= set(preset_names())
    q = load_preset("quick", ["train.epochs=2", "settings.guard_max_depth=3", "hidden_factors=[1, 2]"])
    assert isinstance(q, Preset) and q.train.epochs == 2 and q.train.max_seconds == 10.0
    assert q.settings.guard_max_depth == 3 and q.grid()["hidden_factors"] == [1.0, 2.0]
    assert q.grid()["train"] == {"epochs": 2, "max_seconds": 10.0}  # only what is set
    assert load_preset("paper").settings == Settings()
    path = tmp_path / "mine.yaml"
    path.write_text(load_preset_text())
    mine = load_preset(str(path))
    assert mine.tasks == ["ltl1"] and mine.settings.next_ratio == 0.5 and mine.settings.next_train.epochs == 50


def load_preset_text() -> str:
    return ("tasks: [ltl1]\nbackbones: [gru]\nhidden_factors: [1]\nrank_factors: [1]\ntable2_variants: []\n"
            "table2_hidden_factor: 1\ntable2_rank_factor: 1\npositive_tasks: []\npositive_backbones: []\n"
            "positive_hidden_factor: 1\nsettings: {next_ratio: 0.5, next_train: {epochs: 50}}\n")


@pytest.mark.parametrize("override, needle", [
    (["train.epochz=3"], "train.epochz: Key 'epochz' not in 'TrainOverrides'"),
    (["backbones=[gruu]"], "backbones: 'gruu' is not one of attention, gru, ssm"),
    (["table2_extract={base: [gru]}"], "table2_extract: variant 'base' is not in table2_variants"),
    (["train.epochs=0"], "epochs"),
    (["settings.guard_max_depth=0"], "settings.guard_max_depth: must be >= 1"),
    (["table2_variants=[noisy-x]"], "noisy-x"),
])
def test_bad_preset_values_are_one_line(override, needle):
    from pipeline.automata.settings import load_preset

    with pytest.raises(LatmosConfigError) as e:
        load_preset("paper", override)
    assert needle in str(e.value) and "\n" not in str(e.value)
    with pytest.raises(LatmosConfigError, match="unknown config 'nope'; packaged configs: paper, quick"):
        load_preset("nope")


def test_each_variant_gets_its_dropout_from_the_settings():
    """clean_dropout: the paper protocol's noise-free variants; noisy_dropout: noisy ones; none on positive."""
    from pipeline.automata.settings import Settings
    from pipeline.automata.spec import resolve_cell

    st = Settings(clean_dropout=0.15, noisy_dropout=0.25)
    got = {(v, proto): resolve_cell("random-4-2-s0", v, "gru", 1, 0, proto, settings=st)[0].dropout
           for v, proto in (("base", "paper"), ("novel", "paper"), ("novel-edge", "paper"),
                            ("noisy-0.1", "paper"), ("base", "positive"))}
    assert got == {("base", "paper"): 0.15, ("novel", "paper"): 0.15, ("novel-edge", "paper"): 0.15,
                   ("noisy-0.1", "paper"): 0.25, ("base", "positive"): 0.0}
    assert resolve_cell("random-4-2-s0", "base", "gru", 1, 0, "paper")[0].dropout == 0.0  # the v1 default
    with pytest.raises(LatmosConfigError, match="clean_dropout"):
        Settings(clean_dropout=-0.1).validate()
