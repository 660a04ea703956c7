"""Progress bars with throughput (tqdm), off in non-interactive runs when asked."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

__all__ = ["progress_bar"]


@contextlib.contextmanager
def progress_bar(total: int | None, desc: str, unit: str = "it", enable: bool = True, **kw: Any) -> Iterator[Any]:
    """A tqdm bar showing count, rate (``unit``/s) and ETA; a no-op object when ``enable`` is False."""
    from tqdm.auto import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, disable=not enable, dynamic_ncols=True, mininterval=0.5, **kw)
    try:
        yield bar
    finally:
        bar.close()
