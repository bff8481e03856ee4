"""Process pools for the stages that fan work out over frames (simulator, landmark detection)."""

from __future__ import annotations

import multiprocessing as mp
import sys
from concurrent.futures import ProcessPoolExecutor
from typing import Any, Callable

# Libraries whose worker threads make a later fork() unsafe: a child forked while one of their
# threads holds a malloc or OpenMP lock inherits it locked (seen as "malloc(): unaligned tcache
# chunk" in pytest sessions that had run the optimizer before the simulator).
_THREADED = ("torch", "numba")


def start_method() -> str:
    """'fork' (workers inherit the parent's arrays, no pickling) unless a threaded runtime is
    loaded in this process or fork is unavailable; then 'forkserver' or 'spawn'."""
    methods = mp.get_all_start_methods()
    if "fork" in methods and not any(name in sys.modules for name in _THREADED):
        return "fork"
    return "forkserver" if "forkserver" in methods else "spawn"


def process_pool(workers: int, initializer: Callable[..., Any] | None = None,
                 initargs: tuple = ()) -> ProcessPoolExecutor:
    """A ProcessPoolExecutor of ``workers`` processes using :func:`start_method`."""
    return ProcessPoolExecutor(workers, mp_context=mp.get_context(start_method()),
                               initializer=initializer, initargs=initargs)
