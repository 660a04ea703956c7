"""Planning of a synthetic world in memory: its configuration, the takes (split, steps in a valid
order with repeats and early stops, timing, edge cases) and the prototypes of the steps."""

from __future__ import annotations

import contextlib
import math
import uuid
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from pipeline.egoexo.synthetic.graphs import SCENARIOS, ScenarioDef, StepDef, procedure_scenarios

__all__ = ["FPS", "WINDOW", "STRIDE", "DIM", "SIZES", "SynthConfig", "WorldSummary", "PlannedSegment", "PlannedTake", "World",
           "build_world", "num_feature_windows"]

FPS, WINDOW, STRIDE, DIM = 30.0, 32, 16, 1536


@dataclass
class SynthConfig:
    """Sizes and noise levels of the synthetic world (defaults = the embedded default, the
    procedure world; :meth:`small` = the small four-scenario world of the fast tests)."""

    world: str = "procedure"  # procedure (task graphs from the seed) | small (SCENARIOS)
    n_scenarios: int = 8  # procedure world only
    takes_per_scenario: int = 40
    split_fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)  # train, val, test
    dim: int = DIM
    proto_rank: int = 64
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
    duration_scale: float = 0.6
    duration_sigma: float = 0.8  # log-normal per instance: heavy-tailed durations
    take_speed_sigma: float = 0.2
    min_segment_sec: float = 0.8
    max_segment_sec: float = 120.0
    gap_prob: float = 0.25
    gap_sec: tuple[float, float] = (0.5, 6.0)
    lead_in_sec: tuple[float, float] = (0.5, 5.0)
    tail_sec: tuple[float, float] = (1.0, 8.0)
    benchmark_min_instances: int = 8
    num_exo_files: int = 2
    rank3_takes: int = 1
    edge_cases: bool = True
    universities: tuple[str, ...] = ("synthuni", "mocktech")
    truncate_prob: float = 0.15  # a take that stops early (a valid prefix of >= min_take_steps steps)
    min_take_steps: int = 5
    repeat_boost_sigma: float = 0.9  # per-take log-normal factor on the repeat probabilities
    degenerate_segments: int = 2  # extra segments with end <= start (readers skip and count them)
    annotate_test: bool = True  # write annotations/keystep_test.json (synthetic only; real test is hidden)

    @classmethod
    def small(cls, **overrides: Any) -> SynthConfig:
        """The small world: four hand-written scenarios (``SCENARIOS``), test takes unannotated."""
        base = dict(world="small", takes_per_scenario=100, proto_rank=24, duration_scale=0.65, duration_sigma=0.5,
                    min_segment_sec=1.5, max_segment_sec=40.0, truncate_prob=0.0, repeat_boost_sigma=0.0,
                    degenerate_segments=0, annotate_test=False)
        return cls(**{**base, **overrides})

    @classmethod
    def named(cls, name: str, **overrides: Any) -> SynthConfig:
        """A named world: ``default`` (the procedure world, the embedded default), ``small`` (the
        fast tests' world), or a size of the keystep benchmark (:data:`SIZES`): ``full`` is the
        procedure world with about 1,000 takes split like Ego-Exo4D keystep (about 580 train, 180
        val, 240 test takes; about 21 k annotated train and val segments, as the real 15,839 + 4,871 raw
        ones, of which the benchmark keeps 14,326 + 4,517), and ``half``, ``quarter``, ``eighth`` of its takes."""
        if name == "small":
            return cls.small(**overrides)
        if name in ("default", "procedure"):
            return cls(**overrides)
        if name in SCALE_TAKES_PER_SCENARIO:
            base = dict(takes_per_scenario=SCALE_TAKES_PER_SCENARIO[name], split_fractions=SCALE_SPLIT_FRACTIONS)
            return cls(**{**base, **overrides})
        raise ValueError(f"unknown synthetic world size {name!r}; choose one of {', '.join(SIZES)}")


# keystep-scale worlds: the procedure world's 8 scenarios with more takes (full = 1,000 takes), split
# about as Ego-Exo4D keystep's takes are (val 182, test 242 of about 1,000)
SCALE_TAKES_PER_SCENARIO = {"eighth": 16, "quarter": 31, "half": 62, "full": 125}
SCALE_SPLIT_FRACTIONS = (0.58, 0.18, 0.24)
SIZES = ("default", "small", *SCALE_TAKES_PER_SCENARIO)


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
    degenerate: bool = False  # end <= start: in the annotations, not part of the take's order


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
    scenarios: tuple[ScenarioDef, ...]
    step_uids: list[int]
    prototypes: np.ndarray
    background: np.ndarray
    takes: list[PlannedTake]
    bases: dict[str, np.ndarray]
    edge_cases: dict[str, Any]

    def prototype(self, uid: int) -> np.ndarray:
        return self.prototypes[self.step_uids.index(uid)]

    def scenario(self, name: str) -> ScenarioDef:
        return next(s for s in self.scenarios if s.name == name)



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


def _add_repeats(rng: np.random.Generator, sc: ScenarioDef, order: list[str], cfg: SynthConfig) -> list[str]:
    """Repeatable steps done again, each repetition with probability ``repeat`` times a per-take
    factor, at a random place after the first occurrence."""
    if cfg.repeat_boost_sigma <= 0 or not any(s.repeatable for s in sc.steps):
        return order
    boost = float(np.exp(rng.normal(0.0, cfg.repeat_boost_sigma)))
    order = list(order)
    for s in sc.steps:
        if not s.repeatable or s.key not in order:
            continue
        p = min(0.9, s.repeat * boost)
        while rng.random() < p:
            first = order.index(s.key)
            order.insert(int(rng.integers(first + 1, len(order) + 1)), s.key)
    return order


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
    if cfg.world not in ("small", "procedure"):
        raise ValueError(f"unknown world {cfg.world!r}; choose procedure or small")
    scenarios = SCENARIOS if cfg.world == "small" else procedure_scenarios(seed, cfg.n_scenarios)
    rng = np.random.default_rng([seed, 1])
    with _blas_single_thread():
        uids, protos, background, basis = _prototypes(rng, cfg, scenarios)
        bases = {"proto": basis, "style": _orthonormal(rng, cfg.dim, 8), "drift": _orthonormal(rng, cfg.dim, 4)}

    prng = np.random.default_rng([seed, 2])
    takes: list[PlannedTake] = []
    fr = np.asarray(cfg.split_fractions, dtype=float)
    fr = fr / fr.sum()
    last_participant: dict[str, int] = {}  # participants numbered per take-name family (two cooking scenarios)
    for si, sc in enumerate(scenarios):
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
        t.extra["order"] = _add_repeats(prng, sc, _random_topo_order(prng, sc, inc), cfg)
        if cfg.truncate_prob > 0 and prng.random() < cfg.truncate_prob and len(t.extra["order"]) > cfg.min_take_steps:
            t.extra["order"] = t.extra["order"][: int(prng.integers(cfg.min_take_steps, len(t.extra["order"])))]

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

    for t in [t for t in takes if t.split != "test"][5: 5 + cfg.degenerate_segments]:
        # an extra annotated segment with end <= start (real val has two): readers skip and count it
        seg = t.segments[len(t.segments) // 2]
        t.segments.insert(len(t.segments) // 2 + 1, PlannedSegment(seg.end_time, seg.end_time, seg.step, True))
        edge.setdefault("degenerate_segments", []).append({"take_uid": t.take_uid, "start_time": seg.end_time})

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
    return World(seed, cfg, scenarios, uids, protos.astype(np.float32), background.astype(np.float32), takes, bases, edge)

