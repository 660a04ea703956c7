"""Running one benchmark cell from its :class:`~pipeline.automata.spec.CellSpec`: LATMOS
(:func:`run_cell`, :func:`run_spec`, with extraction and guard distillation) and the baselines on the
same data (:func:`run_baselines`). The result carries its spec and the spec's hash."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.automata import settings as S
from pipeline.automata.baselines import run_alergia, run_rpni, run_spectral, symbolize
from pipeline.automata.data import (
    BenchmarkData,
    Split,
    make_dataset,
    not_in,
    observations,
    prefix_of_any,
    random_sequences,
    sequence_keys,
    walks_off_seen,
)
from pipeline.automata.decision import decision_threshold, next_decision_p, prefix_closed, sequence_metrics
from pipeline.automata.dfa import DFA
from pipeline.automata.extract import agreement, extract_best, generalise_guards, label_dfa
from pipeline.automata.spec import (
    DATA_ARGS,
    CellSpec,
    cell_data,
    cell_data_kw,
    resolve_baselines,
    resolve_cell,
    resolve_task,
    task_digest,
)
from pipeline.automata.train import TrainConfig, build_model, model_config, predict_proba, train_model
from pipeline.core.errors import LatmosConfigError

__all__ = ["run_cell", "run_spec", "run_baselines", "run_baselines_spec", "distil_guards", "positives", "overlap_metrics",
           "extraction_probes", "extract", "reference_sequences", "CellSpec", "resolve_cell", "resolve_baselines",
           "resolve_task", "cell_data", "cell_data_kw"]

def run_cell(task: str | DFA | None = None, variant: str = "base", backbone: str = "attention",
             hidden_factor: float = 12, seed: int = 0, protocol: str = "paper", task_file: str | Path | None = None,
             data: dict[str, Any] | None = None, train: dict[str, Any] | None = None, extract: bool = False,
             out_dir: str | Path | None = None, progress: bool = False,
             splits: BenchmarkData | None = None, objective: str = "accept", distil: bool = False,
             settings: S.Settings | None = None) -> dict[str, Any]:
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
        train: overrides of :class:`TrainConfig` fields (applied last).
        extract: also extract a DFA from the trained model and compare it with the ground truth.
        out_dir: where to write the model and the extracted DFA (DOT + JSON); nothing written if None.
        splits: train/test data to use instead of generating them (e.g. the cell's own data with
            other training labels); made on the same task, variant and protocol, and not together
            with ``data``. The result's ``data`` then says ``"splits passed in"``.
        objective: positive protocol: ``accept`` (the acceptance head on the positives and the
            synthesized negatives) or ``next`` (the next-observation head on the positives alone;
            model ``latmos-<backbone>-next``).
        distil: paper protocol, implies ``extract``: then train the model further on its own
            extracted automaton with Boolean guards (:func:`distil_guards`; the result's ``distilled``,
            the model saved as ``out_dir/model_distilled``). ``accuracy`` stays the model's before it.
        settings: the tuned settings (default :class:`~pipeline.automata.settings.Settings` ()).

    Returns:
        The cell's result: ``accuracy`` (sequence-level accuracy on the test set), ``step_accuracy``,
        ``n_train``, ``n_test``, ``train_seconds``, ..., ``spec`` (the :class:`CellSpec`) and
        ``spec_digest``.
    """
    spec, dfa = resolve_cell(task, variant, backbone, hidden_factor, seed, protocol, task_file, data, train,
                             extract, objective, distil, settings, splits)
    if splits is not None:
        _check_splits(splits, spec, dfa)
        if data:
            raise LatmosConfigError("give data overrides or prepared splits, not both")
    return run_spec(spec, dfa, out_dir=out_dir, progress=progress, splits=splits)


def _check_splits(splits: BenchmarkData, spec: CellSpec, dfa: DFA) -> None:
    if splits.protocol != spec.protocol or splits.variant != spec.variant:
        raise LatmosConfigError(f"splits are {splits.protocol}/{splits.variant}, the cell is {spec.protocol}/{spec.variant}")
    sd = splits.dfa
    if not (sd.initial == dfa.initial and np.array_equal(sd.delta, dfa.delta)
            and np.array_equal(sd.accepting, dfa.accepting)):
        raise LatmosConfigError(f"splits were made on task {sd.name!r}, the cell's task is {dfa.name!r}")


