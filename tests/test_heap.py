"""Freed memory stays in the heap (workbench.heap): a big block is not faulted in again."""

import os
import subprocess
import sys

import pytest

# A 64 MB block malloc'ed, written (as MUMPS writes its factors) and freed, three times; the
# minor page faults of the second and third. glibc's default serves it by mmap and unmaps it
# at free, so each round faults it in again (16,384 pages of 4 kB; fewer with transparent huge
# pages); kept in the heap, the later rounds fault nothing in.
ROUNDS = """
import ctypes, resource, sys
import workbench
from workbench.heap import keep_freed_memory
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
n = 64 * 2**20
faults = []
for _ in range(3):
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    block = libc.malloc(n)
    ctypes.memset(block, 1, n)
    libc.free(block)
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
print(int(keep_freed_memory()), faults[1] + faults[2])
"""


def later_faults(heap: str) -> tuple[int, int]:
    """(settings applied, page faults of rounds 2 and 3) in a fresh interpreter."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MALLOC_")}
    env["WORKBENCH_HEAP"] = heap
    out = subprocess.run(
        [sys.executable, "-c", ROUNDS], env=env, capture_output=True, text=True, check=True
    ).stdout.split()
    return int(out[0]), int(out[1])


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's malloc")
def test_a_freed_block_is_reused_without_page_faults():
    applied, kept = later_faults("keep")
    not_applied, returned = later_faults("system")
    assert (applied, not_applied) == (1, 0)
    # glibc's defaults fault the block in again (>= 32 huge pages per round); kept: none but
    # the interpreter's own few.
    assert returned >= 64
    assert kept <= 16
