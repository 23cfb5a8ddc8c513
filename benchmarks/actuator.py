"""Actuator benchmark: the reference scene at three fidelities, QoIs against the finest.

Writes ``benchmarks/results/actuator.json`` and prints wall time, dofs, states, Newton
iterations and each quantity of interest with its difference from the finest run.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

from mpi4py import MPI

from benchmarks.common import machine, table, write_json
from workbench.actuator import QOI_KEYS, ActuatorSettings, summarize, trace
from workbench.commands.run import load_scene

SCENE = Path(__file__).resolve().parents[1] / "studies" / "scenes" / "eccentric_dome.toml"
FIDELITIES = [
    ("coarse", ["mesh.size=0.5"]),
    ("medium", ["mesh.size=0.4"]),
    ("fine", ["mesh.size=0.3"]),
]


def run_fidelity(label: str, overrides: list[str]) -> dict:
    settings = ActuatorSettings.from_scene(load_scene(SCENE, overrides))
    settings.fields = settings.frames = False
    out = Path(tempfile.mkdtemp(prefix=f"wb-act-{label}-"))
    result = trace(MPI.COMM_WORLD, settings, show_progress=False, out=out)
    s = summarize(result, settings)
    row = {
        "label": label,
        "mesh_size": settings.mesh.size,
        "dofs": s["dofs"],
        "states": s["steps"],
        "newton_iterations": s["newton_iterations"],
        "wall_time_s": s["wall_time_s"],
        "status": s["status"],
        **{k: s[k] for k in QOI_KEYS},
    }
    print(f"  {label}: {row}", flush=True)
    return row


def main() -> dict:
    rows = [run_fidelity(label, ov) for label, ov in FIDELITIES]
    finest = rows[-1]
    for r in rows:
        for k in QOI_KEYS:
            a, b = r[k], finest[k]
            r[f"d_{k}"] = None if a is None or b is None else a - b
    columns = [
        ("label", "fidelity", ""),
        ("mesh_size", "h", ".2f"),
        ("dofs", "dofs", "d"),
        ("states", "states", "d"),
        ("newton_iterations", "its", "d"),
        ("wall_time_s", "wall s", ".1f"),
        ("snap_through_pressure_mbar", "p_st mbar", ".2f"),
        ("d_snap_through_pressure_mbar", "d p_st", "+.2f"),
        ("hysteresis_ratio", "H", ".3f"),
        ("d_hysteresis_ratio", "d H", "+.3f"),
        ("swept_area_mm2", "area", ".2f"),
        ("d_swept_area_mm2", "d area", "+.2f"),
    ]
    print(table(rows, columns))
    path = write_json("actuator", {"machine": machine(), "rows": rows})
    print(f"written {path}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
