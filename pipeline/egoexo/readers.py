"""Readers for the real Ego-Exo4D on-disk layout (what ``egoexo -o ROOT --parts metadata annotations
features/omnivore_video --benchmarks keystep`` writes).

Layout read here (all paths relative to ``ROOT``)::

    takes.json                                      list of take dicts (take_uid, take_name, duration_sec, ...)
    annotations/splits.json                         take_uid_to_split / split_to_take_uids
    annotations/keystep_{train,val}.json            {"annotations": {take_uid: take}, "taxonomy", "vocabulary"}
    annotations/keystep_benchmark/keystep_segment_{train,val,test_unannotated}.json
    annotations/keystep_benchmark/label_mapping.csv label_id,step_unique_id,step_name,scenario_name
    features/omnivore_video/<take_uid>_aria*_rgb.pt  [N, 1536] or [N, 1, 1536] windows
    features/egovlpv2/<take_uid>.pt                  [N, 2304] windows

Tolerated variants (research/egoexo4d_formats.md): ``annotation_meta`` / ``annotation_metadata``
spellings (neither is needed), unsorted or overlapping segments (sorted by start time and kept),
``taxonomy`` as a dict or a list, string or int ids. Zero-length or inverted segments are skipped
and counted; a malformed file is a one-line :class:`LatmosDataError`.
"""

from __future__ import annotations

import csv
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from pipeline.core.errors import LatmosDataError
from pipeline.core.io import read_json

__all__ = ["Segment", "Take", "SkipLog", "KeystepVocabulary", "load_keystep_takes", "load_takes_json",
           "load_splits", "load_vocabulary", "load_benchmark_segments", "load_label_mapping", "parse_segment_name",
           "takes_to_frame", "keystep_json_path", "benchmark_dir", "load_benchmark_takes"]

RAW_SPLITS = ("train", "val")


@dataclass
class Segment:
    """One annotated key-step segment of a take (times in seconds from the take start)."""

    start_time: float
    end_time: float
    step_unique_id: int | None = None
    step_id: int | None = None
    step_name: str | None = None
    step_description: str | None = None
    is_essential: bool | None = None


@dataclass
class Take:
    """A take with its key-step segments, sorted by start time."""

    take_uid: str
    take_name: str
    scenario: str
    split: str
    segments: list[Segment] = field(default_factory=list)
    duration_sec: float | None = None


class SkipLog:
    """Counts of skipped records by reason, reported at the end of a stage (the field's convention).

    ``add(reason, where)`` counts one skip and keeps the first few examples of each reason.
    """

    def __init__(self, stage: str) -> None:
        self.stage = stage
        self.counts: Counter[str] = Counter()
        self.examples: dict[str, list[str]] = {}

    def add(self, reason: str, where: str = "", n: int = 1) -> None:
        self.counts[reason] += n
        ex = self.examples.setdefault(reason, [])
        if where and len(ex) < 3:
            ex.append(where)

    def merge(self, other: SkipLog) -> None:
        for r, n in other.counts.items():
            self.counts[r] += n
            ex = self.examples.setdefault(r, [])
            ex.extend(other.examples.get(r, [])[: max(0, 3 - len(ex))])

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def as_dict(self) -> dict[str, Any]:
        return {r: {"count": n, "examples": self.examples.get(r, [])} for r, n in sorted(self.counts.items())}

    def summary(self) -> str:
        if not self.counts:
            return f"{self.stage}: nothing skipped"
        parts = [f"{n} {r}" + (f" (e.g. {', '.join(self.examples[r])})" if self.examples.get(r) else "")
                 for r, n in sorted(self.counts.items())]
        return f"{self.stage}: skipped " + "; ".join(parts)


def keystep_json_path(root: str | Path, split: str) -> Path:
    return Path(root) / "annotations" / f"keystep_{split}.json"


def benchmark_dir(root: str | Path) -> Path:
    return Path(root) / "annotations" / "keystep_benchmark"


def _as_int(v: Any, path: Path, what: str) -> int | None:
    if v is None:
        return None
    try:
        return int(v)
    except (TypeError, ValueError):
        raise LatmosDataError(f"{path}: {what} is not an integer ({v!r})") from None


def _as_float(v: Any, path: Path, what: str) -> float:
    try:
        f = float(v)
    except (TypeError, ValueError):
        raise LatmosDataError(f"{path}: {what} is not a number ({v!r})") from None
    if not math.isfinite(f):
        raise LatmosDataError(f"{path}: {what} is not finite ({v!r})")
    return f


