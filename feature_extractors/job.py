"""The extraction job: takes of an Ego-Exo4D root → a segment-feature table, sharded and resumable.

:func:`extract_features` reads the raw key-step annotations of the requested splits, runs a
registered source over the takes and writes the segment table (README, "Data contracts"). A take that fails
(no feature file, unreadable tensor, wrong dim, NaN rows, missing or undecodable video) is skipped
and counted with its reason; one bad take never stops the job.

Work units. The takes of all requested splits, sorted by ``take_uid``, are cut into *parts* of
``takes_per_part`` consecutive takes; part ``c`` belongs to shard ``c % num_shards``. Each part is
extracted on its own (a source never batches across parts, see
:meth:`feature_extractors.base.Extractor.extract_groups`) and written atomically as
``part-<c>.parquet``; then the shard's manifest ``_manifests/shard-<i>-of-<n>.json`` records the part
(its SHA-256, row count and the outcome of each take) — also atomically. So:

* a rerun skips every part whose file exists with the recorded hash and recomputes the rest; a
  half-written file is never trusted (temp files are ignored, a part without a manifest entry or
  with another hash is recomputed) — killing the job at any point and rerunning gives the same
  bytes as an uninterrupted run;
* shards are independent processes (one per SLURM array task) writing disjoint parts into one
  directory; the union of all parts equals an unsharded run, and a rerun with another shard count
  reuses every finished part;
* an output directory made with other settings (source, model, modality, splits, part size, take
  list) is refused rather than mixed (``overwrite=True`` clears it).

Output: ``out`` is a directory of parts (what :func:`pipeline.egoexo.store.read_segment_table` and pyarrow
datasets read as one table), or — if it ends in ``.parquet`` (or ``.arrow``, the memory-mapped second format of
:mod:`pipeline.egoexo.store`) — one file: the parts are built in a
hidden ``.<name>.parts/`` work directory beside it (resumable the same way), merged atomically
into ``out`` at the end and the work directory removed (one shard only).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from feature_extractors.base import TakeResult, get_extractor
from pipeline.core.errors import LatmosConfigError, LatmosDataError
from pipeline.core.io import atomic_write_json, read_json
from pipeline.core.outdir import os_error
from pipeline.core.progress import progress_bar
from pipeline.egoexo.readers import SkipLog, Take, load_keystep_takes, takes_to_frame
from pipeline.egoexo.store import read_segment_table, write_segment_table

__all__ = ["ExtractSummary", "extract_features", "results_to_table", "plan_parts", "MANIFEST_DIR"]

MANIFEST_DIR = "_manifests"
MANIFEST_VERSION = 1
_SHARD_KEYS = ("shard", "num_shards", "created")


@dataclass
class ExtractSummary:
    """Outcome of an extraction run (of one shard).

    ``num_done`` counts takes with at least one embedding (resumed ones included), ``num_resumed``
    those found finished by an earlier run, ``failed`` maps take_uid -> reason; ``skips`` holds
    segment skips and take failures by reason.
    """

    out: Path
    num_takes: int
    num_done: int
    num_segments: int
    skips: SkipLog
    failed: dict[str, str] = field(default_factory=dict)
    seconds: float = 0.0
    num_resumed: int = 0
    num_empty: int = 0
    num_parts: int = 0
    shard_index: int = 0
    num_shards: int = 1
    source: str = ""

    def as_dict(self) -> dict[str, Any]:
        return {"out": str(self.out), "takes": self.num_takes, "done": self.num_done, "failed": len(self.failed),
                "segments": self.num_segments, "skipped": self.skips.as_dict(), "seconds": round(self.seconds, 2),
                "resumed": self.num_resumed, "empty": self.num_empty, "parts": self.num_parts,
                "shard": self.shard_index, "num_shards": self.num_shards,
                "failed_takes": dict(sorted(self.failed.items()))}

    def report(self) -> str:
        """A few lines for the end of a run: done / resumed / failed takes and skip reasons."""
        head = (f"extract {self.source} shard {self.shard_index + 1}/{self.num_shards}: {self.num_takes} takes — "
                f"{self.num_done} done ({self.num_resumed} from an earlier run), {len(self.failed)} failed, "
                f"{self.num_empty} without any segment; {self.num_segments} segments in {self.num_parts} parts; "
                f"{self.seconds:.1f} s -> {self.out}")
        lines = [head]
        reasons: dict[str, list[str]] = {}
        for uid, r in sorted(self.failed.items()):
            reasons.setdefault(r, []).append(uid)
        for r, uids in sorted(reasons.items()):
            lines.append(f"  failed: {len(uids)} take(s) {r} (e.g. {', '.join(uids[:3])})")
        for r, n in sorted(self.skips.counts.items()):
            if not r.startswith("takes failed"):
                ex = self.skips.examples.get(r, [])
                lines.append(f"  {r}: {n}" + (f" (e.g. {', '.join(ex)})" if ex else ""))
        return "\n".join(lines)


def results_to_table(results: list[TakeResult]) -> tuple[pd.DataFrame, np.ndarray]:
    """Assemble successful take results into (metadata, embeddings), ordered by take and time."""
    metas, embs = [], []
    for r in sorted(results, key=lambda r: r.take.take_uid):
        if r.error is not None or not r.segment_positions:
            continue
        df = takes_to_frame([r.take]).iloc[r.segment_positions]
        metas.append(df)
        embs.append(np.asarray(r.embeddings, dtype=np.float32))
    if not metas:
        return takes_to_frame([]), np.zeros((0, 0), np.float32)
    meta = pd.concat(metas, ignore_index=True)
    emb = np.concatenate(embs)
    order = np.lexsort((meta["start_time"].to_numpy(), meta["take_uid"].to_numpy()))
    return meta.iloc[order].reset_index(drop=True), emb[order]


# -- planning ----------------------------------------------------------------------------------

def plan_parts(takes: list[Take], takes_per_part: int) -> list[list[Take]]:
    """All takes sorted by take_uid, cut into parts of ``takes_per_part`` (part ``c`` -> shard ``c % n``)."""
    if takes_per_part < 1:
        raise LatmosConfigError(f"takes_per_part must be >= 1, not {takes_per_part}")
    ordered = sorted(takes, key=lambda t: t.take_uid)
    return [ordered[i:i + takes_per_part] for i in range(0, len(ordered), takes_per_part)]


def _takes_digest(takes: list[Take]) -> str:
    h = hashlib.sha256()
    for t in sorted(takes, key=lambda t: t.take_uid):
        h.update(json.dumps([t.take_uid, t.take_name, t.scenario, t.split, t.duration_sec,
                             [[s.start_time, s.end_time, s.step_unique_id, s.step_id, s.step_name, s.step_description,
                               s.is_essential] for s in t.segments]], default=str).encode())
    return h.hexdigest()


def _file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _part_name(c: int) -> str:
    return f"part-{c:05d}.parquet"


def _manifest_path(work: Path, shard: int, n: int) -> Path:
    return work / MANIFEST_DIR / f"shard-{shard:04d}-of-{n:04d}.json"


def _read_manifests(work: Path) -> list[tuple[Path, dict[str, Any]]]:
    d = work / MANIFEST_DIR
    out = []
    if d.is_dir():
        for p in sorted(d.glob("shard-*.json")):
            try:
                m = read_json(p)
            except LatmosDataError:
                continue  # an unreadable manifest is ignored: its parts are recomputed
            if isinstance(m, dict) and isinstance(m.get("parts"), dict):
                out.append((p, m))
    return out


def _clear(work: Path) -> None:
    # parts, and the hidden embedding caches that older versions wrote beside them
    for p in [*work.glob("part-*.parquet"), *work.glob(".part-*.embeddings.arrow")]:
        p.unlink(missing_ok=True)
    shutil.rmtree(work / MANIFEST_DIR, ignore_errors=True)


def _take_record(r: TakeResult) -> dict[str, Any]:
    rec: dict[str, Any] = {"segments": len(r.segment_positions)}
    if r.error is not None:
        rec.update(status="failed", reason=r.error)
    else:
        rec["status"] = "done" if r.segment_positions else "empty"
    if r.skipped:
        rec["skipped"] = [[int(p), s] for p, s in r.skipped]
    notes = getattr(r, "notes", None)
    if notes:
        rec["notes"] = [[int(p), s] for p, s in notes]
    return rec


# -- the job -----------------------------------------------------------------------------------

def extract_features(source: str, root: str | Path, out: str | Path, splits: tuple[str, ...] = ("train", "val"),
                     options: dict[str, Any] | None = None, progress: bool = True, *,
                     model: str | None = None, modality: str | None = None, pretrained: str | None = None,
                     revision: str | None = None, device: str | None = None, batch_size: int | None = None,
                     precision: str | None = None, num_workers: int | None = None, frames: int | None = None,
                     text_conditioned_on_video: bool = False, video_source: str | None = None,
                     shard_index: int = 0, num_shards: int = 1, takes_per_part: int = 16,
                     overwrite: bool = False) -> ExtractSummary:
    """Extract segment embeddings of ``splits`` under ``root`` with ``source`` into ``out``.

    Args:
        source: registered source name (``omnivore``, ``egovlpv2``, ``xclip``, ``open_clip``).
        root: Ego-Exo4D download root (annotations + features or videos).
        out: output directory of part files, or a ``.parquet`` / ``.arrow`` file (module docstring).
        splits: raw key-step splits to read.
        options: keyword arguments of the source's constructor (merged under the explicit ones below).
        progress: show a progress bar (segments/s and ETA).
        model, modality, pretrained, revision, device, batch_size, precision, num_workers, frames,
        text_conditioned_on_video, video_source: source options, passed on only when set (None/False);
            a source that does not take one raises :class:`LatmosConfigError`.
        shard_index, num_shards: this process extracts parts ``c`` with ``c % num_shards == shard_index``.
        takes_per_part: takes per part file (the resume unit; part of the output's identity).
        overwrite: clear an output directory made with other settings instead of refusing.

    Returns:
        :class:`ExtractSummary` of this shard; raises :class:`LatmosDataError` if the shard had takes
        and none produced a segment.
    """
    t0 = time.perf_counter()
    root, out = Path(root), Path(out)
    if num_shards < 1 or not 0 <= shard_index < num_shards:
        raise LatmosConfigError(f"shard_index must be in [0, {num_shards}) and num_shards >= 1 "
                                f"(got {shard_index}/{num_shards})")
    single_file = out.suffix in (".parquet", ".arrow")  # .arrow: the memory-mapped second format
    if single_file and num_shards > 1:
        raise LatmosConfigError(f"{out}: a sharded run writes a directory of parts; give --out a directory")
    opts = dict(options or {})
    for k, v in {"model": model, "modality": modality, "pretrained": pretrained, "revision": revision,
                 "device": device, "batch_size": batch_size, "precision": precision, "num_workers": num_workers,
                 "frames": frames, "video_source": video_source}.items():
        if v is not None:
            opts[k] = v
    if text_conditioned_on_video:
        opts["text_conditioned_on_video"] = True

    skips = SkipLog(f"extract {source}")
    takes = load_keystep_takes(root, splits, skips)
    parts = plan_parts(takes, takes_per_part)
    mine = [c for c in range(len(parts)) if c % num_shards == shard_index]
    extractor = get_extractor(source, **opts)
    prov = {k: v for k, v in extractor.provenance().items() if k not in _SHARD_KEYS}
    identity = {"provenance": prov, "splits": list(splits), "takes_per_part": takes_per_part,
                "num_parts": len(parts), "takes_sha256": _takes_digest(takes)}
    fingerprint = hashlib.sha256(json.dumps(identity, sort_keys=True, default=str).encode()).hexdigest()

    work = out.parent / f".{out.name}.parts" if single_file else out
    if single_file and out.exists() and not work.exists() and not overwrite:
        raise LatmosConfigError(f"{out}: a segment table is already there; use a new --out or overwrite")
    try:
        work.mkdir(parents=True, exist_ok=True)
        probe = work / f".write-probe-{os.getpid()}"
        probe.write_bytes(b"")  # a read-only or full output directory fails here, before any extraction
        probe.unlink()
    except OSError as e:
        raise os_error(work, e) from None
    manifests = _read_manifests(work)
    foreign = [p for p, m in manifests if m.get("fingerprint") != fingerprint]
    if foreign:
        if not overwrite:
            raise LatmosConfigError(
                f"{out}: holds parts made with other settings ({foreign[0].name}: source/model/modality/splits/"
                "takes_per_part or the annotations differ); use a new --out or overwrite")
        _clear(work)
        manifests = []

    # finished parts: recorded in any manifest with this fingerprint and present with that hash
    known: dict[int, dict[str, Any]] = {}
    for _, m in manifests:
        for c_str, rec in m["parts"].items():
            known.setdefault(int(c_str), rec)
    own_path = _manifest_path(work, shard_index, num_shards)
    own = next((m for p, m in manifests if p == own_path), None)
    manifest = {"version": MANIFEST_VERSION, "fingerprint": fingerprint, "source": source,
                "shard": shard_index, "num_shards": num_shards, "identity": identity,
                "parts": dict(own["parts"]) if own else {}}
    done: dict[int, dict[str, Any]] = {}
    for c in mine:
        rec = known.get(c)
        if rec is None:
            continue
        f = work / _part_name(c)
        if rec.get("file") is None:
            if not f.exists():
                done[c] = rec
        elif f.is_file() and _file_sha256(f) == rec.get("sha256"):
            done[c] = rec
    pending = [c for c in mine if c not in done]

    shard_prov = {**prov, "shard": shard_index, "num_shards": num_shards}
    records: dict[int, dict[str, Any]] = dict(done)
    n_seg = sum(len(t.segments) for c in pending for t in parts[c])
    desc = f"extract {source}" + (f" [{shard_index + 1}/{num_shards}]" if num_shards > 1 else "")
    with progress_bar(total=n_seg, desc=desc, unit="seg", enable=progress) as bar:
        if pending:
            need = {c: {t.take_uid for t in parts[c]} for c in pending}
            part_of = {t.take_uid: c for c in pending for t in parts[c]}
            got: dict[int, list[TakeResult]] = {c: [] for c in pending}
            n_ok = n_fail = 0
            for r in extractor.extract_groups(root, [parts[c] for c in pending]):
                c = part_of[r.take.take_uid]
                got[c].append(r)
                need[c].discard(r.take.take_uid)
                n_ok += r.error is None
                n_fail += r.error is not None
                bar.update(len(r.take.segments))
                bar.set_postfix(takes=n_ok, failed=n_fail, refresh=False)
                if not need[c]:
                    try:  # disk full, permission: one line naming the path; atomic writes leave no partial part
                        records[c] = _finish_part(work, c, got.pop(c), shard_prov, manifest, own_path)
                    except OSError as e:
                        raise os_error(work / _part_name(c), e) from None
            missing = [c for c in need if need[c]]
            if missing:
                raise RuntimeError(f"source {source!r} did not yield every take (parts {missing[:5]})")

    # the summary over all of this shard's parts (resumed ones from their manifest records)
    failed: dict[str, str] = {}
    n_done = n_resumed = n_empty = n_rows = n_files = 0
    for c in mine:
        rec = records[c]
        n_rows += int(rec.get("rows", 0))
        n_files += rec.get("file") is not None
        for uid, tr in rec["takes"].items():
            status = tr.get("status")
            if status == "failed":
                failed[uid] = tr.get("reason", "failed")
                skips.add(f"takes failed: {tr.get('reason', 'failed')}", uid)
            elif status == "done":
                n_done += 1
                n_resumed += c in done
            else:
                n_empty += 1
            for _, reason in tr.get("skipped", []):
                skips.add(f"segments skipped: {reason}", uid)
            for _, note in tr.get("notes", []):
                skips.add(note, uid)  # counted, not skipped (e.g. segments clamped at the video end)
    n_takes = sum(len(parts[c]) for c in mine)
    if n_takes and n_rows == 0:
        if single_file:
            shutil.rmtree(work, ignore_errors=True)
        raise LatmosDataError(f"{root}: no segment embeddings produced by {source} ({skips.summary()})")
    if single_file:
        files = [work / _part_name(c) for c in range(len(parts)) if records[c].get("file")]
        tables = [read_segment_table(f) for f in files]
        meta = pd.concat([t.meta for t in tables], ignore_index=True)
        emb = np.concatenate([t.embeddings for t in tables])
        try:
            write_segment_table(out, meta, emb, prov)
        except OSError as e:
            raise os_error(out, e) from None
        shutil.rmtree(work, ignore_errors=True)
        n_files = 1
    return ExtractSummary(out, n_takes, n_done, n_rows, skips, failed, time.perf_counter() - t0, n_resumed,
                          n_empty, n_files, shard_index, num_shards, source)


def _finish_part(work: Path, c: int, results: list[TakeResult], prov: dict[str, Any], manifest: dict[str, Any],
                 manifest_path: Path) -> dict[str, Any]:
    """Write part ``c`` (atomically), then record it in the shard manifest (atomically)."""
    meta, emb = results_to_table(results)
    f = work / _part_name(c)
    rec: dict[str, Any] = {"rows": len(meta),
                           "takes": {r.take.take_uid: _take_record(r) for r in sorted(results,
                                                                                      key=lambda r: r.take.take_uid)}}
    if len(meta):
        write_segment_table(f, meta, emb, prov)
        rec.update(file=f.name, sha256=_file_sha256(f))
    else:
        f.unlink(missing_ok=True)
        rec.update(file=None, sha256=None)
    manifest["parts"][str(c)] = rec
    manifest["parts"] = dict(sorted(manifest["parts"].items(), key=lambda kv: int(kv[0])))
    atomic_write_json(manifest_path, manifest)
    return rec
