"""Precomputed window features (Ego-Exo4D Omnivore, EgoVLPv2) pooled into segment embeddings.

Sources:

* ``omnivore`` — ``features/omnivore_video/<take_uid>_aria*_rgb.pt`` (the ego Aria RGB stream; exo
  ``_camNN_0.pt`` files and non-``.pt`` files are ignored), 1536-d Omnivore Swin-L windows.
* ``egovlpv2`` — ``features/egovlpv2/<take_uid>.pt``, 2304-d, the same windowing (as LATMOS
  extracted them).

Windowing (Ego-Exo4D ``egoexo_omnivore.yaml``): windows of 32 frames at stride 16 on a 30 fps
clock. Window ``i < N-1`` covers ``[16 i / 30, (16 i + 32) / 30)`` seconds; the last window is
back-padded so that it ends at the end of the video: with the frame count ``F`` known (from
``takes.json`` ``duration_sec``) it covers ``[(F - 32) / 30, F / 30)``. Tensors may be ``[N, D]``
or ``[N, 1, D]`` (read with ``reshape(-1, D)``).

Pooling rule (``center-mean``): a segment ``[s, e)`` is the mean of the windows whose *centre*
lies in ``[s, e)``. This keeps every window that lies mostly inside the segment and drops the
boundary windows that mostly belong to the neighbours (the reference's floor/exclusive rule keeps
one extra window before and drops one at the end). A segment too short to contain a window centre
takes the window whose centre is nearest the segment midpoint. A segment that ends past the
feature end is clamped to the windows that exist (and counted); one that *starts* at or after the
feature end has no windows and is skipped and counted ("segment past feature end") — never a NaN
row. When a file's row count disagrees with the take's duration (``takes.json``) the last window is
not moved (regular stride is assumed) and the take is counted.
All segments of a take are pooled with one matrix product (no Python loop over segments).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from feature_extractors.base import Extractor, TakeResult, register
from pipeline.egoexo.readers import Take

__all__ = ["OmnivoreFeatures", "EgoVLPv2Features", "num_windows", "window_spans", "pool_segments", "load_window_tensor"]


def num_windows(frames: int, window: int = 32, stride: int = 16) -> int:
    """Rows of a feature file for a video of ``frames`` frames (Ego-Exo4D's ``_num_fvs``)."""
    if frames < window:
        return 1
    return (frames - window) // stride + 1 + (1 if (frames - window) % stride else 0)


def window_spans(n: int, fps: float = 30.0, window: int = 32, stride: int = 16,
                 frame_count: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Start and end times (s) of ``n`` feature windows; see the module docstring."""
    starts = np.arange(n, dtype=np.float64) * stride / fps
    if frame_count is not None and n > 1 and frame_count >= window:
        starts[-1] = (frame_count - window) / fps
    elif frame_count is not None and n == 1:
        starts[-1] = 0.0
    ends = starts + window / fps
    if frame_count is not None and frame_count < window and n == 1:
        ends[-1] = frame_count / fps
    return starts, ends


def pool_segments(features: np.ndarray, seg_start: np.ndarray, seg_end: np.ndarray, starts: np.ndarray,
                  ends: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre-mean pooling of window features into segments.

    Args:
        features: ``[N, D]`` window features.
        seg_start, seg_end: ``[S]`` segment times (s), ``end > start``.
        starts, ends: ``[N]`` window spans (s), from :func:`window_spans`.

    Returns:
        (``float32 [S', D]`` pooled embeddings, ``[S']`` indices of the kept segments) — segments that
        start at or after the feature end are left out.
    """
    centers = (starts + ends) / 2.0
    feat_end = float(ends[-1])
    keep = np.flatnonzero(seg_start < feat_end)
    s, e = seg_start[keep, None], seg_end[keep, None]
    inside = (centers[None, :] >= s) & (centers[None, :] < e)  # [S', N]
    empty = ~inside.any(axis=1)
    if empty.any():
        mid = (seg_start[keep][empty] + np.minimum(seg_end[keep][empty], feat_end)) / 2.0
        nearest = np.abs(centers[None, :] - mid[:, None]).argmin(axis=1)
        inside[np.flatnonzero(empty), nearest] = True
    weights = inside / inside.sum(axis=1, keepdims=True)
    pooled = (weights.astype(np.float64) @ features.astype(np.float64)).astype(np.float32)
    return pooled, keep


def load_window_tensor(path: Path, dim: int) -> np.ndarray:
    """Load a ``.pt`` window tensor as ``float32 [N, dim]``; raises ValueError with a short reason."""
    import torch

    try:
        t = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:
        raise ValueError(f"unreadable tensor ({type(e).__name__})") from None
    if isinstance(t, dict):  # some exporters wrap the tensor
        t = next((v for v in t.values() if isinstance(v, torch.Tensor)), None)
    if not isinstance(t, torch.Tensor):
        raise ValueError("file holds no tensor")
    if t.numel() == 0 or t.shape[-1] != dim or t.numel() % dim:
        raise ValueError(f"feature dim {tuple(t.shape)} does not match the expected {dim}")
    arr = t.detach().float().reshape(-1, dim).numpy()
    if not np.isfinite(arr).all():
        raise ValueError(f"{int((~np.isfinite(arr).all(axis=1)).sum())} NaN/inf feature rows")
    return arr


class _WindowFeatures(Extractor):
    """Shared implementation of the precomputed window sources."""

    dim: int
    subdir: str
    model_name: str
    modality = "video"

    def __init__(self, fps: float = 30.0, window: int = 32, stride: int = 16) -> None:
        self.fps, self.window, self.stride = fps, window, stride

    def feature_file(self, root: Path, take: Take) -> Path | None:
        raise NotImplementedError

    def provenance(self) -> dict[str, Any]:
        return {"source": self.name, "modality": self.modality, "model": self.model_name, "dim": self.dim,
                "pooling": "center-mean", "window": self.window, "stride": self.stride, "fps": self.fps,
                "frames_per_segment": None, "features_dir": f"features/{self.subdir}"}

    def extract(self, root: Path, takes: list[Take]) -> Iterator[TakeResult]:
        root = Path(root)
        for take in takes:
            path = self.feature_file(root, take)
            if path is None:
                yield TakeResult(take, error="no feature file")
                continue
            try:
                feats = load_window_tensor(path, self.dim)
            except ValueError as e:
                yield TakeResult(take, error=f"{path.name}: {e}")
                continue
            frames = None if take.duration_sec is None else int(round(take.duration_sec * self.fps))
            notes: list[tuple[int, str]] = []
            if frames is not None and num_windows(frames, self.window, self.stride) != len(feats):
                # the file does not fit the take's duration (truncated export?): trust the rows'
                # regular stride rather than moving the last window to the wrong time
                notes.append((-1, "takes whose feature rows disagree with duration_sec"))
                frames = None
            starts, ends = window_spans(len(feats), self.fps, self.window, self.stride, frames)
            seg_s = np.array([s.start_time for s in take.segments])
            seg_e = np.array([s.end_time for s in take.segments])
            pooled, keep = pool_segments(feats, seg_s, seg_e, starts, ends)
            kept = set(keep.tolist())
            skipped = [(i, "segment past feature end") for i in range(len(take.segments)) if i not in kept]
            notes += [(int(i), "segments clamped at the feature end") for i in keep if seg_e[i] > ends[-1] + 1e-6]
            yield TakeResult(take, keep.tolist(), pooled, skipped, notes=notes)


@register("omnivore")
class OmnivoreFeatures(_WindowFeatures):
    """Ego-Exo4D's precomputed Omnivore Swin-L video features (1536-d)."""

    dim, subdir, model_name = 1536, "omnivore_video", "omnivore_swinL_imagenet21k"

    def feature_file(self, root: Path, take: Take) -> Path | None:
        hits = sorted((root / "features" / self.subdir).glob(f"{take.take_uid}_aria*_rgb.pt"))
        return hits[0] if hits else None


@register("egovlpv2")
class EgoVLPv2Features(_WindowFeatures):
    """EgoVLPv2 window features extracted per take as LATMOS did (2304-d)."""

    dim, subdir, model_name = 2304, "egovlpv2", "egovlpv2"

    def feature_file(self, root: Path, take: Take) -> Path | None:
        p = root / "features" / self.subdir / f"{take.take_uid}.pt"
        return p if p.is_file() else None
