"""The flags every part of the command line shares, added alike so that one flag means one thing:

* ``--out DIR`` an output directory; ``--seed N`` one seed; ``--seeds RANGE`` always a range
  (``0-35``, ``1,2,5-7``); ``--epochs N`` (>= 1); ``--no-progress``; ``--json`` machine output on
  stdout; ``--config NAME|PATH`` and ``--set KEY=VALUE`` (repeatable) for the typed configs.
* Old spellings stay as aliases for one release (:func:`add_deprecated_alias`): they work and print
  one ``warning: ... is deprecated`` line to stderr.

The output rule, the same for every command (use :func:`emit`):

* stdout carries the result only. By default a short human summary: a few ``key: value`` lines
  (:func:`summary_lines` of the result, or the command's own short text).
* With ``--json``: exactly one JSON value on stdout (the command's whole result object; a list
  only for commands that list things), nothing else on stdout, so ``latmos ... --json | jq``
  always works.
* Progress bars, warnings, deprecation lines and logs go to stderr; a user error is one
  ``error: <file or flag>: <problem>`` line on stderr and exit status 2.
* Files the command writes (the output directory, with ``config.yaml`` of the resolved config
  where the command takes ``--config``) are the same with or without ``--json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from pipeline.core.config import parse_seeds

__all__ = ["positive_int", "non_negative_int", "non_negative_float", "seed_range", "add_out", "add_seed", "add_seeds", "add_epochs",
           "add_progress", "add_json", "add_config", "add_deprecated_alias", "progress_enabled", "emit",
           "summary_lines", "config_from_args", "save_config"]


def _typed(name: str, check, what: str):
    def conv(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not check(value):
            raise argparse.ArgumentTypeError(f"{value} is not {what}")
        return value

    conv.__name__ = name
    return conv


def non_negative_float(text: str) -> float:
    """argparse type: a real number >= 0 (e.g. negatives per take and position)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"{text} is not >= 0")
    return value


positive_int = _typed("positive_int", lambda v: v >= 1, ">= 1")
non_negative_int = _typed("non_negative_int", lambda v: v >= 0, ">= 0")


def seed_range(text: str) -> list[int]:
    """argparse type of ``--seeds``: a range such as ``0-35`` or ``1,2,5-7`` → sorted seeds."""
    from pipeline.core.errors import LatmosConfigError

    try:
        return parse_seeds(text)
    except LatmosConfigError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


class _Deprecated(argparse.Action):
    """An old spelling: stores like the new flag, and says once that it is deprecated."""

    def __init__(self, option_strings, dest, new: str, store_const: Any = None, **kw) -> None:
        self.new, self.store_const = new, store_const
        if store_const is not None:
            kw["nargs"] = 0
        super().__init__(option_strings, dest, **kw)

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        print(f"warning: {option_string} is deprecated; use {self.new}", file=sys.stderr)
        setattr(namespace, self.dest, self.store_const if self.store_const is not None else values)


def add_deprecated_alias(p: argparse.ArgumentParser, old: str, new: str, dest: str, *, type=None,
                         store_const: Any = None) -> None:
    """``old`` works like ``new`` (same ``dest``) and prints a deprecation line; hidden from --help."""
    kw: dict[str, Any] = {"dest": dest, "new": new, "help": argparse.SUPPRESS, "default": argparse.SUPPRESS}
    if type is not None:
        kw["type"] = type
    p.add_argument(old, action=_Deprecated, store_const=store_const, **kw)


def add_out(p: argparse.ArgumentParser, help: str = "output directory", required: bool = True) -> None:
    p.add_argument("--out", type=Path, required=required, default=None, help=help)


def add_seed(p: argparse.ArgumentParser, default: int | None = 0, help: str = "random seed") -> None:
    p.add_argument("--seed", type=non_negative_int, default=default, help=help)


def add_seeds(p: argparse.ArgumentParser, default: str | None, help: str = "seeds, a range: 0-35 or 1,2,5-7",
              dest: str = "seeds") -> None:
    p.add_argument("--seeds", dest=dest, type=seed_range, default=seed_range(default) if default else None,
                   help=help)


def add_epochs(p: argparse.ArgumentParser, default: int | None = None, help: str = "training epochs (>= 1)",
               old: str | None = "--max-epochs") -> None:
    p.add_argument("--epochs", type=positive_int, default=default, help=help)
    if old:
        add_deprecated_alias(p, old, "--epochs", "epochs", type=positive_int)


def add_progress(p: argparse.ArgumentParser, old: str | None = None) -> None:
    p.add_argument("--no-progress", action="store_true", default=False, help="no progress bar")
    if old:
        add_deprecated_alias(p, old, "--no-progress", "no_progress", store_const=True)


def progress_enabled(args: argparse.Namespace) -> bool:
    return not getattr(args, "no_progress", False)


def add_json(p: argparse.ArgumentParser, help: str = "print one JSON object on stdout") -> None:
    p.add_argument("--json", action="store_true", default=False, help=help)


def add_config(p: argparse.ArgumentParser, default: str | None, help: str = "packaged config name or YAML path") -> None:
    p.add_argument("--config", default=default, help=help)
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value, e.g. --set train.lr=3e-4 (repeatable)")


def config_from_args(schema: type, args: argparse.Namespace, flags: Mapping[str, Any] | None = None, *,
                     package: str = "pipeline", folder: str = "configs") -> Any:
    """The typed config of a command that has :func:`add_config`: ``--config``, then the values of
    its shortcut ``flags`` (dotted keys, None = not given), then ``--set``
    (:func:`pipeline.core.config.load_typed`)."""
    from pipeline.core.config import load_typed

    return load_typed(schema, args.config, package=package, folder=folder, overrides=list(args.overrides),
                      flags=flags)


def save_config(cfg: Any, path: str | Path) -> Path:
    """Write a resolved config as YAML (atomically): to ``path/config.yaml`` for a directory, or to
    ``path`` itself when it ends in ``.yaml``."""
    from pipeline.core.config import to_yaml
    from pipeline.core.io import atomic_write_text

    p = Path(path)
    target = p if p.suffix == ".yaml" else p / "config.yaml"
    target.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(target, to_yaml(cfg))
    return target


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def summary_lines(data: Mapping[str, Any], prefix: str = "") -> list[str]:
    """``key: value`` lines of a result's scalar leaves (nested keys dotted; lists shown by length)."""
    lines: list[str] = []
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            lines.extend(summary_lines(value, name + "."))
        elif isinstance(value, (list, tuple)):
            lines.append(f"{name}: {len(value)} items")
        else:
            lines.append(f"{name}: {_fmt(value)}")
    return lines


def emit(args: argparse.Namespace, result: Mapping[str, Any] | list, human: str | None = None,
         keys: Sequence[str] | None = None) -> None:
    """Print a command's result by the output rule above: the whole ``result`` as one JSON object
    with ``--json``; else ``human`` (the command's own short text) or :func:`summary_lines` of
    ``result`` (of its top-level ``keys`` only, when given)."""
    if getattr(args, "json", False):
        print(json.dumps(result, indent=2, default=str))
    elif human is not None:
        print(human)
    elif isinstance(result, Mapping):
        shown = result if keys is None else {k: result[k] for k in keys if k in result}
        print("\n".join(summary_lines(shown)))
    else:
        print("\n".join(str(r) for r in result))
