"""Ego-Exo4D readers on the real layout, its documented variants and bad input."""

from __future__ import annotations

import json
import shutil

import pytest

from pipeline.core.errors import LatmosDataError
from pipeline.egoexo import (
    SkipLog,
    load_benchmark_segments,
    load_benchmark_takes,
    load_keystep_takes,
    load_label_mapping,
    load_splits,
    load_vocabulary,
)


def _copy(tiny_world, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(tiny_world / "annotations", root / "annotations")
    shutil.copy(tiny_world / "takes.json", root / "takes.json")
    return root


def test_reads_generated_layout(tiny_world):
    skips = SkipLog("read")
    takes = load_keystep_takes(tiny_world, skips=skips)
    assert {t.split for t in takes} == {"train", "val"}
    for t in takes:
        starts = [s.start_time for s in t.segments]
        assert starts == sorted(starts)
        assert all(s.end_time > s.start_time for s in t.segments)
        assert t.duration_sec is not None
    splits = load_splits(tiny_world)
    assert all(splits[t.take_uid] == t.split for t in takes)
    voc = load_vocabulary(tiny_world)
    assert all(s.step_unique_id in voc.names for t in takes for s in t.segments)
    # a step shared by scenarios has one unique id and appears in several taxonomies
    shared = [u for u in voc.names if sum(u in voc.scenario_steps(sc) for sc in voc.taxonomy) > 1]
    assert shared


def test_variants_tolerated(tiny_world, tmp_path):
    root = _copy(tiny_world, tmp_path)
    path = root / "annotations" / "keystep_train.json"
    data = json.loads(path.read_text())
    uid, take = next(iter(data["annotations"].items()))
    take["annotation_metadata"] = take.pop("annotation_meta", {})  # the docs' spelling
    take["segments"] = take["segments"][::-1]  # unsorted
    take["segments"].append(dict(take["segments"][0]))  # an overlapping duplicate
    bad = dict(take["segments"][0], start_time=5.0, end_time=5.0)  # zero length
    take["segments"].append(bad)
    path.write_text(json.dumps(data))
    skips = SkipLog("read")
    t = next(t for t in load_keystep_takes(root, skips=skips) if t.take_uid == uid)
    assert [s.start_time for s in t.segments] == sorted(s.start_time for s in t.segments)
    assert skips.counts["zero-length or inverted segments"] >= 1
    # splits.json variant with split_to_take_uids only
    sp = json.loads((root / "annotations" / "splits.json").read_text())
    (root / "annotations" / "splits.json").write_text(json.dumps({"split_to_take_uids": sp["split_to_take_uids"]}))
    assert load_splits(root)[uid] == "train"


@pytest.mark.parametrize("content, match", [
    ('{"annotations": {"a": {"segments": [', "malformed JSON"),
    ('[1, 2]', "expected an object"),
    ('{"annotations": {"a": {"take_uid": "a"}}}', "has no 'segments' list"),
    ('{"annotations": {"a": {"take_uid": "a", "segments": [{"start_time": "x", "end_time": 2}]}}}', "not a number"),
    ('{"annotations": {}}', "is empty"),
])
def test_bad_keystep_json(tiny_world, tmp_path, content, match):
    root = _copy(tiny_world, tmp_path)
    (root / "annotations" / "keystep_val.json").write_text(content)
    with pytest.raises(LatmosDataError, match=match) as e:
        load_keystep_takes(root)
    assert "keystep_val.json" in str(e.value) and "\n" not in str(e.value)


def test_missing_file(tmp_path):
    with pytest.raises(LatmosDataError, match="file not found"):
        load_keystep_takes(tmp_path)


def test_benchmark_files(tiny_world, tmp_path):
    lm = load_label_mapping(tiny_world)
    assert list(lm.columns[:4]) == ["label_id", "step_unique_id", "step_name", "scenario_name"]
    assert lm["label_id"].tolist() == list(range(len(lm)))
    val = load_benchmark_segments(tiny_world, "val")
    assert set(val["step_unique_id"].dropna().astype(int)) <= set(lm["step_unique_id"])
    assert val["ego_segment_name"].str.startswith("val/").all()
    test = load_benchmark_segments(tiny_world, "test")
    assert test["label_id"].isna().all()
    takes = load_benchmark_takes(tiny_world, "test")
    assert sum(len(t.segments) for t in takes) == len(test)
    root = _copy(tiny_world, tmp_path)
    csv = root / "annotations" / "keystep_benchmark" / "label_mapping.csv"
    lines = csv.read_text().splitlines()
    csv.write_text("\n".join([lines[0]] + lines[2:]) + "\n")  # label_id 0 missing
    with pytest.raises(LatmosDataError, match="without gaps"):
        load_label_mapping(root)
