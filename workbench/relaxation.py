r"""Snaps under a loading device: where the device loses its branch, relax to a stable state.

Where a device can no longer follow its equilibrium branch (a limit point of its control
variable, or a bifurcation where the branch loses stability), a real cavity snaps: the shell
moves dynamically at the device's current setting until damping brings it to rest on another,
stable equilibrium. The landing state is computed here without resolving the vibration, as
the overdamped limit of  M u'' + alpha M u' + r(u) = 0  (mass-proportional damping dominating
inertia): the gradient flow  alpha M u' = -r(u)  at fixed device setting, integrated by
backward Euler in pseudo-time,

    r(u_{k+1}) + sigma_k M (u_{k+1} - u_k) = 0,        sigma_k = alpha / dtau_k,

with the device equation (V, p or gas amount held) in the bordered system as usual and M the
displacement mass matrix of unit density (mm^3). Each step is a minimizing movement of the
device's energy Pi (strain energy under volume control, U - p V under pressure control, U plus
the gas's free energy under gas control):

    u_{k+1} = argmin  Pi(u) + sigma_k / 2 |u - u_k|_M^2,

so Pi falls at every step and the flow cannot climb back to the state it left; a step is
accepted only if Pi did not rise (Newton on a non-convex step problem can converge to a
saddle, then sigma is raised). sigma is adapted to the motion: a step that moved the shell by
more than ``max_move`` (max norm, mm) raises it, a smaller one lowers it, so the flow is
resolved where the shell accelerates and turns into Newton's method as it lands. Every
``landing`` check tries a plain static solve from the flow's state: it is the landing state
when it converges next to it and the inertia count says it is stable under the device.

A limit point's flow may start a little past the snap's setting (``fold_overshoot``), where it
leaves the fold's neighbourhood sooner; the device goes back to the snap's setting once the
shell has moved by ``max_move`` (``relax``'s ``release``), so the landing is the one there. A
stable state that exists at the snap's setting but not at the start's, and lies within
``max_move`` of the fold, could still be passed: a smaller overshoot is the remedy.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, fields
from functools import partial

import numpy as np
import ufl
from dolfinx import fem
from mpi4py import MPI

from workbench.config import check_choice, check_keys, check_range, given_or_default
from workbench.log import info

METRICS = ("stiffness", "elastic", "mass")
# A flow whose sigma exceeds this is stuck: every successful relaxation of the reference map
# stayed below sigma = 0.33 (from 0.01), while the flows that never landed (a mesh-scale
# localisation on a too coarse mesh) pushed sigma to 1e10 in ~100 steps of ~1e-4 mm each.
STUCK_SHIFT = 100.0
RECENT_STEPS = 10  # a stuck flow's motion is measured over this many accepted steps
# A pseudo-time step whose Newton needs more fresh Jacobians is rejected (sigma raised): with
# sigma below the negative curvature of the state it leaves, the step problem is not convex and
# Newton fails whatever it is given; at the solver's fail-fast limit of 5 each such rejection
# cost 5-6 LUs, about half of a snap's (measured: README "Speed: the actuator scene").
STEP_JACOBIANS = 3


@dataclass
class RelaxationSettings:
    """Pseudo-time relaxation of a snap (``[snap]`` keys).

    Attributes:
        max_move: Largest displacement increment of one pseudo-time step (mm, max norm).
        initial_shift: First sigma (MPa/mm^2 = N/mm^4 with unit density).
        min_shift: sigma never drops below this (0: no bound). The step problem
            Pi + sigma/2 |u - u_k|_D^2 is convex only for sigma above the most negative
            curvature of Pi, so a bound keeps Newton in its basin at the price of more steps.
        max_steps: Pseudo-time steps before the snap is declared lost.
        landing_move: A static solve is tried once a step moved less than this x max_move.
        perturbation: At a bifurcation, the kick along the critical mode (mm, max norm); also
            the first escape kick from a saddle (doubled at each further escape).
        fold_kick: At a limit point, the kick along the branch's last secant (mm, max norm).
        fold_overshoot: At a limit point, the flow starts at this fraction of the leg's
            largest step past the fold (not past the leg's end), where it leaves the fold's
            neighbourhood sooner, and goes on at the snap's own setting (2 ``min_step`` past
            the fold) once it has left (``relax``'s ``release``). A value that does not
            reach beyond 2 ``min_step`` (0 among them): all of the flow at the snap's setting.
        metric: ``"stiffness"``, ``"elastic"`` or ``"mass"``: the flow's metric
            (:class:`RelaxationTerm`).
        step_rtol: Relative Newton tolerance of a pseudo-time step (its state is transient:
            only the landing is solved to the scene's tolerances). 1e-3 (1e-6 until session
            23): the same landings on the runs compared, 12-22 % fewer Newton iterations
            (README "Speed"); a flow that lands above its fold is run again from the fold
            without a kick (``workbench.device_cycle``; session 24's map).
        momentum: Heavy-ball factor mu: each step is centred on u_k + mu (u_k - u_{k-1})
            (backward Euler of a damped second-order flow; 0: the plain gradient flow). The
            motion carries the state through the flat energy of a fold's neighbourhood.
    """

    max_move: float = 0.25
    initial_shift: float = 1e-2
    min_shift: float = 0.0
    max_steps: int = 200
    landing_move: float = 0.05
    perturbation: float = 0.02
    fold_kick: float = 0.1
    fold_overshoot: float = 0.1
    momentum: float = 0.8
    step_rtol: float = 1e-3
    metric: str = "stiffness"

    @classmethod
    def from_dict(cls, d: dict, name: str = "snap") -> RelaxationSettings:
        keys = [f.name for f in fields(cls)]
        check_keys(name, d, keys)

        get = partial(given_or_default, d, cls)

        return cls(
            max_move=check_range(f"{name}.max_move", get("max_move"), 0, 10, low_open=True),
            initial_shift=check_range(
                f"{name}.initial_shift",
                get("initial_shift"),
                0,
                STUCK_SHIFT,
                low_open=True,
                high_open=True,
            ),
            min_shift=check_range(
                f"{name}.min_shift", get("min_shift"), 0, STUCK_SHIFT, high_open=True
            ),
            max_steps=int(check_range(f"{name}.max_steps", get("max_steps"), 1, 100000)),
            landing_move=check_range(
                f"{name}.landing_move", get("landing_move"), 0, 1, low_open=True
            ),
            perturbation=check_range(
                f"{name}.perturbation", get("perturbation"), 0, 10, low_open=True
            ),
            fold_kick=check_range(f"{name}.fold_kick", get("fold_kick"), 0, 10, low_open=True),
            fold_overshoot=check_range(f"{name}.fold_overshoot", get("fold_overshoot"), 0.0, 0.5),
            momentum=check_range(f"{name}.momentum", get("momentum"), 0.0, 1.0, high_open=True),
            step_rtol=check_range(f"{name}.step_rtol", get("step_rtol"), 0.0, 0.1, low_open=True),
            metric=check_choice(f"{name}.metric", get("metric"), METRICS),
        )


class RelaxationTerm:
    """The pseudo-time term sigma D (u - u_k) . v as an ``extra_residual`` of CavityProblem.

    D is the metric of the flow (``metric``): ``"stiffness"``, the initial shear stiffness
    a(w, v) = integral of 2 mu dev eps(w) : dev eps(v) dX (the region stiffness included; sigma is
    dimensionless, as a stiffness-proportional Rayleigh damping beta K_0 would be; a shell's
    is per unit area, x t, with mu t theta . theta' on its director rotation),
    ``"elastic"``, the same plus the bulk part kappa div w div v (the whole initial stiffness), or
    ``"mass"``, the unit-density mass matrix integral of w . v dX (sigma in MPa/mm^2). In the
    stiffness metric a stiff region (the tip disc) and a soft flank move on the same pseudo-time
    scale; in the mass metric a stiff, localized mode has a huge eigenvalue and forces a huge
    sigma. sigma is a ``fem.Constant`` (0 outside a snap: the static problem) and u_k a
    Function of the state's space, so a snap recompiles nothing.
    """

    symmetric_jacobian = True
    """sigma D is symmetric: with volume control the Jacobian stays symmetric (LDL^T)."""

    def __init__(self, metric: str = "stiffness"):
        self.metric = metric

    @property
    def active(self) -> bool:
        """Whether the term acts (sigma != 0): at sigma = 0 the problem is the static one."""
        return float(self.shift.value) != 0.0

    def __call__(self, ctx) -> ufl.Form:
        space = ctx.space
        mesh = space.mesh
        gdim = mesh.geometry.dim
        self.start = fem.Function(space, name="relaxation_start")
        self.shift = fem.Constant(mesh, 0.0)
        mixed = ctx.u is not ctx.state

        def displacement(e):
            return ufl.as_vector([e[i] for i in range(gdim)]) if mixed else e

        w = displacement(ctx.state) - displacement(self.start)
        v = displacement(ctx.test)
        t = ctx.thickness  # a shell: per unit area, and the director's rotation (3, 4)

        def rotation(e):
            return ufl.as_vector([e[3], e[4]])

        if self.metric == "mass":
            degree = 2 * space.ufl_element().embedded_superdegree
            dxm = ufl.Measure("dx", domain=mesh, metadata={"quadrature_degree": degree})
            # sigma M (u - u_k) . v  (unit density: M_ij = integral of phi_i . phi_j dX)
            if t is None:
                return self.shift * ufl.dot(w, v) * dxm
            # shell: t (w . v + t^2/12 theta . theta'), the rotary inertia of the section
            from workbench.shell import section_mass

            return self.shift * section_mass(ctx.state - self.start, ctx.test, t) * dxm

        def dev_strain(z):
            e = ufl.sym(ufl.grad(z))
            return e - ufl.tr(e) / gdim * ufl.Identity(gdim)

        # sigma a(u - u_k, v), a the initial shear stiffness (no bulk part: no locking) ...
        mu = ctx.material.mu
        a = 2.0 * mu * ufl.inner(dev_strain(w), dev_strain(v))
        if self.metric == "elastic":
            # ... or the whole initial elastic stiffness: + kappa div w div v, so that the
            # flow cannot move along volume-changing modes the solid pressure leaves free.
            a = a + ctx.material.kappa * ufl.div(w) * ufl.div(v)
        if t is not None:  # shell: t (membrane part + mu theta . theta', a shear stiffness)
            wr, vr = rotation(ctx.state) - rotation(self.start), rotation(ctx.test)
            a = t * (a + mu * ufl.dot(wr, vr))
        return self.shift * a * ctx.dx


@dataclass
class RelaxResult:
    """How a snap relaxed.

    Attributes:
        landed: A stable equilibrium was reached (the problem is there); else the problem is
            back at the state the snap started from.
        steps: Pseudo-time steps taken (accepted and rejected).
        jacobians: Fresh Jacobians (LU factorisations) used.
        wall_time: Seconds.
        travel: Largest displacement change between start and landing (mm).
        message: Why it did not land, if it did not.
    """

    landed: bool
    steps: int
    jacobians: int
    wall_time: float
    travel: float = 0.0
    message: str = ""


def device_energy(problem, device: str, dead_volume: float = 0.0, p_atm: float = 0.0) -> float:
    """Pi of the whole device at the current state (mJ); its stationary points are equilibria.

    Volume control: U (the volume is held). Pressure control: U - p V. Gas control: U plus the
    isothermal gas's free energy -m ln(V + V_dead) + p_atm V at the current gas amount m.
    """
    energy = problem.strain_energy()
    volume, pressure = problem.cavity_volume(), problem.cavity_pressure()
    if device == "pressure":
        return energy - pressure * volume
    if device == "gas":
        m = float(problem.control.target)
        return energy - m * math.log(volume + dead_volume) + p_atm * volume
    return energy


MAX_ESCAPES = 4


def _downhill(problem, x: np.ndarray, kick: np.ndarray, energy: Callable[[], float]):
    """``x + kick`` or ``x - kick``, whichever has the lower device energy (collective)."""
    sides = []
    for sign in (1.0, -1.0):
        y = x.copy()
        y[: len(kick)] += sign * kick
        problem.set_state(y)
        sides.append((energy(), sign, y))
    return min(sides, key=lambda side: (side[0], -side[1]))[2]


def _newton_story(result) -> str:
    """Why a solve failed, with its residual history (first, smallest, last |F|)."""
    h = result.extra.get("history") or [math.nan]
    updates = " ".join(f"{x:.2g}" for x in result.extra.get("updates", []))
    return (
        f"Newton: {result.reason}, {result.iterations} its, "
        f"{result.extra.get('jacobians', '-')} LUs, |F| {h[0]:.3g} -> min {min(h):.3g}, "
        f"last {h[-1]:.3g}, |du| [{updates}]"
    )


def _localisation(problem, x_start: np.ndarray, x: np.ndarray) -> str:
    """Where the flow moved the shell most from ``x_start`` to ``x``, how concentrated (collective).

    A flow stuck in a mesh-scale instability moves a few elements only: the share of the
    displacement dofs that moved by more than half the largest move says so.
    """
    from workbench.mirror import owned_dof_coordinates

    coords, kind = owned_dof_coordinates(problem)
    n = problem.system.n_owned
    change = np.abs(x[:n] - x_start[:n]) * (kind < 3)
    local = (float(change.max()), coords[int(np.argmax(change))]) if n else (0.0, None)
    largest, where = max(problem.comm.allgather(local), key=lambda item: item[0])
    moved = problem.comm.allreduce(int(np.sum(change > 0.5 * largest)))
    total = problem.comm.allreduce(int(np.sum(kind < 3)))
    if where is None or largest == 0.0:
        return "the flow did not move the shell"
    verdict = (
        "localised: a mesh-scale instability, which a finer mesh may pass"
        if moved < 0.01 * total
        else "a broad motion that does not settle"
    )
    return (
        f"largest move {largest:.3g} mm at ({where[0]:.2f}, {where[1]:.2f}, {where[2]:.2f}) mm, "
        f"{moved} of {total} displacement dofs moved more than half of it ({verdict})"
    )


def relax(
    problem,
    term: RelaxationTerm,
    settings: RelaxationSettings,
    device: str,
    is_stable: Callable[[], bool],
    energy: Callable[[], float],
    kick: np.ndarray | None = None,
    abort: Callable[[], str | None] | None = None,
    escape: Callable[[float], np.ndarray | None] | None = None,
    release: Callable[[], None] | None = None,
) -> RelaxResult:
    """Carry the problem from its current (non-equilibrium or unstable) state to a stable one.

    Args:
        problem: The :class:`workbench.problem.CavityProblem`, built with ``term`` as its
            extra residual, its control set to the device at the snap's setting (or, with
            ``release``, at the setting the flow starts from).
        term: The relaxation term of ``problem``.
        settings: Step control.
        device: Name of the device (for the log).
        is_stable: Collective: True if the current equilibrium is stable under the device.
        energy: Collective: the device's energy Pi at the current state.
        kick: Added to the field part of the state first (a bifurcation's critical mode).
        abort: Collective, after every accepted step: a message ends the relaxation there
            (e.g. the cavity inflating without bound under pressure control).
        escape: Collective: the current state's most unstable mode scaled to the given
            amplitude (mm). Where the flow comes to rest on an unstable equilibrium (a saddle:
            a kick along a direction that does not grow, or the flow's steps turning into
            Newton's method next to it), the state is kicked along that mode, on the side of
            lower Pi, with twice the amplitude each time (at most :data:`MAX_ESCAPES` times).
        release: Collective: sets the device back to the snap's own setting, where the flow
            was started past it (a limit point's escape, ``fold_overshoot``). Called once, as
            soon as the flow has moved the shell by more than ``max_move`` from its start, or
            before a landing is tried, or at the end: the landing is then the one at the
            snap's setting, only the slow escape from the fold ran past it.
    """
    comm = problem.comm
    system = problem.system
    t0 = time.perf_counter()
    lu0 = system.timings.jacobians
    x_start = problem.get_state()
    x = x_start.copy()
    if kick is not None:
        x = _downhill(problem, x, kick, energy)
    problem.set_state(x)
    # Backward Euler with sigma below the negative curvature |lambda| of a saddle's unstable
    # mode jumps onto the saddle (Newton's method converges to the nearest equilibrium):
    # after the flow came to rest on one, sigma stays above a floor that grows with each
    # escape and does not decay.
    escapes, escape_floor = 0, 0.0
    sigma = max(settings.initial_shift, settings.min_shift)
    # Below the most negative eigenvalue of K (M metric) the step problem is not convex and
    # Newton fails or finds a saddle: the sigma a failed step is retried at (3x the failed
    # one) becomes the floor, which decays by 0.9 per accepted step.
    floor = 0.0
    steps, since_try = 0, 0
    message = "no stable equilibrium within the step limit"
    landed = False
    # The first step also brings the state onto the device's new setting (work done by the
    # device), so the descent test starts with the second.
    pi_k = math.inf
    velocity = None  # u_k - u_{k-1} of the last accepted step (full local array)
    rejected_in_row = 0
    snes = problem.system.snes
    tolerances = snes.getTolerances()

    def step_tolerances(loose: bool) -> None:
        rtol, atol, stol, max_it = tolerances
        snes.setTolerances(rtol=max(rtol, settings.step_rtol) if loose else rtol, atol=atol)

    def back_at_snap(why: str | None) -> None:
        """The device back at the snap's setting (``release``), once; Pi changes with it."""
        nonlocal release, pi_k
        if release is not None:
            if why is not None:
                info(comm, f"    {why}: the device back at the snap's setting")
            release()
            release, pi_k = None, math.inf

    n_local = len(problem.state.x.array)
    recent = deque([x.copy()], maxlen=RECENT_STEPS)  # the last accepted states (diagnosis)
    # Plain chord iterations in the flow: its steps are solved to step_rtol only, so where they
    # stop depends on the iterates, and with Anderson-mixed ones the first loading snap of map
    # point (s, t) = (0.75, 0.25) did not land (stuck at sigma = 187; it lands without them).
    anderson_depth, system.anderson_depth = system.anderson_depth, 0
    try:
        for steps in range(1, settings.max_steps + 1):
            x_k = problem.get_state()
            local_k = problem.state.x.array.copy()
            centre = local_k
            if velocity is not None:
                # The inertial drift mu (u_k - u_{k-1}), at most max_move: beyond that it is no
                # longer the flow's prediction but a ballistic coast that sigma cannot brake.
                drift = settings.momentum * velocity
                size = problem.max_displacement(drift)
                if size > settings.max_move:
                    drift *= settings.max_move / size
                centre = local_k + drift
            term.start.x.array[:] = centre
            term.shift.value = sigma
            step_tolerances(True)
            if velocity is not None:  # Newton starts from the centre (the motion's prediction)
                guess = x_k.copy()
                n = problem.system.n_owned
                guess[:n] = centre[:n]
                problem.set_state(guess)
            problem.invalidate()
            budget = system.max_jacobians
            if system.reuse_ratio > 0.0:  # (plain Newton: a Jacobian per iteration, no tightening)
                system.max_jacobians = min(budget or STEP_JACOBIANS, STEP_JACOBIANS)
            try:
                result = problem.solve()
            finally:
                system.max_jacobians = budget
            ok = bool(comm.allreduce(int(result.converged), op=MPI.MIN))
            pi_new = energy() if ok else math.inf
            # Minimizing movement: Pi(u_{k+1}) + sigma/2 |du|_M^2 <= Pi(u_k); a rise (beyond
            # round-off) means Newton found a saddle of the step problem.
            descent = velocity is not None or pi_new <= pi_k + 1e-12 * max(1.0, abs(pi_k))
            if not ok or not descent:
                info(
                    comm,
                    f"    pseudo-time step {steps} rejected: sigma = {sigma:.3g}, "
                    + (f"Pi rose by {pi_new - pi_k:.3g} mJ" if ok else _newton_story(result)),
                )
                problem.set_state(x_k)
                # Retried at 3 sigma, the floor from then on (decaying): leaving a fold, the
                # negative curvature the flow must stay above grew by ~1.8x per step, so a floor
                # of 2 sigma let every other step fail (3 LUs each; README "Speed").
                sigma *= 3.0
                floor = max(floor, sigma)
                rejected_in_row += 1
                if rejected_in_row > 1:
                    # The motion is kept over one rejection (sigma was too small for the step, the
                    # direction was right: escaping a fold, the negative curvature grows as the
                    # shell moves and every other step is rejected); two in a row start it afresh.
                    velocity = None
                if sigma > STUCK_SHIFT:
                    message = f"the pseudo-time step failed up to sigma = {sigma:.3g} (stuck); " + (
                        f"over its last {len(recent) - 1} accepted steps the flow's "
                        + _localisation(problem, recent[0], x_k)
                        if len(recent) > 1
                        else "no step was accepted"
                    )
                    break
                continue
            move = problem.max_displacement_change(problem.get_state(), x_k)
            # The force-driven part of the move (from the centre): what sigma controls.
            x_centre = x_k.copy()
            x_centre[: problem.system.n_owned] = centre[: problem.system.n_owned]
            pushed = problem.max_displacement_change(problem.get_state(), x_centre)
            info(
                comm,
                f"    pseudo-time step {steps}: sigma = {sigma:.3g}, move {move:.3g} mm "
                f"(pushed {pushed:.3g}), "
                f"Pi {pi_new:.6g} mJ, {result.iterations} its, "
                f"{result.extra.get('jacobians', '-')} LUs",
            )
            pi_k = pi_new
            rejected_in_row = 0
            velocity = problem.state.x.array[:n_local] - local_k
            recent.append(problem.get_state())
            left = problem.max_displacement_change(problem.get_state(), x_start) > settings.max_move
            if left:
                # Out of the fold's neighbourhood: the rest of the flow (which basin it reaches)
                # at the snap's own setting.
                back_at_snap("escaped")
            stop = abort() if abort is not None else None
            if stop:
                message = stop
                break
            # sigma follows the motion (~max_move per step while the shell travels), not below
            # the floor, which decays so that a stiffening landing basin is felt.
            floor *= 0.9
            sigma = max(
                settings.min_shift,
                floor,
                escape_floor,
                sigma * min(4.0, max(0.5, pushed / settings.max_move)),
            )
            since_try += 1
            # Try to land once the flow slows down after it has left the start (or late).
            slow = move < settings.landing_move * settings.max_move
            resting = move < 1e-3 * settings.landing_move * settings.max_move
            if slow and since_try >= 2 and (left or resting or steps >= 30):
                since_try = 0
                back_at_snap("resting")  # land at the snap's own setting
                x_flow = problem.get_state()
                term.shift.value = 0.0
                step_tolerances(False)
                problem.invalidate()
                result = problem.solve()
                ok = bool(comm.allreduce(int(result.converged), op=MPI.MIN))
                if ok and (
                    problem.max_displacement_change(problem.get_state(), x_flow) < settings.max_move
                ):
                    if is_stable():
                        landed = True
                        break
                    if escape is not None and escapes < MAX_ESCAPES:
                        # At rest on a saddle: leave it along its most unstable mode.
                        amplitude = settings.perturbation * 2.0**escapes
                        mode = escape(amplitude)
                        escape_floor = settings.initial_shift * 3.0**escapes
                        escapes += 1
                        if mode is not None:
                            info(
                                comm,
                                f"    on an unstable equilibrium: kicked {amplitude:.3g} mm along "
                                f"its most unstable mode, sigma >= {escape_floor:.3g} from here",
                            )
                            problem.set_state(_downhill(problem, problem.get_state(), mode, energy))
                            sigma, floor, velocity, pi_k = escape_floor, 0.0, None, math.inf
                            continue
                problem.set_state(x_flow)
    finally:
        back_at_snap(None)  # whatever happened
        system.anderson_depth = anderson_depth
    term.shift.value = 0.0
    step_tolerances(False)
    problem.invalidate()
    wall = time.perf_counter() - t0
    jacobians = system.timings.jacobians - lu0
    if not landed:
        problem.set_state(x_start)
        info(comm, f"  {device} snap: not landed after {steps} pseudo-time steps ({message})")
        return RelaxResult(False, steps, jacobians, wall, message=message)
    travel = problem.max_displacement_change(problem.get_state(), x_start)
    return RelaxResult(True, steps, jacobians, wall, travel)
