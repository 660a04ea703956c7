"""The decision rules of a cell: thresholds, the prefix-closed liveness decision, the ``next``
learner's walk posterior and walk-prefix rule, and the sequence metrics every row is scored with."""

from __future__ import annotations

import numpy as np

from pipeline.automata import settings as S
from pipeline.core.errors import LatmosConfigError, require_real

__all__ = ["decision_threshold", "decision_rule", "POSITIVE_DECISION", "NEXT_DECISION", "next_decision_p", "next_posterior", "walk_prefixes", "prefix_closed",
           "sequence_metrics"]


def decision_threshold(protocol: str, objective: str = "accept", n_symbols: int | None = None,
                       settings: S.Settings | None = None) -> float:
    """The threshold of a cell's decision: 0.5 on P(accept) (paper protocol), ``positive_threshold``
    on the running minimum of P(accept) (positive, ``accept``), ``next_ratio`` / ``n_symbols`` on the
    running minimum of P(valuation | prefix) (positive, ``next``; without ``n_symbols``: the ratio
    itself). ``settings`` default: :class:`~pipeline.automata.settings.Settings` ()."""
    st = settings or S.Settings()
    if protocol != "positive":
        return 0.5
    if objective == "next":
        return st.next_ratio if n_symbols is None else st.next_ratio / n_symbols
    return st.positive_threshold


def decision_rule(protocol: str, objective: str, settings: S.Settings | None = None) -> str | None:
    """A positive-protocol cell's decision, as written into the cell (None on the paper protocol)."""
    st = settings or S.Settings()
    if protocol != "positive":
        return None
    if objective != "next":
        return f"running min of P(accept) > {st.positive_threshold}"
    k = st.next_prior_strength
    return (f"running min of |valuations| x P(valuation | prefix) > {st.next_ratio}, P = (training walks continuing "
            f"the prefix with it + {k:g} x model P) / (training walks continuing the prefix + {k:g}); "
            f"{S.POSITIVE_WALK_PREFIXES_LIVE}")


#: the decisions of the positive protocol's learners as written into their cells (default settings)
POSITIVE_DECISION = decision_rule("positive", "accept")
NEXT_DECISION = decision_rule("positive", "next")


def next_decision_p(p: np.ndarray, symbols: np.ndarray, walks: np.ndarray,
                    strength: float = S.NEXT_PRIOR_STRENGTH) -> tuple[np.ndarray, np.ndarray]:
    """The P a ``next`` cell decides on: the model's ``p`` updated with the training ``walks`` through
    each prefix (a prior of ``strength`` walks, :func:`next_posterior`), then 1 where the prefix
    starts a training walk (:data:`~pipeline.automata.settings.POSITIVE_WALK_PREFIXES_LIVE`).
    Returns it and that walk-prefix mask."""
    seen = walk_prefixes(symbols, walks)
    return np.where(seen, np.float32(1.0), next_posterior(p, symbols, walks, strength)), seen


def next_posterior(p: np.ndarray, symbols: np.ndarray, train_symbols: np.ndarray, strength: float) -> np.ndarray:
    """A ``next`` model's P(valuation_t | prefix) updated with the training walks through that prefix.

    The model's prediction is the prior, a Dirichlet of ``strength`` pseudo-walks; the evidence are
    the training walks (all of ``train_symbols``: the benchmark passes its training split, the walks
    held out for early stopping included) that pass through the same prefix u (the exact symbols):
    ``(c(u·v) + strength × p) / (n(u) + strength)``, with n(u) the walks that continue u and c(u·v)
    those that continue it with v. A prefix that no training walk continues keeps the model's ``p``;
    ``strength`` 0 reads the counts alone where there are any. The empty prefix is a prefix like any other. This
    is what a likelihood-trained model cannot do for itself when a state is rare: on a task where
    the walks leave their start state after one or two steps, that state's steps carry about 0.1 %
    of the next-valuation loss, and the model predicts the valuations that kill it about as likely
    as anywhere else — while the training walks through the short prefixes, each continued dozens
    of times, never show them.

    Args:
        p: ``[N, T]`` model probabilities of the sequences' own valuations (:func:`predict_proba`).
        symbols: ``[N, T]`` the sequences' valuation ids, ``-1`` padded on the right.
        train_symbols: ``[M, T']`` the training walks' valuation ids, ``-1`` padded on the right.
        strength: the prior's weight in walks (≥ 0).

    Returns:
        ``[N, T]`` float32, 0 on padding.
    """
    require_real("strength", strength, low=0.0, strict=False)
    p, symbols, train_symbols = np.asarray(p), np.asarray(symbols), np.asarray(train_symbols)
    if symbols.ndim != 2 or train_symbols.ndim != 2 or p.shape != symbols.shape:
        raise LatmosConfigError(f"next_posterior: p {p.shape} and symbols {symbols.shape} must be the same [N, T], "
                                f"train_symbols 2-D (got {train_symbols.shape})")
    mask, n, c = _walk_counts("next_posterior", symbols, train_symbols)
    if not mask.any():
        return np.zeros(p.shape, dtype=np.float32)
    n_u, c_uv = n[mask], c[mask]  # training walks that continue prefix u, and those that continue it with this valuation
    pm = p[mask].astype(np.float64)
    out = np.zeros(p.shape, dtype=np.float32)
    with np.errstate(invalid="ignore", divide="ignore"):
        out[mask] = np.where(n_u > 0, (c_uv + strength * pm) / (n_u + strength), pm)
    return out


