"""What one LU costs: the one-layer solid against a shell on the same in-plane mesh.

The measurement behind the shell proposal (README, "Speed: the actuator scene"): the cycle's
time is LU factorisations (about 4.5 per state), and a one-layer P2 solid has fronts as wide as
a 3D body. For each mesh size of the reference dome (half model) this factorises, with MUMPS
through PETSc (the cycle's solver, METIS ordering):

- the solid: the Taylor-Hood space (P2 displacement x P1 solid pressure) of the tetrahedral
  mesh, with a form of the mixed formulation's sparsity (every u-u, u-p and p-p coupling of a
  cell). The real bordered Jacobian at mesh 0.35 has 9.5 GFlop and 24M factor entries
  (README); this form gives 9.3 GFlop and 23.8M.
- a shell: P2 triangles on the solid mesh's wetted surface (the same in-plane mesh), with 5
  unknowns per node (displacement + two director components, a Naghdi/Reissner-Mindlin shell)
  and with 6 (displacement + a 3-vector director or rotation).

Flops (MUMPS RINFOG(3)) and factor entries (INFOG(29)) do not depend on the machine's load;
the times do. ``python -m benchmarks factorisation [SIZE ...]`` -> ``results/factorisation.json``.
"""

from __future__ import annotations

import sys
import time

import basix.ufl
import ufl
from dolfinx import fem
from dolfinx import mesh as dmesh
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from benchmarks.common import machine, table, write_json
from geometry import WETTED, build_actuator_mesh
from workbench.actuator import ActuatorSettings
from workbench.commands.run import load_scene
from workbench.petsc_options import apply_options, unique_prefix

SCENE = "studies/scenes/eccentric_dome.toml"
SIZES = (0.5, 0.35, 0.25)
LU_OPTIONS = {
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
}


def factorise(comm: MPI.Comm, A: PETSc.Mat) -> dict:
    """MUMPS LU of ``A``: sizes, flops, and the time of a second numeric factorisation.

    The second factorisation reuses the analysis, as every Newton iteration of a cycle does.
    """
    ksp = PETSc.KSP().create(comm)
    prefix = unique_prefix("factorisation")
    apply_options(prefix, LU_OPTIONS)
    ksp.setOptionsPrefix(prefix)
    ksp.setOperators(A)
    ksp.setFromOptions()
    t0 = time.perf_counter()
    ksp.setUp()
    first = time.perf_counter() - t0
    A.shift(0.0)  # marks the matrix changed: the next set-up factorises again
    A.assemble()
    ksp.setOperators(A)
    t0 = time.perf_counter()
    ksp.setUp()
    numeric = time.perf_counter() - t0
    b = A.createVecLeft()
    b.set(1.0)
    x = b.duplicate()
    t0 = time.perf_counter()
    ksp.solve(b, x)
    solve = time.perf_counter() - t0
    factor = ksp.getPC().getFactorMatrix()
    row = {
        "unknowns": A.getSize()[0],
        "nonzeros": int(A.getInfo()["nz_used"]),
        "factor_entries": int(factor.getMumpsInfog(29)),
        "gflop": float(factor.getMumpsRinfog(3)) / 1e9,
        "time_analysis_and_lu_s": first,
        "time_lu_s": numeric,
        "time_solve_s": solve,
    }
    for obj in (ksp, b, x):
        obj.destroy()
    return row


def solid_matrix(mesh) -> PETSc.Mat:
    """A matrix of the mixed P2-P1 formulation's sparsity on the tetrahedral mesh."""
    cell = mesh.basix_cell()
    P2 = basix.ufl.element("Lagrange", cell, 2, shape=(3,))
    P1 = basix.ufl.element("Lagrange", cell, 1)
    W = fem.functionspace(mesh, basix.ufl.mixed_element([P2, P1]))
    u, p = ufl.TrialFunctions(W)
    v, q = ufl.TestFunctions(W)
    # grad-grad + mass on u, the divergence coupling, a small p-p block (nonsingular).
    a = (
        ufl.inner(ufl.grad(u), ufl.grad(v))
        + ufl.inner(u, v)
        + p * ufl.div(v)
        + q * ufl.div(u)
        - 1e-3 * p * q
    ) * ufl.dx
    A = fem_petsc.assemble_matrix(fem.form(a))
    A.assemble()
    return A


def shell_matrix(surface, unknowns_per_node: int) -> PETSc.Mat:
    """A matrix of a P2 shell's sparsity: ``unknowns_per_node`` coupled fields on triangles."""
    E = basix.ufl.element("Lagrange", surface.basix_cell(), 2, shape=(unknowns_per_node,))
    V = fem.functionspace(surface, E)
    w, z = ufl.TrialFunction(V), ufl.TestFunction(V)
    A = fem_petsc.assemble_matrix(
        fem.form((ufl.inner(ufl.grad(w), ufl.grad(z)) + ufl.inner(w, z)) * ufl.dx)
    )
    A.assemble()
    return A


def measure(comm: MPI.Comm, size: float) -> list[dict]:
    """The solid's and the shells' LU rows at in-plane mesh size ``size`` (mm)."""
    settings = ActuatorSettings.from_scene(load_scene(SCENE, [f"mesh.size={size}"]))
    mesh_data, _ = build_actuator_mesh(comm, settings.geometry, settings.mesh, settings.variant)
    mesh = mesh_data.mesh
    rows = []
    A = solid_matrix(mesh)
    rows.append({"label": f"solid P2-P1 h{size}", "mesh_size": size, **factorise(comm, A)})
    A.destroy()
    wetted = mesh_data.facet_tags.find(WETTED)
    surface = dmesh.create_submesh(mesh, mesh.topology.dim - 1, wetted)[0]
    for n in (5, 6):
        A = shell_matrix(surface, n)
        rows.append({"label": f"shell P2 x {n} h{size}", "mesh_size": size, **factorise(comm, A)})
        A.destroy()
    solid = rows[0]
    for r in rows:
        r["gflop_vs_solid"] = r["gflop"] / solid["gflop"]
    return rows


COLUMNS = [
    ("label", "discretisation", ""),
    ("unknowns", "unknowns", ",d"),
    ("nonzeros", "nonzeros", ",d"),
    ("factor_entries", "factor entries", ",d"),
    ("gflop", "GFlop", ".2f"),
    ("gflop_vs_solid", "x solid", ".3f"),
    ("time_lu_s", "LU s", ".2f"),
    ("time_solve_s", "solve s", ".3f"),
]


def main(sizes: list[float] | None = None) -> dict:
    """Measure every size, print the table, write ``results/factorisation.json`` (rank 0)."""
    comm = MPI.COMM_WORLD
    rows = [row for size in (sizes or SIZES) for row in measure(comm, size)]
    payload = {"machine": machine(), "ranks": comm.size, "rows": rows}
    if comm.rank == 0:
        print(table(rows, COLUMNS))
        print(f"-> {write_json('factorisation', payload)}")
    return payload


if __name__ == "__main__":
    main([float(a) for a in sys.argv[1:]] or None)
