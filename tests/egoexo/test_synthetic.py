"""The synthetic worlds (pipeline/egoexo/synthetic/): determinism, real layout, readers, edge cases,
task-graph constraints, confusable prototypes and benchmark consistency. Uses a small config."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from feature_extractors.job import extract_features
from pipeline.egoexo import (
    load_benchmark_segments,
    load_keystep_takes,
    load_label_mapping,
    load_splits,
    load_takes_json,
    load_vocabulary,
)
from pipeline.egoexo.synthetic import (
    SCENARIOS,
    SynthConfig,
    TaskGraphs,
    build_world,
    confusable_clusters,
    generate_world,
    is_valid_order,
    num_feature_windows,
    scenario_by_name,
)

SMALL = SynthConfig.small(takes_per_scenario=8, benchmark_min_instances=3, duration_scale=0.5)
UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-4[0-9a-f]{3}-[89ab][0-9a-f]{3}-[0-9a-f]{12}$")


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth") / "root"
    summary = generate_world(root, seed=3, config=SMALL)
    return root, summary


def test_deterministic_bytes(world, tmp_path):
    root, summary = world
    again = generate_world(tmp_path / "again", seed=3, config=SMALL)
    a, b = _files(root), _files(tmp_path / "again")
    assert a.keys() == b.keys()
    assert [k for k in a if a[k] != b[k]] == []
    assert again.as_dict() | {"root": "", "seconds": 0} == summary.as_dict() | {"root": "", "seconds": 0}
    generate_world(tmp_path / "other", seed=4, config=SMALL)
    c = _files(tmp_path / "other")
    assert a["takes.json"] != c["takes.json"]
    assert a["annotations/keystep_train.json"] != c["annotations/keystep_train.json"]
    pt_a, pt_c = {k for k in a if k.endswith(".pt")}, {k for k in c if k.endswith(".pt")}
    assert pt_a and pt_c and not pt_a & pt_c  # fresh take_uids


def test_layout_matches_real(world):
    root, summary = world
    assert (root / "takes.json").is_file()
    for rel in ("annotations/splits.json", "annotations/keystep_train.json", "annotations/keystep_val.json",
                "annotations/keystep_benchmark/label_mapping.csv",
                *(f"annotations/keystep_benchmark/keystep_segment_{s}.json" for s in ("train", "val", "test_unannotated"))):
        assert (root / rel).is_file(), rel
    assert not (root / "annotations/keystep_test.json").exists()  # no raw test annotations, as in the release
    takes = json.loads((root / "takes.json").read_text())
    assert isinstance(takes, list) and len(takes) == summary.num_takes
    names = set()
    for t in takes:
        assert UUID_RE.match(t["take_uid"])
        assert re.match(r"^[a-z]+_(cooking|covid|bike)_\d\d_\d+$", t["take_name"]), t["take_name"]
        names.add(t["take_name"])
        assert t["root_dir"] == f"takes/{t['take_name']}"
        frames = t["timesync_end_idx"] - t["timesync_start_idx"] - 1
        assert frames == round(t["duration_sec"] * 30)
        aria = [c["cam_id"] for c in t["capture"]["cameras"] if c["is_ego"]]
        assert len(aria) == 1 and t["frame_aligned_videos"][aria[0]]["rgb"]["stream_id"] == "214-1"
        assert t["parent_task_name"] in {"Cooking", "Health", "Bike Repair"}
    assert len(names) == len(takes)
    sp = json.loads((root / "annotations/splits.json").read_text())
    assert set(sp) == {"split_to_take_uids", "take_uid_to_split", "take_uid_to_benchmark"}
    assert set(sp["split_to_take_uids"]) == {"train", "val", "test"}
    for split, uids in sp["split_to_take_uids"].items():
        assert all(sp["take_uid_to_split"][u] == split for u in uids)
    raw = json.loads((root / "annotations/keystep_train.json").read_text())
    assert set(raw) == {"annotations", "taxonomy", "vocabulary"}
    take = next(iter(raw["annotations"].values()))
    assert set(take) == {"take_uid", "take_name", "scenario", "annotation_meta", "segments"}
    assert set(take["segments"][0]) == {"start_time", "end_time", "step_id", "step_name", "step_description",
                                        "is_essential", "step_unique_id"}
    assert all(isinstance(k, str) for k in raw["vocabulary"])
    assert set(raw["taxonomy"]) == {sc.name for sc in SCENARIOS}
    # feature files: ego <uid>_aria0X_rgb.pt with N = _num_fvs(F) rows of 1536 float32
    meta = {t["take_uid"]: t for t in takes}
    fdir = root / "features/omnivore_video"
    ego = sorted(fdir.glob("*_aria*_rgb.pt"))
    assert len(ego) == summary.num_takes - 1
    for p in ego:
        uid, cam, stream = p.stem.split("_")
        assert cam.startswith("aria") and stream == "rgb" and uid in meta
        t = torch.load(p, weights_only=True)
        assert t.dtype == torch.float32 and t.shape[-1] == 1536 and t.ndim in (2, 3)
        assert t.reshape(-1, 1536).shape[0] == num_feature_windows(round(meta[uid]["duration_sec"] * 30))
        assert torch.isfinite(t).all()
    assert num_feature_windows(1800) == 112 and num_feature_windows(48) == 2 and num_feature_windows(20) == 1


def test_readers_read_it(world, tmp_path):
    root, s = world
    takes = load_keystep_takes(root)
    assert len(takes) == s.annotated_takes == s.takes_by_split["train"] + s.takes_by_split["val"]
    for split in ("train", "val"):
        assert sum(len(t.segments) for t in takes if t.split == split) == s.segments_by_split[split]
    splits = load_splits(root)
    assert len(splits) == s.num_takes and all(splits[t.take_uid] == t.split for t in takes)
    assert sum(v == "test" for v in splits.values()) == s.takes_by_split["test"]
    assert len(load_takes_json(root)) == s.num_takes
    assert all(t.duration_sec is not None for t in takes)
    voc = load_vocabulary(root)
    seen = {seg.step_unique_id for t in takes for seg in t.segments}
    assert seen <= set(voc.names) and len(seen) == s.num_steps
    for sc in SCENARIOS:
        assert voc.scenario_steps(sc.name) == {st.uid for st in sc.steps}
    # shared steps: one unique id, different scenario-local ids
    for uid in s.shared_steps:
        ids = {n["id"] for sc in voc.taxonomy.values() for n in sc.values() if n.get("unique_id") == uid}
        assert len(ids) >= 2
    out = tmp_path / "seg.parquet"
    ex = extract_features("omnivore", root, out, progress=False)
    assert ex.num_takes == s.annotated_takes and ex.num_done == s.annotated_takes - 1
    assert ex.failed == {s.edge_cases["no_feature_file"]: "no feature file"}
    no_feat = next(t for t in takes if t.take_uid == s.edge_cases["no_feature_file"])
    assert ex.num_segments == s.segments_by_split["train"] + s.segments_by_split["val"] - len(no_feat.segments)


def test_edge_cases_present(world):
    root, s = world
    e = s.edge_cases
    fdir = root / "features/omnivore_video"
    assert not list(fdir.glob(f"{e['no_feature_file']}_*"))
    assert (fdir / "config.yaml").is_file()
    for uid in e["exo_files"]:
        assert (fdir / f"{uid}_cam01_0.pt").is_file()
    for uid in e["rank3_tensor"]:
        (p,) = fdir.glob(f"{uid}_aria*_rgb.pt")
        t = torch.load(p, weights_only=True)
        assert t.ndim == 3 and t.shape[1] == 1
    takes = {t.take_uid: t for t in load_keystep_takes(root)}
    short = takes[e["short_segment"]["take_uid"]]
    assert min(sg.end_time - sg.start_time for sg in short.segments) < 1.0
    past = takes[e["segment_past_feature_end"]["take_uid"]]
    assert past.split == "val"
    n = num_feature_windows(round(past.duration_sec * 30))
    last_window_end = ((round(past.duration_sec * 30) - 32) / 30 if n > 1 else 0) + 32 / 30
    assert past.segments[-1].end_time > last_window_end and past.segments[-1].start_time < last_window_end
    vo = e["val_only_step"]
    assert takes[vo["take_uid"]].split == "val"
    train_ids = {sg.step_unique_id for t in takes.values() if t.split == "train" for sg in t.segments}
    val_ids = {sg.step_unique_id for t in takes.values() if t.split == "val" for sg in t.segments}
    assert vo["step_unique_id"] in val_ids - train_ids
    raw = json.loads((root / "annotations/keystep_val.json").read_text())["annotations"][e["unsorted_segments"]]
    starts = [sg["start_time"] for sg in raw["segments"]]
    assert starts != sorted(starts)
    # gaps between segments exist and segment lengths vary
    gaps = [b.start_time - a.end_time for t in takes.values() for a, b in zip(t.segments, t.segments[1:])]
    assert any(g > 0.4 for g in gaps) and any(g < 0.01 for g in gaps)


def test_precedence_constraints_hold(world):
    root, _ = world
    orders: dict[str, set[tuple[int, ...]]] = {}
    for t in load_keystep_takes(root):
        sc = scenario_by_name(t.scenario)
        uids = [sg.step_unique_id for sg in t.segments]
        assert is_valid_order(sc, uids, complete=True), (t.take_name, uids)
        # an independent check of the raw "after" lists: each present predecessor ends before the step starts
        key_of = {st.uid: st.key for st in sc.steps}
        start = {key_of[sg.step_unique_id]: sg.start_time for sg in t.segments}
        end = {key_of[sg.step_unique_id]: sg.end_time for sg in t.segments}
        for st in sc.steps:
            for a in st.after:
                if st.key in start and a in start:
                    assert end[a] <= start[st.key]
        assert all(sg.is_essential == sc.by_uid()[sg.step_unique_id].is_essential for sg in t.segments)
        orders.setdefault(t.scenario, set()).add(tuple(uids))
    assert all(len(o) > 1 for o in orders.values())  # different valid orders and lengths per scenario
    omelet = scenario_by_name("Cooking an Omelet")
    u = {st.key: st.uid for st in omelet.steps}
    assert not is_valid_order(omelet, [u["pepper"], u["crack"]])
    assert is_valid_order(omelet, [u["crack"], u["salt"]]) and not is_valid_order(omelet, [u["crack"], u["salt"]], True)


def test_confusable_prototypes_near_identical():
    w = build_world(0, SynthConfig.small(takes_per_scenario=5))
    P = w.prototypes.astype(np.float64)
    mean = P.mean(axis=0)
    clusters = confusable_clusters()
    assert len(clusters) >= 4 and all(len(v) >= 2 for v in clusters.values())
    dist = np.linalg.norm(P[:, None] - P[None], axis=-1)
    members = {u for v in clusters.values() for u in v}
    for uids in clusters.values():
        ix = [w.step_uids.index(u) for u in uids]
        within = max(dist[i, j] for i in ix for j in ix if i != j)
        others = [j for j in range(len(P)) if w.step_uids[j] not in uids]
        between = min(dist[i, j] for i in ix for j in others)
        assert within < 0.01 * between and within > 0  # near-identical, not identical
    # the non-confusable steps are well apart
    free = [i for i, u in enumerate(w.step_uids) if u not in members]
    assert min(dist[i, j] for i in free for j in free if i != j) > 5.0
    assert 15 < np.linalg.norm(P - mean, axis=1).mean() + np.linalg.norm(mean) < 60
    # members sit at different places of their procedures
    for sc in SCENARIOS:
        anc = sc.ancestors()
        for a in sc.steps:
            for b in sc.steps:
                if a.key != b.key and a.cluster and a.cluster == b.cluster:
                    assert a.key in anc[b.key] or b.key in anc[a.key]


def test_benchmark_consistent(world):
    root, s = world
    lm = load_label_mapping(root)
    assert list(lm["label_id"]) == list(range(len(lm))) == list(range(s.benchmark_labels))
    label_of = dict(zip(lm["step_unique_id"], lm["label_id"]))
    takes = load_keystep_takes(root)
    counts: dict[int, int] = {}
    for t in takes:
        for sg in t.segments:
            counts[sg.step_unique_id] = counts.get(sg.step_unique_id, 0) + 1
    assert set(label_of) == {u for u, n in counts.items() if n >= SMALL.benchmark_min_instances}
    assert s.edge_cases["val_only_step"]["step_unique_id"] not in label_of
    by_uid = {t.take_uid: t for t in takes}
    for split in ("train", "val"):
        df = load_benchmark_segments(root, split)
        assert len(df) == s.benchmark_segments[split]
        assert df["step_unique_id"].isin(list(label_of)).all()
        assert (df["label_id"].astype(int) == df["step_unique_id"].astype(int).map(label_of)).all()
        expect = sum(sg.step_unique_id in label_of for t in takes if t.split == split for sg in t.segments)
        assert len(df) == expect
        for r in df.itertuples():
            t = by_uid[r.take_uid]
            assert t.split == split
            assert re.match(rf"^{split}/{t.take_name}/start[0-9.]+_end[0-9.]+_aria0[12]_214-1\.mp4$",
                            r.ego_segment_name)
            assert r.ego_segment_name == f"{split}/{t.take_name}/start{r.start_time!r}_end{r.end_time!r}_" \
                                         f"{r.ego_segment_name.rsplit('_', 2)[-2]}_214-1.mp4"
    test = load_benchmark_segments(root, "test")
    assert len(test) == s.benchmark_segments["test"] == s.segments_by_split["test"]
    assert test["label_id"].isna().all() and test["step_unique_id"].isna().all()
    splits = load_splits(root)
    assert all(splits[u] == "test" for u in test["take_uid"])


def test_small_world_plan():
    cfg = SynthConfig.small()
    w = build_world(0, cfg)
    assert 350 <= len(w.takes) <= 450
    nseg = [len(t.segments) for t in w.takes]
    assert 5 <= min(nseg) and max(nseg) <= 15
    steps = {sg.step.uid for t in w.takes for sg in t.segments}
    assert 20 <= len(steps) <= 45 and len(SCENARIOS) >= 3
    members = {u for v in confusable_clusters().values() for u in v}
    segs = [sg for t in w.takes for sg in t.segments]
    frac = np.mean([sg.step.uid in members for sg in segs])
    assert 0.25 <= frac <= 0.4
    d = np.array([sg.end_time - sg.start_time for sg in segs])
    assert d.min() < 1.0 and d.max() >= 30 and 2.0 < np.median(d) < 15
    assert 100 <= min(steps) and max(steps) < 10000  # step_unique_ids in the hundreds/thousands
    total_windows = sum(num_feature_windows(t.frames) for t in w.takes)
    assert total_windows * 1536 * 4 < 400e6  # the default stays small (about 350 MB of features)


def test_rendered_windows_follow_segments():
    w = build_world(1, SynthConfig.small(takes_per_scenario=5))
    from pipeline.egoexo.synthetic import render_take_features
    t = w.takes[0]
    x32 = render_take_features(w, t)
    assert x32.shape == (num_feature_windows(t.frames), 1536) and x32.dtype == np.float32
    x = x32.astype(np.float64)
    centers = np.arange(len(x)) * 16 / 30 + 16 / 30
    seg = max(t.segments, key=lambda sg: sg.end_time - sg.start_time)
    inside = (centers > seg.start_time + 1.1) & (centers < seg.end_time - 1.1)
    assert inside.any()
    proto = w.prototype(seg.step.uid)
    near = np.linalg.norm(x[inside] - proto, axis=1).mean()
    far = np.linalg.norm(x[inside] - w.background, axis=1).mean()
    assert near < far
    assert 15 < np.linalg.norm(x, axis=1).mean() < 60
    assert np.array_equal(render_take_features(w, t), render_take_features(w, t))


def test_regenerate_into_same_root_leaves_no_stale_files(tmp_path):
    cfg = SynthConfig.small(takes_per_scenario=5, duration_scale=0.3, benchmark_min_instances=2)
    generate_world(tmp_path, seed=0, config=cfg)
    s = generate_world(tmp_path, seed=1, config=cfg)
    files = list((tmp_path / "features/omnivore_video").glob("*.pt"))
    assert len(files) == s.num_feature_files
    uids = set(load_splits(tmp_path))
    assert all(p.name.split("_")[0] in uids for p in files)


def test_procedure_world_statistics():
    """The embedded default has the real benchmark's shape: >= 8 scenarios of 15-40 steps, takes of 5
    to >= 60 segments, repeats, confusable twins at many positions, heavy-tailed durations, every
    take valid for its task graph."""
    w = build_world(0)
    assert len(w.scenarios) >= 8 and all(15 <= len(sc.steps) <= 40 for sc in w.scenarios)
    orders = [[s.step.uid for s in t.segments if not s.degenerate] for t in w.takes]
    lengths = np.array([len(o) for o in orders])
    assert lengths.min() == 5 and lengths.max() >= 60 and 15 <= np.median(lengths) <= 35
    assert any(len(set(o)) < len(o) for o in orders)  # repeated steps
    graphs = TaskGraphs(w.scenarios)
    assert (graphs.first_invalid([t.scenario.name for t in w.takes], orders) < 0).all()
    members = {u: c for c, us in confusable_clusters(w.scenarios).items() for u in us}
    pos = [i for o in orders for i, u in enumerate(o) if u in members]
    assert 0.3 <= len(pos) / lengths.sum() <= 0.55 and np.std(pos) > 8  # twins at many positions
    d = np.array([s.end_time - s.start_time for t in w.takes for s in t.segments if not s.degenerate])
    assert np.percentile(d, 99) > 5 * np.median(d)  # heavy tail
    assert len(w.edge_cases["degenerate_segments"]) == 2
    assert {t.split for t in w.takes} == {"train", "val", "test"}


def test_validity_rule_cases():
    """Order, skip and repeat break the task graph; a repeatable step may recur; the vectorised rule
    agrees with the per-sequence one."""
    sc = build_world(0).scenarios[0]
    key = {s.key: s.uid for s in sc.steps}
    chain = [key["a0"], key["a1"]]
    assert is_valid_order(sc, chain)
    assert not is_valid_order(sc, chain[::-1])  # a1 needs a0 (essential) first
    assert not is_valid_order(sc, [key["a0"], key["a0"]])  # a0 is not repeatable
    rep = next(s for s in sc.steps if s.repeatable)
    anc = [sc.step(a).uid for a in sorted(sc.ancestors()[rep.key], key=lambda k: [s.key for s in sc.steps].index(k))]
    assert is_valid_order(sc, anc + [rep.uid, rep.uid])
    assert not is_valid_order(sc, [key[f"fin{0}"]])  # finishing needs both branches
    graphs = TaskGraphs((sc,))
    seqs = [chain, chain[::-1], [key["a0"], key["a0"]], [key["b0"], 99999]]
    assert graphs.first_invalid([sc.name] * 4, seqs).tolist() == [-1, 0, 1, 1]


def test_named_sizes():
    """The keystep-scale sizes scale the procedure world by takes (splits about as Ego-Exo4D keystep's);
    ``default`` stays the embedded default. Only the small sizes are planned here (in memory)."""
    from pipeline.egoexo.synthetic import SIZES

    assert SynthConfig.named("default") == SynthConfig() and SynthConfig.named("small") == SynthConfig.small()
    assert SIZES == ("default", "small", "eighth", "quarter", "half", "full")
    assert SynthConfig.named("full").takes_per_scenario * SynthConfig().n_scenarios == 1000
    counts = {}
    for name in ("eighth", "quarter"):
        w = build_world(0, SynthConfig.named(name))
        by_split = {sp: [t for t in w.takes if t.split == sp] for sp in ("train", "val", "test")}
        counts[name] = len(w.takes)
        annotated = sum(len(t.segments) for sp in ("train", "val") for t in by_split[sp])
        # an eighth / a quarter of ~1,000 takes and of the real ~20.7 k raw train + val segments
        scale = {"eighth": 8, "quarter": 4}[name]
        assert abs(len(w.takes) * scale - 1000) <= 50 and abs(annotated * scale - 20_700) <= 0.15 * 20_700
        assert len(by_split["val"]) / len(w.takes) == pytest.approx(0.18, abs=0.02)
        assert len(by_split["test"]) / len(w.takes) == pytest.approx(0.24, abs=0.02)
        assert max(len(t.segments) for t in w.takes) >= 90  # long takes, as the real ones (up to 123)
    assert counts == {"eighth": 128, "quarter": 248}
    with pytest.raises(ValueError, match="unknown synthetic world size 'huge'; choose one of default, small, eighth"):
        SynthConfig.named("huge")
