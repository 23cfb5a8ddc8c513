"""Thick-sphere benchmark: time against error for the core solver, with an NGSolve peer.

Writes ``benchmarks/results/sphere.json`` and prints four tables:

1. the convergence ladder (mesh size x formulation, 30 volume steps through the maximum);
2. the levers on the default case (JIT flags, quadrature degree, predictor order);
3. 1 rank against 2 ranks (``mpirun -n 2``), with the largest pressure difference;
4. the peer (NGSolve, same problem, same steps) at matched accuracy.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from mpi4py import MPI

from benchmarks.common import (
    EventClock,
    machine,
    start_petsc_log,
    table,
    workbench_command,
    write_json,
)
from workbench import problem as problem_module
from workbench.stepping import StepSettings
from workbench.verify_sphere import SphereCase, run_sphere

REPO = Path(__file__).resolve().parents[1]
DEFAULT = {"size": 0.6, "formulation": "mixed", "kappa_over_mu": 1e4, "steps": 30}
COLUMNS = [
    ("label", "case", ""),
    ("size", "h", ".3g"),
    ("formulation", "form", ""),
    ("kappa_over_mu", "k/mu", ".0e"),
    ("dofs", "dofs", "d"),
    ("newton_iterations", "its", "d"),
    ("time_path_s", "wall s", ".2f"),
    ("assembly_s", "assemble s", ".2f"),
    ("factorisation_s", "factor s", ".2f"),
    ("triangular_solve_s", "solve s", ".3f"),
    ("per_iteration_s", "s/it", ".4f"),
    ("error_at_pmax", "err@Pmax", ".2e"),
    ("max_abs_relative_error", "max err", ".2e"),
]


def measured_run(label: str, case: SphereCase, step_settings: StepSettings | None = None) -> dict:
    """One run with the LU time split; returns the row of the table."""
    with EventClock() as clock:
        r = run_sphere(MPI.COMM_WORLD, case, step_settings=step_settings, show_progress=False)
    its = max(r["newton_iterations"], 1)
    row = {
        "label": label,
        **{k: r["case"][k] for k in ("size", "formulation", "kappa_over_mu", "steps")},
        **{
            k: r[k]
            for k in (
                "dofs",
                "newton_iterations",
                "time_path_s",
                "time_setup_s",
                "error_at_pmax",
                "max_abs_relative_error",
                "energy_balance_error",
                "status",
            )
        },
        "assembly_s": r["time_jacobian_s"] + r["time_residual_s"],
        "jacobian_assembly_s": r["time_jacobian_s"],
        "factorisation_s": clock.factorisation,
        "triangular_solve_s": clock.triangular_solve,
        "per_iteration_s": r["time_path_s"] / its,
    }
    print(table([row], COLUMNS).splitlines()[-1], flush=True)
    return row


def ladder() -> list[dict]:
    rows = []
    for formulation in ("mixed", "displacement"):
        for h in (0.6, 0.4, 0.2, 0.1):
            case = SphereCase(**{**DEFAULT, "size": h, "formulation": formulation})
            rows.append(measured_run("ladder", case))
    return rows


def levers() -> list[dict]:
    rows = []
    base = SphereCase(**DEFAULT)
    saved = problem_module.DEFAULT_JIT_OPTIONS
    try:
        problem_module.DEFAULT_JIT_OPTIONS = {"cffi_extra_compile_args": ["-O2", "-g0"]}
        rows.append(measured_run("jit -O2 (DOLFINx default)", base))
    finally:
        problem_module.DEFAULT_JIT_OPTIONS = saved
    rows.append(measured_run("jit tuned (default)", base))
    rows.append(
        measured_run("quadrature degree 4 (2k)", SphereCase(**DEFAULT, quadrature_degree=4))
    )
    rows.append(measured_run("quadrature degree 3 (default)", base))
    for order in (0, 1):
        rows.append(
            measured_run(f"predictor order {order}", base, StepSettings(extrapolation_order=order))
        )
    rows.append(measured_run("predictor order 2 (default)", base, StepSettings()))
    return rows


def two_ranks() -> dict:
    """The default case under mpirun -n 2, against the 1-rank run of the same case."""
    out = Path(tempfile.mkdtemp(prefix="wb-bench-"))
    args = [f"--set=sphere.{k}={v}" for k, v in DEFAULT.items() if k != "formulation"]
    cmd = workbench_command(
        2,
        "verify",
        "sphere",
        "--formulation",
        DEFAULT["formulation"],
        "--no-progress",
        "--out",
        str(out),
        *args,
    )
    subprocess.run(cmd, check=True, capture_output=True, cwd=REPO)
    two = json.loads((out / "sphere.json").read_text())
    one = run_sphere(MPI.COMM_SELF, SphereCase(**DEFAULT), show_progress=False)
    p1, p2 = np.array(one["pressure"][1:]), np.array(two["pressure"][1:])
    return {
        "one_rank_s": one["time_path_s"],
        "two_ranks_s": two["time_path_s"],
        "speedup": one["time_path_s"] / two["time_path_s"],
        "max_relative_pressure_difference": float(np.max(np.abs(p2 - p1) / np.abs(p1))),
        "dofs": one["dofs"],
    }


PEER_SIZES = (0.4, 0.3, 0.2, 0.15)


def peer() -> dict:
    """NGSolve on the same problem (same steps, kappa, order), one process per case.

    Each case runs in its own process (NGSolve brings its own threads and LU); the cheapest
    case with |error at P_max| <= 1e-3 is the peer at matched accuracy.
    """
    script = REPO / "benchmarks" / "peers" / "ngsolve_sphere.py"
    rows = []
    for maxh in PEER_SIZES:
        case = {"order": 2, "maxh": maxh, "kappa_ratio": DEFAULT["kappa_over_mu"], "steps": 30}
        case["threads"] = 1
        proc = subprocess.run(
            [sys.executable, str(script), "--worker", json.dumps(case)],
            capture_output=True,
            text=True,
            cwd=REPO,
            env={**os.environ, "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"},
        )
        if proc.returncode == 3:
            return {"skipped": (proc.stderr or proc.stdout).strip()[-500:]}
        if proc.returncode != 0:
            rows.append({"maxh": maxh, "failed": proc.stderr[-1000:]})
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        r.pop("records", None)
        rows.append(r)
        print(
            f"  ngsolve maxh = {maxh}: {r.get('dofs')} dofs, {r.get('newton_iterations')} its, "
            f"{r.get('wall_time_s', float('nan')):.2f} s, err@Pmax {r.get('error_at_pmax')}",
            flush=True,
        )
    ok = [r for r in rows if r.get("error_at_pmax") is not None and abs(r["error_at_pmax"]) <= 1e-3]
    return {"cases": rows, "matched": min(ok, key=lambda r: r["wall_time_s"]) if ok else None}


def main() -> dict:
    start_petsc_log()
    print("Sphere benchmark (octant, B/A = 1.1, 30 volume steps to 3.5 V0)", flush=True)
    print(table([], COLUMNS), flush=True)
    result = {"machine": machine(), "default_case": DEFAULT}
    result["ladder"] = ladder()
    result["levers"] = levers()
    result["mpi"] = two_ranks()
    result["peer"] = peer()
    print()
    print(table(result["ladder"] + result["levers"], COLUMNS))
    m = result["mpi"]
    print(
        f"\n2 ranks: {m['two_ranks_s']:.2f} s vs 1 rank {m['one_rank_s']:.2f} s "
        f"(x{m['speedup']:.2f}); max |dp|/p = {m['max_relative_pressure_difference']:.1e}"
    )
    ours = [
        r
        for r in result["ladder"]
        if r["error_at_pmax"] is not None and abs(r["error_at_pmax"]) <= 1e-3
    ]
    best = min(ours, key=lambda r: r["time_path_s"]) if ours else None
    matched = result["peer"].get("matched") if isinstance(result["peer"], dict) else None
    if best and matched:
        result["speedup_vs_peer"] = matched["wall_time_s"] / best["time_path_s"]
        print(
            f"matched accuracy (|err at P_max| <= 1e-3): workbench {best['time_path_s']:.2f} s "
            f"({best['dofs']} dofs, {best['formulation']}, h = {best['size']}) vs NGSolve "
            f"{matched['wall_time_s']:.2f} s ({matched['dofs']} dofs, maxh = {matched['maxh']}): "
            f"x{result['speedup_vs_peer']:.1f}"
        )
    else:
        print(f"peer: {json.dumps(result['peer'])[:1000]}")
    path = write_json("sphere", result)
    print(f"written {path}")
    return result


if __name__ == "__main__":
    main()
