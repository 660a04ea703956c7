"""One configuration mechanism for every application: typed dataclass sections, packaged named
configs as YAML files, overrides as ``key=value`` (``--set``) or a dotted mapping, validation in one
place.

Loading and merging are OmegaConf's structured configs: the dataclass is the schema, so a value of
the wrong type or an unknown key is refused on merge. (OmegaConf rather than jsonargparse: the
configs stay plain dataclasses that library functions take, independent of argparse; it is what
Hydra and lightning-hydra-template build on.) After the merge, every dataclass in the tree
that defines ``validate(self)`` is asked for its cross-field rules (e.g. heads dividing the hidden
size); it raises :class:`~pipeline.core.errors.LatmosConfigError` with a message that starts with the
field's name (``num_heads: 3 does not divide hidden_dim 128``), and the loader puts the section's
path and the origin in front. Every failure is one line naming the file (or ``--set``) and the key::

    cfg = load_typed(RunConfig, "demo", package="pipeline", folder="configs", overrides=["seed=1"])
    to_yaml(cfg); config_digest(cfg)
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from collections.abc import Mapping, Sequence
from importlib import resources
from pathlib import Path
from typing import Any, TypeVar

import yaml
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from pipeline.core.errors import LatmosConfigError

__all__ = ["load_typed", "packaged_names", "resolve_source", "to_dict", "to_yaml", "config_digest",
           "parse_set", "parse_seeds"]

T = TypeVar("T")


def packaged_names(package: str, folder: str) -> list[str]:
    """The names of the YAML configs packaged in ``package/folder`` (without ``.yaml``)."""
    root = resources.files(package) / folder
    return sorted(f.name[:-5] for f in root.iterdir() if f.name.endswith(".yaml"))


def resolve_source(source: str | Path, package: str, folder: str) -> tuple[str, str]:
    """``(yaml text, origin)`` of a packaged config name or a YAML path."""
    p = Path(source)
    if p.suffix in (".yaml", ".yml") or p.exists():
        if not p.is_file():
            raise LatmosConfigError(f"{p}: config file not found")
        try:
            return p.read_text(), str(p)
        except (OSError, UnicodeDecodeError) as e:
            raise LatmosConfigError(f"{p}: cannot read ({e.__class__.__name__})") from None
    res = resources.files(package) / folder / f"{source}.yaml"
    if not res.is_file():
        raise LatmosConfigError(f"unknown config {str(source)!r}; packaged configs: "
                                f"{', '.join(packaged_names(package, folder))}")
    return res.read_text(), f"{folder}/{source}.yaml"


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` (``--set``) → ``{"a.b": 1, "c": "x"}``; values are YAML scalars."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise LatmosConfigError(f"--set {item!r}: expected key=value")
        try:
            out[key.strip()] = yaml.safe_load(value) if value.strip() else None
        except yaml.YAMLError:
            out[key.strip()] = value
    return out


def _nested(dotted: Mapping[str, Any]) -> dict[str, Any]:
    tree: dict[str, Any] = {}
    for key, value in dotted.items():
        node = tree
        *parents, leaf = key.split(".")
        for part in parents:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise LatmosConfigError(f"--set {key}: {part!r} is not a section")
            node = nxt
        node[leaf] = value
    return tree


def _one_line(e: OmegaConfBaseException) -> str:
    key = getattr(e, "full_key", None)
    msg = str(getattr(e, "msg", None) or e).splitlines()[0]
    return f"{key}: {msg}" if key else msg


def _validate(obj: Any, origin: str, path: str = "") -> None:
    """Ask every dataclass in the tree (children first) for its ``validate()`` rules; a message is
    prefixed with the section's dotted path (``model.num_heads: ...``) and the origin."""
    if not dataclasses.is_dataclass(obj):
        return
    for f in dataclasses.fields(obj):
        _validate(getattr(obj, f.name), origin, f"{path}{f.name}.")
    check = getattr(obj, "validate", None)
    if callable(check):
        try:
            check()
        except LatmosConfigError as e:
            msg = str(e) if str(e).startswith(path) else f"{path}{e}"
            raise LatmosConfigError(f"{origin}: {msg}") from None


