"""The fault matrix: bad input and faults across the main job's commands, driven through
``pipeline.cli.main`` in-process on the tiny world. Every case must exit 2 with one line
``error: <file or flag>: <problem>`` (no traceback, no silent result) and change no existing output."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.cli import main


def _rc(args: list[str]) -> int:
    """Exit status of ``latmos ARGS`` in-process (usage errors exit through argparse)."""
    try:
        return main(args)
    except SystemExit as e:
        return int(e.code)


def _snapshot(*dirs: Path) -> dict[str, str]:
    out = {}
    for d in dirs:
        for f in sorted(Path(d).rglob("*")) if Path(d).is_dir() else [Path(d)]:
            if f.is_file():
                out[str(f)] = hashlib.sha256(f.read_bytes()).hexdigest()
    return out


class World:
    """Shared inputs: the tiny table, its augment tables (k = 1, and k = 0), one trained tiny model,
    another table of the same shape (other embeddings), one with a NaN row."""

    def __init__(self, root: Path, table: Path, world: Path, cfg: Path) -> None:
        self.root, self.table, self.world, self.cfg = root, table, world, cfg
        self.aug, self.aug0, self.train = root / "aug", root / "aug0", root / "train"

    def path(self, name: str) -> Path:
        return self.root / name


@pytest.fixture(scope="module")
def w(tiny_table, tiny_world, tiny_config_yaml, tmp_path_factory) -> World:
    from pipeline.egoexo.store import read_segment_table, write_segment_table

    root = tmp_path_factory.mktemp("faults")
    x = World(root, tiny_table, tiny_world, tiny_config_yaml)
    assert main(["augment", "--features", str(tiny_table), "--out", str(x.aug), "--k-train", "1"]) == 0
    assert main(["augment", "--features", str(tiny_table), "--out", str(x.aug0), "--k-train", "0", "--k-val", "0"]) == 0
    assert main(["train", "--features", str(tiny_table), "--augment", str(x.aug), "--out", str(x.train), "--config",
                 str(tiny_config_yaml), "--max-epochs", "1", "--no-progress"]) == 0
    t = read_segment_table(tiny_table)
    write_segment_table(root / "other.parquet", t.meta, t.embeddings[::-1].copy(), t.provenance)
    (root / "nan").mkdir()
    nan_table = root / "nan" / "segments.parquet"
    shutil.copy(tiny_table, nan_table)
    _rewrite_embedding_row(nan_table, 7, np.nan)
    other_cfg = root / "other_cfg.yaml"
    other_cfg.write_text(tiny_config_yaml.read_text().replace("hidden_dim: 32", "hidden_dim: 16"))
    evil = root / "evil.ckpt"

    class Evil:
        def __reduce__(self):
            return (os.system, ("echo pwned > " + str(root / "pwned"),))

    torch.save({"state_dict": {}, "x": Evil()}, evil)
    return x


def _rewrite_embedding_row(path: Path, row: int, value: float) -> None:
    """Another tool rewrites the table, schema metadata kept, one embedding value changed."""
    import pyarrow.parquet as pq

    from pipeline.egoexo.store import embedding_array, embedding_dim

    t = pq.read_table(path)
    dim = embedding_dim(path, t.schema)
    emb = np.frombuffer(b"".join(t.column("embedding").to_pylist()), "<f4").reshape(-1, dim).copy()
    emb[row, 0] = value
    i = t.schema.get_field_index("embedding")
    t = t.set_column(i, t.schema.field("embedding"), embedding_array(emb))
    pq.write_table(t, path)


def _train(w: World, out: Path, *extra: str, features: Path | None = None, aug: Path | None = None) -> list[str]:
    return ["train", "--features", str(features or w.table), "--augment", str(aug or w.aug), "--out", str(out),
            "--config", str(w.cfg), "--no-progress", *extra]


def _evaluate(w: World, out: Path, features: Path | None = None, aug: Path | None = None) -> list[str]:
    return ["evaluate", "--features", str(features or w.table), "--model", str(w.train / "model"), "--augment",
            str(aug or w.aug), "--out", str(out), "--train-dir", str(w.train)]


def _copy_once(w: World, name: str, src: Path) -> tuple[Path, bool]:
    """A copy of ``src`` under the world's scratch dir, made on first use; True when just made."""
    d = w.path(name)
    if d.exists():
        return d, False
    shutil.copytree(src, d)
    return d, True


