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


def setup_logging(
    comm: MPI.Comm,
    logfile: str | Path | None = None,
    verbose: bool = True,
    name: str = "workbench",
) -> None:
    """Log to stdout (if ``verbose``) and to ``logfile`` on rank 0 only.

    Args:
        comm: Only its rank 0 logs.
        logfile: Appended to, with time stamps.
        verbose: Also print to stdout.
        name: The logger (``"workbench"``; a sweep's own messages use ``"workbench.sweep"``).
    """
    logger = logging.getLogger(name)
    logger.handlers.clear()
    logger.propagate = False
    logger.setLevel(logging.INFO)
    if comm.rank != 0:
        logger.addHandler(logging.NullHandler())
        return
    if verbose:
        h = logging.StreamHandler(sys.stdout)
        h.setFormatter(logging.Formatter("%(message)s"))
        logger.addHandler(h)
    if logfile is not None:
        Path(logfile).parent.mkdir(parents=True, exist_ok=True)
        logger.addHandler(file_handler(logfile))


def file_handler(logfile: str | Path) -> logging.FileHandler:
    """A time-stamped handler appending to ``logfile``."""
    fh = logging.FileHandler(logfile, mode="a")
    fh.setFormatter(logging.Formatter("%(asctime)s %(message)s", datefmt="%H:%M:%S"))
    return fh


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
