"""The extraction job: takes of an Ego-Exo4D root → one segment-feature table.

:func:`extract_features` reads the raw key-step annotations of the requested splits, runs a
registered source over the takes and writes the segment table (DESIGN.md §3.1) atomically. A take
that fails (no feature file, unreadable tensor, wrong dim, NaN rows, undecodable video) is skipped
and counted with its reason; one bad take never stops the job.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from feature_extractors.base import TakeResult, get_extractor
from pipeline.egoexo import SkipLog, load_keystep_takes, takes_to_frame
from pipeline.errors import LatmosDataError
from pipeline.progress import progress_bar
from pipeline.store import write_segment_table

__all__ = ["ExtractSummary", "extract_features", "results_to_table"]


@dataclass
class ExtractSummary:
    """Outcome of an extraction run."""

    out: Path
    num_takes: int
    num_done: int
    num_segments: int
    skips: SkipLog
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "takes": self.num_takes, "done": self.num_done, "failed": len(self.failed),
                "segments": self.num_segments, "skipped": self.skips.as_dict(), "seconds": round(self.seconds, 2)}


def results_to_table(results: list[TakeResult]) -> tuple[pd.DataFrame, np.ndarray]:
    """Assemble successful take results into (metadata, embeddings), ordered by take and time."""
    metas, embs = [], []
    for r in sorted(results, key=lambda r: r.take.take_uid):
        if r.error is not None or not r.segment_positions:
            continue
        df = takes_to_frame([r.take]).iloc[r.segment_positions]
        metas.append(df)
        embs.append(np.asarray(r.embeddings, dtype=np.float32))
    if not metas:
        return takes_to_frame([]), np.zeros((0, 0), np.float32)
    meta = pd.concat(metas, ignore_index=True)
    emb = np.concatenate(embs)
    order = np.lexsort((meta["start_time"].to_numpy(), meta["take_uid"].to_numpy()))
    return meta.iloc[order].reset_index(drop=True), emb[order]


def extract_features(source: str, root: str | Path, out: str | Path, splits: tuple[str, ...] = ("train", "val"),
                     options: dict[str, Any] | None = None, progress: bool = True) -> ExtractSummary:
    """Extract segment embeddings of ``splits`` under ``root`` with ``source`` into ``out``.

    Args:
        source: registered source name (``omnivore``, ``egovlpv2``, ``xclip``, ``open_clip``).
        root: Ego-Exo4D download root (annotations + features or videos).
        out: output ``.parquet`` file.
        splits: raw key-step splits to read.
        options: keyword arguments of the source's constructor.
        progress: show a progress bar.

    Returns:
        :class:`ExtractSummary`; raises :class:`LatmosDataError` if no take produced a segment.
    """
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    skips = SkipLog(f"extract {source}")
    takes = load_keystep_takes(root, splits, skips)
    extractor = get_extractor(source, **(options or {}))
    results: list[TakeResult] = []
    failed: dict[str, str] = {}
    n_seg = sum(len(t.segments) for t in takes)
    with progress_bar(total=n_seg, desc=f"extract {source}", unit="seg", enable=progress) as bar:
        for r in extractor.extract(root, takes):
            if r.error is not None:
                failed[r.take.take_uid] = r.error
                skips.add(f"takes failed: {r.error.split(': ')[-1]}", r.take.take_uid)
            for _, reason in r.skipped:
                skips.add(reason + "s", r.take.take_uid)
            results.append(r)
            bar.update(len(r.take.segments))
    meta, emb = results_to_table(results)
    if len(meta) == 0:
        raise LatmosDataError(f"{root}: no segment embeddings produced by {source} ({skips.summary()})")
    write_segment_table(out, meta, emb, extractor.provenance())
    done = len({r.take.take_uid for r in results if r.error is None and r.segment_positions})
    return ExtractSummary(out, len(takes), done, len(meta), skips, failed, time.perf_counter() - t0)
