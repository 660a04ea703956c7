"""The automata benchmark: one cell (:func:`run_cell`, :func:`run_baselines`) or whole presets (:func:`run_benchmark`).

A *cell* is (task, variant, protocol, model, factor, seed). :func:`run_benchmark` runs a preset's
grid, caches every finished cell as ``DIR/cells/<id>.json`` (a rerun with the same ``DIR`` skips
them), and writes ``results.json``, ``table1.md`` (base), ``table2.md`` (noisy / novel),
``table_positive.md`` (positive-only vs RPNI), ``table_extraction.md`` and ``accuracy_vs_hidden.png``.
"""

from __future__ import annotations

import fnmatch
import json
import platform
import time
import warnings
from collections import defaultdict
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.automata.baselines import run_alergia, run_rpni, run_spectral, symbolize
from pipeline.automata.data import (
    BenchmarkData,
    Split,
    make_dataset,
    not_in,
    observations,
    random_sequences,
    sequence_keys,
    walks_off_seen,
)
from pipeline.automata.dfa import DFA, load_dfa, load_task
from pipeline.automata.extract import agreement, extract_best, generalise_guards, label_dfa
from pipeline.automata.train import (
    OBJECTIVES,
    TrainConfig,
    build_model,
    model_config,
    next_posterior,
    predict_proba,
    prefix_closed,
    sequence_metrics,
    train_model,
    walk_prefixes,
)
from pipeline.core.errors import LatmosConfigError
from pipeline.core.io import atomic_write_json, atomic_write_text, read_json

__all__ = ["run_cell", "extraction_probes", "run_baselines", "reference_sequences", "run_benchmark", "reextract", "PRESETS", "resolve_task",
           "DEFAULTS", "cell_data_kw"]

#: data and training defaults of a cell (the paper preset uses these)
DEFAULTS: dict[str, Any] = {"n_train": 1000, "n_test": 1000, "max_len": 12}
#: positive protocol: training settings (tuned on random-8-2 DFAs, seeds 100+, never on the benchmark
#: tasks): at most 20 epochs of cosine schedule (longer training memorises the training prefix tree
#: and rejects live prefixes it has not seen; the plateau rule and the wall-clock cap still apply)
#: and weight decay 0.1
POSITIVE_TRAIN: dict[str, Any] = {"epochs": 20, "weight_decay": 0.1, "max_seconds": 600.0}
#: positive protocol: the accepted training walks are up to this many times ``max_len`` long (the
#: test sequences stay at most ``max_len``; the issue allows walks longer than the paper's |S|):
#: every prefix of an accepted walk is a live example, and longer walks show the model its states
#: on longer paths. Tuned on random-10-2-s100 / s101, seed 0, 20 epochs, never on the benchmark
#: tasks: factor 1 (max_len 12) 0.789 / 0.932, factor 2 0.812 / 0.969, factor 3 0.923 / 0.964.
#: About three times the training steps of factor 1, hence the larger wall-clock cap above.
POSITIVE_TRAIN_LEN_FACTOR = 3
#: positive protocol, learner ``next``: its accepted training walks are up to this many times
#: ``max_len`` long (still 1000 walks; the ``accept`` learner keeps POSITIVE_TRAIN_LEN_FACTOR, where
#: a cell already trains for 221-603 s). Every step of a walk is a next-valuation target, so longer
#: walks are more data on the same states, and the GRU memorises them less. Tuned on
#: random-10-2-s100 / s101 (never on the benchmark tasks) with the preset's other ``next``
#: settings, sequence accuracy at NEXT_RATIO: factor 3 (36 steps) 0.905 / 0.962 (s100 seeds 0 / 1,
#: the library's cells) and 0.995 (s101 seed 0), factor 6 (72 steps) 0.996 / 0.997 and 0.998
#: (dropout and ratio as tuned at factor 3, not retuned). The test sets differ between factors
#: (the test draw follows the training draw in the seeded stream), so the preset also runs the RPNI
#: reference on these cells' own data.
NEXT_TRAIN_LEN_FACTOR = 6
#: positive protocol: a prefix is live iff the running minimum of P(accept) over its prefixes exceeds
#: this. Retuned for the 36-step training walks on random-10-2-s100 / s101, seeds 0-1 (never on the
#: benchmark tasks), where the errors at 0.2 were mostly live prefixes rejected: mean sequence
#: accuracy 0.942 at 0.2, 0.955 at 0.05, 0.960 at 0.02 and 0.01, 0.963 at 0.005, 0.952 at 0.002
#: (dead prefixes accepted); 0.02 keeps a margin from that edge. (0.2 was chosen on random-8-2 DFAs
#: with 12-step walks.)
POSITIVE_THRESHOLD = 0.02
#: positive protocol, learner ``next`` (since 2026-12-17, third session): a test step whose prefix is a
#: prefix of an accepted training walk (the exact valuations, :func:`pipeline.automata.train.walk_prefixes`)
#: is live for certain, whatever its P (the posterior below) says. No parameter, nothing tuned: it
#: raises P only at live steps, so a sequence it changes was wrong already and no sequence that was
#: right turns wrong. The ``accept`` learner does not need it: its head is trained to 1 on exactly
#: those prefixes, and on the six seed-0 ``accept`` cells of the paper preset the rule changed no
#: step's decision (``experiments/automata/accept_walk_rule.jsonl``). ``next`` cells report the share
#: of test steps it covers as ``test_walk_prefix_share``.
POSITIVE_WALK_PREFIXES_LIVE = "a prefix of an accepted training walk is live"
#: the positive protocol's decision as written into its cells
POSITIVE_DECISION = f"running min of P(accept) > {POSITIVE_THRESHOLD}"
#: positive protocol, learner ``next`` (objective ``next``): the next-observation head is trained on
#: the accepted training walks alone, no synthesized negatives and no labels, and a prefix is live iff
#: the running minimum of |Σ| × P(valuation_t | prefix before it) exceeds NEXT_RATIO (|Σ| = number of
#: valuations, so the rule reads "no step less than NEXT_RATIO times as likely as a uniform guess";
#: P is the model's, since updated with the walks' counts, NEXT_PRIOR_STRENGTH, and set to 1 on a
#: prefix of a training walk, POSITIVE_WALK_PREFIXES_LIVE: :func:`_next_decision_p`).
#: By the walk generator, the valuations that follow a state in accepted walks are exactly those
#: that lead to a live state, so a well-fitted next-valuation distribution puts no mass on a dead
#: step. The model memorises the random walks fast (training cross-entropy 0.50 after 150 epochs
#: against the generator's 1.18), hence heavy dropout and a stop on the held-out walks' loss,
#: restoring the best epoch. Tuned on random-10-2-s100 / s101 (|Σ| = 4; never on the benchmark
#: tasks), GRU, hidden factor 4; sequence accuracy at P > 0.08 (ratio 0.32): dropout 0 0.746 (s100
#: seed 0), 0.3 0.947 / 0.957 / 0.995 (s100 seeds 0, 1; s101 seed 0), 0.5 0.964 / 0.975 / 0.995,
#: 0.6 0.741 / 0.982 (s100 seeds 0, 1: unstable); with dropout 0.5, P > 0.05 0.933 / 0.979 / 0.996,
#: 0.08 (kept) 0.964 / 0.975 / 0.995, 0.1 0.970 / 0.964 / 0.995, 0.12 0.943 / 0.931 / 0.978. The
#: threshold was first a fixed P > 0.08; on ltl0 (|Σ| = 16, where a live step can have generator
#: probability 1/24) that rejected live steps (seed 0: 0.264; 0.936 at P > 0.02), so it is stated
#: relative to the alphabet — a change made after seeing a benchmark cell, and said so in the notes.
#: The support term (``support_weight``, :func:`pipeline.automata.train.support_loss`; since the second
#: session of 2026-12-17) adds -log(1 - conf × the mass on valuations no training walk took after
#: the prefix) to the loss, conf = 1 - (1 - P_line)^n(u) with P_line the decision's line
#: (NEXT_RATIO / |Σ|): learning a rare state is then rewarded where the counts show its dead
#: valuations, not by its share of all steps. Mean sequence accuracy of the 11 tuning cells of
#: NEXT_PRIOR_STRENGTH (below; decision with the posterior / model's P alone): weight 0 0.977 / 0.942,
#: 1 (kept) 0.982 / 0.975, 3 0.981 / 0.974, 10 0.969 / 0.963 (at 10 random-10-2-s100 seeds 0 / 1 fell
#: from 0.996 / 0.997 to 0.963 / 0.926). Weight 1 took (p0 U p1) & G F p2 seed 0 from
#: 0.981 / 0.935 to 0.999 / 0.999. Since 2026-12-18 the weight is 10 and the confidence is raised to
#: the power 4 (``support_power``). Why weight 10 had hurt: on random-10-2-s100 seed 1, 38 of its 40
#: errors were live steps rejected, at prefixes continued by 0-11 walks, of valuations (generator
#: probability 1/6-1/4) that no walk had taken there by chance — the term, at conf <= 0.6 on such
#: prefixes, had taught the model chance absences. conf^4 fades it there (0.6 -> 0.13) and keeps it
#: where many walks continue a prefix, where a rare state (a transient start) shows its dead
#: valuations. On the 11 tuning cells, with the walk-prefix rule (decision / model's P alone):
#: weight 1, power 1 0.9838 / 0.9748; weight 10, power 4 0.9861 / 0.9832 — (p0 U (p1 | p2)) & G F p3
#: seeds 0 / 1 0.994 / 0.988 -> 0.998 / 0.999 (models alone 0.954 / 0.945 -> 0.997 / 0.999: they
#: now learn the start state), T1 seed 0 0.988 -> 0.998, random-10-2-s100 seeds 0 / 1 0.997 / 0.995
#: -> 1.000 / 0.999; three cells lower: T1 seed 1 0.994 -> 0.992, random-10-2-s101 0.999 -> 0.997,
#: random-6-4-s100 0.871 -> 0.865 (``experiments/automata/next_support_power.jsonl``). One setting
#: was tried, not a grid. Then (``support_in_val``) the held-out loss that stops training includes
#: the term: ltl0 seed 2 had stopped after 31 s without learning its start state, and so did one of
#: six more tuning seeds, (p0 U (p1 | p2)) & G F p3 seed 2 (best epoch 17; the cross-entropy alone
#: barely moves when the state is learned). With it that cell trains to epoch 86: 0.984 -> 0.993, its
#: model alone 0.948 -> 0.985; of the other 16 cells 14 are unchanged (13 keep the same epoch),
#: random-6-4-s100 0.865 -> 0.864 and D seed 2 1.000 -> 0.996; mean of the 17 0.9896 -> 0.9899, model
#: alone 0.9861 -> 0.9880 (``experiments/automata/next_support_inval.jsonl``).
NEXT_TRAIN: dict[str, Any] = {"objective": "next", "epochs": 200, "weight_decay": 0.0, "val_frac": 0.1,
                              "patience": 15, "max_seconds": 600.0, "support_weight": 10.0, "support_power": 4.0,
                              "support_in_val": True}
