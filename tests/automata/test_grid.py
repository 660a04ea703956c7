"""The grid: cell ids, the benchmark run and its cache, re-extraction, tables."""

from __future__ import annotations

import json

import pytest

from pipeline.core.errors import LatmosConfigError


def test_long_cell_ids_stay_distinct():
    """A cell id too long for a file name is cut with a digest: the fields at its end still count."""
    from pipeline.automata.benchmark import MAX_CELL_ID, cell_id, short_id

    kw = dict(backbone="gru", protocol="positive", seed=0, task="t" * 200)
    a, b = (short_id(cell_id("cell", variant=v, **kw)) for v in ("noisy-0.1", "noisy-0.2"))  # at the end
    assert a != b and len(a) == len(b) == MAX_CELL_ID and a.startswith("cell_backbone=gru")
    short = cell_id("cell", seed=0, task="ltl0")
    assert short_id(short) == short


@pytest.mark.slow
def test_benchmark_writes_tables(tmp_path):
    from pipeline.automata.benchmark import run_benchmark

    spec = {"tasks": ["ltl1"], "backbones": ["attention"], "hidden_factors": [1], "rank_factors": [1],
            "table2_variants": ["noisy-0.1", "novel"], "table2_hidden_factor": 1, "table2_rank_factor": 1,
            "table2_extract": {"novel": ["attention"]}, "table2_distil": {"novel": ["attention"]},
            "positive_tasks": ["ltl1"], "positive_backbones": ["gru"], "positive_hidden_factor": 1,
            "positive_objectives": ["accept", "next"],
            "extract": True, "data": {"n_train": 40, "n_test": 30, "max_len": 5}, "train": {"epochs": 1}}
    res = run_benchmark(spec, 1, tmp_path, progress=False)
    for f in ("results.json", "table1.md", "table2.md", "table_positive.md", "table_extraction.md",
              "accuracy_vs_hidden.png"):
        assert (tmp_path / f).is_file(), f
    assert "LATMOS (attention)" in res["tables"]["table1"]
    # novel attention cells extract too, with and without Boolean guards for never-seen pairs
    assert "LATMOS (attention) → extracted DFA, Boolean guards" in res["tables"]["table2"]
    assert "paper, novel" in res["tables"]["table_extraction"]
    assert "thresholded obs" in res["tables"]["table2"]  # noisy: the baselines with the bit denoiser too
    ex_cells = [c for c in res["cells"] if "extraction" in c]
    assert {c["variant"] for c in ex_cells if c["protocol"] == "paper"} == {"base", "novel"}
    for c in ex_cells:  # the positive protocol keeps "never taken = dead", so no guards there
        assert ("guards" in c["extraction"]) == (c["protocol"] == "paper")
        if c["protocol"] == "paper":
            assert 0.0 <= c["extraction"]["guards"]["agreement"] <= 1.0
        # the novel cell also trains its network on the guarded DFA (guard distillation), a row of its own
        assert ("distilled" in c) == (c["variant"] == "novel")
    novel_cell = next(c for c in ex_cells if c["variant"] == "novel")
    dist = novel_cell["distilled"]
    # (this tiny cell's guarded DFA may take every reachable pair in training: then nothing is taught)
    assert 0.0 <= dist["accuracy"] <= 1.0 and (dist["n_walks"] > 0) == (dist["epochs"] > 0)
    assert "LATMOS (attention), guard-distilled" in res["tables"]["table2"]
    novel_id = next(f.stem for f in (tmp_path / "cells").glob("cell_*distil=True*.json"))
    assert (tmp_path / "models" / novel_id / "model_distilled").is_dir()
    assert json.loads((tmp_path / "results.json").read_text())["cells"]
    n_cells = len(list((tmp_path / "cells").iterdir()))
    run_benchmark(spec, 1, tmp_path, progress=False)  # cached: nothing recomputed
    assert len(list((tmp_path / "cells").iterdir())) == n_cells
    from pipeline.automata.benchmark import reextract

    before = [c["extraction"] for c in res["cells"] if "extraction" in c]
    distilled_dir = tmp_path / "models" / novel_id / "model_distilled"
    stamp_distilled = max(f.stat().st_mtime_ns for f in distilled_dir.iterdir())
    assert reextract(tmp_path) == len(before) >= 1  # same models, same data -> same extraction
    assert max(f.stat().st_mtime_ns for f in distilled_dir.iterdir()) > stamp_distilled  # distilled again
    again = run_benchmark(spec, 1, tmp_path, progress=False, cached_only=True)
    assert [c["extraction"]["agreement"] for c in again["cells"] if "extraction" in c] == \
        [e["agreement"] for e in before]
    # ... and the same distillation, redone from the saved model on that extraction
    assert [c["distilled"]["accuracy"] for c in again["cells"] if "distilled" in c] == [novel_cell["distilled"]["accuracy"]]
    assert again["missing_cells"] == 0
    # both positive learners are cells of their own (the 'next' one under its own decision rule), with rows
    from pipeline.automata.benchmark import NEXT_DECISION, NEXT_PRIOR_STRENGTH, NEXT_RATIO

    nxt = [c for c in res["cells"] if c.get("objective") == "next" and c["model"].startswith("latmos")]
    assert len(nxt) == 1 and nxt[0]["decision"] == NEXT_DECISION and "extraction" in nxt[0]
    # it calls a prefix of a training walk live (the rule itself: test_next_decision_p), and says so
    assert "a prefix of an accepted training walk is live" in nxt[0]["decision"]
    assert 0 < nxt[0]["test_walk_prefix_share"] < 1
    assert "prefixes of training walks live" in res["tables"]["table_positive"]
    # the cell's spec carries its decision: threshold (ratio / |valuations|), prior, support settings
    ns = nxt[0]["spec"]
    assert ns["threshold"] == NEXT_RATIO / 4 and ns["prior_strength"] == NEXT_PRIOR_STRENGTH
    assert ns["decision"] == NEXT_DECISION and ns["train"]["support_weight"] == 10.0 and ns["train"]["support_in_val"]
    run_benchmark(spec, 1, tmp_path, progress=False, cached_only=True, only=["objective=next,protocol=positive"])
    assert "next-valuation head on the positives alone" in res["tables"]["table_positive"]
    assert "support term weight 10 (confidence ^ 4)" in res["tables"]["table_positive"]
    next_file = next((tmp_path / "cells").glob("cell_*objective=next*.json"))
    assert f"spec={nxt[0]['spec_digest'][:16]}" in next_file.name
    assert "P updated with the training walks" in res["tables"]["table_positive"]
    assert "the same model's P alone" in res["tables"]["table_positive"]
    # its longer walks (NEXT_TRAIN_LEN_FACTOR x max_len), and the RPNI reference on the same data
    from pipeline.automata.benchmark import NEXT_TRAIN_LEN_FACTOR

    assert nxt[0]["train_max_len"] == NEXT_TRAIN_LEN_FACTOR * 5 == ns["data"]["train_max_len"]
    ref = [c for c in res["cells"] if c["model"] == "rpni" and c.get("objective") == "next"]
    assert len(ref) == 1 and ref[0]["train_max_len"] == nxt[0]["train_max_len"] and ref[0]["n_test"] == nxt[0]["n_test"]
    assert "RPNI, true liveness labels, on the `next` cells' data" in res["tables"]["table_positive"]
    rpni_rows = [line for line in res["tables"]["table_positive"].splitlines() if line.startswith("| RPNI, true")]
    assert len(rpni_rows) == 2 and not any("±" in line for line in rpni_rows)  # 1 seed: one cell each, not the two mixed
    ref_accept = [c for c in res["cells"] if c["model"] == "rpni" and c["protocol"] == "positive" and "objective" not in c]
    assert [c["train_max_len"] for c in ref_accept] == [15] and ref[0]["train_max_len"] == 30
    # a cell without a spec (made before cell specs) is left alone by reextract, said so
    pos_ex = next((tmp_path / "cells").glob("cell_*extract=True*objective=accept_protocol=positive*.json"))
    no_spec = {k: v for k, v in json.loads(pos_ex.read_text()).items() if k != "spec"}
    pos_ex.write_text(json.dumps(no_spec))
    with pytest.warns(UserWarning, match="1 cell.*no cell spec"):
        assert reextract(tmp_path) == len(before) - 1
    assert json.loads(pos_ex.read_text()) == no_spec
    # --only runs a subset (forced: recomputed) and still tables the whole preset from the cache
    pos_cell = pos_ex
    # the spec holds the data a cell runs with (the positive protocol's longer training walks) and its threshold
    from pipeline.automata.benchmark import POSITIVE_THRESHOLD

    pos_spec = next(c for c in res["cells"] if c["model"] == "latmos-gru" and c["protocol"] == "positive")["spec"]
    assert pos_spec["data"]["train_max_len"] == 15 and pos_spec["threshold"] == POSITIVE_THRESHOLD
    stamp = pos_cell.stat().st_mtime_ns
    other = {f: f.stat().st_mtime_ns for f in (tmp_path / "cells").iterdir() if "protocol=positive" not in f.name}
    sub = run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=positive", force=True)
    assert pos_cell.stat().st_mtime_ns != stamp
    assert {f: f.stat().st_mtime_ns for f in other} == other  # nothing else recomputed
    assert len(sub["cells"]) == len(again["cells"]) and sub["missing_cells"] == 0
    assert sub["tables"]["table1"] == again["tables"]["table1"]
    (tmp_path / "cells" / pos_cell.name).unlink()
    part = run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=paper")
    assert part["missing_cells"] == 1 and not pos_cell.exists()  # the unselected, uncached cell: missing
    with pytest.raises(LatmosConfigError, match="--only protocol=postive: no cell of the custom preset matches"):
        run_benchmark(spec, 1, tmp_path, progress=False, only="protocol=postive")
    # Table II footnotes only where their rows are: thresholded baselines (noisy), extracted DFAs (novel)
    from pipeline.automata.benchmark import write_tables

    noisy = write_tables(res["cells"], {**spec, "table2_variants": ["noisy-0.1"]}, tmp_path / "t_noisy")["table2"]
    novel = write_tables(res["cells"], {**spec, "table2_variants": ["novel"]}, tmp_path / "t_novel")["table2"]
    assert "Thresholded rows" in noisy and "Extracted rows" not in noisy
    assert "Extracted rows" in novel and "Thresholded rows" not in novel
    assert "Guard-distilled rows" in novel and "Guard-distilled rows" not in noisy