def load_takes_json(root: str | Path) -> dict[str, dict[str, Any]]:
    """``takes.json`` as ``{take_uid: take dict}``; an absent file gives ``{}``."""
    path = Path(root) / "takes.json"
    if not path.exists():
        return {}
    data = read_json(path)
    if isinstance(data, dict):  # tolerate {"takes": [...]} or {uid: take}
        data = data.get("takes", list(data.values()))
    if not isinstance(data, list):
        raise LatmosDataError(f"{path}: expected a JSON list of takes")
    out = {}
    for i, t in enumerate(data):
        if not isinstance(t, dict) or "take_uid" not in t:
            raise LatmosDataError(f"{path}: entry {i} has no take_uid")
        out[str(t["take_uid"])] = t
    return out


def load_splits(root: str | Path) -> dict[str, str]:
    """``annotations/splits.json`` as ``{take_uid: split}`` (lower-cased); absent file gives ``{}``."""
    path = Path(root) / "annotations" / "splits.json"
    if not path.exists():
        return {}
    data = read_json(path)
    if not isinstance(data, dict):
        raise LatmosDataError(f"{path}: expected a JSON object")
    if isinstance(data.get("take_uid_to_split"), dict):
        return {str(k): str(v).lower() for k, v in data["take_uid_to_split"].items()}
    if isinstance(data.get("split_to_take_uids"), dict):
        return {str(u): str(s).lower() for s, uids in data["split_to_take_uids"].items() for u in uids}
    raise LatmosDataError(f"{path}: has neither take_uid_to_split nor split_to_take_uids")


def _parse_segment(seg: Any, path: Path, where: str, skips: SkipLog) -> Segment | None:
    if not isinstance(seg, dict):
        raise LatmosDataError(f"{path}: {where} is not an object")
    for key in ("start_time", "end_time"):
        if key not in seg:
            raise LatmosDataError(f"{path}: {where} has no {key}")
    start = _as_float(seg["start_time"], path, f"{where}.start_time")
    end = _as_float(seg["end_time"], path, f"{where}.end_time")
    if end <= start:
        skips.add("zero-length or inverted segments", f"{where} [{start}, {end}]")
        return None
    ess = seg.get("is_essential")
    return Segment(start, end, _as_int(seg.get("step_unique_id"), path, f"{where}.step_unique_id"),
                   _as_int(seg.get("step_id"), path, f"{where}.step_id"), seg.get("step_name"),
                   seg.get("step_description"), None if ess is None else bool(ess))


def load_keystep_takes(root: str | Path, splits: tuple[str, ...] | list[str] = RAW_SPLITS,
                       skips: SkipLog | None = None) -> list[Take]:
    """Read the raw key-step annotations of ``splits`` into :class:`Take` objects.

    The split of a take is the file it comes from (``keystep_<split>.json``); a take that appears
    in several files is an error. Segments are sorted by ``(start_time, end_time)``.

    Args:
        root: the Ego-Exo4D download root.
        splits: which ``keystep_<split>.json`` files to read (each must exist).
        skips: where skipped records are counted (a fresh log if None).

    Returns:
        Takes ordered by split (in ``splits`` order), then take_uid.
    """
    skips = skips if skips is not None else SkipLog("read annotations")
    takes_meta = load_takes_json(root)
    seen: dict[str, str] = {}
    out: list[Take] = []
    for split in splits:
        path = keystep_json_path(root, split)
        data = read_json(path)
        if not isinstance(data, dict) or not isinstance(data.get("annotations"), dict):
            raise LatmosDataError(f"{path}: expected an object with an 'annotations' mapping of take_uid -> take")
        split_takes = []
        for uid, t in data["annotations"].items():
            if not isinstance(t, dict):
                raise LatmosDataError(f"{path}: annotations[{uid!r}] is not an object")
            uid = str(t.get("take_uid", uid))
            if uid in seen:
                raise LatmosDataError(f"{path}: take {uid} also appears in keystep_{seen[uid]}.json")
            seen[uid] = split
            raw = t.get("segments")
            if not isinstance(raw, list):
                raise LatmosDataError(f"{path}: take {uid} has no 'segments' list")
            segs = [s for i, r in enumerate(raw)
                    if (s := _parse_segment(r, path, f"take {uid} segment {i}", skips)) is not None]
            segs.sort(key=lambda s: (s.start_time, s.end_time))
            keys: set[tuple] = set()  # a segment listed twice is kept once, counted
            for s in list(segs):
                if (k := (s.start_time, s.end_time, s.step_unique_id)) in keys:
                    skips.add("duplicate segments (same take, times and step) dropped", f"{uid} at {k[0]:g}s")
                    segs.remove(s)
                keys.add(k)
            if not segs:
                skips.add("takes without usable segments", uid)
                continue
            meta = takes_meta.get(uid, {})
            dur = meta.get("duration_sec")
            split_takes.append(Take(uid, str(t.get("take_name") or meta.get("take_name") or uid),
                                    str(t.get("scenario") or meta.get("parent_task_name") or "unknown"), split,
                                    segs, None if dur is None else float(dur)))
        if not split_takes:
            raise LatmosDataError(f"{path}: split {split!r} is empty (no take with usable segments)")
        out.extend(sorted(split_takes, key=lambda tk: tk.take_uid))
    return out