NEXT_DROPOUT = 0.5
NEXT_RATIO = 0.32
#: positive protocol, learner ``next``: the P of the decision is the model's prediction updated with
#: the training walks through the same prefix (:func:`pipeline.automata.train.next_posterior`), the
#: model a Dirichlet prior of this many walks. Without it the learner failed where a state is rare:
#: tuning tasks with a transient start state (LTLf "(p0 U p1) & G F p2", "(p0 U (p1 | p2)) & G F p3",
#: "(p1 U p0) & F p2 & F p3"; written after ltl0 showed that failure, and never a reported task),
#: where learning the start state is worth 0.003 nats of the 2.1-2.8 a step (measured with the
#: generator's own table), below the held-out loss's noise, so the GRU stays a unigram model and
#: dropout 0, learning rate 0.01, 1 or 2 layers, hidden factor 12, per-walk loss or patience 40
#: did not change that. Sequence accuracy at NEXT_RATIO, mean of 11 tuning cells (those three,
#: the first two with seeds 0 and 1; random-10-2-s100 seeds 0-1, random-10-2-s101, random-6-4-s100,
#: "(p0 U (p1 & X p2)) | G !p1" seeds 0-1): model alone 0.942, strength 10 0.965, 20 0.972, 30 0.976,
#: 40 (kept) 0.977, 50 0.976, 70 0.976; the transient-start tasks 0.922-0.954 → 0.981-0.995, the
#: random DFAs unchanged (0.996-0.998), random-6-4-s100 0.870 → 0.873.
NEXT_PRIOR_STRENGTH = 40.0
NEXT_DECISION = (f"running min of |valuations| x P(valuation | prefix) > {NEXT_RATIO}, P = (training walks continuing the "
                 f"prefix with it + {NEXT_PRIOR_STRENGTH:g} x model P) / (training walks continuing the prefix + {NEXT_PRIOR_STRENGTH:g}); "
                 f"{POSITIVE_WALK_PREFIXES_LIVE}")
#: learners of a positive-protocol LATMOS cell: ``accept`` (acceptance head on positives + synthesized
#: negatives, the LATMOS claim) and ``next`` (next-observation head on the positives alone)
POSITIVE_OBJECTIVES = OBJECTIVES


def _check_objective(objective: str, protocol: str) -> None:
    """A cell's or a baseline run's learner: one of :data:`POSITIVE_OBJECTIVES`, ``next`` only on the
    positive protocol (the paper protocol has one learner and one data set)."""
    if objective not in POSITIVE_OBJECTIVES:
        raise LatmosConfigError(f"objective {objective!r}: choose {' or '.join(POSITIVE_OBJECTIVES)}")
    if objective != "accept" and protocol != "positive":
        raise LatmosConfigError(f"objective {objective!r} is a positive-protocol learner; the paper protocol "
                                "trains 'accept' on its own data")
#: novel variant: variance of the Gaussian noise added afresh to every training batch's observations,
#: a smoothness prior over the valuation space that helps generalise an edge's guard to valuations
#: never seen on it (tuned on three other LTLf formulas, never on the benchmark tasks: sequence
#: accuracy 0.57/0.50/0.41 without, 0.67/0.66/0.53 with)
NOVEL_INPUT_NOISE = 0.05
#: extracted automata, paper protocol: a never-seen (state, valuation) pair is re-decided by a
#: decision-tree guard of at most this depth that explains every seen valuation of the state, else
#: it keeps the model's guess (tuned on the three tuning formulas of NOVEL_INPUT_NOISE, seeds 0–1,
#: never on the benchmark tasks: unlimited depth 0.690, depth 1 0.725, depth 2 0.779; model 0.604)
GUARD_MAX_DEPTH = 2
#: guard distillation (``run_cell(distil=True)``): walks on the guarded extracted automaton, each
#: taking a (state, valuation) pair that no training sequence takes, per training walk; after its own
#: training the model trains again on the training sequences (their labels) plus these walks
#: (labelled by that automaton) (checked on the three tuning formulas of NOVEL_INPUT_NOISE, seeds 0–1,
#: never on the benchmark tasks: model 0.587, guarded automaton 0.757, distilled model 0.754;
#: experiments/automata/novel_distil.jsonl)
DISTIL_WALKS = 1.0
#: the baselines of :func:`run_baselines` (``rpni-synthesized``: positive protocol only)
BASELINE_METHODS: tuple[str, ...] = ("alergia", "spectral", "rpni", "rpni-synthesized")
#: dropout of the LATMOS cells on noisy variants
NOISY_DROPOUT = 0.1

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {
        "tasks": ["ltl0", "ltl1", "ltl2"],
        "backbones": ["gru", "attention", "ssm"],
        "hidden_factors": [0.5, 1, 4, 12],
        "rank_factors": [0.5, 1, 4, 12],
        "table2_variants": ["noisy-0.1", "noisy-0.2", "novel"],
        "table2_hidden_factor": 12,
        "table2_rank_factor": 1,
        # Table II cells that also extract an automaton (with and without Boolean guards): variant -> backbones
        "table2_extract": {"novel": ["attention"]},
        # of those, the cells that also train the model on the guarded automaton (guard distillation)
        "table2_distil": {"novel": ["attention"]},
        "positive_tasks": ["ltl0", "ltl1", "ltl2", "random-10-2-s0", "random-10-2-s1", "random-10-2-s2"],
        # GRU only: the stronger positive-only backbone (random DFAs, 12-step walks: 0.85-0.93 against
        # attention's 0.79-0.84), and with the long training walks a cell trains for minutes
        "positive_backbones": ["gru"],
        "positive_hidden_factor": 4,
        # both positive-only learners (POSITIVE_OBJECTIVES)
        "positive_objectives": ["accept", "next"],
        # no rpni-synthesized: on the long training walks (POSITIVE_TRAIN_LEN_FACTOR) RPNI's merging
        # under the noisy synthesized labels takes far longer than the cell itself (see results/automata/results.md)
        "positive_baselines": ["alergia", "spectral", "rpni"],
        "extract": True,
        "data": dict(DEFAULTS),
        "train": {},
    },
    "quick": {
        "tasks": ["ltl1"],
        "backbones": ["gru", "attention"],
        "hidden_factors": [4],
        "rank_factors": [4],
        "table2_variants": ["noisy-0.1"],
        "table2_hidden_factor": 4,
        "table2_rank_factor": 1,
        "positive_tasks": ["ltl1"],
        "positive_backbones": ["gru"],
        "positive_hidden_factor": 4,
        "positive_objectives": ["accept", "next"],
        "positive_baselines": ["alergia", "spectral", "rpni"],
        "extract": True,
        "data": {"n_train": 200, "n_test": 200, "max_len": 8},
        "train": {"epochs": 4, "max_seconds": 10.0},
    },
}


