"""Sweep benchmark: the reference study (5 x 5, s x t) on all cores, time per point and split.

Runs ``mpirun -n RANKS workbench sweep studies/eccentricity_thickness.toml`` (one rank per
point) into ``benchmarks/results/sweep-<study>/`` (resumed if interrupted: delete its
``points/`` for a fresh timing), then writes ``benchmarks/results/sweep-<study>.json`` and prints
the per-point table and how the time splits into meshing, form compilation + set-up, path
following and the rest (a refined point's first attempt is in the rest).
Environment: ``WB_SWEEP_STUDY`` (a study file instead of the reference one, e.g.
``studies/eccentricity_thickness_coarse.toml``), ``WB_SWEEP_RANKS`` (default 2),
``WB_SWEEP_SET`` (extra ``--set`` overrides, separated by spaces, e.g. ``mesh.size=0.5``),
``WB_SWEEP_TIMEOUT`` (seconds: stop the sweep then, SIGTERM; the table shows what finished and a
later call resumes), ``WB_SWEEP_GATHER=1`` (run nothing: rewrite ``study.nc`` from the points'
folders and tabulate them, e.g. after a study that shares the folder ran some of its points).
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import numpy as np

from benchmarks.common import RESULTS, machine, table, workbench_command, write_json

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "eccentricity_thickness.toml"


def main() -> dict:
    import xarray as xr

    study = Path(os.environ.get("WB_SWEEP_STUDY", STUDY)).resolve()
    ranks = int(os.environ.get("WB_SWEEP_RANKS", "2"))
    extra = os.environ.get("WB_SWEEP_SET", "").split()
    out = RESULTS / f"sweep-{study.stem}"
    cmd = workbench_command(ranks, "sweep", str(study))
    if os.environ.get("WB_SWEEP_TIMEOUT"):
        cmd = ["timeout", "-s", "TERM", os.environ["WB_SWEEP_TIMEOUT"], *cmd]
    cmd += ["--out", str(out), "--ranks-per-point", "1", "--no-progress"]
    for item in extra:
        cmd += ["--set", item]
    t0 = time.perf_counter()
    if os.environ.get("WB_SWEEP_GATHER"):
        from workbench.study import load_study
        from workbench.sweep import write_study

        loaded = load_study(study)
        write_study(loaded, loaded.points(), out)
    else:
        subprocess.run(cmd, cwd=ROOT, check=False)
    wall = time.perf_counter() - t0
    with xr.open_dataset(out / "study.nc", engine="h5netcdf") as ds:
        ds = ds.load()
    rows = []
    for idx in np.ndindex(ds["status"].shape):
        sel = {d: i for d, i in zip(ds["status"].dims, idx, strict=True)}
        point = ds.isel(sel)
        rows.append(
            {
                **{d: float(point[d]) for d in ds["status"].dims},
                "status": str(point["status"].values),
                "dofs": int(point["dofs"]),
                "steps": int(point["steps"]),
                "its": int(point["newton_iterations"]),
                **{
                    k: float(point[k])
                    for k in ("wall_time_s", "time_mesh_s", "time_setup_s", "time_path_s")
                },
                "p_st": float(point["snap_through_pressure_mbar"]),
                "p_sb": float(point["snap_back_pressure_mbar"]),
                "H": float(point["hysteresis_ratio"]),
                "area": float(point["swept_area_mm2"]),
                "reason": str(point["reason"].values)[:60],
            }
        )
    solved = [r for r in rows if r["status"] in ("ok", "failed")]
    split = {
        k: float(np.nansum([r[k] for r in solved]))
        for k in ("wall_time_s", "time_mesh_s", "time_setup_s", "time_path_s")
    }
    columns = [
        ("s", "s", ".2f"),
        ("t", "t", ".3f"),
        ("status", "status", ""),
        ("dofs", "dofs", "d"),
        ("steps", "states", "d"),
        ("its", "its", "d"),
        ("wall_time_s", "wall s", ".1f"),
        ("time_mesh_s", "mesh s", ".1f"),
        ("time_setup_s", "setup s", ".1f"),
        ("time_path_s", "path s", ".1f"),
        ("p_st", "p_st mbar", ".2f"),
        ("p_sb", "p_sb mbar", ".2f"),
        ("H", "H", ".3f"),
        ("area", "area", ".2f"),
    ]
    print(table(rows, columns))
    split["rest_s"] = split["wall_time_s"] - sum(
        split[k] for k in ("time_mesh_s", "time_setup_s", "time_path_s")
    )
    print(
        f"sweep wall time {wall:.1f} s on {ranks} ranks (this call); "
        f"sum over points: {split['wall_time_s']:.1f} s = mesh {split['time_mesh_s']:.1f} + "
        f"set-up/compile {split['time_setup_s']:.1f} + path {split['time_path_s']:.1f} + "
        f"rest {split['rest_s']:.1f}"
    )
    payload = {"machine": machine(), "study": str(study.relative_to(ROOT)), "ranks": ranks}
    payload.update(wall_time_s=wall, split=split)
    payload["rows"] = rows
    path = write_json(f"sweep-{study.stem}", payload)
    print(f"written {path}")
    return payload