def run_spec(spec: CellSpec, dfa: DFA, out_dir: str | Path | None = None, progress: bool = False,
             splits: BenchmarkData | None = None) -> dict[str, Any]:
    """Run the LATMOS cell ``spec`` on ``dfa`` (its data regenerated from the spec, or ``splits``)."""
    if spec.learner != "latmos":
        raise LatmosConfigError(f"run_spec runs LATMOS cells, not {spec.learner!r}")
    if task_digest(dfa) != spec.task_digest:
        raise LatmosConfigError(f"task {dfa.name!r} is not the automaton the cell spec was resolved on")
    t0 = time.perf_counter()
    nxt = spec.objective == "next"
    if splits is not None:
        _check_splits(splits, spec, dfa)
        bd = splits
    else:
        bd = make_dataset(dfa, spec.variant, spec.protocol, seed=spec.seed, **spec.data)
    tcfg = spec.train_config()
    mcfg = model_config(dfa.n_atoms, dfa.n_states, spec.backbone, spec.hidden_factor, bd.train.symbols.shape[1],
                        spec.dropout, next_vocab=dfa.symbol_vectors() if nxt else None)
    model = build_model(mcfg, spec.seed)
    # the ``next`` learner sees the accepted walks only (the rows before the synthesized negatives)
    train_split = positives(bd) if nxt else bd.train
    fit = train_model(model, train_split.obs, train_split.mask, None if nxt else train_split.labels, tcfg,
                      progress=progress)
    p = predict_proba(model, bd.test.obs, bd.test.mask)
    model_only: dict[str, float] = {}
    walk_info: dict[str, float] = {}
    if nxt:  # the model's prediction alone, then with the training walks' evidence (the decision)
        model_only = sequence_metrics(prefix_closed(p, bd.test.mask) > spec.threshold, bd.test.labels, bd.test.mask)
        p, seen = next_decision_p(p, bd.test.symbols, train_split.symbols, spec.prior_strength)
        walk_info = {"test_walk_prefix_share": float(seen.sum() / max(1, int(bd.test.mask.sum())))}
    pred = prefix_closed(p, bd.test.mask) > spec.threshold if spec.protocol == "positive" else p > spec.threshold
    metrics = sequence_metrics(pred, bd.test.labels, bd.test.mask)
    metrics.update(overlap_metrics(pred, train_split.symbols, bd))
    data_field = "splits passed in" if spec.data is None else {
        k: spec.data[k] for k in ("n_train", "n_test", "max_len")} | (
        {"train_max_len": spec.data["train_max_len"]}
        if spec.protocol == "positive" or spec.data["train_max_len"] != spec.data["max_len"] else {}) | {
        k: spec.data[k] for k in ("novel_frac", "neg_per_step", "neg_tail", "random_test_frac")
        if spec.data[k] != DATA_ARGS[k]}
    result: dict[str, Any] = {
        "task": dfa.name, "variant": spec.variant, "protocol": spec.protocol,
        "model": f"latmos-{spec.backbone}" + ("-next" if nxt else ""), **({"objective": spec.objective} if nxt else {}),
        "backbone": spec.backbone, "hidden_factor": spec.hidden_factor, "hidden_dim": mcfg.hidden_dim,
        "dropout": spec.dropout, "n_params": model.num_parameters(), "seed": spec.seed, **metrics,
        "n_train": len(train_split), "n_test": len(bd.test), "n_states": dfa.n_states,
        "train_seconds": fit["train_seconds"], "epochs": fit["epochs"], "stopped": fit["stopped"],
        "final_loss": fit["final_loss"], **{k: fit[k] for k in ("best_epoch", "val_loss", "n_val") if k in fit},
        **({"decision": spec.decision} if spec.decision is not None else {}),
        **({"model_only": model_only, **walk_info} if nxt else {}),
        **{k: v for k, v in bd.info.items()},
        "train_config": tcfg.to_dict(), "data": data_field,
    }
    if out_dir is not None:
        model.save_pretrained(Path(out_dir) / "model")
    if spec.extract:
        result["extraction"], guarded = extract(model, dfa, bd, spec, out_dir)
        if spec.distil:
            result["distilled"] = distil_guards(model, guarded, bd, tcfg, spec.seed, out_dir, spec.distil_walks)
    result["cell_seconds"] = time.perf_counter() - t0
    result["spec"], result["spec_digest"] = spec.to_dict(), spec.digest()
    return result


