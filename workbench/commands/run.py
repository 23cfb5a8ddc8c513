"""``workbench run SCENE.toml [--set key=value ...] --out DIR``.

A scene file names its kind in ``[scene] kind = "..."``; each kind is run by the function
registered in :data:`SCENE_RUNNERS` as ``"module:function"``, called as
``function(scene: dict, out: Path, comm, progress: bool) -> int``.
"""

from __future__ import annotations

import importlib
from pathlib import Path

from workbench.config import SettingsError, apply_overrides, load_toml, parse_overrides

SCENE_RUNNERS = {
    "robot_network": "workbench.network.scene:run_scene",
    "actuator": "workbench.actuator:run_scene",
}


def add_parser(p) -> None:
    """Arguments of ``workbench run``."""
    p.add_argument("scene", help="scene TOML file")
    p.add_argument("--out", required=True, help="output folder")


def load_scene(path: str | Path, overrides: list[str] | None = None) -> dict:
    """Read a scene file and apply ``--set`` overrides; checks ``[scene] kind``."""
    scene = apply_overrides(load_toml(path), parse_overrides(overrides))
    kind = scene.get("scene", {}).get("kind")
    if kind not in SCENE_RUNNERS:
        raise SettingsError(f"{path}: scene.kind = {kind!r} is not one of {sorted(SCENE_RUNNERS)}")
    return scene


def run_loaded_scene(scene: dict, out: Path, comm, progress: bool = True) -> int:
    """Dispatch a loaded scene to the runner of its kind."""
    module_name, func_name = SCENE_RUNNERS[scene["scene"]["kind"]].split(":")
    runner = getattr(importlib.import_module(module_name), func_name)
    return int(runner(scene, Path(out), comm, progress) or 0)


def main(args) -> int:
    """Run one scene."""
    from mpi4py import MPI

    from workbench.log import setup_logging

    comm = MPI.COMM_WORLD
    out = Path(args.out)
    setup_logging(comm, args.log or out / "workbench.log")
    scene = load_scene(args.scene, args.set)
    return run_loaded_scene(scene, out, comm, progress=not args.no_progress)
