"""``workbench demo --out DIR``: the main job on its built-in default.

Until the actuator scene lands this is the thick-sphere verification (volume control through the
pressure maximum), which writes ``DIR/sphere.json`` and ``DIR/sphere.png``.
"""

from __future__ import annotations

from pathlib import Path


def add_parser(p) -> None:
    """Arguments of ``workbench demo``."""
    p.add_argument("--out", default="out/demo", help="output folder")


def main(args) -> int:
    """Run the default job."""
    from mpi4py import MPI

    from workbench.log import setup_logging
    from workbench.verify_sphere import SphereCase, log_summary, run_sphere, write_outputs

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    setup_logging(comm, args.log or out / "workbench.log")
    result = run_sphere(comm, SphereCase(), show_progress=not args.no_progress)
    write_outputs(comm, result, out)
    log_summary(comm, result)
    return 0 if result["status"] == "complete" else 1
