"""keep_freed_memory: a freed block's pages are reused, not mapped afresh (checked in a child process,
so that this one keeps the system's default)."""

import ctypes
import json
import subprocess
import sys

import pytest

from vanir_torch import allocator

# A child allocates and fills a 64 MB tensor, frees it, and reports the minor page faults of
# filling a new 32 MB one (8192 pages of 4 KB; smaller, so that it fits in the freed block
# whatever the alignment slack of each).
REFILL = """
import json, resource, sys
import torch
from vanir_torch.allocator import keep_freed_memory
kept = keep_freed_memory() if sys.argv[1] == "keep" else False
torch.empty(2**24).fill_(1.0)  # allocated, filled and freed
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
torch.empty(2**23).fill_(2.0)
print(json.dumps({"kept": kept, "faults": resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before}))
"""


def _refill_faults(mode: str) -> dict:
    output = subprocess.run([sys.executable, "-c", REFILL, mode], capture_output=True, text=True, check=True).stdout
    return json.loads(output.strip().splitlines()[-1])


GLIBC = sys.platform.startswith("linux") and hasattr(ctypes.CDLL(None), "gnu_get_libc_version")


@pytest.mark.skipif(not GLIBC, reason="glibc only")
def test_kept_memory_is_refilled_without_page_faults():
    default, kept = _refill_faults("default"), _refill_faults("keep")
    assert kept["kept"] is True
    assert default["kept"] is False
    assert default["faults"] >= 8192 // 2, default  # glibc maps a block this large afresh
    assert kept["faults"] < 1000, kept  # the freed block is reused


def test_other_platforms_are_left_alone(monkeypatch):
    monkeypatch.setattr(allocator.sys, "platform", "darwin")
    assert allocator.keep_freed_memory() is False
