"""``workbench sweep STUDY.toml --out DIR [--ranks-per-point K] [--dry-run] [--retry-failed]``.

Run under MPI (``mpirun -n N workbench sweep ...``): the N ranks are split into groups of K,
each group solves one point at a time on its own communicator. ``--set key=value`` overrides
the base scene of every point. See :mod:`workbench.sweep`.
"""

from __future__ import annotations

from pathlib import Path


def add_parser(p) -> None:
    """Arguments of ``workbench sweep``."""
    p.add_argument("study", help="study TOML file")
    p.add_argument("--out", required=True, help="sweep folder (resumed if it exists)")
    p.add_argument(
        "--ranks-per-point",
        type=int,
        default=None,
        metavar="K",
        help="MPI ranks per point (default: the study's ranks_per_point)",
    )
    p.add_argument(
        "--dry-run", action="store_true", help="list the points, their cost and folders; no solve"
    )
    p.add_argument("--retry-failed", action="store_true", help="run failed points again")
    p.add_argument(
        "--jit-cache", default=None, help="form cache folder (default: OUT/.jit, one per sweep)"
    )
    p.add_argument("--no-post", action="store_true", help="do not draw the maps at the end")


def main(args) -> int:
    """Expand the study, run (or list) its points, gather ``study.nc``, draw the maps."""
    from mpi4py import MPI

    from workbench.config import SettingsError, parse_overrides
    from workbench.study import load_study
    from workbench.sweep import dry_run, run_sweep, setup_sweep_logging

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    study = load_study(args.study, parse_overrides(args.set))
    k = args.ranks_per_point or study.ranks_per_point
    if k < 1 or comm.size % k:
        raise SettingsError(
            f"--ranks-per-point = {k} must be >= 1 and divide the number of ranks ({comm.size})"
        )
    if args.dry_run:
        if comm.rank == 0:
            print(dry_run(study, out, k, comm.size))
        return 0
    setup_sweep_logging(comm, Path(args.log) if args.log else out / "sweep.log")
    counts = run_sweep(
        study,
        out,
        comm,
        ranks_per_point=k,
        progress=not args.no_progress,
        retry_failed=args.retry_failed,
        jit_cache_dir=args.jit_cache,
    )
    if comm.rank == 0 and not args.no_post:
        from postprocess.study import plot_study

        for path in plot_study(out):
            print(f"  {path}")
    return 0 if counts["pending"] == 0 else 1
