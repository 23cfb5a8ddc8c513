"""Rank-0 printing, a log file per run, and one progress bar.

Every rank may call these; only rank 0 of the given communicator prints, writes the log file
and draws the progress bar.
"""

from __future__ import annotations

import logging
import sys
from pathlib import Path

from mpi4py import MPI

_LOGGER = logging.getLogger("workbench")


def setup_logging(comm: MPI.Comm, logfile: str | Path | None = None, verbose: bool = True) -> None:
    """Log to stdout (if ``verbose``) and to ``logfile`` on rank 0 only."""
    _LOGGER.handlers.clear()
    _LOGGER.propagate = False
    _LOGGER.setLevel(logging.INFO)
    if comm.rank != 0:
        _LOGGER.addHandler(logging.NullHandler())
        return
    fmt = logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S")
    if verbose:
        h = logging.StreamHandler(sys.stdout)
        h.setFormatter(logging.Formatter("%(message)s"))
        _LOGGER.addHandler(h)
    if logfile is not None:
        Path(logfile).parent.mkdir(parents=True, exist_ok=True)
        fh = logging.FileHandler(logfile, mode="a")
        fh.setFormatter(fmt)
        _LOGGER.addHandler(fh)


def info(comm: MPI.Comm, msg: str) -> None:
    """Log ``msg`` on rank 0 of ``comm`` (no-op elsewhere)."""
    if comm.rank == 0:
        _LOGGER.info(msg)


def progress(comm: MPI.Comm, total: float, desc: str, enabled: bool = True):
    """A tqdm bar on rank 0 of ``comm``, a silent stand-in elsewhere or when disabled."""
    if comm.rank == 0 and enabled and sys.stderr.isatty():
        from tqdm import tqdm

        return tqdm(total=total, desc=desc, leave=False, dynamic_ncols=True)
    return _NullBar()


class _NullBar:
    def update(self, n: float = 1) -> None:
        pass

    def set_postfix_str(self, s: str) -> None:
        pass

    def close(self) -> None:
        pass
