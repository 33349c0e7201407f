"""Keeping freed memory in the process, for reuse, instead of handing it back to the system.

glibc's malloc serves a large block by mapping fresh pages and unmaps them when the block is
freed (and trims its heap when enough is free at the top), so the next tensor of that size pays
a page fault per 4 KB page on first touch. The forests make and drop many tensors of a few to a
few hundred MB (histograms, split scores, every tree's predictions), and on the machine of
docs/model.md's tables a first touch costs about 0.4 ms per MB: a B = 30 fit touched 256 MB of
fresh pages (64 k faults) and the forest mean's 71 MB output 31 ms of its ~150 ms. With freed
memory kept, the same fit faults 10-13 k times.

`keep_freed_memory()` is what `python -m vanir_torch.train`, its local workers and the benchmarks
call at start; the library itself never changes the process's allocator. The price is memory: the
process keeps its peak, which it would reach anyway on the next big tensor.
"""

from __future__ import annotations

import ctypes
import sys

# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks below this come from the heap, whose freed memory is kept (glibc's own dynamic
# threshold stops at 32 MB, below the forest mean's output at B = 30).
_MMAP_THRESHOLD = 1 << 30
_NO_TRIM = 2**31 - 1  # the largest value mallopt's int takes: trim only past 2 GB free


def keep_freed_memory() -> bool:
    """On glibc, keep freed memory for reuse: allocations below 1 GB come from the heap and the
    heap is not trimmed. Returns whether it took effect (False on other C libraries, where it
    does nothing)."""
    if not sys.platform.startswith("linux"):
        return False
    libc = ctypes.CDLL(None)  # the C library this process already uses
    if not hasattr(libc, "gnu_get_libc_version"):  # not glibc: its mallopt may do nothing
        return False
    return bool(libc.mallopt(_M_MMAP_THRESHOLD, _MMAP_THRESHOLD)) and bool(libc.mallopt(_M_TRIM_THRESHOLD, _NO_TRIM))
