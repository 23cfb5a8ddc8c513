"""Load stepping in the control parameter of the cavity's device.

Between requested control values the stepper takes sub-steps: the initial guess of each solve is a
polynomial extrapolation (secant, then quadratic) of the last converged states in the control
parameter; a failed solve is retried from the last converged state with half the step; easy steps
(few Newton iterations) let the step grow again, never past the next requested value. When the step
falls below ``min_step`` the path cannot be continued with this device: for pressure control that
is a pressure limit point (the structure snaps); for gas control the gas is bridged across the jump
(the cavity is carried to the far equilibrium with the same amount of gas, through volume-controlled
states), and the path goes on. Every stop has a message, never a NaN or a traceback.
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
        extrapolation_order: 0 (previous state), 1 (secant) or 2 (quadratic) predictor.
    """

    max_step: float | None = None
    min_step: float | None = None
    growth: float = 1.5
    cut: float = 0.5
    easy_iterations: int = 4
    extrapolation_order: int = 2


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


@dataclass
class PathResult:
    """The traced path and how it ended."""

    points: list[PathPoint] = field(default_factory=list)
    status: str = "complete"
    message: str = ""
    events: list[dict] = field(default_factory=list)

    def array(self, name: str) -> np.ndarray:
        return np.array([getattr(p, name) for p in self.points])


def _extrapolate(history: list[tuple[float, np.ndarray]], c: float, order: int) -> np.ndarray:
    """Lagrange extrapolation of the state to control value ``c`` from the last states."""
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