def distil_guards(model, guarded: DFA, bd: BenchmarkData, cfg: TrainConfig, seed: int,
                  out_dir: str | Path | None = None, walks_per_train: float = S.DISTIL_WALKS) -> dict[str, Any]:
    """Guard distillation: train ``model`` (in place) on its own extracted automaton with Boolean
    guards, so that the network itself reads a never-seen (state, valuation) pair as the guard does.

    The model, already trained on ``bd.train``, trains again with ``cfg`` on the training sequences
    with their own labels plus ``walks_per_train`` × as many walks on ``guarded`` that each take a
    pair no training sequence takes, labelled by ``guarded`` (the teacher, made from the training
    data alone) and noise-free (``cfg.input_noise`` still applies to every batch). Walks that are test
    sequences are left out (as the extraction probes leave them out), so the network is scored on
    inputs it never trained on. Scored on the test set like the cell; written to
    ``out_dir/model_distilled`` if given. Returns ``accuracy``, ``step_accuracy``, ``n_walks``
    (teacher walks) and the fit's figures.
    """
    rng = np.random.default_rng([seed, 11])
    n = int(round(walks_per_train * len(bd.train)))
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


def overlap_metrics(pred: np.ndarray, train_symbols: np.ndarray, bd: BenchmarkData) -> dict[str, Any]:
    """The test set's overlap with the training walks ``train_symbols`` (those the learner saw):
    ``test_prefix_of_train``, the share of test sequences that are a prefix of one (their labels
    were seen), and the sequence ``accuracy_unseen_prefix`` on the others (None if there is none)."""
    seen = prefix_of_any(train_symbols, bd.test.symbols)
    rest = ~seen
    pred = np.asarray(pred)
    return {"test_prefix_of_train": float(seen.mean()) if len(seen) else 0.0,
            "n_test_unseen_prefix": int(rest.sum()),
            "accuracy_unseen_prefix": sequence_metrics(pred[rest], bd.test.labels[rest], bd.test.mask[rest])["accuracy"]
            if rest.any() else None}


def positives(bd: BenchmarkData) -> Split:
    """The accepted training walks of a positive-protocol cell (``make_dataset`` puts them first)."""
    n = int(bd.info["n_train_positive"])
    tr = bd.train
    return Split(tr.symbols[:n], tr.labels[:n], tr.obs[:n])


def extraction_probes(bd: BenchmarkData, seed: int, n: int = S.EXTRACT_PROBES) -> np.ndarray:
    """Positive protocol: the sequences on which extracted candidates are scored against the model
    (its verdicts, no labels). The training set itself misleads there: its walks are up to
    ``train_max_len`` long and almost every prefix is live, so an automaton that accepts nearly
    everything agrees with the model on ~98 % of its steps. The probes look like the test inputs
    instead, without being them: up to ``n`` distinct training sequences cut to ``max_len`` and ``n``
    uniformly random sequences of length 1..``max_len`` (seeded), less any that is also a test
    sequence. No label is read."""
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


def extract(model, dfa: DFA, bd: BenchmarkData, spec: CellSpec,
            out_dir: str | Path | None) -> tuple[dict[str, Any], DFA | None]:
    """Extract a DFA from ``model`` (on the training sequences), compare it with the ground truth on
    the test set, and write it (DOT + JSON) to ``out_dir`` if given. On the paper protocol also the
    same DFA with Boolean guards (depth ``spec.guard_max_depth``) for never-seen (state, valuation)
    pairs (``guards``; ``extracted_guards.json``). Returns the report and the guarded DFA (``None``
    on the positive protocol)."""
    positive = bd.protocol == "positive"
    ex, scores = extract_best(model, dfa.atoms, bd.train.symbols, seed=spec.seed, name=f"{dfa.name}-extracted",
                              threshold=spec.threshold, closed=positive,
                              score_symbols=extraction_probes(bd, spec.seed, spec.extract_probes) if positive else None)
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
        depth = spec.guard_max_depth
        guarded = generalise_guards(ex.dfa, bd.train.symbols, "tree", max_depth=depth).minimize()
        g = agreement(guarded, bd.test.labels, bd.test.symbols)
        res["guards"] = {"agreement": g["agreement"], "step_agreement": g["step_agreement"],
                         "n_states": guarded.n_states, "learner": f"tree, depth <= {depth}"}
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
    full = cell_data(bd.dfa, bd.variant, bd.protocol, seed, {**(data or {}), **lengths, "neg_tail": "full"}).train
    keep = not_in(full.symbols, set(sequence_keys(bd.test.symbols)))
    return Split(full.symbols[keep], full.labels[keep], full.obs[keep]), int((~keep).sum())


