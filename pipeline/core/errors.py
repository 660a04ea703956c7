"""The LATMOS exception hierarchy.

Every error a user can cause (bad files, bad arguments) is a :class:`LatmosError` whose message is
one line naming the file or record and the problem. The CLI prints ``error: <message>`` and exits
with status 2.
"""

from __future__ import annotations

import math
import numbers


class LatmosError(Exception):
    """Base class of all user-facing LATMOS errors."""


class LatmosDataError(LatmosError):
    """A data file is missing, malformed or inconsistent with what was asked for."""


class LatmosConfigError(LatmosError):
    """A configuration or argument value is invalid."""


class LatmosModelError(LatmosError):
    """A model directory is not a LATMOS TaskModel or does not fit the data."""


def is_int(value: object, low: int = 1) -> bool:
    """An integer ``>= low`` (numpy integers count; ``bool`` does not)."""
    return isinstance(value, numbers.Integral) and not isinstance(value, bool) and value >= low


def require_int(name: str, value: object, low: int = 1, none_ok: bool = False) -> None:
    """A setting that must be an integer ``>= low`` (:func:`is_int`); with ``none_ok``, ``None`` is
    accepted too."""
    if none_ok and value is None:
        return
    if not is_int(value, low):
        raise LatmosConfigError(f"{name} must be {'None or ' if none_ok else ''}an integer >= {low}, got {value!r}")


def require_real(name: str, value: object, low: float = 0.0, strict: bool = True, allow_inf: bool = False,
                 kind: str = "a finite number") -> None:
    """A setting that must be a finite real ``> low`` (``>= low`` when not ``strict``); with
    ``allow_inf``, ``inf`` is accepted too (meaning "no cap")."""
    ok = (isinstance(value, numbers.Real) and not isinstance(value, bool)
          and (math.isfinite(value) or (allow_inf and value == math.inf))
          and (value > low if strict else value >= low))
    if not ok:
        bound = f"{'>' if strict else '>='} {low:g}"
        what = f"{bound} (inf = no cap)" if allow_inf else f"{kind} {bound}"
        raise LatmosConfigError(f"{name} must be {what}, got {value!r}")
