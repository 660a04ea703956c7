"""The segment-feature table: one Parquet row per annotated segment (README, "Data contracts").

Columns (ordered by take, then start time)::

    take_uid str · take_name str · scenario str · split str · segment_index int32 ·
    start_time float64 · end_time float64 · step_unique_id int32 (null on unannotated test) ·
    step_name str? · step_description str? · is_essential bool? · embedding fixed_size_binary(4·D)

The embedding column holds each row's ``D`` little-endian float32 values as one fixed-size binary
value (field metadata ``latmos.dtype = "<f4"``, ``latmos.dim = "D"``): Parquet stores it as PLAIN
``FIXED_LEN_BYTE_ARRAY`` with no levels to decode, so a read is a copy of the bytes. Tables whose
embedding is ``fixed_size_list<float32>[D]`` (older LATMOS tables, other tools) read the same way,
through the slower list decoding.

The schema metadata key ``latmos`` holds the provenance as JSON: ``source`` (omnivore | egovlpv2 |
xclip | open_clip | ...), ``modality`` (video | text | video+text), ``model``, ``dim``, ``pooling``,
``window``/``stride``, ``frames_per_segment``, ``latmos_version`` and any source-specific keys.

A table is a single ``.parquet`` file or a directory of part files (one per shard) that
:mod:`pyarrow.dataset`, pandas and DuckDB read as one table. :func:`read_segment_table` returns
the metadata as a DataFrame and the embeddings as one contiguous ``float32 [N, D]`` array without
a Python loop over rows.

Two file formats, chosen by the suffix, read the same way:

* ``.parquet`` (the contract): metadata columns zstd-compressed; the embedding column PLAIN,
  uncompressed, without dictionary or statistics. Row groups of 4096 rows are decoded in parallel
  straight into one preallocated array (peak memory ~1x the embeddings plus one row group per thread).
* ``.arrow`` (a documented second format): the same schema and metadata in an uncompressed Arrow IPC
  file, memory-mapped: zero copy, raw-read speed, for tables read many times.

No file is ever written beside a table: embeddings are always the file's own. (Older versions wrote
a hidden ``.<part>.embeddings.arrow`` cache beside each part; it is ignored.) Every read checks that
the embeddings are finite: a NaN/inf row raises :class:`LatmosDataError` naming the file, the row and
its segment (a skip would shift the row indices that sequence tables point to).
:func:`table_digest` is the table's identity (SHA-256 of its files' bytes) that later stages record.
"""

from __future__ import annotations

import hashlib
import json
import os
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
           "read_provenance", "table_files", "table_digest", "check_finite", "embedding_array", "embedding_dim"]

PROVENANCE_KEY = b"latmos"
DIGEST_KEY = b"latmos_embedding_sha256"
DTYPE_KEY, DIM_KEY = b"latmos.dtype", b"latmos.dim"  # field metadata of the binary embedding column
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
    fields.append(pa.field("embedding", pa.binary(4 * dim), nullable=False,
                           metadata={DTYPE_KEY: b"<f4", DIM_KEY: str(dim).encode()}))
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
    cols.append(embedding_array(emb))
    return pa.Table.from_arrays(cols, schema=schema)


def embedding_array(embeddings: np.ndarray) -> pa.FixedSizeBinaryArray:
    """The embedding column of ``float [N, D]`` values: ``fixed_size_binary(4·D)`` over their
    little-endian float32 bytes (zero copy when the input already is such an array)."""
    emb = np.ascontiguousarray(embeddings, dtype="<f4")
    n, d = emb.shape
    return pa.FixedSizeBinaryArray.from_buffers(pa.binary(4 * d), n, [None, pa.py_buffer(emb)])


ROW_GROUP = 4096  # rows per Parquet row group: the unit of parallel decoding
SUFFIXES = (".parquet", ".arrow")


