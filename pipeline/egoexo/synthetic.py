"""The embedded default data set: a small synthetic Ego-Exo4D world in the exact real on-disk layout.

:func:`generate_world` writes, under ``out``, what ``egoexo -o ROOT --parts metadata annotations
features/omnivore_video --benchmarks keystep`` would give for a handful of procedural scenarios::

    takes.json                                          every take (train, val and test)
    annotations/splits.json                             split_to_take_uids, take_uid_to_split, take_uid_to_benchmark
    annotations/keystep_{train,val}.json                annotations (by take_uid), taxonomy, vocabulary
    annotations/keystep_benchmark/keystep_segment_{train,val,test_unannotated}.json
    annotations/keystep_benchmark/label_mapping.csv     steps with >= ``benchmark_min_instances`` instances
    features/omnivore_video/<take_uid>_aria0X_rgb.pt     float32 [N, 1536] Omnivore-style windows
    features/omnivore_video/<take_uid>_cam01_0.pt        a few exo files (readers must ignore them)
    features/omnivore_video/config.yaml                  a stray non-.pt file (as in the real part)
    synth_world.json                                     ground truth of the generator (not a real file)

It is deterministic from the seed: the same ``(seed, config)`` gives byte-identical files.

The world
---------
Four scenarios (``SCENARIOS``), each a task graph: a partial order over its steps given by
``after`` precedence constraints (a step may start only after every listed step that occurs in
the take, transitively), with essential steps (always present) and optional ones (present with
probability ``p``; ``is_essential`` false). A take's order is a uniformly random topological
order of its included steps, so takes of one scenario differ in order and length.

* ``Cooking an Omelet`` (Cooking) - crack / salt / whisk the eggs and heat the pan in parallel,
  pour, optional vegetables, fold, season with pepper, plate; a rare "Clean the spill".
* ``Making Chai Tea`` (Cooking) - fill kettle, boil, add tea leaves, optional crushing of spices,
  add spices, milk, sugar, strain.
* ``Covid-19 Rapid Antigen Test`` (Health) - unbox, read the instructions, lay out the cassette,
  open swab, swab, stir in the buffer tube, add drops, optional timer, read the result.
* ``Fix a Flat Tire`` (Bike Repair) - loosen axle nuts, remove wheel, deflate, lever tire off,
  replace tube, seat tire, inflate and mount (either order), tighten nuts, optional spin test; a
  val-only "Check the brake pads" (one val take, absent from train).

Shared steps: "Wash hands" (all four, at different places) and "Throw away the trash" (omelet,
tea, covid) keep one ``step_unique_id`` with different scenario-local ``step_id``.

Confusable clusters (near-identical prototypes, different places in the procedure, so a
single-segment classifier is at chance between members and the sequence context decides):

* ``sprinkle``: "Add salt to the eggs" (omelet, early) / "Season with black pepper" (omelet, late)
  / "Add sugar" (tea, late)
* ``spoon``: "Add tea leaves" (tea, after boiling) / "Add spices" (tea, after the tea leaves)
* ``read``: "Read the instructions" (covid, early) / "Read the test result" (covid, last)
* ``handheld``: "Open the swab package" (covid, before swabbing) / "Set a timer" (covid, optional,
  after the drops)
* ``wrench``: "Loosen the axle nuts" (bike, first) / "Tighten the axle nuts" (bike, late)
* ``valve``: "Deflate the tire" (bike, after removing the wheel) / "Inflate the tire" (bike, late)

About a third of all segments (0.33 in the default) belong to a confusable cluster.

Noise model (all in the 1536-d Omnivore space; norms are of the vector, per-dimension std is
norm / sqrt(1536))::

    window(t) = sum_k overlap_k(t) * (proto[step_k] + instance_k) + overlap_bg(t) * (background + instance_bg)
                + style[take] + drift[take](t) + noise(t)

* ``proto[step] = mean + U z_step``: a shared mean (``mean_norm``) plus a rank-``proto_rank``
  deviation (``proto_norm``); twins of a cluster are ``proto[first] + delta`` with ``|delta| =
  confusable_delta`` in a random direction (near-identical). The background (gaps, lead-in, tail)
  is one more prototype.
* ``instance_k``: per-segment variation of how a step is done, in the prototype subspace
  (``instance_norm``) plus isotropic (``instance_iso_norm``); this is what makes distinct steps
  overlap somewhat.
* ``style[take]``: per-take offset (camera, lighting, person): low-rank (``style_norm``) plus
  isotropic (``style_iso_norm``).
* ``drift[take](t)``: smooth temporal drift, a sum of slow sinusoids in a rank-4 subspace
  (``drift_norm``).
* ``noise(t)``: i.i.d. isotropic per-window noise (``window_noise_norm``).
* ``overlap_k(t)``: the fraction of window ``t`` (32 frames) covered by segment ``k``, so boundary
  windows blend neighbours as a real 32-frame window does.

Windows follow Ego-Exo4D's Omnivore extraction: 32 frames at stride 16 on a 30 fps clock, the
last window back-padded to end at the video end, ``N = _num_fvs(F)`` rows for ``F =
round(duration_sec * 30)`` frames.

Segments: durations per step (a median per step, log-normal per instance, clipped to
``[min_segment_sec, max_segment_sec]``, i.e. a few s to 40 s), mostly contiguous (next start =
end + 0.0003 s, as in the real files) with occasional gaps (``gap_prob``) filled with background,
a lead-in before the first step and a tail after the last.

Edge cases (``config.edge_cases``; the uids are in :class:`WorldSummary` ``edge_cases``):
``no_feature_file`` (an annotated train take without a .pt), ``segment_past_feature_end`` (a val
take whose last segment ends 2.5 s past the video/feature end), ``short_segment`` (a train
segment of 0.6 s), ``rank3_tensor`` (a train take saved as [N, 1, 1536]), ``unsorted_segments``
(a val take whose segments are listed out of time order), ``val_only_step`` (the val take with
"Check the brake pads"), ``exo_files`` (takes that also have ``<uid>_cam01_0.pt``), and the stray
``config.yaml``.

Benchmark files: ``label_mapping.csv`` keeps steps with at least ``benchmark_min_instances``
instances over the raw train+val annotations (the real cutoff of 20, scaled to this size),
``label_id`` 0..K-1 in order of first appearance in the train annotations; the benchmark segment
files hold the raw segments of train / val whose step is in the mapping (others dropped) with
``ego_segment_name`` ``<split>/<take_name>/start<s>_end<e>_aria0X_214-1.mp4``; the test file
holds the segments of the test takes without labels. Test takes have features and benchmark
segments but no raw key-step annotations (as in the real release).

This module depends only on numpy, torch and :mod:`pipeline.core.io`; it does not import the CLI.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import re
import time
import uuid
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.core.io import atomic_path, atomic_write_json, atomic_write_text

__all__ = ["StepDef", "ScenarioDef", "SCENARIOS", "SynthConfig", "WorldSummary", "PlannedSegment", "PlannedTake",
           "World", "build_world", "generate_world", "render_take_features", "num_feature_windows",
           "is_valid_order", "confusable_clusters", "scenario_by_name"]

FPS, WINDOW, STRIDE, DIM = 30.0, 32, 16, 1536
UUID_RE = re.compile(r"^[0-9a-f]{8}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{4}-[0-9a-f]{12}$")


# -- the task graphs ---------------------------------------------------------------------------

@dataclass(frozen=True)
class StepDef:
    """One step of a scenario's task graph.

    ``key`` is scenario-local; ``uid`` the global ``step_unique_id``; ``local_id`` the taxonomy
    ``id`` (``step_id``); ``p`` the inclusion probability (1.0 = essential); ``after`` the keys of
    steps that must come first when present; ``dur`` the median duration (s); ``cluster`` the
    confusable cluster name; ``val_only`` a step that occurs in exactly one val take.
    """

    key: str
    name: str
    uid: int
    local_id: int
    group: str
    p: float = 1.0
    after: tuple[str, ...] = ()
    dur: float = 8.0
    cluster: str | None = None
    val_only: bool = False
    description: str = ""

    @property
    def is_essential(self) -> bool:
        return self.p >= 1.0


@dataclass(frozen=True)
class ScenarioDef:
    """A scenario: ``name`` (taxonomy key and ``scenario`` field), ``short`` (take names),
    ``parent_task_name`` / ``parent_task_id`` / ``task_id`` (takes.json) and its steps."""

    name: str
    short: str
    parent_task_name: str
    parent_task_id: int
    task_id: int
    groups: tuple[str, ...]
    steps: tuple[StepDef, ...]

    def step(self, key: str) -> StepDef:
        return next(s for s in self.steps if s.key == key)

    def by_uid(self) -> dict[int, StepDef]:
        return {s.uid: s for s in self.steps}

    def ancestors(self) -> dict[str, set[str]]:
        """Transitive closure of ``after``: every step that must precede each step (when present)."""
        direct = {s.key: set(s.after) for s in self.steps}
        out: dict[str, set[str]] = {}

        def visit(k: str) -> set[str]:
            if k not in out:
                acc: set[str] = set()
                for a in direct[k]:
                    acc |= {a} | visit(a)
                out[k] = acc
            return out[k]

        for k in direct:
            visit(k)
        return out


WASH_HANDS, TRASH = 1043, 1092

SCENARIOS: tuple[ScenarioDef, ...] = (
    ScenarioDef("Cooking an Omelet", "cooking", "Cooking", 1000, 1003, ("Preparation", "Cooking", "Finishing"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 11, "Preparation", 0.6, (), 6.0),
        StepDef("crack", "Crack eggs into a bowl", 1502, 12, "Preparation", 1.0, ("wash",), 9.0),
        StepDef("salt", "Add salt to the eggs", 1587, 13, "Preparation", 1.0, ("crack",), 4.0, "sprinkle"),
        StepDef("whisk", "Whisk the eggs", 1519, 14, "Preparation", 1.0, ("salt",), 14.0),
        StepDef("heat", "Heat oil in the pan", 1534, 15, "Cooking", 1.0, ("wash",), 12.0),
        StepDef("pour", "Pour the eggs into the pan", 1540, 16, "Cooking", 1.0, ("whisk", "heat"), 5.0),
        StepDef("veg", "Add chopped vegetables", 1548, 17, "Cooking", 0.5, ("pour",), 8.0),
        StepDef("fold", "Fold the omelet", 1553, 18, "Cooking", 1.0, ("pour", "veg"), 7.0),
        StepDef("pepper", "Season with black pepper", 1588, 19, "Finishing", 1.0, ("fold",), 4.0, "sprinkle"),
        StepDef("plate", "Plate the omelet", 1557, 20, "Finishing", 1.0, ("pepper",), 6.0),
        StepDef("spill", "Clean the spill", 1566, 21, "Finishing", 0.05, ("crack",), 10.0),
        StepDef("trash", "Throw away the trash", TRASH, 22, "Finishing", 0.5, ("crack",), 5.0),
    )),
    ScenarioDef("Making Chai Tea", "cooking", "Cooking", 1000, 1008, ("Preparation", "Brewing"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 31, "Preparation", 0.5, (), 6.0),
        StepDef("fill", "Fill the kettle with water", 1602, 32, "Preparation", 1.0, ("wash",), 7.0),
        StepDef("boil", "Boil the water", 1605, 33, "Brewing", 1.0, ("fill",), 20.0),
        StepDef("leaves", "Add tea leaves", 1611, 34, "Brewing", 1.0, ("boil",), 4.0, "spoon"),
        StepDef("crush", "Crush cardamom and ginger", 1617, 35, "Preparation", 0.5, ("wash",), 9.0),
        StepDef("spices", "Add spices", 1620, 36, "Brewing", 1.0, ("leaves", "crush"), 4.0, "spoon"),
        StepDef("milk", "Add milk", 1624, 37, "Brewing", 1.0, ("spices",), 5.0),
        StepDef("sugar", "Add sugar", 1629, 38, "Brewing", 1.0, ("milk",), 4.0, "sprinkle"),
        StepDef("strain", "Strain the tea into a cup", 1633, 39, "Brewing", 1.0, ("sugar",), 8.0),
        StepDef("trash", "Throw away the trash", TRASH, 40, "Brewing", 0.4, ("strain",), 5.0),
    )),
    ScenarioDef("Covid-19 Rapid Antigen Test", "covid", "Health", 2000, 2001, ("Preparation", "Testing", "Result"), (
        StepDef("wash", "Wash hands", WASH_HANDS, 51, "Preparation", 0.7, (), 6.0),
        StepDef("unbox", "Unbox the test kit", 843, 52, "Preparation", 1.0, ("wash",), 10.0),
        StepDef("instr", "Read the instructions", 824, 53, "Preparation", 1.0, ("unbox",), 18.0, "read"),
        StepDef("cassette", "Place the test cassette on the table", 829, 54, "Preparation", 1.0, ("unbox",), 3.0),
        StepDef("swabpkg", "Open the swab package", 835, 55, "Testing", 1.0, ("instr",), 4.0, "handheld"),
        StepDef("swab", "Swab both nostrils", 838, 56, "Testing", 1.0, ("swabpkg",), 15.0),
        StepDef("stir", "Stir the swab in the buffer tube", 840, 57, "Testing", 1.0, ("swab",), 12.0),
        StepDef("drops", "Add drops to the test cassette", 846, 58, "Testing", 1.0, ("stir", "cassette"), 6.0),
        StepDef("timer", "Set a timer", 851, 59, "Result", 0.5, ("drops",), 4.0, "handheld"),
        StepDef("result", "Read the test result", 855, 60, "Result", 1.0, ("drops", "timer"), 8.0, "read"),
        StepDef("trash", "Throw away the trash", TRASH, 61, "Result", 0.6, ("result",), 5.0),
    )),
    ScenarioDef("Fix a Flat Tire", "bike", "Bike Repair", 4000, 4002, ("Removal", "Repair", "Installation"), (
        StepDef("loosen", "Loosen the axle nuts", 2020, 71, "Removal", 1.0, (), 8.0, "wrench"),
        StepDef("remove", "Remove the wheel", 2024, 72, "Removal", 1.0, ("loosen",), 10.0),
        StepDef("deflate", "Deflate the tire", 2028, 73, "Repair", 1.0, ("remove",), 6.0, "valve"),
        StepDef("lever", "Lever the tire off the rim", 2031, 74, "Repair", 1.0, ("deflate",), 16.0),
        StepDef("tube", "Replace the inner tube", 2036, 75, "Repair", 1.0, ("lever",), 20.0),
        StepDef("seat", "Seat the tire on the rim", 2040, 76, "Repair", 1.0, ("tube",), 14.0),
        StepDef("inflate", "Inflate the tire", 2044, 77, "Installation", 1.0, ("seat",), 12.0, "valve"),
        StepDef("mount", "Mount the wheel", 2048, 78, "Installation", 1.0, ("seat",), 10.0),
        StepDef("tighten", "Tighten the axle nuts", 2052, 79, "Installation", 1.0, ("mount",), 8.0, "wrench"),
        StepDef("spin", "Spin the wheel to check", 2061, 80, "Installation", 0.6, ("tighten", "inflate"), 5.0),
        StepDef("brakes", "Check the brake pads", 2057, 81, "Installation", 0.0, ("tighten",), 7.0, val_only=True),
        StepDef("wash", "Wash hands", WASH_HANDS, 82, "Installation", 0.4, ("tighten", "inflate", "spin", "brakes"),
                6.0),
    )),
)


def scenario_by_name(name: str) -> ScenarioDef:
    return next(s for s in SCENARIOS if s.name == name)


def confusable_clusters(scenarios: tuple[ScenarioDef, ...] = SCENARIOS) -> dict[str, list[int]]:
    """``{cluster: [step_unique_id, ...]}`` of the visually confusable steps."""
    out: dict[str, list[int]] = {}
    for sc in scenarios:
        for s in sc.steps:
            if s.cluster and s.uid not in out.setdefault(s.cluster, []):
                out[s.cluster].append(s.uid)
    return out


def is_valid_order(scenario: ScenarioDef | str, step_uids: list[int], complete: bool = False) -> bool:
    """Whether ``step_uids`` (in time order) respects the scenario's task graph.

    Every step must belong to the scenario, occur at most once, and come after every present
    ancestor; a prefix of a valid take is valid. With ``complete`` every essential step must be
    present (the val-only step counts as optional).
    """
    sc = scenario_by_name(scenario) if isinstance(scenario, str) else scenario
    by_uid = sc.by_uid()
    if len(set(step_uids)) != len(step_uids) or any(u not in by_uid for u in step_uids):
        return False
    keys = [by_uid[u].key for u in step_uids]
    anc = sc.ancestors()
    pos = {k: i for i, k in enumerate(keys)}
    for i, k in enumerate(keys):
        if any(pos.get(a, -1) > i for a in anc[k]):
            return False
    if complete and any(s.is_essential and s.key not in pos for s in sc.steps):
        return False
    return True


# -- configuration and results -----------------------------------------------------------------

@dataclass
class SynthConfig:
    """Sizes and noise levels of the synthetic world (defaults = the embedded default)."""

    takes_per_scenario: int = 100
    split_fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)  # train, val, test
    dim: int = DIM
    proto_rank: int = 24
    mean_norm: float = 20.0
    proto_norm: float = 12.0
    background_norm: float = 10.0
    confusable_delta: float = 0.05
    instance_norm: float = 10.0
    instance_iso_norm: float = 2.0
    style_norm: float = 4.0
    style_iso_norm: float = 3.0
    drift_norm: float = 2.0
    window_noise_norm: float = 8.0
    exo_extra_style_norm: float = 8.0
    duration_scale: float = 0.65
    duration_sigma: float = 0.5
    take_speed_sigma: float = 0.2
    min_segment_sec: float = 1.5
    max_segment_sec: float = 40.0
    gap_prob: float = 0.25
    gap_sec: tuple[float, float] = (0.5, 6.0)
    lead_in_sec: tuple[float, float] = (0.5, 5.0)
    tail_sec: tuple[float, float] = (1.0, 8.0)
    benchmark_min_instances: int = 8
    num_exo_files: int = 2
    rank3_takes: int = 1
    edge_cases: bool = True
    universities: tuple[str, ...] = ("synthuni", "mocktech")


@dataclass
class WorldSummary:
    """What :func:`generate_world` wrote."""

    root: str
    seed: int
    num_takes: int
    takes_by_split: dict[str, int]
    annotated_takes: int
    segments_by_split: dict[str, int]
    num_steps: int
    steps_by_split: dict[str, int]
    num_feature_files: int
    num_windows: int
    benchmark_labels: int
    benchmark_segments: dict[str, int]
    confusable_clusters: dict[str, list[int]]
    shared_steps: list[int]
    confusable_fraction: float
    edge_cases: dict[str, Any]
    bytes_written: int = 0
    seconds: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class PlannedSegment:
    start_time: float
    end_time: float
    step: StepDef


@dataclass
class PlannedTake:
    index: int
    take_uid: str
    take_name: str
    scenario: ScenarioDef
    split: str
    university: str
    participant: int
    aria: str
    exo_cams: tuple[str, ...]
    frames: int
    segments: list[PlannedSegment] = field(default_factory=list)
    lead_in: float = 0.0
    has_features: bool = True
    rank3: bool = False
    exo_file: bool = False
    unsorted: bool = False
    clip_uids: dict[str, str] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_sec(self) -> float:
        return self.frames / FPS


@dataclass
class World:
    """The in-memory world: prototypes (``[num_steps, dim]``, rows in ``step_uids`` order), the
    background prototype, the takes' plans, and the shared random subspaces used for rendering."""

    seed: int
    config: SynthConfig
    step_uids: list[int]
    prototypes: np.ndarray
    background: np.ndarray
    takes: list[PlannedTake]
    bases: dict[str, np.ndarray]
    edge_cases: dict[str, Any]

    def prototype(self, uid: int) -> np.ndarray:
        return self.prototypes[self.step_uids.index(uid)]


