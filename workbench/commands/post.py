"""``workbench post DIR``: redraw every figure of a sweep from ``DIR/study.nc`` alone."""

from __future__ import annotations

from pathlib import Path


def add_parser(p) -> None:
    """Arguments of ``workbench post``."""
    p.add_argument("folder", help="sweep folder holding study.nc")


def main(args) -> int:
    """Draw the maps and line plots of a study."""
    from mpi4py import MPI

    from postprocess.study import plot_study
    from workbench.config import SettingsError

    if MPI.COMM_WORLD.rank != 0:
        return 0
    folder = Path(args.folder)
    if not (folder / "study.nc").exists():
        raise SettingsError(f"{folder}/study.nc not found: run `workbench sweep` first")
    for path in plot_study(folder):
        print(f"  {path}")
    return 0