@dataclass
class KeystepVocabulary:
    """Global step vocabulary and per-scenario taxonomy merged over the raw key-step files."""

    names: dict[int, str]
    taxonomy: dict[str, dict[int, dict[str, Any]]]

    def scenario_steps(self, scenario: str) -> set[int]:
        return {int(n["unique_id"]) for n in self.taxonomy.get(scenario, {}).values() if n.get("unique_id") is not None}


def load_vocabulary(root: str | Path, splits: tuple[str, ...] | list[str] = RAW_SPLITS) -> KeystepVocabulary:
    """Merge ``vocabulary`` and ``taxonomy`` of the raw key-step files of ``splits``."""
    names: dict[int, str] = {}
    tax: dict[str, dict[int, dict[str, Any]]] = {}
    for split in splits:
        path = keystep_json_path(root, split)
        data = read_json(path)
        voc = data.get("vocabulary", {}) if isinstance(data, dict) else {}
        if isinstance(voc, dict):
            for k, v in voc.items():
                names[int(k)] = str(v)
        raw_tax = data.get("taxonomy", {}) if isinstance(data, dict) else {}
        for scen, nodes in (raw_tax.items() if isinstance(raw_tax, dict) else []):
            items = nodes.values() if isinstance(nodes, dict) else nodes if isinstance(nodes, list) else []
            for node in items:
                if isinstance(node, dict) and "id" in node:
                    tax.setdefault(str(scen), {})[int(node["id"])] = node
    return KeystepVocabulary(names, tax)


def takes_to_frame(takes: list[Take]) -> pd.DataFrame:
    """Segment metadata of ``takes`` as a DataFrame with the segment-table columns (no embedding)."""
    rows = []
    for t in takes:
        for i, s in enumerate(t.segments):
            rows.append((t.take_uid, t.take_name, t.scenario, t.split, i, s.start_time, s.end_time,
                         s.step_unique_id, s.step_name, s.step_description, s.is_essential))
    df = pd.DataFrame(rows, columns=["take_uid", "take_name", "scenario", "split", "segment_index", "start_time",
                                     "end_time", "step_unique_id", "step_name", "step_description", "is_essential"])
    df["segment_index"] = df["segment_index"].astype("int32")
    df["step_unique_id"] = df["step_unique_id"].astype("Int32")
    df["is_essential"] = df["is_essential"].astype("boolean")
    return df


# -- fine-grained benchmark files ------------------------------------------------------------

def load_label_mapping(root: str | Path) -> pd.DataFrame:
    """``keystep_benchmark/label_mapping.csv`` (label_id, step_unique_id, step_name, scenario_name)."""
    path = benchmark_dir(root) / "label_mapping.csv"
    if not path.is_file():
        raise LatmosDataError(f"{path}: file not found")
    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
    except (csv.Error, UnicodeDecodeError) as e:
        raise LatmosDataError(f"{path}: unreadable CSV ({e})") from None
    need = {"label_id", "step_unique_id"}
    if not rows or not need <= set(rows[0]):
        raise LatmosDataError(f"{path}: needs columns label_id,step_unique_id,step_name,scenario_name")
    df = pd.DataFrame(rows)
    try:
        df["label_id"] = df["label_id"].astype(int)
        df["step_unique_id"] = df["step_unique_id"].astype(int)
    except ValueError:
        raise LatmosDataError(f"{path}: label_id and step_unique_id must be integers") from None
    if sorted(df["label_id"]) != list(range(len(df))):
        raise LatmosDataError(f"{path}: label_id must be 0..{len(df) - 1} without gaps")
    if df["step_unique_id"].duplicated().any():
        raise LatmosDataError(f"{path}: step_unique_id {int(df['step_unique_id'][df['step_unique_id'].duplicated()].iloc[0])} appears twice")
    return df.sort_values("label_id").reset_index(drop=True)


