"""The shared machinery of the video-model sources (``xclip``, ``open_clip``); decoding is in
:mod:`feature_extractors.decode`.

Pipeline (:class:`VideoModelExtractor`): segments of all takes become work items; a
``torch.utils.data.DataLoader`` (``num_workers`` processes) decodes and preprocesses them while the
main process runs the model; batches of ``batch_size`` segments span takes but never cross a *group*
boundary (the job's part files, see :meth:`feature_extractors.base.Extractor.extract_groups`), so a
group's embeddings do not depend on which other groups run in the same process — the property that
makes resumed and sharded runs equal to one uninterrupted run.
"""

from __future__ import annotations

import hashlib
from abc import abstractmethod
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from feature_extractors.base import Extractor, TakeResult
from feature_extractors.decode import (  # noqa: F401  (re-exported: the sources' public API)
    CLIP_MATCH_TOL,
    SAMPLING_RULE,
    TAKE_VIDEO_GLOB,
    VideoDecodeError,
    VideoInfo,
    VideoReader,
    find_benchmark_clips,
    find_take_video,
    read_frames,
    read_frames_full,
    sample_frame_indices,
    sample_times,
)
from pipeline.core.errors import LatmosConfigError
from pipeline.egoexo.readers import Segment, Take

__all__ = ["VideoReader", "VideoInfo", "VideoDecodeError", "sample_frame_indices", "sample_times",
           "find_take_video", "find_benchmark_clips", "read_frames", "read_frames_full", "first_line",
           "segment_text", "VideoModelExtractor", "SegmentItem", "SAMPLING_RULE", "TAKE_VIDEO_GLOB",
           "CLIP_MATCH_TOL", "MODALITIES"]

MODALITIES = ("video", "text", "video+text")


def segment_text(seg: Segment) -> str | None:
    """The text of a segment: ``step_description``, falling back to ``step_name``."""
    for t in (seg.step_description, seg.step_name):
        if isinstance(t, str) and t.strip():
            return t.strip()
    return None


# -- the DataLoader side -----------------------------------------------------------------------

@dataclass(frozen=True)
class SegmentItem:
    """One segment to decode: the video, its time window in that video's clock, and who it is."""

    key: int  # position in the item list
    path: str
    start: float
    end: float


class _SegmentFrames:
    """Map-style dataset: item -> (key, pixel tensor ``[T, 3, h, w]`` | None, error | None).

    Errors are returned, not raised: ``("skip", reason)`` for a segment outside the video,
    ``("fail", reason)`` for an undecodable file (the take fails); ``("note", ...)`` comes with the
    pixels of a segment clamped at the video end. A worker keeps the reader of the
    last video open, so a take's consecutive segments share one decoder.
    """

    def __init__(self, items: list[SegmentItem], num_frames: int, preprocess: Callable[[np.ndarray], Any],
                 seek_gap_s: float = 1.0) -> None:
        self.items, self.num_frames, self.preprocess, self.seek_gap_s = items, num_frames, preprocess, seek_gap_s
        self._reader: VideoReader | None = None

    def __len__(self) -> int:
        return len(self.items)

    def __getstate__(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["_reader"] = None
        return d

    def _open(self, path: str) -> VideoReader:
        if self._reader is not None and str(self._reader.path) == path:
            return self._reader
        if self._reader is not None:
            self._reader.close()
            self._reader = None
        self._reader = VideoReader(path, self.seek_gap_s, threads=1)
        return self._reader

    def __getitem__(self, i: int) -> tuple[int, Any, tuple[str, str] | None]:
        it = self.items[i]
        try:
            r = self._open(it.path)
            idx = sample_frame_indices(it.start, it.end, self.num_frames, r.info.fps, r.info.num_frames)
            if idx is None:
                return it.key, None, ("skip", "segment outside the video")
            frames = r.read(idx)
            clamped = it.end > r.info.duration + 1.0 / r.info.fps
        except VideoDecodeError as e:
            if self._reader is not None:
                self._reader.close()
                self._reader = None
            return it.key, None, ("fail", str(e))
        try:
            pixels = self.preprocess(frames)
        except Exception as e:  # a frame the preprocessing cannot take: the take fails, the job goes on
            return it.key, None, ("fail", f"preprocessing failed ({type(e).__name__})")
        return it.key, pixels, ("note", "segments clamped at the video end") if clamped else None


def _collate(batch: list[tuple[int, Any, Any]]) -> tuple[list[int], Any, list[tuple[int, tuple[str, str]]]]:
    import torch

    ok = [(k, x) for k, x, err in batch if x is not None]
    keys = [k for k, _ in ok]
    pix = torch.stack([x for _, x in ok]) if ok else None
    errors = [(k, err) for k, x, err in batch if err is not None]  # skips, failures and notes
    return keys, pix, errors


def group_batches(group_of_item: Sequence[int], batch_size: int) -> list[list[int]]:
    """Consecutive batches of at most ``batch_size`` items that never cross a group boundary."""
    batches: list[list[int]] = []
    cur: list[int] = []
    prev = None
    for i, g in enumerate(group_of_item):
        if cur and (g != prev or len(cur) >= batch_size):
            batches.append(cur)
            cur = []
        cur.append(i)
        prev = g
    if cur:
        batches.append(cur)
    return batches


def weights_sha256(module: Any) -> str:
    """SHA-256 over a module's state dict (names, dtypes, shapes and bytes, in name order)."""
    import torch

    h = hashlib.sha256()
    for name, t in sorted(module.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)};".encode())
        if t.numel():
            h.update(t.reshape(-1).view(torch.uint8).numpy())
    return h.hexdigest()


