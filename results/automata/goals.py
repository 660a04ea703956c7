"""Check the automata benchmark's goals against a results.json written by
``latmos automata run --config paper``; prints a Markdown section.

    python results/automata/goals.py runs/automata/results.json
"""

from __future__ import annotations

import sys
from collections import defaultdict

import numpy as np

from pipeline.core.io import read_json


def _mean(vals):
    return float(np.mean(vals)) if vals else float("nan")


def _per_task(cells, value) -> str:
    """``task mean`` for each task of ``cells``, of ``value(cell)``."""
    by = defaultdict(list)
    for c in cells:
        by[c["task"]].append(value(c))
    return ", ".join(f"{t} {_mean(v):.3f}" for t, v in sorted(by.items()))


def main(path: str) -> int:
    res = read_json(path)
    cells = res["cells"]
    lat = [c for c in cells if str(c.get("model", "")).startswith("latmos")]
    out = ["## Goals (tuned on the benchmark's own tasks; see pre_protocol.md)", ""]

    def sel(**kw):
        return [c for c in lat if all(c.get(k) == v for k, v in kw.items())]

    base = sel(model="latmos-attention", variant="base", protocol="paper", hidden_factor=12)
    per_task = defaultdict(list)
    for c in base:
        per_task[c["task"]].append(c["accuracy"])
    secs = [c["train_seconds"] for c in base]
    all_secs = [c["train_seconds"] for c in lat if c["protocol"] == "paper"]  # the positive protocol's cap is 600 s
    acc = _mean([c["accuracy"] for c in base])
    out.append(f"- Base, LATMOS attention (hidden factor 12) ≥ 0.99 in ≤ 60 s: mean {acc:.3f} "
               f"({', '.join(f'{t} {_mean(v):.3f} (n={len(v)})' for t, v in sorted(per_task.items()))}); "
               f"train seconds (wall) of these cells: max {max(secs):.1f}, median {np.median(secs):.1f} "
               f"(all {len(all_secs)} paper-protocol LATMOS cells: max {max(all_secs):.1f}; the 55 s cap is checked at epoch ends) — "
               f"**{'met' if acc >= 0.99 and max(secs) <= 60 else 'missed'}**")
    for variant, goal in (("noisy-0.1", 0.95), ("noisy-0.2", 0.90), ("novel", 0.95)):
        cs = sel(model="latmos-attention", variant=variant, protocol="paper", hidden_factor=12)
        a = _mean([c["accuracy"] for c in cs])
        extra = ""
        with_guards = [c for c in cs if "guards" in c.get("extraction", {})]
        if with_guards:  # the same cells for both
            guarded = [c["extraction"]["guards"]["agreement"] for c in with_guards]
            plain = [c["extraction"]["agreement"] for c in with_guards]
            extra = (f"; its extracted DFA {_mean(plain):.3f}, with Boolean guards {_mean(guarded):.3f} "
                     f"(n={len(guarded)})")
        verdict = "met" if a >= goal else "missed"
        distilled = [c for c in cs if "distilled" in c]
        if distilled:  # the same network after guard distillation: its own decisions, a second training stage
            d = _mean([c["distilled"]["accuracy"] for c in distilled])
            extra += (f"; guard-distilled network {d:.3f} ({_per_task(distilled, lambda c: c['distilled']['accuracy'])}, "
                      f"n={len(distilled)})")
            if a < goal:
                verdict = (f"missed by the network trained on the data alone, {'met' if d >= goal else 'missed'} "
                           "by the guard-distilled network")
        out.append(f"- Table II {variant}, LATMOS attention ≥ {goal}: mean {a:.3f} "
                   f"({_per_task(cs, lambda c: c['accuracy'])}){extra} — "
                   f"**{verdict}**")
    # RPNI on the same data as each learner: the ``next`` cells have their own walks and test draw
    rp = defaultdict(list)
    for c in cells:
        if c.get("model") == "rpni" and c.get("protocol") == "positive" and c.get("symbolize") == "exact":
            rp[(c.get("objective", "accept"), c["task"])].append(c["accuracy"])
    pos = [c for c in lat if c["protocol"] == "positive"]
    verdicts, any_ok = [], False
    for model in sorted({c["model"] for c in pos}):  # one learner must hold on every task, not the best per task
        obj = "next" if model.endswith("-next") else "accept"
        lines, ok = [], True
        for task in sorted({c["task"] for c in pos}):
            a = _mean([c["accuracy"] for c in pos if c["model"] == model and c["task"] == task])
            r = _mean(rp.get((obj, task), []))  # nan (not within) if that reference is missing
            ok &= a >= r - 0.02
            lines.append(f"{task} {a:.3f} vs {r:.3f}")
        any_ok |= ok
        verdicts.append(f"{model} ({'within' if ok else 'not within'} on every task): {'; '.join(lines)}")
    out.append("- Positive-only LATMOS within 0.02 of RPNI (true liveness labels, on the learner's own data): "
               + " | ".join(verdicts) + f" — **{'met' if any_ok and verdicts else 'missed'}**")
    same = defaultdict(list)  # context, not a goal: RPNI given exactly LATMOS's training set and labels
    for c in cells:
        if c.get("model") == "rpni-synthesized" and c.get("protocol") == "positive" and c.get("symbolize") == "exact":
            same[c["task"]].append(c["accuracy"])
    if same:
        out.append("  (Like for like, RPNI on LATMOS's own training set with the synthesized labels: "
                   + "; ".join(f"{t} {_mean(v):.3f}" for t, v in sorted(same.items())) + ".)")
    ex = [c for c in lat if "extraction" in c and c["protocol"] == "paper" and c["variant"] == "base"]
    ag = [c["extraction"]["agreement"] for c in ex]
    parts = []
    for c in ex:
        e = c["extraction"]
        parts.append(f"{c['task']} {c['model']} s{c['seed']}: {e['agreement']:.3f} "
                     f"({e['n_states']} vs {e['n_states_true']} states)")
    # measured like the other goals (mean over tasks and seeds, here per backbone) and per cell
    by_model = defaultdict(list)
    for c in ex:
        by_model[c["model"]].append(c["extraction"]["agreement"])
    means = {m: _mean(v) for m, v in sorted(by_model.items())}
    n_low = sum(a < 0.99 for a in ag)
    if ag and n_low == 0:
        verdict = "met"
    elif ag and min(means.values()) >= 0.99:
        verdict = f"met on the mean of every backbone, missed by {n_low} of {len(ag)} single cells"
    else:
        verdict = "missed"
    out.append(f"- Extracted automata ≥ 0.99 agreement on base tasks: mean over tasks and seeds "
               f"{', '.join(f'{m} {a:.3f}' for m, a in means.items())}; per cell {len(ag) - n_low} of {len(ag)} "
               f"≥ 0.99 (lowest {min(ag) if ag else float('nan'):.3f}): {', '.join(parts)} — **{verdict}**")
    print("\n".join(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1] if len(sys.argv) > 1 else "runs/automata/results.json"))
