"""Progress bars that show on a terminal and stay out of log files."""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def progress(items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
    """Iterate over ``items`` with a tqdm bar on stderr, disabled when stderr is not a tty."""
    return iter(tqdm(items, desc=desc, total=total, leave=False, disable=not sys.stderr.isatty()))
