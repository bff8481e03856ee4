"""glibc malloc tuning for stages that allocate and free many large temporaries.

By default glibc serves every block above a dynamic threshold (at most 32 MB) with its own
mmap and returns it to the kernel when freed, so the next array of that size is page-faulted
in and zeroed again: system time, not work. optimize's Gauss-Newton and appearance phases
allocate 50-150 MB arrays every iteration; with the blocks kept in the heap its system time
fell from 4.8-6.1 s to 1.9-2.4 s and its total CPU by ~3.5 s (15 %) on the demo, for ~8 % more
peak RSS (docs/optimize.md, "Speed"). A no-op where the C library is not glibc.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_TOP_PAD, M_MMAP_THRESHOLD = -1, -2, -3


def keep_large_blocks(threshold: int = 1 << 30, top_pad: int = 256 << 20) -> bool:
    """Serve blocks below ``threshold`` bytes from the heap and keep freed memory there (trim
    only beyond 4 GB free), growing the heap ``top_pad`` bytes at a time. Process-wide and
    for the rest of the process: for a stage's command, not a library. True when applied."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    ok = mallopt(M_MMAP_THRESHOLD, threshold) == 1
    ok &= mallopt(M_TRIM_THRESHOLD, (1 << 31) - 1) == 1
    ok &= mallopt(M_TOP_PAD, top_pad) == 1
    return bool(ok)
