"""Precomputed window features → segment embeddings: pooling rule, edge cases, bad files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from feature_extractors.base import get_extractor
from feature_extractors.job import extract_features
from feature_extractors.omnivore import pool_segments, window_spans
from pipeline.core.errors import LatmosConfigError, LatmosDataError
from pipeline.egoexo import Segment, Take
from pipeline.egoexo.store import read_segment_table


def test_window_spans_back_padded_last():
    s, e = window_spans(4, frame_count=90)  # 3 s of video: windows at 0, 16, 32 and the last at 58 frames
    assert np.allclose(s * 30, [0, 16, 32, 58]) and np.allclose((e - s) * 30, 32)
    s, e = window_spans(1, frame_count=20)  # shorter than a window
    assert s[0] == 0 and np.isclose(e[0], 20 / 30)


def test_pool_rule_edges():
    feats = np.arange(10, dtype=np.float32)[:, None] * np.ones((1, 3), np.float32)
    starts, ends = window_spans(10)
    centers = (starts + ends) / 2
    seg_s = np.array([0.0, 1.0, 2.0, 0.05, 5.3, 6.0])
    seg_e = np.array([1.0, 3.0, 2.1, 0.15, 9.0, 8.0])
    pooled, keep = pool_segments(feats, seg_s, seg_e, starts, ends)
    # [0,1): centres 0.533 -> window 0 ; [1,3): centres 1.6, 2.13, 2.67 -> 2,3,4 (+1.07 -> 1)
    assert keep.tolist() == [0, 1, 2, 3, 4]  # the segment starting at 6.0 s > feature end (5.87 s) is skipped
    assert pooled[0, 0] == 0
    inside = (centers >= 1.0) & (centers < 3.0)
    assert np.isclose(pooled[1, 0], np.arange(10)[inside].mean())
    assert pooled[2, 0] in (3.0, 4.0)  # too short for a centre: nearest window
    assert pooled[3, 0] == 0  # very short segment at the start
    assert np.isfinite(pooled).all()
    assert np.isclose(pooled[4, 0], 9.0)  # past the end: clamped to the last window


def _take(uid, segs):
    return Take(uid, uid, "s", "train", [Segment(a, b, 1) for a, b in segs], duration_sec=10.0)


def test_bad_feature_files(tmp_path):
    d = tmp_path / "features" / "omnivore_video"
    d.mkdir(parents=True)
    torch.save(torch.randn(10, 1536), d / "good_aria01_rgb.pt")
    torch.save(torch.randn(10, 1, 1536), d / "rank3_aria02_rgb.pt")
    torch.save(torch.randn(10, 512), d / "wrongdim_aria01_rgb.pt")
    t = torch.randn(10, 1536)
    t[3, 5] = float("nan")
    torch.save(t, d / "nan_aria01_rgb.pt")
    (d / "junk_aria01_rgb.pt").write_bytes(b"not a tensor")
    torch.save(torch.randn(10, 1536), d / "good_cam01_0.pt")  # exo: ignored
    (d / "config.yaml").write_text("x: 1\n")
    ex = get_extractor("omnivore")
    names = ["good", "rank3", "wrongdim", "nan", "junk", "missing"]
    res = {r.take.take_uid: r for r in ex.extract(tmp_path, [_take(n, [(0, 2), (2, 4), (50, 60)]) for n in names])}
    assert res["good"].error is None and res["good"].segment_positions == [0, 1]
    assert res["good"].skipped == [(2, "segment past feature end")]
    assert res["rank3"].error is None and res["rank3"].embeddings.shape == (2, 1536)
    assert "does not match the expected 1536" in res["wrongdim"].error
    assert "NaN/inf" in res["nan"].error
    assert "unreadable tensor" in res["junk"].error
    assert res["missing"].error == "no feature file"


def test_extract_job_counts_skips(tiny_world, tmp_path):
    out = tmp_path / "seg.parquet"
    s = extract_features("omnivore", tiny_world, out, progress=False)
    t = read_segment_table(out, expect={"source": "omnivore"})
    assert len(t) == s.num_segments and t.embeddings.shape == (len(t), 1536)
    assert t.embeddings.dtype == np.float32 and t.embeddings.flags.c_contiguous
    assert np.isfinite(t.embeddings).all()
    assert s.failed and all(v == "no feature file" for v in s.failed.values())  # the world's take without features
    # the world's segment that ends after the video is clamped to the last windows, not dropped
    from pipeline.egoexo import load_takes_json

    dur = t.meta["take_uid"].map({u: v["duration_sec"] for u, v in load_takes_json(tiny_world).items()})
    assert (t.meta["end_time"] > dur).any()
    assert t.provenance["pooling"] == "center-mean" and t.provenance["dim"] == 1536
    # ordered by (take, start time)
    m = t.meta
    assert (m.groupby("take_uid")["start_time"].apply(lambda x: x.is_monotonic_increasing)).all()
    with pytest.raises(LatmosDataError, match="provenance source='omnivore' does not match the requested 'xclip'"):
        read_segment_table(out, expect={"source": "xclip"})


def test_unknown_source():
    with pytest.raises(LatmosConfigError, match="unknown feature source"):
        get_extractor("nope")
