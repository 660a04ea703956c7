"""The LATMOS exception hierarchy.

Every error a user can cause (bad files, bad arguments) is a :class:`LatmosError` whose message is
one line naming the file or record and the problem. The CLI prints ``error: <message>`` and exits
with status 2.
"""

from __future__ import annotations


class LatmosError(Exception):
    """Base class of all user-facing LATMOS errors."""


class LatmosDataError(LatmosError):
    """A data file is missing, malformed or inconsistent with what was asked for."""


class LatmosConfigError(LatmosError):
    """A configuration or argument value is invalid."""


class LatmosModelError(LatmosError):
    """A model directory is not a LATMOS TaskModel or does not fit the data."""
