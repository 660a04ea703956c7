"""The extraction job with tiny random XCLIP / open_clip models over tiny mp4s in the real layout.

Covers: the real loading code by path (``save_pretrained`` directory; open_clip ``local-dir``),
failures with reasons (missing video, corrupt video, segment outside the video), video / text /
video+text round trip, resume after interruption (byte-identical parts), shard union == unsharded,
the single-file output, the precomputed sources through the same job, and the plug-in contract
(:func:`pipeline.egoexo.store.read_segment_table`).
"""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

import argparse
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")
pytest.importorskip("transformers")

import video_fixtures as vf
from video_fixtures import TakeSpec

from feature_extractors import job as jobmod
from feature_extractors.job import extract_features
from feature_extractors.video import sample_frame_indices
from pipeline.cli.extract import add_extract_arguments, extract_kwargs
from pipeline.core.errors import LatmosConfigError, LatmosDataError
from pipeline.egoexo.store import read_segment_table, table_files

SPECS = [
    # segments: inside, at the video end, past the end (clamped), outside the video (skipped)
    TakeSpec("uid-a", "take_a", "train", [(0, 1), (1, 2.5), (2.5, 4.0), (3.9, 6.0), (4.5, 5.0)], video_frames=40),
    TakeSpec("uid-b", "take_b", "train", [(1.0, 1.05), (0, 3)], video_frames=30, tint=80),  # a short segment
    TakeSpec("uid-c", "take_c", "val", [(0, 1)]),  # no video
    TakeSpec("uid-d", "take_d", "val", [(0, 1)], corrupt=True),
    TakeSpec("uid-e", "take_e", "val", [(0, 1), (1, 2)], video_frames=20, no_description=True, tint=160),
    TakeSpec("uid-f", "take_f", "train", [(0.5, 1.5), (1.5, 2.0)], video_frames=30, clips=True, tint=200),
    TakeSpec("uid-g", "take_g", "val", [(0, 0.5), (0.5, 1.2), (1.2, 2.0)], video_frames=21, tint=30),
]


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return vf.write_root(tmp_path_factory.mktemp("egoexo"), SPECS)


@pytest.fixture(scope="module")
def xclip_dir(tmp_path_factory) -> Path:
    return vf.tiny_xclip_dir(tmp_path_factory.mktemp("models") / "tiny-xclip")


@pytest.fixture(scope="module")
def openclip_dir(tmp_path_factory) -> Path:
    pytest.importorskip("open_clip")
    return vf.tiny_openclip_dir(tmp_path_factory.mktemp("models") / "tiny-openclip")


def _run(root, out, model, **kw):
    kw.setdefault("device", "cpu")
    kw.setdefault("batch_size", 3)
    kw.setdefault("takes_per_part", 2)
    return extract_features(kw.pop("source", "xclip"), root, out, progress=False, model=str(model), **kw)