def write_segment_table(path: str | Path, meta: pd.DataFrame, embeddings: np.ndarray,
                        provenance: dict[str, Any]) -> Path:
    """Write a segment table to one ``.parquet`` (or ``.arrow``) file, atomically (temp file + rename).

    Args:
        path: target file; the suffix picks the format (module docstring).
        meta: metadata with :data:`META_COLUMNS`; rows are written in the given order (callers sort
            by take and start time).
        embeddings: ``[N, D]`` float array, finite.
        provenance: stored in the schema metadata (``dim`` is filled in).

    Returns:
        ``path``.
    """
    from pipeline import __version__

    path = Path(path)
    if path.suffix not in SUFFIXES:
        raise LatmosDataError(f"{path}: a segment table file ends in .parquet or .arrow")
    emb = np.ascontiguousarray(embeddings, dtype=np.float32)
    digest = hashlib.sha256(memoryview(emb).cast("B")).hexdigest()
    prov = {"latmos_version": __version__, **provenance}
    table = _to_arrow(meta, emb, prov)
    table = table.replace_schema_metadata({**table.schema.metadata, DIGEST_KEY: digest.encode()})
    with atomic_path(path) as tmp:
        if path.suffix == ".arrow":
            with pa.OSFile(str(tmp), "wb") as sink, pa.ipc.new_file(sink, table.schema) as w:
                w.write_table(table.combine_chunks())  # one batch: read back zero copy
        else:
            compression = {c: "zstd" for c in META_COLUMNS} | {"embedding": "none"}
            pq.write_table(table, tmp, compression=compression,
                           use_dictionary=["take_uid", "take_name", "scenario", "split", "step_name",
                                           "step_description"],
                           write_statistics=META_COLUMNS,  # min/max of 6 kB embedding values is waste
                           column_encoding={"embedding": "PLAIN"}, row_group_size=ROW_GROUP)
    return path


