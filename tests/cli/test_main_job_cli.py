"""The main-job commands' shared dialect: --config/--set on every command, shortcut flags as config
keys, config.yaml beside the output, the output rule (summary, or one JSON object with --json),
deprecated aliases, one-line errors."""

from __future__ import annotations

import json

import pytest
import yaml

from pipeline.cli import main

# the required flags of each main-job command (paths need not exist: the config is read first)
COMMANDS = {
    "synth": ["--out", "OUT"],
    "extract": ["--source", "omnivore", "--root", "ROOT", "--out", "OUT"],
    "augment": ["--features", "F", "--out", "OUT"],
    "train": ["--features", "F", "--augment", "A", "--out", "OUT"],
    "keystep": ["--features", "F", "--model", "M", "--out", "OUT"],
    "evaluate": ["--features", "F", "--model", "M", "--augment", "A", "--out", "OUT"],
    "run": ["--out", "OUT"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_command_reads_config_and_set(command, tmp_path, capsys):
    args = [a.replace("OUT", str(tmp_path / "out")) for a in COMMANDS[command]]
    assert main([command, *args, "--set", "model.nhead=2"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --set: model.nhead: Key 'nhead' not in 'ModelSection'") and "\n" not in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("train: {lr: -1}\n")
    assert main([command, *args, "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"error: {bad}") and err.endswith(": train.lr must be a finite number > 0, got -1.0")
    assert not (tmp_path / "out").exists()  # nothing written before the config is good


def test_augment_honours_the_config_section(tiny_table, tmp_path, capsys):
    cfg = tmp_path / "aug.yaml"
    cfg.write_text("seed: 5\naugment: {k_train: 3, k_val: 2, mode: scenario, swap_prob: 0.0}\n")
    out = tmp_path / "a"
    assert main(["augment", "--features", str(tiny_table), "--out", str(out), "--config", str(cfg), "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    summary = json.loads((out / "augment_summary.json").read_text())
    assert (summary["k_train"], summary["k_val"], summary["mode"], summary["swap_prob"]) == (3, 2, "scenario", 0.0)
    assert printed["train"]["seed"] == 5 and printed["val"]["seed"] == 5 + 10007
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert {k: saved["augment"][k] for k in ("k_train", "k_val", "mode", "swap_prob")} == \
        {"k_train": 3, "k_val": 2, "mode": "scenario", "swap_prob": 0.0}
    assert saved["data"]["features"] == str(tiny_table) and saved["seed"] == 5
    # a shortcut flag beats the file, --set beats the flag
    out2 = tmp_path / "b"
    assert main(["augment", "--features", str(tiny_table), "--out", str(out2), "--config", str(cfg), "--k-train", "1",
                 "--mode", "uniform", "--set", "augment.mode=scenario"]) == 0
    summary = json.loads((out2 / "augment_summary.json").read_text())
    assert (summary["k_train"], summary["mode"]) == (1, "scenario")
    human = capsys.readouterr().out.splitlines()  # no --json: a short summary, key: value lines
    assert f"train.sequences: {summary['train']['sequences']}" in human
    with pytest.raises(json.JSONDecodeError):
        json.loads("\n".join(human))


def test_features_from_the_config(tiny_table, tmp_path, capsys):
    out = tmp_path / "a"
    assert main(["augment", "--out", str(out), "--set", f"data.features={tiny_table}", "--k-train", "0"]) == 0
    assert (out / "train.parquet").is_file()
    assert main(["augment", "--out", str(tmp_path / "c")]) == 2
    assert capsys.readouterr().err.strip() == \
        "error: --features is required (the flag, or its key in --config/--set)"


def test_synth_seed_reaches_the_world(tmp_path, monkeypatch, capsys):
    import pipeline.egoexo.synthetic as synthetic

    seen = {}

    class _Summary:
        def as_dict(self):
            return {"root": seen["out"], "seed": seen["seed"], "num_takes": 1, "bytes_written": 7}

    def fake(out, seed=0, config=None):
        seen.update(out=str(out), seed=seed, config=config)
        return _Summary()

    monkeypatch.setattr(synthetic, "generate_world", fake)
    assert main(["synth", "--out", str(tmp_path / "w"), "--seed", "4"]) == 0
    assert seen["seed"] == 4 and capsys.readouterr().out.splitlines() == [f"root: {tmp_path / 'w'}", "seed: 4",
                                                                          "num_takes: 1"]
    assert yaml.safe_load((tmp_path / "w" / "config.yaml").read_text())["data"]["synth_seed"] == 4
    assert main(["synth", "--out", str(tmp_path / "w"), "--set", "data.synth_seed=9"]) == 2  # another world's seed
    assert "--force" in capsys.readouterr().err
    assert main(["synth", "--out", str(tmp_path / "w2"), "--set", "data.synth_seed=9", "--json"]) == 0
    assert seen["seed"] == 9 and json.loads(capsys.readouterr().out)["bytes_written"] == 7
    assert seen["config"] == synthetic.SynthConfig()  # the embedded default unless --size
    assert main(["synth", "--out", str(tmp_path / "w3"), "--size", "eighth"]) == 0
    assert seen["config"] == synthetic.SynthConfig.named("eighth")
    assert yaml.safe_load((tmp_path / "w3" / "config.yaml").read_text())["data"]["synth_size"] == "eighth"
    capsys.readouterr()
    assert main(["synth", "--out", str(tmp_path / "w4"), "--size", "huge"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "data.synth_size: 'huge' is not one of default, small, eighth, quarter, half, full" in err[0]


def test_epochs_alias_warns_once(capsys):
    from pipeline.cli import build_parser

    for command in ("train", "run"):
        base = ["--out", "o"] + (["--augment", "a"] if command == "train" else [])
        args = build_parser().parse_args([command, *base, "--max-epochs", "3"])
        assert args.epochs == 3
        err = capsys.readouterr().err.strip().splitlines()
        assert err == ["warning: --max-epochs is deprecated; use --epochs"]
        assert build_parser().parse_args([command, *base, "--epochs", "2"]).epochs == 2
        assert capsys.readouterr().err == ""


def test_usage_errors_are_one_line(capsys):
    with pytest.raises(SystemExit) as e:
        main(["train", "--out", "o", "--augment", "a", "--epochs", "0"])
    assert e.value.code == 2
    assert capsys.readouterr().err.strip() == "error: latmos train: argument --epochs: 0 is not >= 1"


def test_extract_takes_source_and_root_from_the_config(tiny_world, tmp_path, capsys):
    cfg = tmp_path / "x.yaml"
    cfg.write_text(f"data: {{source: omnivore, root: {tiny_world}}}\n")
    out = tmp_path / "s.parquet"
    assert main(["extract", "--config", str(cfg), "--out", str(out), "--no-progress", "--json"]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["segments"] > 0 and out.is_file()
    saved = yaml.safe_load((tmp_path / "s.config.yaml").read_text())  # beside a single-file table
    assert saved["data"]["root"] == str(tiny_world) and saved["data"]["source"] == "omnivore"
    assert main(["extract", "--source", "omnivore", "--out", str(tmp_path / "d")]) == 2
    assert capsys.readouterr().err.strip() == "error: --root is required (the flag, or its key in --config/--set)"


def test_python_m_pipeline_cli(tmp_path):
    import subprocess
    import sys

    r = subprocess.run([sys.executable, "-m", "pipeline.cli", "augment", "--out", str(tmp_path), "--k-train", "-1",
                        "--features", "F"], capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == "error: latmos augment: argument --k-train: -1 is not >= 0"