@pytest.fixture(scope="module")
def video_run(root, xclip_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "xclip_video"
    return _run(root, out, xclip_dir), out


@pytest.fixture(scope="module")
def text_run(root, xclip_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "xclip_text"
    _run(root, out, xclip_dir, modality="text")
    return out


def _part_bytes(out: Path) -> dict[str, bytes]:
    return {f.name: f.read_bytes() for f in table_files(out)}


def test_xclip_video_table_and_reasons(video_run):
    summary, out = video_run
    t = read_segment_table(out, expect={"source": "xclip", "modality": "video", "frames_per_segment": 4})
    assert t.dim == 16 and np.allclose(np.linalg.norm(t.embeddings, axis=1), 1, atol=1e-5)
    rows = list(zip(t.meta["take_uid"], t.meta["segment_index"]))
    assert ("uid-a", 3) in rows and ("uid-a", 4) not in rows  # clamped kept, outside skipped
    assert {u for u, _ in rows} == {"uid-a", "uid-b", "uid-e", "uid-f", "uid-g"}
    assert summary.failed == {"uid-c": "missing video", "uid-d": "undecodable video (InvalidDataError)"}
    assert summary.skips.counts["segments skipped: segment outside the video"] == 1
    assert summary.skips.counts["segments clamped at the video end"] == 1  # (3.9, 6.0) of a 4 s video
    assert (summary.num_takes, summary.num_done, summary.num_segments) == (7, 5, len(t))
    assert "missing video" in summary.report() and "segment outside the video" in summary.report()
    prov = t.provenance
    assert prov["model"] == "tiny-xclip" and len(prov["weights_sha256"]) == 64 and prov["sampling"].startswith(
        "uniform-centers") and prov["packages"]["av"] and prov["preprocessing"]["size"] == {"shortest_edge": 32}
    # rows are ordered by take then time, as the store expects
    assert t.meta["take_uid"].is_monotonic_increasing


def test_xclip_video_matches_a_direct_forward(video_run, root, xclip_dir):
    import torch
    from transformers import AutoImageProcessor, XCLIPModel

    _, out = video_run
    t = read_segment_table(out)
    model = XCLIPModel.from_pretrained(xclip_dir).eval()
    proc = AutoImageProcessor.from_pretrained(xclip_dir)
    for uid, name, (s, e), row_seg in [("uid-a", "take_a", (2.5, 4.0), 2), ("uid-b", "take_b", (1.0, 1.05), 1)]:
        idx = sample_frame_indices(s, e, 4, 10.0, {"take_a": 40, "take_b": 30}[name])
        frames = vf.read_frames_full_for_test(vf.take_video_path(root, name), idx)
        pv = proc([list(frames)], return_tensors="pt")["pixel_values"]
        with torch.no_grad():
            ref = torch.nn.functional.normalize(model.get_video_features(pixel_values=pv).pooler_output, dim=-1)
        row = np.flatnonzero((t.meta["take_uid"] == uid).to_numpy() & (t.meta["segment_index"] == row_seg).to_numpy())
        assert np.allclose(t.embeddings[row[0]], ref[0].numpy(), atol=1e-5)


def test_video_text_round_trip(video_run, text_run, root, xclip_dir, tmp_path):
    import torch
    from transformers import AutoTokenizer, XCLIPModel

    _, vout = video_run
    _run(root, tmp_path / "vl", xclip_dir, modality="video+text")
    v, tx = read_segment_table(vout), read_segment_table(text_run, expect={"modality": "text"})
    vl = read_segment_table(tmp_path / "vl", expect={"modality": "video+text", "dim": 32})
    assert len(tx) == 16  # text needs no video: every segment of every take
    key = lambda tb: list(zip(tb.meta["take_uid"], tb.meta["segment_index"]))  # noqa: E731
    assert key(vl) == key(v)
    pos = {k: i for i, k in enumerate(key(tx))}
    rows = [pos[k] for k in key(vl)]
    assert np.array_equal(vl.embeddings[:, :16], v.embeddings)
    assert np.allclose(vl.embeddings[:, 16:], tx.embeddings[rows], atol=1e-6)
    assert np.allclose(np.linalg.norm(vl.embeddings, axis=1), np.sqrt(2), atol=1e-5)
    # the text half is the unconditioned text embedding; step_name stands in for a missing description
    model, tok = XCLIPModel.from_pretrained(xclip_dir).eval(), AutoTokenizer.from_pretrained(xclip_dir)
    i = pos[("uid-e", 0)]
    assert tx.meta["step_description"].isna().iloc[i]
    enc = tok([tx.meta["step_name"].iloc[i]], padding="max_length", max_length=77, return_tensors="pt")
    with torch.no_grad():
        ref = torch.nn.functional.normalize(model.get_text_features(**enc).pooler_output, dim=-1)[0].numpy()
    assert np.allclose(tx.embeddings[i], ref, atol=1e-5)


def test_text_conditioned_on_video_is_explicit(text_run, root, xclip_dir, tmp_path):
    _run(root, tmp_path / "cond", xclip_dir, modality="text", text_conditioned_on_video=True, takes_per_part=8)
    plain, cond = read_segment_table(text_run), read_segment_table(tmp_path / "cond")
    assert plain.provenance["text_conditioned_on_video"] is False and cond.provenance["text_conditioned_on_video"]
    assert len(cond) == 13  # needs the video: takes without a decodable one fail
    key = lambda tb: list(zip(tb.meta["take_uid"], tb.meta["segment_index"]))  # noqa: E731
    pos = {k: i for i, k in enumerate(key(plain))}
    same = plain.embeddings[[pos[k] for k in key(cond)]]
    assert not np.allclose(cond.embeddings, same, atol=1e-3)  # the prompt generator mixes in the video
    with pytest.raises(LatmosConfigError, match="text"):
        _run(root, tmp_path / "bad", xclip_dir, modality="video", text_conditioned_on_video=True)


def test_resume_after_interruption_is_byte_identical(video_run, root, xclip_dir, tmp_path, monkeypatch):
    _, ref_out = video_run
    out = tmp_path / "resumed"
    real = jobmod._finish_part
    calls = {"n": 0}

    def crash_after_two(*a, **k):
        if calls["n"] == 2:
            raise KeyboardInterrupt  # killed while part 2 was being assembled
        calls["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(jobmod, "_finish_part", crash_after_two)
    with pytest.raises(KeyboardInterrupt):
        _run(root, out, xclip_dir)
    monkeypatch.setattr(jobmod, "_finish_part", real)
    # debris of a kill: a temp file of the atomic writer and a truncated part nobody recorded
    (out / ".part-00002.parquet.x.tmp").write_bytes(b"half")
    (out / "part-00003.parquet").write_bytes(_part_bytes(ref_out)["part-00003.parquet"][:100])
    s = _run(root, out, xclip_dir)
    assert s.num_resumed == 2 and s.num_done == 5
    assert _part_bytes(out) == _part_bytes(ref_out)
    # a finished run reruns as a no-op
    s = _run(root, out, xclip_dir)
    assert s.num_resumed == s.num_done == 5 and _part_bytes(out) == _part_bytes(ref_out)


def test_kill_between_part_and_manifest(video_run, root, xclip_dir, tmp_path, monkeypatch):
    _, ref_out = video_run
    out = tmp_path / "killed"
    real = jobmod.atomic_write_json

    def die_on_third(path, obj):
        if die_on_third.n == 2:
            raise SystemExit(137)  # the part file is on disk, its manifest entry is not
        die_on_third.n += 1
        return real(path, obj)

    die_on_third.n = 0
    monkeypatch.setattr(jobmod, "atomic_write_json", die_on_third)
    with pytest.raises(SystemExit):
        _run(root, out, xclip_dir)
    monkeypatch.setattr(jobmod, "atomic_write_json", real)
    assert (out / "part-00002.parquet").exists()  # part 1 (two failed takes) has no file
    s = _run(root, out, xclip_dir)
    assert s.num_resumed == 2  # parts 0 and 1 (the two done takes of part 0); part 2 was recomputed
    assert _part_bytes(out) == _part_bytes(ref_out)


def test_shard_union_equals_unsharded(video_run, root, xclip_dir, tmp_path):
    _, ref_out = video_run
    out = tmp_path / "sharded"
    s0 = _run(root, out, xclip_dir, shard_index=0, num_shards=2)
    s1 = _run(root, out, xclip_dir, shard_index=1, num_shards=2)
    assert s0.num_takes + s1.num_takes == 7 and s0.failed.keys().isdisjoint(s1.failed.keys())
    ref, union = read_segment_table(ref_out), read_segment_table(out)
    assert union.meta.equals(ref.meta)
    assert union.embeddings.tobytes() == ref.embeddings.tobytes()
    assert sorted(p.name for p in table_files(out)) == sorted(p.name for p in table_files(ref_out))
    assert {union.provenance["shard"]} <= {0, 1}
    # the same parts serve a rerun with another shard count: nothing recomputed
    s = _run(root, out, xclip_dir)
    assert s.num_resumed == s.num_done == 5


@pytest.mark.slow
def test_workers_give_the_same_table(video_run, root, xclip_dir, tmp_path):
    _, ref_out = video_run
    _run(root, tmp_path / "w2", xclip_dir, num_workers=2)
    assert _part_bytes(tmp_path / "w2") == _part_bytes(ref_out)


def test_settings_mismatch_is_refused(video_run, root, xclip_dir, tmp_path):
    _, ref_out = video_run
    out = tmp_path / "copy"
    shutil.copytree(ref_out, out)
    with pytest.raises(LatmosConfigError, match="other settings"):
        _run(root, out, xclip_dir, batch_size=3, takes_per_part=3)
    s = _run(root, out, xclip_dir, takes_per_part=3, overwrite=True)
    assert s.num_resumed == 0 and len(read_segment_table(out)) == s.num_segments


def test_single_file_output(video_run, root, xclip_dir, tmp_path):
    _, ref_out = video_run
    out = tmp_path / "feats.parquet"
    s = _run(root, out, xclip_dir)
    assert out.is_file() and not (tmp_path / ".feats.parquet.parts").exists() and s.num_parts == 1
    a, b = read_segment_table(out), read_segment_table(ref_out)
    assert a.meta.equals(b.meta) and a.embeddings.tobytes() == b.embeddings.tobytes()
    assert "shard" not in a.provenance
    with pytest.raises(LatmosConfigError, match="directory"):
        _run(root, out, xclip_dir, shard_index=0, num_shards=2)


def test_bf16_on_cpu(root, xclip_dir, tmp_path):
    _run(root, tmp_path / "bf16", xclip_dir, precision="bf16", takes_per_part=8)
    t = read_segment_table(tmp_path / "bf16", expect={"precision": "bf16"})
    assert t.embeddings.dtype == np.float32 and np.isfinite(t.embeddings).all()


def test_bad_options(root, xclip_dir, tmp_path):
    with pytest.raises(LatmosConfigError, match="exactly 4 frames"):
        _run(root, tmp_path / "x", xclip_dir, frames=8)
    with pytest.raises(LatmosConfigError, match="cannot load model"):
        _run(root, tmp_path / "x", tmp_path / "no-such-model")
    with pytest.raises(LatmosConfigError, match="shard_index"):
        _run(root, tmp_path / "x", xclip_dir, shard_index=2, num_shards=2)
    with pytest.raises(LatmosConfigError, match="bad options"):
        extract_features("omnivore", root, tmp_path / "o", progress=False, model="x")


def test_all_takes_failing_is_an_error(tmp_path, xclip_dir):
    r = vf.write_root(tmp_path / "r", [TakeSpec("u1", "t1", "train", [(0, 1)], corrupt=True),
                                       TakeSpec("u2", "t2", "val", [(0, 1)])])
    with pytest.raises(LatmosDataError, match="no segment embeddings"):
        _run(r, tmp_path / "o.parquet", xclip_dir)
    assert not (tmp_path / ".o.parquet.parts").exists()


def test_open_clip_local_dir(root, openclip_dir, tmp_path):
    s = _run(root, tmp_path / "oc", openclip_dir, source="open_clip", modality="video+text", frames=3)
    t = read_segment_table(tmp_path / "oc", expect={"source": "open_clip", "frames_per_segment": 3, "dim": 32})
    assert s.failed.keys() == {"uid-c", "uid-d"} and len(t) == s.num_segments == 13
    assert np.allclose(np.linalg.norm(t.embeddings[:, :16], axis=1), 1, atol=1e-5)
    assert t.provenance["model"] == "local-dir:tiny-openclip" and t.provenance["pooling"] == "frame-mean"
    # the text half equals open_clip's own encode_text of the step text
    import open_clip
    import torch

    model, _, _ = open_clip.create_model_and_transforms(f"local-dir:{openclip_dir}")
    tok = open_clip.get_tokenizer(f"local-dir:{openclip_dir}")
    i = 0
    with torch.no_grad():
        ref = model.encode_text(tok([t.meta["step_description"].iloc[i]]), normalize=True)[0].numpy()
    assert np.allclose(t.embeddings[i, 16:], ref, atol=1e-5)
    with pytest.raises(LatmosConfigError, match="video-conditioned"):
        _run(root, tmp_path / "x", openclip_dir, source="open_clip", modality="text", text_conditioned_on_video=True)


def test_precomputed_source_through_the_same_job(root, tmp_path):
    import torch

    feats = root / "features" / "omnivore_video"
    feats.mkdir(parents=True, exist_ok=True)
    g = torch.Generator().manual_seed(0)
    for uid in ("uid-a", "uid-b", "uid-g"):
        torch.save(torch.randn(10, 1536, generator=g), feats / f"{uid}_aria01_rgb.pt")
    # the positional call of the main job keeps working and writes one file
    s = extract_features("omnivore", root, tmp_path / "omni.parquet", ("train", "val"), None, False)
    t = read_segment_table(tmp_path / "omni.parquet", expect={"source": "omnivore", "dim": 1536})
    assert s.num_done == 3 and len(t) == s.num_segments and s.failed["uid-c"] == "no feature file"
    s2 = extract_features("omnivore", root, tmp_path / "omni_dir", progress=False, shard_index=1, num_shards=2,
                          takes_per_part=1)
    s1 = extract_features("omnivore", root, tmp_path / "omni_dir", progress=False, shard_index=0, num_shards=2,
                          takes_per_part=1)
    u = read_segment_table(tmp_path / "omni_dir")
    assert s1.num_takes + s2.num_takes == 7 and u.embeddings.tobytes() == t.embeddings.tobytes()


def test_cli_helpers():
    p = argparse.ArgumentParser()
    add_extract_arguments(p, common=True)
    a = p.parse_args(["--source", "xclip", "--root", "R", "--out", "O", "--split", "train", "--model", "m",
                      "--modality", "video+text", "--batch-size", "8", "--precision", "bf16", "--num-workers", "4",
                      "--shard-index", "1", "--num-shards", "3", "--text-conditioned-on-video"])
    kw = extract_kwargs(a)
    assert kw["source"] == "xclip" and kw["splits"] == ("train",) and kw["batch_size"] == 8
    assert (kw["shard_index"], kw["num_shards"], kw["text_conditioned_on_video"]) == (1, 3, True)
    assert kw["frames"] is None and kw["pretrained"] is None
    q = argparse.ArgumentParser()
    add_extract_arguments(q)
    assert extract_kwargs(q.parse_args([]))["num_shards"] == 1
    # `latmos extract` itself: --split takes several values (or repeats), and reaches extract_features
    from pipeline.cli import build_parser

    base = ["extract", "--source", "omnivore", "--root", "R", "--out", "O"]
    for extra, splits in ((["--split", "test"], ("test",)), (["--split", "train", "val"], ("train", "val")),
                          (["--split", "train", "--split", "test"], ("train", "test")), ([], None)):
        assert extract_kwargs(build_parser().parse_args(base + extra)).get("splits") == splits


def test_latmos_extract_cli(video_run, root, xclip_dir, tmp_path, capsys):
    from pipeline.cli import main

    _, ref_out = video_run
    out = tmp_path / "cli"
    rc = main(["extract", "--source", "xclip", "--root", str(root), "--out", str(out), "--model", str(xclip_dir),
               "--device", "cpu", "--batch-size", "3", "--takes-per-part", "2", "--no-progress"])
    assert rc == 0 and _part_bytes(out) == _part_bytes(ref_out)
    assert "missing video" in capsys.readouterr().err


def test_table_plugs_into_augment(video_run, tmp_path):
    from pipeline.job.run import augment_stage

    _, out = video_run
    stats = augment_stage(out, tmp_path / "aug")  # the directory of parts, as `latmos augment --features OUT`
    assert stats["train"]["positives"] == 3 and stats["val"]["positives"] == 2


def test_latmos_run_trains_on_the_video_table(video_run, tmp_path, tiny_config_yaml, capsys):
    """Done-when of the video issue: `latmos run --features OUT` trains on an XCLIP table unchanged."""
    import json

    from pipeline.cli import main

    _, out = video_run
    run = tmp_path / "run"
    assert main(["run", "--features", str(out), "--source", "xclip", "--config", str(tiny_config_yaml),
                 "--out", str(run), "--no-progress"]) == 0
    m = json.loads((run / "metrics.json").read_text())
    assert m["data"]["provenance"]["source"] == "xclip"
    assert 0 <= m["acceptance"]["val"]["step_accuracy"] <= 1 and "top1_latent" in m["keystep"]["val"]
