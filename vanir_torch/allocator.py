"""Keeping freed memory in the process, for reuse, instead of handing it back to the system.

glibc's malloc serves a large block by mapping fresh pages and unmaps them when the block is
freed (and trims its heap when enough is free at the top), so the next tensor of that size pays
a page fault per 4 KB page on first touch. The forests make and drop many tensors of a few to a
few hundred MB (histograms, split scores, every tree's predictions), and on the machine of
docs/model.md's tables a first touch costs about 0.4 ms per MB: a B = 30 fit touched 256 MB of
fresh pages (64 k faults) and the forest mean's 71 MB output 31 ms of its ~150 ms. With freed
memory kept, the same fit faults 10-13 k times.

`keep_freed_memory()` is called by every training unit (`runner.run_unit`: in the process that
runs it, a local worker or a Ray task, which all keep the setting from then on) and by the
benchmarks; the models themselves never change the process's allocator. The price is memory:
freed blocks stay with the process, which keeps its peak (a 32 x 20, B = 30 agent peaked at
486 MB either way in `benchmarks/agent.py`).
"""

from __future__ import annotations

import ctypes
import sys

# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks below this come from the heap, whose freed memory is kept: 1 GB (above the forest mean's
# output at B = 30), or glibc's own dynamic limit, 32 MB, where glibc refuses more (before 2.35).
_MMAP_THRESHOLDS = (1 << 30, 32 << 20)
_NO_TRIM = 2**31 - 1  # the largest value mallopt's int takes: trim only past 2 GB free


def keep_freed_memory() -> int:
    """On glibc, keep freed memory for reuse: blocks below the returned size (1 GB, or 32 MB on
    glibc before 2.35) come from the heap, and the heap is not trimmed. That holds for the main
    thread's heap; other threads' heaps hold blocks below 64 MB. Returns 0 where nothing was
    changed (another C library, or glibc refusing both sizes)."""
    if not sys.platform.startswith("linux"):
        return 0
    libc = ctypes.CDLL(None)  # the C library this process already uses
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc: its mallopt may do nothing
        return 0
    libc.mallopt.argtypes, libc.mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    threshold = next((size for size in _MMAP_THRESHOLDS if libc.mallopt(_M_MMAP_THRESHOLD, size)), 0)
    if threshold:  # (setting either turns glibc's dynamic threshold off: only once one is taken)
        libc.mallopt(_M_TRIM_THRESHOLD, _NO_TRIM)
    return threshold
