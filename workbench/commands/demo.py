"""``workbench demo --out DIR``: the main job, the reference actuator scene at its default fidelity.

Runs ``studies/scenes/eccentric_dome.toml`` as ``workbench run`` does (half model, mixed P2-P1,
the mesh size chosen by the benchmark ladder, see the README) and writes ``DIR/summary.json``,
``DIR/results.nc``, the plots (``pv.png``, ``trajectory.png``, ``tilt.png``) and the pictures
(``frames/``, ``cycle.gif``, ``section.png``). ``--set key=value`` overrides scene keys as for
``workbench run``. The thick-sphere verification is ``workbench verify sphere``.
"""

from __future__ import annotations

from pathlib import Path

SCENE = Path(__file__).resolve().parents[2] / "studies" / "scenes" / "eccentric_dome.toml"


def add_parser(p) -> None:
    """Arguments of ``workbench demo``."""
    p.add_argument("--out", default="out/demo", help="output folder")


def main(args) -> int:
    """Run the reference actuator scene."""
    from mpi4py import MPI

    from workbench.commands.run import load_scene, run_loaded_scene
    from workbench.log import setup_logging

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    setup_logging(comm, args.log or out / "workbench.log")
    scene = load_scene(SCENE, args.set)
    return run_loaded_scene(scene, out, comm, progress=not args.no_progress)
