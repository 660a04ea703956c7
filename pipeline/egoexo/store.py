"""The segment-feature table: one Parquet row per annotated segment (README, "Data contracts").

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

Beside each part, :func:`write_segment_table` writes ``.<part>.embeddings.arrow``: the same
embeddings, flat and uncompressed in Arrow IPC, tagged with the SHA-256 of the embedding bytes that
is also stored in the Parquet schema metadata. The reader memory-maps it when the digests match
(zero copy for a single part, ~raw-read speed); a missing or stale cache falls back to decoding the
Parquet column, streamed batch by batch into one preallocated array (peak memory ~1x the data).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.errors import LatmosDataError
from pipeline.core.io import atomic_path

__all__ = ["SegmentTable", "META_COLUMNS", "segment_schema", "write_segment_table", "read_segment_table",
           "read_provenance", "table_files"]

PROVENANCE_KEY = b"latmos"
DIGEST_KEY = b"latmos_embedding_sha256"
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

    emb = np.ascontiguousarray(embeddings, dtype=np.float32)
    digest = hashlib.sha256(memoryview(emb).cast("B")).hexdigest()
    prov = {"latmos_version": __version__, **provenance}
    table = _to_arrow(meta, emb, prov)
    table = table.replace_schema_metadata({**table.schema.metadata, DIGEST_KEY: digest.encode()})
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd",
                       use_dictionary=["take_uid", "take_name", "scenario", "split", "step_name", "step_description"],
                       use_byte_stream_split=["embedding.list.element"], row_group_size=16384)
    _write_cache(Path(path), emb, digest)
    return Path(path)


def cache_path(part: Path) -> Path:
    """The embedding cache beside a Parquet part: ``.<name>.embeddings.arrow`` (a hidden file, so
    ``pyarrow.dataset`` and globbing ``*.parquet`` never mistake it for a part)."""
    stem = part.name[: -len(".parquet")] if part.name.endswith(".parquet") else part.name
    return part.with_name(f".{stem}.embeddings.arrow")


def _write_cache(part: Path, emb: np.ndarray, digest: str) -> None:
    """Arrow IPC file holding the embeddings flat (uncompressed), memory-mappable zero-copy.

    Parquet stays the contract (pandas, DuckDB, pyarrow.dataset read it); decoding a nested float
    list from Parquet costs a repetition level per element, ~10x a raw read, so readers of this
    package memory-map the cache instead when its digest matches the part's.
    """
    batch = pa.record_batch([pa.array(emb.reshape(-1), type=pa.float32())], names=["embedding"])
    schema = batch.schema.with_metadata({DIGEST_KEY: digest.encode(), b"dim": str(emb.shape[1]).encode()})
    with atomic_path(cache_path(part)) as tmp:
        with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, schema) as w:
            w.write_batch(batch.replace_schema_metadata(schema.metadata))


def _read_cache(part: Path, digest: bytes | None, rows: int, dim: int) -> np.ndarray | None:
    """The cached embeddings of ``part`` (memory-mapped, read-only) or None if absent or stale."""
    c = cache_path(part)
    if digest is None or not c.is_file():
        return None
    try:
        reader = pa.ipc.open_file(pa.memory_map(str(c), "r"))
        if (reader.schema.metadata or {}).get(DIGEST_KEY) != digest:
            return None
        flat = reader.get_batch(0).column(0).to_numpy(zero_copy_only=True)
    except (pa.ArrowException, OSError, IndexError):
        return None
    return flat.reshape(rows, dim) if flat.size == rows * dim else None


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
        metas = [pq.read_table(f, columns=META_COLUMNS) for f in files]
        meta_table = pa.concat_tables(metas) if len(metas) > 1 else metas[0]
        dim = pq.read_schema(files[0]).field("embedding").type.list_size
    except Exception as e:
        raise LatmosDataError(f"{path}: unreadable Parquet ({e})") from None
    keep = None
    if splits is not None:
        keep = np.isin(meta_table.column("split").to_numpy(zero_copy_only=False), splits)
        meta_table = meta_table.filter(pa.array(keep))
    # Embeddings stream batch by batch into one preallocated array: peak memory stays ~1x the data.
    emb = np.empty((meta_table.num_rows, dim), dtype=np.float32) if len(files) > 1 or keep is not None else None
    at = src = 0
    for f in files:
        n_rows = pq.ParquetFile(f).metadata.num_rows
        cached = _read_cache(f, (pq.read_schema(f).metadata or {}).get(DIGEST_KEY), n_rows, dim)
        if cached is not None:
            block = cached if keep is None else cached[keep[src: src + n_rows]]
            src += n_rows
            if emb is None:
                emb = block  # one part, no filter: the memory-mapped array itself (zero copy)
            else:
                emb[at: at + len(block)] = block
            at += len(block)
            continue
        if emb is None:
            emb = np.empty((meta_table.num_rows, dim), dtype=np.float32)
        try:
            batches = pq.ParquetFile(f).iter_batches(batch_size=16384, columns=["embedding"])
            for batch in batches:
                block = batch.column(0).flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)
                if keep is not None:
                    block = block[keep[src: src + len(block)]]
                src += batch.num_rows
                emb[at: at + len(block)] = block
                at += len(block)
        except (pa.ArrowException, OSError) as e:
            raise LatmosDataError(f"{f}: unreadable embedding column ({e})") from None
    meta = meta_table.to_pandas()
    for c in ("step_unique_id",):
        meta[c] = meta[c].astype("Int32")
    return SegmentTable(meta, emb, provs[0])
