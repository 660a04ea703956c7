"""Seek-based video decoding for the video-model sources (``xclip``, ``open_clip``): finding a take's video
or its benchmark clips, and choosing the frames of a segment.

Decoding (:class:`VideoReader`) uses PyAV (FFmpeg). Only the frames a segment needs are decoded:
for each wanted frame the reader either keeps decoding forward (when no keyframe lies between the
last decoded frame and it) or seeks to the keyframe before it and decodes from there; only the
selected frames are converted to RGB. Memory is bounded by one GOP of decoder state plus the selected frames, so
peak RSS does not grow with the video length (the reference decoded whole videos into memory).

Video input per take (:func:`find_take_video`, :func:`find_benchmark_clips`):

* ``takes/<take_name>/frame_aligned_videos/downscaled/448/aria*_214-1.mp4`` — the ego (Aria RGB)
  stream as ``egoexo --parts downscaled_takes/448`` writes it; segment times are take times.
* ``[annotations/]keystep_benchmark/clips_448p/<split>/<take_name>/start<s>_end<e>_aria*.mp4`` —
  the benchmark's pre-trimmed clips (``egoexo --parts keystep_benchmark/clips_448p``); a clip is
  matched to a segment by its start/end times (within :data:`CLIP_MATCH_TOL` seconds) and clip
  time 0 is the segment start.

Sampling rule (``uniform-centers``, :func:`sample_frame_indices`): the segment ``[s, e)`` is clamped
to the video ``[0, F / fps)``; it is cut into ``N`` equal bins and the frame shown at each bin's
centre, ``floor(t * fps)`` clamped to ``[0, F-1]``, is taken. Unlike the reference's
``linspace(start_frame, end_frame, N)`` it never takes the boundary frames, which belong as much
to the neighbouring steps. A segment shorter than ``N`` frames repeats frames (decoded once); a
segment that ends past the video is clamped; one that starts at or after the video end is skipped
("segment outside the video").
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.egoexo.readers import Take

__all__ = ["VideoReader", "VideoInfo", "VideoDecodeError", "sample_frame_indices", "sample_times",
           "find_take_video", "find_benchmark_clips", "read_frames", "read_frames_full", "SAMPLING_RULE",
           "TAKE_VIDEO_GLOB", "CLIP_MATCH_TOL"]

SAMPLING_RULE = ("uniform-centers: segment clamped to the video, cut into N equal bins, frame floor(t*fps) "
                 "at each bin centre")
TAKE_VIDEO_GLOB = "frame_aligned_videos/downscaled/448/aria*_214-1.mp4"
CLIP_DIRS = ("keystep_benchmark/clips_448p", "annotations/keystep_benchmark/clips_448p")
CLIP_MATCH_TOL = 0.01
_CLIP_RE = re.compile(r"^start(?P<s>-?[0-9.]+)_end(?P<e>-?[0-9.]+)_(?P<cam>aria[^.]*)\.mp4$")


class VideoDecodeError(RuntimeError):
    """A video file cannot be opened or decoded (message: a short reason)."""


# -- sampling ----------------------------------------------------------------------------------

def sample_times(start: float, end: float, n: int, duration: float) -> np.ndarray | None:
    """Times (s) of the ``n`` bin centres of ``[start, end)`` clamped to ``[0, duration)``; None if the
    clamped segment is empty (it starts at or after the video end)."""
    s, e = max(float(start), 0.0), min(float(end), float(duration))
    if not e > s:
        return None
    return s + (np.arange(n, dtype=np.float64) + 0.5) * ((e - s) / n)


def sample_frame_indices(start: float, end: float, n: int, fps: float, num_frames: int) -> np.ndarray | None:
    """Frame indices of the ``uniform-centers`` rule (module docstring); None if the segment lies
    outside the video."""
    if num_frames <= 0:
        return None
    times = sample_times(start, end, n, num_frames / fps)
    if times is None:
        return None
    return np.clip(np.floor(times * fps + 1e-9).astype(np.int64), 0, num_frames - 1)


# -- decoding ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class VideoInfo:
    """Stream facts: frames per second, frame count, width and height."""

    fps: float
    num_frames: int
    width: int
    height: int

    @property
    def duration(self) -> float:
        return self.num_frames / self.fps


class VideoReader:
    """Random access to the frames of one video by frame index, decoding as little as possible.

    ``read(indices)`` returns ``uint8 [len(indices), H, W, 3]`` RGB frames in the order asked. Wanted
    frames are visited in increasing order. With the container's keyframe index (mp4: read from the
    header, no decoding) the reader seeks exactly when a keyframe lies between the decoder position
    and the next wanted frame, and decodes forward otherwise; without an index it seeks when the
    next wanted frame is more than ``seek_gap_s`` seconds ahead. The decoder position persists
    between calls, so consecutive segments of a take cost no extra seek.

    Frame index of a decoded frame: ``round((pts - start) * time_base * fps)``. RGB conversion runs
    single-threaded by default (``convert_threads=1``): the DataLoader workers parallelise across
    segments, and FFmpeg's threaded swscale leaves state that deadlocks forked children.
    """

    def __init__(self, path: str | Path, seek_gap_s: float = 1.0, threads: int | None = None,
                 convert_threads: int = 1) -> None:
        import av

        self.path = Path(path)
        self.convert_threads = convert_threads
        self.seek_gap_s = seek_gap_s
        self.frames_decoded = 0
        self.seeks = 0
        try:
            self._container = av.open(str(self.path))
            if not self._container.streams.video:
                raise VideoDecodeError("no video stream")
            self._stream = self._container.streams.video[0]
            st = self._stream
            st.thread_type = "AUTO"
            if threads is not None:
                st.codec_context.thread_count = threads
            rate = st.average_rate or st.guessed_rate or st.base_rate
            if not rate or float(rate) <= 0:
                raise VideoDecodeError("unknown frame rate")
            self._fps = float(rate)
            self._tb = float(st.time_base)
            self._start = int(st.start_time or 0)
            n = int(st.frames or 0)
            if n <= 0:  # container without a frame count: from the duration
                dur = (st.duration * self._tb) if st.duration else (self._container.duration or 0) / 1e6
                n = int(math.floor(dur * self._fps + 1e-6))
            if n <= 0:
                raise VideoDecodeError("empty video")
            self.info = VideoInfo(self._fps, n, int(st.codec_context.width or 0), int(st.codec_context.height or 0))
            self._keys = self._keyframe_index()
        except VideoDecodeError:
            self.close()
            raise
        except Exception as e:  # av.error.* (InvalidDataError, ...), OSError
            self.close()
            raise VideoDecodeError(f"undecodable video ({type(e).__name__})") from None
        self._gen: Iterator[Any] | None = None
        self._last: tuple[int, Any] | None = None  # (index, av.VideoFrame) of the last decoded frame
        self._prev: tuple[int, Any] | None = None  # the one before it (since the last seek)
        self._eof = False

    def close(self) -> None:
        c = getattr(self, "_container", None)
        if c is not None:
            try:
                c.close()
            except Exception:
                pass
            self._container = None

    def __enter__(self) -> VideoReader:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _keyframe_index(self) -> np.ndarray | None:
        """Frame indices of the keyframes from the container's index (mp4 ``stss``; no decoding,
        no extra read), or None when the container has no index."""
        try:
            ts = [e.timestamp for e in self._stream.index_entries if e.is_keyframe]
        except Exception:
            return None
        if not ts:
            return None
        return np.unique(np.round((np.asarray(ts, np.float64) - self._start) * self._tb * self._fps).astype(np.int64))

    def _should_seek(self, target: int) -> bool:
        if self._gen is None or self._last is None or self._last[0] > target:
            return True
        cur = self._last[0]
        if target == cur:
            return False
        if self._keys is not None:
            # seek iff a keyframe lies in (cur, target]: decoding from it is shorter than going on
            j = int(np.searchsorted(self._keys, target, side="right")) - 1
            return j >= 0 and int(self._keys[j]) > cur
        return target - cur > self.seek_gap_s * self._fps

    def _index(self, frame: Any) -> int:
        pts = frame.pts if frame.pts is not None else frame.dts
        return int(round((pts - self._start) * self._tb * self._fps))

    def _seek(self, index: int) -> None:
        t = max(index - 0.5, 0.0) / self._fps
        self._container.seek(self._start + int(t / self._tb), stream=self._stream, backward=True, any_frame=False)
        self._gen = self._container.decode(self._stream)
        self._last, self._prev, self._eof = None, None, False
        self.seeks += 1

    def _next(self) -> bool:
        try:
            frame = next(self._gen)  # type: ignore[arg-type]
        except StopIteration:
            self._eof = True
            return False
        except Exception as e:
            raise VideoDecodeError(f"undecodable video ({type(e).__name__})") from None
        self.frames_decoded += 1
        self._last = (self._index(frame), frame)
        return True

    def _advance(self, target: int) -> None:
        while (self._last is None or self._last[0] < target) and not self._eof:
            self._prev = self._last
            self._next()

    def _frame_at(self, target: int) -> Any:
        """The frame shown at frame ``target``: decode forward or seek, see the class docstring."""
        if self._should_seek(target):
            self._seek(target)
        for back_s in (10.0, None):
            fresh = self._last is None
            self._advance(target)
            last, prev = self._last, self._prev
            if last is not None and last[0] == target:
                return last[1]
            if last is not None and last[0] > target and prev is not None:
                return prev[1]  # a gap in the timestamps: the frame still on screen at ``target``
            if last is not None and last[0] < target:
                return last[1]  # the stream ended early: its last frame
            if last is not None and not fresh and prev is None:
                return last[1]
            # the seek landed after the target (bad index) or past the end: seek further back
            self._seek(0 if back_s is None else max(target - int(back_s * self._fps), 0))
        self._advance(target)
        if self._last is None:
            raise VideoDecodeError("no frames decoded")
        return self._last[1] if self._last[0] <= target or self._prev is None else self._prev[1]

    def read(self, indices: Sequence[int]) -> np.ndarray:
        """RGB frames ``uint8 [len(indices), H, W, 3]`` for the frame ``indices`` (any order, repeats ok)."""
        if self._container is None:
            raise VideoDecodeError("reader is closed")
        idx = np.clip(np.asarray(indices, dtype=np.int64), 0, self.info.num_frames - 1)
        got: dict[int, np.ndarray] = {}
        try:
            for t in sorted(set(idx.tolist())):
                got[t] = self._frame_at(t).to_ndarray(format="rgb24", threads=self.convert_threads)
        except VideoDecodeError:
            raise
        except Exception as e:
            raise VideoDecodeError(f"undecodable video ({type(e).__name__})") from None
        return np.stack([got[int(i)] for i in idx])


def read_frames(path: str | Path, indices: Sequence[int], seek_gap_s: float = 1.0) -> np.ndarray:
    """Frames ``indices`` of ``path`` with seeking (:class:`VideoReader`)."""
    with VideoReader(path, seek_gap_s) as r:
        return r.read(indices)


def read_frames_full(path: str | Path, indices: Sequence[int] | None = None, keep_all: bool = False,
                     convert_threads: int = 1) -> np.ndarray:
    """Decode the whole video sequentially (every frame converted to RGB) and return ``indices``.

    The baseline the benchmark compares seeking with; ``keep_all=True`` keeps every frame in memory
    as the reference (``torchvision.io.read_video``) did and returns all of them.
    """
    import av

    with av.open(str(path)) as c:
        st = c.streams.video[0]
        st.thread_type = "AUTO"
        want = None if indices is None else set(int(i) for i in indices)
        frames: dict[int, np.ndarray] = {}
        allf: list[np.ndarray] = []
        for i, f in enumerate(c.decode(st)):
            arr = f.to_ndarray(format="rgb24", threads=convert_threads)
            if keep_all:
                allf.append(arr)
            if want is not None and i in want:
                frames[i] = arr
    if keep_all and indices is None:
        return np.stack(allf)
    last = max(frames) if frames else None
    return np.stack([frames.get(int(i), frames.get(last)) for i in indices])  # type: ignore[arg-type]


# -- finding videos ----------------------------------------------------------------------------

def find_take_video(root: str | Path, take: Take) -> Path | None:
    """The ego video of ``take`` in the ``downscaled/448`` layout (first ``aria*_214-1.mp4``), or None."""
    hits = sorted((Path(root) / "takes" / take.take_name).glob(TAKE_VIDEO_GLOB))
    return hits[0] if hits else None


def find_benchmark_clips(root: str | Path, take: Take) -> dict[int, Path]:
    """Benchmark clips of ``take`` matched to its segments: ``{segment position: clip path}``."""
    clips: list[tuple[float, float, Path]] = []
    for d in CLIP_DIRS:
        base = Path(root) / d
        if not base.is_dir():
            continue
        for p in sorted(base.glob(f"*/{take.take_name}/start*_end*_aria*.mp4")):
            m = _CLIP_RE.match(p.name)
            if m:
                try:
                    clips.append((float(m["s"]), float(m["e"]), p))
                except ValueError:
                    continue
    out: dict[int, Path] = {}
    if not clips:
        return out
    cs = np.array([c[0] for c in clips])
    ce = np.array([c[1] for c in clips])
    for i, seg in enumerate(take.segments):
        err = np.abs(cs - seg.start_time) + np.abs(ce - seg.end_time)
        j = int(err.argmin())
        if err[j] <= 2 * CLIP_MATCH_TOL:
            out[i] = clips[j][2]
    return out
