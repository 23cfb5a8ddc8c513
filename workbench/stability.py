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
from dolfinx import fem
from mpi4py import MPI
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


NEWTON_PROBE_WINDOW = 0.1
"""The Newton solver's LDL^T counts for a state if it was assembled within this fraction of the
step to the state (see :meth:`InertiaProbe.newton_count`)."""


TANGENT_REFINEMENTS = 5
TANGENT_REFINEMENT_TOLERANCE = 1e-3
"""Iterative refinement of a tangent from the Newton solver's factorisation (at most so many
steps, until the correction is this fraction of the tangent)."""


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
        self._block = None  # K without Dirichlet rows, when no caller provides it
        # (device, state key, tangent scale, Newton's serial) of the factorisation the KSP
        # holds (or, with a serial, the Newton solver's): the scale turns A^-1 (its
        # right-hand side) into dx/dc (see tangent).
        self._factored = None
        self._here = None  # (count, state key) of the last volume-device count
        self._recorded = None  # (count, this rank's state array) of the last recorded state
        self._tangent_block = (None, None)  # (K of a state without conditions, its key)
        self.factorisations = 0  # LDL^T factorisations of this probe
        self.newton_counts = 0  # counts taken from the Newton solver's factorisation

    def newton_count(self, device: str, field_block: PETSc.Mat | None = None) -> int | None:
        """The volume device's count at a state to record, from the Newton solver's LDL^T.

        Collective. None where it does not stand for the current state: count with
        :meth:`negative_pivots`. ``field_block`` (as for :meth:`negative_pivots`, if the caller
        has it) saves an assembly when the :meth:`tangent` is refined.

        The solver factorises the same matrix by LDL^T at an iterate x_j of the solve that
        reached this state x (``BorderedSystem.factorisation``); its inertia is that of x unless
        an eigenvalue crosses zero between x_j and x. It is taken if x_j lies within
        :data:`NEWTON_PROBE_WINDOW` of the step from the last recorded state
        (:meth:`note_recorded`) to x (max norm of the displacement) and the count is that
        state's: a change of the count is always counted at x itself, and a crossing inside
        the window is found at the next state.
        """
        self._tangent_block = (None, None)
        if device != "volume":
            return None
        pb = self.problem
        key = pb.state_key()
        here = (
            self._here is not None
            and self._here[1] == key
            and self._factored is not None
            and self._factored[:2] == ("volume", key)
        )
        if pb.comm.allreduce(int(here), op=MPI.MIN):
            self._tangent_block = (field_block, key)
            return self._here[0]  # counted at this very state (e.g. the landing of a snap)
        recorded = self._recorded
        held = pb.system.factorisation("volume")
        if recorded is None or held is None:
            return None
        x = pb.get_state()
        x_j, count, serial = held
        window = pb.max_displacement_change(x, x_j)
        step = pb.max_displacement_change(x, recorded[1])
        if count != recorded[0] or window > NEWTON_PROBE_WINDOW * step:
            return None
        self._factored = ("volume", key, -1.0 / pb.symmetry_factor, serial)
        self._here = (count, key)
        self._tangent_block = (field_block, key)
        self.newton_counts += 1
        return count

    def note_recorded(self, count: int) -> None:
        """Keep the state just recorded and its volume count: :meth:`newton_count`'s reference."""
        self._recorded = (count, self.problem.get_state())

    def forget(self) -> None:
        """Drop the recorded state (the model's path resumes elsewhere, e.g. a hand-over)."""
        self._recorded = None

    def negative_pivots(
        self, field_block: PETSc.Mat | None = None, device: str = "volume", gas=None
    ) -> int:
        """n_neg of the device's symmetric bordered Jacobian at the current state (collective).

        Args:
            field_block: K - p V'' at the current state without Dirichlet conditions (from
                :func:`assemble_unconstrained`); assembled here if not given.
            device: ``"volume"``: [[K, -b], [-b^T, 0]]; ``"pressure"``: [[K, 0], [0, 1]];
                ``"gas"``: [[K, -b], [-b^T, -1/(k c)]], whose Schur complement is the gas
                device's stiffness K + k c b b^T (c = p_abs / (V + V_dead), k the symmetry
                factor). Subtract the count at rest to get the unstable modes of the device.
            gas: ``(dead_volume, p_atm)`` for ``device = "gas"``.
        """
        self._tangent_block = (None, None)
        A = self.matrix
        if field_block is None and device == "volume":
            pb = self.problem
            self._assemble_volume_matrix()
            self._factored = ("volume", pb.state_key(), -1.0 / pb.symmetry_factor, None)
        else:
            if field_block is None:
                if self._block is None:
                    self._block = self.problem.system.A.duplicate()
                field_block = assemble_unconstrained(self.problem, self._block)
            scale = self._from_block(field_block, device, gas)
            self._factored = (device, self.problem.state_key(), scale, None)
        count = self._factor_and_count(A)
        if device == "volume":
            self._here = (count, self.problem.state_key())
        return count

    def tangent(self, device: str) -> np.ndarray | None:
        """The equilibrium path's tangent dx/dc at the current state (collective).

        From the factorisation of the last :meth:`negative_pivots` (one pair of triangular
        solves), if that was of this state under this device, or from the Newton solver's that
        :meth:`newton_count` took for this state (refined, :meth:`_refined_solve`); else None.
        With the volume
        device's matrix [[K, -b], [-b^T, 0]] (its volume row is -(V - V_t)/k = 0, V = k
        V_model the device's volume) the derivative of the equilibrium (u, p) with respect to
        the target V_t is dx/dV_t = -A^-1 e_N / k; with the pressure
        device's [[K, 0], [0, 1]], K du/dp = b (from K du - b dp = 0), so dx/dp solves
        A w = (b, 1); the gas device's row g = p_abs - m / (V + V_dead) = 0, linearised
        (c k b^T du + dp = dm / (V + V_dead)) and scaled by -1/(k c) as in its matrix
        [[K, -b], [-b^T, -1/(k c)]], gives dx/dm = -A^-1 e_N / (k p_abs) (c = p_abs /
        (V + V_dead) at equilibrium). ``c`` is the device's control (V, p or m); a failed or
        singular factorisation gives None. Returned as this rank's part of a bordered vector
        (indexed like ``get_state``).
        """
        pb = self.problem
        valid = (
            self._factored is not None
            and self._factored[0] == device
            and self._factored[1] == pb.state_key()
            and self._factored[2] is not None  # the antisymmetric probe's: no tangent
        )
        if not pb.comm.allreduce(int(valid), op=MPI.MIN):
            return None
        system = pb.system
        rhs, w = self.matrix.createVecs()
        arr = rhs.getArray()
        arr[:] = 0.0
        if device == "pressure":
            arr[: system.n_owned] = pb._pieces()[1]
        if system.owns_multiplier:
            arr[system.n_owned] = 1.0
        serial = self._factored[3]
        if serial is None:
            solved = self._own_solve(rhs, w)
        else:  # the Newton solver's factorisation (checked when it was taken)
            solved = self._refined_solve(serial, rhs, w)
        slope = w.getArray(readonly=True).copy()
        rhs.destroy()
        w.destroy()
        usable = solved and bool(np.all(np.isfinite(slope)))
        if not pb.comm.allreduce(int(usable), op=MPI.MIN):
            return None
        slope *= self._factored[2]
        return slope

    def _assemble_volume_matrix(self) -> PETSc.Mat:
        """The volume device's [[K, -b], [-b^T, 0]] at the current state, in :attr:`matrix`.

        From the field block :meth:`newton_count` was given at this state, if any.
        """
        pb, A = self.problem, self.matrix
        block, key = self._tangent_block
        if block is not None and pb.comm.allreduce(int(key == pb.state_key()), op=MPI.MIN):
            self._from_block(block, "volume")
        else:
            control = pb.control
            pb.control = VolumeControl(target=pb.cavity_volume())
            A.zeroEntries()
            pb._evaluate_jacobian(A)
            pb.control = control
        A.assemble()
        return A

    def _from_block(self, field_block: PETSc.Mat, device: str, gas=None) -> float | None:
        """The device's bordered matrix in :attr:`matrix` from K without conditions.

        Copies ``field_block``, applies the Dirichlet rows and adds the border; returns the
        tangent's scale (:meth:`_add_border`).
        """
        A = self.matrix
        field_block.copy(A, structure=PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
        self.problem.system.apply_bcs(A)
        return self._add_border(A, device, gas)

    def _refined_solve(self, serial: int, rhs: PETSc.Vec, w: PETSc.Vec) -> bool:
        """Solve A w = rhs, A this state's matrix, with the Newton solver's LDL^T of A_j.

        A_j is A at an iterate next to the state: iterative refinement w <- w + A_j^-1 (rhs -
        A w) until the correction is below :data:`TANGENT_REFINEMENT_TOLERANCE` of w (max norm
        of the displacement, and the multiplier's entry), at most :data:`TANGENT_REFINEMENTS`
        times. Without it the tangent is A_j's, and the predictor's miss doubles (measured on
        the reference dome). Where it does not converge (next to a critical point A_j^-1 A
        may not contract) or the solver's factorisation is gone, A itself is factorised (the
        probe's own LDL^T, as :meth:`negative_pivots` would).
        """
        system, pb = self.problem.system, self.problem
        A = self._assemble_volume_matrix()
        converged = system.solve_with_factorisation(serial, rhs, w)
        if converged:
            r, dw = rhs.duplicate(), w.duplicate()
            for _ in range(TANGENT_REFINEMENTS):
                A.mult(w, r)
                r.aypx(-1.0, rhs)  # r = rhs - A w
                if not system.solve_with_factorisation(serial, r, dw):
                    converged = False
                    break
                w.axpy(1.0, dw)
                w_arr, dw_arr = w.getArray(readonly=True), dw.getArray(readonly=True)
                small = pb.max_displacement(dw_arr) <= (
                    TANGENT_REFINEMENT_TOLERANCE * pb.max_displacement(w_arr)
                ) and abs(system.multiplier_from_array(dw_arr)) <= (
                    TANGENT_REFINEMENT_TOLERANCE * abs(system.multiplier_from_array(w_arr))
                )
                if small:
                    break
            else:
                converged = False
            r.destroy()
            dw.destroy()
        if converged:
            return True
        self._factor_and_count(A)
        self._factored = (*self._factored[:3], None)
        return self._own_solve(rhs, w)

    def _own_solve(self, rhs: PETSc.Vec, w: PETSc.Vec) -> bool:
        """Solve with the probe's own factorisation; False if it is unusable.

        A failed factorisation (its solve gives Inf/NaN) or one with null pivots (MUMPS
        ICNTL(24): the matrix singular to working precision, at a critical point) has no
        usable solution.
        """
        self.ksp.solve(rhs, w)
        factor = self.ksp.getPC().getFactorMatrix()
        return self.ksp.getConvergedReason() > 0 and factor.getMumpsInfog(28) == 0

    def _factor_and_count(self, A: PETSc.Mat) -> int:
        """LDL^T of the assembled symmetric ``A`` (MUMPS); its count of negative pivots."""
        A.assemble()
        A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        self.ksp.setOperators(A)
        self.ksp.setUp()
        self.factorisations += 1
        return int(self.ksp.getPC().getFactorMatrix().getMumpsInfog(12))

    def _add_border(self, A: PETSc.Mat, device: str = "volume", gas=None) -> float:
        """The device's border (volume: column -V', row -V'^T, g = -(V - V_t)/k, g_V k = -1).

        Returns the scale of the device's tangent (:meth:`tangent`): -1/k (volume), 1
        (pressure), -1/(k p_abs) (gas).
        """
        pb = self.problem
        system = pb.system
        k = pb.symmetry_factor
        if device == "pressure":  # p fixed: the field block alone, a unit corner
            row = np.zeros(system.n_global) if system.owns_multiplier else None
            system.add_border(A, np.zeros(system.n_owned), row, 1.0)
            return 1.0
        _, d_volume, _ = pb._pieces()
        full = system.gather_to_owner(d_volume)
        corner, scale = 0.0, -1.0 / k
        if device == "gas":
            dead_volume, p_atm = gas
            p_abs = pb.cavity_pressure() + p_atm
            corner = -(pb.cavity_volume() + dead_volume) / (k * p_abs)  # -1/(k c)
            scale = -1.0 / (k * p_abs)
        system.add_border(A, -d_volume, None if full is None else -full, corner)
        return scale

    def destroy(self) -> None:
        self.ksp.destroy()
        self.matrix.destroy()
        if self._block is not None:
            self._block.destroy()


class FrozenPressure(PressureControl):
    """Pressure held, decoupled from the field: [[K, 0], [0, 1]] (for antisymmetric modes)."""

    couples_volume = False


class AntisymmetricProbe(InertiaProbe):
    """Negative eigenvalues of K for perturbations antisymmetric about a half model's mirror.

    ``mirror_problem`` is a second :class:`workbench.problem.CavityProblem` on the same mesh and
    space whose mirror-plane condition is antisymmetric (u_x = u_z = 0 instead of u_y = 0). At
    the state of ``problem`` the pressure is frozen and decoupled, because an antisymmetric
    perturbation does not change the full device's volume: the matrix is [[K_a, 0], [0, 1]],
    K_a the field block under the antisymmetric conditions. The count minus the count at rest
    is the number of unstable antisymmetric modes: the mirror symmetry assumed by the half
    model is lost when it becomes positive.
    """

    def __init__(self, problem, mirror_problem):
        super().__init__(mirror_problem)
        self.source = problem

    def negative_pivots(self, field_block: PETSc.Mat | None = None, device=None, gas=None) -> int:
        if field_block is not None:  # the same K, other Dirichlet rows (same space and state)
            return super().negative_pivots(field_block, "antisymmetric")
        src = self.source
        return self.count_at(src.state.x.array, float(src.pressure.value))

    def count_at(self, values: np.ndarray, pressure: float) -> int:
        """The count at a state of the source problem given by its field array and pressure.

        ``values``: this rank's array of the source's state function, ghosts included (as
        ``problem.state.x.array``); ``pressure`` in MPa. Collective.
        """
        mirror = self.problem
        mirror.state.x.array[:] = values
        mirror.state.x.scatter_forward()
        mirror.pressure.value = pressure
        mirror.control = FrozenPressure(target=pressure)
        A = self.matrix
        A.zeroEntries()
        mirror.invalidate()
        mirror._evaluate_jacobian(A)
        return self._factor_and_count(A)

    def _add_border(self, A: PETSc.Mat, device=None, gas=None) -> None:
        super()._add_border(A, "pressure")  # the pressure frozen and decoupled
        return None  # no path tangent: not the path's own matrix


class MirrorSchedule:
    """The antisymmetric probe at every ``stride``-th recorded state, filled in around changes.

    The count of a state between two counted ones is taken as theirs where they agree (it is
    recorded as not counted, ``antisymmetric_counted`` = 0); where they differ, every state
    between them is counted, so the first state at which an antisymmetric mode is unstable,
    and the first at which none is again, are found exactly. What this misses: a mode
    unstable at fewer than ``stride`` consecutive states that all lie between two counted
    ones with equal counts. ``stride = 1`` counts every state.

    Args:
        probe: The :class:`AntisymmetricProbe`.
        records: The run's per-state records, patched in place (keys
            ``antisymmetric_negative_pivots``, ``antisymmetric_counted``).
        stride: Count at most every this many states.
    """

    def __init__(self, probe: AntisymmetricProbe, records: list, stride: int = 1):
        self.probe = probe
        self.records = records
        self.stride = int(stride)
        self._last: tuple[int, int] | None = None  # (index, count) of the last counted state
        self._skipped: list[tuple[int, np.ndarray, float]] = []  # (index, values, p) since

    def due(self, index: int) -> bool:
        """Whether the state to be recorded as ``index`` is factorised (every ``stride``-th)."""
        return self._last is None or index - self._last[0] >= self.stride

    def count(self, index: int, field_block: PETSc.Mat | None = None) -> tuple[int, bool]:
        """The count of the state being recorded as ``index`` and whether it was factorised.

        Collective. ``field_block`` as for :meth:`AntisymmetricProbe.negative_pivots`.
        """
        if not self.due(index):
            src = self.probe.source
            self._skipped.append((index, src.state.x.array.copy(), float(src.pressure.value)))
            return self._last[1], False
        count = self.probe.negative_pivots(field_block)
        self._fill_in(count)
        self._last = (index, count)
        return count, True

    def finish(self) -> None:
        """Count the last recorded state if it was skipped (collective; after the trace)."""
        if not self._skipped:
            return
        index, values, pressure = self._skipped.pop()
        count = self.probe.count_at(values, pressure)
        self._fill_in(count)
        self._last = (index, count)
        self._set(index, count)

    def _fill_in(self, count: int) -> None:
        """Count the skipped states if ``count`` differs from the last counted state's."""
        skipped, self._skipped = self._skipped, []
        if self._last is None or count == self._last[1]:
            return  # equal at both ends: the skipped states keep that count
        for index, values, pressure in skipped:
            self._set(index, self.probe.count_at(values, pressure))

    def _set(self, index: int, count: int) -> None:
        self.records[index]["antisymmetric_negative_pivots"] = count
        self.records[index]["antisymmetric_counted"] = 1


def assemble_unconstrained(problem, matrix: PETSc.Mat) -> PETSc.Mat:
    """K - p V'' of ``problem`` at its current state, no Dirichlet conditions, no border.

    One assembly serves both probes of a state (they differ only in their Dirichlet rows and
    their border); ``matrix`` has the bordered pattern (e.g. ``problem.system.A.duplicate()``).
    """
    matrix.zeroEntries()
    jacobian = problem.system.jacobian_form
    problem.system.assemble_field_block(
        matrix, fem.pack_constants(jacobian), fem.pack_coefficients(jacobian), apply_bcs=False
    )
    matrix.assemble()
    return matrix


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
