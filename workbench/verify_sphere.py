r"""Verification against the exact inflation of a thick incompressible neo-Hookean sphere.

An octant (x, y, z >= 0, symmetry planes) of the shell A <= R <= B is inflated by one of the
three devices of :mod:`workbench.cavity`; the computed pressure is compared at every step with
P/mu = f(l_b) - f(l_a), f(l) = 2/l + 1/(2 l^4) (:mod:`workbench.exact`). For B/A = 1.1 the
curve has a pressure maximum at l_a = 1.4264 (V/V0 = 2.90). Checks reported alongside:

- the relative pressure error at each step and at the step nearest the pressure maximum;
- the energy balance: the work \\int p dV along the path against the stored energy;
- the reference cavity volume of the (curved) mesh against 4/3 pi A^3.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
from mpi4py import MPI
from scipy.integrate import cumulative_simpson

from workbench import exact
from workbench.cavity import GasControl, PressureControl, VolumeControl
from workbench.config import check_choice, check_range
from workbench.log import info
from workbench.materials import SPLITS, NeoHookean
from workbench.problem import CavityProblem, Formulation
from workbench.stepping import PathFollower, StepSettings


@dataclass
class SphereCase:
    """One verification run (mm, MPa).

    Attributes:
        inner_radius: A.
        outer_radius: B.
        mu: Shear modulus.
        kappa_over_mu: Bulk-to-shear modulus ratio (the exact solution is its infinite limit).
        size: Mesh size h.
        order: Displacement degree = geometry order (1 or 2).
        formulation: ``"displacement"`` or ``"mixed"``.
        pressure_element: Solid pressure of the mixed formulation, ``"P1"`` or ``"P0"``.
        split: The neo-Hookean energy's split, ``"isochoric"`` or ``"none"``
            (:class:`workbench.materials.NeoHookean`).
        steps: Number of equal steps of the control parameter.
        control: ``"volume"`` (0 .. V_max), ``"pressure"`` (0 .. p_max) or ``"gas"``.
        volume_ratio: V_max / V0 for volume control.
        pressure_ratio: p_max / P_max(exact) for pressure control.
        dead_volume_ratio: V_dead / V0 for gas control.
        gas_volume_ratio: The gas amount is stepped up to the largest gas amount of the exact
            path on V0 .. gas_volume_ratio V0 (with V_dead = 50 V0 the gas can hold the cavity up
            to V/V0 = 3.69 and the far equilibrium with that gas amount is at V/V0 = 12.85).
        quadrature_degree: Volume quadrature degree (None: the formulation's default).
    """

    inner_radius: float = 1.0
    outer_radius: float = 1.1
    mu: float = 1.0
    kappa_over_mu: float = 1.0e4
    size: float = 0.1
    order: int = 2
    formulation: str = "mixed"
    pressure_element: str = "P1"
    split: str = "isochoric"
    steps: int = 30
    control: str = "volume"
    volume_ratio: float = 3.5
    pressure_ratio: float = 1.1
    dead_volume_ratio: float = 50.0
    gas_volume_ratio: float = 14.0
    quadrature_degree: int | None = None

    def __post_init__(self):
        check_range("sphere.inner_radius", self.inner_radius, 0.0, low_open=True)
        check_range("sphere.outer_radius", self.outer_radius, self.inner_radius, low_open=True)
        check_range("sphere.mu", self.mu, 0.0, low_open=True)
        check_range("sphere.kappa_over_mu", self.kappa_over_mu, 1.0, 1e8)
        check_range("sphere.size", self.size, 0.0, self.outer_radius, low_open=True)
        check_choice("sphere.order", self.order, (1, 2))
        check_choice("sphere.formulation", self.formulation, ("displacement", "mixed"))
        check_choice("sphere.split", self.split, SPLITS)
        check_range("sphere.steps", self.steps, 2, 10000)
        check_choice("sphere.control", self.control, ("volume", "pressure", "gas"))
        check_range("sphere.volume_ratio", self.volume_ratio, 1.0, 10.0, low_open=True)
        check_range("sphere.pressure_ratio", self.pressure_ratio, 0.0, 10.0, low_open=True)
        check_range("sphere.dead_volume_ratio", self.dead_volume_ratio, 0.0, 1e6)
        check_range("sphere.gas_volume_ratio", self.gas_volume_ratio, 1.0, 30.0, low_open=True)

    @property
    def reference_volume(self) -> float:
        """V0 = 4/3 pi A^3 (mm^3)."""
        return 4.0 / 3.0 * math.pi * self.inner_radius**3

    def exact_pressure(self, volume):
        return exact.thick_sphere_pressure(volume, self.inner_radius, self.outer_radius, self.mu)

    def exact_maximum(self) -> tuple[float, float, float]:
        return exact.thick_sphere_pressure_maximum(self.inner_radius, self.outer_radius, self.mu)


def build_problem(
    comm: MPI.Comm, case: SphereCase, snes_options: dict | None = None, extra_residual=None
):
    """Mesh the octant and set up the cavity problem at rest under the case's device.

    ``extra_residual`` is passed to :class:`CavityProblem` (e.g. :mod:`workbench.dynamics`).
    """
    from geometry.sphere import INNER, SYM_X, SYM_Y, SYM_Z, sphere_octant_mesh

    mesh_data, mesh_info = sphere_octant_mesh(
        comm, case.inner_radius, case.outer_radius, size=case.size, order=case.order
    )
    v0 = case.reference_volume
    control = {
        "volume": lambda: VolumeControl(target=v0),
        "pressure": lambda: PressureControl(target=0.0),
        "gas": lambda: GasControl(
            target=GasControl(0.0, case.dead_volume_ratio * v0).value_at(v0, 0.0),
            dead_volume=case.dead_volume_ratio * v0,
        ),
    }[case.control]()
    material = NeoHookean(mu=case.mu, kappa=case.kappa_over_mu * case.mu, split=case.split)
    problem = CavityProblem(
        comm,
        mesh_data.mesh,
        mesh_data.facet_tags,
        material,
        wetted_tags=[INNER],
        dirichlet=[(SYM_X, [0]), (SYM_Y, [1]), (SYM_Z, [2])],
        control=control,
        formulation=Formulation(
            kind=case.formulation,
            degree=case.order,
            pressure_element=case.pressure_element,
            quadrature_degree=case.quadrature_degree,
        ),
        symmetry_factor=8.0,
        snes_options=snes_options,
        name="sphere",
        extra_residual=extra_residual,
    )
    return problem, mesh_info


def control_targets(case: SphereCase, control) -> np.ndarray:
    """The requested control values of the case (excluding the rest state)."""
    v0 = case.reference_volume
    if case.control == "volume":
        return np.linspace(v0, case.volume_ratio * v0, case.steps + 1)[1:]
    if case.control == "pressure":
        return np.linspace(0.0, case.pressure_ratio * case.exact_maximum()[2], case.steps + 1)[1:]
    # Gas: up to the largest gas amount of the exact open-system path on [V0, V_end], so that a
    # fold of m(V) (where the gas can no longer hold the cavity) is passed if there is one.
    volumes = np.linspace(v0, case.gas_volume_ratio * v0, 2000)
    m_end = float(np.max(control.value_at(volumes, case.exact_pressure(volumes))))
    return np.linspace(control.target, m_end, case.steps + 1)[1:]


def run_sphere(
    comm: MPI.Comm,
    case: SphereCase,
    snes_options: dict | None = None,
    step_settings: StepSettings | None = None,
    show_progress: bool = True,
) -> dict:
    """Run one case and return its results (JSON-serialisable, identical on all ranks)."""
    t_start = time.perf_counter()
    problem, mesh_info = build_problem(comm, case, snes_options)
    t_setup = time.perf_counter() - t_start
    v0 = case.reference_volume
    rest_volume = problem.cavity_volume()
    mesh_volume_error = rest_volume / v0 - 1.0
    energies = [problem.strain_energy()]

    def on_point(pb, point):
        energies.append(pb.strain_energy())

    follower = PathFollower(problem, step_settings, on_point=on_point, show_progress=show_progress)
    targets = control_targets(case, problem.control)
    t0 = time.perf_counter()
    path = follower.follow(targets)
    t_path = time.perf_counter() - t0

    volume = np.concatenate([[rest_volume], path.array("volume")])
    pressure = np.concatenate([[0.0], path.array("pressure")])
    exact_p = case.exact_pressure(volume)
    with np.errstate(divide="ignore", invalid="ignore"):
        rel_error = np.where(exact_p > 0, (pressure - exact_p) / exact_p, 0.0)
    la_max, v_max, p_max = case.exact_maximum()
    i_max = int(np.argmin(np.abs(volume - v_max)))
    reached_maximum = bool(volume[-1] >= v_max)
    work = cumulative_simpson(pressure, x=volume, initial=0.0) if len(volume) > 2 else None
    energy = np.array(energies)
    energy_error = (
        float(np.max(np.abs(work - energy)) / max(np.max(np.abs(energy)), 1e-300))
        if work is not None
        else None
    )
    timings = problem.system.timings
    result = {
        "case": asdict(case),
        "dofs": problem.num_dofs(),
        "cells": int(mesh_info["quality"]["n_cells"]),
        "mesh_volume_error": mesh_volume_error,
        "status": path.status,
        "message": path.message,
        "events": path.events,
        "volume": volume.tolist(),
        "pressure": pressure.tolist(),
        "exact_pressure": exact_p.tolist(),
        "relative_error": rel_error.tolist(),
        "iterations": [0, *path.array("iterations").astype(int).tolist()],
        "requested": [True, *path.array("requested").astype(bool).tolist()],
        "max_abs_relative_error": float(np.max(np.abs(rel_error))),
        "pressure_maximum_exact": p_max,
        "volume_at_maximum_exact": v_max,
        "error_at_pmax": float(rel_error[i_max]) if reached_maximum else None,
        "volume_at_pmax_step": float(volume[i_max]),
        "strain_energy": energy.tolist(),
        "work": None if work is None else work.tolist(),
        "energy_balance_error": energy_error,
        "newton_iterations": int(timings.iterations),
        "solves": int(timings.solves),
        "time_setup_s": t_setup,
        "time_path_s": t_path,
        "time_residual_s": timings.residual,
        "time_jacobian_s": timings.jacobian,
        "time_linear_solve_s": timings.linear_solve,
        "ranks": comm.size,
    }
    problem.system.destroy()
    return result


def write_outputs(comm: MPI.Comm, result: dict, out: Path) -> None:
    """Write ``sphere.json`` and ``sphere.png`` to ``out`` (rank 0)."""
    if comm.rank != 0:
        return
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / "sphere.json.tmp"
    tmp.write_text(json.dumps(result, indent=1))
    tmp.replace(out / "sphere.json")
    from postprocess.sphere import plot_sphere

    plot_sphere(result, out / "sphere.png")


def summary_line(result: dict) -> str:
    """One line: error at the pressure maximum, energy balance, cost."""
    c = result["case"]
    e_pmax = result["error_at_pmax"]
    return (
        f"sphere {c['control']} control, {c['formulation']} P{c['order']}, h = {c['size']}, "
        f"kappa/mu = {c['kappa_over_mu']:.0e}: {result['dofs']} dofs, "
        f"{result['newton_iterations']} Newton its, {result['time_path_s']:.2f} s; "
        f"max |rel. error| = {result['max_abs_relative_error']:.2e}, at P_max "
        f"{'n/a' if e_pmax is None else f'{e_pmax:.2e}'}; energy balance "
        f"{result['energy_balance_error']:.1e}; status {result['status']}"
    )


def log_summary(comm: MPI.Comm, result: dict) -> None:
    """Log the summary line and the stop message (rank 0)."""
    info(comm, summary_line(result))
    if result["message"]:
        info(comm, result["message"])