TINY_GRID = {"tasks": ["ltl1"], "backbones": ["gru"], "hidden_factors": [1], "rank_factors": [1],
             "table2_variants": [], "table2_hidden_factor": 1, "table2_rank_factor": 1, "positive_tasks": [],
             "positive_backbones": [], "positive_hidden_factor": 1, "extract": False,
             "data": {"n_train": 30, "n_test": 20, "max_len": 4}, "train": {"epochs": 1}}


def test_cached_cell_is_reused_only_under_its_own_spec(tmp_path):
    """A changed training override is a new cell; a cached file whose stored spec differs from the
    cell's is recomputed; a file of the old id scheme (no spec) is never matched."""
    from pipeline.automata.benchmark import run_benchmark

    cells = tmp_path / "cells"
    first = run_benchmark(TINY_GRID, 1, tmp_path, progress=False)
    files = {f.name: f.stat().st_mtime_ns for f in cells.iterdir()}
    assert len(files) == 2 and all("_spec=" in f for f in files)
    assert run_benchmark(TINY_GRID, 1, tmp_path, progress=False)["cells"] == first["cells"]  # reused
    assert {f.name: f.stat().st_mtime_ns for f in cells.iterdir()} == files
    # --epochs 2 (a training override): the LATMOS cell is new, the baselines are reused
    two = run_benchmark(TINY_GRID, 1, tmp_path, progress=False, train={"epochs": 2})
    new = {f.name for f in cells.iterdir()} - set(files)
    assert len(new) == 1 and next(iter(new)).startswith("cell_")
    lat = next(c for c in two["cells"] if c["model"] == "latmos-gru")
    assert lat["spec"]["train"]["epochs"] == 2 and lat["spec_digest"] != first["cells"][-1]["spec_digest"]
    # a stored spec that differs from the cell's (same file name): recomputed, never silently reused
    cell_file = next(cells / f for f in files if f.startswith("cell_"))
    stale = json.loads(cell_file.read_text())
    stale["spec"] = {**stale["spec"], "dropout": 0.3}
    stale["accuracy"] = -1.0
    cell_file.write_text(json.dumps(stale))
    again = run_benchmark(TINY_GRID, 1, tmp_path, progress=False)
    lat = next(c for c in again["cells"] if c["model"] == "latmos-gru")
    assert lat["accuracy"] >= 0.0 and lat["spec"]["dropout"] == 0.0
    # ... and with nothing to compute it is missing, not read
    cell_file.write_text(json.dumps(stale))
    assert run_benchmark(TINY_GRID, 1, tmp_path, progress=False, cached_only=True)["missing_cells"] == 1
    # a cell of the old id scheme (no spec in the name or the file) is never a cache hit
    old = {k: v for k, v in stale.items() if k not in ("spec", "spec_digest")}
    cell_file.unlink()
    (cells / "cell_backbone=gru_extract=False_hidden_factor=1_protocol=paper_seed=0_task=ltl1_variant=base.json"
     ).write_text(json.dumps(old))
    assert run_benchmark(TINY_GRID, 1, tmp_path, progress=False, cached_only=True)["missing_cells"] == 1


