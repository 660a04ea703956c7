"""The whole main job at keystep scale: time and peak memory vs the number of segments (figures, no goals
asserted).

For each named size (``eighth``, ``quarter``, ``half``, ``full``: :meth:`SynthConfig.named`) the script
runs ``latmos run`` with the demo config and ``data.synth_size=SIZE`` (the job generates the world
itself) in a child process, torch threads as the config sets them, and records its wall time, CPU time
and peak RSS (``os.wait4``: the child and the processes it waited for), the per-stage times of the run's
``metrics.json``, the training epochs run and the machine's load average before and after. It then
writes ``docs/scale.md`` (the table, a fit of the cost per segment and per segment-epoch, and a log-log
slope) and ``docs/scale.png`` when matplotlib is installed.

Run: ``python benchmarks/bench_scale.py [--sizes eighth quarter half full] [--out runs/scale]``;
``docs/scale.json`` holds the results and the fit; ``--report-only`` rewrites ``docs/scale.md`` from it. A size whose run is predicted
(linearly in takes from the last one) to take more than ``--budget-min`` minutes is skipped, and so are
the larger ones; the table says so.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SIZES = ("eighth", "quarter", "half", "full")


def run_size(size: str, out: Path, nice: int) -> dict:
    """One ``latmos run`` of the demo config on a world of ``size``, in a child process."""
    run_dir = out / size
    cmd = [sys.executable, "-c", "from pipeline.cli import main; raise SystemExit(main())", "run", "--config", "demo",
           "--set", f"data.synth_size={size}", "--out", str(run_dir), "--no-progress", "--force"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "TRANSFORMERS_OFFLINE": "1",
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    with open(out / f"{size}.log", "w") as log:
        p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT,
                             preexec_fn=(lambda: os.nice(nice)) if nice else None)
        _, status, ru = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    rc = os.waitstatus_to_exitcode(status)
    res = {"size": size, "rc": rc, "wall_s": round(wall, 1), "cpu_s": round(ru.ru_utime + ru.ru_stime, 1),
           "peak_rss_mb": round(ru.ru_maxrss / 1024, 1), "load_before": [round(x, 2) for x in load0],
           "load_after": [round(x, 2) for x in os.getloadavg()]}
    metrics_path = run_dir / "metrics.json"
    if rc == 0 and metrics_path.is_file():
        m = json.loads(metrics_path.read_text())
        res["stages_s"] = m.get("timings_seconds", {})
        res["segments"] = m.get("data", {}).get("segments")
        res["takes"] = sum(m.get("data", {}).get("takes", {}).values())
        res["epochs"] = m.get("training", {}).get("epochs")
        res["train_sequences"] = m.get("training", {}).get("train_sequences")
        res["keystep_head_epochs"] = keystep_epochs(run_dir)
    return res


def keystep_epochs(run_dir: Path) -> int | None:
    """Epochs of the key-step heads on val, summed over the methods (they stop early)."""
    path = run_dir / "keystep" / "keystep_summary.json"
    if not path.is_file():
        return None
    methods = json.loads(path.read_text()).get("keystep", {}).get("val", {}).get("methods", {})
    return sum(int(m.get("epochs", 0)) for m in methods.values())


def _fit(rows: list[dict], key: str) -> dict:
    """Least-squares ``key = a + b * segments`` and the log-log slope (1 = linear growth)."""
    x = np.array([r["segments"] for r in rows], float)
    y = np.array([r[key] for r in rows], float)
    if len(x) < 2:
        return {}
    b, a = np.polyfit(x, y, 1)
    slope = float(np.polyfit(np.log(x), np.log(y), 1)[0])
    return {"intercept": float(a), "per_segment": float(b), "loglog_slope": slope}


def fits(results: list[dict]) -> dict:
    """The fits of wall time, CPU time and peak RSS against segments over the sizes that ran, with the
    growth exponent between the two largest sizes (log of the time ratio over log of the segment
    ratio): a fixed start-up cost makes the overall slope look sub-linear, the last step does not."""
    ok = [r for r in results if r.get("rc") == 0 and r.get("segments")]
    if len(ok) < 2:
        return {}
    out = {k: _fit(ok, k) for k in ("wall_s", "cpu_s", "peak_rss_mb")}
    a, b = ok[-2], ok[-1]
    for k in out:
        out[k]["last_step_exponent"] = float(np.log(b[k] / a[k]) / np.log(b["segments"] / a["segments"]))
    return out


def save(store: Path, results: list[dict], skipped: list[str]) -> None:
    store.write_text(json.dumps({"results": results, "skipped": skipped, "skip_reasons": _SKIP_REASONS,
                                 "fit": fits(results), "cores": os.cpu_count()}, indent=1) + "\n")


def write_report(results: list[dict], skipped: list[str], doc: Path, cores: int) -> None:
    ok = [r for r in results if r.get("rc") == 0 and r.get("segments")]
    lines = ["# The main job at keystep scale", "",
             "`python benchmarks/bench_scale.py` (this file is its output): `latmos run` with the demo config on",
             "the keystep-scale synthetic worlds (`latmos synth --size`, `SynthConfig.named`), one child",
             f"process each, on a {cores}-core CPU machine shared with other engineers' jobs (load average",
             "before / after each run in the table: absolute times are noisy, treat them as upper bounds).",
             "Wall and CPU time and peak RSS of the whole run (world generation, extraction, augmentation,",
             "training of LATMOS and the GRU baseline, key steps, evaluation); stage times from the run's",
             "`metrics.json`. Training stops early (patience), so the epochs run differ by size.", "",
             "| size | takes | segments | wall | CPU | peak RSS | epochs | synth | extract | augment | train | "
             "train_gru | keystep | evaluate | load 1-min before/after |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        if r.get("rc") != 0:
            lines.append(f"| {r['size']} | failed (exit {r['rc']}, see its log) |" + " |" * 13)
            continue
        st = r.get("stages_s", {})
        stage = " | ".join(f"{st.get(k, float('nan')):.0f} s" for k in
                           ("synth", "extract", "augment", "train", "train_gru", "keystep", "evaluate"))
        lines.append(f"| {r['size']} | {r['takes']} | {r['segments']} | {r['wall_s'] / 60:.1f} min | "
                     f"{r['cpu_s'] / 60:.1f} min | {r['peak_rss_mb'] / 1024:.2f} GiB | {r['epochs']} | {stage} | "
                     f"{r['load_before'][0]:.1f} / {r['load_after'][0]:.1f} |")
    for s in skipped:
        lines.append(f"| {s} | not run: {skipped_reason(s)} |" + " |" * 13)
    lines.append("")
    if len(ok) >= 2:
        f = fits(results)
        w, c, m = f["wall_s"], f["cpu_s"], f["peak_rss_mb"]
        a, b = ok[-2], ok[-1]
        grow = b["segments"] / a["segments"]
        stages = [k for k in b["stages_s"] if k != "total" and a["stages_s"].get(k)]
        per_stage = ", ".join(f"{k} {b['stages_s'][k] / a['stages_s'][k]:.2f}×" for k in stages)
        train_ms = ", ".join(f"{r['size']} {1000 * r['stages_s'].get('train', 0) / (r['segments'] * max(1, r['epochs'] or 1)):.2f} ms"
                             for r in ok)
        ks = [r for r in ok if r.get("keystep_head_epochs")]
        ks_ms = ", ".join(f"{r['size']} {1000 * r['stages_s'].get('keystep', 0) / (r['segments'] * r['keystep_head_epochs']):.2f} ms"
                          f" ({r['keystep_head_epochs']} epochs)" for r in ks)
        lines += ["## How the cost grows", "",
                  f"* Wall time ≈ {w['intercept']:.0f} s + {1000 * w['per_segment']:.1f} ms × segments; log-log "
                  f"slope {w['loglog_slope']:.2f} over all sizes (1 = linear), {w['last_step_exponent']:.2f} from "
                  f"{a['size']} to {b['size']}.",
                  f"* CPU time ≈ {c['intercept']:.0f} s + {1000 * c['per_segment']:.1f} ms × segments; log-log "
                  f"slope {c['loglog_slope']:.2f}, {c['last_step_exponent']:.2f} from {a['size']} to {b['size']}.",
                  f"* Peak RSS ≈ {m['intercept']:.0f} MiB + {1024 * m['per_segment']:.1f} KiB × segments; log-log "
                  f"slope {m['loglog_slope']:.2f}, {m['last_step_exponent']:.2f} from {a['size']} to {b['size']}.",
                  f"* Stages from {a['size']} to {b['size']} ({grow:.2f}× segments): {per_stage}.",
                  "* Training time per segment-epoch (train stage / (segments × epochs run)): " + train_ms + ".",
                  *(["* Key-step time per segment-epoch (keystep stage / (segments × the heads' epochs on val, "
                     "summed over methods)): " + ks_ms + "."] if ks else []),
                  "* Ratios between consecutive sizes (wall, segments): "
                  + ", ".join(f"{b['size']}/{a['size']} {b['wall_s'] / a['wall_s']:.2f}× for "
                              f"{b['segments'] / a['segments']:.2f}× segments" for a, b in zip(ok, ok[1:])) + ".",
                  ""]
        if _plot(ok, doc.with_suffix(".png")):
            lines += [f"![wall time and peak RSS vs segments]({doc.with_suffix('.png').name})", ""]
    doc.write_text("\n".join(lines))


_SKIP_REASONS: dict[str, str] = {}


def skipped_reason(size: str) -> str:
    return _SKIP_REASONS.get(size, "skipped")


def _plot(rows: list[dict], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    x = [r["segments"] for r in rows]
    fig, ax = plt.subplots(1, 2, figsize=(8, 3.2))
    ax[0].plot(x, [r["wall_s"] / 60 for r in rows], "o-", label="wall")
    ax[0].plot(x, [r["cpu_s"] / 60 for r in rows], "s--", label="CPU")
    ax[0].set(xlabel="segments", ylabel="minutes", title="latmos run (demo config)")
    ax[0].legend()
    ax[1].plot(x, [r["peak_rss_mb"] / 1024 for r in rows], "o-")
    ax[1].set(xlabel="segments", ylabel="GiB", title="peak RSS")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return True


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sizes", nargs="+", default=list(SIZES), choices=SIZES)
    ap.add_argument("--out", type=Path, default=ROOT / "runs" / "scale")
    ap.add_argument("--doc", type=Path, default=ROOT / "docs" / "scale.md")
    ap.add_argument("--nice", type=int, default=10, help="niceness of the runs (the machine is shared)")
    ap.add_argument("--budget-min", type=float, default=40.0,
                    help="skip a size predicted (linearly in takes from the last one) to run longer than this")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--results", type=Path, help="with --report-only: the results JSON (default: beside --doc)")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    store = a.doc.with_suffix(".json")  # the results beside the table (bench_pipeline.py quotes its fit)
    if a.report_only:
        saved = json.loads((a.results or store).read_text())
        _SKIP_REASONS.update(saved.get("skip_reasons", {}))
        for r in saved["results"]:  # fields of the run directories, where they are still there
            if "keystep_head_epochs" not in r and (a.out / r["size"]).is_dir():
                r["keystep_head_epochs"] = keystep_epochs(a.out / r["size"])
        save(store, saved["results"], saved["skipped"])
        write_report(saved["results"], saved["skipped"], a.doc, os.cpu_count() or 1)
        return
    results: list[dict] = []
    skipped: list[str] = []
    for size in a.sizes:
        if results and results[-1].get("segments") and not skipped:
            from pipeline.egoexo.synthetic import SynthConfig

            last = results[-1]
            grow = SynthConfig.named(size).takes_per_scenario / SynthConfig.named(last["size"]).takes_per_scenario
            predicted = grow * last["wall_s"] / 60
            if predicted > a.budget_min:
                _SKIP_REASONS[size] = f"predicted to take {predicted:.0f} min (budget {a.budget_min:.0f} min a size)"
        if size in _SKIP_REASONS or skipped:
            skipped.append(size)
            _SKIP_REASONS.setdefault(size, "a smaller size was already skipped")
            print(f"{size}: skipped ({_SKIP_REASONS[size]})", flush=True)
            continue
        r = run_size(size, a.out, a.nice)
        results.append(r)
        print(json.dumps(r), flush=True)
        save(store, results, skipped)
        write_report(results, skipped, a.doc, os.cpu_count() or 1)
    save(store, results, skipped)
    write_report(results, skipped, a.doc, os.cpu_count() or 1)


if __name__ == "__main__":
    main()
