"""The segment-feature table: one Parquet row per annotated segment (DESIGN.md §3.1).

Columns (ordered by take, then start time)::

    take_uid str · take_name str · scenario str · split str · segment_index int32 ·
    start_time float64 · end_time float64 · step_unique_id int32 (null on unannotated test) ·
    step_name str? · step_description str? · is_essential bool? · embedding fixed_size_list<float32>[D]

The schema metadata key ``latmos`` holds the provenance as JSON: ``source`` (omnivore | egovlpv2 |
xclip | open_clip | ...), ``modality`` (video | text | video+text), ``model``, ``dim``, ``pooling``,
``window``/``stride``, ``frames_per_segment``, ``latmos_version`` and any source-specific keys.

A table is a single ``.parquet`` file or a directory of part files (one per shard) that
:mod:`pyarrow.dataset`, pandas and DuckDB read as one table. :func:`read_segment_table` returns
the metadata as a DataFrame and the embeddings as one contiguous ``float32 [N, D]`` array without
a Python loop over rows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from pipeline.errors import LatmosDataError
from pipeline.io import atomic_path

__all__ = ["SegmentTable", "META_COLUMNS", "segment_schema", "write_segment_table", "read_segment_table",
           "read_provenance", "table_files"]

PROVENANCE_KEY = b"latmos"
META_COLUMNS = ["take_uid", "take_name", "scenario", "split", "segment_index", "start_time", "end_time",
                "step_unique_id", "step_name", "step_description", "is_essential"]
_META_TYPES = {
    "take_uid": pa.string(), "take_name": pa.string(), "scenario": pa.string(), "split": pa.string(),
    "segment_index": pa.int32(), "start_time": pa.float64(), "end_time": pa.float64(),
    "step_unique_id": pa.int32(), "step_name": pa.string(), "step_description": pa.string(),
    "is_essential": pa.bool_(),
}
_NOT_NULL = {"take_uid", "take_name", "split", "segment_index", "start_time", "end_time"}


def segment_schema(dim: int, provenance: dict[str, Any] | None = None) -> pa.Schema:
    """The Arrow schema of a segment table with ``dim``-dimensional embeddings."""
    fields = [pa.field(c, _META_TYPES[c], nullable=c not in _NOT_NULL) for c in META_COLUMNS]
    fields.append(pa.field("embedding", pa.list_(pa.field("item", pa.float32(), nullable=False), dim),
                           nullable=False))
    meta = {PROVENANCE_KEY: json.dumps(provenance or {}, sort_keys=True).encode()}
    return pa.schema(fields, metadata=meta)


@dataclass
class SegmentTable:
    """A segment table in memory.

    Attributes:
        meta: one row per segment with :data:`META_COLUMNS` (pandas; nullable dtypes).
        embeddings: ``float32 [N, D]`` C-contiguous, row i belongs to ``meta.iloc[i]``.
        provenance: the schema-metadata provenance dict.
    """

    meta: pd.DataFrame
    embeddings: np.ndarray
    provenance: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.meta)

    @property
    def dim(self) -> int:
        return int(self.embeddings.shape[1])

    def subset(self, rows: np.ndarray) -> SegmentTable:
        rows = np.asarray(rows)
        return SegmentTable(self.meta.iloc[rows].reset_index(drop=True), self.embeddings[rows], dict(self.provenance))


def _to_arrow(meta: pd.DataFrame, embeddings: np.ndarray, provenance: dict[str, Any]) -> pa.Table:
    emb = np.ascontiguousarray(embeddings, dtype=np.float32)
    if emb.ndim != 2 or len(emb) != len(meta):
        raise LatmosDataError(f"embeddings shape {emb.shape} does not match {len(meta)} metadata rows")
    if not np.isfinite(emb).all():
        bad = int((~np.isfinite(emb).all(axis=1)).sum())
        raise LatmosDataError(f"refusing to write {bad} embedding rows with NaN/inf values")
    missing = [c for c in META_COLUMNS if c not in meta.columns]
    if missing:
        raise LatmosDataError(f"segment metadata lacks columns {missing}")
    schema = segment_schema(emb.shape[1], {**provenance, "dim": int(emb.shape[1])})
    cols = [pa.array(meta[c].tolist() if meta[c].dtype == object else meta[c], type=_META_TYPES[c],
                     from_pandas=True) for c in META_COLUMNS]
    cols.append(pa.FixedSizeListArray.from_arrays(pa.array(emb.reshape(-1), type=pa.float32()), emb.shape[1]))
    return pa.Table.from_arrays(cols, schema=schema)


def write_segment_table(path: str | Path, meta: pd.DataFrame, embeddings: np.ndarray,
                        provenance: dict[str, Any]) -> Path:
    """Write a segment table to one Parquet file, atomically (temp file + rename).

    Args:
        path: target ``.parquet`` file.
        meta: metadata with :data:`META_COLUMNS`; rows are written in the given order (callers sort
            by take and start time).
        embeddings: ``[N, D]`` float array, finite.
        provenance: stored in the schema metadata (``dim`` is filled in).

    Returns:
        ``path``.
    """
    from pipeline import __version__

    prov = {"latmos_version": __version__, **provenance}
    table = _to_arrow(meta, embeddings, prov)
    with atomic_path(path) as tmp:
        # byte-stream-split + zstd compresses float embeddings well and decodes fast
        # (research/dependencies.md §7); it only applies with dictionary encoding off.
        pq.write_table(table, tmp, compression="zstd", use_dictionary=["take_uid", "take_name", "scenario", "split",
                                                                        "step_name", "step_description"],
                       use_byte_stream_split=["embedding.list.item"], row_group_size=16384)
    return Path(path)


def table_files(path: str | Path) -> list[Path]:
    """The Parquet files of a table: ``path`` itself, or the ``*.parquet`` parts under a directory."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(f for f in p.rglob("*.parquet") if not f.name.startswith("."))
        if not files:
            raise LatmosDataError(f"{p}: directory holds no .parquet part files")
        return files
    raise LatmosDataError(f"{p}: segment table not found")