def test_every_setting_reaches_some_cell_spec():
    """Each tuned setting, data size and training override changes the spec (so the id) of the cells
    that use it, and of no cell that does not."""
    import dataclasses

    from pipeline.automata.grid import plan, resolve_job
    from pipeline.automata.settings import Settings, TrainOverrides, load_preset

    grid = load_preset("paper").grid()
    jobs = [j for j in plan(grid, [0]) if j[1]["task"] in ("ltl0", "random-10-2-s0")]
    base = Settings()

    def digests(settings=base, data=None, train=None):
        return [resolve_job(k, kw, data or grid["data"], train or {}, settings).digest() for k, kw in jobs]

    ref = digests()
    assert len(set(ref)) == len(ref)  # every job its own spec
    changed = {"positive_train": TrainOverrides(epochs=21), "next_train": TrainOverrides(epochs=201)}
    for f in dataclasses.fields(Settings):
        value = getattr(base, f.name)
        new = changed[f.name] if f.name in changed else (value * 1.5 + 0.01 if isinstance(value, float) else value + 1)
        got = digests(dataclasses.replace(base, **{f.name: new}))
        assert got != ref, f"settings.{f.name} reaches no cell spec"
        if f.name in ("positive_threshold", "next_ratio", "extract_probes"):  # positive protocol only
            assert all(g == r for g, r, (_, kw) in zip(got, ref, jobs) if kw["protocol"] == "paper"), f.name
    assert digests(data={**grid["data"], "n_train": 999}) != ref
    lat = [i for i, (k, _) in enumerate(jobs) if k == "cell"]
    got = digests(train={"epochs": 5})
    assert all(got[i] != ref[i] for i in lat) and all(got[i] == ref[i] for i in range(len(jobs)) if i not in lat)


