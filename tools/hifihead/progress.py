"""Progress bars that show on a terminal and stay out of log files."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """Iterate over ``items`` with a tqdm bar on stderr when stderr is a terminal; otherwise
    (a log file: every Snakemake job) plainly, without importing tqdm (~30 ms)."""
    if not sys.stderr.isatty():
        return iter(items)
    from tqdm import tqdm

    return iter(tqdm(items, desc=desc, total=total, leave=False))
