"""The ``workbench`` command line.

Subcommands live in ``workbench/commands/<name>.py``; each module defines ``add_parser(sub)``
and ``main(args) -> int``. Global options (``--set``, ``--log``, ``--no-progress``) are shared by
all subcommands. Anything that looks like a PETSc option (``-snes_monitor``,
``-ksp_type preonly``) is left to PETSc: it applies to every solver the command creates (see
:mod:`workbench.petsc_options`).
"""

from __future__ import annotations

import argparse
import importlib
import sys


def is_number(text: str) -> bool:
    """True if ``text`` parses as a float (a negative number is a value, not an option)."""
    try:
        float(text)
    except ValueError:
        return False
    return True


COMMANDS = {
    "verify": "exact-solution verifications (sphere)",
    "mesh": "mesh an actuator scene (gmsh) and write .msh, parameters and a preview",
    "run": "run a scene TOML (actuator or robot network)",
    "demo": "the main job on its built-in default",
    "sweep": "run a parametric study (TOML) under MPI: maps of snap thresholds and hysteresis",
    "post": "redraw the maps and plots of a sweep from its study.nc",
}


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a setting, e.g. --set geometry.s=1.5 (repeatable)",
    )
    parser.add_argument("--log", default=None, help="log file (default: OUT/workbench.log)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with every available subcommand."""
    parser = argparse.ArgumentParser(prog="workbench", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, help_text in COMMANDS.items():
        try:
            module = importlib.import_module(f"workbench.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"workbench.commands.{name}":
                raise
            continue
        p = sub.add_parser(name, help=help_text, description=help_text)
        module.add_parser(p)
        _common(p)
        p.set_defaults(_module=module)
    return parser


def split_petsc_options(argv: list[str]) -> tuple[list[str], list[str]]:
    """Separate PETSc options (single dash + word, with optional value) from our own."""
    ours, petsc = [], []
    i = 0
    while i < len(argv):
        arg = argv[i]
        if arg.startswith("-") and not arg.startswith("--") and len(arg) > 2:
            petsc.append(arg)
            nxt = argv[i + 1] if i + 1 < len(argv) else None
            if nxt is not None and (not nxt.startswith("-") or is_number(nxt)):
                petsc.append(nxt)
                i += 1
        else:
            ours.append(arg)
        i += 1
    return ours, petsc


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``workbench`` and ``python -m workbench``."""
    argv = sys.argv[1:] if argv is None else argv
    ours, petsc = split_petsc_options(argv)
    args = build_parser().parse_args(ours)
    from workbench.config import SettingsError
    from workbench.petsc_options import set_global_user_options

    set_global_user_options(petsc)
    try:
        return int(args._module.main(args) or 0)
    except SettingsError as exc:
        print(f"workbench {args.command}: error: {exc}", file=sys.stderr)
        return 2
