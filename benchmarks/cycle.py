"""Cycle benchmark: the reference scene's default cycle as ``make demo``'s scene runs it, repeated.

The issue's speed target is this cycle (the default fidelity, mirror probe on) in <= 2 minutes
on 2 cores. The machine's speed moves by ~20 % within an hour, so one run says little: this
runs it ``WB_CYCLE_RUNS`` times (default 3) as ``mpirun -n WB_CYCLE_RANKS workbench run``
(default 2 ranks; pictures, fields and the error estimate's coarse run off, one BLAS thread),
each into ``out/bench-cycle/RUN``, and reports every run (wall, system time, the split from its
``summary.json``, Newton iterations, QoIs) and the median. ``WB_CYCLE_HEAP=both`` alternates
runs with the freed memory kept in the heap (``keep``, :mod:`workbench.heap`) and glibc's
defaults (``system``), for the before/after of that setting; ``keep`` (default) or ``system``
runs one. Writes ``benchmarks/results/cycle.json``.
"""

from __future__ import annotations

import json
import os
import resource
import statistics
import subprocess
import time
from pathlib import Path

from benchmarks.common import machine, table, workbench_command, write_json
from workbench.actuator import QOI_KEYS

ROOT = Path(__file__).resolve().parents[1]
SCENE = ROOT / "studies" / "scenes" / "eccentric_dome.toml"
OUT = ROOT / "out" / "bench-cycle"
SETTINGS = ["outputs.frames=false", "outputs.fields=false", "fidelity.error_estimate=false"]
HEAPS = {"keep": ["keep"], "system": ["system"], "both": ["keep", "system"]}


def children_system_time() -> float:
    """System CPU seconds of the finished child processes (mpirun and its ranks)."""
    return resource.getrusage(resource.RUSAGE_CHILDREN).ru_stime


def run_cycle(label: str, heap: str, ranks: int) -> dict:
    """One ``workbench run`` of the default scene; its row (times in s)."""
    out = OUT / label
    cmd = workbench_command(ranks, "run", str(SCENE))
    for item in SETTINGS:
        cmd += ["--set", item]
    cmd += ["--out", str(out)]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "WORKBENCH_HEAP": heap}
    system0, t0 = children_system_time(), time.perf_counter()
    with open(OUT / f"{label}.log", "w") as log:
        subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, check=True)
    wall = time.perf_counter() - t0
    summary = json.loads((out / "summary.json").read_text())
    return {
        "label": label,
        "heap": heap,
        "process_wall_s": wall,
        "system_s": children_system_time() - system0,
        **{
            k: summary[k]
            for k in (
                "wall_time_s",
                "time_jacobian_s",
                "time_linear_solve_s",
                "time_stability_s",
                "newton_iterations",
                "steps",
                "dofs",
            )
        },
        **{k: summary[k] for k in QOI_KEYS},
    }


COLUMNS = [
    ("label", "run", ""),
    ("heap", "heap", ""),
    ("wall_time_s", "cycle s", ".1f"),
    ("process_wall_s", "process s", ".1f"),
    ("system_s", "system s", ".1f"),
    ("time_jacobian_s", "Jacobian s", ".1f"),
    ("time_linear_solve_s", "LU + solves s", ".1f"),
    ("time_stability_s", "probes s", ".1f"),
    ("newton_iterations", "its", "d"),
    ("snap_through_pressure_mbar", "p_st mbar", ".6f"),
    ("snap_back_pressure_mbar", "p_sb mbar", ".6f"),
    ("hysteresis_ratio", "H", ".6f"),
]


def main() -> dict:
    """Run the cycles, print the table and the medians, write ``results/cycle.json``."""
    runs = int(os.environ.get("WB_CYCLE_RUNS", "3"))
    ranks = int(os.environ.get("WB_CYCLE_RANKS", "2"))
    heap = os.environ.get("WB_CYCLE_HEAP", "keep")
    if heap not in HEAPS:
        raise SystemExit(f"WB_CYCLE_HEAP = {heap!r} must be one of {sorted(HEAPS)}")
    if runs < 1 or ranks < 1:
        raise SystemExit(f"WB_CYCLE_RUNS = {runs} and WB_CYCLE_RANKS = {ranks} must be >= 1")
    OUT.mkdir(parents=True, exist_ok=True)
    rows = []
    for i in range(runs):
        for h in HEAPS[heap]:
            rows.append(run_cycle(f"{h}-{i + 1}", h, ranks))
            print(table(rows[-1:], COLUMNS).splitlines()[-1], flush=True)
    medians = {
        h: statistics.median(r["wall_time_s"] for r in rows if r["heap"] == h) for h in HEAPS[heap]
    }
    print(table(rows, COLUMNS))
    print("median cycle s: " + ", ".join(f"{h} {m:.1f}" for h, m in medians.items()))
    payload = {"machine": machine(), "ranks": ranks, "scene": str(SCENE.relative_to(ROOT))}
    payload.update(settings=SETTINGS, median_wall_time_s=medians, rows=rows)
    path = write_json("cycle", payload)
    print(f"written {path}")
    return payload
