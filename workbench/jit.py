"""Where forms compile, and how long a rank waits for another's compile of the same form."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path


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
