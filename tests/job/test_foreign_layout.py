"""`latmos run --root` on a hand-written directory in the real Ego-Exo4D layout that this project's
generator did not write: no takes.json, no splits.json, no benchmark files, taxonomy as in the
public sample, `annotation_meta`, unsorted segments, a [N, 1, 1536] tensor, an exo file."""

from __future__ import annotations

import json

import numpy as np
import torch

from pipeline.cli import main

STEPS = {843: "Unbox package", 824: "Read the instructions", 831: "Swab nose", 855: "Read the result"}


def _write_root(root):
    rng = np.random.default_rng(0)
    proto = {u: rng.standard_normal(1536).astype(np.float32) * 3 for u in STEPS}
    feats = root / "features" / "omnivore_video"
    feats.mkdir(parents=True)
    (root / "annotations").mkdir()
    order = [843, 824, 831, 855]
    for split, n in (("train", 8), ("val", 4)):
        ann = {}
        for i in range(n):
            uid = f"00000000-0000-4000-8000-{split == 'val':06d}{i:06d}"
            t, segs = 0.5, []
            for u in order:
                d = float(rng.uniform(3, 8))
                segs.append({"start_time": round(t, 5), "end_time": round(t + d, 5), "step_id": u % 100,
                             "step_name": STEPS[u], "step_description": f"{STEPS[u]} carefully",
                             "is_essential": True, "step_unique_id": u})
                t += d
            frames = int(t * 30) + 30
            n_win = (frames - 32) // 16 + 2
            centers = (np.arange(n_win) * 16 + 16) / 30
            w = rng.standard_normal((n_win, 1536)).astype(np.float32)
            for s in segs:
                m = (centers >= s["start_time"]) & (centers < s["end_time"])
                w[m] += proto[s["step_unique_id"]]
            tensor = torch.from_numpy(w)
            torch.save(tensor[:, None, :] if i == 0 else tensor, feats / f"{uid}_aria01_rgb.pt")
            if i == 1:
                torch.save(tensor, feats / f"{uid}_cam01_0.pt")
            ann[uid] = {"take_uid": uid, "take_name": f"uni_covid_{i:02d}_{split}", "scenario":
                        "Covid-19 Rapid Antigen Test", "annotation_meta": {"annotator_id": 1},
                        "segments": segs[::-1] if i == 2 else segs}
        tax = {"Covid-19 Rapid Antigen Test": {"0": {"id": 0, "is_leafnode": False, "name": "Covid", "parent_id": None,
                                                     "parent_name": None}, **{
            str(u % 100): {"id": u % 100, "is_leafnode": True, "name": STEPS[u], "parent_id": 0,
                           "parent_name": "Covid", "unique_id": u} for u in STEPS}}}
        (root / "annotations" / f"keystep_{split}.json").write_text(json.dumps(
            {"annotations": ann, "taxonomy": tax, "vocabulary": {str(u): v for u, v in STEPS.items()}}))


def test_run_on_foreign_layout(tmp_path, tiny_config_yaml, capsys):
    root = tmp_path / "egoexo"
    _write_root(root)
    out = tmp_path / "run"
    assert main(["run", "--root", str(root), "--config", str(tiny_config_yaml), "--out", str(out), "--no-progress"]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["data"]["takes"] == {"train": 8, "val": 4}
    assert m["keystep"]["val"]["num_classes"] == 4
    assert m["keystep_benchmark_info"]["available"] is False
    assert 0 <= m["acceptance"]["val"]["step_accuracy"] <= 1