def package_versions(*names: str) -> dict[str, str]:
    out = {}
    for n in names:
        try:
            out[n] = metadata.version(n)
        except metadata.PackageNotFoundError:
            pass
    return out


@dataclass
class _TakeState:
    take: Take
    pending: int
    video: dict[int, np.ndarray] = field(default_factory=dict)
    text: dict[int, np.ndarray] = field(default_factory=dict)
    skipped: list[tuple[int, str]] = field(default_factory=list)
    notes: list[tuple[int, str]] = field(default_factory=list)
    error: str | None = None


class VideoModelExtractor(Extractor):
    """Shared implementation of the video-model sources (see the module docstring).

    Subclasses implement :meth:`_load` (sets ``self.dim_single``, ``self.num_frames`` and
    ``self.preprocess``: a picklable callable, frames ``uint8 [T, H, W, 3]`` -> float tensor
    ``[T, 3, h, w]``, run in the DataLoader workers), :meth:`_encode_video`, :meth:`_encode_text` (and optionally
    :meth:`_encode_text_on_video`), all returning L2-normalised ``float32`` numpy rows, and
    :meth:`_model_provenance`.

    Modalities: ``video``, ``text`` (``step_description``, falling back to ``step_name``; segments with
    neither are skipped) and ``video+text`` = ``concat(normalise(video), normalise(text))`` (``2 D``
    dims; each half keeps unit norm so neither modality dominates a dot product).
    """

    default_frames: int = 8

    def __init__(self, model: str, modality: str = "video", device: str = "auto", batch_size: int = 16,
                 precision: str = "fp32", num_workers: int = 0, frames: int | None = None,
                 text_conditioned_on_video: bool = False, video_source: str = "auto",
                 seek_gap_s: float = 1.0, worker_start: str = "forkserver") -> None:
        if modality not in MODALITIES:
            raise LatmosConfigError(f"modality must be one of {', '.join(MODALITIES)}, not {modality!r}")
        if precision not in ("fp32", "fp16", "bf16"):
            raise LatmosConfigError(f"precision must be fp32, fp16 or bf16, not {precision!r}")
        if video_source not in ("auto", "take", "clips"):
            raise LatmosConfigError(f"video_source must be auto, take or clips, not {video_source!r}")
        if batch_size < 1 or num_workers < 0 or (frames is not None and frames < 1):
            raise LatmosConfigError("batch_size and frames must be >= 1 and num_workers >= 0")
        if text_conditioned_on_video and modality == "video":
            raise LatmosConfigError("text_conditioned_on_video needs modality text or video+text")
        self.model_name, self.modality, self.batch_size = model, modality, batch_size
        self.precision, self.num_workers, self.frames = precision, num_workers, frames
        self.text_conditioned_on_video, self.video_source, self.seek_gap_s = (
            text_conditioned_on_video, video_source, seek_gap_s)
        self.device_name = device
        if worker_start not in ("forkserver", "spawn", "fork"):
            raise LatmosConfigError(f"worker_start must be forkserver, spawn or fork, not {worker_start!r}")
        self.worker_start = worker_start
        self._loaded = False
        self.dim_single = 0
        self.num_frames = frames or self.default_frames
        self.preprocess: Callable[[np.ndarray], Any] | None = None

    # -- subclass hooks --
    @abstractmethod
    def _load(self) -> None: ...

    @abstractmethod
    def _encode_video(self, pixels: Any) -> np.ndarray: ...

    @abstractmethod
    def _encode_text(self, texts: list[str]) -> np.ndarray: ...

    def _encode_text_on_video(self, texts: list[str], pixels: Any) -> np.ndarray:
        raise LatmosConfigError(f"source {self.name!r} has no video-conditioned text embedding")

    @abstractmethod
    def _model_provenance(self) -> dict[str, Any]: ...

    # -- common --
    @property
    def torch_dtype(self) -> Any:
        import torch

        return {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}[self.precision]

    @property
    def device(self) -> Any:
        import torch

        if self.device_name in (None, "", "auto"):
            return torch.device("cuda" if torch.cuda.is_available() else "cpu")
        try:
            dev = torch.device(self.device_name)
        except RuntimeError as e:
            raise LatmosConfigError(f"bad device {self.device_name!r} ({e})") from None
        if dev.type == "cuda" and not torch.cuda.is_available():
            raise LatmosConfigError(f"device {self.device_name!r} requested but CUDA is not available")
        return dev

    def load(self) -> None:
        if not self._loaded:
            self._load()
            self._loaded = True

    @property
    def needs_video(self) -> bool:
        return self.modality != "text"

    @property
    def dim(self) -> int:
        self.load()
        return self.dim_single * (2 if self.modality == "video+text" else 1)

    def provenance(self) -> dict[str, Any]:
        self.load()
        prov: dict[str, Any] = {
            "source": self.name, "modality": self.modality, "dim": self.dim, "precision": self.precision,
            "frames_per_segment": self.num_frames if self.needs_video or self.text_conditioned_on_video else None,
            "sampling": SAMPLING_RULE if self.needs_video or self.text_conditioned_on_video else None,
            "pooling": self._pooling(),
            "video": (f"takes/<take_name>/{TAKE_VIDEO_GLOB} or keystep_benchmark/clips_448p (video_source="
                      f"{self.video_source})") if self.needs_video else None,
            "text": "step_description, falling back to step_name" if self.modality != "video" else None,
            "text_conditioned_on_video": bool(self.text_conditioned_on_video),
            "normalised": "L2 per modality" + ("; video+text = concat(video, text)" if self.modality == "video+text"
                                               else ""),
            "packages": package_versions("torch", "torchvision", "transformers", "open_clip_torch", "av", "pillow"),
        }
        prov.update(self._model_provenance())
        return prov

    def _pooling(self) -> str:
        return "model"

    # -- planning --
    def _plan(self, root: Path, groups: list[list[Take]]) -> tuple[list[_TakeState], list[SegmentItem], list[int],
                                                                  list[tuple[int, int, int]]]:
        """Take states, video items, the group of each item and ``(take state, segment pos, item)`` links."""
        states: list[_TakeState] = []
        items: list[SegmentItem] = []
        item_group: list[int] = []
        links: list[tuple[int, int, int]] = []
        for g, takes in enumerate(groups):
            for take in takes:
                st = _TakeState(take, 0)
                states.append(st)
                si = len(states) - 1
                positions = list(range(len(take.segments)))
                if self.modality != "video":
                    keep = []
                    for p in positions:
                        if segment_text(take.segments[p]) is None:
                            st.skipped.append((p, "segment without step text"))
                        else:
                            keep.append(p)
                    positions = keep
                if not (self.needs_video or self.text_conditioned_on_video):
                    for p in positions:
                        links.append((si, p, -1))
                    continue
                video = find_take_video(root, take) if self.video_source in ("auto", "take") else None
                clips: dict[int, Path] = {}
                if video is None and self.video_source in ("auto", "clips"):
                    clips = find_benchmark_clips(root, take)
                if video is None and not clips:
                    st.error = "missing video"
                    continue
                for p in positions:
                    seg = take.segments[p]
                    if video is not None:
                        item = SegmentItem(len(items), str(video), seg.start_time, seg.end_time)
                    elif p in clips:
                        item = SegmentItem(len(items), str(clips[p]), 0.0, seg.end_time - seg.start_time)
                    else:
                        st.skipped.append((p, "segment without a benchmark clip"))
                        continue
                    items.append(item)
                    item_group.append(g)
                    links.append((si, p, item.key))
        return states, items, item_group, links

    def extract(self, root: Path, takes: list[Take]) -> Iterator[TakeResult]:
        return self.extract_groups(root, [takes])

    def extract_groups(self, root: Path, groups: list[list[Take]]) -> Iterator[TakeResult]:
        """Yield one :class:`TakeResult` per take, in order; batches never span two groups."""
        self.load()
        root = Path(root)
        states, items, item_group, links = self._plan(root, groups)
        take_of_item = {k: (si, p) for si, p, k in links if k >= 0}
        for si, _, _ in links:
            states[si].pending += 1
        nxt = 0

        def finished() -> Iterator[TakeResult]:
            nonlocal nxt
            while nxt < len(states) and states[nxt].pending == 0:
                yield self._result(states[nxt])
                nxt += 1

        text_only = [(si, p) for si, p, k in links if k < 0]
        if text_only:
            gidx = _group_index(groups, [states[si].take for si, _ in text_only])
            for batch in group_batches(gidx, self.batch_size):
                texts = [segment_text(states[text_only[j][0]].take.segments[text_only[j][1]]) for j in batch]
                emb = self._encode_text(texts)  # type: ignore[arg-type]
                for row, j in enumerate(batch):
                    si, p = text_only[j]
                    states[si].text[p] = emb[row]
                    states[si].pending -= 1
                yield from finished()
        yield from finished()
        if not items:
            return
        for keys, pixels, errors in self._loader(items, item_group):
            for k, (kind, reason) in errors:
                si, p = take_of_item[k]
                if kind == "note":
                    states[si].notes.append((p, reason))
                    continue
                if kind == "fail":
                    states[si].error = states[si].error or reason
                else:
                    states[si].skipped.append((p, reason))
                states[si].pending -= 1
            if keys:
                # every decoded item is encoded (even of a take that failed meanwhile), so a batch's
                # composition depends only on the per-item decode outcomes
                who = [take_of_item[k] for k in keys]
                self._encode_batch(states, who, pixels)
                for si, _ in who:
                    states[si].pending -= 1
            yield from finished()
        yield from finished()

    def _encode_batch(self, states: list[_TakeState], who: list[tuple[int, int]], pixels: Any) -> None:
        texts = [segment_text(states[si].take.segments[p]) for si, p in who]
        if self.modality in ("video", "video+text"):
            v = self._encode_video(pixels)
            for row, (si, p) in enumerate(who):
                states[si].video[p] = v[row]
        if self.modality in ("text", "video+text"):
            t = (self._encode_text_on_video(texts, pixels) if self.text_conditioned_on_video  # type: ignore[arg-type]
                 else self._encode_text(texts))  # type: ignore[arg-type]
            for row, (si, p) in enumerate(who):
                states[si].text[p] = t[row]

    def _result(self, st: _TakeState) -> TakeResult:
        if st.error is not None:
            return TakeResult(st.take, error=st.error)
        src = st.video if self.modality == "video" else st.text
        positions = sorted(src)
        notes = sorted(n for n in st.notes if n[0] in src)
        if not positions:
            return TakeResult(st.take, [], np.zeros((0, self.dim), np.float32), sorted(st.skipped))
        if self.modality == "video+text":
            emb = np.stack([np.concatenate([st.video[p], st.text[p]]) for p in positions])
        else:
            emb = np.stack([src[p] for p in positions])
        return TakeResult(st.take, positions, emb.astype(np.float32, copy=False), sorted(st.skipped), notes=notes)

    def _loader(self, items: list[SegmentItem], item_group: list[int]) -> Iterator[Any]:
        import torch

        ds = _SegmentFrames(items, self.num_frames, self.preprocess, self.seek_gap_s)  # type: ignore[arg-type]
        batches = group_batches(item_group, self.batch_size)
        kw: dict[str, Any] = {}
        if self.num_workers > 0:
            kw = {"prefetch_factor": 4, "persistent_workers": False,
                  "multiprocessing_context": _worker_context(self.worker_start, self._preload_modules())}
        loader = torch.utils.data.DataLoader(ds, batch_sampler=batches, num_workers=self.num_workers,
                                             collate_fn=_collate, pin_memory=self.device.type == "cuda", **kw)
        yield from loader

    def _preload_modules(self) -> list[str]:
        mods = ["torch", "numpy", "av", __name__, type(self.preprocess).__module__]
        inner = getattr(self.preprocess, "image_processor", None) or getattr(self.preprocess, "transform", None)
        if inner is not None:
            mods.append(type(inner).__module__)
        return list(dict.fromkeys(mods))


