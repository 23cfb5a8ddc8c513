"""``workbench verify sphere [--order 2] [--size H] [--formulation mixed] [--out DIR]``."""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path

from workbench.config import apply_overrides, parse_overrides


def add_parser(p) -> None:
    """Arguments of ``workbench verify``."""
    p.add_argument("case", choices=["sphere"], help="which exact solution")
    p.add_argument("--order", type=int, default=None, help="displacement/geometry degree (1, 2)")
    p.add_argument("--size", type=float, default=None, help="mesh size h (mm)")
    p.add_argument("--formulation", choices=["displacement", "mixed"], default=None)
    p.add_argument("--control", choices=["volume", "pressure", "gas"], default=None)
    p.add_argument("--steps", type=int, default=None, help="number of control steps")
    p.add_argument("--out", default="out/verify", help="output folder")


def resolve_case(args):
    """The SphereCase from defaults, --set sphere.KEY=VALUE overrides and the explicit flags."""
    from workbench.verify_sphere import SphereCase

    defaults = {f.name: getattr(SphereCase(), f.name) for f in fields(SphereCase)}
    tree = apply_overrides({"sphere": defaults}, parse_overrides(args.set))["sphere"]
    for key in ("order", "size", "formulation", "control", "steps"):
        if getattr(args, key) is not None:
            tree[key] = getattr(args, key)
    return SphereCase(**tree)


def main(args) -> int:
    """Run the sphere verification and write ``sphere.json`` and ``sphere.png``."""
    from mpi4py import MPI

    from workbench.log import setup_logging
    from workbench.verify_sphere import log_summary, run_sphere, write_outputs

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    setup_logging(comm, args.log or out / "workbench.log")
    case = resolve_case(args)
    result = run_sphere(comm, case, show_progress=not args.no_progress)
    write_outputs(comm, result, out)
    log_summary(comm, result)
    return 0 if result["status"] == "complete" or case.control == "pressure" else 1
