"""Progress bars for long replays, tunes and batches (tqdm), on stderr.

One place decides whether a bar is drawn: only when stderr is a terminal (or when
asked), so logs, pipes, ``--json`` output and CI stay clean.  The bar never touches
the data it counts.
"""

from __future__ import annotations

import sys
from typing import Iterable, Iterator, TypeVar

from tqdm import tqdm

T = TypeVar("T")


def enabled(show: bool | None = None) -> bool:
    """Whether to draw: ``show`` when given, else whether stderr is a terminal."""
    return sys.stderr.isatty() if show is None else bool(show)


def progress(items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it",
             show: bool | None = None) -> Iterator[T]:
    """``items``, with a bar of ``total`` steps labelled ``desc`` when :func:`enabled`."""
    return iter(tqdm(items, total=total, desc=desc, unit=unit, disable=not enabled(show),
                     file=sys.stderr, dynamic_ncols=True, leave=False))


def bar(total: int | None, desc: str = "", unit: str = "it", show: bool | None = None) -> tqdm:
    """A manual bar (``update(n)``, ``close()``) for work that is not one iterable."""
    return tqdm(total=total, desc=desc, unit=unit, disable=not enabled(show), file=sys.stderr,
                dynamic_ncols=True, leave=False)