@pytest.mark.slow
def test_cells_computed_side_by_side_equal_a_serial_run(tmp_path):
    """``jobs=2``: the same cells, bit for bit (one torch thread per cell either way); cached afterwards."""
    from pipeline.automata.benchmark import run_benchmark

    spec = {"tasks": ["tomita-4", "random-4-2-s0"], "backbones": ["gru"], "hidden_factors": [1], "rank_factors": [1],
            "table2_variants": ["novel-edge"], "table2_hidden_factor": 1, "table2_rank_factor": 1,
            "positive_tasks": [], "positive_backbones": ["gru"], "positive_hidden_factor": 1,
            "extract": False, "data": {"n_train": 40, "n_test": 30, "max_len": 5}, "train": {"epochs": 2}}
    serial = run_benchmark(spec, [0, 1], tmp_path / "serial", progress=False)
    side = run_benchmark(spec, [0, 1], tmp_path / "side", progress=False, jobs=2)

    def key(c):
        return (c["task"], c["variant"], c["model"], c["seed"], c.get("symbolize"), c.get("rank_factor"))

    drop = ("train_seconds", "seconds")
    a = {key(c): {k: v for k, v in c.items() if k not in drop} for c in serial["cells"]}
    b = {key(c): {k: v for k, v in c.items() if k not in drop} for c in side["cells"]}
    assert len(a) == len(serial["cells"]) > 8 and a.keys() == b.keys()  # every row has its own key
    for k in a:
        assert a[k]["accuracy"] == b[k]["accuracy"] and a[k].get("final_loss") == b[k].get("final_loss"), k
    n_files = len(list((tmp_path / "serial" / "cells").iterdir()))
    assert side["missing_cells"] == 0 and len(list((tmp_path / "side" / "cells").iterdir())) == n_files
    with pytest.raises(LatmosConfigError, match="jobs"):
        run_benchmark(spec, [0], tmp_path / "bad", progress=False, jobs=0)