SEGMENT_NAME_RE = re.compile(r"^(?P<split>[^/]+)/(?P<take_name>[^/]+)/start(?P<start>-?[0-9]+(?:\.[0-9]*)?)"
                             r"_end(?P<end>-?[0-9]+(?:\.[0-9]*)?)_(?P<cam>[A-Za-z]+[0-9]*(?:_[0-9]+-[0-9]+)?)\.mp4$")


def parse_segment_name(name: str) -> dict[str, str]:
    """The parts of an ``ego_segment_name`` (``<split>/<take_name>/start<s>_end<e>_<cam>.mp4``) as
    strings: the time tokens keep their printed decimals (0 to 5 in the real files; never rebuild a
    name from floats) and the camera may have no digits (``aria_214-1``). A one-line
    :class:`LatmosDataError` when it does not match."""
    m = SEGMENT_NAME_RE.match(name)
    if m is None:
        raise LatmosDataError(f"segment name {name!r} is not <split>/<take_name>/start<s>_end<e>_<cam>.mp4")
    return m.groupdict()


def load_benchmark_segments(root: str | Path, split: str, skips: SkipLog | None = None) -> pd.DataFrame:
    """``keystep_benchmark/keystep_segment_<split>.json`` segments as a DataFrame.

    ``split`` is ``train``, ``val`` or ``test`` (read from ``keystep_segment_test_unannotated.json``,
    whose segments carry no labels). Columns: ego_segment_name (the string as given), take_uid,
    take_name, start_time, end_time, step_unique_id (Int32, null when unannotated), label_id (Int32),
    step_name. Segments with end <= start are left out and counted in ``skips``.
    """
    name = "test_unannotated" if split == "test" else split
    path = benchmark_dir(root) / f"keystep_segment_{name}.json"
    data = read_json(path)
    if not isinstance(data, dict) or not isinstance(data.get("segments"), list):
        raise LatmosDataError(f"{path}: expected an object with a 'segments' list")
    rows = []
    for i, s in enumerate(data["segments"]):
        if not isinstance(s, dict):
            raise LatmosDataError(f"{path}: segment {i} is not an object")
        for key in ("ego_segment_name", "take_uid", "start_time", "end_time"):
            if key not in s:
                raise LatmosDataError(f"{path}: segment {i} has no {key}")
        rows.append({"ego_segment_name": str(s["ego_segment_name"]), "take_uid": str(s["take_uid"]),
                     "take_name": str(s.get("take_name", "")),
                     "start_time": _as_float(s["start_time"], path, f"segment {i}.start_time"),
                     "end_time": _as_float(s["end_time"], path, f"segment {i}.end_time"),
                     "step_unique_id": _as_int(s.get("step_unique_id"), path, f"segment {i}.step_unique_id"),
                     "label_id": _as_int(s.get("label_id"), path, f"segment {i}.label_id"),
                     "step_name": s.get("step_name")})
    kept = [r for r in rows if r["end_time"] > r["start_time"]]
    if skips is not None and len(kept) < len(rows):
        bad = next(r for r in rows if r["end_time"] <= r["start_time"])
        skips.add("zero-length or inverted benchmark segments", bad["ego_segment_name"], len(rows) - len(kept))
    rows = kept
    if not rows:
        raise LatmosDataError(f"{path}: split {split!r} has no segments")
    df = pd.DataFrame(rows)
    df["step_unique_id"] = df["step_unique_id"].astype("Int32")
    df["label_id"] = df["label_id"].astype("Int32")
    return df


def load_benchmark_takes(root: str | Path, split: str) -> list[Take]:
    """The benchmark segments of ``split`` grouped into :class:`Take` objects (time order).

    Used to extract features for (and run the sequence model over) benchmark segments, including
    the unannotated test split. ``scenario`` comes from ``takes.json`` when present; the
    segments' ``step_unique_id`` is None where unannotated.
    """
    df = load_benchmark_segments(root, split)
    meta = load_takes_json(root)
    takes = []
    for uid, g in df.sort_values(["take_uid", "start_time", "end_time"]).groupby("take_uid", sort=True):
        segs = [Segment(float(r.start_time), float(r.end_time),
                        None if pd.isna(r.step_unique_id) else int(r.step_unique_id), None,
                        None if r.step_name is None or (isinstance(r.step_name, float)) else str(r.step_name))
                for r in g.itertuples() if r.end_time > r.start_time]
        if not segs:
            continue
        m = meta.get(uid, {})
        dur = m.get("duration_sec")
        takes.append(Take(str(uid), str(g["take_name"].iloc[0] or m.get("take_name", uid)),
                          str(m.get("parent_task_name") or m.get("task_name") or "unknown"), split, segs,
                          None if dur is None else float(dur)))
    return takes
