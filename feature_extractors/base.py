"""The one small interface every feature source implements, and the registry of sources by name.

An :class:`Extractor` turns takes (:class:`pipeline.egoexo.Take`) into segment embeddings. It
yields one :class:`TakeResult` per take — the embeddings of the segments it could compute and, per
skipped segment or failed take, a reason — so the job layer (:mod:`feature_extractors.job`) can
write the segment table, count skips and resume. An extractor may batch work across takes
internally (video models do); it must yield every take it was given exactly once.

Register a source with ``@register("name")``; :func:`get_extractor` imports the source's module on
first use, so asking for ``omnivore`` never imports transformers.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from pipeline.core.errors import LatmosConfigError
from pipeline.egoexo.readers import Take

__all__ = ["Extractor", "TakeResult", "register", "get_extractor", "available_sources"]


@dataclass
class TakeResult:
    """What an extractor produced for one take.

    Attributes:
        take: the take.
        segment_positions: positions (into ``take.segments``) of the segments with an embedding.
        embeddings: ``float32 [len(segment_positions), D]``, finite.
        skipped: ``(segment position, reason)`` for segments left out.
        error: reason the whole take failed (then ``embeddings`` is empty), or None.
        notes: ``(segment position, note)`` for kept segments worth counting (e.g. clamped at
            the feature end).
    """

    take: Take
    segment_positions: list[int] = field(default_factory=list)
    embeddings: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), np.float32))
    skipped: list[tuple[int, str]] = field(default_factory=list)
    error: str | None = None
    notes: list[tuple[int, str]] = field(default_factory=list)


class Extractor(ABC):
    """A feature source (see the module docstring).

    Subclasses set ``name`` and ``modality`` and implement :meth:`provenance` and :meth:`extract`.
    """

    name: ClassVar[str]
    modality: str = "video"

    @abstractmethod
    def provenance(self) -> dict[str, Any]:
        """Provenance for the segment table's schema metadata: at least ``source``, ``modality``,
        ``model`` and ``dim``, plus the pooling/sampling rule and anything needed to reproduce it."""

    @abstractmethod
    def extract(self, root: Path, takes: list[Take]) -> Iterator[TakeResult]:
        """Yield one :class:`TakeResult` per take of ``takes`` (any order)."""

    def extract_groups(self, root: Path, groups: list[list[Take]]) -> Iterator[TakeResult]:
        """Like :meth:`extract` over all takes of ``groups``, with one guarantee: work is never batched
        across two groups, so a group's embeddings do not depend on the other groups processed in the
        same call (the job resumes and shards by group). The default runs :meth:`extract` per group;
        sources that batch across takes override it to keep one worker pool for all groups."""
        for takes in groups:
            yield from self.extract(root, takes)


_REGISTRY: dict[str, type[Extractor]] = {}
_MODULES = {"omnivore": "feature_extractors.omnivore", "egovlpv2": "feature_extractors.omnivore",
            "xclip": "feature_extractors.xclip", "open_clip": "feature_extractors.openclip"}


def register(name: str):
    """Class decorator registering an :class:`Extractor` under ``name``."""

    def deco(cls: type[Extractor]) -> type[Extractor]:
        cls.name = name
        _REGISTRY[name] = cls
        return cls

    return deco


def available_sources() -> list[str]:
    return sorted(set(_MODULES) | set(_REGISTRY))


def get_extractor(name: str, **options: Any) -> Extractor:
    """Instantiate the source ``name`` with ``options`` (its constructor's keyword arguments)."""
    if name not in _REGISTRY and name in _MODULES:
        importlib.import_module(_MODULES[name])
    if name not in _REGISTRY:
        raise LatmosConfigError(f"unknown feature source {name!r}; available: {', '.join(available_sources())}")
    try:
        return _REGISTRY[name](**options)
    except TypeError as e:
        raise LatmosConfigError(f"source {name!r}: bad options ({e})") from None
