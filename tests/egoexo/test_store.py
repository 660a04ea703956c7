"""Segment-feature table: round trip, partitioned datasets, provenance checks, bad files."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pyarrow.dataset as pads
import pytest

from pipeline.core.errors import LatmosDataError
from pipeline.egoexo import Segment, Take, takes_to_frame
from pipeline.egoexo.store import read_provenance, read_segment_table, write_segment_table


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


def test_embedding_cache(tmp_path):
    from pipeline.egoexo.store import cache_path

    meta = _meta(2, 3)
    emb = np.random.default_rng(2).standard_normal((len(meta), 8)).astype(np.float32)
    p = write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})
    c = cache_path(p)
    assert c.is_file()
    t = read_segment_table(p)
    assert np.array_equal(t.embeddings, emb) and not t.embeddings.flags.writeable  # memory-mapped cache
    c.unlink()  # no cache: decode Parquet
    assert np.array_equal(read_segment_table(p).embeddings, emb)
    write_segment_table(tmp_path / "t.parquet", meta, emb, {"source": "x"})
    emb2 = emb + 1
    write_segment_table(tmp_path / "u.parquet", meta, emb2, {"source": "x"})
    cache_path(tmp_path / "u.parquet").replace(c)  # a stale cache (other digest) is ignored
    assert np.array_equal(read_segment_table(p).embeddings, emb)
    assert np.array_equal(read_segment_table(p, splits=["train"]).embeddings, emb)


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
