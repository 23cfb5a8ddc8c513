r"""Implicit dynamics of the cavity problem: inertia, Rayleigh damping, a flux history.

The paper's Abaqus/Standard run is dynamic implicit with Rayleigh damping C = alpha M + beta K and
a prescribed fluid flux Q(t). Here the flux is volume control with the target
V(t) = V0 + \int_0^t Q dt (the pressure stays the Lagrange multiplier of the volume constraint,
:mod:`workbench.bordered`), and the momentum balance of :mod:`workbench.problem` gains inertia and
damping through the ``extra_residual`` hook of :class:`~workbench.problem.CavityProblem`:

    M a + C v + dPi_s/du - p dV/du = 0,      V(u) = V(t).

Integrator: Bossak-Newmark (WBZ-alpha, the generalised-alpha family with alpha_f = 0), with the
equation at t_{n+1} and the inertia at t_{n+1-alpha_m}:

    M [(1 - alpha_m) a_{n+1} + alpha_m a_n] + C v_{n+1} + f(u_{n+1}) - p_{n+1} V'(u_{n+1}) = 0,
    u_{n+1} = u_n + dt v_n + dt^2 [(1/2 - b) a_n + b a_{n+1}],
    v_{n+1} = v_n + dt [(1 - g) a_n + g a_{n+1}],
    alpha_m = (rho_inf - 1)/(rho_inf + 1),  g = 1/2 - alpha_m,  b = (1 - alpha_m)^2 / 4.

Why this member of the family: every force is evaluated at t_{n+1}, exactly where the bordered
system already evaluates the body, the cavity volume and its constraint, so the constraint
V(u_{n+1}) = V(t_{n+1}) holds at every step (HHT or Chung-Hulbert would evaluate forces and the
multiplier at an intermediate state, u_{n+1-alpha_f}, and need a second copy of the body's forms).
It is second-order accurate and unconditionally stable for every rho_inf in [0, 1]; rho_inf = 1 is
Newmark's average acceleration (no algorithmic dissipation: the undamped discrete energy is
conserved up to O(dt^2) for a nonlinear body, exactly for a linear one); rho_inf < 1 damps the
highest frequencies, which the volume constraint (an index-3 DAE) excites as period-2 pressure
oscillations at flux kinks and snaps: where the prescribed V(t) has a kink, the error of the
constrained velocity and acceleration is propagated by a matrix with the double eigenvalue
-rho_inf (from the Newmark relations alone), so it decays like n rho_inf^n. Default 0.5: with
0.9 (about Abaqus' HHT alpha = -0.05) the ramp's reversal on the dome rang and diverged
(p: -31, +113, -93, +154, ... mbar after T_in, NaN 7 steps later); with 1.0 the sphere's cycle
stalled the same way; 0.5 passed both (algorithmic dissipation 0.4 % of the work on the
sphere). Rayleigh damping (beta omega / 2 = 0.5 at omega = 1e4 rad/s) dominates the numerical
damping at the frequencies where the two overlap.

Damping: mass-proportional alpha M v is \int rho alpha v . w dX. Stiffness-proportional beta K v
can be the tangent of the elastic residual applied to the velocity (``stiffness_damping =
"tangent"``),

    beta K(u) v = beta d/ds [dPi_s/du(u + s v) . w]_{s=0} = ufl.derivative(dPi_s/du . w, u, v),

i.e. a viscous stress beta dS/dt; but past a limit point K(u) is indefinite and this damping
can feed energy in (first version, small dome pushed through its snap: D = -1.0 mJ against
W = 0.46 mJ, then divergence; that run also used v_{n+1} instead of the mean rate below).
The default (``"initial"``) is Abaqus' generalisation: a viscous stress beta C_0 : dE/dt with the
strain-free elasticity C_0 and the Green-Lagrange strain rate, work-conjugate to
dE = sym(F^T grad w); it equals beta K_0 v for small strains and is dissipative at any state.
Both damping terms use the step's mean velocity
r = (u_{n+1} - u_n)/dt; in the mixed (u, p_s) formulation the rate direction is
(r, (p_s - p_s,n)/dt) (p_s has no inertia: a Newmark rate of an algebraic variable would
oscillate) and only the momentum rows are damped (the test function's p_s part is set to zero),
so the incompressibility equation stays exact. For average acceleration r = (v_n + v_{n+1})/2
(the midpoint rule for the damping) and each step dissipates dt r . C r >= 0.

The shell (:mod:`workbench.shell`, ``ResidualContext.thickness`` set): the section's mass
rho t (u'' . w + t^2/12 theta'' . theta_w), and beta times viscous stresses on the step's mean
rates of the mid-surface's membrane, bending and shear strains (see ``InertiaTerms``).

Adaptive step dt in [dt_min, dt_max]: a failed Newton solve halves the step; a step that needed
few iterations grows it, many iterations shrink it; optionally the Zienkiewicz-Xie local error
e = (b - 1/6) dt^2 (a_{n+1} - a_n) (max norm, mm) is kept below a tolerance (steps above it are
rejected). Steps land on the flux history's kinks (t = T_in).

Energy bookkeeping per step (whole device, mJ): pressure work
W += (p_n + p_{n+1})/2 (V_{n+1} - V_n); strain energy U = Pi_s(u); kinetic energy
K = 1/2 v . M v; damping dissipation D += (u_{n+1} - u_n) . (f_d,n + f_d,n+1)/2 with
f_d = C v the damping force. The balance
W = (U - U_0) + (K - K_0) + D + A defines A, the algorithmic dissipation (>= 0 for rho_inf < 1,
O(dt^2) for rho_inf = 1), a testable invariant.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import ufl
from dolfinx import fem
from dolfinx.fem import petsc as fem_petsc
from mpi4py import MPI
from petsc4py import PETSc

from workbench import MBAR
from workbench.config import SettingsError, check_bool, check_choice, check_keys, check_range
from workbench.log import info, progress

DYNAMICS_KEYS = (
    "enabled",
    "density",
    "rayleigh_alpha",
    "rayleigh_beta",
    "rho_inf",
    "stiffness_damping",
    "flux_peak",
    "flux_shape",
    "inflation_time",
    "deflation_time",
    "time_scale",
    "dt_min",
    "dt_max",
    "dt_initial",
    "easy_iterations",
    "hard_iterations",
    "growth",
    "cut",
    "error_tolerance",
    "max_steps",
)


@dataclass
class DynamicSettings:
    """Implicit dynamic run (mm, MPa, s; the ``[dynamics]`` table of a scene).

    Attributes:
        enabled: Run the dynamic cycle (the actuator scene's option; off by default).
        density: Mass density (t/mm^3); None: the material's (Smooth-Sil 950: 1.24e-9).
        rayleigh_alpha: Mass-proportional damping alpha (1/s), C = alpha M + beta K.
        rayleigh_beta: Stiffness-proportional damping beta (s).
        rho_inf: Spectral radius at infinite frequency of the Bossak-Newmark integrator
            (1: Newmark average acceleration, no algorithmic dissipation; 0: the most; the
            default 0.5 damps the constraint's ringing after flux kinks, see the module doc).
        stiffness_damping: ``"initial"``: beta times the strain-free elasticity acting on the
            Green-Lagrange strain rate (Abaqus' definition; always dissipative; the shell's: on
            the rates of its mid-surface membrane, bending and shear strains); ``"tangent"``:
            beta K_T(u) v (negative damping where K_T is indefinite: past limit points).
        flux_peak: Peak fluid flux Q_max (mm^3/s; 0.4 mL/s = 400 mm^3/s).
        flux_shape: ``"ramp"``: Q rises linearly from 0 to Q_max over the inflation (volume in
            Q_max T_in / 2), then falls linearly from 0 to -Q_max T_in / T_out over the
            deflation (the cavity returns to its rest volume); ``"constant"``: Q = Q_max in,
            -Q_max T_in / T_out out (volume in Q_max T_in).
        inflation_time: T_in (s).
        deflation_time: T_out (s); 0: inflation only.
        time_scale: Multiplies both times and divides the flux (same volumes, faster history):
            a cheaper, less quasi-static run.
        dt_min: Smallest time step (s).
        dt_max: Largest time step (s).
        dt_initial: First time step (s); None: dt_min.
        easy_iterations: A step that converged in at most this many Newton iterations grows.
        hard_iterations: A step that needed at least this many shrinks.
        growth: Step multiplier after an easy step.
        cut: Step multiplier after a failed (or hard) step.
        error_tolerance: Bound on the local displacement error estimate (mm); 0 disables it.
        max_steps: Stop after this many accepted steps.
    """

    enabled: bool = False
    density: float | None = None
    rayleigh_alpha: float = 1.0e-4
    rayleigh_beta: float = 1.0e-4
    rho_inf: float = 0.5
    stiffness_damping: str = "initial"
    flux_peak: float = 400.0
    flux_shape: str = "ramp"
    inflation_time: float = 1.0
    deflation_time: float = 1.0
    time_scale: float = 1.0
    dt_min: float = 1.0e-5
    dt_max: float = 1.0e-4
    dt_initial: float | None = None
    easy_iterations: int = 3
    hard_iterations: int = 8
    growth: float = 1.25
    cut: float = 0.5
    error_tolerance: float = 0.0
    max_steps: int = 1_000_000

    def __post_init__(self):
        n = "dynamics"
        check_bool(f"{n}.enabled", self.enabled)
        if self.density is not None:
            check_range(f"{n}.density", self.density, 0.0, 1.0, low_open=True)
        check_range(f"{n}.rayleigh_alpha", self.rayleigh_alpha, 0.0, 1e6)
        check_range(f"{n}.rayleigh_beta", self.rayleigh_beta, 0.0, 1.0)
        check_range(f"{n}.rho_inf", self.rho_inf, 0.0, 1.0)
        check_choice(f"{n}.stiffness_damping", self.stiffness_damping, ("initial", "tangent"))
        check_range(f"{n}.flux_peak", self.flux_peak, 0.0, 1e9, low_open=True)
        check_choice(f"{n}.flux_shape", self.flux_shape, ("ramp", "constant"))
        check_range(f"{n}.inflation_time", self.inflation_time, 0.0, 1e6, low_open=True)
        check_range(f"{n}.deflation_time", self.deflation_time, 0.0, 1e6)
        check_range(f"{n}.time_scale", self.time_scale, 0.0, 1e3, low_open=True)
        check_range(f"{n}.dt_min", self.dt_min, 0.0, 1.0, low_open=True)
        check_range(f"{n}.dt_max", self.dt_max, self.dt_min, 1.0)
        if self.dt_initial is not None:
            check_range(f"{n}.dt_initial", self.dt_initial, self.dt_min, self.dt_max)
        for key in ("easy_iterations", "hard_iterations", "max_steps"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int):
                raise SettingsError(f"{n}.{key} must be an integer, got {value!r}")
        check_range(f"{n}.easy_iterations", self.easy_iterations, 0, 100)
        check_range(f"{n}.hard_iterations", self.hard_iterations, self.easy_iterations + 1, 1000)
        check_range(f"{n}.growth", self.growth, 1.0, 10.0)
        check_range(f"{n}.cut", self.cut, 0.0, 1.0, low_open=True, high_open=True)
        check_range(f"{n}.error_tolerance", self.error_tolerance, 0.0, 1e3)
        check_range(f"{n}.max_steps", self.max_steps, 1, 1e9)

    @classmethod
    def from_dict(cls, d: dict, name: str = "dynamics") -> DynamicSettings:
        """Build from a settings table; unknown keys are errors."""
        check_keys(name, d, DYNAMICS_KEYS)
        return cls(**d)

    @property
    def newmark(self) -> tuple[float, float, float]:
        """(alpha_m, gamma, beta) of the Bossak-Newmark scheme for :attr:`rho_inf`."""
        alpha_m = (self.rho_inf - 1.0) / (self.rho_inf + 1.0)
        return alpha_m, 0.5 - alpha_m, 0.25 * (1.0 - alpha_m) ** 2


class FluxHistory:
    """The prescribed flux Q(t) (mm^3/s) and the injected volume int_0^t Q dt (mm^3).

    Args:
        settings: Flux peak, shape, inflation/deflation times and time scale.
    """

    def __init__(self, settings: DynamicSettings):
        s = settings.time_scale
        self.t_in = settings.inflation_time * s
        self.t_out = settings.deflation_time * s
        self.q_in = settings.flux_peak / s
        self.shape = settings.flux_shape
        self.volume_in = self.q_in * self.t_in * (0.5 if self.shape == "ramp" else 1.0)
        self.q_out = self.q_in * self.t_in / self.t_out if self.t_out > 0 else 0.0

    @property
    def end_time(self) -> float:
        return self.t_in + self.t_out

    @property
    def breakpoints(self) -> list[float]:
        """Times where the flux is not smooth (steps land on them)."""
        return [self.t_in, self.end_time]

    def flux(self, t: float) -> float:
        """Q(t) (mm^3/s)."""
        ramp = self.shape == "ramp"
        if t <= self.t_in:
            return self.q_in * (t / self.t_in if ramp else 1.0)
        tau = min(t, self.end_time) - self.t_in
        return -self.q_out * (tau / self.t_out if ramp else 1.0)

    def volume_change(self, t: float) -> float:
        """The injected volume int_0^t Q dt (mm^3)."""
        ramp = self.shape == "ramp"
        if t <= self.t_in:
            return self.q_in * (0.5 * t**2 / self.t_in if ramp else t)
        tau = min(t, self.end_time) - self.t_in
        out = self.q_out * (0.5 * tau**2 / self.t_out if ramp else tau)
        return self.volume_in - out


class InertiaTerms:
    """Inertia and Rayleigh damping for :class:`~workbench.problem.CavityProblem`.

    Pass the instance as ``extra_residual``; it creates the history u_n, v_n, a_n (Functions
    of the problem's space, the mixed p_s included) and the constants dt, the Newmark
    parameters, rho, alpha, beta (``fem.Constant``: changing dt does not recompile). After
    the problem is built call :meth:`compile`.

    Args:
        settings: Damping and integrator parameters (and the first dt).
        density: Mass density (t/mm^3).
    """

    def __init__(self, settings: DynamicSettings, density: float):
        self.settings = settings
        self.density = float(density)
        self.mixed = False
        self._ufl: dict = {}

    def __call__(self, ctx) -> ufl.Form:
        """The extra residual: inertia + damping, linear in ``ctx.test``."""
        s = self.settings
        space = ctx.space
        mesh = space.mesh
        gdim = mesh.geometry.dim
        self.space = space
        self.mixed = ctx.u is not ctx.state
        self.u_n = fem.Function(space, name="u_n")
        self.v_n = fem.Function(space, name="v_n")
        self.a_n = fem.Function(space, name="a_n")
        alpha_m, gamma, beta = s.newmark
        self.dt = fem.Constant(mesh, float(s.dt_initial or s.dt_min))
        self.alpha_m = fem.Constant(mesh, alpha_m)
        self.gamma = fem.Constant(mesh, gamma)
        self.beta = fem.Constant(mesh, beta)
        self.rho = fem.Constant(mesh, self.density)
        self.ray_alpha = fem.Constant(mesh, float(s.rayleigh_alpha))
        self.ray_beta = fem.Constant(mesh, float(s.rayleigh_beta))
        x, xn, vn, an, dt = ctx.state, self.u_n, self.v_n, self.a_n, self.dt
        # Newmark: a_{n+1} as a function of the unknown x = u_{n+1}.
        a_new = (x - xn - dt * vn) / (self.beta * dt**2) - (1.0 / (2.0 * self.beta) - 1.0) * an
        shell = ctx.thickness is not None
        self.mixed = ctx.u is not ctx.state and not shell
        if self.mixed:

            def disp(e):
                return ufl.as_vector([e[i] for i in range(gdim)])

            # The test function without its p_s part (only the momentum rows are damped).
            test_u = disp(ctx.test)
            d_energy_u = ufl.replace(ctx.d_energy, {ctx.test: ufl.as_vector([*list(test_u), 0.0])})
        else:

            def disp(e):
                return e

            test_u = ctx.test
            d_energy_u = ctx.d_energy
        rho = self.rho
        if shell:
            from workbench.shell import section_mass

            def mass(a, w):
                return rho * section_mass(a, w, ctx.thickness)

        else:

            def mass(a, w):
                return rho * ufl.dot(disp(a), disp(w))

        self._mass = mass
        degree = 2 * space.ufl_element().embedded_superdegree
        dxm = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": degree})
        inertia = mass((1.0 - self.alpha_m) * a_new + self.alpha_m * an, ctx.test)
        # Damping velocity: the step's mean rate r = (x_{n+1} - x_n)/dt, for u and p_s alike
        # (= (v_n + v_{n+1})/2 for average acceleration). Each step then dissipates
        # dt r . C r >= 0; a Newmark v_{n+1} for u with a backward-difference rate for p_s
        # was out of phase and fed energy into the volumetric modes (measured: D < 0).
        rate = (x - xn) / dt
        mat = ctx.material
        if s.stiffness_damping == "tangent":
            # beta K(u) r = derivative of (dPi_s/du . w) at u in the direction of the rate.
            trial = ufl.TrialFunction(space)
            tangent = ufl.derivative(d_energy_u, ctx.state, trial)
            stiffness_damping = ufl.replace(tangent, {trial: rate})
        elif shell:
            # The shell's viscous stresses on the rates of its mid-surface strains, each the
            # step's mean rate (S(x) - S(x_n)) / dt: membrane E = (grad phi^T grad phi - P)/2,
            # bending K = sym(grad phi^T grad d), transverse shear g = grad phi^T d (objective,
            # as the solid's below), with the strain-free moduli 2 mu t, 2 mu t^3/12 and mu t:
            # the derivative of the positive Psi_d = beta / dt \int t (mu |dE|^2
            # + mu t^2/12 |dK|^2 + mu/2 |dg|^2) dA, so dissipative. (The solid's viscous stress
            # at each thickness point, through F~, compiled for over 10 minutes.)
            grad_phi, director = ctx.shell_kinematics
            t = ctx.thickness

            def strains(state):
                g_phi = ufl.replace(grad_phi, {ctx.state: state})
                d = ufl.replace(director, {ctx.state: state})
                return (
                    0.5 * (g_phi.T * g_phi),  # the constant -P/2 drops out of the difference
                    ufl.sym(g_phi.T * ufl.grad(d)),
                    g_phi.T * d,
                )

            (e1, k1, g1), (e0, k0, g0) = strains(ctx.state), strains(xn)
            de, dk, dg = e1 - e0, k1 - k0, g1 - g0
            psi_d = (
                mat.mu
                * t
                / dt
                * (ufl.inner(de, de) + t**2 / 12.0 * ufl.inner(dk, dk) + 0.5 * ufl.dot(dg, dg))
            )
            stiffness_damping = ufl.derivative(psi_d * ctx.dx, ctx.state, ctx.test)
        else:
            # beta K_0 r as a viscous stress: S_d = beta C_0 : dE/dt with C_0 the strain-free
            # elasticity and E the Green-Lagrange strain (objective), work-conjugate to
            # dE = sym(F^T grad w): dissipation beta (2 mu |dev Edot|^2 + kappa tr(Edot)^2) >= 0.
            # Mixed: no volumetric part (kappa tr Edot would lock P2 as kappa (J - 1) does).
            F = ufl.Identity(gdim) + ufl.grad(ctx.u)
            e_rate = ufl.sym(F.T * ufl.grad(disp(rate)))
            e_test = ufl.sym(F.T * ufl.grad(test_u))
            stress = 2.0 * mat.mu * ufl.dev(e_rate)
            if not self.mixed:
                stress = stress + mat.kappa * ufl.tr(e_rate) * ufl.Identity(gdim)
            stiffness_damping = ufl.inner(stress, e_test) * ctx.dx
        damping = self.ray_alpha * mass(rate, ctx.test) * dxm + self.ray_beta * stiffness_damping
        self._ufl = {
            "elastic": ctx.d_energy,
            "damping": damping,
            # K = 1/2 v . M v of the stored velocity (after a step: v_{n+1}).
            "kinetic": 0.5 * mass(vn, vn) * dxm,
        }
        self._dxm = dxm
        return inertia * dxm + damping

    def compile(self, problem, jit_options: dict | None = None) -> None:
        """Compile the damping-force and kinetic-energy forms (after the problem is built).

        ``jit_options``: None: the problem's.
        """
        jit = jit_options or problem.jit_options
        self.problem = problem
        self._damping = fem.form(self._ufl["damping"], jit_options=jit)
        self._kinetic = fem.form(self._ufl["kinetic"], jit_options=jit)
        self._fd = fem_petsc.create_vector(self.space)
        n = problem.system.n_owned
        self.owned_displacement = problem.displacement_dofs_owned[
            problem.displacement_dofs_owned < n
        ]
        # Local (ghosts included) dofs without inertia (the mixed p_s): no Newmark v, a there.
        self.algebraic = np.zeros(len(problem.state.x.array), dtype=bool)
        if self.mixed:
            self.algebraic[:] = True
            self.algebraic[np.asarray(self.space.sub(0).collapse()[1])] = False

    def damping_force(self) -> np.ndarray:
        """f_d = C v_{n+1} at the current state (owned entries, BC rows zeroed)."""
        return self.problem._assemble_vector(self._fd, self._damping)

    def kinetic_energy(self) -> float:
        """1/2 v_n . M v_n of the whole device (mJ)."""
        local = fem.assemble_scalar(self._kinetic)
        pb = self.problem
        return pb.symmetry_factor * pb.comm.allreduce(local, op=MPI.SUM)

    def set_dt(self, dt: float) -> None:
        self.dt.value = float(dt)

    def newmark_update(self, x: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """(a_{n+1}, v_{n+1}) for the state array x = u_{n+1} (local arrays, ghosts included).

        The p_s entries (mixed formulation) are zero: they have no inertia.
        """
        alpha_m, gamma, beta = self.settings.newmark
        un, vn, an = self.u_n.x.array, self.v_n.x.array, self.a_n.x.array
        a = (x - un - dt * vn) / (beta * dt**2) - (1.0 / (2.0 * beta) - 1.0) * an
        v = vn + dt * ((1.0 - gamma) * an + gamma * a)
        # p_s is algebraic: a Newmark rate of it would oscillate (rho_inf = 1: without decay)
        # and spoil the predictor; its rate in the damping is (p_s - p_s,n)/dt instead.
        a[self.algebraic] = 0.0
        v[self.algebraic] = 0.0
        return a, v

    def initial_acceleration(self) -> None:
        """a_0 = M^-1 (p V' - dPi_s/du - C v_0) at the current state (u_0 = state).

        Needed when the motion starts away from equilibrium (free vibration); at rest a_0 = 0.
        Mixed: the p_s part of a_0 is zero. Assumes the problem's current pressure is p_0.
        """
        pb = self.problem
        self.u_n.x.array[:] = pb.state.x.array
        mesh = self.space.mesh
        gdim = mesh.geometry.dim
        du, w = ufl.TrialFunction(self.space), ufl.TestFunction(self.space)
        m = self._mass(du, w)
        if self.mixed:  # the p_s block: the identity (p_s has no inertia; its a_0 part is 0)
            m = m + du[gdim] * w[gdim]
        dxm = self._dxm
        M = fem_petsc.assemble_matrix(fem.form(m * dxm), bcs=pb.bcs, diag=1.0)
        M.assemble()
        pb.invalidate()
        d_energy, d_volume, _ = pb._pieces()
        # The residual form includes inertia and damping: at x = u_n with v_n, a_n = 0 they give
        # the damping of v_n only; use the plain elastic pieces instead.
        rhs_arr = pb.cavity_pressure() * d_volume - self._elastic_force()
        rhs = M.createVecLeft()
        rhs.getArray()[: len(rhs_arr)] = rhs_arr
        ksp = PETSc.KSP().create(pb.comm)
        ksp.setOperators(M)
        ksp.setType("preonly")
        ksp.getPC().setType("lu")
        ksp.getPC().setFactorSolverType("mumps")
        a0 = M.createVecRight()
        ksp.solve(rhs, a0)
        n = pb.system.n_owned
        arr = a0.getArray(readonly=True)[:n].copy()
        arr[self.algebraic[:n]] = 0.0  # the mixed p_s
        self.a_n.x.array[:n] = arr
        self.a_n.x.scatter_forward()
        for obj in (ksp, M, rhs, a0):
            obj.destroy()
        pb.invalidate()

    def _elastic_force(self) -> np.ndarray:
        if not hasattr(self, "_elastic"):
            self._elastic = fem.form(self._ufl["elastic"], jit_options=self.problem.jit_options)
        return self.problem._assemble_vector(self._fd, self._elastic)


@dataclass
class StepRecord:
    """One accepted time step (whole device; mm, MPa, mJ, s)."""

    time: float
    dt: float
    volume: float
    target_volume: float
    pressure: float
    kinetic_energy: float
    strain_energy: float
    damping_dissipation: float
    pressure_work: float
    newton_iterations: int
    error_estimate: float
    wall_time: float


def integrate(
    comm: MPI.Comm,
    problem,
    terms: InertiaTerms,
    settings: DynamicSettings,
    end_time: float,
    target: Callable[[float], float] | None = None,
    breakpoints: list[float] | None = None,
    on_step: Callable[[StepRecord], dict | None] | None = None,
    show_progress: bool = True,
    label: str = "dynamic",
    log_every: int = 100,
) -> dict:
    """Time-step the problem from its current state (with velocity v_n and acceleration a_n).

    Args:
        comm: Communicator of the problem.
        problem: A :class:`~workbench.problem.CavityProblem` built with ``terms`` as
            ``extra_residual`` (and ``terms.compile`` called).
        terms: The inertia and damping terms (holds the history).
        settings: Step control.
        end_time: Integrate from t = 0 to this time (s).
        target: ``t -> control target`` (e.g. the cavity volume under flux control); None keeps
            the device's target (pressure control at a fixed pressure: free vibration).
        breakpoints: Times the steps must land on (flux kinks).
        on_step: Called after each accepted step with its record; may return extra values
            (a dict of floats) to store per step.
        show_progress: A bar on rank 0.
        label: Name in the log.
        log_every: Log a line every this many steps (0: never).

    Returns:
        ``{"arrays": {name: array per step, the initial state first}, "status", "message",
        "steps", "rejected", "newton_iterations", "wall_time_s"}``; identical on all ranks.
    """
    s = settings
    pb = problem
    n = pb.system.n_owned
    x = pb.state.x.array
    alpha_m, gamma, beta = s.newmark
    marks = sorted(b for b in (breakpoints or []) if 0.0 < b < end_time) + [end_time]
    t, dt = 0.0, float(s.dt_initial or s.dt_min)
    p_prev, v_prev = pb.cavity_pressure(), pb.cavity_volume()
    u0 = pb.strain_energy()
    k0 = terms.kinetic_energy()
    fd_prev = np.zeros(n)  # the damping force before the first step (exact from rest)
    work = dissipation = 0.0
    first = StepRecord(0.0, 0.0, v_prev, v_prev, p_prev, k0, u0, 0.0, 0.0, 0, 0.0, 0.0)
    extra0 = (on_step(first) if on_step else None) or {}
    records = [{**asdict(first), **extra0}]
    status, message = "complete", ""
    rejected = 0
    t_start = time.perf_counter()
    bar = progress(comm, end_time, label, show_progress)
    saved = pb.get_state()
    while t < end_time * (1.0 - 1e-12):
        if len(records) > s.max_steps:
            status, message = "stopped", f"max_steps = {s.max_steps} reached at t = {t:.6g} s"
            break
        mark = next(m for m in marks if m > t * (1.0 + 1e-12) + 1e-15)
        dt_try = min(dt, mark - t)
        if mark - t - dt_try < 0.5 * s.dt_min:  # do not leave a sliver before the mark
            dt_try = mark - t
        t_new = mark if dt_try >= mark - t else t + dt_try
        terms.set_dt(dt_try)
        if target is not None:
            pb.control.target = float(target(t_new))
        # Predictor: constant acceleration.
        un, vn, an = terms.u_n.x.array, terms.v_n.x.array, terms.a_n.x.array
        guess = saved.copy()
        guess[:n] = (un + dt_try * vn + 0.5 * dt_try**2 * an)[:n]
        pb.set_state(guess)
        pb.invalidate()
        t0 = time.perf_counter()
        result = pb.solve()
        converged = bool(comm.allreduce(int(result.converged), op=MPI.MIN))
        if not converged:
            rejected += 1
            pb.set_state(saved)
            if dt_try <= s.dt_min * (1.0 + 1e-9):
                status = "failed"
                message = (
                    f"Newton failed at the smallest step dt_min = {s.dt_min:g} s at t = {t:.6g} s "
                    f"({result.reason})"
                )
                break
            dt = max(s.dt_min, dt_try * s.cut)
            continue
        a_new, v_new = terms.newmark_update(x, dt_try)
        err = 0.0
        if s.error_tolerance > 0:
            local = np.abs((beta - 1.0 / 6.0) * dt_try**2 * (a_new - an)[terms.owned_displacement])
            err = comm.allreduce(float(local.max()) if local.size else 0.0, op=MPI.MAX)
            if err > s.error_tolerance and dt_try > s.dt_min * (1.0 + 1e-9):
                rejected += 1
                pb.set_state(saved)
                factor = max(0.2, 0.9 * (s.error_tolerance / err) ** (1.0 / 3.0))
                dt = max(s.dt_min, dt_try * factor)
                continue
        # Accept: damping force and dissipation with the pre-update history (C(u_{n+1}) v_{n+1}).
        fd = terms.damping_force()
        du = x[:n] - un[:n]
        d_diss = 0.5 * comm.allreduce(float(du @ (fd_prev + fd)), op=MPI.SUM)
        dissipation += pb.symmetry_factor * d_diss
        fd_prev = fd
        terms.u_n.x.array[:] = x
        terms.v_n.x.array[:] = v_new
        terms.a_n.x.array[:] = a_new
        pb.invalidate()
        saved = pb.get_state()
        p_new, v_vol = pb.cavity_pressure(), pb.cavity_volume()
        work += 0.5 * (p_prev + p_new) * (v_vol - v_prev)
        p_prev, v_prev = p_new, v_vol
        bar.update(t_new - t)
        t = t_new
        record = StepRecord(
            time=t,
            dt=dt_try,
            volume=v_vol,
            target_volume=float(pb.control.target) if target is not None else math.nan,
            pressure=p_new,
            kinetic_energy=terms.kinetic_energy(),
            strain_energy=pb.strain_energy(),
            damping_dissipation=dissipation,
            pressure_work=work,
            newton_iterations=int(result.iterations),
            error_estimate=err,
            wall_time=time.perf_counter() - t0,
        )
        extra = (on_step(record) if on_step else None) or {}
        records.append({**asdict(record), **extra})
        if log_every and (len(records) - 1) % log_every == 0:
            info(
                comm,
                f"  {label} step {len(records) - 1:6d}: t = {t:.6g} s, dt = {dt_try:.3g} s, "
                f"V = {v_vol:.4f} mm^3, p = {p_new / MBAR:.3f} mbar, "
                f"K = {record.kinetic_energy:.3e} mJ, {result.iterations} its",
            )
        # Next step size.
        factor = 1.0
        if result.iterations <= s.easy_iterations:
            factor = s.growth
        elif result.iterations >= s.hard_iterations:
            factor = s.cut
        if s.error_tolerance > 0 and err > 0:
            factor = min(factor, max(s.cut, 0.9 * (s.error_tolerance / err) ** (1.0 / 3.0)))
        dt = min(s.dt_max, max(s.dt_min, max(dt, dt_try) * factor))
    bar.close()
    arrays = {k: np.array([r[k] for r in records]) for k in records[0]}
    arrays["algorithmic_dissipation"] = (
        arrays["pressure_work"]
        - (arrays["strain_energy"] - u0)
        - (arrays["kinetic_energy"] - k0)
        - arrays["damping_dissipation"]
    )
    wall = time.perf_counter() - t_start
    its = int(arrays["newton_iterations"].sum())
    info(
        comm,
        f"{label}: {status}, t = {t:.6g} s, {len(records) - 1} steps ({rejected} rejected), "
        f"{its} Newton its, {wall:.1f} s ({wall / max(len(records) - 1, 1):.3f} s/step)",
    )
    if message:
        info(comm, message)
    return {
        "arrays": arrays,
        "status": status,
        "message": message,
        "steps": len(records) - 1,
        "rejected": rejected,
        "newton_iterations": its,
        "wall_time_s": wall,
    }


def free_oscillation(
    comm: MPI.Comm,
    problem,
    terms: InertiaTerms,
    settings: DynamicSettings,
    end_time: float,
    inflation: float = 1.01,
) -> tuple[dict, np.ndarray]:
    """Free vibration: release the cavity from a static inflated state and integrate.

    The problem (at rest under volume control, volume V0; built with ``terms`` and
    ``terms.compile`` called) is solved statically at V = ``inflation`` V0 (inertia
    and damping vanish as dt -> infinity), then its device becomes pressure control at p = 0
    and the motion starts with the consistent acceleration. Its natural period is the time
    between the downward crossings of V0.

    Returns:
        The :func:`integrate` result and the times (s) at which V crosses V0 downwards.
    """
    from workbench.cavity import PressureControl

    v0 = problem.cavity_volume()
    terms.set_dt(1e6)
    problem.control.target = inflation * v0
    if not problem.solve().converged:
        raise RuntimeError(f"no static state at V = {inflation:g} V0 to release from")
    problem.control = PressureControl(target=0.0)
    state = problem.get_state()
    problem.system.set_multiplier_in_array(state, 0.0)
    problem.set_state(state)
    terms.initial_acceleration()
    result = integrate(comm, problem, terms, settings, end_time, show_progress=False)
    a = result["arrays"]
    t, dv = a["time"], a["volume"] - v0
    down = np.nonzero((dv[:-1] > 0) & (dv[1:] <= 0))[0]
    return result, t[down] - dv[down] * (t[down + 1] - t[down]) / (dv[down + 1] - dv[down])


def run_flux_history(
    comm: MPI.Comm,
    problem,
    terms: InertiaTerms,
    settings: DynamicSettings,
    on_step: Callable | None = None,
    show_progress: bool = True,
    label: str = "dynamic",
) -> dict:
    """Flux control from rest: volume control with V(t) = V_rest + int_0^t Q dt.

    Args:
        comm: Communicator.
        problem: The cavity problem (its device becomes volume control), at rest.
        terms: Its inertia and damping terms.
        settings: The dynamic settings (flux history, steps).
        on_step: See :func:`integrate`.
        show_progress: A bar on rank 0.
        label: Name in the log.

    Returns:
        The :func:`integrate` result plus ``"rest_volume"``, ``"history"`` (times, volumes) and
        ``"cycle"`` (:func:`dynamic_cycle`).
    """
    from workbench.cavity import VolumeControl

    history = FluxHistory(settings)
    rest = problem.cavity_volume()
    problem.control = VolumeControl(target=rest)
    result = integrate(
        comm,
        problem,
        terms,
        settings,
        history.end_time,
        target=lambda t: rest + history.volume_change(t),
        breakpoints=history.breakpoints,
        on_step=on_step,
        show_progress=show_progress,
        label=label,
    )
    result["rest_volume"] = rest
    result["history"] = {
        "inflation_time": history.t_in,
        "deflation_time": history.t_out,
        "flux_in": history.q_in,
        "flux_out": history.q_out,
        "volume_in": history.volume_in,
    }
    a = result["arrays"]
    a["flux"] = np.array([history.flux(t) for t in a["time"]])
    result["cycle"] = dynamic_cycle(a, history.t_in, result["status"] == "complete")
    return result


def _snap_onset(pressure, kinetic, steps, ratio: float = 20.0, fraction: float = 0.05):
    """Index where the phase's main snap starts (None without a snap), see dynamic_cycle."""
    if len(steps) < 3:
        return None
    k = kinetic[steps]
    i_peak = int(np.argmax(k))
    background = float(np.median(k))
    if k[i_peak] <= ratio * max(background, 1e-300):
        return None
    below = np.nonzero(k[:i_peak] < fraction * k[i_peak])[0]
    return int(steps[below[-1]]) if len(below) else int(steps[0])


def dynamic_cycle(arrays: dict, inflation_time: float, complete: bool = True) -> dict:
    """Snap pressures, work and hysteresis of a dynamic flux cycle.

    W_in = int p dV over the inflation (t <= T_in), W_out = -int p dV over the deflation,
    H = (W_in - W_out) / W_in (trapezoidal rule on the steps). A phase has a snap when its peak
    kinetic energy exceeds 20 times the phase's median; the snap starts at the last step before
    the peak where K < 5 % of the peak, and the snap pressure is p there (the state leaves the
    quasi-static path); the phase's extreme pressure before the peak is reported as well.
    Also the first pressure peak of the inflation and the first trough of the deflation
    (:func:`first_peak`), where a snap shows as a pressure drop (rise) rather than as kinetic
    energy above the flow's own.

    Args:
        arrays: Per-step arrays of :func:`integrate` (``time``, ``volume``, ``pressure``,
            ``kinetic_energy``).
        inflation_time: T_in (s).
        complete: False when the run stopped early: W_out and H are then None.
    """
    t, v, p, k = (np.asarray(arrays[n]) for n in ("time", "volume", "pressure", "kinetic_energy"))
    inflate = np.nonzero(t <= inflation_time * (1 + 1e-12))[0]
    deflate = np.nonzero(t >= inflation_time * (1 - 1e-12))[0]
    # The deflation's first 5 % (of its time) are skipped in the snap searches: the flux kink at
    # T_in rings there.
    t_skip = inflation_time + 0.05 * (t[-1] - inflation_time)
    settled = deflate[t[deflate] >= t_skip]

    def work(idx):
        return (
            float(np.sum(0.5 * (p[idx][1:] + p[idx][:-1]) * np.diff(v[idx]))) if len(idx) else 0.0
        )

    w_in, w_out = work(inflate), -work(deflate)
    out = {"complete": bool(complete), "W_in_mJ": w_in, "W_out_mJ": w_out if complete else None}
    out["hysteresis_ratio"] = (w_in - w_out) / w_in if w_in > 0 and complete else None
    for phase, idx, extreme in (("through", inflate, np.max), ("back", settled, np.min)):
        i = _snap_onset(p, k, idx)
        key = f"snap_{phase}"
        if i is None:
            out.update({f"{key}_pressure_mbar": None, f"{key}_volume_change": None})
            out[f"{key}_time"] = None
            out[f"{key}_extreme_pressure_mbar"] = None
            continue
        i_peak = int(idx[np.argmax(k[idx])])
        before = idx[idx <= i_peak]
        out[f"{key}_pressure_mbar"] = float(p[i] / MBAR)
        out[f"{key}_volume_change"] = float(v[i] - v[0])
        out[f"{key}_time"] = float(t[i])
        out[f"{key}_extreme_pressure_mbar"] = float(extreme(p[before]) / MBAR)
    # Pressure peaks (the snaps a pressure-controlled device would make, and the bumps):
    # first local maximum of p on inflation, first local minimum on deflation, prominence
    # >= 5 % of the phase's pressure range.
    for key, idx, sign in (("first_peak", inflate, 1.0), ("first_trough", settled, -1.0)):
        i = first_peak(sign * p[idx]) if len(idx) else None
        out[f"{key}_pressure_mbar"] = None if i is None else float(p[idx][i] / MBAR)
        out[f"{key}_volume_change"] = None if i is None else float(v[idx][i] - v[0])
    return out


def first_peak(values, prominence: float = 0.05) -> int | None:
    """Index of the first local maximum whose prominence is >= ``prominence`` x the range."""
    from scipy.signal import find_peaks

    values = np.asarray(values, float)
    if len(values) < 3 or np.ptp(values) == 0:
        return None
    peaks, _ = find_peaks(values, prominence=prominence * np.ptp(values))
    return int(peaks[0]) if len(peaks) else None


# -- the actuator scene ----------------------------------------------------------------------


def run_dynamic(
    comm: MPI.Comm,
    settings,
    out: Path | None,
    quasi_static: dict | None = None,
    show_progress: bool = True,
) -> dict:
    """The actuator's dynamic flux cycle: ``dynamic.nc``, ``dynamic.json``, ``dynamic_pv.png``.

    Args:
        comm: Communicator.
        settings: Resolved :class:`~workbench.actuator.ActuatorSettings` (its ``dynamics``).
        out: Output folder (None: write nothing).
        quasi_static: A :func:`workbench.actuator.trace` result to compare with (its arrays and
            volume-control cycle); None: no comparison.
        show_progress: A bar on rank 0.

    Returns:
        The :func:`run_flux_history` result plus ``"comparison"`` and ``"dofs"``.
    """
    from workbench.actuator import ActuatorModel

    dyn = settings.dynamics
    density = dyn.density if dyn.density is not None else settings.material.density
    terms = InertiaTerms(dyn, density)
    t0 = time.perf_counter()
    # No stability probes or mirror problem: the dynamic run needs the body only.
    model = ActuatorModel(comm, replace(settings, stability=False), extra_residual=terms)
    terms.compile(model.problem)
    t_setup = time.perf_counter() - t0
    history = FluxHistory(dyn)
    info(
        comm,
        f"dynamic cycle: rho = {density:g} t/mm^3, Rayleigh alpha = {dyn.rayleigh_alpha:g} 1/s, "
        f"beta = {dyn.rayleigh_beta:g} s, rho_inf = {dyn.rho_inf:g}, {dyn.flux_shape} flux "
        f"{history.q_in:g} mm^3/s, T_in = {history.t_in:g} s, T_out = {history.t_out:g} s, "
        f"volume in {history.volume_in:g} mm^3, dt in [{dyn.dt_min:g}, {dyn.dt_max:g}] s, "
        f"{model.problem.num_dofs()} dofs",
    )

    def on_step(record):
        tip, tilt = model.pillar()
        return {"pillar_tip_x": tip[0], "pillar_tip_z": tip[2], "tilt_deg": tilt}

    result = run_flux_history(
        comm, model.problem, terms, dyn, on_step=on_step, show_progress=show_progress
    )
    result["dofs"] = model.problem.num_dofs()
    result["time_setup_s"] = t_setup
    comparison = None
    if quasi_static is not None and "volume" in quasi_static.get("cycles", {}):
        cyc = quasi_static["cycles"]["volume"]
        st, sb = cyc.snap_through_pressure, cyc.snap_back_pressure
        comparison = {
            "quasi_static_volume_control": {
                "snap_through_pressure_mbar": None if st is None else st / MBAR,
                "snap_back_pressure_mbar": None if sb is None else sb / MBAR,
                "hysteresis_ratio": cyc.hysteresis_ratio,
                "W_in_mJ": cyc.work_in,
                "W_out_mJ": cyc.work_out,
                "pressure_maximum_mbar": float(np.max(quasi_static["arrays"]["pressure"]) / MBAR),
            },
            "quasi_static_first_pressure_peak_mbar": _path_peak(quasi_static["arrays"]),
            "dynamic": result["cycle"],
        }
        result["comparison"] = comparison
    c = result["cycle"]

    def fmt(v, unit=""):
        return "-" if v is None else f"{v:.4g}{unit}"

    info(
        comm,
        f"dynamic: snap-through {fmt(c['snap_through_pressure_mbar'], ' mbar')}, snap-back "
        f"{fmt(c['snap_back_pressure_mbar'], ' mbar')}, first pressure peak "
        f"{fmt(c['first_peak_pressure_mbar'], ' mbar')} at V - V0 = "
        f"{fmt(c['first_peak_volume_change'], ' mm^3')}, "
        f"W_in {fmt(c['W_in_mJ'])} mJ, W_out {fmt(c['W_out_mJ'])} mJ, "
        f"H = {fmt(c['hysteresis_ratio'])}",
    )
    if comparison is not None:
        q = comparison["quasi_static_volume_control"]
        info(
            comm,
            f"quasi-static (volume control): snap-through "
            f"{fmt(q['snap_through_pressure_mbar'], ' mbar')}, snap-back "
            f"{fmt(q['snap_back_pressure_mbar'], ' mbar')}, H = {fmt(q['hysteresis_ratio'])}",
        )
    if out is not None:
        write_dynamic(comm, result, settings, out, quasi_static)
    result["model"] = model
    return result


def _path_peak(arrays: dict) -> float | None:
    """First pressure peak of a traced path (mbar): pressure control's first snap."""
    i = first_peak(arrays["pressure"])
    return None if i is None else float(arrays["pressure"][i] / MBAR)


def write_dynamic(comm: MPI.Comm, result: dict, settings, out: Path, quasi_static=None) -> None:
    """dynamic.nc (per-step arrays), dynamic.json (cycle, comparison), dynamic_pv.png (rank 0)."""
    if comm.rank != 0:
        return
    import json

    import xarray as xr

    from workbench.actuator import _atomic_netcdf, _jsonable

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    a = result["arrays"]
    data = {k: ("step", np.asarray(v)) for k, v in a.items()}
    data["pressure_mbar"] = ("step", a["pressure"] / MBAR)
    data["volume_change"] = ("step", a["volume"] - result["rest_volume"])
    ds = xr.Dataset(data)
    units = {
        "time": "s",
        "dt": "s",
        "volume": "mm^3",
        "target_volume": "mm^3",
        "pressure": "MPa",
        "pressure_mbar": "mbar",
        "kinetic_energy": "mJ",
        "strain_energy": "mJ",
        "damping_dissipation": "mJ",
        "pressure_work": "mJ",
        "algorithmic_dissipation": "mJ",
        "flux": "mm^3/s",
        "error_estimate": "mm",
        "wall_time": "s",
    }
    for name, unit in units.items():
        if name in ds:
            ds[name].attrs["units"] = unit
    summary = {
        k: result[k] for k in ("status", "message", "steps", "rejected", "newton_iterations")
    }
    summary.update(
        wall_time_s=result["wall_time_s"],
        dofs=result.get("dofs"),
        history=result["history"],
        cycle=result["cycle"],
        comparison=result.get("comparison"),
        settings=asdict(settings.dynamics),
    )
    ds.attrs["summary"] = json.dumps(_jsonable(summary))
    ds.attrs["rest_volume_mm3"] = result["rest_volume"]
    _atomic_netcdf(ds, out / "dynamic.nc")
    tmp = out / "dynamic.json.tmp"
    tmp.write_text(json.dumps(_jsonable(summary), indent=1))
    tmp.replace(out / "dynamic.json")
    plot_dynamic_pv(result, out / "dynamic_pv.png", quasi_static)


def plot_dynamic_pv(result: dict, path: Path, quasi_static: dict | None = None) -> None:
    """p-V of the dynamic cycle against the traced path and the volume-control jump loop."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    a = result["arrays"]
    v0 = result["rest_volume"]
    fig, ax = plt.subplots(figsize=(7.0, 4.6))
    if quasi_static is not None:
        qa = quasi_static["arrays"]
        ax.plot(
            qa["cavity_volume"] - v0,
            qa["pressure"] / MBAR,
            "-",
            color="0.6",
            lw=1.2,
            label="equilibrium path (quasi-static)",
        )
        cyc = quasi_static["cycles"].get("volume")
        if cyc is not None:
            ax.plot(
                cyc.loading_volume - v0,
                cyc.loading_pressure / MBAR,
                "--",
                color="C0",
                lw=1.0,
                label="volume control: loading (jumps)",
            )
            ax.plot(
                cyc.unloading_volume - v0,
                cyc.unloading_pressure / MBAR,
                ":",
                color="C0",
                lw=1.2,
                label="volume control: unloading (jumps)",
            )
    t_in = result["history"]["inflation_time"]
    inflate = a["time"] <= t_in
    ax.plot(
        a["volume"][inflate] - v0,
        a["pressure"][inflate] / MBAR,
        "-",
        color="C3",
        lw=1.0,
        label="dynamic: inflation",
    )
    ax.plot(
        a["volume"][~inflate] - v0,
        a["pressure"][~inflate] / MBAR,
        "-",
        color="C2",
        lw=1.0,
        label="dynamic: deflation",
    )
    ax.set_xlabel("V - V0 (mm$^3$)")
    ax.set_ylabel("p (mbar)")
    c = result["cycle"]
    h = c.get("hysteresis_ratio")
    ax.set_title(f"dynamic flux cycle: H = {'-' if h is None else f'{h:.3f}'}")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)
