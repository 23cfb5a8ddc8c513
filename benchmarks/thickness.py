"""Mesh convergence of the inflation: through the thickness (layers), in plane, element.

``python -m benchmarks thickness`` (or ``python -m benchmarks.thickness [LABEL ...]`` for a
subset) inflates the reference dome under volume control from rest to V - V0 =
:data:`VOLUME` mm^3 at every fidelity of :data:`FIDELITIES` and compares the pressure
p(V) and the pillar tilt at the same volumes with the finest run (the last one). This is the
smooth, jump-free part of the cycle, so the differences are discretisation errors alone; it
tells how many cells through the thickness the actuator needs before any snap is computed.
Writes ``benchmarks/results/thickness.json`` and prints a table.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from mpi4py import MPI

from benchmarks.common import machine, newest_rows, table, write_json
from workbench.actuator import ActuatorModel, ActuatorSettings
from workbench.commands.run import load_scene
from workbench.stepping import PathFollower, StepSettings

SCENE = Path(__file__).resolve().parents[1] / "studies" / "scenes" / "eccentric_dome.toml"
VOLUME = 40.0  # mm^3: past the first pressure bump (~2.4 mm^3) and into the tilting
SAMPLES = 40  # requested volumes, evenly spaced in (0, VOLUME]
COMMON = [
    "stability.inertia=false",
    "branching.enabled=false",
    "outputs.fields=false",
    "outputs.frames=false",
]
FIDELITIES = [
    ("P2-P1 h0.5 L1", ["mesh.size=0.5", "mesh.layers=1"]),
    (
        "P2 k200 h0.5 L1",
        ["mesh.size=0.5", "model.formulation=displacement", "material.kappa_over_mu=200"],
    ),
    ("P2-P1 k200 h0.5 L1", ["mesh.size=0.5", "material.kappa_over_mu=200"]),
    ("P2-P1 k50 h0.5 L1", ["mesh.size=0.5", "material.kappa_over_mu=50"]),
    ("P2-P1 unsplit h0.5 L1", ["mesh.size=0.5", "material.split=none"]),
    ("P2-P0 h0.5 L1", ["mesh.size=0.5", "model.pressure_element=P0"]),
    ("P2-P1 h0.5 L2", ["mesh.size=0.5", "mesh.layers=2"]),
    ("P2-P0 h0.5 L2", ["mesh.size=0.5", "mesh.layers=2", "model.pressure_element=P0"]),
    ("P2-P1 h0.35 L1", ["mesh.size=0.35", "mesh.layers=1"]),
    ("P2-P1 h0.5 L3", ["mesh.size=0.5", "mesh.layers=3"]),
    ("P2-P1 h0.35 L2", ["mesh.size=0.35", "mesh.layers=2"]),
]


def inflate(comm: MPI.Comm, label: str, overrides: list[str], volume: float = VOLUME) -> dict:
    """Volume-controlled inflation to ``volume`` (mm^3); p (mbar) and tilt (deg) per sample.

    The path ends early where the volume-controlled branch folds (no step converges):
    ``end_volume_mm3`` and ``end_pressure_mbar`` are its last state.
    """
    settings = ActuatorSettings.from_scene(load_scene(SCENE, COMMON + overrides))
    t0 = time.perf_counter()
    model = ActuatorModel(comm, settings)
    pb = model.problem
    model.enable_jacobian_reuse()
    v0 = model.rest_volume
    n = max(SAMPLES, int(round(SAMPLES * volume / VOLUME)))
    samples = v0 + volume * np.arange(1, n + 1) / n
    pressure, tilt = {}, {}

    def on_point(problem, point) -> None:
        if point.requested:
            pressure[point.control] = 1e4 * point.pressure
            tilt[point.control] = model.pillar()[1]

    follower = PathFollower(
        pb, StepSettings(jump_guard=3.0, jump_floor=0.25), on_point=on_point, show_progress=False
    )
    path = follower.follow(samples, first_step=0.5)
    wall = time.perf_counter() - t0
    reached = [v for v in samples if v in pressure]
    row = {
        "label": label,
        "overrides": overrides,
        "dofs": pb.space.dofmap.index_map.size_global * pb.space.dofmap.index_map_bs,
        "cells": model.mesh.topology.index_map(3).size_global,
        "states": len(path.points),
        "newton_iterations": int(sum(pt.iterations for pt in path.points)),
        "wall_time_s": wall,
        "status": path.status,
        "end_volume_mm3": path.points[-1].volume - v0 if path.points else 0.0,
        "end_pressure_mbar": 1e4 * path.points[-1].pressure if path.points else 0.0,
        "message": path.message,
        "volume_mm3": [float(v - v0) for v in reached],
        "pressure_mbar": [float(pressure[v]) for v in reached],
        "tilt_deg": [float(tilt[v]) for v in reached],
    }
    if comm.rank == 0:
        print(
            f"  {label}: {wall:.0f} s, {row['dofs']} dofs, {row['states']} states, "
            f"p(max) {max(row['pressure_mbar'], default=float('nan')):.3f} mbar",
            flush=True,
        )
    return row


def compare(rows: list[dict], reference: dict) -> None:
    """Add the max differences of p (mbar, and relative to max p) and tilt (deg) to each row."""
    n = min(len(reference["pressure_mbar"]), *(len(r["pressure_mbar"]) for r in rows))
    p_ref = np.array(reference["pressure_mbar"][:n])
    t_ref = np.array(reference["tilt_deg"][:n])
    for r in rows:
        dp = np.abs(np.array(r["pressure_mbar"][:n]) - p_ref)
        r["compared_up_to_mm3"] = reference["volume_mm3"][n - 1] if n else 0.0
        r["max_dp_mbar"] = float(dp.max()) if n else None
        r["max_dp_rel"] = float(dp.max() / np.abs(p_ref).max()) if n else None
        r["max_dtilt_deg"] = float(np.abs(np.array(r["tilt_deg"][:n]) - t_ref).max()) if n else None
        r["p_bump_mbar"] = float(max(r["pressure_mbar"][: max(1, n // 4)])) if n else None
        r["p_max_mbar"] = float(max(r["pressure_mbar"][:n])) if n else None


def main(labels: list[str] | None = None, volume: float = VOLUME) -> None:
    comm = MPI.COMM_WORLD
    chosen = [f for f in FIDELITIES if not labels or f[0] in labels]
    rows = [inflate(comm, label, overrides, volume) for label, overrides in chosen]
    # A subset (labels given) is stored beside the full table, not over it.
    name = "thickness" + (f"-V{volume:g}" if volume != VOLUME else "")
    name += "".join("-" + label.replace(" ", "_") for label in labels or [])
    report(comm, rows, name, {"machine": machine(), "ranks": comm.size, "volume_mm3": volume})


def merge(volume: float = VOLUME) -> None:
    """The full table from the subsets' files (each fidelity from its newest run)."""
    stem = "thickness" + (f"-V{volume:g}" if volume != VOLUME else "")
    found = newest_rows(stem, lambda payload: payload.get("volume_mm3") == volume)
    labels = [label for label, _ in FIDELITIES if label in found]
    rows = [found[label][0] for label in labels]
    sources = {label: {"file": found[label][1], "machine": found[label][2]} for label in labels}
    report(MPI.COMM_WORLD, rows, stem, {"volume_mm3": volume, "merged_from": sources})