# -- planning ----------------------------------------------------------------------------------

def num_feature_windows(frames: int, window: int = WINDOW, stride: int = STRIDE) -> int:
    """Rows of an Omnivore feature file for ``frames`` frames (Ego4D's ``_num_fvs``)."""
    if frames < window:
        return 1
    n = (frames - window) // stride + 1
    return n + (1 if (frames - window) % stride else 0)


def _window_starts(frames: int) -> np.ndarray:
    n = num_feature_windows(frames)
    starts = np.arange(n, dtype=np.float64) * STRIDE / FPS
    if frames >= WINDOW:
        starts[-1] = (frames - WINDOW) / FPS
    else:
        starts[-1] = 0.0
    return starts


def _blas_single_thread():
    """Small matrix products are much faster on one BLAS thread (and do not fight the other jobs)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - threadpoolctl comes with scikit-learn
        return contextlib.nullcontext()
    return threadpool_limits(1, user_api="blas")


def _uuid(rng: np.random.Generator) -> str:
    return str(uuid.UUID(bytes=rng.bytes(16), version=4))


def _unit(rng: np.random.Generator, dim: int) -> np.ndarray:
    v = rng.standard_normal(dim)
    return v / np.linalg.norm(v)


def _orthonormal(rng: np.random.Generator, dim: int, rank: int) -> np.ndarray:
    q, _ = np.linalg.qr(rng.standard_normal((dim, rank)))
    return q


def _random_topo_order(rng: np.random.Generator, sc: ScenarioDef, included: list[str]) -> list[str]:
    anc = sc.ancestors()
    inc = set(included)
    placed: list[str] = []
    remaining = [k for k in (s.key for s in sc.steps) if k in inc]
    while remaining:
        ready = [k for k in remaining if not ((anc[k] & inc) - set(placed))]
        k = ready[int(rng.integers(len(ready)))]
        placed.append(k)
        remaining.remove(k)
    return placed


def _prototypes(rng: np.random.Generator, cfg: SynthConfig, scenarios: tuple[ScenarioDef, ...]):
    dim = cfg.dim
    basis = _orthonormal(rng, dim, cfg.proto_rank)
    mean = np.abs(rng.standard_normal(dim)) * 0.5 + rng.standard_normal(dim) * 0.5
    mean *= cfg.mean_norm / np.linalg.norm(mean)
    uids: list[int] = []
    for sc in scenarios:
        for s in sc.steps:
            if s.uid not in uids:
                uids.append(s.uid)
    cluster_of = {s.uid: s.cluster for sc in scenarios for s in sc.steps}
    protos = np.zeros((len(uids), dim))
    base: dict[str, np.ndarray] = {}
    for i, u in enumerate(uids):
        z = rng.standard_normal(cfg.proto_rank)
        dev = basis @ (z / np.linalg.norm(z) * cfg.proto_norm)
        delta = _unit(rng, dim) * cfg.confusable_delta
        c = cluster_of[u]
        if c is None:
            protos[i] = mean + dev
        elif c not in base:
            base[c] = mean + dev
            protos[i] = base[c]
        else:
            protos[i] = base[c] + delta
    z = rng.standard_normal(cfg.proto_rank)
    background = mean + basis @ (z / np.linalg.norm(z) * cfg.background_norm)
    return uids, protos, background, basis


def build_world(seed: int = 0, config: SynthConfig | None = None) -> World:
    """Plan the world in memory (prototypes, takes, segments, edge cases); no files written."""
    cfg = config or SynthConfig()
    if cfg.takes_per_scenario < 5:
        raise ValueError("takes_per_scenario must be >= 5 (train, val and test takes per scenario)")
    rng = np.random.default_rng([seed, 1])
    with _blas_single_thread():
        uids, protos, background, basis = _prototypes(rng, cfg, SCENARIOS)
        bases = {"proto": basis, "style": _orthonormal(rng, cfg.dim, 8), "drift": _orthonormal(rng, cfg.dim, 4)}

    prng = np.random.default_rng([seed, 2])
    takes: list[PlannedTake] = []
    fr = np.asarray(cfg.split_fractions, dtype=float)
    fr = fr / fr.sum()
    last_participant: dict[str, int] = {}  # participants numbered per take-name family (two cooking scenarios)
    for si, sc in enumerate(SCENARIOS):
        n = cfg.takes_per_scenario
        n_val = max(1, int(round(n * fr[1])))
        n_test = max(1, int(round(n * fr[2])))
        n_train = n - n_val - n_test
        split_of = np.array(["train"] * n_train + ["val"] * n_val + ["test"] * n_test)
        split_of = split_of[prng.permutation(n)]
        participant, take_no = last_participant.get(sc.short, 0), 0
        uni = cfg.universities[0]
        per_participant = 0
        for ti in range(n):
            if take_no >= per_participant:  # a new participant does 2-5 takes
                participant += 1
                take_no = 0
                per_participant = int(prng.integers(2, 6))
                uni = cfg.universities[int(prng.integers(len(cfg.universities)))]
            take_no += 1
            aria = "aria01" if uni == cfg.universities[0] else "aria02"
            exo = tuple(f"cam0{c}" for c in range(1, 2 + int(prng.integers(2, 4))))
            t = PlannedTake(len(takes), _uuid(prng), f"{uni}_{sc.short}_{participant:02d}_{take_no}", sc,
                            str(split_of[ti]), uni, si * 100 + participant, aria, exo, 0)
            t.clip_uids = {cam: _uuid(prng) for cam in (aria, *exo)}
            t.extra = {"participant_uid": 300 + si * 100 + participant, "physical_setting_uid": _uuid(prng),
                       "annotation_uid": _uuid(prng), "annotator_id": int(prng.integers(1000, 1100)),
                       "response_time": int(1695000000 + prng.integers(0, 3_000_000)),
                       "job_id": int(prng.integers(2000, 3000)), "response_id": int(prng.integers(3000, 9000)),
                       "timesync_start_idx": int(prng.integers(50, 600)), "speed": float(
                           np.exp(prng.normal(0.0, cfg.take_speed_sigma)))}
            takes.append(t)
        last_participant[sc.short] = participant

    # step selection and order
    for t in takes:
        sc = t.scenario
        inc = [s.key for s in sc.steps if not s.val_only and (s.p >= 1.0 or prng.random() < s.p)]
        t.extra["order"] = _random_topo_order(prng, sc, inc)

    edge: dict[str, Any] = {}
    by_split = {sp: [t for t in takes if t.split == sp] for sp in ("train", "val", "test")}
    if cfg.edge_cases:
        bike_val = [t for t in by_split["val"] if any(s.val_only for s in t.scenario.steps)]
        if bike_val:
            t = bike_val[0]
            inc = t.extra["order"] + ["brakes"]
            t.extra["order"] = _random_topo_order(prng, t.scenario, inc)
            edge["val_only_step"] = {"take_uid": t.take_uid, "step_unique_id": t.scenario.step("brakes").uid}

    # timing
    for t in takes:
        speed = t.extra.pop("speed")
        tcur = float(prng.uniform(*cfg.lead_in_sec))
        t.lead_in = tcur
        for k in t.extra.pop("order"):
            st = t.scenario.step(k)
            d = st.dur * cfg.duration_scale * speed * float(np.exp(prng.normal(0.0, cfg.duration_sigma)))
            d = float(np.clip(d, cfg.min_segment_sec, cfg.max_segment_sec))
            s0 = round(tcur, 5)
            s1 = round(tcur + d, 5)
            t.segments.append(PlannedSegment(s0, s1, st))
            gap = float(prng.uniform(*cfg.gap_sec)) if prng.random() < cfg.gap_prob else 0.0003
            tcur = s1 + gap
        end = t.segments[-1].end_time + float(prng.uniform(*cfg.tail_sec))
        t.frames = int(math.ceil(end * FPS))

    if cfg.edge_cases:
        tr, va = by_split["train"], by_split["val"]
        # keep the edge cases on distinct takes (val_only take excluded)
        used = {edge.get("val_only_step", {}).get("take_uid")}
        pick_tr = [t for t in tr if t.take_uid not in used]
        pick_va = [t for t in va if t.take_uid not in used]
        t = pick_tr[0]
        t.has_features = False
        edge["no_feature_file"] = t.take_uid
        t = pick_tr[1]  # one very short segment (< 1 s)
        seg = t.segments[len(t.segments) // 2]
        seg.end_time = round(seg.start_time + 0.6, 5)
        edge["short_segment"] = {"take_uid": t.take_uid, "start_time": seg.start_time, "end_time": seg.end_time}
        t = pick_va[0]  # the last segment ends 2.5 s past the end of the video (and of the features)
        t.frames = int(math.ceil(t.segments[-1].end_time * FPS)) + 3
        t.segments[-1].end_time = round(t.frames / FPS + 2.5, 5)
        edge["segment_past_feature_end"] = {"take_uid": t.take_uid, "end_time": t.segments[-1].end_time,
                                            "duration_sec": t.duration_sec}
        t = pick_va[1]
        t.unsorted = True
        edge["unsorted_segments"] = t.take_uid
        r3 = pick_tr[2:2 + cfg.rank3_takes]
        for t in r3:
            t.rank3 = True
        edge["rank3_tensor"] = [t.take_uid for t in r3]
        exo = [t for t in takes if t.split != "test" and t.has_features][3:3 + cfg.num_exo_files]
        for t in exo:
            t.exo_file = True
        edge["exo_files"] = [t.take_uid for t in exo]
        edge["stray_file"] = "features/omnivore_video/config.yaml"
    return World(seed, cfg, uids, protos.astype(np.float32), background.astype(np.float32), takes, bases, edge)


# -- rendering ---------------------------------------------------------------------------------

def render_take_features(world: World, take: PlannedTake, view: str = "ego") -> np.ndarray:
    """The window features of one take, ``float32 [N, dim]`` (deterministic per take and view)."""
    cfg = world.config
    dim = cfg.dim
    rng = np.random.default_rng([world.seed, 3, take.index, 0 if view == "ego" else 1])
    starts = _window_starts(take.frames)
    ends = np.minimum(starts + WINDOW / FPS, take.duration_sec)
    wlen = ends - starts
    seg_s = np.array([s.start_time for s in take.segments])
    seg_e = np.array([s.end_time for s in take.segments])
    ov = np.clip(np.minimum(ends[:, None], seg_e[None, :]) - np.maximum(starts[:, None], seg_s[None, :]), 0, None)
    ov = ov / wlen[:, None]
    bg = np.clip(1.0 - ov.sum(axis=1), 0.0, 1.0)
    idx = [world.step_uids.index(s.step.uid) for s in take.segments]
    P = world.bases["proto"]
    inst = (P @ (rng.standard_normal((len(idx) + 1, cfg.proto_rank)) * (cfg.instance_norm / math.sqrt(cfg.proto_rank))).T).T
    inst += rng.standard_normal((len(idx) + 1, dim)) * (cfg.instance_iso_norm / math.sqrt(dim))
    seg_vecs = (world.prototypes[idx].astype(np.float64) + inst[:-1]).astype(np.float32)
    bg_vec = (world.background.astype(np.float64) + inst[-1]).astype(np.float32)
    style_lr = cfg.style_norm + (cfg.exo_extra_style_norm if view != "ego" else 0.0)
    style = world.bases["style"] @ (rng.standard_normal(8) * (style_lr / math.sqrt(8)))
    style += rng.standard_normal(dim) * (cfg.style_iso_norm / math.sqrt(dim))
    centers = (starts + ends) / 2.0
    period = rng.uniform(30.0, 120.0, 4)
    phase = rng.uniform(0.0, 2 * math.pi, 4)
    waves = np.sin(2 * math.pi * centers[:, None] / period[None, :] + phase[None, :])  # [N, 4]
    # low-rank terms first (small), then the dense per-window noise in float32, in place
    x = np.ascontiguousarray(np.hstack([ov, bg[:, None], waves]).astype(np.float32))
    basis = np.vstack([seg_vecs, bg_vec[None, :],
                       (world.bases["drift"] * (cfg.drift_norm / 2.0)).T.astype(np.float32)])
    out = x @ basis
    out += style.astype(np.float32)[None, :]
    noise = rng.standard_normal((len(starts), dim), dtype=np.float32)
    noise *= np.float32(cfg.window_noise_norm / math.sqrt(dim))
    out += noise
    return out


def _tensor_bytes(arr: np.ndarray, rank3: bool = False) -> bytes:
    import torch

    t = torch.from_numpy(np.ascontiguousarray(arr, dtype=np.float32))
    if rank3:
        t = t.reshape(t.shape[0], 1, t.shape[1])
    buf = io.BytesIO()  # saving to a BytesIO keeps the archive name fixed ("archive"), so bytes are stable
    torch.save(t, buf)
    return buf.getvalue()


def _write_bytes(path: Path, data: bytes) -> int:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return len(data)


# -- the on-disk layout ------------------------------------------------------------------------

def _taxonomy() -> dict[str, dict[str, dict[str, Any]]]:
    tax: dict[str, dict[str, dict[str, Any]]] = {}
    for sc in SCENARIOS:
        nodes: dict[str, dict[str, Any]] = {"0": {"id": 0, "is_leafnode": False, "name": sc.name, "parent_id": None,
                                                  "parent_name": None}}
        for gi, g in enumerate(sc.groups, start=1):
            nodes[str(gi)] = {"id": gi, "is_leafnode": False, "name": g, "parent_id": 0, "parent_name": sc.name}
        gid = {g: i for i, g in enumerate(sc.groups, start=1)}
        for s in sc.steps:
            nodes[str(s.local_id)] = {"id": s.local_id, "is_leafnode": True, "name": s.name,
                                      "parent_id": gid[s.group], "parent_name": s.group, "unique_id": s.uid}
        tax[sc.name] = nodes
    return tax


def _vocabulary() -> dict[str, str]:
    voc: dict[str, str] = {}
    for sc in SCENARIOS:
        for s in sc.steps:
            voc.setdefault(str(s.uid), s.name)
    return voc


_DESCRIPTIONS = ("{name}", "{name} carefully", "{name} with the right hand", "{name} on the table",
                 "{name}, then look at the camera", "Slowly {lname}")


def _segment_json(t: PlannedTake, seg: PlannedSegment, rng: np.random.Generator) -> dict[str, Any]:
    d = _DESCRIPTIONS[int(rng.integers(len(_DESCRIPTIONS)))]
    return {"start_time": seg.start_time, "end_time": seg.end_time, "step_id": seg.step.local_id,
            "step_name": seg.step.name, "step_description": d.format(name=seg.step.name, lname=seg.step.name.lower()),
            "is_essential": seg.step.is_essential, "step_unique_id": seg.step.uid}


def _take_json(t: PlannedTake) -> dict[str, Any]:
    fav: dict[str, Any] = {t.aria: {}}
    for stream, sid in (("rgb", "214-1"), ("slam-left", "1201-1"), ("slam-right", "1201-2"), ("et", "211-1")):
        fav[t.aria][stream] = {"cam_id": t.aria, "stream_id": sid, "readable_stream_id": stream,
                               "clip_uid": t.clip_uids[t.aria] if stream == "rgb" else None,
                               "relative_path": f"frame_aligned_videos/{t.aria}_{sid}.mp4"}
    for cam in t.exo_cams:
        fav[cam] = {"0": {"cam_id": cam, "stream_id": "0", "readable_stream_id": "0", "clip_uid": t.clip_uids[cam],
                          "relative_path": f"frame_aligned_videos/{cam}.mp4"}}
    ts0 = t.extra["timesync_start_idx"]
    return {"take_uid": t.take_uid, "take_name": t.take_name, "root_dir": f"takes/{t.take_name}",
            "duration_sec": t.duration_sec, "task_start_sec": round(t.lead_in, 5),
            "task_end_sec": round(t.segments[-1].end_time, 5) if t.segments[-1].end_time <= t.duration_sec else None,
            "task_name": t.scenario.name, "task_id": t.scenario.task_id,
            "parent_task_name": t.scenario.parent_task_name, "parent_task_id": t.scenario.parent_task_id,
            "best_exo": t.exo_cams[0], "is_narrated": False, "university_name": t.university,
            "participant_uid": t.extra["participant_uid"], "physical_setting_uid": t.extra["physical_setting_uid"],
            "timesync_start_idx": ts0, "timesync_end_idx": ts0 + t.frames + 1,
            "frame_aligned_videos": fav,
            "capture": {"cameras": [{"cam_id": t.aria, "is_ego": True}]
                        + [{"cam_id": c, "is_ego": False} for c in t.exo_cams]}}


def _clip_name(split: str, t: PlannedTake, seg: PlannedSegment, cam: str) -> str:
    return f"{split}/{t.take_name}/start{seg.start_time!r}_end{seg.end_time!r}_{cam}.mp4"


_CONFIG_YAML = """# Omnivore feature extraction config (stray file, as shipped next to the features)
model_name: omnivore_swinL_imagenet21k
input_type: video
fps: 30
frame_window: 32
stride: 16
dataset_version: egoexo
"""


def generate_world(out: str | Path, seed: int = 0, config: SynthConfig | None = None) -> WorldSummary:
    """Write the synthetic world under ``out`` in the real Ego-Exo4D layout (see the module docstring).

    Args:
        out: the root directory (created if needed; existing files of the same names are replaced
            atomically, other files are left alone).
        seed: the seed; the same ``(seed, config)`` gives byte-identical files.
        config: sizes and noise levels (``SynthConfig()``, the embedded default, if None).

    Returns:
        :class:`WorldSummary` with the counts of what was written.
    """
    with _blas_single_thread():
        return _generate(Path(out), seed, config or SynthConfig())


def _generate(root: Path, seed: int, cfg: SynthConfig) -> WorldSummary:
    t0 = time.perf_counter()
    world = build_world(seed, cfg)
    takes = world.takes
    jrng = np.random.default_rng([seed, 4])
    nbytes = 0

    def wjson(path: Path, obj: Any) -> None:
        nonlocal nbytes
        atomic_write_json(path, obj)
        nbytes += path.stat().st_size

    # takes.json and splits.json
    wjson(root / "takes.json", [_take_json(t) for t in takes])
    splits = ("train", "val", "test")
    wjson(root / "annotations" / "splits.json", {
        "split_to_take_uids": {sp: [t.take_uid for t in takes if t.split == sp] for sp in splits},
        "take_uid_to_split": {t.take_uid: t.split for t in takes},
        "take_uid_to_benchmark": {t.take_uid: ["keystep"] for t in takes}})

    # raw key-step annotations (train, val)
    tax, voc = _taxonomy(), _vocabulary()
    raw: dict[str, dict[str, Any]] = {}
    for sp in ("train", "val"):
        ann = {}
        for t in sorted((t for t in takes if t.split == sp), key=lambda t: t.take_uid):
            segs = [_segment_json(t, s, jrng) for s in t.segments]
            if t.unsorted:
                segs = segs[::2] + segs[1::2]
            ann[t.take_uid] = {"take_uid": t.take_uid, "take_name": t.take_name, "scenario": t.scenario.name,
                               "annotation_meta": {k: t.extra[k] for k in ("annotation_uid", "annotator_id",
                                                                            "response_time", "job_id",
                                                                            "response_id")},
                               "segments": segs}
        raw[sp] = ann
        wjson(root / "annotations" / f"keystep_{sp}.json", {"annotations": ann, "taxonomy": tax, "vocabulary": voc})

    # benchmark files
    counts: dict[int, int] = {}
    first_seen: list[int] = []
    for sp in ("train", "val"):
        for a in raw[sp].values():
            for s in sorted(a["segments"], key=lambda s: s["start_time"]):
                counts[s["step_unique_id"]] = counts.get(s["step_unique_id"], 0) + 1
                if s["step_unique_id"] not in first_seen:
                    first_seen.append(s["step_unique_id"])
    family = {}
    for sc in SCENARIOS:
        for s in sc.steps:
            family.setdefault(s.uid, sc.parent_task_name.lower())
    kept = [u for u in first_seen if counts[u] >= cfg.benchmark_min_instances]
    label_of = {u: i for i, u in enumerate(kept)}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["label_id", "step_unique_id", "step_name", "scenario_name"])
    for u in kept:
        w.writerow([label_of[u], u, voc[str(u)], family[u]])
    bdir = root / "annotations" / "keystep_benchmark"
    atomic_write_text(bdir / "label_mapping.csv", buf.getvalue())
    nbytes += (bdir / "label_mapping.csv").stat().st_size
    bench_counts: dict[str, int] = {}
    for sp in splits:
        rows = []
        for t in sorted((t for t in takes if t.split == sp), key=lambda t: t.take_uid):
            for seg in t.segments:
                if sp != "test" and seg.step.uid not in label_of:
                    continue
                ego = _clip_name(sp, t, seg, f"{t.aria}_214-1")
                row: dict[str, Any] = {"segment_name_list": [ego] + [_clip_name(sp, t, seg, c) for c in t.exo_cams],
                                       "ego_segment_name": ego, "take_uid": t.take_uid, "take_name": t.take_name,
                                       "start_time": seg.start_time, "end_time": seg.end_time}
                if sp != "test":
                    row.update(step_unique_id=seg.step.uid, label_id=label_of[seg.step.uid], step_name=seg.step.name)
                rows.append(row)
        bench_counts[sp] = len(rows)
        name = "test_unannotated" if sp == "test" else sp
        wjson(bdir / f"keystep_segment_{name}.json", {"date": "04/02/2024",
                                                       "description": "EgoExo4D Fine-grained Keystep Recognition",
                                                       "splits": sp, "segments": rows})

    # features (an earlier synthetic world in the same root leaves no stale take files behind)
    fdir = root / "features" / "omnivore_video"
    if (root / "synth_world.json").is_file() and fdir.is_dir():
        mine = {f"{t.take_uid}_{t.aria}_rgb.pt" for t in takes if t.has_features}
        mine |= {f"{t.take_uid}_cam01_0.pt" for t in takes if t.exo_file}
        for p in fdir.glob("*.pt"):
            if UUID_RE.match(p.name.split("_")[0]) and p.name not in mine:
                p.unlink()
    n_files = n_windows = 0
    for t in takes:
        if not t.has_features:
            continue
        arr = render_take_features(world, t)
        nbytes += _write_bytes(fdir / f"{t.take_uid}_{t.aria}_rgb.pt", _tensor_bytes(arr, t.rank3))
        n_files += 1
        n_windows += len(arr)
        if t.exo_file:
            nbytes += _write_bytes(fdir / f"{t.take_uid}_cam01_0.pt", _tensor_bytes(render_take_features(world, t, "exo")))
            n_files += 1
    if cfg.edge_cases:
        atomic_write_text(fdir / "config.yaml", _CONFIG_YAML)

    clusters = confusable_clusters()
    conf_uids = {u for us in clusters.values() for u in us}
    ann_segs = [s for t in takes if t.split != "test" for s in t.segments]
    shared = sorted(u for u in world.step_uids if sum(u in sc.by_uid() for sc in SCENARIOS) > 1)
    summary = WorldSummary(
        root=str(root), seed=seed, num_takes=len(takes),
        takes_by_split={sp: sum(t.split == sp for t in takes) for sp in splits},
        annotated_takes=sum(t.split != "test" for t in takes),
        segments_by_split={sp: sum(len(t.segments) for t in takes if t.split == sp) for sp in splits},
        num_steps=len({s.step.uid for t in takes if t.split != "test" for s in t.segments}),
        steps_by_split={sp: len({s.step.uid for t in takes if t.split == sp for s in t.segments}) for sp in splits},
        num_feature_files=n_files, num_windows=n_windows, benchmark_labels=len(kept),
        benchmark_segments=bench_counts, confusable_clusters=clusters, shared_steps=shared,
        confusable_fraction=round(sum(s.step.uid in conf_uids for s in ann_segs) / max(1, len(ann_segs)), 4),
        edge_cases=world.edge_cases)
    truth = {"generator": "pipeline.egoexo.synthetic", "seed": seed, "config": asdict(cfg),
             "note": "ground truth of the synthetic world; not part of the real Ego-Exo4D layout",
             "scenarios": [{"name": sc.name, "parent_task_name": sc.parent_task_name,
                            "steps": [{"key": s.key, "name": s.name, "step_unique_id": s.uid, "step_id": s.local_id,
                                       "is_essential": s.is_essential, "p": s.p,
                                       "after": [sc.step(a).uid for a in s.after], "cluster": s.cluster,
                                       "val_only": s.val_only} for s in sc.steps]} for sc in SCENARIOS],
             "confusable_clusters": clusters, "shared_steps": shared, "edge_cases": world.edge_cases}
    wjson(root / "synth_world.json", truth)
    summary.bytes_written = nbytes
    summary.seconds = round(time.perf_counter() - t0, 3)
    return summary
