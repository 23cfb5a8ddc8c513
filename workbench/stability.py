r"""Stability of the traced states under each device, from the inertia of one factorisation.

At a converged state the volume-controlled bordered Jacobian A = [[K, -b], [-b^T, 0]] (K the
field block K - p V'', b = dV/du of the model part) is factorised by MUMPS LDL^T, whose count
of negative pivots is the number of negative eigenvalues of A (Sylvester's law of inertia). With
n0 the count at rest (the solid-pressure block of the mixed formulation is negative definite;
0 for pure displacement):

- volume control: A's inertia is that of K on the constraint surface b^T du = 0 plus one
  positive and one negative eigenvalue, so  unstable_volume = n_neg(A) - 1 - n0;
- pressure control: Haynsworth: n_neg(A) = n_neg(K) + [dV/dp > 0], so
  unstable_pressure = n_neg(A) - [dV/dp > 0] - n0, with dV/dp the path slope;
- gas control: the gas adds the rank-one stiffness c k b b^T, c = p_abs / (V + V_dead); by the
  determinant lemma it removes one negative eigenvalue of K iff 1 + c dV/dp < 0, so
  unstable_gas = unstable_pressure - [1 + c dV/dp < 0].

A change of an unstable count between neighbouring states is a limit point of that device if
its control variable (p, V or m) has an extremum there, and otherwise a bifurcation (a branch the
traced path does not follow, e.g. a non-axisymmetric mode).
"""

from __future__ import annotations

import numpy as np
from petsc4py import PETSc

from workbench.cavity import PressureControl, VolumeControl
from workbench.hysteresis import control_variable
from workbench.petsc_options import apply_options, unique_prefix

INERTIA_OPTIONS = {
    "ksp_type": "preonly",
    "pc_type": "cholesky",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_13": 1,  # no ScaLAPACK root: the inertia is exact in parallel too
    "mat_mumps_icntl_24": 1,
    "mat_mumps_icntl_14": 200,
}


class InertiaProbe:
    """Negative-pivot counts of the volume-controlled Jacobian of a CavityProblem.

    Args:
        problem: The :class:`workbench.problem.CavityProblem`.
    """

    def __init__(self, problem):
        self.problem = problem
        self.prefix = unique_prefix("inertia")
        apply_options(self.prefix, INERTIA_OPTIONS)
        ksp = PETSc.KSP().create(problem.comm)
        ksp.setOptionsPrefix(self.prefix)
        ksp.setFromOptions()
        self.ksp = ksp
        self.matrix = problem.system.A.duplicate()
        self.matrix.setLGMap(*problem.system.A.getLGMap())

    def negative_pivots(self) -> int:
        """n_neg of the volume-controlled Jacobian at the current state (collective)."""
        pb = self.problem
        device = pb.control
        pb.control = VolumeControl(target=pb.cavity_volume())
        A = self.matrix
        A.zeroEntries()
        pb._evaluate_jacobian(A)
        A.assemble()
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        pb.control = device
        self.ksp.setOperators(A)
        self.ksp.setUp()
        return int(self.ksp.getPC().getFactorMatrix().getMumpsInfog(12))

    def destroy(self) -> None:
        self.ksp.destroy()
        self.matrix.destroy()


class FrozenPressure(PressureControl):
    """Pressure held, decoupled from the field: [[K, 0], [0, 1]] (for antisymmetric modes)."""

    couples_volume = False


class AntisymmetricProbe(InertiaProbe):
    """Negative eigenvalues of K for perturbations antisymmetric about a half model's mirror.

    ``mirror_problem`` is a second :class:`workbench.problem.CavityProblem` on the same mesh and
    space whose mirror-plane condition is antisymmetric (u_x = u_z = 0 instead of u_y = 0). At
    the state of ``problem`` (copied in) the pressure is frozen and decoupled, because an
    antisymmetric perturbation does not change the full device's volume; the count minus the
    count at rest is the number of unstable antisymmetric modes: the mirror symmetry assumed by
    the half model is lost when it becomes positive.
    """

    def __init__(self, problem, mirror_problem):
        super().__init__(mirror_problem)
        self.source = problem

    def negative_pivots(self) -> int:
        mirror, src = self.problem, self.source
        mirror.state.x.array[:] = src.state.x.array
        mirror.state.x.scatter_forward()
        mirror.pressure.value = src.pressure.value
        mirror.control = FrozenPressure(target=float(src.pressure.value))
        A = self.matrix
        A.zeroEntries()
        mirror._cache_key = None
        mirror._evaluate_jacobian(A)
        A.assemble()
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.ksp.setOperators(A)
        self.ksp.setUp()
        return int(self.ksp.getPC().getFactorMatrix().getMumpsInfog(12))


def path_slope_dv_dp(volume: np.ndarray, pressure: np.ndarray) -> np.ndarray:
    """dV/dp along a traced path from central differences in the path parameter."""
    dv = np.gradient(np.asarray(volume, float))
    dp = np.gradient(np.asarray(pressure, float))
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(dp != 0.0, dv / dp, np.inf)


def classify(
    negative_pivots,
    volume,
    pressure,
    dead_volume: float,
    p_atm: float,
) -> dict:
    """Unstable-mode counts per device and the critical points between states.

    Args:
        negative_pivots: n_neg of the volume-controlled Jacobian at each state (state 0 = rest).
        volume: Total cavity volume at each state (mm^3).
        pressure: Gauge pressure at each state (MPa).
        dead_volume: Gas device's dead volume (mm^3).
        p_atm: Atmospheric pressure (MPa).

    Returns:
        ``{"unstable": {device: counts}, "critical_points": [...]}``.
    """
    n = np.asarray(negative_pivots, int)
    volume, pressure = np.asarray(volume, float), np.asarray(pressure, float)
    n0 = n[0] - 1
    slope = path_slope_dv_dp(volume, pressure)
    unstable_volume = n - 1 - n0
    unstable_pressure = n - (slope > 0).astype(int) - n0
    c = (pressure + p_atm) / (volume + dead_volume)
    unstable_gas = unstable_pressure - ((1.0 + c * slope) < 0).astype(int)
    unstable = {
        "volume": np.maximum(unstable_volume, 0),
        "pressure": np.maximum(unstable_pressure, 0),
        "gas": np.maximum(unstable_gas, 0),
    }
    events = []
    for device, counts in unstable.items():
        cv = control_variable(device, volume, pressure, dead_volume, p_atm)
        dc = np.sign(np.diff(cv))
        for i in np.nonzero(np.diff(counts))[0]:
            lo, hi = max(i - 1, 0), min(i + 1, len(dc) - 1)
            extremum = bool(np.any(dc[lo : hi + 1] != dc[lo]))
            events.append(
                {
                    "device": device,
                    "between_states": [int(i), int(i + 1)],
                    "type": "limit point" if extremum else "bifurcation",
                    "unstable_before": int(counts[i]),
                    "unstable_after": int(counts[i + 1]),
                    "volume": float(0.5 * (volume[i] + volume[i + 1])),
                    "pressure": float(0.5 * (pressure[i] + pressure[i + 1])),
                }
            )
    return {"unstable": unstable, "critical_points": events}