def resolve_task(task: str | DFA | None = None, task_file: str | Path | None = None) -> DFA:
    """A DFA from a shipped/random task name, a task file, or a DFA object."""
    if isinstance(task, DFA):
        return task
    if task_file is not None:
        return load_dfa(task_file)
    if task is None:
        raise LatmosConfigError("give a task name or a task file")
    return load_task(task)


def cell_data_kw(protocol: str, data: dict[str, Any] | None = None, objective: str = "accept") -> dict[str, Any]:
    """The data settings a cell runs with: :data:`DEFAULTS`, then the overrides ``data``; on the
    positive protocol ``train_max_len`` defaults to :data:`POSITIVE_TRAIN_LEN_FACTOR` × ``max_len``
    (learner ``objective="next"``: :data:`NEXT_TRAIN_LEN_FACTOR` × ``max_len``)."""
    kw = {**DEFAULTS, **(data or {})}
    if protocol == "positive" and kw.get("train_max_len") is None:
        factor = NEXT_TRAIN_LEN_FACTOR if objective == "next" else POSITIVE_TRAIN_LEN_FACTOR
        kw["train_max_len"] = factor * int(kw["max_len"])
    return kw


def _cell_data(dfa: DFA, variant: str, protocol: str, seed: int, data_kw: dict[str, Any],
               objective: str = "accept") -> BenchmarkData:
    return make_dataset(dfa, variant, protocol, seed=seed, **cell_data_kw(protocol, data_kw, objective))


def run_cell(task: str | DFA | None = None, variant: str = "base", backbone: str = "attention",
             hidden_factor: float = 12, seed: int = 0, protocol: str = "paper", task_file: str | Path | None = None,
             data: dict[str, Any] | None = None, train: dict[str, Any] | None = None, extract: bool = False,
             out_dir: str | Path | None = None, progress: bool = False,
             splits: BenchmarkData | None = None, objective: str = "accept", distil: bool = False) -> dict[str, Any]:
    """Train and test LATMOS on one cell.

    Args:
        task: shipped task name (``ltl0``..), ``random-<states>-<atoms>-s<seed>``, or a :class:`DFA`.
        variant: ``base``, ``noisy-<var>``, ``novel``.
        backbone: ``attention``, ``gru``, ``ssm``.
        hidden_factor: hidden size / number of DFA states.
        seed: seeds data, initialisation and training.
        protocol: ``paper`` or ``positive``.
        task_file: a task JSON instead of ``task``.
        data: overrides of ``n_train``, ``n_test``, ``max_len``, ``train_max_len``, ``novel_frac``,
            ``neg_per_step``, ``neg_tail`` (see :func:`cell_data_kw`).
        train: overrides of :class:`TrainConfig` fields.
        extract: also extract a DFA from the trained model and compare it with the ground truth.
        out_dir: where to write the model and the extracted DFA (DOT + JSON); nothing written if None.
        splits: train/test data to use instead of generating them (e.g. the cell's own data with
            other training labels, as ``experiments/automata/positive_ceiling.py`` does); made on the
            same task, variant and protocol, and not together with ``data``. The result's ``data``
            then says ``"splits passed in"``.
        objective: positive protocol: ``accept`` (LATMOS: the acceptance head on the positives and
            the synthesized negatives, decided by :data:`POSITIVE_DECISION`) or ``next`` (the
            next-observation head on the positives alone, decided by :data:`NEXT_DECISION`; model
            ``latmos-<backbone>-next``).
        distil: paper protocol, implies ``extract``: then train the model further on its own
            extracted automaton with Boolean guards (:func:`distil_guards`; the result's ``distilled``,
            the model saved as ``out_dir/model_distilled``). ``accuracy`` stays the model's before it.

    Returns:
        The cell's result: ``accuracy`` (sequence-level acceptance accuracy on the test set),
        ``step_accuracy``, ``protocol``, ``n_train``, ``n_test``, ``train_seconds`` and more.
    """
    dfa = resolve_task(task, task_file)
    _check_objective(objective, protocol)
    if distil and protocol != "paper":
        raise LatmosConfigError("distil trains on the extracted automaton with Boolean guards, which only the "
                                "paper protocol has (on the positive protocol an untaken transition is evidence of a dead step)")
    extract = extract or distil
    nxt = objective == "next"
    t0 = time.perf_counter()
    if splits is not None:
        if splits.protocol != protocol or splits.variant != variant:
            raise LatmosConfigError(f"splits are {splits.protocol}/{splits.variant}, the cell is {protocol}/{variant}")
        sd = splits.dfa
        if not (sd.initial == dfa.initial and np.array_equal(sd.delta, dfa.delta)
                and np.array_equal(sd.accepting, dfa.accepting)):
            raise LatmosConfigError(f"splits were made on task {sd.name!r}, the cell's task is {dfa.name!r}")
        if data:
            raise LatmosConfigError("give data overrides or prepared splits, not both")
    bd = splits if splits is not None else _cell_data(dfa, variant, protocol, seed, data or {}, objective)
    tcfg = TrainConfig(seed=seed)
    if protocol == "positive":
        tcfg = replace(tcfg, **(NEXT_TRAIN if nxt else POSITIVE_TRAIN))
    if nxt:  # the support term calls a valuation dead below the decision's line
        tcfg = replace(tcfg, support_min_p=decision_threshold(protocol, objective, dfa.n_symbols))
    if variant == "novel":
        tcfg = replace(tcfg, input_noise=NOVEL_INPUT_NOISE)
    tcfg = replace(tcfg, **(train or {}))
    # noisy training observations: dropout 0.1 (noise-free variants fit to zero loss without it)
    dropout = NEXT_DROPOUT if nxt else (NOISY_DROPOUT if variant.startswith("noisy") else 0.0)
    mcfg = model_config(dfa.n_atoms, dfa.n_states, backbone, hidden_factor, bd.train.symbols.shape[1], dropout,
                        next_vocab=dfa.symbol_vectors() if nxt else None)
    model = build_model(mcfg, seed)
    # the ``next`` learner sees the accepted walks only (the rows before the synthesized negatives)
    train_split = _positives(bd) if nxt else bd.train
    fit = train_model(model, train_split.obs, train_split.mask, None if nxt else train_split.labels, tcfg,
                      progress=progress)
    p = predict_proba(model, bd.test.obs, bd.test.mask)
    threshold = decision_threshold(protocol, objective, dfa.n_symbols)
    model_only: dict[str, float] = {}
    walk_info: dict[str, float] = {}
    if nxt:  # the model's prediction alone, then with the training walks' evidence (the decision)
        model_only = sequence_metrics(prefix_closed(p, bd.test.mask) > threshold, bd.test.labels, bd.test.mask)
        p, seen = _next_decision_p(p, bd.test.symbols, train_split.symbols)
        walk_info = {"test_walk_prefix_share": float(seen.sum() / max(1, int(bd.test.mask.sum())))}
    pred = prefix_closed(p, bd.test.mask) > threshold if protocol == "positive" else p > threshold
    metrics = sequence_metrics(pred, bd.test.labels, bd.test.mask)
    result: dict[str, Any] = {
        "task": dfa.name, "variant": variant, "protocol": protocol,
        "model": f"latmos-{backbone}" + ("-next" if nxt else ""), **({"objective": objective} if nxt else {}),
        "backbone": backbone, "hidden_factor": hidden_factor, "hidden_dim": mcfg.hidden_dim, "dropout": dropout,
        "n_params": model.num_parameters(), "seed": seed, **metrics,
        "n_train": len(train_split), "n_test": len(bd.test), "n_states": dfa.n_states,
        "train_seconds": fit["train_seconds"], "epochs": fit["epochs"], "stopped": fit["stopped"],
        "final_loss": fit["final_loss"], **{k: fit[k] for k in ("best_epoch", "val_loss", "n_val") if k in fit},
        **({"decision": NEXT_DECISION if nxt else POSITIVE_DECISION} if protocol == "positive" else {}),
        **({"model_only": model_only, **walk_info} if nxt else {}),
        **{k: v for k, v in bd.info.items()},
        "train_config": tcfg.to_dict(), "data": cell_data_kw(protocol, data, objective) if splits is None else "splits passed in",
    }
    if out_dir is not None:
        model.save_pretrained(Path(out_dir) / "model")
    if extract:
        result["extraction"], guarded = _extract(model, dfa, bd, seed, out_dir)
        if distil:
            result["distilled"] = distil_guards(model, guarded, bd, tcfg, seed, out_dir)
    result["cell_seconds"] = time.perf_counter() - t0
    return result


