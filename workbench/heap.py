"""Freed memory kept in the process's heap (glibc's malloc), so big blocks are not faulted in again.

MUMPS allocates its factors afresh for every numeric factorisation (11,818 pages of 4 kB, 46 MB,
per rank for the default actuator on 2 ranks). glibc serves a block that large with ``mmap`` and
gives it back to the kernel at ``free``, so every factorisation page-faulted its whole storage
in again and the kernel zeroed each page: 34.5 s of system time in a 131.5 s default cycle (2
ranks, session 27). With ``mmap`` off for ``malloc`` and the heap's top never trimmed, a freed
block is reused as it stands: 13.4 s of system time, the cycle 112.0 s, the same states (README,
"Speed: the actuator scene"). The price: freed blocks stay in the process (fragments included):
peak resident memory +10 % on a 1-rank map point (611 against 555 MB).

:func:`keep_freed_memory` is called once, when :mod:`workbench` is imported. It does nothing
where the C library is not glibc, where the user set glibc's own ``MALLOC_*`` variables, or
with ``WORKBENCH_HEAP=system`` in the environment (glibc's defaults).
"""

from __future__ import annotations

import ctypes
import os

# glibc's mallopt parameters (malloc.h)
M_TRIM_THRESHOLD = -1
M_TOP_PAD = -2
M_MMAP_MAX = -4

TOP_PAD = 64 * 2**20
"""Bytes added to each growth of the heap (fewer ``brk`` calls)."""

GLIBC_VARIABLES = ("MALLOC_MMAP_MAX_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")


def keep_freed_memory() -> bool:
    """Serve every ``malloc`` from the heap and never trim it (glibc ``mallopt``).

    Returns:
        True if the settings were applied, False if left to the C library (not glibc,
        ``WORKBENCH_HEAP=system``, or glibc's ``MALLOC_*`` variables set by the user).
    """
    if os.environ.get("WORKBENCH_HEAP", "keep") == "system":
        return False
    if any(name in os.environ for name in GLIBC_VARIABLES):
        return False
    try:
        libc = ctypes.CDLL(None)
        mallopt = libc.mallopt
        libc.gnu_get_libc_version  # noqa: B018  (glibc only: AttributeError elsewhere)
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    # mallopt returns 1 on success; the trim threshold is an int: its largest value (2 GiB - 1)
    return bool(
        mallopt(M_MMAP_MAX, 0) & mallopt(M_TRIM_THRESHOLD, 2**31 - 1) & mallopt(M_TOP_PAD, TOP_PAD)
    )
