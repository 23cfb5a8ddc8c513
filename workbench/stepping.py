"""Load stepping in the control parameter of the cavity's device.

Between requested control values the stepper takes sub-steps: the initial guess of each solve is
extrapolated from the last converged states in the control parameter, a cubic Hermite through the
last two with their tangents dx/dc where the caller provides them (``tangent``), else a polynomial
(secant, then quadratic) through the last three; a failed solve is retried from the last converged
state with half the step; easy steps (few Newton iterations) let the step grow again, never past the
next requested value. When the step falls below ``min_step`` the path cannot be continued with this
device: for pressure control that is a pressure limit point (the structure snaps); for gas control
the gas is bridged across the jump (the cavity is carried to the far equilibrium with the same
amount of gas, through volume-controlled states), and the path goes on. Every stop has a message,
never a NaN or a traceback.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from mpi4py import MPI

from workbench.cavity import GasControl, VolumeControl
from workbench.log import info, progress


@dataclass
class StepSettings:
    """Step-size control (control-parameter units: mm^3, MPa or mJ).

    Attributes:
        max_step: Largest sub-step (default: the spacing of the requested values).
        min_step: Smallest sub-step before the path is declared blocked.
        growth: Step multiplier after an easy step.
        cut: Step multiplier after a failed step.
        easy_iterations: A step that converged in at most this many iterations is easy.
        easy_jacobians: With Jacobian reuse (a chord iteration costs ~1/15 of a Newton one),
            a step that needed at most this many fresh Jacobians is easy instead.
        extrapolation_order: 0 (previous state), 1 (secant) or 2 (quadratic) predictor.
        jump_guard: If set, a converged step whose Newton correction moved the displacement
            by more than this x the predictor's own move and more than ``jump_floor`` (max
            norm) is treated as failed: Newton jumped to another branch instead of following
            this one (past a limit point of the device, for example).
        jump_floor: Smallest correction (mm) the guard rejects.
        bridge_gas: At a gas-control limit point, carry the cavity to the far equilibrium with
            the same gas amount through volume-controlled states (else stop there).
        fold_guard: Approach the device's limit points by prediction instead of by failed
            steps: the control c as a quadratic in the path's arc length s (the displacement
            travelled, max norm), fitted to the last two states' rates |dc/ds| if their
            tangents are known (:func:`predict_fold_from_rates`), else through the last three
            states (:func:`predict_fold`), has its extremum, the fold, at c*; a step goes at most
            ``fold_approach`` of the way to c*, its predictor is extrapolated in s (smooth through a
            fold, unlike the state in c), and once c* is within ``min_step`` one step across it
            decides: if it fails, the path stops at the fold (a limit point), if it converges, the
            estimate was wrong.
        fold_approach: Fraction of the distance to the predicted fold a step may cover.
    """

    max_step: float | None = None
    min_step: float | None = None
    growth: float = 1.5
    cut: float = 0.5
    easy_iterations: int = 4
    easy_jacobians: int = 2
    extrapolation_order: int = 2
    jump_guard: float | None = None
    jump_floor: float = 0.05
    bridge_gas: bool = True
    fold_guard: bool = False
    fold_approach: float = 0.5


def is_easy(system, result, easy_iterations: int, easy_jacobians: int) -> bool:
    """Whether a converged solve was easy enough for the next step to grow.

    Counted in fresh Jacobians (LU factorisations, the cost) when ``system`` reuses them,
    in Newton iterations otherwise.
    """
    if system.reuse_ratio > 0.0:
        return result.extra["jacobians"] <= easy_jacobians
    return result.iterations <= easy_iterations


@dataclass
class PathPoint:
    """One converged equilibrium state."""

    control: float
    volume: float
    pressure: float
    iterations: int
    wall_time: float
    requested: bool
    device: str
    negative_pivots: int | None = None  # of the volume-controlled Jacobian, if counted
    correction: float = math.nan  # mm, max norm: how far Newton moved from the predictor


@dataclass
class PathResult:
    """The traced path and how it ended."""

    points: list[PathPoint] = field(default_factory=list)
    status: str = "complete"
    message: str = ""
    events: list[dict] = field(default_factory=list)
    # At a stop: whether the last three states bend back towards an extremum of the control
    # (a limit point); False means Newton failed on a stretch that does not (a solver failure).
    fold_predicted: bool | None = None

    def array(self, name: str) -> np.ndarray:
        return np.array([getattr(p, name) for p in self.points])


def _extrapolate(history: list[tuple[float, np.ndarray]], c: float, order: int) -> np.ndarray:
    """Lagrange extrapolation of the state to parameter value ``c`` from the last states."""
    pts = history[-(min(order, len(history) - 1) + 1) :]
    cs = [p[0] for p in pts]
    out = np.zeros_like(pts[-1][1])
    for i, (ci, xi) in enumerate(pts):
        w = 1.0
        for j, cj in enumerate(cs):
            if j != i:
                w *= (c - cj) / (ci - cj)
        out += w * xi
    return out


def _extrapolate_with_slopes(
    history: list[tuple[float, np.ndarray]], slopes: list[np.ndarray | None], c: float
) -> np.ndarray | None:
    """Hermite extrapolation of the state to ``c`` from the last states and their tangents.

    With the tangents dx/dc at the last two states: the cubic through both states with both
    slopes; with the last one's only: the quadratic through the last two states with that
    slope; with one state: the tangent line. None without the last state's tangent.
    """
    c1, x1 = history[-1]
    t1 = slopes[-1]
    if t1 is None:
        return None
    if len(history) < 2:
        return x1 + (c - c1) * t1
    c0, x0 = history[-2]
    t0 = slopes[-2]
    h = c1 - c0
    if t0 is None:
        # x = x1 + t1 (c - c1) + q (c - c1)^2 through x0
        q = (x0 - x1 + t1 * h) / h**2
        return x1 + (c - c1) * t1 + q * (c - c1) ** 2
    tau = (c - c0) / h
    h00, h10 = 2 * tau**3 - 3 * tau**2 + 1, tau**3 - 2 * tau**2 + tau
    h01, h11 = -2 * tau**3 + 3 * tau**2, tau**3 - tau**2
    return h00 * x0 + h10 * h * t0 + h01 * x1 + h11 * h * t1


# A stop within this many minimum steps of the limit point the last states predict is that
# limit point (the fold guard steps to within one minimum step of it); farther off, Newton
# failed short of it.
FOLD_LOCATED = 10.0

# A converged step whose stored-energy change and trapezoidal int p dV differ by more than this
# fraction of the larger ended on another branch (a jump across a fold). Measured on map point
# (s, t) = (0.75, 0.15): ordinary steps 0.014 at most (0.17 over session 30's seven runs); a
# step across the narrow volume fold at V - V0 = 24.6 mm^3 (0.0007 mJ released), which
# Anderson-mixed chord iterations converge across, 0.43 (0.5 until session 31 let it through).
ENERGY_MISMATCH = 0.25


@dataclass
class FoldEstimate:
    """The device's limit point ahead, from c(s) = a (s - s_fold)^2 + c_fold near it.

    Attributes:
        control: c_fold, the control value at the predicted fold.
        arc: s_fold, its arc length.
        curvature: a (of the opposite sign to the direction of travel).
    """

    control: float
    arc: float
    curvature: float

    def arc_at(self, c: float) -> float:
        """Arc length on the near side of the fold where the control is ``c``."""
        ds = math.sqrt(max((c - self.control) / self.curvature, 0.0))
        return self.arc - ds


def predict_fold(arcs: list[float], controls: list[float]) -> FoldEstimate | None:
    """The fold ahead of the last of three states (s_i, c_i) (see ``StepSettings.fold_guard``).

    None if the path does not bend back towards an extremum of the control.
    """
    if len(arcs) < 3:
        return None
    (s0, s1, s2), (c0, c1, c2) = arcs[-3:], controls[-3:]
    if not (s0 < s1 < s2):
        return None
    slope_a, slope_b = (c1 - c0) / (s1 - s0), (c2 - c1) / (s2 - s1)
    curvature = (slope_b - slope_a) / (s2 - s0)  # a of c = a s^2 + b s + ...
    direction = math.copysign(1.0, c2 - c1)
    if curvature * direction >= 0.0 or slope_b * direction <= 0.0:
        return None  # not bending back (or already turned)
    slope_last = slope_b + curvature * (s2 - s1)  # dc/ds at s2
    arc = s2 - slope_last / (2.0 * curvature)
    if arc <= s2:
        return None
    control = c2 - slope_last**2 / (4.0 * curvature)
    return FoldEstimate(control, arc, curvature)


def predict_fold_from_rates(
    arcs: list[float], controls: list[float], rates: list[float]
) -> FoldEstimate | None:
    """The fold ahead of the last of two states from the rates |dc/ds| there (their tangents).

    Near a fold c(s) = c_f - a d (s_f - s)^2 (d the direction of travel), so q = (dc/ds)^2 =
    4 a d (c_f - c) is linear in c: the line through the two states' q gives a, c_f and s_f =
    s + sqrt(q) / (2 a). None if q does not fall towards zero ahead (not bending back).
    """
    (s0, s1), (c0, c1), (r0, r1) = arcs[-2:], controls[-2:], rates[-2:]
    if not s0 < s1 or c1 == c0:
        return None
    direction = math.copysign(1.0, c1 - c0)
    slope = (r1**2 - r0**2) / (c1 - c0)  # dq/dc = -4 a d
    a = -slope * direction / 4.0
    if a <= 0.0:
        return None
    return FoldEstimate(c1 - r1**2 / slope, s1 + r1 / (2.0 * a), -direction * a)


class PathFollower:
    """Drive a :class:`workbench.problem.CavityProblem` along a sequence of control values.

    Args:
        problem: The problem; its ``control`` is the device whose ``target`` is stepped.
        settings: Step-size control.
        on_point: Called after every converged state with ``(problem, point)`` (e.g. to save
            fields or check invariants).
        show_progress: One bar on rank 0.
        tangent: Called (collectively) after ``on_point``: the path's tangent dx/dc at the
            state just recorded, or None (e.g. from the stability probe's factorisation,
            :meth:`workbench.stability.InertiaProbe.tangent`); the predictor then uses it.
    """

    def __init__(
        self,
        problem,
        settings: StepSettings | None = None,
        on_point: Callable | None = None,
        show_progress: bool = True,
        tangent: Callable[[], np.ndarray | None] | None = None,
    ):
        self.problem = problem
        self.settings = settings or StepSettings()
        self.on_point = on_point
        self.tangent = tangent or (lambda: None)
        self.show_progress = show_progress
        self.comm = problem.comm

    def _tangent_and_rate(self) -> tuple[np.ndarray | None, float | None]:
        """The tangent dx/dc at the state just recorded and its rate |dc/ds|, or (None, None).

        |dc/ds| = 1 / |dx/dc|, s the arc length (max norm of the displacement; collective).
        """
        slope = self.tangent()
        return slope, None if slope is None else 1.0 / self.problem.max_displacement(slope)

    def _balance(self) -> tuple[float, float, float] | None:
        """Cavity volume (mm^3), pressure (MPa) and stored energy (mJ) of the current state.

        None without a jump guard (the energy check goes with it).
        """
        if self.settings.jump_guard is None:
            return None
        pb = self.problem
        return pb.cavity_volume(), pb.cavity_pressure(), pb.strain_energy()

    @staticmethod
    def _energy_mismatch(before, after) -> tuple[float, float] | None:
        """(U change, trapezoidal int p dV) of a step between two balances if they disagree.

        Along one equilibrium branch dU = p dV, so U_1 - U_0 equals the trapezoidal rule's
        0.5 (p_0 + p_1)(V_1 - V_0) up to its error, O(dV^3 p''), a small fraction of either;
        a step that ends on another branch changes U by the energy a jump between them would
        release as well. Disagreement: more than :data:`ENERGY_MISMATCH` of the larger of the
        two (and more than 1e-6 of U, round-off).
        """
        (v0, p0, u0), (v1, p1, u1) = before, after
        du, trapezoid = u1 - u0, 0.5 * (p0 + p1) * (v1 - v0)
        mismatch = abs(du - trapezoid)
        if mismatch > max(ENERGY_MISMATCH * max(abs(du), abs(trapezoid)), 1e-6 * abs(u1), 1e-15):
            return du, trapezoid
        return None

    @staticmethod
    def _fold_ahead(arcs, history, rates) -> FoldEstimate | None:
        """The device's limit point ahead: from the last two rates, else three states."""
        controls = [h[0] for h in history]
        if len(rates) >= 2 and None not in rates[-2:]:
            return predict_fold_from_rates(arcs, controls, rates)
        return predict_fold(arcs, controls)

    def _solve_at(self, control, target: float, guess: np.ndarray):
        control.target = target
        self.problem.set_state(guess)
        t0 = time.perf_counter()
        result = self.problem.solve()
        ok = bool(self.comm.allreduce(int(result.converged), op=MPI.MIN))
        return ok, result, time.perf_counter() - t0

    def _record(
        self,
        path: PathResult,
        control,
        its: int,
        wall: float,
        requested: bool,
        correction: float = math.nan,
    ) -> None:
        pb = self.problem
        point = PathPoint(
            control=float(control.target),
            volume=pb.cavity_volume(),
            pressure=pb.cavity_pressure(),
            iterations=its,
            wall_time=wall,
            requested=requested,
            device=control.name,
            correction=correction,
        )
        path.points.append(point)
        if self.on_point is not None:
            self.on_point(pb, point)

    def follow(
        self,
        targets: list[float] | np.ndarray,
        path: PathResult | None = None,
        stop_when: Callable[[], bool] | None = None,
        first_step: float | None = None,
        history: list[tuple[float, np.ndarray]] | None = None,
    ) -> PathResult:
        """Step the device's control parameter through ``targets`` (from the current state).

        The current state must be an equilibrium for the device's current ``target``.

        Args:
            targets: Requested control values, in order.
            path: Append to this path (a new one by default).
            stop_when: Checked after every converged step; True ends the path with status
                ``"stopped_by_condition"``.
            first_step: Size of the first step (default: the largest, or the first spacing).
            history: Equilibrium states (control, this rank's state array) of the same branch
                before the current one, oldest first (e.g. taken from an earlier trace): the
                predictor and the fold guard start from the last two of them.
        """
        pb, s = self.problem, self.settings
        control = pb.control
        path = path or PathResult()
        targets = [float(t) for t in targets]
        c = float(control.target)
        spacing = np.abs(np.diff([c, *targets]))
        max_step = s.max_step or float(np.max(spacing))
        min_step = s.min_step or 1e-3 * max_step
        step = min(max_step, float(spacing[0]) if len(spacing) else max_step)
        if first_step is not None:
            step = min(step, first_step)
        history = [*(history or [])[-2:], (c, pb.get_state())]
        balance = self._balance()
        slope, rate = self._tangent_and_rate()
        # dx/dc and |dc/ds| at the states (None: not known)
        slopes, rates = [None] * (len(history) - 1) + [slope], [None] * (len(history) - 1) + [rate]
        arcs = [0.0]  # arc length (mm, displacement travelled) of the states in history
        for (_, x_a), (_, x_b) in zip(history[:-1], history[1:], strict=True):
            arcs.append(arcs[-1] + pb.max_displacement_change(x_b, x_a))
        crossing = False  # the step that decides whether a predicted fold is there
        failed_at = None  # the control of the last failed step ahead (no equilibrium found)
        bar = progress(self.comm, len(targets), f"{control.name} control", self.show_progress)
        for target in targets:
            while abs(target - c) > 1e-12 * max(1.0, abs(target)):
                direction = math.copysign(1.0, target - c)
                dc = direction * min(step, abs(target - c))
                if abs(target - (c + dc)) < 0.25 * min_step:  # do not leave a sliver
                    dc = target - c
                fold = self._fold_ahead(arcs, history, rates) if s.fold_guard else None
                remaining = math.inf if fold is None else direction * (fold.control - c)
                if remaining > max_step:
                    fold = None  # none near enough to matter
                elif remaining < abs(dc):
                    crossing = remaining < min_step
                    if crossing:  # across the predicted fold: one step decides
                        dc = direction * max(2.0 * remaining, min_step)
                    else:
                        dc = direction * max(s.fold_approach * remaining, min_step)
                        # Grow back from here if the fold was not there: the predictor's
                        # history is spaced like this step.
                        step = abs(dc)
                room = math.inf if failed_at is None else direction * (failed_at - c)
                if (
                    fold is not None
                    and not crossing
                    and room > 2.0 * min_step
                    and abs(dc) > s.fold_approach * room
                ):
                    # Towards a fold, a step does not return to a control where one failed
                    # (Newton found no equilibrium there): it goes fold_approach of the way,
                    # and a failure halves that.
                    dc = direction * s.fold_approach * room
                    step = abs(dc)
                if fold is not None and not crossing and abs(dc) < remaining:
                    # Near a fold the state is smooth in s, not in c (x ~ sqrt(c_fold - c)):
                    # extrapolated in s, with the tangents dx/ds = dx/dc d |dc/ds| if known.
                    states = list(zip(arcs, (h[1] for h in history), strict=True))
                    arc = fold.arc_at(c + dc)
                    if None in rates[-2:]:
                        guess = _extrapolate(states, arc, 2)
                    else:
                        pairs = zip(rates[-2:], slopes[-2:], strict=True)
                        derivatives = [direction * r * t for r, t in pairs]
                        guess = _extrapolate_with_slopes(states[-2:], derivatives, arc)
                else:
                    guess = _extrapolate_with_slopes(history, slopes, c + dc)
                    if guess is None:
                        guess = _extrapolate(history, c + dc, s.extrapolation_order)
                ok, result, wall = self._solve_at(control, c + dc, guess)
                corrected = pb.max_displacement_change(pb.get_state(), guess) if ok else math.nan
                if ok and s.jump_guard is not None and len(history) >= 2:
                    predicted = pb.max_displacement_change(guess, history[-1][1])
                    # The pressure too (the cavity's multiplier): a jump between two stable
                    # branches near a bifurcation moves the shell little but p a lot.
                    p_prev = pb.system.multiplier_from_array(history[-1][1])
                    p_guess = pb.system.multiplier_from_array(guess)
                    dp_corrected = abs(pb.cavity_pressure() - p_guess)
                    dp_floor = 0.02 * max(abs(p_guess), abs(p_prev))
                    if corrected > max(s.jump_guard * predicted, s.jump_floor) or (
                        dp_corrected > max(s.jump_guard * abs(p_guess - p_prev), dp_floor)
                    ):
                        ok = False
                        result.reason = (
                            f"jumped: Newton moved the state {corrected:.3g} mm and p by "
                            f"{dp_corrected:.3g} MPa from the prediction (predictor: "
                            f"{predicted:.3g} mm, {abs(p_guess - p_prev):.3g} MPa)"
                        )
                after = self._balance() if ok else None  # once per converged step
                if after is not None and (missing := self._energy_mismatch(balance, after)):
                    # A predictor aimed past a fold can make Newton converge on the far
                    # branch with a correction the guard above takes for curvature
                    # (measured: 0.47 mm, 8.7 -> 10.7 mbar at the reference dome's
                    # snap-back fold); the stored energy tells: along one branch
                    # dU = p dV, across a jump U changes by the energy the jump releases.
                    ok = False
                    result.reason = (
                        f"jumped: the stored energy changed by {missing[0]:.3g} mJ, "
                        f"int p dV over the step (trapezoidal) is {missing[1]:.3g} mJ"
                    )
                if ok:
                    c += dc
                    if failed_at is not None and direction * (failed_at - c) <= 0.0:
                        failed_at = None
                    x_new = pb.get_state()
                    travelled = pb.max_displacement_change(x_new, history[-1][1])
                    arcs = [*arcs[-2:], arcs[-1] + travelled]
                    history = [*history[-2:], (c, x_new)]
                    balance = after
                    crossing = False
                    self._record(path, control, result.iterations, wall, c == target, corrected)
                    slope, rate = self._tangent_and_rate()
                    slopes, rates = [*slopes[-2:], slope], [*rates[-2:], rate]
                    if is_easy(pb.system, result, s.easy_iterations, s.easy_jacobians):
                        step = min(max_step, step * s.growth)
                    if stop_when is not None and stop_when():
                        path.status = "stopped_by_condition"
                        bar.close()
                        return path
                    continue
                pb.set_state(history[-1][1])
                failed_at = c + dc
                control.target = c
                step *= s.cut
                info(
                    self.comm,
                    f"  {control.name} step to {c + dc:.6g} failed ({result.reason}, "
                    f"{result.iterations} its); step -> {step:.3g}",
                )
                if crossing:  # no equilibrium across the predicted fold: it is there
                    step = 0.0
                    result.reason += f"; across the predicted limit point at {fold.control:.8g}"
                if step >= min_step:
                    continue
                if isinstance(control, GasControl) and s.bridge_gas:
                    self._bridge_gas_jump(path, control, c + dc)
                    c = float(control.target)
                    history, arcs, slopes, rates = [(c, pb.get_state())], [0.0], [None], [None]
                    balance = self._balance()
                    step = min_step * 10
                    continue
                path.status = "stopped"
                ahead = None
                if len(history) >= 3:  # enough states to tell whether the branch bends back
                    ahead = self._fold_ahead(arcs, history, rates)
                    path.fold_predicted = ahead is not None
                path.message = self._blocked_message(
                    path, control, c, result.reason, ahead, min_step
                )
                info(self.comm, path.message)
                bar.close()
                return path
            bar.update(1)
        bar.close()
        return path

    def _blocked_message(
        self,
        path: PathResult,
        control,
        c: float,
        reason: str,
        ahead: FoldEstimate | None,
        min_step: float,
    ) -> str:
        """Why the path stopped at control ``c``: a limit point, or Newton failing before one.

        ``ahead`` is the limit point the last states bend back towards (None: they do not, or
        too few states to tell).
        """
        p, v = self.problem.cavity_pressure(), self.problem.cavity_volume()
        slope = ""
        if len(path.points) >= 2:
            a, b = path.points[-2], path.points[-1]
            if b.pressure != a.pressure:
                dv_dp = (b.volume - a.volume) / (b.pressure - a.pressure)
                slope = f"; dV/dp over the last step = {dv_dp:.4g} mm^3/MPa"
        hint = {
            "pressure": "a pressure limit point (maximum): under pressure control the cavity snaps "
            "here. Volume control, gas control or path following can pass it.",
            "volume": "a volume limit point: under volume control the cavity snaps here. "
            "Path following (arc length) can pass it.",
        }.get(control.name, "a limit point of this device.")
        stop = (
            f"{control.name} control cannot continue past {control.name} = {c:.8g} "
            f"(p = {p:.6g} MPa, V = {v:.6g} mm^3): Newton failed ({reason}) down to the minimum "
            f"step{slope}"
        )
        if path.fold_predicted is False:
            return (
                f"{stop}, but the last states do not bend back towards a limit point: a solver "
                "failure on a smooth stretch of the branch, not a snap (other solver options or "
                "a smaller minimum step may pass it)."
            )
        gap = None if ahead is None else abs(ahead.control - c)
        if gap is not None and gap > FOLD_LOCATED * min_step:
            return (
                f"{stop}, {gap / min_step:.0f} minimum steps short of the limit point the last "
                f"states bend back towards (predicted at {control.name} = {ahead.control:.8g}, "
                f"{gap:.3g} ahead): Newton failed before it, so the stop is not located as that "
                "limit point (other solver options or a smaller minimum step may come closer)."
            )
        return f"{stop}. This is {hint}"

    def _bridge_gas_jump(self, path: PathResult, gas: GasControl, m_star: float) -> None:
        """Carry the gas cavity across a snap to the far equilibrium with gas amount ``m_star``.

        The gas amount m(V) = p_abs (V + V_dead) along the volume-controlled path first falls
        (the fold that stopped gas control) and later rises again; the far equilibrium is where
        it comes back to ``m_star``. It is bracketed by volume-controlled steps (the usual step
        control), located by secant/bisection on V, and then solved under gas control.
        """
        pb = self.problem
        v0, p0 = pb.cavity_volume(), pb.cavity_pressure()
        info(self.comm, f"  gas: no equilibrium near m = {m_star:.6g} mJ; bridging in volume")

        def mismatch() -> float:
            return gas.value_at(pb.cavity_volume(), pb.cavity_pressure()) - m_star

        volume = VolumeControl(target=v0)
        pb.control = volume
        lo = (v0, mismatch(), pb.get_state())
        bridge = PathFollower(
            pb, StepSettings(max_step=0.25 * v0, min_step=1e-4 * v0), show_progress=False
        )
        states = [lo]

        def crossed() -> bool:
            states.append((pb.cavity_volume(), mismatch(), pb.get_state()))
            return states[-1][1] >= 0.0

        leg = bridge.follow([20.0 * v0], stop_when=crossed)
        if leg.status != "stopped_by_condition":
            raise RuntimeError(f"gas jump: no far equilibrium up to V = {20 * v0:.4g} mm^3")
        (v_lo, f_lo, x_lo), (v_hi, f_hi, _) = states[-2], states[-1]
        for _ in range(40):  # secant steps kept inside the bracket (Illinois-free, safeguarded)
            v_new = v_lo - f_lo * (v_hi - v_lo) / (f_hi - f_lo)
            v_new = min(max(v_new, v_lo + 0.02 * (v_hi - v_lo)), v_hi - 0.02 * (v_hi - v_lo))
            ok, result, _ = self._solve_at(volume, v_new, x_lo)
            f = mismatch()
            if abs(f) < 1e-9 * abs(m_star) or not ok:
                break
            if f < 0:
                v_lo, f_lo, x_lo = v_new, f, pb.get_state()
            else:
                v_hi, f_hi = v_new, f
        pb.control = gas
        ok, result, wall = self._solve_at(gas, m_star, pb.get_state())
        if not ok:
            raise RuntimeError(f"gas jump: far equilibrium did not converge ({result.reason})")
        event = {
            "type": "jump",
            "device": "gas",
            "gas_amount": m_star,
            "from_volume": v0,
            "from_pressure": p0,
            "to_volume": pb.cavity_volume(),
            "to_pressure": pb.cavity_pressure(),
            "bridge_steps": len(leg.points),
        }
        path.events.append(event)
        info(
            self.comm,
            f"  gas jump at m = {m_star:.6g} mJ: V {v0:.6g} -> {event['to_volume']:.6g} mm^3, "
            f"p {p0:.6g} -> {event['to_pressure']:.6g} MPa ({len(leg.points)} bridge steps)",
        )
        self._record(path, gas, result.iterations, wall, False)