def distil_guards(model, guarded: DFA, bd: BenchmarkData, cfg: TrainConfig, seed: int,
                  out_dir: str | Path | None = None) -> dict[str, Any]:
    """Guard distillation: train ``model`` (in place) on its own extracted automaton with Boolean
    guards, so that the network itself reads a never-seen (state, valuation) pair as the guard does.

    The model, already trained on ``bd.train``, trains again with ``cfg`` on the training sequences
    with their own labels plus :data:`DISTIL_WALKS` × as many walks on ``guarded`` that each take a
    pair no training sequence takes, labelled by ``guarded`` (the teacher, made from the training
    data alone) and noise-free (``cfg.input_noise`` still applies to every batch). Walks that are test
    sequences are left out (as the extraction probes leave them out), so the network is scored on
    inputs it never trained on. Scored on the test set like the cell; written to
    ``out_dir/model_distilled`` if given. Returns ``accuracy``, ``step_accuracy``, ``n_walks``
    (teacher walks) and the fit's figures.
    """
    rng = np.random.default_rng([seed, 11])
    n = int(round(DISTIL_WALKS * len(bd.train)))
    max_len = bd.train.symbols.shape[1]
    walks = walks_off_seen(guarded, bd.train.symbols, n, max_len, rng, exclude=set(sequence_keys(bd.test.symbols)))
    res: dict[str, Any] = {"n_walks": int(len(walks))}
    if len(walks):
        obs = np.concatenate([bd.train.obs, observations(guarded, walks)])
        mask = np.concatenate([bd.train.mask, walks >= 0])
        labels = np.concatenate([bd.train.labels, guarded.prefix_labels(walks, "accept").astype(np.float32)])
        fit = train_model(model, obs, mask, labels, cfg)
        res.update({k: fit[k] for k in ("train_seconds", "epochs", "stopped", "final_loss")})
    else:  # the guards decide no reachable pair that the model did not see: nothing to teach
        res.update({"train_seconds": 0.0, "epochs": 0, "stopped": "nothing to distil"})
    p = predict_proba(model, bd.test.obs, bd.test.mask)
    res.update(sequence_metrics(p > decision_threshold(bd.protocol), bd.test.labels, bd.test.mask))
    if out_dir is not None:
        model.save_pretrained(Path(out_dir) / "model_distilled")
    return res


