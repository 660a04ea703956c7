"""Output directories that never mix runs: a ``MANIFEST.json`` and a lock per stage directory.

:func:`stage_output` is the context manager every main-job stage runs in::

    with stage_output(out_dir, "train", inputs={"features": digest, ...}, config=cfg, force=force):
        ...write files...

On entry it takes the directory's lock (``.latmos.lock``, holding the owner's pid and host; an
``flock`` so a killed owner never leaves it held: a lock file of a dead process is *stale* and taken
over), then compares the directory with what is asked for. The directory is accepted when it is
new or empty, or its manifest names the same stage (or a ``compatible`` one) with the same inputs
(same digests) and the same config. Anything else (another stage's output,
another input's, another config's, or files no stage wrote) raises a one-line
:class:`LatmosDataError` unless ``force``, which clears the directory first. A rerun of the same
stage with the same inputs and config replaces its previous output (cleared first, so old
checkpoints or plots never sit beside new ones) unless ``resume`` keeps it. The manifest says
``"status": "running"`` while the stage works and ``"complete"`` only once it returned, so an
interrupted stage never looks finished. OS errors (read-only directory, permission, disk full) are
one-line errors naming the path.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import hashlib
import json
import os
import shutil
import socket
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Any

from pipeline.core.errors import LatmosDataError
from pipeline.core.io import atomic_write_json

__all__ = ["MANIFEST", "LOCK", "stage_output", "read_manifest", "files_digest", "os_error"]

MANIFEST = "MANIFEST.json"
LOCK = ".latmos.lock"
_HELD: dict[Path, list] = {}  # directory -> [fd, depth]: re-entrant within one process


def os_error(path: str | Path, e: OSError) -> LatmosDataError:
    """A one-line error for an OS failure on ``path`` (read-only, permission, disk full, ...)."""
    what = {errno.ENOSPC: "no space left on the device", errno.EROFS: "read-only file system",
            errno.EACCES: "permission denied", errno.EPERM: "permission denied",
            errno.EDQUOT: "disk quota exceeded"}.get(e.errno or -1, e.strerror or type(e).__name__)
    return LatmosDataError(f"{Path(e.filename) if e.filename else path}: {what}")


def files_digest(paths: Iterable[str | Path], root: str | Path | None = None) -> str:
    """SHA-256 over the bytes of ``paths`` (and their names relative to ``root``), in order."""
    h = hashlib.sha256()
    for p in paths:
        p = Path(p)
        h.update((str(p.relative_to(root)) if root else p.name).encode() + b"\0")
        try:
            with p.open("rb") as f:
                h.update(hashlib.file_digest(f, "sha256").digest())
        except FileNotFoundError:
            raise LatmosDataError(f"{p}: file not found") from None
        except OSError as e:
            raise os_error(p, e) from None
    return h.hexdigest()


def _config_digest(config: Any) -> str:
    return hashlib.sha256(json.dumps(config, sort_keys=True, default=str).encode()).hexdigest()


def read_manifest(path: str | Path) -> dict[str, Any] | None:
    """The manifest of a directory, or None when it has none (an unreadable one is an error)."""
    f = Path(path) / MANIFEST
    if not f.is_file():
        return None
    try:
        m = json.loads(f.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError):
        m = None
    if not isinstance(m, dict) or "stage" not in m:
        raise LatmosDataError(f"{f}: not a LATMOS manifest (malformed); --force clears the directory")
    return m


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[str | None]:
    """Hold ``path/.latmos.lock``; yields a note when a stale lock of a dead process was taken over."""
    key = path.resolve()
    if key in _HELD:  # the same process, e.g. ``run`` and its evaluate stage in one directory
        _HELD[key][1] += 1
        try:
            yield None
        finally:
            _HELD[key][1] -= 1
        return
    lock = path / LOCK
    while True:
        try:
            fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o666)
        except OSError as e:
            raise os_error(path, e) from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.read(fd, 200).decode(errors="replace").split()
            os.close(fd)
            who = f"pid {owner[0]} on {owner[1]}" if len(owner) >= 2 else "another process"
            raise LatmosDataError(f"{path}: in use by another latmos run ({who}); wait for it to finish or use "
                                  "another --out") from None
        try:  # the file we locked must still be the lock (its last owner may have removed it meanwhile)
            if os.fstat(fd).st_ino == os.stat(lock).st_ino:
                break
        except FileNotFoundError:
            pass
        os.close(fd)
    note = None
    old = os.read(fd, 200).decode(errors="replace").split()
    if old and old[0].isdigit():  # a lock file nobody holds: its owner died without cleaning up
        alive = len(old) >= 2 and old[1] == socket.gethostname() and _pid_alive(int(old[0]))
        note = f"took over the stale lock of pid {old[0]}" + (" (alive, but not holding it)" if alive else "")
    try:
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()} {socket.gethostname()} {time.time():.0f}\n".encode(), 0)
    except OSError as e:
        os.close(fd)
        raise os_error(lock, e) from None
    _HELD[key] = [fd, 1]
    try:
        yield note
    finally:
        del _HELD[key]
        with contextlib.suppress(OSError):
            lock.unlink()
        os.close(fd)


def _foreign_entries(path: Path, keep_nested: bool) -> list[Path]:
    """Entries that a clear would remove: all but the lock, the manifest, temporary files and, with
    ``keep_nested``, stage directories nested inside with their own manifest."""
    out = []
    for e in sorted(path.iterdir()):
        if e.name in (LOCK, MANIFEST) or e.name.startswith(".") and e.name.endswith(".tmp"):
            continue
        if keep_nested and e.is_dir() and (e / MANIFEST).is_file():
            continue
        out.append(e)
    return out


def _clear(path: Path, inputs_paths: Iterable[str | Path], keep_nested: bool) -> None:
    entries = _foreign_entries(path, keep_nested)
    for p in inputs_paths:
        rp = Path(p).resolve()
        for e in entries:
            if rp == e.resolve() or e.resolve() in rp.parents:
                raise LatmosDataError(f"{path}: clearing it would delete the input {p}; use another --out")
    try:
        for e in entries:
            if e.is_dir() and not e.is_symlink():
                shutil.rmtree(e)
            else:
                e.unlink()
        (path / MANIFEST).unlink(missing_ok=True)
    except OSError as e:
        raise os_error(path, e) from None


@contextlib.contextmanager
def stage_output(path: str | Path, stage: str, inputs: dict[str, str] | None = None, config: Any = None,
                 force: bool = False, resume: bool = False, compatible: tuple[str, ...] = (),
                 input_paths: Iterable[str | Path] = (), keep_nested: bool = False) -> Iterator[dict[str, Any]]:
    """Claim ``path`` for ``stage`` (module docstring); yields the manifest dict (add keys to record).

    Args:
        path: the stage's output directory (created).
        stage: the stage's name, recorded and compared.
        inputs: input name -> digest (e.g. ``{"features": table_digest(...)}``); compared on the
            names both manifests have.
        config: the stage's settings (JSON-able), compared by digest.
        force: clear a directory that holds anything else instead of refusing.
        resume: keep the directory's files (a resumed training).
        compatible: other stages whose directory this stage may write into (evaluate into ``run``'s).
        input_paths: inputs that must never be cleared (a directory that holds one is refused).
        keep_nested: a clear keeps subdirectories that hold their own manifest.
    """
    from pipeline import __version__

    path = Path(path)
    inputs = dict(inputs or {})
    input_paths = list(input_paths)
    created = not path.exists()
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise os_error(path, e) from None
    if not path.is_dir():
        raise LatmosDataError(f"{path}: not a directory")
    failed_empty = False
    try:
        with _locked(path) as note:
            old = read_manifest(path)
            cdig = _config_digest(config)
            problem = None
            if old is not None:
                if old["stage"] not in (stage, *compatible):
                    problem = f"holds the output of stage {old['stage']!r}"
                else:
                    for k in sorted(set(inputs) & set(old.get("inputs") or {})):
                        if old["inputs"][k] != inputs[k]:
                            problem = f"holds {old['stage']} output made from another {k} (sha256 {old['inputs'][k][:12]}…)"
                            break
                    if problem is None and old["stage"] == stage and old.get("config_sha256") != cdig:
                        problem = f"holds {stage} output made with another config"
            elif _foreign_entries(path, keep_nested):
                problem = f"holds files that no latmos stage recorded (e.g. {_foreign_entries(path, keep_nested)[0].name})"
            if problem is not None and not force:
                raise LatmosDataError(f"{path}: {problem}; use another --out, or --force to clear it")
            if problem is not None or (old is not None and old["stage"] == stage and not resume):
                _clear(path, input_paths, keep_nested)
                old = None
            if old is not None and old["stage"] != stage:  # writing into a compatible stage's directory
                manifest = old
                manifest.setdefault("also", {})[stage] = {"inputs": inputs, "config_sha256": cdig}
            else:
                manifest = {"stage": stage, "status": "running", "inputs": inputs,
                            "input_paths": [str(x) for x in input_paths], "config": config,
                            "config_sha256": cdig, "latmos_version": __version__, "pid": os.getpid(),
                            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
                if note:
                    manifest["lock_note"] = note
            try:
                atomic_write_json(path / MANIFEST, manifest)
            except OSError as e:
                raise os_error(path, e) from None
            try:
                yield manifest
            except BaseException as e:
                # a stage that failed before writing anything leaves the directory as it found it
                if manifest.get("stage") == stage and not _foreign_entries(path, False):
                    with contextlib.suppress(OSError):
                        (path / MANIFEST).unlink()
                    failed_empty = True
                if isinstance(e, OSError):
                    raise os_error(path, e) from None
                raise
            if manifest.get("stage") == stage:
                manifest["status"] = "complete"
                manifest["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S%z")
            try:
                atomic_write_json(path / MANIFEST, manifest)
            except OSError as e:
                raise os_error(path, e) from None
    finally:
        if failed_empty and created:
            with contextlib.suppress(OSError):
                path.rmdir()