class PathFollower:
    """Drive a :class:`workbench.problem.CavityProblem` along a sequence of control values.

    Args:
        problem: The problem; its ``control`` is the device whose ``target`` is stepped.
        settings: Step-size control.
        on_point: Called after every converged state with ``(problem, point)`` (e.g. to save
            fields or check invariants).
        show_progress: One bar on rank 0.
    """

    def __init__(
        self,
        problem,
        settings: StepSettings | None = None,
        on_point: Callable | None = None,
        show_progress: bool = True,
    ):
        self.problem = problem
        self.settings = settings or StepSettings()
        self.on_point = on_point
        self.show_progress = show_progress
        self.comm = problem.comm

    def _solve_at(self, control, target: float, guess: np.ndarray):
        control.target = target
        self.problem.set_state(guess)
        t0 = time.perf_counter()
        result = self.problem.solve()
        ok = bool(self.comm.allreduce(int(result.converged), op=MPI.MIN))
        return ok, result, time.perf_counter() - t0

    def _record(self, path: PathResult, control, its: int, wall: float, requested: bool) -> None:
        pb = self.problem
        point = PathPoint(
            control=float(control.target),
            volume=pb.cavity_volume(),
            pressure=pb.cavity_pressure(),
            iterations=its,
            wall_time=wall,
            requested=requested,
            device=control.name,
        )
        path.points.append(point)
        if self.on_point is not None:
            self.on_point(pb, point)

    def follow(
        self, targets: list[float] | np.ndarray, path: PathResult | None = None
    ) -> PathResult:
        """Step the device's control parameter through ``targets`` (from the current state).

        The current state must be an equilibrium for the device's current ``target``.
        """
        pb, s = self.problem, self.settings
        control = pb.control
        path = path or PathResult()
        targets = [float(t) for t in targets]
        c = float(control.target)
        spacing = np.abs(np.diff([c, *targets]))
        max_step = s.max_step or float(np.max(spacing))
        min_step = s.min_step or 1e-4 * max_step
        step = min(max_step, float(spacing[0]) if len(spacing) else max_step)
        history = [(c, pb.get_state())]
        bar = progress(self.comm, len(targets), f"{control.name} control", self.show_progress)
        for target in targets:
            while abs(target - c) > 1e-12 * max(1.0, abs(target)):
                direction = math.copysign(1.0, target - c)
                dc = direction * min(step, abs(target - c))
                if abs(target - (c + dc)) < 0.25 * min_step:  # do not leave a sliver
                    dc = target - c
                guess = _extrapolate(history, c + dc, s.extrapolation_order)
                ok, result, wall = self._solve_at(control, c + dc, guess)
                if ok:
                    c += dc
                    history = [*history[-2:], (c, pb.get_state())]
                    self._record(path, control, result.iterations, wall, c == target)
                    if result.iterations <= s.easy_iterations:
                        step = min(max_step, step * s.growth)
                    continue
                pb.set_state(history[-1][1])
                control.target = c
                step *= s.cut
                info(
                    self.comm,
                    f"  {control.name} step to {c + dc:.6g} failed ({result.reason}, "
                    f"{result.iterations} its); step -> {step:.3g}",
                )
                if step >= min_step:
                    continue
                if isinstance(control, GasControl):
                    self._bridge_gas_jump(path, control, c + dc)
                    c = float(control.target)
                    history = [(c, pb.get_state())]
                    step = min_step * 10
                    continue
                path.status = "stopped"
                path.message = self._blocked_message(path, control, c, result.reason)
                info(self.comm, path.message)
                bar.close()
                return path
            bar.update(1)
        bar.close()
        return path

    def _blocked_message(self, path: PathResult, control, c: float, reason: str) -> str:
        p, v = self.problem.cavity_pressure(), self.problem.cavity_volume()
        slope = ""
        if len(path.points) >= 2:
            a, b = path.points[-2], path.points[-1]
            if b.pressure != a.pressure:
                slope = f"; dV/dp over the last step = {(b.volume - a.volume) / (b.pressure - a.pressure):.4g} mm^3/MPa"
        hint = {
            "pressure": "a pressure limit point (maximum): under pressure control the cavity snaps "
            "here. Volume control, gas control or path following can pass it.",
            "volume": "a volume limit point: under volume control the cavity snaps here. "
            "Path following (arc length) can pass it.",
        }.get(control.name, "a limit point of this device.")
        return (
            f"{control.name} control cannot continue past {control.name} = {c:.8g} "
            f"(p = {p:.6g} MPa, V = {v:.6g} mm^3): Newton failed ({reason}) down to the minimum "
            f"step{slope}. This is {hint}"
        )

    def _bridge_gas_jump(self, path: PathResult, gas: GasControl, m_star: float):
        """Carry the gas cavity across a snap: volume-controlled states up to m(V) = m_star."""
        pb = self.problem
        v0, p0 = pb.cavity_volume(), pb.cavity_pressure()
        info(self.comm, f"  gas jump: m = {m_star:.6g} mJ has no nearby equilibrium; bridging in V")
        volume = VolumeControl(target=v0)
        pb.control = volume
        dv = 0.02 * abs(v0)  # bracketing step in volume

        def mismatch():
            return gas.value_at(pb.cavity_volume(), pb.cavity_pressure()) - m_star

        lo_v, lo_f = v0, mismatch()
        hi_v = None
        state_lo = pb.get_state()
        for _ in range(200):
            ok, result, _ = self._solve_at(volume, lo_v + dv, state_lo)
            if not ok:
                dv *= 0.5
                pb.set_state(state_lo)
                continue
            f = mismatch()
            if f >= 0.0:
                hi_v, hi_f = lo_v + dv, f
                break
            lo_v, lo_f, state_lo = lo_v + dv, f, pb.get_state()
        if hi_v is None:
            raise RuntimeError("gas jump: no far equilibrium found within 200 volume steps")
        # Secant/bisection on V for m(V) = m_star.
        for _ in range(30):
            v_new = lo_v - lo_f * (hi_v - lo_v) / (hi_f - lo_f)
            v_new = min(max(v_new, lo_v + 0.05 * (hi_v - lo_v)), hi_v - 0.05 * (hi_v - lo_v))
            ok, _, _ = self._solve_at(volume, v_new, state_lo)
            f = mismatch()
            if abs(f) < 1e-10 * abs(m_star):
                break
            if f < 0:
                lo_v, lo_f, state_lo = v_new, f, pb.get_state()
            else:
                hi_v, hi_f = v_new, f
        # Back to gas control at the far equilibrium.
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
        }
        path.events.append(event)
        info(
            self.comm,
            f"  gas jump at m = {m_star:.6g} mJ: V {v0:.6g} -> {event['to_volume']:.6g} mm^3, "
            f"p {p0:.6g} -> {event['to_pressure']:.6g} MPa",
        )
        self._record(path, gas, result.iterations, wall, False)