def read_provenance(path: str | Path) -> dict[str, Any]:
    """The provenance dict of a table (of its first part for a directory)."""
    f = table_files(path)[0]
    try:
        md = pq.read_schema(f).metadata or {}
    except Exception as e:
        raise LatmosDataError(f"{f}: not a readable Parquet file ({e})") from None
    if PROVENANCE_KEY not in md:
        raise LatmosDataError(f"{f}: no LATMOS provenance in the schema metadata (not a segment table)")
    return json.loads(md[PROVENANCE_KEY])


def _check_provenance(path: Path, prov: dict[str, Any], expect: dict[str, Any] | None) -> None:
    for key, want in (expect or {}).items():
        if want is None:
            continue
        got = prov.get(key)
        if got != want:
            raise LatmosDataError(f"{path}: provenance {key}={got!r} does not match the requested {want!r}")


def read_segment_table(path: str | Path, expect: dict[str, Any] | None = None,
                       splits: list[str] | None = None) -> SegmentTable:
    """Read a segment table (file or directory of parts) into memory.

    Args:
        path: a ``.parquet`` file or a directory of part files.
        expect: provenance keys that must match, e.g. ``{"source": "omnivore"}``; a mismatch raises
            :class:`LatmosDataError` naming the file and the key.
        splits: keep only these splits.

    Returns:
        :class:`SegmentTable`; embeddings are one contiguous float32 array.
    """
    files = table_files(path)
    provs = [read_provenance(f) for f in files]
    comparable = [{k: v for k, v in p.items() if k not in ("shard", "num_shards", "created")} for p in provs]
    for f, p in zip(files[1:], comparable[1:]):
        if p != comparable[0]:
            raise LatmosDataError(f"{f}: provenance differs from the other parts of {path}")
    _check_provenance(Path(path), provs[0], expect)
    try:
        if len(files) == 1:
            table = pq.read_table(files[0])
        else:
            table = pads.dataset([str(f) for f in files], format="parquet").to_table()
    except Exception as e:
        raise LatmosDataError(f"{path}: unreadable Parquet ({e})") from None
    if splits is not None:
        mask = np.isin(table.column("split").to_numpy(zero_copy_only=False), splits)
        table = table.filter(pa.array(mask))
    if "embedding" not in table.column_names:
        raise LatmosDataError(f"{path}: no 'embedding' column")
    emb_col = table.column("embedding")
    dim = emb_col.type.list_size
    if len(table) == 0:
        emb = np.zeros((0, dim), dtype=np.float32)
    else:
        flat = emb_col.combine_chunks().flatten()  # .flatten() respects slices; .values would not
        emb = flat.to_numpy(zero_copy_only=False).reshape(-1, dim)
        if not emb.flags.c_contiguous or emb.dtype != np.float32:
            emb = np.ascontiguousarray(emb, dtype=np.float32)
    meta = table.drop_columns(["embedding"]).to_pandas()
    for c in ("step_unique_id",):
        meta[c] = meta[c].astype("Int32")
    return SegmentTable(meta, emb, provs[0])
