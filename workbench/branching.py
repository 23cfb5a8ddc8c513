r"""Critical modes at bifurcations, and the direction to switch branch along.

At a bifurcation of the traced path under volume control (an unstable count changes while V
has no extremum; :mod:`workbench.stability`), the mode that lost stability is the eigenvector
of the volume-constrained stiffness whose eigenvalue crossed zero. With the bordered matrix
A = [[K, -b], [-b^T, 0]] of the state (K the field block, b = dV/du) it solves

    A phi = lambda B phi,     B = diag(1 on free displacement dofs, 0 elsewhere),

whose finite eigenvalues are those of the displacement stiffness restricted to b^T u = 0 (the
solid pressure of the mixed formulation, the Dirichlet rows and the multiplier carry B = 0 and
go to infinity, so they never pose as a critical mode however small their pivots are).
SLEPc's Krylov-Schur with shift-and-invert at 0 (one MUMPS LU of A) gives the eigenvalue
nearest zero and its mode.

The branch switch itself (``workbench.arclength``) is one arc-length step whose hyperplane is
normal to the mode: <phi, x - x_c>_W = ds. Near the bifurcation the fundamental branch runs
inside that hyperplane's normal space only to first order, so Newton lands on the bifurcated
branch at amplitude ds; the path is continued from there away from x_c.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import numpy as np
from mpi4py import MPI
from petsc4py import PETSc
from slepc4py import SLEPc

from workbench.config import SettingsError, check_keys, check_range, given_or_default
from workbench.petsc_options import apply_options, unique_prefix

EIGEN_OPTIONS = {
    "eps_type": "krylovschur",
    "eps_nev": 2,
    "eps_tol": 1e-8,
    "eps_max_it": 200,
    "st_type": "sinvert",
    "st_ksp_type": "preonly",
    "st_pc_type": "lu",
    "st_pc_factor_mat_solver_type": "mumps",
    "st_mat_mumps_icntl_14": 200,
}


@dataclass
class CriticalMode:
    """The critical mode of a state.

    Attributes:
        eigenvalue: lambda of A phi = lambda B phi nearest zero (N/mm per unit B-norm).
        field: This rank's owned field part of phi (displacement and solid pressure dofs).
        converged: Eigenpairs SLEPc converged.
    """

    eigenvalue: float
    field: np.ndarray
    converged: int


def critical_mode(problem, matrix: PETSc.Mat, unstable: int = 0) -> CriticalMode | None:
    """The eigenpair of ``matrix`` (the volume-controlled bordered Jacobian) nearest zero.

    Args:
        problem: The :class:`workbench.problem.CavityProblem` (its layout and dof sets).
        matrix: Assembled A at the state (e.g. the inertia probe's matrix after its own
            count, :meth:`InertiaProbe.negative_pivots`, not after ``newton_count``).
        unstable: Number of negative eigenvalues the state is known to have (its inertia
            count): if positive, ``unstable + 2`` pairs nearest zero are computed and the most
            negative one returned (the direction a perturbation grows fastest), not the one
            nearest zero.

    Returns:
        The mode, or None if SLEPc converged no eigenpair (collective).
    """
    system = problem.system
    comm = problem.comm
    B = matrix.duplicate()
    B.zeroEntries()
    diagonal = matrix.createVecLeft()
    values = np.zeros(diagonal.getLocalSize())
    free = np.zeros(system.n_owned)
    free[problem.displacement_dofs_owned] = 1.0
    free[system.bc_owned] = 0.0
    values[: system.n_owned] = free
    diagonal.setArray(values)
    B.setDiagonal(diagonal)
    B.assemble()

    prefix = unique_prefix("branch_mode")
    apply_options(prefix, EIGEN_OPTIONS)
    eps = SLEPc.EPS().create(comm)
    eps.setOptionsPrefix(prefix)
    eps.setOperators(matrix, B)
    eps.setProblemType(SLEPc.EPS.ProblemType.GNHEP)
    eps.setTarget(0.0)
    eps.setWhichEigenpairs(SLEPc.EPS.Which.TARGET_MAGNITUDE)
    eps.setFromOptions()
    if unstable > 0:
        eps.setDimensions(nev=unstable + 2)
    eps.solve()
    converged = eps.getConverged()
    mode = None
    if converged:
        pairs = [(eps.getEigenvalue(i).real, i) for i in range(converged)]
        nearest = min(pairs, key=lambda pair: abs(pair[0]))
        value, index = min(pairs) if unstable > 0 and min(pairs)[0] < 0.0 else nearest
        vr = matrix.createVecRight()
        eps.getEigenvector(index, vr)
        field = vr.getArray(readonly=True)[: system.n_owned].copy()
        # Sign convention (the mode and its negative are both branches): the largest
        # displacement component positive, so runs on 1 and N ranks pick the same one.
        local = (float(np.max(field)), -float(np.min(field)))
        big, neg = comm.allreduce(local[0], op=MPI.MAX), comm.allreduce(local[1], op=MPI.MAX)
        if neg > big:
            field = -field
        mode = CriticalMode(float(value), field, int(converged))
        vr.destroy()
    eps.destroy()
    B.destroy()
    diagonal.destroy()
    return mode


AMPLITUDE_FACTORS = (1.0, 0.5, 0.25, 0.125, 2.0)
# |cos| between the critical mode and the path tangent above which the point is a limit point.
LIMIT_POINT_COSINE = 0.9


@dataclass
class BranchSettings:
    """Branch switching at bifurcations under volume control (``[path]`` keys).

    Attributes:
        enabled: Detect bifurcations during the trace and follow the bifurcated branch.
        bisections: Halvings of the bracketing step that locate the critical state.
        amplitude: Arc length of the switching step along the mode, in units of the step
            that crossed the bifurcation.
        max_switches: Switch at most this many times in one trace.
    """

    enabled: bool = False
    bisections: int = 4
    amplitude: float = 0.25
    max_switches: int = 3

    @classmethod
    def from_dict(cls, d: dict, stability: bool = True) -> BranchSettings:
        """From a scene's ``[branching]`` table (validated; needs ``stability.inertia``)."""
        check_keys("branching", d, ["enabled", "bisections", "amplitude", "max_switches"])
        get = partial(given_or_default, d, cls)
        settings = cls(
            enabled=bool(get("enabled")),
            bisections=int(check_range("branching.bisections", get("bisections"), 0, 20)),
            amplitude=check_range(
                "branching.amplitude", get("amplitude"), 0.0, 100.0, low_open=True
            ),
            max_switches=int(check_range("branching.max_switches", get("max_switches"), 0, 100)),
        )
        if settings.enabled and not stability:
            raise SettingsError(
                "branching.enabled = true needs stability.inertia = true (the inertia count "
                "finds the bifurcations)"
            )
        return settings