def _worker_context(method: str, preload: list[str]) -> Any:
    """The multiprocessing context of the decode workers.

    ``forkserver`` (default): workers fork from a clean server process. Plain ``fork`` is unsafe
    here: once a process has converted a frame with FFmpeg's threaded swscale (PyAV ``to_ndarray``),
    a forked child deadlocks on its first conversion, and a parent holding CUDA state should not
    fork either. The server preloads torch, PyAV and the preprocessing modules once per process.
    """
    import multiprocessing as mp

    ctx = mp.get_context(method)
    if method == "forkserver":
        try:
            ctx.set_forkserver_preload(preload)
        except Exception:
            pass
    return ctx


def _group_index(groups: list[list[Take]], takes: list[Take]) -> list[int]:
    where = {id(t): g for g, ts in enumerate(groups) for t in ts}
    return [where[id(t)] for t in takes]


def first_line(e: BaseException) -> str:
    """An exception's first message line (at most 300 characters) for a one-line error."""
    return (str(e).strip().splitlines() or [type(e).__name__])[0][:300]


def l2_normalise(x: Any) -> np.ndarray:
    """Rows of a float tensor, L2-normalised in float32, as numpy."""
    import torch

    x = x.detach().float()
    x = torch.nn.functional.normalize(x, dim=-1)
    return x.cpu().numpy().astype(np.float32, copy=False)
