"""The ``latmos`` command line: a thin layer over the stage functions.

Every subcommand parses its arguments, calls one library function and prints its result by the
output rule of :mod:`pipeline.cli.common` (a short summary on stdout, one JSON object with
``--json``). Errors that a user can cause (:class:`pipeline.core.errors.LatmosError`, and usage
errors) print as one line, ``error: ...``, and exit with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable

from pipeline.core.errors import LatmosError

# Subcommand groups, one module per part of the command line; each defines
# ``add_subparser(subparsers)`` which registers the command and sets ``func`` (args -> exit code).
_GROUPS = ["pipeline.cli.job", "pipeline.cli.automata", "pipeline.cli.plan"]


class _Parser(argparse.ArgumentParser):
    """Usage errors as one line (``error: latmos train: argument --epochs: 0 is not >= 1``), exit 2."""

    def error(self, message: str):
        print(f"error: {self.prog}: {message}", file=sys.stderr)
        sys.exit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="latmos", description="LATMOS: latent automaton task models (main job, video extraction, automata benchmark, DoorKey planning).")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for mod in _GROUPS:
        try:
            module = importlib.import_module(mod)
        except ModuleNotFoundError as e:
            if e.name and (mod == e.name or mod.startswith(e.name + ".")):  # group not part of this build
                continue
            raise
        module.add_subparser(sub)
    return parser


def _quiet_known_warnings() -> None:
    """Hide third-party notices that say nothing about the user's run (shown once per epoch otherwise)."""
    import logging
    import warnings

    warnings.filterwarnings("ignore", message=r".*isinstance\(treespec, LeafSpec\).*")
    warnings.filterwarnings("ignore", message=r".*callbacks used to create the checkpoint need to be provided.*")
    warnings.filterwarnings("ignore", message=r".*does not have many workers.*")
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(
        lambda r: "litlogger" not in r.getMessage() and "litmodels" not in r.getMessage())


def main(argv: list[str] | None = None) -> int:
    _quiet_known_warnings()
    parser = build_parser()
    args = parser.parse_args(argv)
    func: Callable[[argparse.Namespace], int] = args.func
    try:
        return int(func(args) or 0)
    except LatmosError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