def report(comm: MPI.Comm, rows: list[dict], name: str, meta: dict) -> None:
    """Compare with the last (finest) row, print the table, write ``NAME.json`` (rank 0)."""
    compare(rows, rows[-1])
    if comm.rank == 0:
        cols = [
            ("label", "fidelity", ""),
            ("dofs", "dofs", "d"),
            ("states", "states", "d"),
            ("newton_iterations", "Newton its", "d"),
            ("wall_time_s", "wall s", ".0f"),
            ("p_bump_mbar", "first bump mbar", ".3f"),
            ("p_max_mbar", "max p mbar", ".3f"),
            ("max_dp_mbar", "max |dp| mbar", ".3f"),
            ("max_dp_rel", "/ max p", ".3f"),
            ("max_dtilt_deg", "max |dtilt| deg", ".2f"),
            ("compared_up_to_mm3", "up to mm3", ".1f"),
            ("end_volume_mm3", "end V-V0 mm3", ".2f"),
            ("end_pressure_mbar", "end p mbar", ".3f"),
        ]
        print(table(rows, cols), flush=True)
        write_json(name, {**meta, "rows": rows})


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("labels", nargs="*", help="fidelities to run (default: all)")
    parser.add_argument("--volume", type=float, default=VOLUME, help="inflate to V - V0 (mm^3)")
    parser.add_argument("--merge", action="store_true", help="the full table from subset runs")
    args = parser.parse_args()
    if args.merge:
        merge(args.volume)
    else:
        main(args.labels, args.volume)
