"""Actuator benchmark: the reference scene's whole cycle on a fidelity ladder, QoIs vs the finest.

``python -m benchmarks actuator`` runs every fidelity (each a complete volume-controlled device
cycle, ``loading.method = "device"``, into ``out/bench-actuator/LABEL``) and writes
``benchmarks/results/actuator.json``: per fidelity wall time (and its split: mesh, stepping,
relaxed snaps, Jacobian assembly, LU factorisations and solves, stability probes), dofs, states,
Newton iterations, fresh Jacobians and each quantity of interest with its relative difference
from the reference (finest) run. The default fidelity of the scene (and of ``make demo``) is the
cheapest one whose QoIs are all within :data:`TOLERANCE` of the reference.

``python -m benchmarks.actuator LABEL ...`` runs a subset (stored as ``actuator-LABELS.json``),
``--from LABEL=DIR`` takes a row from a finished ``workbench run`` folder whose resolved scene is
the label's (checked key by key), and ``--merge`` rebuilds ``actuator.json`` from the subsets.
Runs as many ranks as it is started with (``mpirun -n 2 python -m benchmarks.actuator``).
"""

from __future__ import annotations

import json
from pathlib import Path

from mpi4py import MPI

from benchmarks.common import machine, newest_rows, table, write_json
from workbench.actuator import QOI_KEYS, run_scene
from workbench.commands.run import load_scene
from workbench.log import setup_logging

SCENE = Path(__file__).resolve().parents[1] / "studies" / "scenes" / "eccentric_dome.toml"
OUT = Path("out") / "bench-actuator"
COMMON = [
    "loading.method=device",
    "loading.devices=['volume']",
    "stability.mirror=false",
    "outputs.fields=false",
    "outputs.frames=false",
    "fidelity.error_estimate=false",  # the ladder is the error estimate
]
NORMAL_SECTIONS = ["geometry.clamp=normal", "geometry.tip_cut=normal"]
# mesh.size <= 2.5 t = 0.5 mm is the coarsest one P2 layer admits (geometry validation). The
# last row is the reference of the differences.
FIDELITIES = [
    ("P2-P1 h0.5 L1", ["mesh.size=0.5"]),
    ("P2-P1 h0.5 L2", ["mesh.size=0.5", "mesh.layers=2"]),
    # ("P2-P1 h0.35 L2", ["mesh.size=0.35", "mesh.layers=2"]) was tried as the reference: its
    # snap-through is 26.68 mbar (-0.14 %), but Newton fails at V - V0 = 217.4 mm^3 on the
    # everted branch (dV/dp still > 0: a solver failure, not a fold), so the cycle stops.
    ("P2-P1 h0.45 L1", ["mesh.size=0.45"]),
    ("P2-P1 h0.4 L1", ["mesh.size=0.4"]),
    ("P2-P1 h0.35 L1", ["mesh.size=0.35"]),
    # the clamp along the base circle's normals (the shell's and the paper's S4R clamp)
    ("P2-P1 h0.5 L1 normal clamp", ["mesh.size=0.5", "geometry.clamp=normal"]),
    ("P2-P1 h0.35 L1 normal clamp", ["mesh.size=0.35", "geometry.clamp=normal"]),
    # ... and the tip region cut along the normals too: the shell's boundaries in 3D
    ("P2-P1 h0.5 L1 normal sections", NORMAL_SECTIONS + ["mesh.size=0.5"]),
    ("P2-P1 h0.35 L1 normal sections", NORMAL_SECTIONS + ["mesh.size=0.35"]),
    ("P2-P1 h0.25 L1 normal sections", NORMAL_SECTIONS + ["mesh.size=0.25"]),
    # the mid-surface shell (workbench/shell.py); Z: Gauss points through the thickness (3)
    ("shell h0.5 Z2", ["mesh.size=0.5", "model.formulation=shell", "model.thickness_points=2"]),
    ("shell h0.5", ["mesh.size=0.5", "model.formulation=shell"]),
    ("shell h0.5 Z4", ["mesh.size=0.5", "model.formulation=shell", "model.thickness_points=4"]),
    ("shell h0.35 Z2", ["mesh.size=0.35", "model.formulation=shell", "model.thickness_points=2"]),
    ("shell h0.35", ["mesh.size=0.35", "model.formulation=shell"]),
    ("shell h0.25", ["mesh.size=0.25", "model.formulation=shell"]),
    ("P2-P1 h0.25 L1", ["mesh.size=0.25"]),
]
TOLERANCE = 0.02  # relative difference from the reference run (the 2 %)


