r"""Quasi-static loading cycles under a device, with the snaps the device makes.

For one device (volume, pressure or gas control) the cavity is inflated by stepping the
device's control variable c (V, p or the gas amount m) from rest to the end of the inflation,
then deflated back to rest (:class:`workbench.stepping.PathFollower`: polynomial predictor,
step control, a guard against Newton jumping to another branch). After every state the inertia
count (:mod:`workbench.stability`) says whether the state is stable under that device. Where
it is not (a bifurcation: the branch lost a mode) or where the device finds no nearby
equilibrium any more (a limit point of c: the step fails down to the minimum step), the device
cannot follow the branch and the shell snaps. The snap is resolved at the device's setting by
the pseudo-time relaxation of :mod:`workbench.relaxation`, the landing state is recorded, and
the cycle goes on from there. This is what the paper's dynamic implicit run does (its flux is
a volume control), without resolving the vibration: the states between snaps are equilibria
to solver tolerance and the snaps are located to ``min_step`` of the control.

Work along the device's cycle: W = \int p dV by the trapezoidal rule between states, across a
jump along the device's own law (volume: 0, pressure: p dV at constant p, gas: the isothermal
expansion m ln((V2 + V_d)/(V1 + V_d)) - p_atm (V2 - V1)); H = (W_in - W_out) / W_in.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from functools import partial

import numpy as np

from workbench import MBAR
from workbench.branching import critical_mode
from workbench.cavity import GasControl, PressureControl, VolumeControl
from workbench.config import check_bool, check_keys, check_range, given_or_default
from workbench.hysteresis import DeviceCycle, Jump, jump_work
from workbench.log import info
from workbench.relaxation import RelaxationSettings, device_energy, relax
from workbench.stepping import PathFollower, PathPoint, PathResult, StepSettings

UNITS = {"volume": "mm^3", "pressure": "MPa", "gas": "mJ"}
# A relaxation from a bifurcation that releases at most this fraction of the strain energy is
# a switch onto a stable branch leaving it (supercritical), not a snap. Measured on the
# mirrored full reference dome (mesh 0.5): 1.2e-8 at its antisymmetric bifurcation; its
# snaps release 16 % and 8 % (the half model at mesh 0.5).
SWITCH_ENERGY = 1e-6
# An unloading state this close (mm, max norm of the displacement) to a loading state at the
# same control is on the loading's branch, whose states the unloading then takes over
# (DeviceCycleRunner._leg, _traced_ahead). Two Newton solutions of one branch at one control
# agree to the solver's tolerance (7.7e-9 mm measured on the reference dome's shell); other
# branches lie far (the snaps' landings move the shell by 0.5-3 mm).
RETRACE_TOLERANCE = 1e-6


def snap_streak(
    streak: tuple[int, float | None], control: float, max_step: float
) -> tuple[int, float]:
    """The snaps in a row after one at ``control``: ``(count, control)``.

    ``streak`` is the count so far and the last snap's control (None: no snap yet); a snap
    within ``max_step`` (the leg's largest control step) of the last one continues the row,
    any other starts a new one (see :attr:`CycleSettings.max_snaps`).
    """
    count, last = streak
    close = last is not None and abs(control - last) <= max_step
    return (count + 1 if close else 1), control


@dataclass
class CycleSettings:
    """Device stepping (``[cycle]``) and snap relaxation (``[snap]``).

    Attributes:
        steps: Control steps per leg: the largest step is the leg's range / steps.
        min_step: Smallest step, x the largest: a limit point is located to this.
        bisections: Halvings of the step after which a state was unstable (locates a
            bifurcation in the control variable).
        max_snaps: Snaps in a row, each within one largest control step of the one before,
            after which the leg is declared lost (the cycle creeping on in small
            relaxations, measured at a too small fail-fast limit); snaps farther apart start
            the count again (the thin concentric dome, t = 0.15 mm, snaps 11 times in a
            cycle, 10-92 mm^3 apart with a largest step of 9.2 mm^3).
        fold_approach: Fraction of the way to a predicted limit point a step may go (see
            :attr:`workbench.stepping.StepSettings.fold_guard`); 0 turns the prediction off
            (the limit point is then found by failed, halved steps).
        retrace: The unloading takes the loading's states where it runs back along a branch
            the loading traced (:meth:`DeviceCycleRunner._traced_ahead`) instead of solving
            them again; false: every unloading state is solved.
        relaxation: The pseudo-time relaxation of a snap.
    """

    steps: int = 24
    min_step: float = 1e-3
    bisections: int = 4
    max_snaps: int = 6
    fold_approach: float = 0.5
    retrace: bool = True
    relaxation: RelaxationSettings = field(default_factory=RelaxationSettings)

    @classmethod
    def from_dict(cls, cycle: dict, snap: dict) -> CycleSettings:
        check_keys(
            "cycle",
            cycle,
            ["steps", "min_step", "bisections", "max_snaps", "fold_approach", "retrace"],
        )
        get = partial(given_or_default, cycle, cls)
        retrace = check_bool("cycle.retrace", get("retrace"))
        return cls(
            steps=int(check_range("cycle.steps", get("steps"), 1, 10000)),
            min_step=check_range("cycle.min_step", get("min_step"), 0.0, 0.5, low_open=True),
            bisections=int(check_range("cycle.bisections", get("bisections"), 0, 30)),
            max_snaps=int(check_range("cycle.max_snaps", get("max_snaps"), 0, 1000)),
            fold_approach=check_range("cycle.fold_approach", get("fold_approach"), 0.0, 0.95),
            retrace=retrace,
            relaxation=RelaxationSettings.from_dict(snap),
        )


def make_control(device: str, value: float, dead_volume: float, p_atm: float):
    """The device object with its control variable at ``value``."""
    if device == "volume":
        return VolumeControl(target=value)
    if device == "pressure":
        return PressureControl(target=value)
    return GasControl(target=value, dead_volume=dead_volume, p_atm=p_atm)


def work_from_energy(energy, loading, unloading, released: dict[str, float]) -> tuple[float, float]:
    r"""W_in and W_out (mJ) of a device cycle from the stored energies of its states.

    Along an equilibrium branch dU = p dV, so \int p dV over a branch is the change of the
    stored energy U, exactly for the discrete model; across a snap the device does the work
    the snap's released energy accounts for (released = U_before - U_after + the device's work
    across it). Hence W_in = U(end) - U(rest) + the energy released on loading, W_out =
    U(end) - U(back at rest) - the energy released on unloading. The trapezoidal rule on
    p dV between the states converges to the same values at second order in the step; on the
    reference cycle it is 1 % short of the loop W_in - W_out (README).

    Args:
        energy: Stored energy of every recorded state (mJ).
        loading: Positions (state indices) of the loading leg, in order.
        unloading: The same for the unloading leg (empty if it did not run).
        released: Energy released by the landed snaps of each phase (mJ).
    """
    u = np.asarray(energy)
    w_in = float(u[int(loading[-1])] - u[int(loading[0])]) + released.get("loading", 0.0)
    if not len(unloading):
        return w_in, 0.0
    w_out = float(u[int(unloading[0])] - u[int(unloading[-1])]) - released.get("unloading", 0.0)
    return w_in, w_out


def work_along(device, volume, pressure, positions, jump_pairs, dead_volume, p_atm) -> float:
    r"""\int p dV over the states at ``positions`` in order; jumps along the device's law."""
    work = 0.0
    for a, b in zip(positions[:-1], positions[1:], strict=True):
        a, b = int(a), int(b)
        if (a, b) in jump_pairs and device == "gas":
            m = (pressure[a] + p_atm) * (volume[a] + dead_volume)
            work += jump_work(
                device, volume[a], pressure[a], volume[b], pressure[b], m, dead_volume, p_atm
            )
        else:
            work += 0.5 * (pressure[a] + pressure[b]) * (volume[b] - volume[a])
    return float(work)


