"""Small I/O helpers shared by every stage: atomic writes and strict JSON reading."""

from __future__ import annotations

import contextlib
import json
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pipeline.core.errors import LatmosDataError

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_json", "read_json"]


@contextlib.contextmanager
def atomic_path(target: str | Path) -> Iterator[Path]:
    """Yield a temporary path beside ``target``; on success rename it over ``target``.

    A crash or exception leaves ``target`` untouched (the old file or nothing) and removes the
    temporary file, so a rerun never reads a half-written file. The temporary file is created the
    way ``open`` creates a new file (mode 0666, which the kernel reduces by the umask), not with
    ``mkstemp``'s private 0600, so results are as readable as any other file the user writes.
    """
    target = Path(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    while True:  # O_EXCL: a name no one else holds (a clash of 64 random bits only retries)
        tmp_path = target.parent / f".{target.name}.{secrets.token_hex(8)}.tmp"
        try:
            os.close(os.open(tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            break
        except FileExistsError:
            continue
    try:
        yield tmp_path
        os.replace(tmp_path, target)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def atomic_write_text(target: str | Path, text: str) -> Path:
    with atomic_path(target) as tmp:
        tmp.write_text(text)
    return Path(target)


def atomic_write_json(target: str | Path, obj: Any) -> Path:
    return atomic_write_text(target, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(o: Any) -> Any:
    import numpy as np

    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: str | Path) -> Any:
    """Read a JSON file; a missing, truncated or malformed file raises a one-line LatmosDataError."""
    path = Path(path)
    if not path.is_file():
        raise LatmosDataError(f"{path}: file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise LatmosDataError(f"{path}: malformed JSON ({e.msg} at line {e.lineno}, column {e.colno})") from None
    except UnicodeDecodeError:
        raise LatmosDataError(f"{path}: not UTF-8 text") from None