def resolved_scene(overrides: list[str]) -> dict:
    """The label's scene as ``workbench run`` resolves it (scene file + common + overrides)."""
    return load_scene(SCENE, [*COMMON, *overrides])


def row_from_run(label: str, overrides: list[str], folder: Path) -> dict:
    """One table row from a finished run folder (its summary.json and results.nc).

    Raises:
        ValueError: The folder's resolved scene is not the label's.
    """
    import xarray as xr

    with xr.open_dataset(folder / "results.nc", engine="h5netcdf") as ds:
        stored = json.loads(ds.attrs["scene"])
        jacobians = int(ds["jacobians"].values.sum())
    expected = json.loads(json.dumps(resolved_scene(overrides)))
    differ = sorted(
        f"{table_}.{key}"
        for table_ in set(expected) | set(stored)
        for key in set(expected.get(table_, {})) | set(stored.get(table_, {}))
        if expected.get(table_, {}).get(key) != stored.get(table_, {}).get(key)
    )
    if differ:
        raise ValueError(f"{folder} is not a run of {label!r}: {', '.join(differ)} differ")
    s = json.loads((folder / "summary.json").read_text())
    snaps = s.get("snap_events") or []
    return {
        "label": label,
        "overrides": overrides,
        "folder": str(folder),
        "ranks": s["ranks"],
        "dofs": s["dofs"],
        "cells": s["cells"],
        "states": s["steps"],
        "snaps": len(snaps),
        "newton_iterations": s["newton_iterations"],
        "jacobians": jacobians,
        "wall_time_s": s["wall_time_s"],
        "time_mesh_s": s["time_mesh_s"],
        "time_path_s": s["time_path_s"],
        "time_snaps_s": sum(e.get("relaxation_wall_time_s") or 0.0 for e in snaps),
        "time_jacobian_s": s["time_jacobian_s"],
        "time_linear_solve_s": s["time_linear_solve_s"],
        "time_stability_s": s["time_stability_s"],
        "status": s["status"],
        **{k: s[k] for k in QOI_KEYS},
    }


def run_fidelity(comm: MPI.Comm, label: str, overrides: list[str]) -> dict:
    """Run the label's complete cycle into ``OUT/LABEL``; its table row."""
    folder = OUT / label.replace(" ", "_")
    setup_logging(comm, folder / "workbench.log", verbose=False)  # the run's story, as the CLI's
    run_scene(resolved_scene(overrides), folder, comm, progress=False)
    comm.barrier()
    return row_from_run(label, overrides, folder)


def relative_differences(rows: list[dict], reference: dict) -> None:
    """Add ``rel_KEY`` = (Q - Q_ref) / |Q_ref| to every row (None where undefined)."""
    for r in rows:
        for k in QOI_KEYS:
            a, b = r[k], reference[k]
            r[f"rel_{k}"] = None if a is None or b is None or b == 0 else (a - b) / abs(b)
        rel = [abs(r[f"rel_{k}"]) for k in QOI_KEYS if r[f"rel_{k}"] is not None]
        r["max_rel_difference"] = max(rel) if rel else None