def _next_decision_p(p: np.ndarray, symbols: np.ndarray, walks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The P a ``next`` cell decides on: the model's ``p`` updated with the training ``walks`` through
    each prefix (:data:`NEXT_PRIOR_STRENGTH`), then 1 where the prefix starts a training walk
    (:data:`POSITIVE_WALK_PREFIXES_LIVE`). Returns it and that walk-prefix mask."""
    seen = walk_prefixes(symbols, walks)
    return np.where(seen, np.float32(1.0), next_posterior(p, symbols, walks, NEXT_PRIOR_STRENGTH)), seen


def decision_threshold(protocol: str, objective: str = "accept", n_symbols: int | None = None) -> float:
    """The threshold of a cell's decision: 0.5 on P(accept) (paper protocol), :data:`POSITIVE_THRESHOLD`
    on the running minimum of P(accept) (positive, ``accept``), :data:`NEXT_RATIO` / ``n_symbols`` on
    the running minimum of P(valuation | prefix) (positive, ``next``; without ``n_symbols``: the
    ratio itself, as cell ids carry it)."""
    if protocol != "positive":
        return 0.5
    if objective == "next":
        return NEXT_RATIO if n_symbols is None else NEXT_RATIO / n_symbols
    return POSITIVE_THRESHOLD


def _positives(bd: BenchmarkData) -> Split:
    """The accepted training walks of a positive-protocol cell (``make_dataset`` puts them first)."""
    n = int(bd.info["n_train_positive"])
    tr = bd.train
    return Split(tr.symbols[:n], tr.labels[:n], tr.obs[:n])


#: positive protocol, extraction: candidate automata are compared with the model on this many of
#: the training sequences cut to the test length plus as many uniformly random sequences
EXTRACT_PROBES = 4000


def extraction_probes(bd: BenchmarkData, seed: int, n: int = EXTRACT_PROBES) -> np.ndarray:
    """Positive protocol: the sequences on which extracted candidates are scored against the model
    (its verdicts, no labels). The training set itself misleads there: its walks are up to
    ``train_max_len`` long and almost every prefix is live, so an automaton that accepts nearly
    everything agrees with the model on ~98 % of its steps. The probes look like the test inputs
    instead, without being them: up to ``n`` distinct training sequences cut to ``max_len`` and ``n`` uniformly random
    sequences of length 1..``max_len`` (seeded), less any that is also a test sequence. No label
    is read."""
    max_len = int(bd.info.get("max_len", bd.test.symbols.shape[1]))
    rng = np.random.default_rng([seed, 7])
    cut = bd.train.symbols[:, :max_len]
    cut = np.pad(cut, ((0, 0), (0, max_len - cut.shape[1])), constant_values=-1)  # training walks may be shorter
    first: dict[bytes, int] = {}  # row of each distinct sequence's first copy (np.unique would strip the keys' NULs)
    for i, key in enumerate(sequence_keys(cut)):
        first.setdefault(key, i)
    rows = np.fromiter(first.values(), dtype=np.int64, count=len(first))
    cut = cut[np.sort(rng.choice(rows, size=min(n, len(rows)), replace=False))]
    probes = np.concatenate([cut, random_sequences(bd.dfa.n_symbols, n, max_len, rng)])
    return probes[not_in(probes, set(sequence_keys(bd.test.symbols)))]


def _extract(model, dfa: DFA, bd: BenchmarkData, seed: int,
             out_dir: str | Path | None) -> tuple[dict[str, Any], DFA | None]:
    """Extract a DFA from ``model`` (on the training sequences), compare it with the ground truth on
    the test set, and write it (DOT + JSON) to ``out_dir`` if given. On the paper protocol also the
    same DFA with Boolean guards for never-seen (state, valuation) pairs (``guards``;
    ``extracted_guards.json``). Returns the report and the guarded DFA (``None`` on the positive
    protocol)."""
    positive = bd.protocol == "positive"
    threshold = decision_threshold(bd.protocol, "next" if model.next_head is not None else "accept", dfa.n_symbols)
    ex, scores = extract_best(model, dfa.atoms, bd.train.symbols, seed=seed, name=f"{dfa.name}-extracted",
                              threshold=threshold, closed=positive,
                              score_symbols=extraction_probes(bd, seed) if positive else None)
    # positive protocol: ``closed`` makes the extracted automaton prefix-closed, the model's decision rule
    truth = label_dfa(dfa, "live" if positive else "accept")
    res = {"n_states": ex.dfa.n_states, "n_states_true": truth.n_states, "n_clusters": ex.n_clusters,
           # agreement with the model's own verdicts, on what the candidates were scored on
           "model_agreement_train": ex.model_agreement,
           "model_agreement_on": "probe sequences (extraction_probes)" if positive else "training sequences",
           # signature extraction: the class-size candidate kept and every candidate's agreement by class count
           **({"signature_min_class": ex.min_class_size, "signature_candidates": ex.candidates}
              if ex.min_class_size is not None else {}),
           "method": max(scores, key=lambda k: (scores[k], k == "latent")), "model_agreement_by_method": scores,
           "equivalent": bool(ex.dfa.equivalent(truth)), **agreement(ex.dfa, bd.test.labels, bd.test.symbols)}
    guarded = None
    if not positive:
        # (state, valuation) pairs the training data never took: decided by a Boolean guard over the
        # valuations the state was seen with, instead of the model's guess (helps on ``novel``). Not in
        # the positive protocol, where a transition no positive takes is the evidence of a dead step.
        guarded = generalise_guards(ex.dfa, bd.train.symbols, "tree", max_depth=GUARD_MAX_DEPTH).minimize()
        g = agreement(guarded, bd.test.labels, bd.test.symbols)
        res["guards"] = {"agreement": g["agreement"], "step_agreement": g["step_agreement"],
                         "n_states": guarded.n_states, "learner": f"tree, depth <= {GUARD_MAX_DEPTH}"}
    if out_dir is not None:
        ex.dfa.save_dot(Path(out_dir) / "extracted.dot")
        ex.dfa.save_json(Path(out_dir) / "extracted.json")
        res["dot"] = str(Path(out_dir) / "extracted.dot")
        if guarded is not None:
            guarded.save_json(Path(out_dir) / "extracted_guards.json")
    return res, guarded


def reference_sequences(bd: BenchmarkData, seed: int, data: dict[str, Any] | None = None) -> tuple[Split, int]:
    """The positive protocol's upper reference (RPNI) trains on a richer sequence set than LATMOS:
    the same positives and deviations with the paper's full random tails. Sequences that are also
    test sequences are dropped (the test set was deduplicated against LATMOS's training set only).
    Labels are left as synthesized; a caller that wants the true ones takes
    ``bd.dfa.prefix_labels(split.symbols, "live")``.

    Returns:
        (the split, how many test copies were dropped).
    """
    lengths = {k: bd.info[k] for k in ("max_len", "train_max_len") if k in bd.info}  # the cell's walks
    full = _cell_data(bd.dfa, bd.variant, bd.protocol, seed, {**(data or {}), **lengths, "neg_tail": "full"}).train
    keep = not_in(full.symbols, set(sequence_keys(bd.test.symbols)))
    return Split(full.symbols[keep], full.labels[keep], full.obs[keep]), int((~keep).sum())


def run_baselines(task: str | DFA | None = None, variant: str = "base", seed: int = 0, protocol: str = "paper",
                  rank_factors: list[float] | tuple[float, ...] = (1,), task_file: str | Path | None = None,
                  data: dict[str, Any] | None = None, symbolize_modes: tuple[str, ...] = ("exact", "threshold"),
                  methods: tuple[str, ...] = BASELINE_METHODS, objective: str = "accept") -> list[dict[str, Any]]:
    """ALERGIA, spectral learning (one row per rank factor) and RPNI on the same data as :func:`run_cell`.

    ``symbolize_modes``: ``exact`` (symbols = exact observation vectors, the paper's setting) and/or
    ``threshold`` (bits = obs > 0.5; only differs on noisy data, so skipped elsewhere). On the
    ``positive`` protocol ``rpni`` is the upper reference (true liveness labels, full random tails)
    and ``rpni-synthesized`` RPNI on LATMOS's own training set and labels (slow there: RPNI has to
    stay consistent with every noisy 0-label); the paper protocol has no ``rpni-synthesized`` row.
    ``objective``: on the data of which LATMOS learner (``next``: its longer walks,
    :data:`NEXT_TRAIN_LEN_FACTOR`; such rows carry ``"objective": "next"``).
    """
    unknown = set(methods) - set(BASELINE_METHODS)
    if unknown:
        raise LatmosConfigError(f"baseline methods {sorted(unknown)}: choose from {', '.join(BASELINE_METHODS)}")
    _check_objective(objective, protocol)
    dfa = resolve_task(task, task_file)
    bd = _cell_data(dfa, variant, protocol, seed, data or {}, objective)
    label_kind = "accept" if protocol == "paper" else "live"
    if protocol == "positive" and "rpni" in methods:
        full, n_dropped = reference_sequences(bd, seed, data)
    rows = []
    for mode in symbolize_modes:
        if mode == "threshold" and bd.info.get("noise_var", 0) == 0:
            continue
        tr, te, vocab = symbolize(bd.train.obs, bd.train.mask, bd.test.obs, bd.test.mask, mode)
        base = {"task": dfa.name, "variant": variant, "protocol": protocol, "seed": seed, "symbolize": mode,
                "n_train": len(bd.train), "n_test": len(bd.test), "vocab": vocab,
                "test_overlap_raw": bd.info.get("test_overlap_raw"),
                **{k: bd.info[k] for k in ("novel_frac", "heldout_transitions", "train_max_len") if k in bd.info},
                **({"objective": objective} if objective != "accept" else {})}
        runs: list[tuple[str, dict[str, Any], dict[str, Any]]] = []
        if "alergia" in methods:
            runs.append(("alergia", {}, run_alergia(tr, bd.train.labels, te, vocab, protocol)))
        if "spectral" in methods:
            for rf in rank_factors:
                rank = max(1, int(round(rf * dfa.n_states)))
                runs.append(("spectral", {"rank_factor": rf, "rank": rank},
                             run_spectral(tr, bd.train.labels, te, vocab, rank)))
        if "rpni" in methods:
            if protocol == "positive":  # the upper reference
                tr_r, te_r, vocab_r = symbolize(full.obs, full.mask, bd.test.obs, bd.test.mask, mode)
                true_r = dfa.prefix_labels(full.symbols, label_kind).astype(np.float32)
                runs.append(("rpni", {"labels": f"true {label_kind}", "train_negatives": "full random tails",
                                      "n_train": len(full), "dropped_test_copies": n_dropped},
                             run_rpni(tr_r, true_r, te_r, vocab_r)))
            else:
                true_train = dfa.prefix_labels(bd.train.symbols, label_kind).astype(np.float32)
                runs.append(("rpni", {"labels": f"true {label_kind}"}, run_rpni(tr, true_train, te, vocab)))
        if "rpni-synthesized" in methods and protocol == "positive":
            # like for like: RPNI on exactly what LATMOS trains on (positives + synthesized
            # negatives, their synthesized labels), with LATMOS's prefix-closed decision
            r = run_rpni(tr, bd.train.labels, te, vocab)
            r["pred"] = prefix_closed(r["pred"].astype(np.float32), bd.test.mask) > 0.5
            runs.append(("rpni-synthesized", {"labels": "synthesized", "train_negatives": "as LATMOS",
                                              "decision": "prefix-closed"}, r))
        for name, extra, r in runs:
            m = sequence_metrics(r["pred"], bd.test.labels, bd.test.mask)
            row = {**base, "model": name, **extra, **m, "train_seconds": r["fit_seconds"]}
            for k in ("n_states", "note", "threshold"):
                if r.get(k) is not None:
                    row[k] = r[k]
            rows.append(row)
    return rows


# ---------------------------------------------------------------------------------------------
# whole benchmark


def _cell_id(kind: str, **kw: Any) -> str:
    import re

    raw = kind + "_" + "_".join(f"{k}={kw[k]}" for k in sorted(kw))
    return re.sub(r"[^A-Za-z0-9=._+-]+", "", raw.replace(", ", "+").replace("/", "-"))


#: cell ids (file names) up to this long are used as they are
MAX_CELL_ID = 200


def _short_id(cid: str) -> str:
    """``cid``, or when it is longer than :data:`MAX_CELL_ID` its head and a digest of the whole (200 characters): the
    keys are sorted, so a plain cut drops ``seed``, ``task``, ``threshold`` and ``variant`` from the
    end, and two cells that differ only there would share one cached file."""
    if len(cid) <= MAX_CELL_ID:
        return cid
    import hashlib

    return cid[:MAX_CELL_ID - 20] + "_sha" + hashlib.sha256(cid.encode()).hexdigest()[:16]


def _cached(out: Path, cid: str, fn, force: bool = False, compute: bool = True):
    """The cell ``cid`` cached as ``out/cells/<cid>.json``, computed by ``fn`` (and written) when it
    is missing or unreadable, or when ``force``. With ``compute=False`` nothing is computed (``force``
    is ignored) and a missing or unreadable cell gives ``None``."""
    path = out / "cells" / f"{cid}.json"
    if path.is_file() and not (force and compute):
        try:
            return json.loads(path.read_text())
        except json.JSONDecodeError:
            pass
    if not compute:
        return None
    res = fn()
    atomic_write_json(path, res)
    return res


def _plan(preset: dict[str, Any], seeds: list[int]) -> list[tuple[str, dict[str, Any]]]:
    jobs: list[tuple[str, dict[str, Any]]] = []
    methods = tuple(preset.get("positive_baselines", BASELINE_METHODS))
    pos_methods = {"methods": methods} if methods != BASELINE_METHODS else {}  # the default keeps older cell ids
    for seed in seeds:
        for task in preset["tasks"]:
            jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="paper",
                                           rank_factors=tuple(preset["rank_factors"]))))
            for v in preset["table2_variants"]:
                jobs.append(("baselines", dict(task=task, variant=v, seed=seed, protocol="paper",
                                               rank_factors=(preset["table2_rank_factor"],))))
            for bb in preset["backbones"]:
                for hf in preset["hidden_factors"]:
                    jobs.append(("cell", dict(task=task, variant="base", backbone=bb, hidden_factor=hf, seed=seed,
                                              protocol="paper",
                                              extract=bool(preset["extract"]) and hf == max(preset["hidden_factors"]))))
                for v in preset["table2_variants"]:
                    extract = bool(preset["extract"]) and bb in preset.get("table2_extract", {}).get(v, ())
                    distil = extract and bb in preset.get("table2_distil", {}).get(v, ())
                    jobs.append(("cell", dict(task=task, variant=v, backbone=bb,
                                              hidden_factor=preset["table2_hidden_factor"], seed=seed,
                                              protocol="paper", extract=extract,
                                              **({"distil": True} if distil else {}))))
        for task in preset["positive_tasks"]:
            jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="positive",
                                           rank_factors=(preset["table2_rank_factor"],), **pos_methods)))
            if "next" in preset.get("positive_objectives", ()):
                # the upper reference on the ``next`` cells' own data (longer walks, another test draw)
                jobs.append(("baselines", dict(task=task, variant="base", seed=seed, protocol="positive",
                                               rank_factors=(preset["table2_rank_factor"],), methods=("rpni",),
                                               objective="next")))
            for bb in preset["positive_backbones"]:
                for obj in preset.get("positive_objectives", ["accept"]):
                    jobs.append(("cell", dict(task=task, variant="base", backbone=bb,
                                              hidden_factor=preset["positive_hidden_factor"], seed=seed,
                                              protocol="positive", extract=bool(preset["extract"]),
                                              # the default objective stays out of the id (older cells are reused)
                                              **({"objective": obj} if obj != "accept" else {}))))
    return jobs


def run_benchmark(preset: str | dict[str, Any] = "quick", seeds: int | list[int] = 1, out: str | Path = "automata-out",
                  force: bool = False, progress: bool = True, only: str | list[str] | None = None,
                  train: dict[str, Any] | None = None, cached_only: bool = False) -> dict[str, Any]:
    """Run a preset's grid and write the tables, ``results.json`` and the plot into ``out``.

    Args:
        preset: ``paper``, ``quick`` or a dict shaped like :data:`PRESETS` entries.
        seeds: number of seeds (``0..n-1``) or explicit seeds.
        out: output directory (cells are cached under ``out/cells``).
        force: recompute cached cells.
        progress: show a progress bar.
        only: run only jobs whose id contains this substring (e.g. ``protocol=positive``); a
            comma-separated string requires all its parts; a list means any of its entries. The
            tables and ``results.json`` still cover the whole preset: the other jobs are read from
            the cache (as ``cached_only``), and those not there are counted as missing.
        train: extra :class:`TrainConfig` overrides for every LATMOS cell.
        cached_only: compute nothing; build the tables from the cells already in ``out/cells``
            (missing cells are counted in ``results.json["missing_cells"]``).

    Returns:
        The ``results.json`` object (``{"preset", "seeds", "cells": [...], "tables": {...}}``).
    """
    if isinstance(preset, str):
        if preset not in PRESETS:
            raise LatmosConfigError(f"preset {preset!r}: choose {', '.join(PRESETS)}")
        name, spec = preset, PRESETS[preset]
    else:
        name, spec = "custom", preset
    seed_list = list(range(seeds)) if isinstance(seeds, int) else list(seeds)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    data_kw = spec.get("data", {})
    train_kw = {**spec.get("train", {}), **(train or {})}
    jobs = _plan(spec, seed_list)
    alts = ([only] if isinstance(only, str) else list(only)) if only else []

    def job_id(kind: str, kw: dict[str, Any], full: bool = False) -> str:
        # what the cell runs with, so a changed default is a new id (``full``: never shortened)
        eff = cell_data_kw(kw["protocol"], data_kw, kw.get("objective", "accept"))
        extra: dict[str, Any] = {"data": eff} if eff != DEFAULTS else {}
        if kind == "cell" and kw["protocol"] == "positive":
            # its decision rule (cells of another are not reused)
            extra["threshold"] = decision_threshold("positive", kw.get("objective", "accept"))
            if kw.get("objective") == "next":
                extra["walk_prefixes"] = "live"
                extra["prior"] = NEXT_PRIOR_STRENGTH
                extra["support"] = train_kw.get("support_weight", NEXT_TRAIN["support_weight"])
                extra["support_power"] = train_kw.get("support_power", NEXT_TRAIN["support_power"])
                if extra["support"] and train_kw.get("support_in_val", NEXT_TRAIN["support_in_val"]):
                    extra["val"] = "ce+support"
        if kw.get("distil"):
            extra["distil_walks"] = DISTIL_WALKS  # the teacher walks per training walk (another share: another cell)
        cid = _cell_id(kind, **kw, **extra)
        return cid if full else _short_id(cid)

    def chosen(kind: str, kw: dict[str, Any]) -> bool:
        return not alts or any(all(part in job_id(kind, kw, full=True) for part in alt.split(",")) for alt in alts)

    if alts and not any(chosen(kind, kw) for kind, kw in jobs):
        raise LatmosConfigError(f"--only {' / '.join(alts)}: no cell of the {name} preset matches")
    cells: list[dict[str, Any]] = []
    missing = 0
    from pipeline.core.progress import progress_bar

    t0 = time.perf_counter()
    with progress_bar(len(jobs), f"automata {name}", unit="cell", enable=progress) as bar:
        for kind, kw in jobs:
            cid = job_id(kind, kw)
            if kind == "cell":
                d = out / "models" / cid
                fn = lambda kw=kw, d=d: run_cell(**kw, data=data_kw, train=train_kw,  # noqa: E731
                                                 out_dir=d if kw.get("extract") else None)
            else:
                fn = lambda kw=kw: run_baselines(**kw, data=data_kw)  # noqa: E731
            # unselected cells (``only``) and ``cached_only`` runs are read from the cache, never computed
            got = _cached(out, cid, fn, force, compute=chosen(kind, kw) and not cached_only)
            if got is None:
                missing += 1
            else:
                cells.extend([got] if kind == "cell" else got)  # a baselines cell is a list of rows
            bar.update(1)
    tables = write_tables(cells, spec, out)
    result = {"preset": name, "seeds": seed_list, "spec": spec, "wall_seconds": time.perf_counter() - t0,
              "machine": {"platform": platform.platform(), "processor": platform.processor()},
              "missing_cells": missing, "tables": tables, "cells": cells}
    atomic_write_json(out / "results.json", result)
    return result


# ---------------------------------------------------------------------------------------------
# tables and plot


def _ms(values: list[float]) -> str:
    if not values:
        return "–"
    a = np.asarray(values, dtype=float)
    return f"{a.mean():.3f} ± {a.std():.3f}" if len(a) > 1 else f"{a.mean():.3f}"


def _avg_over_tasks(cells: list[dict[str, Any]], key: str = "accuracy") -> list[float]:
    """Per seed, the mean over tasks (the paper's tables average the formulas); one value per seed."""
    by_seed: dict[int, list[float]] = defaultdict(list)
    for c in cells:
        by_seed[c["seed"]].append(c[key])
    return [float(np.mean(v)) for _, v in sorted(by_seed.items())]


def _select(cells, **kw):
    return [c for c in cells if all(c.get(k) == v for k, v in kw.items())]


def write_tables(cells: list[dict[str, Any]], spec: dict[str, Any], out: Path) -> dict[str, str]:
    """Write the Markdown tables and the plot; return the tables' Markdown by name."""
    tables: dict[str, str] = {}
    hfs, rfs = spec["hidden_factors"], spec["rank_factors"]
    tasks = spec["tasks"]
    # ---- Table I: base, paper protocol
    lines = [f"Table I — base, paper protocol: sequence-level acceptance accuracy, mean over tasks "
             f"({', '.join(tasks)}), mean ± std over seeds.", "",
             "| model | " + " | ".join(f"factor {f}" for f in hfs) + " |", "|---" * (len(hfs) + 1) + "|"]
    base = _select(cells, variant="base", protocol="paper")
    al = _select(base, model="alergia", symbolize="exact")
    lines.append("| ALERGIA (aalpy, MDP) | " + " | ".join([_ms(_avg_over_tasks(al))] * len(hfs)) + " |")
    row = []
    for rf in hfs:
        row.append(_ms(_avg_over_tasks(_select(base, model="spectral", rank_factor=rf, symbolize="exact"))))
    lines.append("| Sp-Learn (scikit-splearn), rank factor | " + " | ".join(row) + " |")
    rp = _select(base, model="rpni", symbolize="exact")
    lines.append("| RPNI (aalpy, true labels; reference) | " + " | ".join([_ms(_avg_over_tasks(rp))] * len(hfs)) + " |")
    for bb in spec["backbones"]:
        row = [_ms(_avg_over_tasks(_select(base, model=f"latmos-{bb}", hidden_factor=hf))) for hf in hfs]
        lines.append(f"| LATMOS ({bb}), hidden factor | " + " | ".join(row) + " |")
    secs = [c["train_seconds"] for c in base if c["model"].startswith("latmos")]
    if secs:
        lines += ["", f"LATMOS train seconds per cell: median {np.median(secs):.1f}, max {np.max(secs):.1f} "
                  f"(CPU, {len(secs)} cells)."]
    ov = [c["test_overlap_raw"] for c in base if c.get("test_overlap_raw") is not None and c["model"] == "alergia"]
    if ov:
        lines.append(f"Sampled test walks already in training (removed from the test set): "
                     f"{100 * np.mean(ov):.1f} % on average; the test sets have 0 % overlap.")
    tables["table1"] = "\n".join(lines) + "\n"
    # per-task breakdown
    lines = ["Table I per task (sequence-level accuracy, mean ± std over seeds).", "",
             "| model | factor | " + " | ".join(tasks) + " |", "|---|---" + "|---" * len(tasks) + "|"]
    for bb in spec["backbones"]:
        for hf in hfs:
            vals = [_ms([c["accuracy"] for c in _select(base, model=f"latmos-{bb}", hidden_factor=hf, task=t)])
                    for t in tasks]
            lines.append(f"| LATMOS ({bb}) | {hf} | " + " | ".join(vals) + " |")
    for rf in rfs:
        vals = [_ms([c["accuracy"] for c in _select(base, model="spectral", rank_factor=rf, task=t, symbolize="exact")])
                for t in tasks]
        lines.append(f"| Sp-Learn | {rf} | " + " | ".join(vals) + " |")
    for m in ("alergia", "rpni"):
        vals = [_ms([c["accuracy"] for c in _select(base, model=m, task=t, symbolize="exact")]) for t in tasks]
        lines.append(f"| {m.upper()} | – | " + " | ".join(vals) + " |")
    tables["table1_per_task"] = "\n".join(lines) + "\n"
    # ---- Table II
    variants = spec["table2_variants"]
    hf2, rf2 = spec["table2_hidden_factor"], spec["table2_rank_factor"]
    lines = [f"Table II — noisy / novel, paper protocol: sequence-level accuracy, mean over tasks, "
             f"mean ± std over seeds (LATMOS hidden factor {hf2}, Sp-Learn rank factor {rf2}).", "",
             "| model | " + " | ".join(variants) + " |", "|---" * (len(variants) + 1) + "|"]
    paper_cells = _select(cells, protocol="paper")
    for label, sel in [("ALERGIA", dict(model="alergia", symbolize="exact")),
                       ("ALERGIA, thresholded obs", dict(model="alergia", symbolize="threshold")),
                       ("Sp-Learn", dict(model="spectral", symbolize="exact", rank_factor=rf2)),
                       ("Sp-Learn, thresholded obs", dict(model="spectral", symbolize="threshold", rank_factor=rf2)),
                       ("RPNI (true labels)", dict(model="rpni", symbolize="exact")),
                       ("RPNI (true labels), thresholded obs", dict(model="rpni", symbolize="threshold"))]:
        vals = [_ms(_avg_over_tasks(_select(paper_cells, variant=v, **sel))) for v in variants]
        if any(v != "–" for v in vals):
            lines.append(f"| {label} | " + " | ".join(vals) + " |")
    for bb in spec["backbones"]:
        vals = [_ms(_avg_over_tasks(_select(paper_cells, variant=v, model=f"latmos-{bb}", hidden_factor=hf2)))
                for v in variants]
        lines.append(f"| LATMOS ({bb}) | " + " | ".join(vals) + " |")
        # rows read off the same cells: their extracted DFA, with guards, and the guard-distilled network
        for label, pick in ((" → extracted DFA", lambda c: (c.get("extraction") or {}).get("agreement")),
                            (" → extracted DFA, Boolean guards",
                             lambda c: ((c.get("extraction") or {}).get("guards") or {}).get("agreement")),
                            (", guard-distilled network", lambda c: (c.get("distilled") or {}).get("accuracy"))):
            vals = [_ms(_avg_over_tasks([{"seed": c["seed"], "accuracy": pick(c)}
                                         for c in _select(paper_cells, variant=v, model=f"latmos-{bb}", hidden_factor=hf2)
                                         if pick(c) is not None])) for v in variants]
            if any(v != "–" for v in vals):
                lines.append(f"| LATMOS ({bb}){label} | " + " | ".join(vals) + " |")
    if any("→ extracted DFA" in line for line in lines):
        lines += ["", "Extracted rows: the DFA read from the trained model on its training sequences "
                  "(`extract_best`); with Boolean guards, every (state, valuation) pair that training never "
                  "took is re-decided by a decision tree over the valuations seen in that state "
                  "(`generalise_guards`) instead of by the model."]
    if any("guard-distilled" in line for line in lines):
        lines += ["", "Guard-distilled rows: the same network after a second training stage, on its training "
                  "sequences plus walks on that guarded DFA through pairs training never took (none of them a test "
                  "sequence), labelled by that DFA (`distil_guards`); scored like the cell."]
    if any("thresholded obs" in line for line in lines):
        lines += ["", "Thresholded rows: the baselines given a hand-made denoiser (bit = obs > 0.5); "
                  "the plain rows match symbols exactly, as the paper's baselines do."]
    tables["table2"] = "\n".join(lines) + "\n"
    # ---- positive-only
    ptasks = spec["positive_tasks"]
    pos_all = _select(cells, protocol="positive")
    # rows on the data of the ``accept`` learner; the ``next`` learner's data (longer walks) apart
    pos = [c for c in pos_all if c.get("objective", "accept") == "accept" or c["model"].startswith("latmos")]
    # the upper reference again on the ``next`` cells' data, tabled next to the other RPNI row
    ref_next = [_select(pos_all, task=t, symbolize="exact", model="rpni", objective="next") for t in ptasks]
    lines = ["Positive-only protocol — test labels = liveness; sequence-level accuracy (mean ± std over seeds).", "",
             "| model | " + " | ".join(ptasks) + " |", "|---" * (len(ptasks) + 1) + "|"]
    for bb in spec["positive_backbones"]:
        vals = [_ms([c["accuracy"] for c in _select(pos, model=f"latmos-{bb}", task=t)]) for t in ptasks]
        lines.append(f"| LATMOS ({bb}), positives + synthesized negatives, prefix-closed decision | "
                     + " | ".join(vals) + " |")
        if "next" in spec.get("positive_objectives", ()):
            nxt = _select(pos, model=f"latmos-{bb}-next")
            steps = sorted({c["train_max_len"] for c in nxt if "train_max_len" in c})
            walks = f" (walks ≤ {'/'.join(map(str, steps))} steps)" if steps else ""
            sup = sorted({(c["train_config"].get("support_weight", 0.0), c["train_config"].get("support_power", 1.0))
                          for c in nxt if "train_config" in c})
            walks += (", support term weight " + "/".join(f"{w:g}" + (f" (confidence ^ {k:g})" if k != 1 else "")
                                                         for w, k in sup)) if any(w for w, _ in sup) else ""
            vals = [_ms([c["accuracy"] for c in _select(nxt, task=t)]) for t in ptasks]
            rule = (", prefixes of training walks live"
                    if nxt and all(POSITIVE_WALK_PREFIXES_LIVE in c.get("decision", "") for c in nxt) else "")
            lines.append(f"| LATMOS ({bb}), next-valuation head on the positives alone, prefix-closed decision, "
                         f"P updated with the training walks through the prefix{rule}{walks} | " + " | ".join(vals) + " |")
            alone = [_ms([c["model_only"]["accuracy"] for c in _select(nxt, task=t) if "model_only" in c]) for t in ptasks]
            if any(v != "–" for v in alone):
                lines.append(f"| LATMOS ({bb}), the same model's P alone{walks} | " + " | ".join(alone) + " |")
    for label, sel in [("RPNI, true liveness labels, full random tails (upper reference)", dict(model="rpni")),
                       ("RPNI on LATMOS's training set (synthesized labels), prefix-closed decision",
                        dict(model="rpni-synthesized")),
                       ("ALERGIA (MC on positives; live = non-zero probability)", dict(model="alergia")),
                       (f"Sp-Learn rank factor {rf2}", dict(model="spectral"))]:
        got = [_select(pos, task=t, symbolize="exact", **sel) for t in ptasks]
        if not any(got):
            continue  # a baseline the preset does not run (the paper preset has no rpni-synthesized)
        lines.append(f"| {label} | " + " | ".join(_ms([c["accuracy"] for c in g]) for g in got) + " |")
        if sel["model"] == "rpni" and any(ref_next):
            lines.append("| RPNI, true liveness labels, on the `next` cells' data (their walks and test draw) | "
                         + " | ".join(_ms([c["accuracy"] for c in g]) for g in ref_next) + " |")
    noise = [c.get("train_label_noise") for c in pos
             if c.get("train_label_noise") is not None and c.get("objective", "accept") == "accept"]
    if noise:
        lines += ["", f"Share of synthesized 0-labels that are in fact live prefixes: {100 * np.mean(noise):.0f} % "
                  "on average (the label noise positive-only training has to live with)."]
    tables["table_positive"] = "\n".join(lines) + "\n"
    # ---- extraction
    ex = [c for c in cells if "extraction" in c]
    lines = ["Automaton extraction from trained LATMOS models (agreement with the ground-truth labels on the "
             "held-out test sequences).", "",
             "| task | protocol | model | seed | agreement (seq) | agreement (step) | extracted states | true states | equivalent |",
             "|---|---|---|---|---|---|---|---|---|"]
    for c in sorted(ex, key=lambda c: (c["protocol"], c["variant"] != "base", c["variant"], c["task"], c["model"],
                                        c["seed"])):
        e = c["extraction"]
        proto = c["protocol"] if c["variant"] == "base" else f"{c['protocol']}, {c['variant']}"
        lines.append(f"| {c['task']} | {proto} | {c['model']} | {c['seed']} | {e['agreement']:.3f} | "
                     f"{e['step_agreement']:.3f} | {e['n_states']} | {e['n_states_true']} | {e['equivalent']} |")
    tables["table_extraction"] = "\n".join(lines) + "\n"
    for k, v in tables.items():
        atomic_write_text(out / f"{k}.md", v)
    _plot(base, spec, out / "accuracy_vs_hidden.png")
    return tables


def _plot(base: list[dict[str, Any]], spec: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.4))
    hfs = spec["hidden_factors"]
    for bb in spec["backbones"]:
        means, stds = [], []
        for hf in hfs:
            v = _avg_over_tasks(_select(base, model=f"latmos-{bb}", hidden_factor=hf))
            means.append(np.mean(v) if v else np.nan)
            stds.append(np.std(v) if v else 0.0)
        ax.errorbar(hfs, means, yerr=stds, marker="o", capsize=3, label=f"LATMOS ({bb})")
    sp = [np.mean(_avg_over_tasks(_select(base, model="spectral", rank_factor=rf, symbolize="exact")) or [np.nan])
          for rf in hfs]
    ax.plot(hfs, sp, "k--", marker="s", label="Sp-Learn (rank factor)")
    ax.set_xscale("log")
    ax.set_xticks(hfs)
    ax.set_xticklabels([str(h) for h in hfs])
    ax.set_xlabel("hidden / rank factor")
    ax.set_ylabel("sequence-level accuracy")
    ax.set_ylim(-0.02, 1.02)
    ax.legend(fontsize=7)
    ax.set_title("Base tasks, paper protocol")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    from pipeline.core.io import atomic_path

    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120, format="png")
    plt.close(fig)


def reextract(out: str | Path, pattern: str = "*") -> int:
    """Redo the automaton extraction of every cached extraction cell from its saved model.

    Data are regenerated from the cell's seed (deterministic), so only the extraction changes (and
    a cell's guard distillation, redone from the saved model on the new extraction).
    ``pattern`` narrows the cells (a glob on the cell id; an id longer than :data:`MAX_CELL_ID` is matched on its shortened file name). Returns the number of cells updated.
    """
    from pipeline.core.model import TaskModel

    out = Path(out)
    n = 0
    skipped: list[str] = []
    for path in sorted((out / "cells").glob("cell_*extract=True*.json")):
        if not fnmatch.fnmatch(path.stem, pattern):
            continue
        cell = read_json(path)
        model_dir = out / "models" / path.stem / "model"
        if "extraction" not in cell or not model_dir.is_dir():
            continue
        rule = NEXT_DECISION if cell.get("objective") == "next" else POSITIVE_DECISION
        if cell["protocol"] == "positive" and cell.get("decision") != rule:
            # its accuracy was measured under another threshold: an extraction under this one would not match it
            skipped.append(path.stem)
            continue
        dfa = resolve_task(cell["task"])
        data = dict(cell.get("data", DEFAULTS))
        data.setdefault("train_max_len", data.get("max_len"))  # cells from before train_max_len trained up to max_len
        bd = _cell_data(dfa, cell["variant"], cell["protocol"], cell["seed"], data)
        model = TaskModel.from_pretrained(model_dir)
        cell["extraction"], guarded = _extract(model, dfa, bd, cell["seed"], model_dir.parent)
        if "distilled" in cell:  # taught by the old extraction: distil again from the same trained model
            cell["distilled"] = distil_guards(model, guarded, bd, TrainConfig.from_dict(cell["train_config"]),
                                              cell["seed"], model_dir.parent)
        atomic_write_json(path, cell)
        n += 1
    if skipped:
        warnings.warn(f"reextract: {len(skipped)} positive-protocol cell(s) were decided by another rule than "
                      f"today's ({POSITIVE_DECISION!r}; 'next' cells {NEXT_DECISION!r}) and were left as they are (rerun them): {', '.join(skipped[:3])}"
                      + (" ..." if len(skipped) > 3 else ""), stacklevel=2)
    return n
