"""Process pools for the stages that fan work out over frames (simulator, landmark detection),
a one-thread read-ahead for the stages that stream frames (ingest), and single-threaded BLAS
for the stages whose matrices are small or tall and skinny."""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import sys
from collections import deque
from collections.abc import Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from typing import Any, Callable, TypeVar

T = TypeVar("T")
R = TypeVar("R")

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


def read_ahead(fn: Callable[[T], R], items: Iterable[T], ahead: int = 2) -> Iterator[R]:
    """``map(fn, items)`` with ``fn`` running in one background thread up to ``ahead`` items
    before the consumer: reading and decoding frame i + 1 overlaps the writing of frame i
    (both release the GIL in their C libraries). Results come in order; an exception of
    ``fn`` is raised where its result would have been; memory stays at ``ahead`` results."""
    with ThreadPoolExecutor(1) as pool:
        pending: deque = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, item))
                if len(pending) > ahead:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for f in pending:
                f.cancel()


def blas_threads(n: int):
    """Context: numpy's and scipy's OpenBLAS with at most ``n`` threads (without threadpoolctl:
    unchanged)."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        return contextlib.nullcontext()
    return threadpool_limits(limits=n, user_api="blas")


def one_blas_thread():
    """Context: numpy's and scipy's OpenBLAS with one thread. For stages whose products are small
    or tall and skinny ((N, 3) pixels or vertices times a 3 x 3 or K-column matrix): OpenBLAS's
    worker threads only spin on them, against the other processes of a loaded 2-core machine
    (fit-init's shape fit 1.25 s with two threads vs 0.16-0.24 s with one; hair's CIELAB of four
    views 0.38 vs 0.15 CPU s, the same bytes; complete-head 2.0 vs 1.7 CPU s). Without
    threadpoolctl: unchanged (a speed-up only)."""
    return blas_threads(1)


@contextlib.contextmanager
def one_thread_per_library():
    """Context: OpenBLAS (``one_blas_thread``), OpenCV and OpenImageIO / OpenEXR each on one
    thread (decoding and filtering in the calling thread), restored on exit. For stages that
    spread frames over their own workers: the libraries' pools only add threads that spin
    against those workers on a loaded 2-core machine (select-frames: BLAS threads ~1.2 CPU s
    of busy-waiting in its 6x6 ICP solves; OpenCV's and OpenEXR's ~0.5 s; the same bytes).
    Processes forked inside inherit OpenCV's setting."""
    import cv2
    import OpenImageIO as oiio
    saved_cv = cv2.getNumThreads()
    saved_oiio = {k: oiio.get_int_attribute(k) for k in ("threads", "exr_threads")}
    cv2.setNumThreads(1)
    oiio.attribute("threads", 1)
    oiio.attribute("exr_threads", -1)       # -1: no OpenEXR pool, decode in the caller
    try:
        with one_blas_thread():
            yield
    finally:
        cv2.setNumThreads(saved_cv)
        for k, v in saved_oiio.items():
            oiio.attribute(k, v)
