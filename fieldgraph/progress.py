"""One progress-bar helper for every long loop (tqdm on a terminal, silent otherwise)."""

from __future__ import annotations

import sys
from collections.abc import Callable, Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")
_ENABLED = True


def set_enabled(enabled: bool) -> None:
    global _ENABLED
    _ENABLED = enabled


def progress(items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """Iterate with a progress bar on stderr (disabled when stderr is not a terminal or --quiet)."""
    disable = not _ENABLED or not sys.stderr.isatty()
    yield from tqdm(items, desc=desc, total=total, disable=disable, leave=False, dynamic_ncols=True)


def callback(desc: str, total: int) -> tuple[Callable[[int], None], Callable[[], None]]:
    """A (step, close) pair for library code that reports progress through a callback."""
    disable = not _ENABLED or not sys.stderr.isatty()
    bar = tqdm(total=total, desc=desc, disable=disable, leave=False, dynamic_ncols=True)

    def step(n: int = 1) -> None:
        bar.update(n)

    return step, bar.close
