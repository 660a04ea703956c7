"""Automaton extraction from a trained LATMOS model (beyond the paper).

1. Run the model over the training sequences (exact valuations) and collect the latent state after
   every prefix.
2. Cluster the latents (k-means) for several ``k``; every cluster is a candidate DFA state, plus one
   state for the empty prefix.
3. Read transitions by majority vote over the observed (cluster, symbol) → cluster steps; a pair
   never observed is asked of the model (a representative prefix of the cluster + the symbol). A
   cluster is accepting when the model accepts the majority of its prefixes.
4. Keep the smallest ``k`` whose DFA agrees with the model's own predictions on the training data
   (or on other sequences, ``score_symbols``) within 0.002 of the best ``k`` — no ground truth is
   used — and minimise it.

The result exports as DOT (``aalpy.utils.load_automaton_from_file(path, 'dfa')`` reads it) and as
the task JSON format.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from pipeline.automata.decision import prefix_closed, sequence_metrics
from pipeline.automata.dfa import DFA, valuation_bits
from pipeline.automata.train import predict_proba
from pipeline.core.model import TaskModel

__all__ = ["ExtractionResult", "extract_dfa", "extract_dfa_signature", "extract_best", "label_dfa", "agreement",
           "generalise_guards", "merge_small_classes", "sample_prefixes"]

#: cluster counts tried (48 and 64 were added when an SSM cell chose 32, the top of the range, at
#: 0.990 agreement with its model; with 64 it chose 48 at 1.000)
DEFAULT_KS = (2, 3, 4, 5, 6, 8, 10, 12, 16, 20, 24, 32, 48, 64)
#: agreements within this of the best count as ties (the smaller k wins)
TIE = 0.002
#: behaviour-signature extraction: candidate minimum class sizes (prefixes per signature class);
#: ``extract_dfa_signature`` keeps the candidate that agrees best with the model (ties within TIE:
#: fewer states). A class that only one or two of up to 800 sampled prefixes have is more often an
#: inconsistency of the model than a state of its own
SIGNATURE_MIN_CLASS = (1, 3)


@dataclass
class ExtractionResult:
    dfa: DFA
    n_clusters: int
    model_agreement: float  # step agreement with the model's predictions on the training prefixes
    candidates: dict[int, float]
    min_class_size: int | None = None  # signature extraction: classes smaller than this were merged


def label_dfa(dfa: DFA, kind: str = "accept") -> DFA:
    """The minimal DFA of the non-empty-prefix labels of ``dfa`` (``accept`` or ``live``).

    A fresh, rejecting initial state is added (the empty prefix carries no label), so sizes of true
    and extracted automata compare on the same footing.
    """
    acc = dfa.accepting if kind == "accept" else dfa.live_states()
    delta = np.vstack([dfa.delta, dfa.delta[dfa.initial][None]])
    return DFA(list(dfa.atoms), delta, dfa.n_states, np.append(acc, False), dfa.name, dfa.formula).minimize()


def _model_decisions(model: TaskModel, bits: np.ndarray, symbols: np.ndarray, threshold: float,
                     closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """``(mask [N, T], accepted [n_steps])``: the model's verdict on every prefix of ``symbols``
    (``closed``: through the running minimum of P(accept)), the reference a candidate DFA is scored
    against."""
    mask = symbols >= 0
    p = predict_proba(model, bits[np.maximum(symbols, 0)] * mask[..., None], mask)
    return mask, (prefix_closed(p, mask) if closed else p)[mask] > threshold


def _kmeans(z: np.ndarray, k: int, seed: int) -> np.ndarray:
    from sklearn.cluster import KMeans

    km = KMeans(n_clusters=k, n_init=3, random_state=seed, max_iter=200)
    km.fit(z)
    return km.cluster_centers_


def _assign(z: np.ndarray, centers: np.ndarray) -> np.ndarray:
    d = (centers**2).sum(1)[None, :] - 2.0 * z @ centers.T  # + |z|² (constant per row)
    return d.argmin(1)


@torch.no_grad()
def extract_dfa(model: TaskModel, atoms: list[str], symbols: np.ndarray, ks: tuple[int, ...] = DEFAULT_KS,
                seed: int = 0, threshold: float = 0.5, max_points: int = 20000, name: str = "extracted",
                closed: bool = False, score_symbols: np.ndarray | None = None) -> ExtractionResult:
    """Extract a DFA from ``model`` using the training ``symbols [N, T]`` (``-1`` padded).

    Args:
        model: a trained :class:`TaskModel` on valuation observations of ``atoms``.
        atoms: atom names (valuation bit order).
        symbols: sequences whose latent states are clustered.
        ks: cluster counts to try.
        seed: k-means seed.
        threshold: P(accept) above which the model accepts.
        max_points: latents used to fit k-means (subsampled, seeded).
        closed: read the model through the prefix-closed decision (running minimum of P(accept),
            the positive protocol's): a prefix is accepted only if all its prefixes are; each
            candidate is then closed the same way (:meth:`DFA.prefix_closed`) before it is scored,
            and the result is the closed automaton.
        score_symbols: the sequences on which each ``k``'s DFA is compared with the model (its
            verdicts only, no labels); ``None`` = ``symbols``.
    """
    k_atoms = len(atoms)
    bits = valuation_bits(k_atoms)
    n_sym = 2**k_atoms
    mask = symbols >= 0
    obs = bits[np.maximum(symbols, 0)] * mask[..., None]
    p, lat = predict_proba(model, obs, mask, return_latent=True)
    if closed:
        p = prefix_closed(p, mask)
    z = lat[mask].astype(np.float64)
    acc_model = p[mask] > threshold
    rng = np.random.default_rng(seed)
    fit_idx = rng.choice(len(z), size=min(max_points, len(z)), replace=False)
    # previous cluster of every step: -1 = empty prefix
    rows, cols = np.nonzero(mask)
    sym = symbols[rows, cols]
    cand: dict[int, float] = {}
    results: dict[int, tuple[float, DFA]] = {}
    if score_symbols is None:
        score_symbols, score_mask, score_acc = symbols, mask, acc_model
    else:
        score_mask, score_acc = _model_decisions(model, bits, score_symbols, threshold, closed)
    n_distinct = len(np.unique(z[fit_idx].round(5), axis=0))
    for k in ks:
        if k > n_distinct:
            continue
        centers = _kmeans(z[fit_idx], k, seed)
        cl = _assign(z, centers)
        cl_grid = -np.ones(mask.shape, dtype=np.int64)
        cl_grid[mask] = cl
        prev = np.where(cols > 0, cl_grid[rows, np.maximum(cols - 1, 0)], k)  # k = initial state
        counts = np.zeros((k + 1, n_sym, k), dtype=np.int64)
        np.add.at(counts, (prev, sym, cl), 1)
        delta = counts.argmax(-1)
        missing = counts.sum(-1) == 0
        if missing.any():
            delta = _fill_missing(model, bits, centers, z, cl, rows, cols, symbols, delta, missing, k)
        # sink-free completion of the initial row is included above (k = initial)
        accepting = np.zeros(k + 1, dtype=bool)
        for c in range(k):
            sel = cl == c
            accepting[c] = acc_model[sel].mean() > 0.5 if sel.any() else False
        full_delta = np.vstack([delta[:k], delta[k][None]])
        dfa = DFA(list(atoms), full_delta, k, accepting, name)
        if closed:  # the automaton that is read the model's way (and returned)
            dfa = dfa.prefix_closed()
        agree = float((dfa.prefix_labels(score_symbols, "accept")[score_mask] == score_acc).mean())
        cand[k] = agree
        results[k] = (agree, dfa)
    if not results:
        raise ValueError("no latent states to cluster")
    top = max(cand.values())
    k_best = min(k for k, a in cand.items() if a >= top - TIE)
    agree, dfa = results[k_best]
    return ExtractionResult(dfa.minimize(), k_best, agree, cand)


def _fill_missing(model: TaskModel, bits: np.ndarray, centers: np.ndarray, z: np.ndarray, cl: np.ndarray,
                  rows: np.ndarray, cols: np.ndarray, symbols: np.ndarray, delta: np.ndarray,
                  missing: np.ndarray, k: int) -> np.ndarray:
    """Ask the model where a representative prefix of each cluster goes under each unseen symbol."""
    delta = delta.copy()
    max_len = int(getattr(model.config, "max_len", 1 << 30))
    queries: list[tuple[int, int, np.ndarray]] = []
    for c, v in np.argwhere(missing):
        if c == k:
            prefix = np.zeros(0, dtype=np.int64)
        else:
            sel = np.flatnonzero((cl == c) & (cols + 2 <= max_len))  # prefix + symbol must fit the model
            if len(sel) == 0:
                delta[c, v] = c
                continue
            j = sel[((z[sel] - centers[c]) ** 2).sum(1).argmin()]
            prefix = symbols[rows[j], : cols[j] + 1]
        queries.append((int(c), int(v), np.append(prefix, v)))
    if queries:
        t = max(len(q[2]) for q in queries)
        seq = -np.ones((len(queries), t), dtype=np.int64)
        for i, q in enumerate(queries):
            seq[i, : len(q[2])] = q[2]
        m = seq >= 0
        _, lat = predict_proba(model, bits[np.maximum(seq, 0)] * m[..., None], m, return_latent=True)
        last = lat[np.arange(len(queries)), m.sum(1) - 1]
        targets = _assign(last.astype(np.float64), centers)
        for (c, v, _), tgt in zip(queries, targets):
            delta[c, v] = tgt
    return delta


def agreement(extracted: DFA, truth_labels: np.ndarray, symbols: np.ndarray) -> dict[str, Any]:
    """Sequence- and step-level agreement of an extracted DFA with ground-truth prefix labels."""
    m = sequence_metrics(extracted.prefix_labels(symbols, "accept"), truth_labels, symbols >= 0)
    return {"agreement": m["accuracy"], "step_agreement": m["step_accuracy"]}


def _suffix_set(n_sym: int, rng: np.random.Generator, n_random: int = 16, max_len: int = 3) -> list[np.ndarray]:
    """All one-step suffixes, all two-step ones when there are ≤ 64 of them, plus seeded random ones."""
    suffixes = [np.array([v]) for v in range(n_sym)]
    if n_sym * n_sym <= 64:
        suffixes += [np.array([a, b]) for a in range(n_sym) for b in range(n_sym)]
    for _ in range(n_random):
        length = int(rng.integers(2, max_len + 1))
        suffixes.append(rng.integers(0, n_sym, size=length))
    return suffixes


def batch_accept(model: TaskModel, bits: np.ndarray, seqs: list[np.ndarray], threshold: float,
                  batch: int = 4096, closed: bool = False) -> np.ndarray:
    """Model acceptance of the *last* step of each sequence (``closed``: of the running minimum)."""
    out = np.zeros(len(seqs), dtype=bool)
    for i in range(0, len(seqs), batch):
        chunk = seqs[i:i + batch]
        t = max(len(s) for s in chunk)
        arr = -np.ones((len(chunk), t), dtype=np.int64)
        for j, s in enumerate(chunk):
            arr[j, :len(s)] = s
        m = arr >= 0
        p = predict_proba(model, bits[np.maximum(arr, 0)] * m[..., None], m, batch_size=batch)
        if closed:
            p = prefix_closed(p, m)
        out[i:i + len(chunk)] = p[np.arange(len(chunk)), m.sum(1) - 1] > threshold
    return out


def merge_small_classes(classes: np.ndarray, cls: np.ndarray, min_size: int) -> tuple[np.ndarray, np.ndarray]:
    """Signature classes ``classes [C, L]`` (bool rows) with members ``cls [N]`` (class index per
    prefix): every class with fewer than ``min_size`` members is merged into the nearest class (in
    Hamming distance of the signatures, first on ties) that has at least ``min_size``. Returns the
    kept classes and the members' new indices into them; nothing changes when no class is that
    large or every class is."""
    sizes = np.bincount(cls, minlength=len(classes))
    big = np.flatnonzero(sizes >= min_size)
    if len(big) == 0 or len(big) == len(classes):
        return classes, cls
    remap = big[(classes[:, None, :] != classes[big][None, :, :]).sum(-1).argmin(1)]
    remap[big] = big
    kept, new_cls = np.unique(remap[cls], return_inverse=True)
    return classes[kept], new_cls.ravel()


def sample_prefixes(symbols: np.ndarray, max_len: int, max_prefixes: int, rng: np.random.Generator) -> list[np.ndarray]:
    """The distinct non-empty prefixes (up to ``max_len`` steps) of the sequences ``symbols`` (``-1``
    padded), at most ``max_prefixes`` of them: the ``max_prefixes // 2`` shortest (in order of first
    occurrence within a length), then a uniform sample of the rest, shortest first.

    A uniform sample alone misses states that only a few short prefixes reach: on ltl1 the walks
    leave two of the six liveness states for good after one or two steps, so 2 of 28 181 distinct
    prefixes reach each, and a uniform 800 held none of them (3 classes extracted, agreement with
    the truth 0.436 on seed 0 of the ``next`` cell; with the shortest half, the true 6 states).
    """
    seen: dict[bytes, np.ndarray] = {}
    for r in symbols:
        r = r[r >= 0]
        for t in range(1, min(len(r), max_len) + 1):
            seen.setdefault(r[:t].astype(np.int16).tobytes(), r[:t])
    prefixes = sorted(seen.values(), key=len)  # stable sort: first occurrence within a length
    if len(prefixes) <= max_prefixes:
        return prefixes
    n_short = max_prefixes // 2
    rest = np.sort(rng.choice(len(prefixes) - n_short, size=max_prefixes - n_short, replace=False)) + n_short
    return prefixes[:n_short] + [prefixes[i] for i in rest]


@torch.no_grad()
def extract_dfa_signature(model: TaskModel, atoms: list[str], symbols: np.ndarray, seed: int = 0,
                          threshold: float = 0.5, max_prefixes: int = 800, reps: int = 3,
                          name: str = "extracted",
                          min_class_sizes: tuple[int, ...] = SIGNATURE_MIN_CLASS, closed: bool = False,
                          score_symbols: np.ndarray | None = None) -> ExtractionResult:
    """Extraction by behaviour: prefixes are grouped by the model's verdicts on a fixed suffix set.

    The "state" of an attention model is its whole key/value cache, not the last latent vector, so
    clustering latents can mix states. Here the state of a training prefix ``u`` is the boolean
    signature (model accepts ``u``? accepts ``u·s`` for each suffix ``s`` in a set of one-step, all
    two-step (small alphabets) and random short suffixes) — Myhill–Nerode classes as far as the
    suffix set tells them apart. Transitions are read by asking the model where ``rep·v`` goes for
    up to ``reps`` representatives per class (majority; an unseen signature goes to the nearest
    class in Hamming distance); the DFA is minimised. For each size in ``min_class_sizes`` the
    classes of fewer prefixes are first merged into their nearest larger class
    (:func:`merge_small_classes`); the candidate that agrees best with the model on ``symbols`` is
    kept (within ``TIE`` of the best: the one with fewer states), on ``score_symbols`` if given.
    ``closed``: as in :func:`extract_dfa` (then a prefix past a step the model rejects has the
    all-reject signature, whatever the raw outputs after that step say).
    """
    if not min_class_sizes or any(int(m) < 1 for m in min_class_sizes):
        raise ValueError(f"min_class_sizes {min_class_sizes!r}: give one or more sizes >= 1")
    k_atoms = len(atoms)
    bits = valuation_bits(k_atoms)
    n_sym = 2**k_atoms
    rng = np.random.default_rng(seed)
    suffixes = _suffix_set(n_sym, rng)
    s_max = max(len(s) for s in suffixes)
    max_len = int(getattr(model.config, "max_len", 1 << 30))
    # unique training prefixes short enough for prefix + symbol + suffix to fit the model
    prefixes = sample_prefixes(symbols, max_len - s_max - 1, max_prefixes, rng)

    known: dict[bytes, np.ndarray] = {}  # signature per prefix: the class-size candidates share representatives

    def signatures(us: list[np.ndarray]) -> np.ndarray:
        keys = [u.astype(np.int16).tobytes() for u in us]
        new = list({k: u for k, u in zip(keys, us) if k not in known}.items())
        if new:
            fresh = [u for _, u in new]
            seqs = fresh + [np.concatenate([u, s]) for u in fresh for s in suffixes]
            acc = batch_accept(model, bits, seqs, threshold, closed=closed)
            head, rest = acc[:len(fresh)], acc[len(fresh):].reshape(len(fresh), len(suffixes))
            known.update(zip((k for k, _ in new), np.concatenate([head[:, None], rest], axis=1)))
        return np.stack([known[k] for k in keys])

    sig = signatures(prefixes)
    all_classes, all_cls = np.unique(sig, axis=0, return_inverse=True)
    score = symbols if score_symbols is None else score_symbols
    mask, accepted = _model_decisions(model, bits, score, threshold, closed)
    init_sig = signatures([np.array([v]) for v in range(n_sym)])  # where the empty prefix goes under each symbol

    def build(classes: np.ndarray, cls: np.ndarray, min_size: int) -> ExtractionResult:
        n_cls = len(classes)

        def nearest(rows: np.ndarray) -> np.ndarray:
            return (rows[:, None, :] != classes[None, :, :]).sum(-1).argmin(1)

        delta = np.zeros((n_cls + 1, n_sym), dtype=np.int64)
        delta[n_cls] = nearest(init_sig)
        rep_list: list[tuple[int, np.ndarray]] = []
        for c in range(n_cls):
            members = np.flatnonzero(cls == c)
            pick = members[np.argsort([len(prefixes[i]) for i in members], kind="stable")[:reps]]
            rep_list += [(c, prefixes[i]) for i in pick]
        ext = [np.append(u, v) for _, u in rep_list for v in range(n_sym)]
        tgt = nearest(signatures(ext)).reshape(len(rep_list), n_sym)
        votes = np.zeros((n_cls, n_sym, n_cls), dtype=np.int64)
        for (c, _), row in zip(rep_list, tgt):
            votes[c, np.arange(n_sym), row] += 1
        delta[:n_cls] = votes.argmax(-1)
        dfa = DFA(list(atoms), delta, n_cls, np.append(classes[:, 0], False), name)
        if closed:
            dfa = dfa.prefix_closed()
        agree = float((dfa.prefix_labels(score, "accept")[mask] == accepted).mean())
        return ExtractionResult(dfa.minimize(), n_cls, agree, {n_cls: agree}, min_size)

    results: list[ExtractionResult] = []
    for min_size in min_class_sizes:
        classes, cls = merge_small_classes(all_classes, all_cls.ravel(), min_size)
        if any(len(classes) == r.n_clusters for r in results):
            continue  # merging changed nothing (the class count decides: merges only remove classes)
        results.append(build(classes, cls, min_size))
    top = max(r.model_agreement for r in results)
    best = min((r for r in results if r.model_agreement >= top - TIE), key=lambda r: (r.dfa.n_states, r.min_class_size))
    best.candidates = {r.n_clusters: r.model_agreement for r in results}
    return best


def extract_best(model: TaskModel, atoms: list[str], symbols: np.ndarray, seed: int = 0,
                 name: str = "extracted", threshold: float = 0.5, closed: bool = False,
                 score_symbols: np.ndarray | None = None) -> tuple[ExtractionResult, dict[str, float]]:
    """Run both extractions (latent k-means, behaviour signature) and keep the one that agrees
    better with the model's own predictions on ``score_symbols`` (default ``symbols``; no ground
    truth involved); a prefix is accepted by the model when P(accept) > ``threshold`` (``closed``:
    its running minimum).

    Returns:
        (the chosen result, ``{"latent": agreement, "signature": agreement}`` with the model).
    """
    kw = {"seed": seed, "name": name, "threshold": threshold, "closed": closed, "score_symbols": score_symbols}
    lat = extract_dfa(model, atoms, symbols, **kw)
    sig = extract_dfa_signature(model, atoms, symbols, **kw)
    scores = {"latent": lat.model_agreement, "signature": sig.model_agreement}
    return (sig if sig.model_agreement > lat.model_agreement else lat), scores


def generalise_guards(dfa: DFA, symbols: np.ndarray, how: str = "tree", max_depth: int | None = None) -> DFA:
    """Re-decide the transitions that ``symbols`` (the training sequences) never take, by a
    per-state guard over the valuation bits.

    Used on a DFA extracted from a model (with the model's training sequences as ``symbols``) it replaces
    the model's guess for a never-seen (state, valuation) pair with a Boolean guard; used on the
    true DFA it gives the oracle-state ceiling of the ``novel`` variant
    (``experiments/automata/novel_ceiling.py``).

    A DFA from a temporal formula has guards that are Boolean formulas over the atoms, so a
    valuation never seen in a state should go where a small guard consistent with the seen ones
    sends it. Per state: if every seen valuation goes to one state, every unseen one does too;
    otherwise ``how`` decides: ``tree`` (CART grown until pure: a Boolean formula over the atoms),
    ``linear`` (nearly hard-margin multinomial logistic regression) or ``nn`` (the Hamming-nearest
    seen valuation, first on ties). States that no training sequence leaves keep their transitions.

    ``max_depth`` (``tree`` only): a guard may test at most this many atoms along any branch, and is
    used only where it explains every seen valuation of the state; elsewhere the unseen transitions
    keep what ``dfa`` had (an extracted DFA: the model's guess). ``None`` = grow until pure.
    """
    from sklearn.linear_model import LogisticRegression
    from sklearn.tree import DecisionTreeClassifier

    if how not in ("tree", "linear", "nn"):
        raise ValueError(f"unknown guard learner {how!r}; choose tree, linear or nn")
    if max_depth is not None and (how != "tree" or max_depth < 1):
        raise ValueError(f"max_depth {max_depth!r}: only for how='tree', and >= 1")

    bits = valuation_bits(dfa.n_atoms).astype(np.float64)
    seen = dfa.taken(symbols)
    delta = dfa.delta.copy()
    for q in np.flatnonzero(seen.any(1) & ~seen.all(1)):
        vs, unseen = np.flatnonzero(seen[q]), np.flatnonzero(~seen[q])
        targets = dfa.delta[q, vs]
        if len(np.unique(targets)) == 1:
            delta[q, unseen] = targets[0]
        elif how == "tree":
            tree = DecisionTreeClassifier(random_state=0, max_depth=max_depth).fit(bits[vs], targets)
            if max_depth is None or (tree.predict(bits[vs]) == targets).all():
                delta[q, unseen] = tree.predict(bits[unseen])
        elif how == "linear":
            delta[q, unseen] = LogisticRegression(C=100.0, max_iter=3000).fit(bits[vs], targets).predict(bits[unseen])
        else:
            dist = (bits[unseen][:, None, :] != bits[vs][None, :, :]).sum(-1)
            delta[q, unseen] = targets[dist.argmin(1)]
    return DFA(list(dfa.atoms), delta, dfa.initial, dfa.accepting.copy(), dfa.name, dfa.formula)