class DeviceCycleRunner:
    """Run loading/unloading cycles of an actuator problem under its devices.

    Args:
        problem: The :class:`workbench.problem.CavityProblem`, at rest, built with the
            relaxation term ``term`` as its extra residual.
        term: Its :class:`workbench.relaxation.RelaxationTerm`.
        probe: Its :class:`workbench.stability.InertiaProbe`.
        observe: Records a state: ``observe(problem, point) -> (index, negative_pivots)``,
            counting under ``point.device``; the record is appended to ``records``.
        records: The recorded states (dicts with ``cavity_volume`` and ``pressure``).
        settings: Stepping and relaxation.
        dead_volume: Gas device: dead volume (mm^3).
        p_atm: Atmospheric pressure (MPa).
        mirror: A half model's :class:`workbench.mirror.MirrorFollower`: the runner steps
            the mirrored full model wherever the mirror symmetry is lost (None: the given
            problem throughout).
    """

    def __init__(self, problem, term, probe, observe: Callable, records: list,
                 settings: CycleSettings, dead_volume: float, p_atm: float,
                 mirror=None):  # fmt: skip
        self.problem = problem
        self.records = records
        self.comm = problem.comm
        self.term = term
        self.probe = probe
        self.observe = observe
        self.settings = settings
        self.dead_volume = dead_volume
        self.p_atm = p_atm
        self.x_rest = problem.get_state()
        self.rest_volume = problem.cavity_volume()
        self.mirror = mirror
        self.on_full = False  # stepping the mirror's full model
        self._shift = {"volume": 0, "pressure": 0, "gas": 0}
        self._budget = None  # (system, its fail-fast limit) while raised on a new branch
        # Counts at rest (stable under every device): subtracted to give unstable modes.
        self.offset = {d: self._count(d) for d in ("volume", "pressure", "gas")}
        self.events: list[dict] = []
        # A snap that carries the volume past this has no stable landing (set by the caller).
        self.runaway_volume: float | None = None
        self._last = (-1, 0)  # (index, negative pivots) of the last recorded state

    # -- counting and recording -------------------------------------------------------------

    @property
    def _fold_settings(self) -> dict:
        approach = self.settings.fold_approach
        return {"fold_guard": approach > 0.0, "fold_approach": approach}

    def _count(self, device: str) -> int:
        gas = (self.dead_volume, self.p_atm)
        return self.probe.negative_pivots(device=device, gas=gas) + self._shift[device]

    def unstable_modes(self, device: str, negative_pivots: int) -> int:
        return negative_pivots - self.offset[device]

    def _record(self, problem, point: PathPoint) -> int:
        self._last = self.observe(problem, point)
        return self._last[0]

    def _record_here(self, device: str, its: int = 0, wall: float = 0.0) -> int:
        pb = self.problem
        point = PathPoint(
            float(pb.control.target), pb.cavity_volume(), pb.cavity_pressure(), its, wall,
            False, device,
        )  # fmt: skip
        return self._record(pb, point)

    def _stable_now(self, device: str) -> bool:
        return self.unstable_modes(device, self._count(device)) <= 0

    def unstable_mode(self, device: str, amplitude: float) -> np.ndarray | None:
        """The current state's most unstable mode under the device, ``amplitude`` mm (max norm).

        The mode nearest zero if the state is stable; None if SLEPc converged none.
        """
        unstable = self.unstable_modes(device, self._count(device))  # assembles the matrix
        mode = critical_mode(self.problem, self.probe.matrix, unstable=max(unstable, 0))
        if mode is None:
            return None
        return mode.field * (amplitude / self.problem.max_displacement(mode.field))

    # -- half and full model (the mirror follower) -------------------------------------------

    def _use(self, model, x: np.ndarray, on_full: bool) -> None:
        """Go on with another discretisation from its state ``x``, under the same device."""
        control = replace(self.problem.control)
        self.problem, self.term, self.probe = model.problem, model.term, model.probe
        if self.probe is not None:
            self.probe.forget()  # its last recorded state is not where the path resumes
        self.observe, self._shift, self.on_full = model.observe, model.shift, on_full
        self.problem.control = control
        self.problem.set_state(x)

    def _hand_over(self, device: str, x_stable: np.ndarray, c_stable: float, index: int) -> tuple:
        """On in the full model from the half model's current state, unstable there.

        Returns ``crossed`` for :meth:`_leg`: the last stable state ``x_stable`` (at control
        ``c_stable``, record ``index``) extended to the full model.
        """
        mirror = self.mirror
        full = mirror.full_model(self.offset)
        self._use(full, mirror.map.extend(self.problem.get_state()), on_full=True)
        mirror.handovers.append({"to": "full", "device": device, "state": index})
        record = self.records[index]
        info(
            self.comm,
            f"  mirror symmetry lost: an antisymmetric mode is unstable past state {index + 1} "
            f"(V - V0 = {record['cavity_volume'] - self.rest_volume:.4g} mm^3, p = "
            f"{record['pressure'] / MBAR:.3f} mbar); on in the mirrored full model "
            f"({full.problem.num_dofs()} dofs)",
        )
        return mirror.map.extend(x_stable), c_stable, index

    def _hand_back_if_symmetric(self, device: str) -> bool:
        """Back to the half model if the full model's (stable) state is mirror symmetric."""
        if not self.on_full:
            return False
        x = self.problem.get_state()
        symmetric, asym = self.mirror.symmetric(x)
        if not symmetric:
            return False
        index = len(self.records) - 1
        self._use(self.mirror.half, self.mirror.map.restrict(x), on_full=False)
        self.mirror.handovers.append({"to": "half", "device": device, "state": index})
        info(
            self.comm,
            f"  mirror symmetric again at state {index + 1} (antisymmetric part {asym:.2g} mm, "
            f"V - V0 = {self.problem.cavity_volume() - self.rest_volume:.4g} mm^3): on in the "
            "half model",
        )
        return True

    def _raise_budget(self, system) -> None:
        if self._budget is None and system.max_jacobians:
            self._budget = (system, system.max_jacobians)
            system.max_jacobians *= 2

    def _restore_budget(self) -> None:
        if self._budget is not None:
            system, budget = self._budget
            system.max_jacobians, self._budget = budget, None

    # -- one leg --------------------------------------------------------------------------

    def _leg(
        self,
        device: str,
        end: float,
        phase: str,
        cycle: dict,
        stop_volume: float | None = None,
        max_step: float | None = None,
        snaps: tuple[int, float | None] = (0, None),
        crossed: tuple | None = None,
    ) -> bool:
        """Step the device's control from the current state to ``end``, snapping as needed.

        With ``stop_volume`` the leg also ends (complete) at the first recorded state whose
        volume reaches it (pressure and gas loading: the inflation's end volume). A leg
        handed between the half and the full model goes on with its ``max_step`` and
        ``snaps`` so far (the snaps in a row and the last one's control, see
        :attr:`CycleSettings.max_snaps`); ``crossed = (x, c, index)``: the current state is
        unstable, the last stable one was ``x`` at ``c`` (record ``index``).
        """
        pb, s = self.problem, self.settings
        control = pb.control
        if max_step is None:
            max_step = abs(end - float(control.target)) / s.steps
        min_step = s.min_step * max_step
        follower = PathFollower(
            pb,
            # A correction 3x the predictor's move and larger than a pseudo-time step's
            # largest move is a jump to another branch, not this branch's curvature.
            StepSettings(
                max_step=max_step,
                min_step=min_step,
                jump_guard=3.0,
                jump_floor=s.relaxation.max_move,
                bridge_gas=False,
                **self._fold_settings,
            ),
            on_point=self._record,
            show_progress=False,
            tangent=lambda: self.probe.tangent(device),  # the probe of the model in use
        )
        positions = cycle[f"{phase}_positions"]
        # A leg starts small (the predictor has no history yet, so the jump guard cannot
        # act): a full first step from rest converged onto another branch once.
        first_step = 0.1 * max_step
        x_before = None  # the stable state before x_stable (the secant at a limit point)
        seed = None  # states before the current one on its branch (after a retrace)
        # Unloading: try the loading's stretches (until a state is not on them); a state not
        # of the loading's is tested for being on one of its branches after a landing only.
        retrace = phase == "unloading" and s.retrace
        landed = False
        while True:
            x_stable = pb.get_state()
            c_stable = float(control.target)
            index_stable = positions[-1]
            path = None
            target, confirm = end, None
            if crossed is not None:
                # Handed over just past a loss of stability (the current state, unstable):
                # resolved as if this model's own step had crossed it.
                (x_stable, c_stable, index_stable), crossed = crossed, None
                path = PathResult(status="stopped_by_condition")
            elif retrace and not self.on_full:
                ahead = self._traced_ahead(cycle, index_stable, c_stable, end)
                if ahead and ahead[0][0] == index_stable:  # the current state is traced
                    seed, x_before = self._take_traced(ahead, positions, cycle, end)
                    if float(control.target) == end:  # (the stretch's own control value)
                        return True
                    first_step = 0.1 * max_step  # from a landing, as after the snap there
                    continue
                if ahead and landed:  # stepping to the first of them tells if it is its branch
                    confirm = ahead[0]
                    target = confirm[1]
            landed = False
            recorded, reached = [], [False]
            # Loading: the stretch this segment traces (its start and stable states).
            traced = [(index_stable, c_stable, x_stable)] if phase == "loading" else None
            lost = [False]  # the mirror symmetry (half model with a mirror follower)

            def unstable(rec=recorded, reached=reached, lost=lost, traced=traced) -> bool:
                nonlocal x_stable, c_stable, index_stable, x_before
                index, count = self._last
                if self.mirror is not None and not self.on_full and self.mirror.breaks_at(index):
                    lost[0] = True
                    return True
                if self.unstable_modes(device, count) > 0:
                    return True
                rec.append(index)
                x_before = x_stable
                x_stable, c_stable, index_stable = pb.get_state(), float(control.target), index
                if traced is not None:
                    traced.append((index, c_stable, x_stable))
                if stop_volume is not None and pb.cavity_volume() >= stop_volume:
                    reached[0] = True
                return reached[0]

            if path is None:
                path = follower.follow(
                    [target], stop_when=unstable, first_step=first_step, history=seed
                )
                seed = None
                if traced is not None and not self.on_full and len(traced) > 1:
                    cycle["stretches"].append(traced)
            positions.extend(recorded)
            if lost[0]:
                # The full model resolves what the half model cannot see: from the state that
                # broke the symmetry (an equilibrium of both), unstable in the full model.
                crossed = self._hand_over(device, x_stable, c_stable, index_stable)
                return self._leg(device, end, phase, cycle, stop_volume, max_step, snaps, crossed)
            if confirm is not None and path.status == "complete":
                x = pb.get_state()
                distance = pb.max_displacement_change(x, confirm[2])
                if distance <= RETRACE_TOLERANCE:  # on the loading's branch: take its states
                    info(
                        self.comm,
                        f"  {device} {phase}: the step to {device} = {confirm[1]:.6g} reached "
                        f"state {confirm[0] + 1} of the loading ({distance:.2g} mm from it)",
                    )
                    ahead = self._traced_ahead(cycle, confirm[0], confirm[1], end)
                    if ahead and ahead[0][0] == confirm[0]:
                        seed, x_before = self._take_traced(ahead, positions, cycle, end)
                        if float(control.target) == end:
                            return True
                        first_step = 0.1 * max_step  # from a landing, as after the snap there
                else:
                    retrace = False  # another branch: stepped (until the next snap)
                    info(
                        self.comm,
                        f"  {device} {phase}: not on the loading's branch at {device} = "
                        f"{confirm[1]:.6g} (state {confirm[0] + 1} is {distance:.3g} mm away)",
                    )
                continue
            if path.status == "complete" or reached[0]:
                return True
            direction = np.sign(end - c_stable)
            kick = None
            t0 = time.perf_counter()
            if path.status == "stopped_by_condition":
                kind = "bifurcation"
                x_hi, c_hi = pb.get_state(), float(control.target)
                # Locate the loss of stability between the last stable state and this one.
                x_lo, c_lo, located = x_stable, c_stable, False
                folded = None
                continuous = False  # x_hi reached from a stable state by the walker
                # Each midpoint is reached from the stable end by the step control (no
                # recording): a single Newton solve from there may not converge.
                walker = PathFollower(
                    pb,
                    StepSettings(min_step=min_step, bridge_gas=False, **self._fold_settings),
                    show_progress=False,
                )
                for _ in range(s.bisections):
                    c_mid = 0.5 * (c_lo + c_hi)
                    control.target = c_lo
                    pb.set_state(x_lo)
                    if walker.follow([c_mid]).status != "complete":
                        # The branch folds before c_mid: a limit point of the device, not a
                        # bifurcation; the walker stopped at the fold (stable).
                        info(
                            self.comm,
                            f"  bisection at {device} = {c_mid:.6g}: not reached (a limit "
                            f"point at {device} = {float(control.target):.6g})",
                        )
                        folded = (pb.get_state(), float(control.target))
                        break
                    stable = self._stable_now(device)
                    info(
                        self.comm,
                        f"  bisection at {device} = {c_mid:.6g}: "
                        f"{'stable' if stable else 'unstable'}",
                    )
                    if stable:
                        x_lo, c_lo, located = pb.get_state(), c_mid, True
                    else:
                        x_hi, c_hi, continuous = pb.get_state(), c_mid, True
                if folded is None and not continuous:
                    # Every midpoint was stable: is the unstable state at c_hi on this branch
                    # at all? Walk there from the last stable midpoint.
                    control.target = c_lo
                    pb.set_state(x_lo)
                    if walker.follow([c_hi]).status != "complete":
                        folded = (pb.get_state(), float(control.target))
                    elif self._stable_now(device):
                        info(
                            self.comm,
                            f"  {device} = {c_hi:.6g}: the branch is still stable there (the "
                            "step had jumped onto an unstable branch); going on from it",
                        )
                        positions.append(self._record_here(device))
                        x_before, first_step = x_lo, 0.25 * max_step
                        continue
                    else:
                        x_hi = pb.get_state()
                if folded is not None:
                    kind = "limit point"
                    x_fold, c_fold = folded
                    control.target = c_fold
                    pb.set_state(x_fold)
                    index_stable = self._record_here(device)
                    positions.append(index_stable)
                    fold = (x_fold, c_fold, x_lo)
                else:
                    if located:  # the last stable state, next to the critical one
                        control.target = c_lo
                        pb.set_state(x_lo)
                        index_stable = self._record_here(device)
                        positions.append(index_stable)
                    control.target = c_hi
                    pb.set_state(x_hi)
                    kick = self.unstable_mode(device, s.relaxation.perturbation)
                    c_snap = c_hi
            else:
                kind = "limit point"
                fold = (x_stable, c_stable, x_before)
                # path.fold_predicted False: Newton failed where the branch does not bend
                # back (the follower's message says so); relaxed like a snap (it may land on
                # the same branch), and flagged in the event.
            c_relax = None  # a limit point's escape started past c_snap (snap.fold_overshoot)
            if kind == "limit point":  # just past the fold, kicked along the last secant
                x_fold, c_fold, x_prev = fold
                c_snap = c_fold + direction * 2.0 * min_step
                # not past the leg's end (a fold next to it)
                overshoot = min(s.relaxation.fold_overshoot * max_step, abs(end - c_fold))
                if overshoot > 2.0 * min_step:
                    c_relax = c_fold + direction * overshoot
                control.target = c_snap if c_relax is None else c_relax
                if x_prev is not None:
                    kick = self._secant_kick(x_fold, x_prev)
            origin = self._state_of(index_stable)
            snaps = snap_streak(snaps, c_snap, max_step)
            if snaps[0] > s.max_snaps:
                cycle["message"] = (
                    f"{device} {phase}: more than {s.max_snaps} snaps in a row, each within one "
                    f"control step ({max_step:.4g} {UNITS[device]}) of the one before, the last "
                    f"at {device} = {c_snap:.6g} {UNITS[device]}: the cycle creeps on in small "
                    "relaxations"
                )
                return False
            limit = self.runaway_volume

            def runaway(limit=limit) -> str | None:
                v = pb.cavity_volume()
                if limit is not None and v > limit:
                    return (
                        f"the cavity inflates without bound under {device} control (V - V0 = "
                        f"{v - self.rest_volume:.4g} mm^3 > {limit - self.rest_volume:.4g}): "
                        "no stable state at this setting"
                    )
                return None

            u_from = self.records[index_stable]["strain_energy"]
            m = (origin[1] + self.p_atm) * (origin[0] + self.dead_volume)  # gas amount
            x_from, flows, steps, jacobians, wall = pb.get_state(), 0, 0, 0, 0.0
            while True:
                c_start = float(control.target)  # where the flow starts
                result = relax(
                    pb,
                    self.term,
                    s.relaxation,
                    device,
                    is_stable=lambda: self._stable_now(device),
                    energy=lambda: device_energy(pb, device, self.dead_volume, self.p_atm),
                    kick=kick,
                    abort=runaway,
                    escape=lambda amplitude: self.unstable_mode(device, amplitude),
                    release=(
                        None if c_relax is None else lambda c=c_snap: setattr(control, "target", c)
                    ),
                )
                flows, steps = flows + 1, steps + result.steps
                jacobians, wall = jacobians + result.jacobians, wall + result.wall_time
                if not result.landed:
                    break
                v_to, p_to = pb.cavity_volume(), pb.cavity_pressure()
                # Released = U_from - U_to + the device's work across the jump (the loop's share).
                across = (
                    jump_work(
                        device, origin[0], origin[1], v_to, p_to, m, self.dead_volume, self.p_atm
                    )
                    if device != "volume"
                    else 0.5 * (origin[1] + p_to) * (v_to - origin[0])
                )
                released = u_from - pb.strain_energy() + across
                if released >= -SWITCH_ENERGY * abs(u_from) or kind != "limit point":
                    break
                if c_relax is None and kick is None:
                    # The unkicked flow from the fold landed above it too: none reaches a state
                    # the snap can, which the point's record says (not a loop with E < 0).
                    pb.set_state(x_from)
                    result = replace(
                        result,
                        landed=False,
                        message=(
                            f"it landed {-released:.3g} mJ above its fold under the device, "
                            "from the fold without a kick too: not a state a snap can reach"
                        ),
                    )
                    break
                # The device's energy rose across the snap: no flow from the fold at the snap's
                # own setting reaches this state (the flow started past it, where the branch it
                # left is gone, or its kick lifted it over a ridge, and it was carried into
                # another basin). Again, from the fold, unkicked: a descent from the fold's own
                # state (its momentum aside), so it should end below it.
                info(
                    self.comm,
                    f"    the landing is {-released:.3g} mJ above the fold under the device: "
                    "not a state the snap can reach; the flow again from the fold, at the "
                    "snap's own setting, without a kick",
                )
                pb.set_state(x_from)
                control.target, c_relax, kick = c_snap, None, None
            event = {
                "device": device,
                "phase": phase,
                "type": kind,
                "model": "full" if self.on_full else "half",
                # False: the stop was not at a predicted limit point (see PathResult)
                "fold_predicted": path.fold_predicted if kind == "limit point" else None,
                "control": c_snap,
                # where the (last) flow started (past c_snap: snap.fold_overshoot)
                "relaxed_at": c_start,
                "volume": origin[0],
                "pressure": origin[1],
                "landed": result.landed,
                "relaxation_flows": flows,
                "relaxation_steps": steps,
                "relaxation_jacobians": jacobians,
                "relaxation_wall_time_s": wall,
                "travel_mm": result.travel,
            }
            if not result.landed:
                event["message"] = result.message
                self.events.append(event)
                cycle["message"] = (
                    f"{device} {phase}: the snap at {device} = {c_snap:.6g} {UNITS[device]} "
                    f"did not land ({result.message})"
                )
                info(self.comm, cycle["message"])
                return False
            index = self._record_here(device, wall=time.perf_counter() - t0)
            positions.append(index)
            event.update(
                to_volume=v_to,
                to_pressure=p_to,
                landing_state=index,
                energy_released_mJ=released,
            )
            if kind == "bifurcation" and released <= SWITCH_ENERGY * abs(u_from):
                # The kick along the critical mode came to rest next to the bifurcation with
                # nothing released: a stable branch leaves it, which the device follows
                # continuously (no jump, no share of the loop).
                event["type"] = "branch switch"
                self.events.append(event)
                info(
                    self.comm,
                    f"  {device} {phase}: stable bifurcation at {device} = {c_snap:.6g} "
                    f"{UNITS[device]} (V - V0 = {v_to - self.rest_volume:.4g} mm^3, "
                    f"p = {p_to / MBAR:.3f} mbar): the cycle follows the branch that leaves it "
                    f"({released:.3g} mJ released, {result.travel:.3g} mm travelled, "
                    f"{steps} pseudo-time steps)",
                )
                first_step = 0.1 * max_step
                retrace = landed = phase == "unloading" and s.retrace  # a new branch
                # Next to the bifurcation the new branch is stiff for Newton (its critical
                # mode's stiffness is ~0): measured on the mirrored full reference dome, its
                # steps need 6-8 fresh Jacobians, so the fail-fast limit is doubled on it
                # until the next snap.
                self._raise_budget(pb.system)
                continue
            self._restore_budget()
            self.events.append(event)
            cycle["jumps"].append(
                Jump(phase, c_snap, origin[0], origin[1], v_to, p_to, index_stable, index, released)
            )
            if stop_volume is not None and v_to >= stop_volume:
                return True  # the snap carried the cavity past the end volume
            info(
                self.comm,
                f"  {device} {phase}: snap at a {kind} ({device} = {c_snap:.6g} "
                f"{UNITS[device]}): V - V0 {origin[0] - self.rest_volume:.4g} -> "
                f"{v_to - self.rest_volume:.4g} mm^3, p {origin[1] / MBAR:.3f} -> "
                f"{p_to / MBAR:.3f} mbar; {steps} pseudo-time steps, "
                f"{jacobians} LUs, {wall:.1f} s, "
                f"{event['energy_released_mJ']:.3g} mJ released",
            )
            first_step = 0.1 * max_step  # the predictor starts afresh after a snap
            retrace = landed = phase == "unloading" and s.retrace
            if self.mirror is not None:
                if self._hand_back_if_symmetric(device):
                    return self._leg(device, end, phase, cycle, stop_volume, max_step, snaps)
                if not self.on_full and self.mirror.breaks_at(index):
                    # landed on a state the full model finds unstable: its kick resolves it
                    crossed = self._hand_over(device, pb.get_state(), float(control.target), index)
                    return self._leg(
                        device, end, phase, cycle, stop_volume, max_step, snaps, crossed
                    )

    @staticmethod
    def _traced_ahead(cycle: dict, index: int, control: float, end: float) -> list:
        """The loading's traced states the unloading meets next, in its order of travel.

        A loading stretch (equilibria between two snaps, stable under the device, traced by
        continuation in one direction of the control c) is one branch with one state per c.
        If the unloading's current state (record ``index``, at ``control``) is one of them,
        the unloading follows that branch back through the stretch's earlier states: those
        are returned (the current one first; [] if there is none). If it is not but
        ``control`` lies inside a stretch's range, the stretch's states beyond it are
        returned: the first one is the state a step there must reach to show that the
        current state is on that branch. Only states up to ``end`` count; [] if none.
        """
        direction = np.sign(end - control)
        if direction == 0.0:
            return []
        for stretch in cycle["stretches"]:
            backward = stretch[::-1]  # the unloading runs against the loading's direction
            if any(i == index for i, _, _ in stretch):
                k = next(n for n, (i, _, _) in enumerate(backward) if i == index)
                ahead = [s for s in backward[k:] if direction * (end - s[1]) >= 0.0]
                return ahead if len(ahead) > 1 else []
            controls = [c for _, c, _ in stretch]
            if min(controls) < control < max(controls):
                ahead = [s for s in backward if direction * (s[1] - control) > 0.0]
                ahead = [s for s in ahead if direction * (end - s[1]) >= 0.0]
                if ahead:
                    return ahead
        return []

    def _take_traced(self, ahead: list, positions: list, cycle: dict, end: float) -> tuple:
        """Take the loading's states ``ahead`` (the first is the current one) as the leg's.

        No solve: they are the equilibria the unloading would find on that branch. The
        problem is left at the last of them, with the probe's factorisation of it (its
        tangent for the next step) unless that is the leg's ``end``. Returns (the
        predictor's seed: the two states before it; the stable state before it). The last
        one is where a stretch starts, a landing of the loading's: the unloading goes on from
        there into states the loading did not trace, so its next step starts small, as after
        a snap (the loading's spacing there, 1.5x, once stepped over a fold of the branch
        below the landing: a thin dome's map point missed a small unloading snap).
        """
        pb = self.problem
        taken = ahead[1:]
        positions.extend(i for i, _, _ in taken)
        cycle["retraced"] += len(taken)
        index, c, x = ahead[-1]
        pb.control.target = c
        pb.set_state(x)
        self.probe.forget()  # the probe's last recorded state is not this one
        device = pb.control.name
        v = [self.records[s[0]]["cavity_volume"] - self.rest_volume for s in (ahead[0], ahead[-1])]
        info(
            self.comm,
            f"  {device} unloading: on the loading's branch at state {ahead[0][0] + 1} "
            f"(V - V0 = {v[0]:.4g} mm^3): its {len(taken)} states to state {index + 1} "
            f"(V - V0 = {v[1]:.4g} mm^3) taken, not solved again",
        )
        if c != end:
            self._count(device)  # this state's factorisation: the tangent of the next step
        seed = [(ci, xi) for _, ci, xi in ahead[-3:-1]]
        return seed, ahead[-2][2]

    def _secant_kick(self, x_fold: np.ndarray, x_before: np.ndarray) -> np.ndarray | None:
        """The kick at a limit point: the shell moves on along the branch's tangent there.

        The last secant, scaled to ``fold_kick`` (max norm); without it the flow would
        crawl through the fold's bottleneck, driven only by the setting's distance past the
        fold (2 min_step, or ``fold_overshoot`` x the largest step).
        """
        pb = self.problem
        scale = pb.max_displacement_change(x_fold, x_before)
        if scale == 0.0:
            return None
        secant = (x_fold - x_before)[: pb.system.n_owned]
        return secant * (self.settings.relaxation.fold_kick / scale)

    def _state_of(self, index: int) -> tuple[float, float]:
        record = self.records[index]
        return record["cavity_volume"], record["pressure"]

    # -- the whole cycle ------------------------------------------------------------------

    def run(self, device: str, end: float, stop_volume: float | None = None) -> DeviceCycle:
        """Load from rest to ``end`` (the device's control variable) and unload to rest.

        Args:
            device: ``"volume"``, ``"pressure"`` or ``"gas"``.
            end: Control value at the end of the inflation (mm^3, MPa or mJ); with
                ``stop_volume`` the largest one.
            stop_volume: The inflation ends where the volume first reaches this (mm^3).
        """
        if self.on_full:  # every cycle starts at rest in the half model
            self._use(self.mirror.half, self.x_rest, on_full=False)
        pb = self.problem
        pb.set_state(self.x_rest)
        pb.control = make_control(device, 0.0, self.dead_volume, self.p_atm)
        rest = pb.control.value_at(pb.cavity_volume(), pb.cavity_pressure())
        pb.control.target = rest
        start = self._record_here(device)
        n_events = len(self.events)
        cycle = {"loading_positions": [start], "unloading_positions": [], "jumps": []}
        cycle["message"] = ""
        # The loading's stretches between snaps: [(record, control, state), ...] each, in
        # the order traced (see _traced_ahead); and the unloading states taken from them.
        cycle["stretches"], cycle["retraced"] = [], 0
        t0 = time.perf_counter()
        ok = self._leg(device, end, "loading", cycle, stop_volume)
        if ok:
            cycle["unloading_positions"].append(cycle["loading_positions"][-1])
            self._hand_back_if_symmetric(device)
            ok = self._leg(device, rest, "unloading", cycle)
        self._restore_budget()
        v = np.array([r["cavity_volume"] for r in self.records])
        p = np.array([r["pressure"] for r in self.records])
        pairs = {(j.path_position, j.landing_position) for j in cycle["jumps"]}
        load = np.array(cycle["loading_positions"], float)
        unload = np.array(cycle["unloading_positions"], float)
        args = (self.dead_volume, self.p_atm)
        trapezoid_in = work_along(device, v, p, load, pairs, *args)
        trapezoid_out = -work_along(device, v, p, unload, pairs, *args) if len(unload) else 0.0
        released = {
            phase: sum(
                e["energy_released_mJ"]
                for e in self.events[n_events:]
                if e["landed"] and e["phase"] == phase
            )
            for phase in ("loading", "unloading")
        }
        energy = [r["strain_energy"] for r in self.records]
        w_in, w_out = work_from_energy(energy, load, unload, released)
        info(
            self.comm,
            f"{device} control cycle: {'complete' if ok else 'incomplete'}, "
            f"{len(load) + len(unload)} states, {len(cycle['jumps'])} snaps, "
            f"W_in = {w_in:.6g} mJ, W_out = {w_out:.6g} mJ (trapezoidal rule: {trapezoid_in:.6g}, "
            f"{trapezoid_out:.6g}), {time.perf_counter() - t0:.1f} s",
        )
        return DeviceCycle(
            device=device,
            loading_volume=v[load.astype(int)],
            loading_pressure=p[load.astype(int)],
            unloading_volume=v[unload.astype(int)] if len(unload) else np.zeros(0),
            unloading_pressure=p[unload.astype(int)] if len(unload) else np.zeros(0),
            loading_positions=load,
            unloading_positions=unload,
            jumps=cycle["jumps"],
            work_in=w_in,
            work_in_trapezoid=trapezoid_in,
            work_out_trapezoid=trapezoid_out if ok else 0.0,
            work_out=w_out if ok else 0.0,
            complete=ok,
            message=cycle["message"],
            retraced_states=cycle["retraced"],
        )


def empty_cycle(device: str, message: str) -> DeviceCycle:
    """The cycle of a device that could not be run (``message`` says why)."""
    empty = np.zeros(0)
    return DeviceCycle(device, empty, empty, empty, empty, complete=False, message=message)
