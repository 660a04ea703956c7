"""Video decoding, frame sampling and video lookup of the video-model sources (tiny mp4s, no model)."""

from __future__ import annotations

import os

os.environ.setdefault("HF_HUB_OFFLINE", "1")

from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("av")

import video_fixtures as vf

from feature_extractors.video import (
    SegmentItem,
    VideoDecodeError,
    VideoReader,
    _SegmentFrames,
    find_benchmark_clips,
    find_take_video,
    group_batches,
    read_frames_full,
    sample_frame_indices,
    sample_times,
    segment_text,
)
from pipeline.egoexo import Segment, Take


@pytest.fixture(scope="module")
def video(tmp_path_factory) -> Path:
    # 95 frames at 10 fps, a keyframe every 5 frames, B-frames
    return vf.write_video(tmp_path_factory.mktemp("v") / "v.mp4", 95, fps=10, gop=5)


def test_uniform_centers_sampling():
    # 4 bins of [0, 1) at 10 fps: centres 0.125, 0.375, 0.625, 0.875 s
    assert sample_frame_indices(0.0, 1.0, 4, 10.0, 40).tolist() == [1, 3, 6, 8]
    assert np.allclose(sample_times(0.0, 1.0, 4, 4.0), [0.125, 0.375, 0.625, 0.875])


def test_sampling_at_segment_and_video_edges():
    # a segment ending exactly at the video end never asks for a frame past it
    idx = sample_frame_indices(2.5, 4.0, 8, 10.0, 40)
    assert idx.max() <= 39 and idx.min() >= 25 and (np.diff(idx) >= 0).all()
    # ending past the video end: clamped to [3.9, 4.0) -> the last frame
    assert sample_frame_indices(3.9, 6.0, 4, 10.0, 40).tolist() == [39, 39, 39, 39]
    # starting at or after the end: outside the video
    assert sample_frame_indices(4.0, 5.0, 4, 10.0, 40) is None
    assert sample_frame_indices(4.5, 5.0, 4, 10.0, 40) is None
    # a negative start is clamped to 0
    assert sample_frame_indices(-1.0, 1.0, 4, 10.0, 40).tolist() == [1, 3, 6, 8]
    # the first and the last frame of the segment's span are never the boundary frames
    idx = sample_frame_indices(1.0, 2.0, 2, 10.0, 40).tolist()
    assert idx == [12, 17]


def test_short_segment_repeats_frames():
    # 0.05 s < one frame at 10 fps: every sample is the frame on screen
    assert sample_frame_indices(1.0, 1.05, 8, 10.0, 40).tolist() == [10] * 8
    # 3 frames long, 8 samples: non-decreasing, within the segment's frames
    idx = sample_frame_indices(1.0, 1.3, 8, 10.0, 40)
    assert set(idx.tolist()) == {10, 11, 12} and (np.diff(idx) >= 0).all()


def test_reader_seek_equals_full_decode(video):
    rng = np.random.default_rng(0)
    idx = np.concatenate([[0, 94, 93, 50, 50, 4, 5, 49], rng.integers(0, 95, 12)])
    with VideoReader(video) as r:
        assert (r.info.fps, r.info.num_frames) == (10.0, 95)
        got = r.read(idx)
        seeks = r.seeks
    assert [vf.frame_index(f) for f in got] == idx.tolist()
    full = read_frames_full(video, idx)
    assert np.array_equal(got, full)  # byte-identical to sequential decoding
    assert seeks >= 2


def test_reader_decodes_only_what_it_needs(video):
    with VideoReader(video, seek_gap_s=0.5) as r:
        frames = r.read([10, 47, 90])
        assert [vf.frame_index(f) for f in frames] == [10, 47, 90]
        assert r.seeks == 3 and r.frames_decoded < 30  # <= one GOP (+ B-frame reordering) per frame
        # forward within the gap: no new seek, the decoder keeps going
        assert vf.frame_index(r.read([92])[0]) == 92 and r.seeks == 3