def load_typed(schema: type[T], source: str | Path | None = None, *, package: str = "pipeline",
               folder: str = "configs", overrides: Sequence[str] | Mapping[str, Any] | None = None,
               flags: Mapping[str, Any] | None = None) -> T:
    """Build a ``schema`` instance. Layers, a later one winning: the schema's defaults; the YAML of
    ``source`` (a packaged name or a path; None = defaults only); ``flags``, the values of a
    command's shortcut flags as dotted keys (None = flag not given); ``overrides`` (``--set``
    strings, or a mapping of dotted keys whose None values are skipped)."""
    base = OmegaConf.structured(schema)
    layers: list[tuple[Any, str]] = []
    if source:
        text, origin = resolve_source(source, package, folder)
        try:
            raw = yaml.safe_load(text) or {}
        except yaml.YAMLError as e:
            raise LatmosConfigError(f"{origin}: invalid YAML ({str(e).splitlines()[0]})") from None
        if not isinstance(raw, dict):
            raise LatmosConfigError(f"{origin}: expected a mapping at the top level")
        layers.append((raw, origin))
    given = {k: v for k, v in (flags or {}).items() if v is not None}
    if given:
        layers.append((_nested(given), "flags"))
    if overrides:
        if isinstance(overrides, Mapping):  # a mapping skips None values; --set strings keep them
            dotted = {k: v for k, v in overrides.items() if v is not None}
        else:
            dotted = parse_set(overrides)
        if dotted:
            layers.append((_nested(dotted), "--set"))
    cfg = base
    for raw, origin in layers:
        try:
            cfg = OmegaConf.merge(cfg, OmegaConf.create(raw))
        except OmegaConfBaseException as e:
            raise LatmosConfigError(f"{origin}: {_one_line(e)}") from None
    merged = " + ".join(origin for _, origin in layers) or "defaults"  # a rule may span several layers
    try:
        obj = OmegaConf.to_object(cfg)
    except OmegaConfBaseException as e:
        raise LatmosConfigError(f"{merged}: {_one_line(e)}") from None
    _validate(obj, merged)
    return obj  # type: ignore[return-value]


def to_dict(obj: Any) -> dict[str, Any]:
    """A config dataclass as plain data (what :func:`to_yaml` writes)."""
    return dataclasses.asdict(obj)


def to_yaml(obj: Any) -> str:
    """The resolved config as YAML (saved beside every output)."""
    return yaml.safe_dump(to_dict(obj), sort_keys=False)


def config_digest(obj: Any) -> str:
    """sha256 of the canonical JSON of a resolved config (sorted keys, no whitespace)."""
    data = obj if isinstance(obj, dict) else to_dict(obj)
    return hashlib.sha256(json.dumps(data, sort_keys=True, separators=(",", ":"), default=str).encode()).hexdigest()


def parse_seeds(text: str) -> list[int]:
    """``"0-35"``, ``"1000-1199"``, ``"1,2,5-7"`` → a sorted list of distinct seeds."""
    seeds: set[int] = set()
    for part in str(text).split(","):
        part = part.strip()
        if not part:
            continue
        try:
            if "-" in part[1:]:
                a, b = part.split("-", 1) if not part.startswith("-") else (part, "")
                lo, hi = int(a), int(b)
                if hi < lo:
                    raise ValueError
                seeds.update(range(lo, hi + 1))
            else:
                seeds.add(int(part))
        except ValueError:
            raise LatmosConfigError(f"bad seed range {part!r}; use e.g. 0-35 or 1,2,5-7") from None
    if not seeds:
        raise LatmosConfigError(f"no seeds in {text!r}")
    if min(seeds) < 0:
        raise LatmosConfigError("seeds must be >= 0")
    return sorted(seeds)