def run_baselines(task: str | DFA | None = None, variant: str = "base", seed: int = 0, protocol: str = "paper",
                  rank_factors: list[float] | tuple[float, ...] = (1,), task_file: str | Path | None = None,
                  data: dict[str, Any] | None = None, symbolize_modes: tuple[str, ...] = ("exact", "threshold"),
                  methods: tuple[str, ...] = S.BASELINE_METHODS, objective: str = "accept",
                  settings: S.Settings | None = None) -> list[dict[str, Any]]:
    """ALERGIA, spectral learning (one row per rank factor) and RPNI on the same data as :func:`run_cell`.

    ``symbolize_modes``: ``exact`` (symbols = exact observation vectors, the paper's setting) and/or
    ``threshold`` (bits = obs > 0.5; only differs on noisy data, so skipped elsewhere). On the
    ``positive`` protocol ``rpni`` is the upper reference (true liveness labels, full random tails)
    and ``rpni-synthesized`` RPNI on LATMOS's own training set and labels (slow there: RPNI has to
    stay consistent with every noisy 0-label); the paper protocol has no ``rpni-synthesized`` row.
    ``objective``: on the data of which LATMOS learner (``next``: its longer walks; such rows carry
    ``"objective": "next"``). Every row carries the cell's ``spec_digest``.
    """
    spec, dfa = resolve_baselines(task, variant, seed, protocol, rank_factors, task_file, data, symbolize_modes,
                                  methods, objective, settings)
    return run_baselines_spec(spec, dfa)


def run_baselines_spec(spec: CellSpec, dfa: DFA) -> list[dict[str, Any]]:
    """Run the baselines cell ``spec`` on ``dfa`` (its data regenerated from the spec)."""
    if spec.learner != "baselines":
        raise LatmosConfigError(f"run_baselines_spec runs baselines cells, not {spec.learner!r}")
    protocol, seed, methods = spec.protocol, spec.seed, spec.methods
    bd = make_dataset(dfa, spec.variant, protocol, seed=seed, **spec.data)
    label_kind = "accept" if protocol == "paper" else "live"
    if protocol == "positive" and "rpni" in methods:
        full, n_dropped = reference_sequences(bd, seed, {k: v for k, v in spec.data.items() if k != "neg_tail"})
    rows = []
    digest = spec.digest()
    for mode in spec.symbolize_modes:
        if mode == "threshold" and bd.info.get("noise_var", 0) == 0:
            continue
        tr, te, vocab = symbolize(bd.train.obs, bd.train.mask, bd.test.obs, bd.test.mask, mode)
        base = {"task": dfa.name, "variant": spec.variant, "protocol": protocol, "seed": seed, "symbolize": mode,
                "n_train": len(bd.train), "n_test": len(bd.test), "vocab": vocab,
                "test_overlap_raw": bd.info.get("test_overlap_raw"),
                **{k: bd.info[k] for k in ("novel_frac", "heldout_transitions", "heldout_edge", "unseen_states", "train_max_len") if k in bd.info},
                **({"objective": spec.objective} if spec.objective != "accept" else {})}
        runs: list[tuple[str, dict[str, Any], dict[str, Any]]] = []
        if "alergia" in methods:
            runs.append(("alergia", {}, run_alergia(tr, bd.train.labels, te, vocab, protocol, eps=spec.alergia_eps)))
        if "spectral" in methods:
            for rf in spec.rank_factors:
                rank = max(1, int(round(rf * dfa.n_states)))
                runs.append(("spectral", {"rank_factor": rf, "rank": rank},
                             run_spectral(tr, bd.train.labels, te, vocab, rank, lrows=spec.spectral_basis,
                                          lcolumns=spec.spectral_basis)))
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
            m.update(overlap_metrics(r["pred"], bd.train.symbols, bd))
            row = {**base, "model": name, **extra, **m, "train_seconds": r["fit_seconds"], "spec_digest": digest}
            for k in ("n_states", "note", "threshold"):
                if r.get(k) is not None:
                    row[k] = r[k]
            rows.append(row)
    return rows
