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


class OldGlibc:
    """A glibc before 2.35, as `keep_freed_memory` sees it: mallopt refuses a heap-block limit above 32 MB."""

    def __init__(self):
        self.settings = {}
        self.mallopt = lambda parameter, value: self._mallopt(parameter, value)  # takes argtypes, like ctypes

    def gnu_get_libc_version(self):
        return b"2.31"

    def _mallopt(self, parameter, value):
        if parameter == allocator._M_MMAP_THRESHOLD and value > 32 << 20:
            return 0
        self.settings[parameter] = value
        return 1


def test_an_older_glibc_keeps_blocks_below_32_mb(monkeypatch):
    libc = OldGlibc()
    monkeypatch.setattr(allocator.sys, "platform", "linux")
    monkeypatch.setattr(allocator.ctypes, "CDLL", lambda name: libc)
    assert allocator.keep_freed_memory() == 32 << 20
    assert libc.settings == {allocator._M_TRIM_THRESHOLD: 2**31 - 1, allocator._M_MMAP_THRESHOLD: 32 << 20}
