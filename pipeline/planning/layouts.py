"""Layout identity and layout-disjoint seed sets for DoorKey.

A seed fixes a layout (walls, door, key, goal: :func:`~pipeline.planning.env.layout_key`) and a start.
Different seeds often share a layout — MiniGrid-DoorKey-8x8 has only 300 of them — so a held-out
*seed* is not a held-out *layout*. Evaluation is layout-disjoint from training by default
(:func:`check_disjoint` refuses overlap), and the project's protocol (:func:`protocol_seeds`) fixes
three disjoint sets: training layouts from seed 0 on, tuning layouts among seeds 5000-5049 and
held-out layouts from seed 10000 on, one seed per distinct layout.
"""

from __future__ import annotations

from collections.abc import Collection, Iterable, Sequence

from pipeline.core.errors import LatmosConfigError
from pipeline.planning.env import load_layout, make_env

__all__ = ["LayoutOverlapError", "layout_keys", "distinct_seeds", "draw_distinct_seeds", "check_disjoint",
           "protocol_seeds", "TRAIN_FROM", "TUNE_SEEDS", "HELDOUT_FROM", "OVERLAP_FLAG"]

TRAIN_FROM, HELDOUT_FROM = 0, 10000
TUNE_SEEDS = range(5000, 5050)
OVERLAP_FLAG = "--allow-layout-overlap"


class LayoutOverlapError(LatmosConfigError):
    """Evaluation layouts that are training layouts (refused unless allowed)."""


def layout_keys(env_id: str, seeds: Iterable[int]) -> dict[int, str]:
    """``{seed: layout key}`` for ``seeds`` of ``env_id`` (one env, reset per seed)."""
    env = make_env(env_id)
    return {int(s): load_layout(env_id, int(s), env).key for s in seeds}


def distinct_seeds(env_id: str, seeds: Sequence[int], n: int | None = None,
                   exclude: Collection[str] = ()) -> list[int]:
    """The first seed of each distinct layout among ``seeds`` (in their order) whose layout is not in
    ``exclude``, at most ``n`` of them; a one-line error if fewer than ``n`` exist."""
    out, seen = [], set(exclude)
    env = make_env(env_id)
    for s in seeds:
        key = load_layout(env_id, int(s), env).key
        if key in seen:
            continue
        seen.add(key)
        out.append(int(s))
        if n is not None and len(out) >= n:
            break
    if n is not None and len(out) < n:
        raise LatmosConfigError(f"{env_id}: only {len(out)} distinct layouts (excluding {len(exclude)}) among "
                                f"{len(seeds)} seeds, {n} asked for")
    return out


def draw_distinct_seeds(env_id: str, n: int, start: int, exclude: Collection[str] = (),
                        max_seeds: int = 100_000) -> list[int]:
    """Seeds ``start, start + 1, …`` drawn until ``n`` distinct layouts not in ``exclude`` are found
    (one seed each); a one-line error when ``max_seeds`` seeds do not hold that many."""
    return distinct_seeds(env_id, range(int(start), int(start) + int(max_seeds)), n, exclude)


def check_disjoint(eval_keys: dict[int, str], train_keys: Collection[str], allow: bool = False) -> list[int]:
    """The evaluation seeds whose layout is a training layout; raises :class:`LayoutOverlapError`
    (naming the count and :data:`OVERLAP_FLAG`) unless ``allow``."""
    train = set(train_keys)
    shared = [s for s, k in eval_keys.items() if k in train]
    if shared and not allow:
        n_layouts = len({eval_keys[s] for s in shared})
        raise LayoutOverlapError(
            f"{len(shared)} of the {len(eval_keys)} evaluation seeds ({n_layouts} layouts, e.g. seed {shared[0]}) "
            f"have a training layout of the model; pass {OVERLAP_FLAG} to evaluate them anyway")
    return shared


def protocol_seeds(env_id: str, n_train: int = 36, n_heldout: int = 200) -> dict[str, list[int]]:
    """The project's three layout-disjoint seed sets (fixed before any result was looked at).

    ``train``: the first ``n_train`` distinct layouts from seed :data:`TRAIN_FROM`; ``tune``: the
    distinct layouts of seeds :data:`TUNE_SEEDS` that are not training layouts; ``heldout``: the first
    ``n_heldout`` distinct layouts from :data:`HELDOUT_FROM` that are neither training layouts nor
    layouts of :data:`TUNE_SEEDS` — on the command line ``plan eval --seeds 10000-19999 --layouts 200
    --exclude-seeds 5000-5049`` with the trained model.
    """
    train = draw_distinct_seeds(env_id, n_train, TRAIN_FROM)
    train_keys = set(layout_keys(env_id, train).values())
    tune = distinct_seeds(env_id, list(TUNE_SEEDS), exclude=train_keys)
    tune_keys = set(layout_keys(env_id, TUNE_SEEDS).values())
    heldout = draw_distinct_seeds(env_id, n_heldout, HELDOUT_FROM, train_keys | tune_keys)
    return {"train": train, "tune": tune, "heldout": heldout}