def _bad_rows_aug(w: World) -> Path:
    from pipeline.job.augment import read_sequences, write_sequences

    d, fresh = _copy_once(w, "aug_rows", w.aug)
    if fresh:
        s = read_sequences(d / "val.parquet")
        s.rows = s.rows + 100_000
        write_sequences(d / "val.parquet", s)
    return d


def _foreign_dir(w: World) -> Path:
    d = w.path("notes")
    d.mkdir(exist_ok=True)
    (d / "my_notes.txt").write_text("mine")
    return d


def _model_with_bad_config(w: World) -> Path:
    d, fresh = _copy_once(w, "model_badcfg", w.train / "model")
    if fresh:
        cfg = json.loads((d / "config.json").read_text())
        cfg["hidden_dim"] = "wide"
        (d / "config.json").write_text(json.dumps(cfg))
    return d


def _bad_manifest(w: World) -> Path:
    d = w.path("badman")
    d.mkdir(exist_ok=True)
    (d / "MANIFEST.json").write_text("{not json")
    return d


# (id, argv builder, text the one-line error must hold: the file or flag and the problem)
CASES: list[tuple[str, Callable[[World], list[str]], str]] = [
    ("config-wrong-type", lambda w: _train(w, w.path("t20"), "--set", "train.lr=fast"), "train.lr"),
    ("heads-do-not-divide", lambda w: _train(w, w.path("t21"), "--set", "model.num_heads=3"),
     "model.num_heads: 3 does not divide hidden_dim"),
    ("model-config-wrong-type", lambda w: ["keystep", "--features", str(w.table), "--model",
                                          str(_model_with_bad_config(w)), "--out", str(w.path("k20"))],
     "model_badcfg"),
    ("train-epochs-0", lambda w: _train(w, w.path("t1"), "--max-epochs", "0"), "--max-epochs: 0 is not >= 1"),
    ("train-epochs-neg", lambda w: _train(w, w.path("t1"), "--max-epochs", "-1"), "--max-epochs: -1 is not >= 1"),
    ("run-epochs-0", lambda w: ["run", "--out", str(w.path("r1")), "--max-epochs", "0"], "--max-epochs: 0 is not >= 1"),
    ("train-k-train-0", lambda w: _train(w, w.path("t1"), aug=w.aug0), "aug0/train.parquet: no negative sequences"),
    ("evaluate-k-val-0", lambda w: _evaluate(w, w.path("e1"), aug=w.aug0), "aug0/val.parquet: no negative sequences"),
    ("train-other-table", lambda w: _train(w, w.path("t1"), features=w.path("other.parquet")),
     "aug: augment tables made from another segment table"),
    ("evaluate-other-table", lambda w: _evaluate(w, w.path("e1"), features=w.path("other.parquet")),
     "aug: augment tables made from another segment table"),
    ("keystep-other-table", lambda w: ["keystep", "--features", str(w.path("other.parquet")), "--model",
                                       str(w.train / "model"), "--out", str(w.path("k1"))],
     "model: a model trained on another segment table"),
    ("nan-row", lambda w: ["augment", "--features", str(w.path("nan") / "segments.parquet"), "--out",
                           str(w.path("a1"))], "segments.parquet: embedding row 7 (take "),
    ("evaluate-rows-outside", lambda w: _evaluate(w, w.path("e1"), aug=_bad_rows_aug(w)),
     "aug_rows/val.parquet: row indices outside"),
    ("train-into-augment-dir", lambda w: _train(w, w.aug), "aug: holds the output of stage 'augment'"),
    ("augment-into-train-dir", lambda w: ["augment", "--features", str(w.table), "--out", str(w.train)],
     "train: holds the output of stage 'train'"),
    ("augment-other-config", lambda w: ["augment", "--features", str(w.table), "--out", str(w.aug), "--k-train", "3"],
     "aug: holds augment output made with another config"),
    ("train-into-foreign-files", lambda w: _train(w, _foreign_dir(w)), "notes: holds files that no latmos stage recorded"),
    ("bad-manifest", lambda w: ["augment", "--features", str(w.table), "--out", str(_bad_manifest(w))],
     "badman/MANIFEST.json: not a LATMOS manifest"),
    ("ckpt-missing", lambda w: _train(w, w.path("t2"), "--ckpt-path", str(w.path("none.ckpt"))),
     "none.ckpt: checkpoint not found"),
    ("ckpt-other-architecture", lambda w: ["train", "--features", str(w.table), "--augment", str(w.aug), "--out",
                                           str(w.path("t3")), "--config", str(w.path("other_cfg.yaml")), "--ckpt-path",
                                           str(w.train / "checkpoints" / "last.ckpt"), "--no-progress"],
     "last.ckpt: a checkpoint of another architecture (differs in hidden_dim"),
    ("resume-with-another-config", lambda w: ["train", "--features", str(w.table), "--augment", str(w.aug), "--out",
                                              str(w.train), "--config", str(w.path("other_cfg.yaml")), "--ckpt-path",
                                              str(w.train / "checkpoints" / "last.ckpt"), "--no-progress"],
     "train: holds train output made with another config"),
    ("ckpt-malicious-pickle", lambda w: _train(w, w.path("t4"), "--ckpt-path", str(w.path("evil.ckpt"))),
     "evil.ckpt: not a loadable Lightning checkpoint (weights_only load refused"),
    ("features-missing", lambda w: ["augment", "--features", str(w.path("nope.parquet")), "--out", str(w.path("a2"))],
     "nope.parquet: segment table not found"),
    ("model-missing", lambda w: ["keystep", "--features", str(w.table), "--model", str(w.path("nomodel")), "--out",
                                 str(w.path("k2"))], "nomodel: model directory not found"),
    ("augment-dir-missing", lambda w: _evaluate(w, w.path("e2"), aug=w.path("noaug")),
     "noaug/train.parquet: file not found"),
    ("extract-over-table", lambda w: ["extract", "--source", "omnivore", "--root", str(w.world), "--out", str(w.table),
                                      "--no-progress"], "segments.parquet: a segment table is already there"),
]
CASES += [
    ("train-bad-precision", lambda w: _train(w, w.path("t6"), "--precision", "bogus"), "train: invalid Trainer settings"),
    ("train-bad-strategy", lambda w: _train(w, w.path("t6"), "--strategy", "bogus"), "train: invalid Trainer settings"),
    ("ckpt-truncated", lambda w: _train(w, w.path("t7"), "--ckpt-path", str(_truncated_ckpt(w))),
     "cut.ckpt: not a loadable Lightning checkpoint"),
    ("features-empty-dir", lambda w: ["augment", "--features", str(_empty_dir(w)), "--out", str(w.path("a3"))],
     "empty: directory holds no .parquet part files"),
    ("out-is-a-file", lambda w: ["augment", "--features", str(w.table), "--out", str(w.path("other.parquet"))],
     "other.parquet: "),
    ("train-bad-devices", lambda w: _train(w, w.path("t8"), "--devices", "abc", "--accelerator", "cpu"),
     "train: invalid Trainer settings"),
    ("augment-k-negative", lambda w: ["augment", "--features", str(w.table), "--out", str(w.path("a4")), "--k-train",
                                      "-1"], "--k-train: -1 is not >= 0"),
    ("sequence-table-as-features", lambda w: ["augment", "--features", str(w.aug / "train.parquet"), "--out",
                                              str(w.path("a5"))], "train.parquet: no LATMOS provenance"),
    ("model-is-train-dir", lambda w: ["keystep", "--features", str(w.table), "--model", str(w.train), "--out",
                                      str(w.path("k3"))], "train: not a TaskModel directory"),
    ("keystep-root-missing", lambda w: ["keystep", "--features", str(w.table), "--model", str(w.train / "model"),
                                        "--out", str(w.path("k4")), "--root", str(w.path("nowhere"))],
     "nowhere: directory not found (given as root)"),
    ("evaluate-train-dir-missing", lambda w: [*_evaluate(w, w.path("e3"))[:-1], str(w.path("nowhere"))],
     "nowhere: directory not found (given as train_dir)"),
    ("ckpt-other-table", lambda w: _train(w, w.path("t9"), "--ckpt-path", str(w.train / "checkpoints" / "last.ckpt"),
                                          features=w.path("other.parquet"), aug=_other_aug(w)),
     "last.ckpt: a checkpoint trained on another segment table"),
    ("synth-into-foreign-files", lambda w: ["synth", "--out", str(_foreign_dir(w))],
     "notes: holds files that no latmos stage recorded"),
]


