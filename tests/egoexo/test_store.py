"""Segment-feature table: round trip, partitioned datasets, provenance checks, bad files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.dataset as pads
import pyarrow.parquet as pq
import pytest

from pipeline.core.errors import LatmosDataError
from pipeline.egoexo import Segment, Take, takes_to_frame
from pipeline.egoexo.store import (
    ROW_GROUP,
    embedding_array,
    read_provenance,
    read_segment_table,
    table_digest,
    write_segment_table,
)


def _meta(n_takes=3, n=4, split="train"):
    takes = [Take(f"uid-{i}", f"take_{i}", "cooking", split,
                  [Segment(j * 2.0, j * 2.0 + 1.5, 100 + j, j, f"step {j}", None, j % 2 == 0) for j in range(n)])
             for i in range(n_takes)]
    return takes_to_frame(takes)


def test_roundtrip(tmp_path):
    meta = _meta()
    emb = np.random.default_rng(0).standard_normal((len(meta), 16)).astype(np.float32)
    p = write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "omnivore", "modality": "video"})
    t = read_segment_table(p, expect={"source": "omnivore", "modality": "video"})
    assert np.array_equal(t.embeddings, emb) and t.embeddings.flags.c_contiguous
    assert t.meta["step_unique_id"].tolist() == meta["step_unique_id"].tolist()
    assert t.meta["step_description"].isna().all()
    assert t.provenance["dim"] == 16 and "latmos_version" in t.provenance
    assert not list(tmp_path.glob(".*.tmp"))  # atomic write left no temp file
    # pandas and pyarrow.dataset read the same file
    assert len(pd.read_parquet(p)) == len(meta)


def test_partitioned_directory(tmp_path):
    rng = np.random.default_rng(1)
    parts = []
    for i, split in enumerate(["train", "val"]):
        m = _meta(2, 3, split)
        m["take_uid"] = m["take_uid"] + f"-{split}"
        e = rng.standard_normal((len(m), 8)).astype(np.float32)
        write_segment_table(tmp_path / "ds" / f"part-{i:05d}.parquet", m, e, {"source": "xclip", "shard": i})
        parts.append(e)
    t = read_segment_table(tmp_path / "ds")
    assert len(t) == 12 and np.array_equal(t.embeddings, np.concatenate(parts))
    assert pads.dataset(str(tmp_path / "ds")).count_rows() == 12
    assert len(read_segment_table(tmp_path / "ds", splits=["val"])) == 6
    write_segment_table(tmp_path / "ds" / "part-00009.parquet", _meta(1, 1), np.zeros((1, 8), np.float32),
                        {"source": "open_clip"})
    with pytest.raises(LatmosDataError, match="provenance differs"):
        read_segment_table(tmp_path / "ds")


def test_bad_tables(tmp_path):
    meta = _meta(1, 2)
    with pytest.raises(LatmosDataError, match="NaN/inf"):
        write_segment_table(tmp_path / "x.parquet", meta, np.full((2, 4), np.nan, np.float32), {})
    assert not (tmp_path / "x.parquet").exists()
    (tmp_path / "junk.parquet").write_bytes(b"PAR1 junk")
    with pytest.raises(LatmosDataError, match="not a readable Parquet"):
        read_segment_table(tmp_path / "junk.parquet")
    pd.DataFrame({"a": [1]}).to_parquet(tmp_path / "plain.parquet")
    with pytest.raises(LatmosDataError, match="no LATMOS provenance"):
        read_provenance(tmp_path / "plain.parquet")
    with pytest.raises(LatmosDataError, match="not found"):
        read_segment_table(tmp_path / "nope.parquet")


def test_no_side_file_and_old_side_files_are_ignored(tmp_path):
    meta = _meta(2, 3)
    emb = np.random.default_rng(2).standard_normal((len(meta), 8)).astype(np.float32)
    p = write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})
    assert sorted(f.name for f in tmp_path.iterdir()) == ["t.parquet"]  # nothing beside the table
    # an old version's hidden cache holding other embeddings (the table rewritten by another tool
    # kept its schema metadata): the reader returns the file's own embeddings
    stale = emb + 1
    w = pa.ipc.new_file(str(tmp_path / ".t.embeddings.arrow"), pa.schema([("embedding", pa.float32())]))
    w.write_batch(pa.record_batch([pa.array(stale.reshape(-1))], names=["embedding"]))
    w.close()
    assert np.array_equal(read_segment_table(p).embeddings, emb)
    assert np.array_equal(read_segment_table(tmp_path).embeddings, emb)  # a directory: the cache is no part
    assert np.array_equal(read_segment_table(p, splits=["train"]).embeddings, emb)


@pytest.mark.parametrize("rows", [5, ROW_GROUP * 2 + 3])
def test_arrow_ipc_format_reads_like_parquet(tmp_path, rows):
    meta = pd.concat([_meta(1, 1)] * rows, ignore_index=True)
    emb = np.random.default_rng(3).standard_normal((rows, 6)).astype(np.float32)
    a = read_segment_table(write_segment_table(tmp_path / "t.arrow", meta, emb, {"source": "x"}))
    b = read_segment_table(write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"}))
    assert np.array_equal(a.embeddings, emb) and np.array_equal(b.embeddings, emb)
    assert a.meta.equals(b.meta) and a.provenance == b.provenance
    assert not a.embeddings.flags.writeable  # the .arrow file's memory-mapped bytes, not a copy
    assert pq.ParquetFile(tmp_path / "t.parquet").metadata.num_row_groups == -(-rows // ROW_GROUP)
    with pytest.raises(LatmosDataError, match=r"\.parquet or \.arrow"):
        write_segment_table(tmp_path / "t.npy", meta, emb, {})


def _fsl(emb: np.ndarray) -> pa.FixedSizeListArray:
    """The embedding column as ``fixed_size_list<float32>[D]`` (older tables, other tools)."""
    return pa.FixedSizeListArray.from_arrays(pa.array(emb.reshape(-1), type=pa.float32()), emb.shape[1])


def _rewrite(p, col: pa.Array | None, fmt: str, **parquet_kw) -> None:
    """Another tool rewrites table ``p`` with another embedding column (None: without one), keeping the
    schema metadata."""
    t = pq.read_table(p) if fmt == "parquet" else pa.ipc.open_file(str(p)).read_all()
    i = t.schema.get_field_index("embedding")
    t = t.remove_column(i) if col is None else t.set_column(i, pa.field("embedding", col.type), col)
    if fmt == "parquet":
        pq.write_table(t, p, **parquet_kw)
    else:
        with pa.OSFile(str(p), "wb") as sink, pa.ipc.new_file(sink, t.schema) as w:
            w.write_table(t)


def test_parquet_embedding_is_plain_uncompressed_fixed_len_bytes(tmp_path):
    meta = _meta(2, 3)
    emb = np.random.default_rng(6).standard_normal((len(meta), 8)).astype(np.float32)
    p = write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})
    pf = pq.ParquetFile(p)
    i = pf.schema_arrow.get_field_index("embedding")
    col = pf.metadata.row_group(0).column(i)
    assert col.physical_type == "FIXED_LEN_BYTE_ARRAY" and col.compression == "UNCOMPRESSED"
    assert set(col.encodings) <= {"PLAIN", "RLE", "BIT_PACKED"} and not col.has_dictionary_page
    fld = pf.schema_arrow.field("embedding")
    assert fld.type == pa.binary(32) and not fld.nullable
    assert fld.metadata == {b"latmos.dtype": b"<f4", b"latmos.dim": b"8"}
    # the bytes are the little-endian float32 values, row after row
    raw = pq.read_table(p, columns=["embedding"]).column(0).to_pylist()
    assert b"".join(raw) == emb.astype("<f4").tobytes()


@pytest.mark.parametrize("fmt", ["parquet", "arrow"])
@pytest.mark.parametrize("rows", [6, ROW_GROUP + 5])
def test_fixed_size_list_tables_read_like_binary_ones(tmp_path, fmt, rows):
    meta = pd.concat([_meta(1, 1)] * rows, ignore_index=True)
    emb = np.random.default_rng(7).standard_normal((rows, 12)).astype(np.float32)
    new = write_segment_table(tmp_path / f"new.{fmt}", meta, emb, {"source": "x"})
    old = write_segment_table(tmp_path / f"old.{fmt}", meta, emb, {"source": "x"})
    _rewrite(old, _fsl(emb), fmt, row_group_size=ROW_GROUP)
    assert pa.types.is_fixed_size_list((pq.read_schema(old) if fmt == "parquet"
                                        else pa.ipc.open_file(str(old)).schema).field("embedding").type)
    a, b = read_segment_table(new), read_segment_table(old)
    assert np.array_equal(a.embeddings, emb) and np.array_equal(b.embeddings, emb)
    assert a.meta.equals(b.meta) and b.embeddings.dtype == np.float32


@pytest.mark.parametrize("fmt", ["parquet", "arrow"])
def test_bad_embedding_columns_are_one_line_errors(tmp_path, fmt):
    meta = _meta(1, 3)
    emb = np.arange(24, dtype=np.float32).reshape(3, 8)
    p = tmp_path / f"t.{fmt}"
    cases = [
        (pa.array([b"\0" * 30] * 3, pa.binary(30)), "byte width 30 is not a multiple of 4"),
        (None, "no embedding column"),
        (pa.array([[1, 2]] * 3, pa.list_(pa.int64(), 2)), "embedding column of type"),
        (pa.array([b"\0" * 32, None, b"\0" * 32], pa.binary(32)), "1 null embedding rows"),
    ]
    for col, msg in cases:
        write_segment_table(p, meta, emb, {"source": "x"})
        _rewrite(p, col, fmt)
        with pytest.raises(LatmosDataError, match=rf"t\.{fmt}: .*{msg}") as e:
            read_segment_table(p)
        assert "\n" not in str(e.value)
    # field metadata that contradicts the byte width
    write_segment_table(p, meta, emb, {"source": "x"})
    t = pq.read_table(p) if fmt == "parquet" else pa.ipc.open_file(str(p)).read_all()
    for md, msg in (({b"latmos.dim": b"16"}, "byte width 32 does not match latmos.dim=16"),
                    ({b"latmos.dtype": b">f8"}, "dtype '>f8' is not '<f4'")):
        col = t.column("embedding")
        t2 = t.set_column(t.schema.get_field_index("embedding"),
                                      pa.field("embedding", col.type, nullable=False, metadata=md), col)
        if fmt == "parquet":
            pq.write_table(t2, p)
        else:
            with pa.OSFile(str(p), "wb") as sink, pa.ipc.new_file(sink, t2.schema) as w:
                w.write_table(t2)
        with pytest.raises(LatmosDataError, match=msg):
            read_segment_table(p)


@pytest.mark.parametrize("layout", ["binary", "fixed_size_list"])
@pytest.mark.parametrize("fmt", ["parquet", "arrow"])
def test_non_finite_embedding_row_refused_on_read(tmp_path, fmt, layout):
    meta = _meta(2, 3)
    emb = np.random.default_rng(4).standard_normal((len(meta), 8)).astype(np.float32)
    p = write_segment_table(tmp_path / f"t.{fmt}", meta, emb, {"source": "x"})
    # another tool rewrites the file with one NaN row, keeping the schema metadata
    bad = emb.copy()
    bad[4, 2] = np.nan
    _rewrite(p, embedding_array(bad) if layout == "binary" else _fsl(bad), fmt)
    uid, seg = meta["take_uid"][4], meta["segment_index"][4]
    with pytest.raises(LatmosDataError, match=rf"t\.{fmt}: embedding row 4 \(take {uid}, segment {seg}\) holds NaN/inf"):
        read_segment_table(p)
    # huge but finite values whose row sum overflows are no error
    big = np.full((len(meta), 8), 3e38, np.float32)
    assert np.isfinite(read_segment_table(write_segment_table(tmp_path / f"b.{fmt}", meta, big, {})).embeddings).all()


def test_table_digest_changes_with_any_rewrite(tmp_path):
    meta = _meta(2, 3)
    emb = np.random.default_rng(5).standard_normal((len(meta), 8)).astype(np.float32)
    p = write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})
    d = table_digest(p)
    assert table_digest(write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})) == d  # deterministic
    write_segment_table(tmp_path / "t.parquet", meta, emb * 2, {"source": "x"})
    assert table_digest(p) != d


def test_atomic_writes_get_the_umask_mode_not_mkstemps_private_one(tmp_path):
    import os
    import stat

    from pipeline.core.io import atomic_path, atomic_write_json

    old = os.umask(0o022)  # the usual umask, whatever the runner's: 0644, not 0600
    try:
        out = atomic_write_json(tmp_path / "r.json", {"a": 1})
        with atomic_path(tmp_path / "sub" / "m.bin") as tmp:  # a writer that fills the temporary path itself
            tmp.write_bytes(b"x")
    finally:
        os.umask(old)
    for p in (out, tmp_path / "sub" / "m.bin"):
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644
    assert not list(tmp_path.rglob("*.tmp"))


def test_extract_writes_the_arrow_format_too(tiny_world, tiny_table, tmp_path):
    from feature_extractors.job import extract_features

    out = tmp_path / "segments.arrow"
    extract_features("omnivore", tiny_world, out, progress=False)
    a, b = read_segment_table(out), read_segment_table(tiny_table)
    assert np.array_equal(a.embeddings, b.embeddings) and a.meta.equals(b.meta)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["segments.arrow"]
