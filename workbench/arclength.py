r"""Pseudo-arc-length path following on (u, p): passes pressure and volume limit points.

The device equation g(V, p) = 0 of the bordered system is replaced by a hyperplane through a
predicted state, orthogonal to the path tangent t (Keller's pseudo-arc-length, "Riks on (u, p)"):

    g = \sum_i w_i t_i (x_i - \hat x_i) + w_p t_p (p - \hat p) = 0,   \hat x = x_k + ds t.

The metric weights make u (mm) and p (MPa) comparable: w_i = 1 / (N U^2) on displacement dofs
(RMS displacement in units of U), 0 on Dirichlet and solid-pressure dofs, w_p = 1 / P^2. The
tangent is the secant of the last two states, so its orientation carries the path through folds
in V and in p alike; a pseudo-arc-length on (V, p) alone would not pass the dome's fold, where
u changes while V and p barely move. The row [w t_u^T, w_p t_p] is one dense border row, like the
volume constraint's.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from mpi4py import MPI

from workbench import MBAR
from workbench.cavity import VolumeControl
from workbench.log import info, progress
from workbench.stepping import PathPoint, PathResult, is_easy

# Below this many minimum steps a regained mode is accepted (a genuine restabilisation).
BRANCH_JUMP_MIN_STEPS = 8


@dataclass
class HyperplaneControl:
    """The arc-length equation as a cavity device (see module docstring).

    Attributes:
        weights: Metric weights of this rank's owned field dofs.
        weight_p: Metric weight of the pressure.
        tangent: Owned field part of the unit tangent.
        tangent_p: Pressure part of the unit tangent.
        center: Owned field part of the predicted state.
        center_p: Pressure of the predicted state.
        target: Arc length of the step (for logs and path records).
    """

    weights: np.ndarray
    weight_p: float
    tangent: np.ndarray
    tangent_p: float
    center: np.ndarray
    center_p: float
    target: float = 0.0
    name: str = "arclength"
    hyperplane: bool = True

    def residual_state(self, field: np.ndarray, pressure: float, comm: MPI.Comm) -> float:
        local = float(np.dot(self.weights * self.tangent, field - self.center))
        return comm.allreduce(local, op=MPI.SUM) + self.weight_p * self.tangent_p * (
            pressure - self.center_p
        )

    def row(self) -> np.ndarray:
        return self.weights * self.tangent

    def corner(self) -> float:
        return self.weight_p * self.tangent_p


@dataclass
class ArcLengthSettings:
    """Step control of the arc length (dimensionless, in the scaled metric).

    Attributes:
        initial_step: First arc-length step (1 = one initial-step length).
        max_step: Largest step.
        min_step: Smallest step before the path is declared lost.
        growth: Multiplier after an easy step.
        cut: Multiplier after a failed step.
        easy_iterations: An easy step converged in at most this many iterations.
        easy_jacobians: With Jacobian reuse (chord iterations cost little), an easy step
            needed at most this many fresh Jacobians instead.
        max_turn: A converged step whose chord turns by more than this (degrees) from the
            previous tangent is rejected and cut (a jump to another branch or backwards).
        max_steps: Hard limit on the number of steps.
    """

    initial_step: float = 1.0
    max_step: float = 8.0
    min_step: float = 1e-3
    growth: float = 1.5
    cut: float = 0.5
    easy_iterations: int = 4
    easy_jacobians: int = 2
    max_turn: float = 60.0
    max_steps: int = 400


class ArcLengthFollower:
    """Trace the equilibrium path of a :class:`workbench.problem.CavityProblem` by arc length.

    Args:
        problem: The problem, at an equilibrium (any device).
        length_scale: U (mm): displacements are measured in RMS units of U.
        settings: Step control.
        on_point: Called after every converged state with ``(problem, point)``.
        show_progress: One bar on rank 0 (progress in the stop quantity).
        branching: A :class:`workbench.branching.BranchSwitcher`: count unstable modes at every
            state and switch onto the bifurcated branch where one is lost while V goes on.
    """

    def __init__(
        self,
        problem,
        length_scale: float,
        settings: ArcLengthSettings | None = None,
        on_point: Callable | None = None,
        show_progress: bool = True,
        branching=None,
    ):
        self.problem = problem
        self.comm = problem.comm
        self.settings = settings or ArcLengthSettings()
        self.on_point = on_point
        self.show_progress = show_progress
        self.branching = branching
        self._pending_count: int | None = None  # inertia count of the state being recorded
        system = problem.system
        n = system.n_owned
        mask = np.zeros(n)
        mask[problem.displacement_dofs_owned] = 1.0
        mask[system.bc_owned] = 0.0
        count = self.comm.allreduce(int(mask.sum()), op=MPI.SUM)
        self.weights = mask / (count * length_scale**2)
        self.weight_p = 1.0  # set from the first step
        self.n = n

    def _field(self, x: np.ndarray) -> np.ndarray:
        return x[: self.n]

    def _pressure(self, x: np.ndarray) -> float:
        return self.problem.system.multiplier_from_array(x)

    def _norm(self, dfield: np.ndarray, dp: float) -> float:
        local = float(np.dot(self.weights, dfield * dfield))
        return float(np.sqrt(self.comm.allreduce(local, op=MPI.SUM) + self.weight_p * dp * dp))

    def _quadratic_guess(self, states, lengths, step: float, control) -> np.ndarray:
        """Initial guess: the parabola through the last three states, one step ahead.

        With chord parameters 0, h1, h1 + h2 of the states and s = h1 + h2 + step, the Lagrange
        extrapolation x(s) = sum_i l_i(s) x_i, moved along the unit tangent onto the step's
        hyperplane (its residual <t, x - c>_W falls by exactly that amount). The hyperplane is
        the one of the linear predictor, so the state it converges to is the same: only Newton
        starts closer (the path curves, the secant does not).
        """
        (x0, x1, x2), (h1, h2) = states, lengths
        s1, s2, s3 = h1, h1 + h2, h1 + h2 + step
        l0 = (s3 - s1) * (s3 - s2) / (s1 * s2)
        l1 = -s3 * (s3 - s2) / (s1 * (s2 - s1))
        l2 = s3 * (s3 - s1) / (s2 * (s2 - s1))
        guess = l0 * x0 + l1 * x1 + l2 * x2
        n = self.n
        g = control.residual_state(guess[:n], self._pressure(guess), self.comm)
        guess[:n] -= g * control.tangent
        p = self._pressure(guess) - g * control.tangent_p
        self.problem.system.set_multiplier_in_array(guess, p)
        return guess

    def solve_step(self, x_prev, tangent, step: float, arc: float, history=None):
        """One pseudo-arc-length step of length ``step`` from ``x_prev`` along ``tangent``.

        Args:
            x_prev: The state the step starts from (bordered vector, this rank's part).
            tangent: ``(field part, pressure part)`` of the unit tangent (W-metric).
            step: Arc length of the step.
            arc: Arc length at ``x_prev``.
            history: ``(states, lengths)`` of the last states for the quadratic predictor.

        Returns:
            ``(converged, result)``; the problem is at the new state if converged, else back at
            ``x_prev``.
        """
        pb = self.problem
        center = self._field(x_prev) + step * tangent[0]
        center_p = self._pressure(x_prev) + step * tangent[1]
        control = HyperplaneControl(
            self.weights, self.weight_p, tangent[0], tangent[1], center, center_p, arc + step
        )
        pb.control = control
        if history is not None and len(history[0]) == 3:
            guess = self._quadratic_guess(*history, step, control)
        else:
            guess = x_prev.copy()
            guess[: self.n] = center
            pb.system.set_multiplier_in_array(guess, center_p)
        pb.set_state(guess)
        result = pb.solve()
        ok = bool(self.comm.allreduce(int(result.converged), op=MPI.MIN))
        if not ok:
            pb.set_state(x_prev)
        return ok, result

    def _switch_branch(self, path, x_prev, tangent, step, arc, count_prev):
        """Locate a bifurcation found by the last step and record the states onto the new branch.

        Returns ``(x_last, tangent, arc, count, states, lengths)`` to continue from.
        """
        t0 = time.perf_counter()
        recorded, event = self.branching.switch(self, x_prev, tangent, step, arc, count_prev)
        path.events.append(event)
        xs = [x_prev]
        for x, h, count in recorded:
            self.problem.set_state(x)
            arc += h
            self._pending_count = count
            self._record(path, 0, time.perf_counter() - t0, arc)
            xs.append(x)
        x_last, x_before = xs[-1], xs[-2]
        d_field = self._field(x_last) - self._field(x_before)
        d_p = self._pressure(x_last) - self._pressure(x_before)
        length = self._norm(d_field, d_p)
        v, p = self.problem.cavity_volume(), self.problem.cavity_pressure()
        if event.get("switched"):
            info(
                self.comm,
                f"  bifurcation under volume control ({event['modes_lost']} mode(s) lost, "
                f"eigenvalue {event['eigenvalue']:.3g}) located at V = {event['volume']:.6g} "
                f"mm^3, p = {event['pressure'] / MBAR:.3f} mbar; switched along the critical "
                f"mode (arc {event['amplitude']:.3g}): V = {v:.6g} mm^3, p = {p / MBAR:.3f} mbar",
            )
        elif event["type"] == "limit point":
            info(
                self.comm,
                f"  limit point inside the step at V = {event['volume']:.6g} mm^3 (the lost "
                f"mode runs along the path: cos = {event['mode_along_path']:.2f}); no switch",
            )
        else:
            info(
                self.comm,
                f"  bifurcation under volume control at V = {event['volume']:.6g} mm^3, "
                f"p = {event['pressure'] / MBAR:.3f} mbar: not switched ({event['reason']}); the "
                "fundamental branch is followed on",
            )
        tangent = (d_field / length, d_p / length)
        return x_last, tangent, arc, recorded[-1][2], [x_before, x_last], [length]

    def _record(self, path: PathResult, its: int, wall: float, arc: float) -> PathPoint:
        pb = self.problem
        point = PathPoint(
            control=arc,
            volume=pb.cavity_volume(),
            pressure=pb.cavity_pressure(),
            iterations=its,
            wall_time=wall,
            requested=False,
            device="arclength",
            negative_pivots=self._pending_count,
        )
        self._pending_count = None
        path.points.append(point)
        if self.on_point is not None:
            self.on_point(pb, point)
        return point

    def trace(
        self,
        first_volume_step: float,
        stop: Callable[[PathPoint], bool],
        path: PathResult | None = None,
        progress_total: float | None = None,
        progress_value: Callable[[PathPoint], float] | None = None,
        abort: Callable[[PathPoint], str | None] | None = None,
    ) -> PathResult:
        """Follow the path from the current equilibrium until ``stop(point)`` is True.

        Args:
            first_volume_step: Volume increment (mm^3, signed) of a first volume-controlled step
                that fixes the initial direction and the pressure scale.
            stop: Ends the trace (status ``complete``) when it returns True for a new point.
            abort: Ends the trace (status ``stopped``, with the returned message) when it returns
                a message for a new point.
            path: Append to this path.
            progress_total: Size of the progress bar.
            progress_value: Position of a point on the progress bar.
        """
        pb, s = self.problem, self.settings
        path = path or PathResult()
        device = pb.control
        x0 = pb.get_state()
        v0 = pb.cavity_volume()
        p0 = pb.cavity_pressure()
        # First step under volume control: direction and pressure scale.
        pb.control = VolumeControl(target=v0 + first_volume_step)
        t0 = time.perf_counter()
        result = pb.solve()
        if not self.comm.allreduce(int(result.converged), op=MPI.MIN):
            pb.control = device
            pb.set_state(x0)
            path.status = "stopped"
            path.message = f"arc length: first volume step failed ({result.reason})"
            return path
        x1 = pb.get_state()
        point = self._record(path, result.iterations, time.perf_counter() - t0, 0.0)
        dfield = self._field(x1) - self._field(x0)
        dp = pb.cavity_pressure() - p0
        u_part = self._norm(dfield, 0.0)
        self.weight_p = (u_part / dp) ** 2 if dp != 0 else 1.0  # balanced first step
        first = self._norm(dfield, dp)
        tangent = (dfield / first, dp / first)
        step = s.initial_step * first
        max_step, min_step = s.max_step * first, s.min_step * first
        arc = first
        x_prev = x1
        # The last three states and the two chord lengths between them (quadratic predictor).
        states, lengths = [x0, x1], [first]
        bar = progress(self.comm, progress_total or 1.0, "arc length", self.show_progress)
        last_bar = progress_value(point) if progress_value else 0.0
        if self.branching is not None:  # for the bifurcation test: count and volume direction
            count_prev, v_prev = self.branching.count(), pb.cavity_volume()
            dv_prev = v_prev - v0
        for _ in range(s.max_steps):
            if stop(point):
                path.status = "complete"
                break
            message = abort(point) if abort is not None else None
            if message:
                path.status, path.message = "stopped", message
                info(self.comm, message)
                break
            t0 = time.perf_counter()
            ok, result = self.solve_step(x_prev, tangent, step, arc, (states, lengths))
            reason = result.reason
            if ok:
                x_new = pb.get_state()
                d_field = self._field(x_new) - self._field(x_prev)
                d_p = self._pressure(x_new) - self._pressure(x_prev)
                length = self._norm(d_field, d_p)
                # The hyperplane fixes the chord's component along the previous tangent to ds,
                # so cos(turn) = ds / |chord|_W. A larger turn than max_turn means the step
                # jumped to another solution of the hyperplane (a crossing branch, or the path
                # behind a cusp, which the trace would then retrace): cut the step instead.
                if length * math.cos(math.radians(s.max_turn)) > step:
                    ok = False
                    turn = math.degrees(math.acos(min(1.0, step / length)))
                    reason = f"turn of {turn:.0f} deg > {s.max_turn:g}"
                    pb.set_state(x_prev)
            if not ok:
                step *= s.cut
                info(
                    self.comm,
                    f"  arc step failed ({reason}, {result.iterations} its, "
                    f"{result.extra.get('jacobians', '-')} LUs); ds -> {step / first:.3g}",
                )
                if step < min_step:
                    path.status = "stopped"
                    path.message = (
                        f"arc length lost the path at V = {pb.cavity_volume():.6g} mm^3, "
                        f"p = {pb.cavity_pressure():.6g} MPa: the step failed ({reason}) "
                        f"down to the minimum step"
                    )
                    info(self.comm, path.message)
                    break
                continue
            if self.branching is not None:
                count = self.branching.count()
                v_new = pb.cavity_volume()
                if (
                    count < count_prev
                    and dv_prev * (v_new - v_prev) > 0.0
                    and step > BRANCH_JUMP_MIN_STEPS * min_step
                ):
                    # A mode regained while V keeps its direction (no volume fold): the step
                    # has jumped onto a neighbouring, more stable branch (measured: from the
                    # unstable branch after the volume maximum back onto the loading branch,
                    # which lies close to it in (u, p)). Cut the step instead; a fold inside
                    # the step is resolved by the smaller steps.
                    pb.set_state(x_prev)
                    step *= s.cut
                    info(
                        self.comm,
                        f"  arc step rejected: {count_prev - count} mode(s) regained without a "
                        f"volume fold (a jump to another branch); ds -> {step / first:.3g}",
                    )
                    continue
                if self.branching.is_bifurcation(count_prev, count, dv_prev, v_new - v_prev):
                    x_prev, tangent, arc, count_prev, states, lengths = self._switch_branch(
                        path, x_prev, tangent, step, arc, count_prev
                    )
                    point = path.points[-1]
                    v_now = pb.cavity_volume()
                    dv_prev, v_prev = v_now - v_prev, v_now
                    continue
                self._pending_count = count
                dv_prev, v_prev, count_prev = v_new - v_prev, v_new, count
            arc += step
            point = self._record(path, result.iterations, time.perf_counter() - t0, arc)
            tangent = (d_field / length, d_p / length)
            x_prev = x_new
            states, lengths = [*states[-2:], x_new], [*lengths[-1:], length]
            if is_easy(pb.system, result, s.easy_iterations, s.easy_jacobians):
                step = min(max_step, step * s.growth)
            if progress_value:
                value = progress_value(point)
                bar.update(value - last_bar)
                last_bar = value
        else:
            path.status = "stopped"
            path.message = f"arc length: no stop after {s.max_steps} steps"
        bar.close()
        pb.control = device
        return path
