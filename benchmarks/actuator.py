"""Actuator benchmark: the reference scene on a mesh ladder, QoIs against the finest run.

``python -m benchmarks actuator`` writes ``benchmarks/results/actuator.json`` and prints, per
fidelity, wall time (and its split: mesh, path, Jacobian assembly, LU factorisations and solves,
stability probes), dofs, states, Newton iterations, fresh Jacobians and each quantity of interest
with its relative difference from the finest run. The default fidelity of the scene (and of
``make demo``) is the cheapest one whose QoIs are all within :data:`TOLERANCE` of the finest.
Runs as many ranks as it is started with (``mpirun -n 2 python -m benchmarks actuator``).
"""

from __future__ import annotations

import time
from pathlib import Path

from mpi4py import MPI

from benchmarks.common import machine, table, write_json
from workbench.actuator import QOI_KEYS, ActuatorSettings, summarize, trace
from workbench.commands.run import load_scene

SCENE = Path(__file__).resolve().parents[1] / "studies" / "scenes" / "eccentric_dome.toml"
# mesh.size <= 2.5 t = 0.5 mm is the coarsest one P2 layer admits (geometry validation).
FIDELITIES = [
    ("h0.5", ["mesh.size=0.5"]),
    ("h0.4", ["mesh.size=0.4"]),
    ("h0.3", ["mesh.size=0.3"]),
]
TOLERANCE = 0.02  # relative difference from the finest run (the 2 %)


def run_fidelity(label: str, overrides: list[str]) -> dict:
    """Trace the scene with ``overrides`` (fields and pictures off); one table row."""
    comm = MPI.COMM_WORLD
    settings = ActuatorSettings.from_scene(load_scene(SCENE, overrides))
    settings.fields = settings.frames = False
    load = _load_average()
    t0 = time.perf_counter()
    result = trace(comm, settings, show_progress=False)
    wall = time.perf_counter() - t0
    s = summarize(result, settings)
    row = {
        "label": label,
        "overrides": overrides,
        "mesh_size": settings.mesh.size,
        "formulation": settings.formulation.kind,
        "ranks": comm.size,
        "dofs": s["dofs"],
        "cells": s["cells"],
        "states": s["steps"],
        "newton_iterations": s["newton_iterations"],
        "jacobians": result["jacobians"],
        "wall_time_s": wall,
        "time_mesh_s": s["time_mesh_s"],
        "time_path_s": s["time_path_s"],
        "time_jacobian_s": s["time_jacobian_s"],
        "time_linear_solve_s": s["time_linear_solve_s"],
        "time_stability_s": s["time_stability_s"],
        "load_average_1min": [load, _load_average()],
        "status": s["status"],
        **{k: s[k] for k in QOI_KEYS},
    }
    if comm.rank == 0:
        print(f"  {label}: {row}", flush=True)
    return row


def _load_average() -> float:
    try:
        return float(Path("/proc/loadavg").read_text().split()[0])
    except OSError:
        return float("nan")


def relative_differences(rows: list[dict], reference: dict) -> None:
    """Add ``rel_KEY`` = (Q - Q_ref) / |Q_ref| to every row (None where undefined)."""
    for r in rows:
        for k in QOI_KEYS:
            a, b = r[k], reference[k]
            r[f"rel_{k}"] = None if a is None or b is None or b == 0 else (a - b) / abs(b)
        rel = [abs(r[f"rel_{k}"]) for k in QOI_KEYS if r[f"rel_{k}"] is not None]
        r["max_rel_difference"] = max(rel) if rel else None


def main() -> dict:
    """Run the ladder, print the table, write the JSON, name the default fidelity."""
    rows = [run_fidelity(label, ov) for label, ov in FIDELITIES]
    finest = rows[-1]
    relative_differences(rows, finest)
    within = [
        r
        for r in rows[:-1]
        if r["status"] == "complete"
        and r["max_rel_difference"] is not None
        and r["max_rel_difference"] <= TOLERANCE
    ]
    default = min(within, key=lambda r: r["wall_time_s"]) if within else finest
    columns = [
        ("label", "fidelity", ""),
        ("dofs", "dofs", "d"),
        ("states", "states", "d"),
        ("newton_iterations", "its", "d"),
        ("jacobians", "LUs", "d"),
        ("wall_time_s", "wall s", ".1f"),
        ("time_stability_s", "stab s", ".1f"),
        ("snap_through_pressure_mbar", "p_st mbar", ".2f"),
        ("rel_snap_through_pressure_mbar", "rel", "+.3f"),
        ("snap_back_pressure_mbar", "p_sb mbar", ".2f"),
        ("rel_snap_back_pressure_mbar", "rel", "+.3f"),
        ("hysteresis_ratio", "H", ".4f"),
        ("rel_hysteresis_ratio", "rel", "+.3f"),
        ("swept_area_mm2", "area", ".3f"),
        ("rel_swept_area_mm2", "rel", "+.3f"),
        ("tip_extent_x_mm", "x ext", ".3f"),
        ("rel_tip_extent_x_mm", "rel", "+.3f"),
        ("tip_extent_y_mm", "z ext", ".3f"),
        ("rel_tip_extent_y_mm", "rel", "+.3f"),
    ]
    payload = {
        "machine": machine(),
        "tolerance": TOLERANCE,
        "default_fidelity": default["label"],
        "rows": rows,
    }
    if MPI.COMM_WORLD.rank == 0:
        print(table(rows, columns))
        print(
            f"default fidelity: {default['label']} (cheapest with every QoI within "
            f"{TOLERANCE:.0%} of {finest['label']})"
        )
        path = write_json("actuator", payload)
        print(f"written {path}")
    return payload


if __name__ == "__main__":
    main()