def walk_prefixes(symbols: np.ndarray, train_symbols: np.ndarray) -> np.ndarray:
    """Which steps of ``symbols`` end a prefix of a training walk: ``[N, T]`` bool, True at step t iff
    ``symbols[i, :t + 1]`` (the exact valuations) starts some row of ``train_symbols``.

    In the positive protocol every training walk is an accepted trace, so each of its prefixes is
    live for certain: the ``next`` learner's decision calls such a step live whatever its P says.
    That raises P only at live steps; a sequence it changes had a live step rejected, so it was
    wrong already, and sequence accuracy never falls by it (step accuracy can, at a later dead step
    that the running minimum no longer rejects).

    Args:
        symbols: ``[N, T]`` valuation ids, ``-1`` padded on the right.
        train_symbols: ``[M, T']`` the training walks' ids, ``-1`` padded on the right.
    """
    symbols, train_symbols = np.asarray(symbols), np.asarray(train_symbols)
    if symbols.ndim != 2 or train_symbols.ndim != 2:
        raise LatmosConfigError(f"walk_prefixes: symbols {symbols.shape} and train_symbols {train_symbols.shape} must be 2-D")
    mask, _, c = _walk_counts("walk_prefixes", symbols, train_symbols)
    return (c > 0) & mask


def _walk_counts(caller: str, symbols: np.ndarray, train_symbols: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For 2-D ``symbols`` and ``train_symbols`` (``-1`` right-padded): the real-step mask of
    ``symbols``, and for each step t the training walks that continue ``symbols[i, :t]`` (``n``) and
    those that continue it with ``symbols[i, t]`` (``c``; :func:`pipeline.job.augment.continuation_counts`).
    Padding errors name ``caller`` and its argument; all-padding ``symbols`` give zero counts."""
    from pipeline.core.negatives import continuation_counts

    for name, sym in (("symbols", symbols), ("train_symbols", train_symbols)):
        if ((sym[:, 1:] >= 0) & (sym[:, :-1] < 0)).any():
            raise LatmosConfigError(f"{caller}: {name} has -1 padding before a valuation (pad on the right only)")
    mask = symbols >= 0
    if not mask.any():
        zero = np.zeros(symbols.shape, dtype=np.int64)
        return mask, zero, zero
    n_values = int(max(symbols.max(), train_symbols.max(initial=-1))) + 1
    n, c = continuation_counts(symbols, n_values, within=train_symbols, values=symbols)
    return mask, n, c


def prefix_closed(p: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Running minimum of ``p`` along each sequence (padding ignored): the decision rule for
    liveness, which is prefix-closed — once no completion is possible, none ever is again, so a
    prefix is live only if every one of its prefixes was judged live."""
    return np.minimum.accumulate(np.where(np.asarray(mask, bool), p, 1.0), axis=1) * mask


def sequence_metrics(pred: np.ndarray, labels: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """Sequence-level accuracy (every prefix right) and step accuracy of boolean predictions."""
    pred = np.asarray(pred, dtype=bool)
    lab = np.asarray(labels) > 0.5
    mask = np.asarray(mask, dtype=bool)
    right = (pred == lab) | ~mask
    n_steps = max(1, int(mask.sum()))
    valid_rows = mask.any(1)
    return {"accuracy": float(right.all(1)[valid_rows].mean()) if valid_rows.any() else 0.0,
            "step_accuracy": float(((pred == lab) & mask).sum() / n_steps)}
