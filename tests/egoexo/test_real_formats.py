"""Readers on fixtures in the exact real formats (research/egoexo4d_keystep_benchmark_facts.md): ego
camera tokens without digits, time tokens with 0-5 decimals carried as strings, ``health_cooking``,
CSV-quoted step names with commas, a val split covering only part of the label space, and
segments with end <= start counted and skipped."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from pipeline.core.errors import LatmosDataError
from pipeline.egoexo import SkipLog, load_benchmark_segments, load_keystep_takes, load_label_mapping
from pipeline.egoexo.readers import parse_segment_name

# LF line endings, a trailing newline, two quoted names (one with a comma, one with a quote)
LABEL_MAPPING = (
    "label_id,step_unique_id,step_name,scenario_name\n"
    "0,1567,Stir the mixture,cooking\n"
    "1,502,Check paper recipe,cooking\n"
    "2,492,Adjust the stove heat,cooking\n"
    '3,1100,"Add salt, pepper and oil.",cooking\n'
    "4,503,Set a timer,health_cooking\n"
    '5,2044,"Inflate the ""tube""",bike\n'
    "6,843,unbox package,health\n"
)
NAMES = ["val/georgiatech_covid_07_6/start0_end18.2_aria_214-1.mp4",
         "val/georgiatech_covid_07_6/start18.2_end1458.14418_aria01_214-1.mp4",
         "val/georgiatech_covid_07_6/start1458.14418_end1460.5_aria02_214-1.mp4",
         "val/georgiatech_covid_07_6/start1460.5_end1460.5_aria02_214-1.mp4"]  # end <= start


@pytest.fixture()
def root(tmp_path: Path) -> Path:
    b = tmp_path / "annotations" / "keystep_benchmark"
    b.mkdir(parents=True)
    (b / "label_mapping.csv").write_bytes(LABEL_MAPPING.encode())
    segs = []
    for n, lab, uid in zip(NAMES, (6, 4, 1, 1), (843, 503, 502, 502)):
        p = parse_segment_name(n)
        segs.append({"segment_name_list": [n], "ego_segment_name": n, "take_uid": "77cd56fc-6b68-4c7f-814b-81545484dd2d",
                     "take_name": p["take_name"], "start_time": float(p["start"]), "end_time": float(p["end"]),
                     "step_unique_id": uid, "label_id": lab, "step_name": "x"})
    (b / "keystep_segment_val.json").write_text(json.dumps({"date": "04/02/2024", "splits": "val",
                                                            "description": "EgoExo4D Fine-grained Keystep Recognition",
                                                            "segments": segs}))
    raw = {"annotations": {"u1": {"take_uid": "u1", "take_name": "cmu_bike14_4", "scenario": "Remove a Wheel",
                                  "segments": [{"start_time": 0.0, "end_time": 4.5, "step_unique_id": 2044},
                                               {"start_time": 4.5, "end_time": 4.5, "step_unique_id": 2044},
                                               {"start_time": 9.0, "end_time": 8.0, "step_unique_id": 2044},
                                               {"start_time": 5.0, "end_time": 7.25, "step_unique_id": 1567}]}},
           "taxonomy": {}, "vocabulary": {}}
    (tmp_path / "annotations" / "keystep_val.json").write_text(json.dumps(raw))
    return tmp_path


def test_label_mapping_quoted_names_and_health_cooking(root):
    lm = load_label_mapping(root)
    assert list(lm["label_id"]) == list(range(7))
    names = dict(zip(lm["label_id"], lm["step_name"]))
    assert names[3] == "Add salt, pepper and oil." and names[5] == 'Inflate the "tube"' and names[6] == "unbox package"
    assert dict(zip(lm["label_id"], lm["scenario_name"]))[4] == "health_cooking"


def test_segment_names_are_carried_as_strings(root):
    skips = SkipLog("read")
    df = load_benchmark_segments(root, "val", skips=skips)
    assert list(df["ego_segment_name"]) == NAMES[:3]  # exactly as given, the aria token without digits too
    assert skips.counts["zero-length or inverted benchmark segments"] == 1
    parts = [parse_segment_name(n) for n in NAMES]
    assert [p["start"] for p in parts] == ["0", "18.2", "1458.14418", "1460.5"]
    assert [p["cam"] for p in parts] == ["aria_214-1", "aria01_214-1", "aria02_214-1", "aria02_214-1"]
    # val covers only part of the label space; top-1 is over the val segments, not the classes
    assert set(df["label_id"]) < set(load_label_mapping(root)["label_id"])
    with pytest.raises(LatmosDataError, match="is not <split>/<take_name>"):
        parse_segment_name("val/take/start1_end2.mp4")


def test_degenerate_raw_segments_are_counted(root):
    skips = SkipLog("read")
    takes = load_keystep_takes(root, ("val",), skips=skips)
    assert [s.start_time for s in takes[0].segments] == [0.0, 5.0]
    assert skips.counts["zero-length or inverted segments"] == 2