def test_reader_uses_the_keyframe_index(video):
    with VideoReader(video) as r:
        assert r._keys is not None and r._keys.tolist() == list(range(0, 95, 5))  # GOP 5 from the mp4 index
        r.read([11])
        r.read([14])  # no keyframe in (11, 14]: decode on
        assert r.seeks == 1
        r.read([16])  # keyframe 15 in (14, 16]: seek
        assert r.seeks == 2
    with VideoReader(video, seek_gap_s=0.5) as r:  # a container without an index: the time gap rule
        r._keys = None
        got = r.read([3, 7, 20, 94, 2])
        assert [vf.frame_index(f) for f in got] == [3, 7, 20, 94, 2] and r.seeks == 3  # at 2, 20, 94


def test_reader_clamps_indices_past_the_end(video):
    with VideoReader(video) as r:
        assert [vf.frame_index(f) for f in r.read([200, -3])] == [94, 0]


@pytest.mark.parametrize("kind", ["garbage", "empty", "truncated"])
def test_reader_rejects_corrupt_files(tmp_path, video, kind):
    p = tmp_path / "bad.mp4"
    if kind == "garbage":
        p.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 8)
    elif kind == "empty":
        p.write_bytes(b"")
    else:
        data = video.read_bytes()
        p.write_bytes(data[: len(data) // 2])
    with pytest.raises(VideoDecodeError, match="undecodable|empty|no frames|no video"):
        with VideoReader(p) as r:
            r.read([0, 90])


def _take(name: str, segs: list[tuple[float, float]]) -> Take:
    return Take("uid-" + name, name, "Cooking", "train", [Segment(s, e) for s, e in segs])


def test_find_take_video_and_benchmark_clips(tmp_path):
    vf.write_video(vf.take_video_path(tmp_path, "t1"), 5)
    assert find_take_video(tmp_path, _take("t1", [(0, 1)])).name == "aria01_214-1.mp4"
    assert find_take_video(tmp_path, _take("t2", [(0, 1)])) is None
    vf.write_video(vf.clip_path(tmp_path, "train", "t3", 0.85598, 33.20377), 3)
    vf.write_video(vf.clip_path(tmp_path, "train", "t3", 33.204, 56.61153), 3)
    (vf.clip_path(tmp_path, "train", "t3", 1, 2).parent / "start1_end2_cam01.mp4").write_bytes(b"exo")
    found = find_benchmark_clips(tmp_path, _take("t3", [(0.856, 33.2038), (33.204, 56.6115), (60, 61)]))
    assert sorted(found) == [0, 1] and found[1].name.startswith("start33.204_end56.61153")


def test_dataset_decodes_the_sampled_frames(tmp_path, video):
    clip = vf.write_video(tmp_path / "clip.mp4", 12, fps=10, gop=4)
    items = [SegmentItem(0, str(video), 0.0, 1.0), SegmentItem(1, str(video), 9.0, 12.0),
             SegmentItem(2, str(video), 9.6, 10.0), SegmentItem(3, str(video), 3.0, 3.02),
             SegmentItem(4, str(clip), 0.0, 1.2), SegmentItem(5, str(tmp_path / "missing.mp4"), 0, 1)]
    ds = _SegmentFrames(items, 4, lambda frames: frames, seek_gap_s=1.0)
    got = [ds[i] for i in range(len(items))]
    idx = lambda k: [vf.frame_index(f) for f in got[k][1]]  # noqa: E731
    assert idx(0) == [1, 3, 6, 8]
    assert idx(1) == sample_frame_indices(9.0, 12.0, 4, 10.0, 95).tolist() and max(idx(1)) == 94
    assert got[2] == (2, None, ("skip", "segment outside the video"))
    assert idx(3) == [30] * 4
    assert idx(4) == [1, 4, 7, 10]
    assert got[5][2][0] == "fail"


def test_group_batches_never_cross_groups():
    assert group_batches([0, 0, 0, 1, 1, 2], 2) == [[0, 1], [2], [3, 4], [5]]
    assert group_batches([], 4) == []


def test_segment_text_falls_back_to_step_name():
    assert segment_text(Segment(0, 1, step_name="Stir", step_description="  Stir the soup ")) == "Stir the soup"
    assert segment_text(Segment(0, 1, step_name="Stir", step_description="")) == "Stir"
    assert segment_text(Segment(0, 1)) is None