def table_files(path: str | Path) -> list[Path]:
    """The files of a table: ``path`` itself, or the ``*.parquet`` / ``*.arrow`` parts under a directory
    (hidden files, such as old embedding caches, are never parts)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.suffix in SUFFIXES and f.is_file()
                       and not any(part.startswith(".") for part in f.relative_to(p).parts))
        if not files:
            raise LatmosDataError(f"{p}: directory holds no .parquet part files")
        return files
    raise LatmosDataError(f"{p}: segment table not found")


def _first_line(e: BaseException) -> str:
    return str(e).splitlines()[0] if str(e) else type(e).__name__


def _schema(f: Path) -> pa.Schema:
    try:
        if f.suffix == ".arrow":
            with pa.memory_map(str(f), "r") as src:
                return pa.ipc.open_file(src).schema
        return pq.read_schema(f)
    except Exception as e:
        kind = "Arrow IPC" if f.suffix == ".arrow" else "Parquet"
        raise LatmosDataError(f"{f}: not a readable {kind} file ({_first_line(e)})") from None


def read_provenance(path: str | Path) -> dict[str, Any]:
    """The provenance dict of a table (of its first part for a directory)."""
    f = table_files(path)[0]
    md = _schema(f).metadata or {}
    if PROVENANCE_KEY not in md:
        raise LatmosDataError(f"{f}: no LATMOS provenance in the schema metadata (not a segment table)")
    try:
        prov = json.loads(md[PROVENANCE_KEY])
    except json.JSONDecodeError:
        prov = None
    if not isinstance(prov, dict):
        raise LatmosDataError(f"{f}: the LATMOS provenance in the schema metadata is not a JSON object")
    return prov


def table_digest(path: str | Path) -> str:
    """SHA-256 over the bytes of every file of the table (names relative to it, in order): the
    identity that augment, train and evaluate record and check. Any rewrite of a part changes it."""
    files = table_files(path)
    base = Path(path) if Path(path).is_dir() else None
    h = hashlib.sha256()
    for f in files:
        h.update((str(f.relative_to(base)) if base else "").encode() + b"\0")
        try:
            with f.open("rb") as fh:
                h.update(hashlib.file_digest(fh, "sha256").digest())
        except OSError as e:
            raise LatmosDataError(f"{f}: cannot read ({e.strerror})") from None
    return h.hexdigest()


def _check_provenance(path: Path, prov: dict[str, Any], expect: dict[str, Any] | None) -> None:
    for key, want in (expect or {}).items():
        if want is None:
            continue
        got = prov.get(key)
        if got != want:
            raise LatmosDataError(f"{path}: provenance {key}={got!r} does not match the requested {want!r}")


def embedding_dim(f: Path | str, schema: pa.Schema) -> int:
    """The embedding dimension of a table file's schema: ``fixed_size_binary(4·D)`` (its field
    metadata, when present, must say ``<f4`` and ``D``) or ``fixed_size_list<float>[D]``; anything else
    is a one-line :class:`LatmosDataError`."""
    if "embedding" not in schema.names:
        raise LatmosDataError(f"{f}: no embedding column (not a segment table)")
    fld = schema.field("embedding")
    t = fld.type
    if pa.types.is_fixed_size_binary(t):
        if t.byte_width % 4:
            raise LatmosDataError(f"{f}: embedding byte width {t.byte_width} is not a multiple of 4 (float32 values)")
        md = fld.metadata or {}
        if md.get(DTYPE_KEY, b"<f4") != b"<f4":
            raise LatmosDataError(f"{f}: embedding dtype {md[DTYPE_KEY].decode(errors='replace')!r} is not '<f4'")
        dim = t.byte_width // 4
        if DIM_KEY in md and md[DIM_KEY] != str(dim).encode():
            raise LatmosDataError(f"{f}: embedding byte width {t.byte_width} does not match latmos.dim="
                                  f"{md[DIM_KEY].decode(errors='replace')} (4 bytes a value)")
        return dim
    if pa.types.is_fixed_size_list(t) and pa.types.is_floating(t.value_type):
        return int(t.list_size)
    raise LatmosDataError(f"{f}: embedding column of type {t} (expected fixed_size_binary(4*D) or "
                          f"fixed_size_list<float32>[D])")


def _embedding_values(chunk: pa.Array, dim: int, where: Path) -> np.ndarray:
    """A chunk of the embedding column as ``[len, dim]`` values, zero copy for the binary layout."""
    if chunk.null_count:
        raise LatmosDataError(f"{where}: {chunk.null_count} null embedding rows")
    if pa.types.is_fixed_size_binary(chunk.type):
        buf = chunk.buffers()[1]
        return np.frombuffer(buf, dtype="<f4", count=len(chunk) * dim,
                             offset=chunk.offset * 4 * dim).reshape(-1, dim)
    return chunk.flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)


def _fill_parquet(f: Path, out: np.ndarray, dim: int) -> None:
    """Decode the embedding column of Parquet file ``f`` into ``out`` (its rows), row groups in parallel."""
    from concurrent.futures import ThreadPoolExecutor

    pf = pq.ParquetFile(f)
    md = pf.metadata
    starts = np.concatenate([[0], np.cumsum([md.row_group(i).num_rows for i in range(md.num_row_groups)])])
    if starts[-1] != len(out):
        raise LatmosDataError(f"{f}: {starts[-1]} embedding rows for {len(out)} metadata rows")

    def one(i: int) -> None:
        # each thread opens its own reader (ParquetFile is not thread-safe); arrow releases the GIL
        col = pq.ParquetFile(f, memory_map=True).read_row_group(i, columns=["embedding"], use_threads=False).column(0)
        at = int(starts[i])
        for chunk in col.chunks:
            out[at: at + len(chunk)] = _embedding_values(chunk, dim, f)
            at += len(chunk)

    threads = max(1, min(md.num_row_groups, os.cpu_count() or 1, 4))  # each holds one row group in flight
    if threads == 1:
        for i in range(md.num_row_groups):
            one(i)
    else:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(one, range(md.num_row_groups)))


def _read_arrow(f: Path, dim: int) -> tuple[pa.Table, np.ndarray]:
    """Metadata table and the memory-mapped (read-only, zero copy when in one chunk) embeddings."""
    t = pa.ipc.open_file(pa.memory_map(str(f), "r")).read_all()
    col = t.column("embedding")
    if col.num_chunks == 1:
        emb = _embedding_values(col.chunk(0), dim, f)
    else:
        emb = np.empty((t.num_rows, dim), np.float32)
        at = 0
        for chunk in col.chunks:
            emb[at: at + len(chunk)] = _embedding_values(chunk, dim, f)
            at += len(chunk)
    return t.select(META_COLUMNS), emb


def check_finite(emb: np.ndarray, meta: pd.DataFrame | pa.Table, where: str | Path, row0: int = 0) -> None:
    """Raise a one-line :class:`LatmosDataError` at the first row of ``emb`` holding NaN/inf."""
    # one pass: a row sum is non-finite if any value is (or, rarely, on overflow: checked exactly)
    with np.errstate(over="ignore", invalid="ignore"):
        sums = emb.sum(axis=1, dtype=np.float32)
    suspect = np.flatnonzero(~np.isfinite(sums))
    if len(suspect) == 0:
        return
    bad = suspect[~np.isfinite(emb[suspect]).all(axis=1)]
    if len(bad) == 0:
        return
    i = int(bad[0])
    uid = meta["take_uid"][i]
    idx = meta["segment_index"][i]
    uid, idx = (uid.as_py(), idx.as_py()) if isinstance(meta, pa.Table) else (uid, idx)
    raise LatmosDataError(f"{where}: embedding row {row0 + i} (take {uid}, segment {idx}) holds NaN/inf"
                          f" ({len(bad)} such rows); re-extract the table")


def read_segment_table(path: str | Path, expect: dict[str, Any] | None = None,
                       splits: list[str] | None = None) -> SegmentTable:
    """Read a segment table (file or directory of parts) into memory.

    Args:
        path: a ``.parquet`` / ``.arrow`` file or a directory of part files.
        expect: provenance keys that must match, e.g. ``{"source": "omnivore"}``; a mismatch raises
            :class:`LatmosDataError` naming the file and the key.
        splits: keep only these splits.

    Returns:
        :class:`SegmentTable`; embeddings are one contiguous float32 array (read-only and
        memory-mapped for a single ``.arrow`` file read whole), finite (checked).
    """
    files = table_files(path)
    provs = [read_provenance(f) for f in files]
    comparable = [{k: v for k, v in p.items() if k not in ("shard", "num_shards", "created")} for p in provs]
    for f, p in zip(files[1:], comparable[1:]):
        if p != comparable[0]:
            raise LatmosDataError(f"{f}: provenance differs from the other parts of {path}")
    _check_provenance(Path(path), provs[0], expect)
    dims, counts = [], []
    for f in files:
        dims.append(embedding_dim(f, _schema(f)))
        try:
            counts.append(pq.ParquetFile(f).metadata.num_rows if f.suffix != ".arrow" else None)
        except (pa.ArrowException, OSError) as e:
            raise LatmosDataError(f"{f}: unreadable ({_first_line(e)})") from None
        if dims[-1] != dims[0]:
            raise LatmosDataError(f"{f}: embedding dim {dims[-1]} differs from the other parts ({dims[0]})")
    dim = dims[0]
    # several Parquet parts decode straight into one preallocated array (peak ~1x the embeddings)
    total = sum(counts) if len(files) > 1 and None not in counts else None
    out = np.empty((total, dim), np.float32) if total is not None else None
    metas, embs, at = [], [], 0
    for f in files:
        try:
            if f.suffix == ".arrow":
                m, e = _read_arrow(f, dim)
            else:
                m = pq.read_table(f, columns=META_COLUMNS)
                e = out[at: at + m.num_rows] if out is not None else np.empty((m.num_rows, dim), np.float32)
                _fill_parquet(f, e, dim)
        except (pa.ArrowException, OSError, KeyError) as e:
            raise LatmosDataError(f"{f}: unreadable ({_first_line(e)})") from None
        check_finite(e, m, f)
        metas.append(m)
        embs.append(e)
        at += m.num_rows
    meta_table = pa.concat_tables(metas) if len(metas) > 1 else metas[0]
    emb = out if out is not None else np.concatenate(embs) if len(embs) > 1 else embs[0]
    del embs
    if splits is not None:
        keep = np.isin(meta_table.column("split").to_numpy(zero_copy_only=False), splits)
        meta_table = meta_table.filter(pa.array(keep))
        emb = emb[keep]
    meta = meta_table.to_pandas()
    for c in ("step_unique_id",):
        meta[c] = meta[c].astype("Int32")
    return SegmentTable(meta, emb, provs[0])