class BranchSwitcher:
    """Finds bifurcations while an arc-length follower walks, and steps onto the new branch.

    Args:
        probe: An :class:`workbench.stability.InertiaProbe` of the follower's problem: its
            negative-pivot count of the volume-controlled Jacobian tells when a mode is lost,
            and its matrix gives the mode.
        settings: What to do.
    """

    def __init__(self, probe, settings: BranchSettings):
        self.probe = probe
        self.settings = settings
        self.switches = 0

    def count(self) -> int:
        """Negative pivots of the volume-controlled Jacobian at the current state."""
        return self.probe.negative_pivots()

    def is_bifurcation(self, count_before: int, count_after: int, dv_before, dv_step) -> bool:
        """A mode is lost under volume control while V keeps its direction: a bifurcation."""
        return (
            self.settings.enabled
            and self.switches < self.settings.max_switches
            and count_after > count_before
            and dv_before * dv_step > 0.0
        )

    def switch(self, follower, x_prev, tangent, step, arc, count_before):
        """Locate the bifurcation after ``x_prev`` and take one step onto the new branch.

        Args:
            follower: The :class:`workbench.arclength.ArcLengthFollower` (its metric and
                ``solve_step``).
            x_prev: The last state before the bifurcation (stable under volume control).
            tangent: The fundamental path's unit tangent at ``x_prev``.
            step: The arc step from ``x_prev`` that crossed the bifurcation.
            arc: Arc length at ``x_prev``.
            count_before: Negative-pivot count at ``x_prev``.

        Returns:
            ``(states, event)``: the converged states to record in order (the critical state,
            then the first state on the new branch; only the first if the switch failed) with
            their arc-length increments and counts, and a dict describing what was done.
        """
        pb, comm = follower.problem, follower.comm
        lo, hi = 0.0, step
        x_hi = pb.get_state()
        count_hi = self.count()
        trials = []
        for _ in range(self.settings.bisections):
            mid = 0.5 * (lo + hi)
            ok, _ = follower.solve_step(x_prev, tangent, mid, arc)
            if not ok:
                trials.append((mid, None))
                break
            n_mid = self.count()
            trials.append((mid, n_mid))
            if n_mid > count_before:
                hi, x_hi, count_hi = mid, pb.get_state(), n_mid
            else:
                lo = mid
        pb.set_state(x_hi)
        self.count()  # the probe's matrix at the critical state
        v_c, p_c = pb.cavity_volume(), pb.cavity_pressure()
        mode = critical_mode(pb, self.probe.matrix)
        event = {
            "type": "bifurcation",
            "bracket_arc": [arc + lo, arc + hi],
            "volume": v_c,
            "pressure": p_c,
            "modes_lost": count_hi - count_before,
            "bisection": trials,
        }
        states = [(x_hi, hi, count_hi)]
        if mode is None:
            event["switched"] = False
            event["reason"] = "no eigenpair converged"
            return states, event
        event["eigenvalue"] = mode.eigenvalue
        # The mode, W-orthogonal to the fundamental tangent and of unit W-norm: the switching
        # hyperplane <phi, x - x_c>_W = ds then contains the fundamental direction.
        w = follower.weights
        phi = mode.field
        t_u = tangent[0]

        def dot(a, b):
            return comm.allreduce(float(np.dot(w * a, b)), op=MPI.SUM)

        along = dot(phi, t_u) / np.sqrt(dot(phi, phi) * dot(t_u, t_u))
        event["mode_along_path"] = along
        if abs(along) > LIMIT_POINT_COSINE:
            # The lost mode is the path's own direction: a limit point inside the step (e.g. a
            # volume fold that the step crossed and came back), not a bifurcation.
            event.update(type="limit point", switched=False, reason="the mode runs along the path")
            return states, event
        phi = phi - dot(phi, t_u) / dot(t_u, t_u) * t_u
        phi = phi / np.sqrt(dot(phi, phi))
        # Amplitudes tried in turn (x amplitude x crossing step): a near-singular Jacobian at
        # the bifurcation makes Newton's basin small, so shorter steps first, then longer.
        # A converged switching step must have moved more along the mode than along the
        # fundamental tangent; otherwise the hyperplane cut the (curved) fundamental branch
        # behind x_c and Newton landed there.
        t_unit = t_u / np.sqrt(dot(t_u, t_u))
        n = follower.n
        ok, attempts, landed_back = False, 0, 0
        for factor in AMPLITUDE_FACTORS:
            amplitude = self.settings.amplitude * step * factor
            attempts += 1
            ok, _ = follower.solve_step(x_hi, (phi, 0.0), amplitude, arc + hi)
            if ok:
                d = pb.get_state()[:n] - x_hi[:n]
                if abs(dot(d, t_unit)) > abs(dot(d, phi)):
                    ok, landed_back = False, landed_back + 1
                    pb.set_state(x_hi)
                    continue
                break
        if not ok:
            pb.set_state(x_hi)
            event["switched"] = False
            event["reason"] = (
                f"no switching step reached the new branch ({attempts} amplitudes tried, "
                f"{landed_back} landed back on the fundamental branch)"
            )
            return states, event
        self.switches += 1
        x_b = pb.get_state()
        states.append((x_b, amplitude, self.count()))
        event.update(
            switched=True,
            amplitude=amplitude,
            branch_volume=pb.cavity_volume(),
            branch_pressure=pb.cavity_pressure(),
            attempts=attempts,
        )
        return states, event
