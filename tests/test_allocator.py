"""keep_freed_memory: a freed block's pages are reused, not mapped afresh (checked in child
processes, so that this one keeps the system's default)."""

import ctypes
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from vanir_torch import allocator

GLIBC = sys.platform.startswith("linux") and hasattr(ctypes.CDLL(None), "gnu_get_libc_version")
PAGE = os.sysconf("SC_PAGE_SIZE") if hasattr(os, "sysconf") else 4096
# With transparent huge pages always on, a fresh block faults once per 2 MB, not once per page.
THP = Path("/sys/kernel/mm/transparent_hugepage/enabled")
HUGE_PAGES_ALWAYS = THP.exists() and "[always]" in THP.read_text()

# A child allocates and fills a 24 MB tensor, frees it, and reports the minor page faults of
# filling a new 16 MB one: both below 32 MB, glibc's own limit for heap blocks, and the second
# smaller, so that it fits in the freed block whatever the alignment slack of each.
REFILL = """
import json, resource, sys
import torch
from vanir_torch.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else 0
torch.empty(6 * 2**20).fill_(1.0)  # allocated, filled and freed
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
torch.empty(4 * 2**20).fill_(2.0)
print(json.dumps({"kept": kept, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""
# Settings that would change the children's allocator.
ALLOCATOR_VARIABLES = ("LD_PRELOAD", "GLIBC_TUNABLES", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_",
                       "MALLOC_TOP_PAD_", "MALLOC_MMAP_MAX_", "THP_MEM_ALLOC_ENABLE")


def _refill_faults(mode: str) -> dict:
    environment = {name: value for name, value in os.environ.items() if name not in ALLOCATOR_VARIABLES}
    output = subprocess.run([sys.executable, "-c", REFILL, mode], capture_output=True, text=True, check=True,
                            env=environment).stdout
    return json.loads(output.strip().splitlines()[-1])


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_kept_memory_is_refilled_without_page_faults():
    default, kept = _refill_faults("default"), _refill_faults("keep")
    pages = 16 * 2**20 // PAGE
    assert kept["kept"] in allocator._MMAP_THRESHOLDS
    assert kept["faults"] < pages // 16, kept  # the freed block is reused (0 here)
    if not HUGE_PAGES_ALWAYS:
        assert default["faults"] >= pages // 2, default  # the heap grows afresh (4090 faults here)


def test_other_platforms_and_c_libraries_are_left_alone(monkeypatch):
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    assert allocator.keep_freed_memory() == 0
    monkeypatch.setattr(allocator.sys, "platform", "linux")
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: object())  # a C library without glibc's symbols
    assert allocator.keep_freed_memory() == 0


class FakeGlibc:
    """glibc as `keep_freed_memory` sees it, refusing heap-block limits above `largest`; `calls`
    records each mallopt call (parameter, value, result) in order."""

    def __init__(self, largest):
        self.largest, self.calls = largest, []
        self.mallopt = lambda parameter, value: self._mallopt(parameter, value)  # takes argtypes, like ctypes

    def gnu_get_libc_version(self):
        return b"2.31"

    def _mallopt(self, parameter, value):
        result = int(parameter != allocator._M_MMAP_THRESHOLD or value <= self.largest)
        self.calls.append((parameter, value, result))
        return result


@pytest.mark.parametrize("largest, kept", [(2**31 - 1, 1 << 30), (32 << 20, 32 << 20), (512 << 10, 0)])
def test_the_largest_heap_block_limit_glibc_takes_then_no_trimming(largest, kept, monkeypatch):
    """glibc 2.35 on takes 1 GB, 2.31-2.34 only 32 MB (64-bit); where neither is taken (32-bit
    glibc before 2.35) nothing is set, so that glibc's dynamic threshold stays on."""
    libc = FakeGlibc(largest)
    monkeypatch.setattr(allocator.sys, "platform", "linux")
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: libc)
    assert allocator.keep_freed_memory() == kept
    mmap, trim = allocator._M_MMAP_THRESHOLD, allocator._M_TRIM_THRESHOLD
    tried = [(mmap, 1 << 30, int(largest >= 1 << 30))]
    tried += [] if largest >= 1 << 30 else [(mmap, 32 << 20, int(kept > 0))]
    assert libc.calls == tried + ([(trim, 2**31 - 1, 1)] if kept else [])
