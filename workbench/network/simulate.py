"""Time integration of the lumped pneumatic network with snapping (hysteretic) chambers.

Units: mm, MPa (gauge unless "abs"), s, tonnes; 1 mbar = 1e-4 MPa; volumes mm^3; mass flows in
t/s; internally masses are carried as q = m R_air T (MPa mm^3, "pV units", R_air T in
mm^2/s^2), flows as F = m_dot R_air T (MPa mm^3/s).

Model of a node i with n_i identical actuators (law V_k(p) of one actuator on branch k) and a
dead volume V_d,i, holding air as an isothermal ideal gas:

    q_i = (p_i + p_atm) (n_i V_k(p_i) + V_d,i),      dq_i/dt = sum_edges F_in - sum F_out.

Edges carry F = (p_a,abs^2 - p_b,abs^2) / (2 R_hyd) (isothermal compressible laminar flow,
optionally with a quadratic loss, :mod:`workbench.network.channels`); the supply terminal
imposes the drive pressure, the atmosphere terminal p = 0 gauge.

State of a node ("mode"):

* on branch k: the state variable is p_i; dp_i/dt = F_net / (n V_k + V_d + p_abs n V_k'(p)).
  Events: p_i reaches p_hi(k) from below (snap-through onset), p_lo(k) from above (snap-back).
* snapping from branch k to branch j at the jump pressure p*: the chamber pressure stays at p*
  while the dome takes up (or gives back) the volume difference V_j(p*) - V_k(p*) as fast as
  the air can flow in (out): the state variable is the actuator volume V,
  dV/dt = F_net / (n p*_abs). Events: V reaches V_j(p*) (snap complete: continue on branch j at
  p*) or returns to V_k(p*) (aborted: back on branch k).

Why a gas-limited transfer and not an instantaneous jump: an instantaneous jump at fixed air
mass would expand (compress) the chamber air by V_j / V_k ~ 2.8, i.e. to ~ -600 mbar after a
snap-through (+1300 mbar after a snap-back), far beyond the other branch's own threshold; the
dome cannot complete its snap before the air has flowed. The transfer at the jump pressure is
mass-conserving, continuous in p, V and q, and traverses exactly the pressure-control p-V loop
of the law, so the dissipated energy per cycle, integral of p dV, equals that loop's area.

Integration: scipy ``solve_ivp`` (Radau by default), restarted at every drive discontinuity and
at every event (terminal events at the thresholds); the state also carries the cumulative
supply inflow, the cumulative outflow to atmosphere and the work integral of p dV per node, so
the mass balance can be checked to solver tolerance.

``gas.linearised = true`` replaces q by its linearisation about atmospheric pressure,
q = p_atm (n V(p) + V_d) + p (n V_0 + V_d) with V_0 = V(0) on the initial branch, and the flow
by F = p_atm (p_a - p_b) / R_hyd: with a linear law (V = v0 + C p) this is the exact linear RC
network C_i dp_i/dt = sum (p_a - p_b) / R with C_i = n C + (n v0 + V_d) / p_atm.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.integrate import solve_ivp

from workbench.network.channels import pv_flow
from workbench.network.drive import pieces, waveform
from workbench.network.settings import Network

SUPPLY, ATMOSPHERE = -1, -2


@dataclass
class Event:
    """One discrete transition of a node."""

    time: float
    node: str
    kind: str  # snap-through onset/complete/aborted, snap-back onset/complete/aborted
    branch_from: str
    branch_to: str
    pressure: float  # MPa gauge
    volume: float  # mm^3, one actuator
    detected: float = math.nan  # the integrator's state at detection (p for onsets, else V)

    def as_dict(self) -> dict:
        """JSON-friendly copy."""
        return {
            "time_s": self.time,
            "node": self.node,
            "kind": self.kind,
            "from": self.branch_from,
            "to": self.branch_to,
            "pressure_MPa": self.pressure,
            "volume_mm3": self.volume,
            "detected_state": self.detected,
        }


@dataclass
class RunResult:
    """Sampled solution of one run (one frequency)."""

    frequency: float
    node_names: list[str]
    edge_names: list[str]
    time: np.ndarray  # (S,)
    supply: np.ndarray  # (S,) MPa gauge
    pressure: np.ndarray  # (N, S) MPa gauge
    volume: np.ndarray  # (N, S) mm^3 of one actuator (0 without actuators)
    gas_volume: np.ndarray  # (N, S) n V + V_d, mm^3
    stored: np.ndarray  # (N, S) q = m R T (MPa mm^3)
    flow: np.ndarray  # (E, S) F = m_dot R T (MPa mm^3/s), from 'from' to 'to'
    branch_position: np.ndarray  # (N, S) 0..n_branches-1, fractional while snapping
    snap_mode: np.ndarray  # (N, S) 0 on a branch, +1 snapping through, -1 snapping back
    inflow: np.ndarray  # (S,) cumulative q from the supply
    outflow: np.ndarray  # (S,) cumulative q to the atmosphere
    work: np.ndarray  # (N, S) cumulative integral of p dV of one actuator (mJ)
    events: list[Event]
    rt: float
    stats: dict = field(default_factory=dict)

    @property
    def mass_flow(self) -> np.ndarray:
        """Edge mass flows (t/s)."""
        return self.flow / self.rt

    @property
    def stored_mass(self) -> np.ndarray:
        """Air mass per node (t)."""
        return self.stored / self.rt


class NetworkModel:
    """The ODE right-hand side, events and transitions of a :class:`Network`."""

    def __init__(self, net: Network):
        self.net = net
        self.n = len(net.nodes)
        idx = net.node_index()
        term = {"supply": SUPPLY, "atmosphere": ATMOSPHERE}
        self.edges = []
        rt = net.gas.rt
        for e in net.edges:
            quad = 0.0
            if e.loss_coefficient > 0:
                quad = e.loss_coefficient / (2.0 * rt * e.area**2)
            a = idx[e.a] if e.a in idx else term[e.a]
            b = idx[e.b] if e.b in idx else term[e.b]
            self.edges.append((a, b, e.resistance, quad))
        self.p_atm = net.gas.p_atm
        self.lin = net.gas.linearised
        self.n_act = [nd.actuators for nd in net.nodes]
        self.v_dead = [nd.dead_volume for nd in net.nodes]
        self.laws = [nd.law for nd in net.nodes]
        self.v_ref = []  # n V(0) + V_d on the initial branch (linearised storage)
        for nd in net.nodes:
            v0 = nd.law.volume(nd.initial_branch, 0.0) if nd.law else 0.0
            self.v_ref.append(nd.actuators * v0 + nd.dead_volume)
        n = self.n
        self.i_in, self.i_out, self.i_work = n, n + 1, n + 2
        self.lag = net.drive.lag
        self.i_reg = 2 * n + 2 if self.lag > 0 else None
        self.size = 2 * n + 2 + (1 if self.lag > 0 else 0)

    # -- state helpers ---------------------------------------------------------------------
    def initial(self, p_supply0: float) -> tuple[np.ndarray, list[tuple]]:
        """Initial state vector and modes."""
        y = np.zeros(self.size)
        modes = []
        for i, nd in enumerate(self.net.nodes):
            y[i] = nd.initial_pressure
            modes.append((0, nd.initial_branch))
        if self.i_reg is not None:
            y[self.i_reg] = p_supply0
        return y, modes

    def pressures(self, y, modes) -> list[float]:
        """Gauge node pressures (MPa) of a state."""
        return [y[i] if m[0] == 0 else m[3] for i, m in enumerate(modes)]

    def node_volume(self, i: int, y, mode) -> tuple[float, float]:
        """(Volume of one actuator, dV/dp) of node ``i``."""
        law = self.laws[i]
        if law is None:
            return 0.0, 0.0
        if mode[0] == 0:
            return law.eval(mode[1], y[i])
        return y[i], math.inf

    def stored(self, i: int, p: float, v: float) -> float:
        """Stored q = m R T of node ``i`` at gauge pressure p, actuator volume v (MPa mm^3)."""
        gas_v = self.n_act[i] * v + self.v_dead[i]
        if self.lin:
            return self.p_atm * gas_v + p * self.v_ref[i]
        return (p + self.p_atm) * gas_v

    def edge_flows(self, pg, ps) -> list[float]:
        """Edge flows F (MPa mm^3/s) for gauge node pressures ``pg`` and supply ``ps``."""
        out = []
        patm = self.p_atm
        for a, b, r, quad in self.edges:
            pa = ps if a == SUPPLY else (0.0 if a == ATMOSPHERE else pg[a])
            pb = ps if b == SUPPLY else (0.0 if b == ATMOSPHERE else pg[b])
            if self.lin:
                out.append(patm * (pa - pb) / r)
            else:
                out.append(pv_flow(pa + patm, pb + patm, r, quad))
        return out

    def make_rhs(self, modes, p_fun):
        """The right-hand side f(t, y) for fixed ``modes`` and supply setpoint ``p_fun``."""
        n, patm, lin = self.n, self.p_atm, self.lin
        edges, laws, n_act, v_dead, v_ref = (
            self.edges,
            self.laws,
            self.n_act,
            self.v_dead,
            self.v_ref,
        )
        i_in, i_out, i_work, i_reg, lag = self.i_in, self.i_out, self.i_work, self.i_reg, self.lag
        size = self.size

        def rhs(t, y):
            pg = [y[i] if modes[i][0] == 0 else modes[i][3] for i in range(n)]
            ps = y[i_reg] if i_reg is not None else p_fun(t)
            net = [0.0] * n
            f_in = 0.0
            f_out = 0.0
            for a, b, r, quad in edges:
                pa = ps if a == SUPPLY else (0.0 if a == ATMOSPHERE else pg[a])
                pb = ps if b == SUPPLY else (0.0 if b == ATMOSPHERE else pg[b])
                if lin:
                    f = patm * (pa - pb) / r
                elif quad == 0.0:
                    f = ((pa + patm) ** 2 - (pb + patm) ** 2) / (2.0 * r)
                else:
                    f = pv_flow(pa + patm, pb + patm, r, quad)
                if a >= 0:
                    net[a] -= f
                elif a == SUPPLY:
                    f_in += f
                else:
                    f_out -= f
                if b >= 0:
                    net[b] += f
                elif b == SUPPLY:
                    f_in -= f
                else:
                    f_out += f
            dy = np.zeros(size)
            for i in range(n):
                m = modes[i]
                law = laws[i]
                if m[0] == 0:
                    p = y[i]
                    if law is not None:
                        v, dv = law.eval(m[1], p)
                    else:
                        v, dv = 0.0, 0.0
                    if lin:
                        cap = patm * n_act[i] * dv + v_ref[i]
                    else:
                        cap = n_act[i] * v + v_dead[i] + (p + patm) * n_act[i] * dv
                    dp = net[i] / cap
                    dy[i] = dp
                    dy[i_work + i] = p * dv * dp
                else:
                    pabs = patm if lin else m[3] + patm
                    dvol = net[i] / (n_act[i] * pabs)
                    dy[i] = dvol
                    dy[i_work + i] = m[3] * dvol
            dy[i_in] = f_in
            dy[i_out] = f_out
            if i_reg is not None:
                dy[i_reg] = (p_fun(t) - y[i_reg]) / lag
            return dy

        return rhs

    def make_events(self, modes):
        """Terminal event functions for the current modes and their actions."""
        funcs, actions = [], []
        for i, m in enumerate(modes):
            law = self.laws[i]
            if law is None:
                continue
            if m[0] == 0:
                k = m[1]
                if math.isfinite(law.p_hi[k]):
                    funcs.append(_event(i, law.p_hi[k], +1))
                    actions.append(("through_onset", i))
                if math.isfinite(law.p_lo[k]):
                    funcs.append(_event(i, law.p_lo[k], -1))
                    actions.append(("back_onset", i))
            else:
                _, k, j, _p, v_from, v_to = m
                sgn = 1 if v_to > v_from else -1
                funcs.append(_event(i, v_to, sgn))
                actions.append(("complete", i))
                funcs.append(_event(i, v_from, -sgn))
                actions.append(("abort", i))
        return funcs, actions

    def transition(self, action, y, modes, t) -> Event:
        """Apply an event action in place (state y, modes); return the event record."""
        kind, i = action
        detected = float(y[i])
        law = self.laws[i]
        name = self.net.nodes[i].name
        m = modes[i]
        if kind in ("through_onset", "back_onset"):
            k = m[1]
            up = kind == "through_onset"
            p_star = law.p_hi[k] if up else law.p_lo[k]
            j = law.up_target[k] if up else law.down_target[k]
            v_from, v_to = law.volume(k, p_star), law.volume(j, p_star)
            modes[i] = (1, k, j, p_star, v_from, v_to)
            y[i] = v_from
            label = "snap-through onset" if up else "snap-back onset"
            return Event(t, name, label, law.names[k], law.names[j], p_star, v_from, detected)
        _, k, j, p_star, v_from, v_to = m
        up = j > k
        word = "snap-through" if up else "snap-back"
        if kind == "complete":
            modes[i] = (0, j)
            y[i] = p_star
            return Event(
                t, name, f"{word} complete", law.names[k], law.names[j], p_star, v_to, detected
            )
        modes[i] = (0, k)
        y[i] = p_star
        return Event(
            t, name, f"{word} aborted", law.names[j], law.names[k], p_star, v_from, detected
        )


def _event(i: int, level: float, direction: int):
    def g(t, y):
        return y[i] - level

    g.terminal = True
    g.direction = direction
    return g


def simulate(
    net: Network, frequency: float, cycles: int | None = None, samples_per_cycle: int | None = None
) -> RunResult:
    """Integrate the network over ``cycles`` drive periods at ``frequency`` (Hz).

    Returns samples on a uniform grid of ``samples_per_cycle`` points per period, the event
    list and the wall time in ``stats["wall_s"]``.
    """
    wall0 = time.perf_counter()
    model = NetworkModel(net)
    cycles = cycles or net.drive.cycles
    sp = samples_per_cycle or net.outputs.samples_per_cycle
    period = 1.0 / frequency
    t_end = cycles * period
    t_samples = np.arange(cycles * sp + 1) * (period / sp)
    t_samples[-1] = t_end
    segs = pieces(net.drive, frequency, t_end)
    y, modes = model.initial(segs[0][2](0.0))
    sol_cfg = net.solver
    atol = np.empty(model.size)
    ref_q = max(model.p_atm * (sum(model.v_ref) + 1.0), 1e-30)
    atol[:] = sol_cfg.rtol * ref_q * 1e-2
    atol[model.i_work : model.i_work + model.n] = sol_cfg.rtol * 1e-3
    if model.i_reg is not None:
        atol[model.i_reg] = sol_cfg.atol_pressure

    def set_node_atol():
        for i, m in enumerate(modes):
            atol[i] = sol_cfg.atol_pressure if m[0] == 0 else sol_cfg.atol_volume

    samples_t, samples_y, samples_modes = [], [], []
    events: list[Event] = []
    k_next = 0
    t = 0.0
    n_steps = 0
    n_rhs = 0
    same_time_events = 0
    for ta, tb, p_fun in segs:
        t = max(t, ta)
        while t < tb:
            set_node_atol()
            rhs = model.make_rhs(list(modes), p_fun)
            funcs, actions = model.make_events(modes)
            sol = solve_ivp(
                rhs,
                (t, tb),
                y,
                method=sol_cfg.method,
                rtol=sol_cfg.rtol,
                atol=atol,
                events=funcs or None,
                dense_output=True,
                max_step=period / 40.0,
            )
            if sol.status < 0:
                raise RuntimeError(f"network integration failed at t = {t:.6g} s: {sol.message}")
            n_steps += len(sol.t) - 1
            n_rhs += sol.nfev
            fired = [q for q, te in enumerate(sol.t_events or []) if len(te)]
            t_stop = sol.t[-1]
            last = t_stop >= t_end * (1 - 1e-14) and not fired
            k_stop = np.searchsorted(t_samples, t_stop, side="right" if last else "left")
            if k_stop > k_next:
                ts = t_samples[k_next:k_stop]
                samples_t.append(ts)
                samples_y.append(sol.sol(ts))
                samples_modes.append((len(ts), list(modes)))
                k_next = k_stop
            if fired:
                q = min(fired, key=lambda q: sol.t_events[q][0])
                te = float(sol.t_events[q][0])
                y = np.array(sol.y_events[q][0], dtype=float)
                same_time_events = same_time_events + 1 if te - t <= 1e-12 * period else 0
                if same_time_events > 20:
                    raise RuntimeError(f"chattering events at t = {te:.9g} s ({actions[q]})")
                events.append(model.transition(actions[q], y, modes, te))
                t = te
            else:
                y = sol.y[:, -1].copy()
                t = tb
    if k_next < len(t_samples):  # the end point when the last piece ended exactly on it
        samples_t.append(t_samples[k_next:])
        samples_y.append(np.repeat(y[:, None], len(t_samples) - k_next, axis=1))
        samples_modes.append((len(t_samples) - k_next, list(modes)))
    res = _assemble(model, net, frequency, samples_t, samples_y, samples_modes, events)
    res.stats.update(
        {"wall_s": time.perf_counter() - wall0, "steps": n_steps, "rhs_evaluations": n_rhs}
    )
    return res


def _assemble(model, net, frequency, samples_t, samples_y, samples_modes, events) -> RunResult:
    t = np.concatenate(samples_t)
    ys = np.concatenate(samples_y, axis=1)
    n, s = model.n, len(t)
    p = np.zeros((n, s))
    v = np.zeros((n, s))
    pos = np.zeros((n, s))
    smode = np.zeros((n, s), dtype=np.int8)
    col = 0
    for count, modes in samples_modes:
        sl = slice(col, col + count)
        for i, m in enumerate(modes):
            law = model.laws[i]
            if m[0] == 0:
                p[i, sl] = ys[i, sl]
                if law is not None:
                    v[i, sl] = law.volume_array(m[1], ys[i, sl])
                pos[i, sl] = m[1]
            else:
                _, k, j, p_star, v_from, v_to = m
                p[i, sl] = p_star
                v[i, sl] = ys[i, sl]
                frac = np.clip((ys[i, sl] - v_from) / (v_to - v_from), 0.0, 1.0)
                pos[i, sl] = k + (j - k) * frac
                smode[i, sl] = 1 if j > k else -1
        col += count
    if model.i_reg is not None:
        supply = ys[model.i_reg]
    else:
        supply = waveform(net.drive, frequency, t)
        if len(t) > 1:  # the end point belongs to the last piece (left limit at a jump)
            supply[-1] = waveform(net.drive, frequency, t[-1] - 1e-9 * (t[-1] - t[-2]))[0]
    n_act = np.array(model.n_act, dtype=float)[:, None]
    v_dead = np.array(model.v_dead, dtype=float)[:, None]
    gas_v = n_act * v + v_dead
    if model.lin:
        stored = model.p_atm * gas_v + p * np.array(model.v_ref)[:, None]
    else:
        stored = (p + model.p_atm) * gas_v
    flows = np.array([model.edge_flows(p[:, c], supply[c]) for c in range(s)]).T
    flows = flows.reshape(len(model.edges), s)
    return RunResult(
        frequency=frequency,
        node_names=[nd.name for nd in net.nodes],
        edge_names=[e.name for e in net.edges],
        time=t,
        supply=np.asarray(supply, dtype=float),
        pressure=p,
        volume=v,
        gas_volume=gas_v,
        stored=stored,
        flow=flows,
        branch_position=pos,
        snap_mode=smode,
        inflow=ys[model.i_in].copy(),
        outflow=ys[model.i_out].copy(),
        work=ys[model.i_work : model.i_work + n].copy(),
        events=events,
        rt=net.gas.rt,
    )