COLUMNS = [
    ("label", "fidelity", ""),
    ("dofs", "dofs", "d"),
    ("states", "states", "d"),
    ("snaps", "snaps", "d"),
    ("newton_iterations", "its", "d"),
    ("jacobians", "LUs", "d"),
    ("wall_time_s", "wall s", ".0f"),
    ("time_snaps_s", "snaps s", ".0f"),
    ("time_stability_s", "stab s", ".0f"),
    ("snap_through_pressure_mbar", "p_st mbar", ".2f"),
    ("rel_snap_through_pressure_mbar", "rel", "+.3f"),
    ("snap_back_pressure_mbar", "p_sb mbar", ".2f"),
    ("rel_snap_back_pressure_mbar", "rel", "+.3f"),
    ("hysteresis_ratio", "H", ".4f"),
    ("rel_hysteresis_ratio", "rel", "+.3f"),
    ("W_in_mJ", "W_in mJ", ".4f"),
    ("rel_W_in_mJ", "rel", "+.3f"),
    ("swept_area_mm2", "area", ".3f"),
    ("rel_swept_area_mm2", "rel", "+.3f"),
    ("tip_extent_x_mm", "x ext", ".3f"),
    ("rel_tip_extent_x_mm", "rel", "+.3f"),
    ("tip_extent_y_mm", "z ext", ".3f"),
    ("rel_tip_extent_y_mm", "rel", "+.3f"),
]


def report(comm: MPI.Comm, rows: list[dict], name: str, meta: dict) -> dict:
    """Differences from the last row, the default fidelity, the table; ``NAME.json`` (rank 0)."""
    reference = rows[-1]
    relative_differences(rows, reference)
    within = [
        r
        for r in rows[:-1]
        if r["status"] == "complete"
        # a rung that changes the dome (e.g. geometry.clamp) is a comparison, not a fidelity
        and not any(o.startswith("geometry.") for o in r.get("overrides", []))
        and r["max_rel_difference"] is not None
        and r["max_rel_difference"] <= TOLERANCE
    ]
    default = min(within, key=lambda r: r["wall_time_s"]) if within else reference
    payload = {**meta, "tolerance": TOLERANCE, "default_fidelity": default["label"], "rows": rows}
    if comm.rank == 0:
        print(table(rows, COLUMNS))
        print(
            f"default fidelity: {default['label']} (cheapest with every QoI within "
            f"{TOLERANCE:.0%} of {reference['label']})"
        )
        print(f"written {write_json(name, payload)}")
    return payload


def main(labels: list[str] | None = None, runs: dict[str, str] | None = None) -> dict:
    """Run (or take from ``runs``: label -> folder) the chosen fidelities and report them."""
    comm = MPI.COMM_WORLD
    runs = runs or {}
    chosen = [
        f for f in FIDELITIES if not (labels or runs) or f[0] in (labels or []) or f[0] in runs
    ]
    rows = [
        row_from_run(label, ov, Path(runs[label]))
        if label in runs
        else run_fidelity(comm, label, ov)
        for label, ov in chosen
    ]
    subset = labels or list(runs)
    name = "actuator" + "".join("-" + label.replace(" ", "_") for label in subset)
    return report(comm, rows, name, {"machine": machine(), "ranks": comm.size})


def merge() -> dict:
    """The full table from the subsets' files (each fidelity from its newest run)."""
    found = newest_rows("actuator")
    labels = [label for label, _ in FIDELITIES if label in found]
    rows = [found[label][0] for label in labels]
    sources = {label: {"file": found[label][1], "machine": found[label][2]} for label in labels}
    return report(MPI.COMM_WORLD, rows, "actuator", {"merged_from": sources})


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("labels", nargs="*", help="fidelities to run (default: all)")
    parser.add_argument(
        "--from",
        dest="runs",
        action="append",
        default=[],
        metavar="LABEL=DIR",
        help="take the row of LABEL from a finished run folder",
    )
    parser.add_argument("--merge", action="store_true", help="the full table from subset runs")
    args = parser.parse_args()
    if args.merge:
        merge()
    else:
        main(args.labels, dict(item.split("=", 1) for item in args.runs))
