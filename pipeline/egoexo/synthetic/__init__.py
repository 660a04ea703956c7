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

Two worlds (``SynthConfig.world``)
----------------------------------
* ``procedure`` (the embedded default, ``SynthConfig()``): eight scenarios whose task graphs come
  from the seed (:func:`~pipeline.egoexo.synthetic.graphs.procedure_scenarios`): 15-40 steps each,
  optional setup steps in any order, two branches done interleaved whose steps pair up into
  near-identical twins (told apart only by the state of the procedure), a finishing chain,
  floating optional steps (shared between scenarios, some repeatable, early or late), repeats,
  takes that stop early (5 to 60+ segments), heavy-tailed durations, degenerate segments (end <=
  start) and annotated test takes (``annotations/keystep_test.json``, synthetic only).
* ``small`` (``SynthConfig.small()``, the fast tests): the four hand-written scenarios below.

Named sizes (``SynthConfig.named``, ``latmos synth --size``): ``default``, ``small``, and the
keystep-scale procedure worlds ``full`` (about 1,000 takes, about 21 k annotated train and val
segments, as Ego-Exo4D keystep), ``half``, ``quarter`` and ``eighth`` (by takes).

The small world
---------------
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

Ground truth: ``synth_world.json`` holds the task graphs and every take's step order; the validity
rule is :func:`is_valid_order` / :class:`TaskGraphs` (:mod:`.graphs`). Modules: :mod:`.graphs` (task
graphs, validity), :mod:`.world` (configuration, planning), :mod:`.layout` (rendering, files). The
package depends only on numpy, torch and :mod:`pipeline.core.io`; it does not import the CLI.
"""

from pipeline.egoexo.synthetic.graphs import (
    SCENARIOS,
    ScenarioDef,
    StepDef,
    TaskGraphs,
    confusable_clusters,
    is_valid_order,
    procedure_scenarios,
    scenario_by_name,
)
from pipeline.egoexo.synthetic.layout import generate_world, render_take_features
from pipeline.egoexo.synthetic.world import (
    SIZES,
    PlannedSegment,
    PlannedTake,
    SynthConfig,
    World,
    WorldSummary,
    build_world,
    num_feature_windows,
)

__all__ = ["StepDef", "ScenarioDef", "SCENARIOS", "SIZES", "SynthConfig", "WorldSummary", "PlannedSegment", "PlannedTake",
           "World", "build_world", "generate_world", "render_take_features", "num_feature_windows",
           "is_valid_order", "confusable_clusters", "scenario_by_name", "TaskGraphs", "procedure_scenarios",
           "load_task_graphs"]


def load_task_graphs(root):
    """The ground truth of a synthetic world under ``root`` (``synth_world.json``): a
    :class:`TaskGraphs`, or None when the file is absent (real data: no ground truth)."""
    from pathlib import Path

    from pipeline.core.io import read_json

    path = Path(root) / "synth_world.json"
    if not path.is_file():
        return None
    truth = read_json(path)
    scenarios = []
    for sc in truth.get("scenarios", []):
        key = {s["step_unique_id"]: s["key"] for s in sc["steps"]}
        steps = tuple(StepDef(s["key"], s["name"], s["step_unique_id"], s["step_id"], "", s["p"],
                              tuple(key[a] for a in s["after"]), cluster=s.get("cluster"), val_only=s["val_only"],
                              repeat=1.0 if s.get("repeatable") else 0.0) for s in sc["steps"])
        scenarios.append(ScenarioDef(sc["name"], "", sc.get("parent_task_name", ""), 0, 0, (), steps))
    return TaskGraphs(tuple(scenarios))