def _other_aug(w: World) -> Path:
    d = w.path("aug_other")
    if not d.exists():
        assert main(["augment", "--features", str(w.path("other.parquet")), "--out", str(d), "--k-train", "1"]) == 0
    return d


def _truncated_ckpt(w: World) -> Path:
    f = w.path("cut.ckpt")
    f.write_bytes((w.train / "checkpoints" / "last.ckpt").read_bytes()[:1000])
    return f


def _empty_dir(w: World) -> Path:
    (w.path("empty")).mkdir(exist_ok=True)
    return w.path("empty")


if not torch.cuda.is_available():
    CASES.append(("train-gpu-on-cpu", lambda w: _train(w, w.path("t5"), "--accelerator", "gpu"),
                  "train.accelerator: 'gpu' asked for, but this machine has no CUDA GPU"))


@pytest.mark.parametrize("argv, expect", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_fault(w, argv, expect, capsys):
    args = argv(w)
    guarded = [w.table, w.aug, w.aug0, w.train, w.path("other.parquet"), w.path("nan"), w.world]
    before = _snapshot(*guarded)
    capsys.readouterr()
    assert _rc(args) == 2
    err = capsys.readouterr().err.strip()
    lines = [ln for ln in err.splitlines() if not ln.startswith("warning: ")]
    assert len(lines) == 1 and lines[0].startswith("error: "), err
    assert expect in lines[0], lines[0]
    assert "Traceback" not in err
    assert _snapshot(*guarded) == before  # no existing output changed
    assert not w.path("pwned").exists()  # the malicious checkpoint never ran


def test_disk_full_while_augmenting_leaves_nothing_looking_complete(w, monkeypatch, capsys):
    import pyarrow.parquet as pq

    def full(*a, **k):
        raise OSError(errno.ENOSPC, "No space left on device", str(a[1]))

    monkeypatch.setattr(pq, "write_table", full)
    out = w.path("full")
    assert main(["augment", "--features", str(w.table), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and err.endswith(": no space left on the device") and "\n" not in err
    assert not (out / "train.parquet").exists() and not list(out.glob(".*.tmp"))
    assert not (out / "MANIFEST.json").exists()  # nothing written: the directory is left as it was (none)
    assert not out.exists()


@pytest.mark.parametrize("cmd", ["augment", "extract", "synth"])
def test_read_only_output_directory(w, monkeypatch, capsys, cmd):
    real_mkdir = Path.mkdir

    def ro(self, *a, **k):
        if str(self).startswith(str(w.path("ro"))):
            raise OSError(errno.EROFS, "Read-only file system", str(self))
        return real_mkdir(self, *a, **k)

    monkeypatch.setattr(Path, "mkdir", ro)
    out = w.path("ro") / "out"
    argv = {"augment": ["augment", "--features", str(w.table), "--out", str(out)],
            "extract": ["extract", "--source", "omnivore", "--root", str(w.world), "--out", str(out), "--no-progress"],
            "synth": ["synth", "--out", str(out)]}[cmd]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"error: {out}: read-only file system"


def test_a_second_run_into_a_locked_directory_is_refused(w, capsys):
    out = w.path("locked")
    out.mkdir()
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, os, socket, sys, time\n"
        f"fd = os.open({str(out / '.latmos.lock')!r}, os.O_RDWR | os.O_CREAT)\n"
        "fcntl.flock(fd, fcntl.LOCK_EX)\n"
        "os.write(fd, f'{os.getpid()} {socket.gethostname()}'.encode())\n"
        "print('held', flush=True)\n"
        "time.sleep(60)\n")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["augment", "--features", str(w.table), "--out", str(out)]) == 2
        err = capsys.readouterr().err.strip()
        assert err == f"error: {out}: in use by another latmos run (pid {holder.pid} on {os.uname().nodename}); " \
                      "wait for it to finish or use another --out"
        assert sorted(p.name for p in out.iterdir()) == [".latmos.lock"]
    finally:
        holder.kill()
        holder.wait()
    # the holder died without cleaning up: its lock is stale and taken over
    assert main(["augment", "--features", str(w.table), "--out", str(out)]) == 0
    m = json.loads((out / "MANIFEST.json").read_text())
    assert m["status"] == "complete" and f"stale lock of pid {holder.pid}" in m["lock_note"]
    assert not (out / ".latmos.lock").exists()


def test_force_clears_and_a_rerun_replaces(w, capsys):
    d = _foreign_dir(w)
    assert main(["augment", "--features", str(w.table), "--out", str(d), "--force"]) == 0
    assert not (d / "my_notes.txt").exists() and (d / "train.parquet").is_file()
    m = json.loads((d / "MANIFEST.json").read_text())
    assert m["stage"] == "augment" and m["status"] == "complete" and len(m["inputs"]["features"]) == 64
    (d / "stale_extra.txt").write_text("left by an older run of the same stage")
    assert main(["augment", "--features", str(w.table), "--out", str(d)]) == 0  # same stage, inputs, config
    assert not (d / "stale_extra.txt").exists()
    # --force never deletes an input that lies inside the directory
    inside = w.path("holds_input")
    inside.mkdir()
    shutil.copy(w.table, inside / "segments.parquet")
    (inside / "x.txt").write_text("x")
    capsys.readouterr()
    assert main(["augment", "--features", str(inside / "segments.parquet"), "--out", str(inside), "--force"]) == 2
    assert "clearing it would delete the input" in capsys.readouterr().err
    assert (inside / "segments.parquet").is_file()


def test_evaluate_into_a_run_directory_keeps_the_stage_directories(w, capsys):
    run = w.path("evalrun")
    assert main(["keystep", "--features", str(w.table), "--model", str(w.train / "model"), "--out",
                 str(run / "keystep"), "--config", str(w.cfg)]) == 0
    assert main(_evaluate(w, run)) == 0
    assert (run / "metrics.json").is_file() and (run / "keystep" / "keystep_summary.json").is_file()
    m = json.loads((run / "MANIFEST.json").read_text())
    assert m["stage"] == "evaluate" and m["status"] == "complete" and set(m["inputs"]) == {"features", "model", "augment"}
    (run / "plots" / "old_plot.png").write_bytes(b"stale")
    assert main([*_evaluate(w, run), "--force"]) == 0  # a clear keeps the nested stage directories
    assert (run / "keystep" / "keystep_summary.json").is_file() and not (run / "plots" / "old_plot.png").exists()


def test_duplicate_segments_in_a_keystep_json_are_counted_skips(w, tmp_path):
    from pipeline.egoexo.readers import SkipLog, load_keystep_takes

    root = tmp_path / "dup"
    shutil.copytree(w.world / "annotations", root / "annotations")
    shutil.copy(w.world / "takes.json", root / "takes.json")
    f = root / "annotations" / "keystep_train.json"
    data = json.loads(f.read_text())
    uid, take = next(iter(data["annotations"].items()))
    take["segments"].append(dict(take["segments"][0]))  # listed twice
    f.write_text(json.dumps(data))
    clean = {t.take_uid: len(t.segments) for t in load_keystep_takes(w.world, ("train",))}
    skips = SkipLog("read")
    got = {t.take_uid: len(t.segments) for t in load_keystep_takes(root, ("train",), skips)}
    assert got == clean
    assert skips.counts["duplicate segments (same take, times and step) dropped"] == 1


def test_two_runs_into_one_directory_at_once(w):
    """Two processes racing into one directory: each finishes or is refused on one line; the
    directory ends complete and readable, never mixed."""
    from pipeline.job.augment import read_sequences

    out = w.path("race")
    cmd = [sys.executable, "-c", "import sys; from pipeline.cli import main; sys.exit(main(sys.argv[1:]))",
           "augment", "--features", str(w.table), "--out", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    procs = [subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = [(p.wait(timeout=300), p.stderr.read()) for p in procs]
    assert any(rc == 0 for rc, _ in results)
    for rc, err in results:
        assert rc == 0 or (rc == 2 and "in use by another latmos run" in err and "Traceback" not in err), err
    assert json.loads((out / "MANIFEST.json").read_text())["status"] == "complete"
    assert len(read_sequences(out / "train.parquet")) > 0 and not (out / ".latmos.lock").exists()
