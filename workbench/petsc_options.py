"""PETSc options for every solver: defaults, then the scene file, then the command line.

Each PETSc object the workbench creates gets a unique prefix (``wb0_``, ``wb1_``, ...). Options
given without a prefix on the command line (``-snes_monitor``) or in a scene's ``[solver.petsc]``
table apply to every solver; options given with a solver's full prefix apply to that one only.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping

from petsc4py import PETSc

from workbench.cli import is_number

_USER_OPTIONS: dict[str, str] = {}
_COUNTER = itertools.count()
# Solvers that were set up but never run leave their options unused: that is not a typo.
PETSc.Options()["options_left"] = "0"


def set_global_user_options(argv: list[str]) -> None:
    """Record command-line PETSc options, e.g. ``["-snes_monitor", "-ksp_type", "preonly"]``."""
    _USER_OPTIONS.clear()
    key = None
    for token in argv:
        if token.startswith("-") and not is_number(token):
            key = token.lstrip("-")
            _USER_OPTIONS[key] = ""
        elif key is not None:
            _USER_OPTIONS[key] = token
            key = None


def unique_prefix(name: str) -> str:
    """A fresh options prefix for one PETSc object, e.g. ``wb3_sphere_``."""
    return f"wb{next(_COUNTER)}_{name}_"


def apply_options(
    prefix: str,
    defaults: Mapping[str, object],
    scene_options: Mapping[str, object] | None = None,
) -> dict[str, str]:
    """Write defaults, scene options and command-line options under ``prefix``.

    Returns:
        The options as set (without the prefix), for logging and provenance.
    """
    merged: dict[str, str] = {}
    for source in (defaults, scene_options or {}, _USER_OPTIONS):
        for key, value in source.items():
            merged[str(key).lstrip("-")] = _as_text(value)
    opts = PETSc.Options()
    for key, value in merged.items():
        opts[prefix + key] = value
    return merged


def _as_text(value: object) -> str:
    if value is None or value is True:
        return ""
    if value is False:
        return "false"
    return str(value)
