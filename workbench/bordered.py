"""The bordered (u, p) system: one AIJ matrix and one SNES for a field plus a global multiplier.

Layout: the DOLFINx space's dofs keep their global numbers 0..N-1 (contiguous by rank); the
cavity pressure p is the extra unknown N, owned by the last rank. The matrix

    [[K - p V'',  -V'  ],
     [ g_V k V'^T, g_p ]]

is assembled directly into a preallocated MPIAIJ matrix (K's pattern, one dense column, one dense
row, a stored (p, p) entry): K by :mod:`workbench.assembly` (its insertion positions found
once, the matrix's values set through its COO layout), or by DOLFINx's assembler through a
local-to-global map with unrolled indices for forms that one does not handle; the border with
global indices. The pattern never changes, so MUMPS reuses its symbolic factorisation across
Newton iterations and load steps. (MatNest -> AIJ conversion crashes in this PETSc build,
which is why the matrix is assembled directly.)

A symmetric Jacobian (the physics says which: volume control gives [[K, -V'], [-V'^T, 0]], its
volume row scaled by -1/k) is factorised by MUMPS LDL^T instead of LU (half the flops), with the
root front factorised without ScaLAPACK (ICNTL(13) = 1), so that its count of negative pivots is
the exact inertia of the matrix also in parallel: the factorisation a solve ends with is then
also a stability probe of the state next to it (:meth:`BorderedSystem.factorisation`).

Jacobian reuse (:meth:`BorderedSystem.enable_jacobian_reuse`, off by default): one Newton
iteration costs a Jacobian assembly plus a numerical factorisation (LU or LDL^T), an iteration
with the last factorisation (a chord iteration) only a residual and two triangular solves, about
15x less on the actuator. The
Jacobian is rebuilt when the residual contracts by less than a factor ``ratio`` per iteration,
so the iteration is Newton where it needs to be and a chord method where the old factorisation
still contracts; the converged state satisfies the same residual tolerance either way. The
chord iterations can be accelerated by Anderson mixing (``anderson_depth``; measured in the
README, "Speed: the actuator scene").
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from dolfinx import cpp as _cpp
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from workbench.assembly import PositionedAssembler
from workbench.log import info
from workbench.petsc_options import apply_options, unique_prefix

DEFAULT_SNES_OPTIONS = {
    "snes_type": "newtonls",
    "snes_linesearch_type": "bt",
    "snes_rtol": 1e-10,
    "snes_stol": 0.0,
    "snes_max_it": 15,
    "snes_error_if_not_converged": False,
    "ksp_type": "preonly",
    "pc_type": "lu",
    "pc_factor_mat_solver_type": "mumps",
    "mat_mumps_icntl_14": 200,
    "mat_mumps_icntl_24": 1,
}


# MUMPS errors of a too small workspace (the user's guide: increase ICNTL(14) and refactorise).
MUMPS_WORKSPACE_ERRORS = (-8, -9)
# Retries of one solve after a failed factorisation (each with a fresh analysis; a workspace
# error also raises ICNTL(14) 4x: 200 -> 800 -> 3200 %).
MAX_FACTOR_RETRIES = 2


@dataclass
class SolverTimings:
    """Accumulated wall time (s) of the parts of the Newton solves."""

    residual: float = 0.0
    jacobian: float = 0.0
    linear_solve: float = 0.0
    iterations: int = 0
    solves: int = 0
    jacobians: int = 0

    def as_dict(self) -> dict:
        return dict(self.__dict__)


@dataclass
class SolveResult:
    """Outcome of one nonlinear solve."""

    converged: bool
    reason: str
    iterations: int
    residual_norm: float
    extra: dict = field(default_factory=dict)


class BorderedSystem:
    """Field dofs of ``space`` plus one global scalar, solved with PETSc SNES.

    Args:
        comm: Communicator of the mesh.
        space: The (possibly mixed) function space of the field unknown.
        jacobian_form: Compiled bilinear form of the field block (K - p V'').
        bcs: Homogeneous Dirichlet conditions on the field.
        name: Used in the options prefix.
        snes_options: Scene-level PETSc options (override the defaults).
    """

    def __init__(
        self,
        comm: MPI.Comm,
        space: fem.FunctionSpace,
        jacobian_form: fem.Form,
        bcs: list[fem.DirichletBC],
        name: str = "cavity",
        snes_options: dict | None = None,
    ):
        self.comm = comm
        self.space = space
        self.jacobian_form = jacobian_form
        self.bcs = bcs
        imap = space.dofmap.index_map
        bs = space.dofmap.index_map_bs
        self.n_owned = imap.size_local * bs
        self.n_global = imap.size_global * bs
        self.owner = comm.size - 1
        self.owns_multiplier = comm.rank == self.owner
        self.row_start = imap.local_range[0] * bs
        n_local = self.n_owned + (1 if self.owns_multiplier else 0)
        N = self.n_global

        # Local (owned + ghost, unrolled) -> global map, as DOLFINx assembles with it.
        local_blocks = imap.local_to_global(
            np.arange(imap.size_local + imap.num_ghosts, dtype=np.int32)
        )
        l2g = (bs * local_blocks[:, None] + np.arange(bs)[None, :]).ravel().astype(PETSc.IntType)
        self._lgmap = PETSc.LGMap().create(l2g, bsize=1, comm=comm)

        # Owned Dirichlet rows (local indices, unrolled), for zeroing and the unit diagonal.
        bc_local = np.unique(
            np.concatenate([bc.dof_indices()[0] for bc in bcs]) if bcs else np.zeros(0, np.int32)
        )
        self.bc_owned = bc_local[bc_local < self.n_owned].astype(np.int32)

        A = PETSc.Mat().createAIJ(((n_local, N + 1), (n_local, N + 1)), comm=comm)
        # K's assembly with its insertion positions found once (DOLFINx's where it cannot).
        self._assembler = (
            PositionedAssembler(jacobian_form, space, bcs)
            if PositionedAssembler.handles(jacobian_form, space)
            else None
        )
        if self._assembler is not None:
            # Sparsity as a COO layout: the assembler's local CSR (ghost rows are summed into
            # their owners by PETSc), then the border column N of the owned rows and the
            # dense border row N; K's values are then set in one call (MatSetValuesCOO).
            indptr, columns = self._assembler.local_csr
            rows = np.repeat(np.arange(len(indptr) - 1), np.diff(indptr))
            border_rows = [np.arange(self.row_start, self.row_start + self.n_owned)]
            border_columns = [np.full(self.n_owned, N)]
            if self.owns_multiplier:
                border_rows.append(np.full(N + 1, N))
                border_columns.append(np.arange(N + 1))
            coo_rows = np.concatenate([l2g[rows], *border_rows]).astype(PETSc.IntType)
            coo_columns = np.concatenate([l2g[columns], *border_columns]).astype(PETSc.IntType)
            A.setPreallocationCOO(coo_rows, coo_columns)
            self._coo_values = np.zeros(len(coo_rows))
            self._field_values = self._coo_values[: len(columns)]  # K's part (a view)
            # Its pattern stored (zeros): a duplicate, or any MatSetValues, then finds it
            # (an unset COO matrix's duplicate does not).
            A.setValuesCOO(self._coo_values, addv=PETSc.InsertMode.INSERT_VALUES)
            A.assemble()
        else:
            A.setPreallocationCSR(self._bordered_pattern(jacobian_form, n_local, N))
        A.setLGMap(self._lgmap, self._lgmap)
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        A.setOption(PETSc.Mat.Option.KEEP_NONZERO_PATTERN, True)
        self.A = A
        self.x = A.createVecRight()
        self.F = A.createVecLeft()
        self._gather_counts = comm.allgather(self.n_owned)

        self.prefix = unique_prefix(name)
        self.options = apply_options(self.prefix, DEFAULT_SNES_OPTIONS, snes_options)
        snes = PETSc.SNES().create(comm)
        snes.setOptionsPrefix(self.prefix)
        snes.setFunction(self._residual_callback, self.F)
        snes.setJacobian(self._jacobian_callback, self.A, self.A)
        snes.setFromOptions()
        snes.getKSP().setFromOptions()
        self.snes = snes
        # LDL^T for symmetric Jacobians where the options ask for MUMPS' LU (the default);
        # another solver chosen in the options is used as it is.
        self._ldlt_allowed = (
            self.options.get("pc_type") == "lu"
            and self.options.get("pc_factor_mat_solver_type") == "mumps"
        )
        # The LDL^T without a ScaLAPACK root (ICNTL(13) = 1): its inertia exact in parallel;
        # the LU keeps MUMPS' default (unless the options set it).
        self._root_option = (
            None if "mat_mumps_icntl_13" in self.options else (f"{self.prefix}mat_mumps_icntl_13")
        )
        self.timings = SolverTimings()
        self.reuse_ratio = 0.0  # 0: a fresh Jacobian every iteration (plain Newton)
        self._symmetric = False  # the current solve's Jacobian is factorised by LDL^T
        self.max_jacobians = 0
        self.anderson_depth = 0  # Anderson mixing of the chord iterations (0: off)
        self._mixing_history: list[tuple[np.ndarray, np.ndarray]] = []  # (x_i, f_i) since J_0
        self._norms: list[float] = []  # residual norms of the current solve
        self._fresh: list[bool] = []  # per iteration: was the Jacobian rebuilt
        self._steps: list[float] = []  # per iteration: norm of the update taken

        # Set by the owner of the physics (see workbench.problem.CavityProblem.attach).
        self.evaluate_residual: Callable[[PETSc.Vec], None] | None = None
        self.evaluate_jacobian: Callable[[PETSc.Mat], None] | None = None
        self.update_state: Callable[[PETSc.Vec], None] | None = None
        # Whether the Jacobian of the current setting is symmetric, and which matrix it is
        # (a name, e.g. "volume", if it is one a stability probe factorises too, else None).
        self.jacobian_is_symmetric: Callable[[], bool] = lambda: False
        self.jacobian_kind: Callable[[], str | None] = lambda: None
        # (kind, iterate, serial, matrix state) of the LDL^T the KSP holds: the matrix kind,
        # this rank's array of the iterate it was assembled at, the count of fresh Jacobians
        # then, and A's object state after that assembly.
        self._factor: tuple[str, np.ndarray, int, int] | None = None

    def _bordered_pattern(self, jacobian_form, n_local: int, N: int):
        """(indptr, columns) of the bordered matrix's owned rows, for DOLFINx's assembler.

        K's pattern (from DOLFINx) with column N appended to each row, and the dense border
        row N on its owner.
        """
        # (create_matrix only preallocates; one assembly stores the pattern's entries, zeros too.)
        K0 = fem_petsc.assemble_matrix(jacobian_form)
        K0.assemble()
        indptr, cols, _ = K0.getValuesCSR()
        K0.destroy()
        row_nnz = np.diff(indptr)
        new_indptr = np.zeros(n_local + 1, dtype=PETSc.IntType)
        new_indptr[1 : self.n_owned + 1] = np.cumsum(row_nnz + 1)
        new_cols = np.empty(
            new_indptr[self.n_owned] + (N + 1 if self.owns_multiplier else 0), PETSc.IntType
        )
        # Each K row keeps its columns (sorted) and gets column N appended (N is the largest).
        pos = new_indptr[:-1][: self.n_owned]
        ranks_in_row = np.arange(len(cols)) - np.repeat(indptr[:-1], row_nnz)
        new_cols[np.repeat(pos, row_nnz) + ranks_in_row] = cols
        new_cols[pos + row_nnz] = N
        if self.owns_multiplier:
            new_indptr[-1] = new_indptr[self.n_owned] + N + 1
            new_cols[new_indptr[self.n_owned] :] = np.arange(N + 1)
        return new_indptr, new_cols

    def enable_jacobian_reuse(
        self, ratio: float, max_jacobians: int, anderson_depth: int = 0
    ) -> None:
        """Keep the last factorisation while it contracts the residual (see module docstring).

        Args:
            ratio: Rebuild the Jacobian when ||F_k|| > ratio ||F_k-1||. A chord iteration
                contracts linearly but costs about 1/15 of a Newton iteration here, so it pays
                while it at least halves the residual (0.5).
            max_jacobians: Fail fast: declare divergence (DIVERGED_MAX_IT) when a solve needs
                more fresh Jacobians than this, unless its last iteration still contracted by
                ``ratio``, and at twice this in any case (``snes_max_it`` still bounds all
                iterations).
            anderson_depth: Anderson mixing of the chord iterations over this many previous
                iterates (0: plain chord iterations; see :meth:`_mix_chord_update`).
        """
        self.reuse_ratio = float(ratio)
        self.max_jacobians = int(max_jacobians)
        self.snes.setConvergenceTest(self._convergence_test)
        self.anderson_depth = int(anderson_depth)
        self.snes.setLineSearchPreCheck(self._mix_chord_update if self.anderson_depth else None)

    def _mix_chord_update(self, x: PETSc.Vec, y: PETSc.Vec) -> None:
        r"""Anderson mixing of a chord iteration: its update ``y`` (x -> x - y) replaced in place.

        The chord iterations with the factorisation of J_0 = J(x_0) are the fixed-point
        iteration x_{k+1} = g(x_k), g(x) = x - J_0^{-1} F(x), whose residual f_k = g(x_k) - x_k
        = -y_k is the update SNES's linear solve returned. Anderson's mixing (type II, as Walker
        and Ni, SIAM J. Numer. Anal. 49, 2011) over the last m iterates since J_0:

            gamma = argmin || f_k - dF gamma ||_2,   dF = [f_{i+1} - f_i],  dX = [x_{i+1} - x_i]
            x_{k+1} = x_k + f_k - (dX + dF) gamma,   i.e.  y <- y + (dX + dF) gamma

        (m <= :attr:`anderson_depth`; for a linear F this is GMRES on J_0^{-1} F, so the chord
        iterations converge like a Krylov method preconditioned by the old factorisation, at the
        price of m dot products per iteration). A fresh Jacobian starts a new history (g
        changes) and its own iteration is plain Newton. The converged state satisfies the same
        tolerances: only the iterates between differ. Collective (one allreduce of the m x m
        least-squares system). A snap's pseudo-time flow runs without it
        (:func:`workbench.relaxation.relax`).
        """
        if not self.anderson_depth:  # (switched off for a while, e.g. in a snap's flow)
            return
        fresh = bool(self._fresh) and self._fresh[-1]
        if fresh or not self._fresh:
            self._mixing_history = []
        history = self._mixing_history
        history.append((x.getArray(readonly=True).copy(), -y.getArray(readonly=True)))
        if len(history) > self.anderson_depth + 1:
            history.pop(0)
        if len(history) < 2:
            return
        x_k = np.array([h[0] for h in history])
        f_k = np.array([h[1] for h in history])
        dX, dF = np.diff(x_k, axis=0), np.diff(f_k, axis=0)
        gram = self.comm.allreduce(dF @ dF.T, op=MPI.SUM)
        rhs = self.comm.allreduce(dF @ f_k[-1], op=MPI.SUM)
        gamma = np.linalg.lstsq(gram, rhs, rcond=1e-10)[0]
        if np.all(np.isfinite(gamma)):  # (the same on every rank: from the reduced system)
            y.setArray(-f_k[-1] + gamma @ (dX + dF))

    # -- helpers used by the physics --------------------------------------------------------

    def gather_to_owner(self, owned_values: np.ndarray) -> np.ndarray | None:
        """All owned field values in global order on the multiplier's rank (None elsewhere)."""
        recv = None
        if self.owns_multiplier:
            recv = np.empty(self.n_global, dtype=owned_values.dtype)
        self.comm.Gatherv(
            np.ascontiguousarray(owned_values), [recv, self._gather_counts], root=self.owner
        )
        return recv

    def multiplier(self, vec: PETSc.Vec) -> float:
        """The global scalar stored in a bordered vector (collective)."""
        value = vec.getArray(readonly=True)[self.n_owned] if self.owns_multiplier else None
        return float(self.comm.bcast(value, root=self.owner))

    def multiplier_from_array(self, values: np.ndarray) -> float:
        """The global scalar of a bordered vector given as this rank's array (collective)."""
        value = values[self.n_owned] if self.owns_multiplier else None
        return float(self.comm.bcast(value, root=self.owner))

    def set_multiplier_in_array(self, values: np.ndarray, value: float) -> None:
        """Write the global scalar into this rank's array of a bordered vector (if it owns it)."""
        if self.owns_multiplier:
            values[self.n_owned] = value

    def add_border(self, A: PETSc.Mat, column: np.ndarray, row: np.ndarray | None, corner: float):
        """Add the border: A[i, N] += column[i] (owned rows), A[N, :N] += row, A[N, N] += corner."""
        N = self.n_global
        rows = np.arange(self.row_start, self.row_start + self.n_owned, dtype=PETSc.IntType)
        A.setValues(rows, [N], column.reshape(-1, 1), addv=PETSc.InsertMode.ADD_VALUES)
        if self.owns_multiplier:
            A.setValues(
                [N],
                np.arange(N, dtype=PETSc.IntType),
                row.reshape(1, -1),
                addv=PETSc.InsertMode.ADD_VALUES,
            )
            A.setValue(N, N, corner, addv=PETSc.InsertMode.ADD_VALUES)

    def assemble_field_block(
        self, A: PETSc.Mat, constants, coefficients, apply_bcs: bool = True
    ) -> None:
        """Assemble K into A through the unrolled local-to-global map; unit diagonal on BCs.

        With ``apply_bcs = False`` the Dirichlet rows and columns are kept (the block is then
        shared by problems that differ only in their conditions, see :meth:`apply_bcs`).
        """
        if self._assembler is not None:
            # All of A's values at once (A: this system's matrix or a duplicate, which keeps
            # its COO layout): K's, and zeros for the border that add_border fills in.
            self._assembler.tabulate(constants, coefficients, apply_bcs, out=self._field_values)
            A.setValuesCOO(self._coo_values, addv=PETSc.InsertMode.INSERT_VALUES)
            return
        _cpp.fem.petsc.assemble_matrix(
            A,
            self.jacobian_form._cpp_object,
            constants,
            coefficients,
            [bc._cpp_object for bc in self.bcs] if apply_bcs else [],
            True,
        )
        if apply_bcs:
            # Dirichlet rows and columns were zeroed by the assembler: put 1 on their diagonal.
            for i in self.bc_owned + self.row_start:
                A.setValue(int(i), int(i), 1.0, addv=PETSc.InsertMode.ADD_VALUES)

    def apply_bcs(self, A: PETSc.Mat) -> None:
        """Zero this system's Dirichlet rows and columns of an assembled A, 1 on the diagonal."""
        A.zeroRowsColumns((self.bc_owned + self.row_start).astype(PETSc.IntType), diag=1.0)

    # -- SNES callbacks ---------------------------------------------------------------------

    def _residual_callback(self, snes, x, F):
        t0 = time.perf_counter()
        self.update_state(x)
        self.evaluate_residual(F)
        self.timings.residual += time.perf_counter() - t0

    def _keep_jacobian(self) -> bool:
        """Whether the next iteration is a chord iteration (Jacobian reuse only)."""
        # Every solve starts with a fresh Jacobian: the previous state's factorisation, tried
        # as the first chord iteration, reduced the actuator's residual by 1-10 % only.
        norms = self._norms
        return (
            self.reuse_ratio > 0.0 and len(norms) >= 2 and norms[-1] <= self.reuse_ratio * norms[-2]
        )

    def _jacobian_callback(self, snes, x, J, P):
        if self._keep_jacobian():
            # An unchanged matrix state: PCSetUp keeps the factorisation.
            self._fresh.append(False)
            return
        t0 = time.perf_counter()
        self.update_state(x)
        P.zeroEntries()
        self.evaluate_jacobian(P)
        P.assemble()
        P.setOption(PETSc.Mat.Option.SYMMETRIC, self._symmetric)
        self._fresh.append(True)
        self.timings.jacobians += 1
        kind = self.jacobian_kind() if self._symmetric else None
        self._factor = None
        if kind is not None:  # (the matrix's state: any later change of A voids the record)
            x_j = x.getArray(readonly=True).copy()
            self._factor = (kind, x_j, self.timings.jacobians, P.stateGet())
        self.timings.jacobian += time.perf_counter() - t0

    def _convergence_test(self, snes, its, norms):
        """SNES's default test (atol, rtol, divtol, NaN) plus the fail-fast budget of Jacobians.

        As in SNES's own test, a residual above ``snes_divtol`` (10^4) times the first one is
        divergence (DIVERGED_DTOL), which this test had left out (measured on the reference
        cycle: a solve retried as plain Newton went from 1.3 to 2.5e4 in two iterations and on
        to 1e11 over eight more fresh Jacobians before the Jacobian budget stopped it).
        """
        fnorm = norms[2]
        self._norms.append(fnorm)
        if its > 0:  # the norm of the update the iteration took (after its line search)
            self._steps.append(float(norms[1]))
        rtol, atol, _, _ = snes.getTolerances()
        reason = PETSc.SNES.ConvergedReason
        if not np.isfinite(fnorm):
            return reason.DIVERGED_FNORM_NAN
        if fnorm < atol:
            return reason.CONVERGED_FNORM_ABS
        if its > 0 and fnorm <= rtol * self._norms[0]:
            return reason.CONVERGED_FNORM_RELATIVE
        divtol = snes.getDivergenceTolerance()
        if its > 0 and divtol > 0 and fnorm > divtol * self._norms[0]:
            return reason.DIVERGED_DTOL
        fresh = sum(self._fresh)
        if self.max_jacobians and fresh >= 2 * self.max_jacobians:
            # Twice the budget: Newton creeps (each fresh Jacobian contracts, none converges).
            return reason.DIVERGED_MAX_IT
        if self.max_jacobians and fresh >= self.max_jacobians and self._fresh[-1]:
            # The last allowed Newton iteration did not converge: give up (the caller cuts
            # the step) unless the chord iterations that follow still contract.
            if len(self._norms) < 2 or self._norms[-1] > self.reuse_ratio * self._norms[-2]:
                return reason.DIVERGED_MAX_IT
        return reason.ITERATING

    def _choose_factorisation(self) -> None:
        """LDL^T (PETSc's "cholesky" with MUMPS) for a symmetric Jacobian, else LU."""
        self._symmetric = self._ldlt_allowed and self.jacobian_is_symmetric()
        want = PETSc.PC.Type.CHOLESKY if self._symmetric else PETSc.PC.Type.LU
        pc = self.snes.getKSP().getPC()
        if self._ldlt_allowed and pc.getType() != want:
            if self._root_option is not None:  # read when the new factor is created
                PETSc.Options()[self._root_option] = 1 if self._symmetric else 0
            pc.setType(want)
            pc.setFactorSolverType("mumps")
            self._factor = None

    def _holds_factor(self) -> bool:
        """Whether the recorded LDL^T is still of A as it is (A unchanged since)."""
        return self._factor is not None and self._factor[3] == self.A.stateGet()

    def factorisation(self, kind: str) -> tuple[np.ndarray, int, int] | None:
        """The LDL^T of a ``kind`` Jacobian the solver holds, as a stability probe (collective).

        Returns (the iterate it was assembled at, this rank's array; its count of negative
        pivots, MUMPS INFOG(12); its serial, for :meth:`solve_with_factorisation`), or None if
        the last fresh Jacobian was not of that kind or its factorisation failed or had null
        pivots (INFOG(28), ICNTL(24)).
        """
        if not self._holds_factor() or self._factor[0] != kind:
            return None
        pc = self.snes.getKSP().getPC()
        ok = int(pc.getFailedReason()) == int(PETSc.PC.FailedReason.NOERROR)
        count = -1
        if ok:
            factor = pc.getFactorMatrix()
            ok = factor.getMumpsInfog(1) >= 0 and factor.getMumpsInfog(28) == 0
            count = int(factor.getMumpsInfog(12))
        if not self.comm.allreduce(int(ok), op=MPI.MIN):
            return None
        return self._factor[1], count, self._factor[2]

    def solve_with_factorisation(self, serial: int, rhs: PETSc.Vec, w: PETSc.Vec) -> bool:
        """Solve A w = rhs with the held factorisation if it is still the one of ``serial``."""
        if not self._holds_factor() or self._factor[2] != serial:
            return False
        ksp = self.snes.getKSP()
        ksp.solve(rhs, w)
        return ksp.getConvergedReason() > 0

    def factor_failure(self) -> tuple[str, int] | None:
        """Why the last factorisation failed, None if it did not.

        Returns PETSc's reason with MUMPS' INFOG(1), INFOG(2) as text, and INFOG(1) (0 if not
        MUMPS). Collective: the reason is the largest over the ranks.
        """
        pc = self.snes.getKSP().getPC()
        code = self.comm.allreduce(int(pc.getFailedReason()), op=MPI.MAX)
        if code == int(PETSc.PC.FailedReason.NOERROR):
            return None
        names = {
            getattr(PETSc.PC.FailedReason, k): k
            for k in dir(PETSc.PC.FailedReason)
            if not k.startswith("_")
        }
        text, infog1 = names.get(code, str(code)), 0
        try:
            factor = pc.getFactorMatrix()
            infog1 = int(factor.getMumpsInfog(1))
            text += f" (MUMPS INFOG(1) = {infog1}, INFOG(2) = {factor.getMumpsInfog(2)})"
        except PETSc.Error:
            pass
        return text, infog1

    def _recover_factorisation(self, infog1: int) -> str:
        """Prepare a fresh factorisation after a failed one; returns what was done.

        MUMPS' workspace errors (INFOG(1) = -8, -9: the workspace its analysis reserved is too
        small, as with many delayed pivots near a singular point) raise the workspace
        margin ICNTL(14) 4x for the rest of the run; any failure gets a new analysis
        (``KSPReset``: the next set-up factorises from scratch, reading the options again).
        """
        done = "new analysis"
        if infog1 in MUMPS_WORKSPACE_ERRORS:
            options = PETSc.Options()
            key = f"{self.snes.getOptionsPrefix()}mat_mumps_icntl_14"
            margin = 4 * int(options.getInt(key, DEFAULT_SNES_OPTIONS["mat_mumps_icntl_14"]))
            options[key] = margin
            done = f"MUMPS workspace margin ICNTL(14) raised to {margin} %, " + done
        self.snes.getKSP().reset()
        self._factor = None
        return done

    def solve(self) -> SolveResult:
        """Run SNES from the current contents of :attr:`x` (the initial guess).

        With Jacobian reuse, a solve that fails in a chord iteration is repeated once from the
        same guess as plain Newton. A solve whose factorisation failed (e.g. MUMPS out of the
        workspace its analysis reserved: a numeric factorisation reuses the first one's
        analysis) is repeated from the same guess after :meth:`_recover_factorisation`, at
        most ``MAX_FACTOR_RETRIES`` times; the failure is logged and kept in
        ``extra["factor_failure"]``.
        ``extra`` also holds the number of fresh Jacobians of the last attempt and its residual
        norms.
        """
        t0 = time.perf_counter()
        r0, j0 = self.timings.residual, self.timings.jacobian
        self._choose_factorisation()
        ratio = self.reuse_ratio
        guess = self.x.copy()
        its = 0
        newton_retried = False
        factor_failure, factor_retries = None, 0
        try:
            while True:
                self._norms, self._fresh, self._steps = [], [], []
                self.snes.solve(None, self.x)
                reason = self.snes.getConvergedReason()
                its += self.snes.getIterationNumber()
                fnorm = self.snes.getFunctionNorm()
                converged = reason > 0 and np.isfinite(fnorm)
                if converged:
                    break
                failure = None
                if reason == PETSc.SNES.ConvergedReason.DIVERGED_LINEAR_SOLVE:
                    failure = self.factor_failure()
                if failure is not None and factor_retries < MAX_FACTOR_RETRIES:
                    factor_retries += 1
                    factor_failure = failure[0]
                    done = self._recover_factorisation(failure[1])
                    info(self.comm, f"    factorisation failed: {failure[0]}; {done}, retry")
                elif self._fresh and not self._fresh[-1] and not newton_retried:
                    newton_retried = True  # failed in a chord iteration: retry as plain Newton
                    self.reuse_ratio = 0.0
                else:
                    break  # a failure with a fresh Jacobian is Newton's own: no retry
                guess.copy(self.x)
        finally:
            self.reuse_ratio = ratio
            guess.destroy()
        elapsed = time.perf_counter() - t0
        self.timings.linear_solve += (
            elapsed - (self.timings.residual - r0) - (self.timings.jacobian - j0)
        )
        self.timings.iterations += its
        self.timings.solves += 1
        name = _REASONS.get(reason, str(reason))
        self.update_state(self.x)
        extra = {
            "jacobians": sum(self._fresh),
            "history": list(self._norms),
            "updates": list(self._steps),
            "factor_failure": factor_failure,
        }
        return SolveResult(converged, name, its, float(fnorm), extra)

    def destroy(self) -> None:
        """Free the PETSc objects."""
        for obj in (self.snes, self.A, self.x, self.F):
            obj.destroy()


_REASONS = {
    getattr(PETSc.SNES.ConvergedReason, k): k
    for k in dir(PETSc.SNES.ConvergedReason)
    if not k.startswith("_")
}
