"""Groups of ranks side by side: their shared form cache, and freeing a split-off group.

Used by the sweep (one group per point) and by the error estimate (the coarse cycle's group
beside the fine one's).
"""

from __future__ import annotations

import gc
from contextlib import contextmanager
from pathlib import Path

from mpi4py import MPI
from petsc4py import PETSc


@contextmanager
def jit_cache(path: Path | None = None, timeout: int = 3600):
    """Within the block, every form compiles into (or loads from) ``path`` (None: unchanged).

    Waiting for another rank's compile of the same form may take up to ``timeout`` s: with
    DOLFINx's default of 10 s, groups of ranks that compile the same forms at the same moment
    (a sweep's groups, the fine and the coarse run of an error estimate) fail.
    """
    import dolfinx.jit

    opts = dolfinx.jit.DOLFINX_DEFAULT_JIT_OPTIONS
    saved = dict(opts)
    if path is not None:
        opts["cache_dir"] = (Path(path), opts["cache_dir"][1])
    opts["timeout"] = (int(timeout), opts["timeout"][1])
    try:
        yield
    finally:
        opts.update(saved)


def empty_garbage(group: MPI.Comm) -> None:
    """Destroy the PETSc objects Python has released on ``group`` (collective on it).

    PETSc keeps them in a bin per communicator, emptied collectively.
    """
    gc.collect()
    PETSc.garbage_cleanup(group)


def free_group(group: MPI.Comm) -> None:
    """Empty PETSc's garbage on a split-off group, then free it (collective on ``group``).

    Freeing first left a 2-rank sweep hung at exit (one rank in PETSc's exit-time cleanup
    duplicating COMM_WORLD, the other in MPI_Finalize).
    """
    empty_garbage(group)
    group.Free()
