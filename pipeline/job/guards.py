"""Provenance and output-directory guards of the main job's stages (one decorator per stage).

:func:`guarded` wraps a stage function of :mod:`pipeline.job.run`: before the stage runs it
computes the digests of the stage's inputs (the segment table's :func:`table_digest`, the augment
tables' and the model's file digests), refuses inputs that were made from another segment table
(the augment stage's and the train stage's manifests record the table's digest; a model records it
in its config's ``meta.features_sha256``), and claims the output directory
(:func:`pipeline.core.outdir.stage_output`: manifest, lock, ``force``). Each refusal is one line
naming the file.
"""

from __future__ import annotations

import functools
import inspect
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

from pipeline.core.errors import LatmosDataError
from pipeline.core.outdir import files_digest, read_manifest, stage_output
from pipeline.egoexo.store import table_digest

__all__ = ["guarded", "features_digest", "augment_digest", "model_digest", "check_rows"]

F = TypeVar("F", bound=Callable[..., Any])
_DIGESTS: dict[tuple, str] = {}


def features_digest(features: str | Path) -> str:
    """:func:`table_digest`, memoised per file state (path, size, mtime, inode) within a process."""
    from pipeline.egoexo.store import table_files

    key = tuple((str(f.resolve()), st.st_size, st.st_mtime_ns, st.st_ino)
                for f in table_files(features) for st in [f.stat()])
    if key not in _DIGESTS:
        _DIGESTS[key] = table_digest(features)
    return _DIGESTS[key]


def augment_digest(augment_dir: str | Path) -> str:
    d = Path(augment_dir)
    return files_digest([d / "train.parquet", d / "val.parquet"])


def model_digest(model_dir: str | Path) -> str:
    d = Path(model_dir)
    if not d.is_dir():
        raise LatmosDataError(f"{d}: model directory not found")
    return files_digest(sorted(f for f in d.iterdir() if f.is_file()))


def _augment_features(augment_dir: Path) -> str | None:
    m = read_manifest(augment_dir)
    return (m or {}).get("inputs", {}).get("features")


def _model_features(model_dir: Path) -> str | None:
    try:
        cfg = json.loads((model_dir / "config.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None  # TaskModel.from_pretrained reports it
    meta = cfg.get("meta") if isinstance(cfg, dict) else None
    return meta.get("features_sha256") if isinstance(meta, dict) else None


def _same_table(what: Path, recorded: str | None, digest: str, features: Any, kind: str) -> None:
    if recorded is None:
        print(f"warning: {what}: no record of the segment table it was made from (older output); "
              f"cannot check it against {features}", file=sys.stderr)
    elif recorded != digest:
        raise LatmosDataError(f"{what}: {kind} another segment table (sha256 {recorded[:12]}…), not "
                              f"{features} (sha256 {digest[:12]}…); rerun the stages from that table")


def check_rows(rows: Any, n: int, path: Path, features: Any) -> None:
    """Sequence rows (an int array) must index the segment table of ``n`` rows."""
    if len(rows) and (rows.max() >= n or rows.min() < 0):
        raise LatmosDataError(f"{path}: row indices outside {features} ({n} rows); rerun augment")


def check_negatives(augment_dir: Path, splits: tuple[str, ...]) -> None:
    """Training and acceptance metrics need negatives: a table made with ``k = 0`` is refused."""
    import pyarrow.parquet as pq

    for split in splits:
        f = augment_dir / f"{split}.parquet"
        try:
            dev = pq.read_table(f, columns=["deviation"]).column(0).to_numpy()
        except FileNotFoundError:
            raise LatmosDataError(f"{f}: sequence table not found") from None
        except Exception as e:  # noqa: BLE001 - any unreadable file is one line
            raise LatmosDataError(f"{f}: not a sequence table ({str(e).splitlines()[0] if str(e) else type(e).__name__})") from None
        if not (dev >= 0).any():
            flag = "--k-train" if split == "train" else "--k-val"
            raise LatmosDataError(f"{f}: no negative sequences (augmented with {flag} 0?); rerun augment with "
                                  f"{flag} >= 1")


# stage -> (output argument, compatible stages, clear keeps nested stage directories)
_STAGES = {"augment": ("out_dir", (), False), "train": ("out_dir", (), False),
           "keystep": ("out_dir", (), False), "evaluate": ("run_dir", ("run",), True),
           "run": ("out", (), False)}
_NOT_CONFIG = {"features", "augment_dir", "model_dir", "out_dir", "run_dir", "out", "progress", "force",
               "ckpt_path", "keystep", "train_dir", "root"}


def _jsonable(v: Any) -> Any:
    from dataclasses import asdict, is_dataclass

    if is_dataclass(v) and not isinstance(v, type):
        return asdict(v)
    if hasattr(v, "to_dict"):
        return v.to_dict()
    return v if isinstance(v, (int, float, str, bool, type(None), list, dict)) else str(v)


def _worker_rank() -> int:
    """This process's rank in a distributed launch (Lightning's DDP launcher or torchrun); 0 otherwise."""
    import os

    ranks = [os.environ.get(k, "0") for k in ("RANK", "LOCAL_RANK", "NODE_RANK")]
    return max(int(r) if r.isdigit() else 0 for r in ranks)


def guarded(stage: str) -> Callable[[F], F]:
    """Decorate a stage function that has a ``force: bool = False`` argument (module docstring)."""
    out_arg, compatible, keep_nested = _STAGES[stage]

    def deco(fn: F) -> F:
        sig = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args: Any, **kwargs: Any) -> Any:
            a = sig.bind(*args, **kwargs)
            a.apply_defaults()
            if _worker_rank() > 0:  # a DDP worker process re-running the command: rank 0 holds the directory
                return fn(*a.args, **a.kwargs)
            p = a.arguments
            inputs: dict[str, str] = {}
            paths: list[Any] = []
            if stage == "run":
                cfg = p["config"]
                if getattr(cfg.data, "features", None):
                    inputs["features"] = features_digest(cfg.data.features)
                    paths.append(cfg.data.features)
                config = _jsonable(cfg)
            else:
                digest = inputs["features"] = features_digest(p["features"])
                paths.append(p["features"])
                if "augment_dir" in p:
                    aug = Path(p["augment_dir"])
                    inputs["augment"] = augment_digest(aug)
                    paths.append(aug)
                    _same_table(aug, _augment_features(aug), digest, p["features"], "augment tables made from")
                    check_negatives(aug, ("train", "val") if stage == "train" else ("val",))
                if "model_dir" in p:
                    md = Path(p["model_dir"])
                    inputs["model"] = model_digest(md)
                    paths.append(md)
                    _same_table(md, _model_features(md), digest, p["features"], "a model trained on")
                for key in ("root", "train_dir"):  # optional inputs, but when given they must exist
                    if p.get(key) is not None and not Path(p[key]).is_dir():
                        raise LatmosDataError(f"{p[key]}: directory not found (given as {key})")
                config = {k: _jsonable(v) for k, v in p.items() if k not in _NOT_CONFIG}
            resume = stage == "train" and p.get("ckpt_path") is not None
            if stage == "train":  # a resumed training may run longer; the rest of its config must be the same
                config["train"] = {k: v for k, v in config["train"].items() if k != "max_epochs"}
            with stage_output(p[out_arg], stage, inputs, config, force=bool(p.get("force")), resume=resume,
                              compatible=compatible, input_paths=paths, keep_nested=keep_nested):
                return fn(*a.args, **a.kwargs)

        return wrapper  # type: ignore[return-value]

    return deco
