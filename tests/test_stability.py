"""Inertia-based stability on the thick sphere: the pressure maximum is a pressure limit point.

Under volume control the sphere (B/A = 1.1) is stable all along; under pressure control it is
unstable past the pressure maximum (V/V0 = 2.90); under gas control with V_dead = 50 V0 it is
unstable only where m(V) = (p + p_atm)(V + V_dead) decreases (V/V0 = 3.69 to 12.85 on the exact
curve).
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from mpi4py import MPI
from petsc4py import PETSc

from workbench.cavity import P_ATM, GasControl, PressureControl
from workbench.relaxation import RelaxationTerm
from workbench.stability import InertiaProbe, classify
from workbench.stepping import PathFollower
from workbench.verify_sphere import SphereCase, build_problem

V0 = 4.0 / 3.0 * math.pi


def test_unstable_counts_and_critical_points_on_the_sphere(comm):
    for formulation in ("mixed", "displacement"):
        problem, _ = build_problem(comm, SphereCase(size=0.4, formulation=formulation))
        probe = InertiaProbe(problem)
        pivots = [probe.negative_pivots()]
        volumes = [problem.cavity_volume()]
        pressures = [problem.cavity_pressure()]

        def on_point(pb, point, pivots=pivots, volumes=volumes, pressures=pressures, probe=probe):
            pivots.append(probe.negative_pivots())
            volumes.append(point.volume)
            pressures.append(point.pressure)

        PathFollower(problem, on_point=on_point, show_progress=False).follow(
            np.linspace(V0, 5.0 * V0, 21)[1:]
        )
        result = classify(pivots, volumes, pressures, dead_volume=50 * V0, p_atm=P_ATM)
        v = np.array(volumes) / V0
        unstable = result["unstable"]
        assert np.all(unstable["volume"] == 0)
        assert np.all(unstable["pressure"][v < 2.7] == 0)
        assert np.all(unstable["pressure"][v > 3.1] == 1)
        assert np.all(unstable["gas"][v < 3.5] == 0)
        assert np.all(unstable["gas"][(v > 3.9) & (v < 5.0)] == 1)
        points = {(e["device"], e["type"]) for e in result["critical_points"]}
        assert points == {("pressure", "limit point"), ("gas", "limit point")}
        (p_event,) = [e for e in result["critical_points"] if e["device"] == "pressure"]
        assert 2.6 < p_event["volume"] / V0 < 3.2
        probe.destroy()


def test_device_borders_count_what_the_path_slope_formulas_count(comm):
    # Two derivations of the unstable modes per device: from the volume-controlled count and
    # the path slope dV/dp (Haynsworth, the determinant lemma: `classify`), and from each
    # device's own symmetric bordered matrix (pressure [[K, 0], [0, 1]], gas
    # [[K, -b], [-b^T, -1/(k c)]]) minus its count at rest. They must agree at every state
    # away from the critical points (there the path slope is a finite difference).
    problem, _ = build_problem(comm, SphereCase(size=0.4, formulation="mixed"))
    probe = InertiaProbe(problem)
    gas = (50 * V0, P_ATM)
    counts = {d: [probe.negative_pivots(device=d, gas=gas)] for d in ("volume", "pressure", "gas")}
    volumes, pressures = [problem.cavity_volume()], [problem.cavity_pressure()]

    def on_point(pb, point):
        for d in counts:
            counts[d].append(probe.negative_pivots(device=d, gas=gas))
        volumes.append(point.volume)
        pressures.append(point.pressure)

    PathFollower(problem, on_point=on_point, show_progress=False).follow(
        np.linspace(V0, 5.0 * V0, 21)[1:]
    )
    result = classify(counts["volume"], volumes, pressures, dead_volume=gas[0], p_atm=P_ATM)
    v = np.array(volumes) / V0
    away = (np.abs(v - 2.90) > 0.25) & (np.abs(v - 3.69) > 0.25)
    for device in ("pressure", "gas"):
        own = np.array(counts[device]) - counts[device][0]
        assert np.array_equal(own[away], result["unstable"][device][away]), device
    assert np.any(np.array(counts["pressure"])[v > 3.1] > counts["pressure"][0])
    probe.destroy()


@pytest.mark.mpi
def test_the_newton_factorisation_is_the_probe_of_the_state_it_reached(comm, monkeypatch):
    # Under volume control the solver factorises the probe's matrix [[K, -b], [-b^T, 0]] by
    # LDL^T (MUMPS, no ScaLAPACK root: the inertia exact also on 2 ranks). With Jacobian
    # reuse (as the actuator's cycles run) its last fresh Jacobian is at an iterate x_j next
    # to the converged state: the held factorisation is A(x_j)'s (its solve's residual with
    # A(x_j) 1e-10, not with the state's A), and it stands for the state's probe: the same
    # count, and a tangent refined against the state's own matrix to within 2e-4 of the
    # probe's (measured 6.1e-5, the refinement stops at a correction of 1e-3; A_j^-1 alone:
    # 1.3e-2). It does not stand for a state far from x_j (the window: 10 % of the step from
    # the last recorded state), nor where its count is not the recorded state's; pressure
    # control (a non-symmetric Jacobian) is factorised by LU, and a Jacobian with an acting
    # relaxation term (symmetric, but not the probe's) is no probe. Also under mpirun -n 2.
    problem, _ = build_problem(
        comm, SphereCase(size=0.4, formulation="mixed"), extra_residual=RelaxationTerm()
    )
    system = problem.system
    system.enable_jacobian_reuse(0.5, 5)
    probe = InertiaProbe(problem)
    assert probe.newton_count("volume") is None  # nothing counted yet
    at_rest = probe.negative_pivots()
    probe.note_recorded(at_rest)
    x_rest = problem.get_state()
    PathFollower(problem, show_progress=False).follow([1.5 * V0])
    pc = system.snes.getKSP().getPC()
    assert pc.getType() == "cholesky"
    x_j, count, serial = system.factorisation("volume")
    x_end = problem.get_state()
    assert problem.max_displacement_change(x_end, x_j) > 0.0  # x_j is not the state
    factorisations = probe.factorisations
    assert count == at_rest
    assert probe.newton_count("volume") == at_rest
    assert (probe.factorisations, probe.newton_counts) == (factorisations, 1)
    assert probe.newton_count("pressure") is None
    newton_slope = probe.tangent("volume")
    rhs, w, r = probe.matrix.createVecs() + (probe.matrix.createVecLeft(),)
    rhs.set(0.0)
    if system.owns_multiplier:
        rhs.setValue(system.n_global, 1.0)
    rhs.assemble()
    assert system.solve_with_factorisation(serial, rhs, w)
    unrefined = -w.getArray(readonly=True) / problem.symmetry_factor

    def residual_with_matrix_at(x) -> float:
        problem.set_state(x)
        probe.negative_pivots()  # assembles A(x) into probe.matrix
        probe.matrix.mult(w, r)
        r.axpy(-1.0, rhs)
        return r.norm() / rhs.norm()

    assert residual_with_matrix_at(x_j) < 1e-9  # the held factorisation is A(x_j)'s
    assert residual_with_matrix_at(x_end) > 1e-6
    assert probe.negative_pivots() == at_rest
    slope = probe.tangent("volume")
    size = problem.max_displacement(slope)
    assert problem.max_displacement(newton_slope - slope) < 2e-4 * size
    assert problem.max_displacement(unrefined - slope) > 1e-3 * size  # refinement needed
    # Halfway back: the factorisation's iterate lies half a step away, outside the window.
    problem.set_state(0.5 * (x_rest + x_end))
    assert probe.newton_count("volume") is None
    problem.set_state(x_end)
    assert probe.newton_count("volume") == at_rest  # counted at this very state
    # A count that is not the recorded state's is counted anew.
    with monkeypatch.context() as patch:
        patch.setattr(system, "factorisation", lambda kind: (x_j, count + 1, serial))
        problem.set_state(x_end + 1e-9)  # another state, the window holds
        assert probe.newton_count("volume") is None
    # An acting relaxation term: LDL^T, but not the probe's matrix; at sigma = 0 it is.
    term = problem._extra_residual
    term.start.x.array[:] = problem.state.x.array  # a pseudo-time step from this state
    term.shift.value = 0.01
    problem.control.target *= 1.001
    assert problem.solve().converged
    assert pc.getType() == "cholesky" and system.factorisation("volume") is None
    term.shift.value = 0.0
    problem.control.target *= 1.001
    assert problem.solve().converged
    assert system.factorisation("volume") is not None
    system._recover_factorisation(0)  # a new analysis: the factorisation is gone
    assert system.factorisation("volume") is None
    problem.control = PressureControl(target=1.01 * problem.cavity_pressure())
    assert problem.solve().iterations > 0
    assert pc.getType() == "lu"
    assert system.factorisation("volume") is None
    for vec in (rhs, w, r):
        vec.destroy()
    probe.destroy()


@pytest.mark.mpi
def test_probe_tangent_is_the_path_derivative(comm):
    # The tangent from the stability probe's factorisation (one pair of triangular solves)
    # against the central difference of two solved neighbours, (x(c + d) - x(c - d)) / 2d
    # (its error O(d^2), d = 1e-4 c): under volume control at V = 2 V0 and under pressure
    # control at the same state (near the pressure maximum) and under gas control there (the
    # control the gas amount m, a dead volume of 2 V0), displacement and pressure parts.
    # Measured: 1.9e-9 (volume), 3.7e-7 (pressure; 3.7e-5 at d = 1e-3 c: the O(d^2) of the
    # difference) and 4.5e-9 (gas) of the largest entry; tolerance 1e-5. Also under mpirun -n 2.
    problem, _ = build_problem(comm, SphereCase(size=0.4, formulation="mixed"))
    probe = InertiaProbe(problem)
    PathFollower(problem, show_progress=False).follow([2.0 * V0])
    x_mid = problem.get_state()
    p_mid = problem.cavity_pressure()

    def largest(x):
        dofs = problem.displacement_dofs_owned
        return comm.allreduce(float(np.max(np.abs(x[dofs]), initial=0.0)), op=MPI.MAX)

    gas = (2.0 * V0, P_ATM)  # dead volume, atmospheric pressure
    m_mid = (p_mid + P_ATM) * (problem.cavity_volume() + gas[0])
    for device, c_mid in (("volume", 2.0 * V0), ("pressure", p_mid), ("gas", m_mid)):
        if device == "pressure":
            problem.control = PressureControl(target=p_mid)
        if device == "gas":
            problem.control = GasControl(target=m_mid, dead_volume=gas[0], p_atm=gas[1])
        problem.control.target = c_mid
        problem.set_state(x_mid)
        probe.negative_pivots(device=device, gas=gas)
        slope = probe.tangent(device)
        other = "pressure" if device == "volume" else "volume"
        assert probe.tangent(other) is None  # not the factorised device's matrix
        ends = []
        for c in (0.9999 * c_mid, 1.0001 * c_mid):
            problem.control.target = c
            problem.set_state(x_mid + (c - c_mid) * slope)
            assert problem.solve().converged
            ends.append(problem.get_state())
        secant = (ends[1] - ends[0]) / (0.0002 * c_mid)
        assert largest(slope - secant) < 1e-5 * largest(secant), device
        dp = problem.system.multiplier_from_array(slope)
        dp_secant = problem.system.multiplier_from_array(secant)
        assert abs(dp - dp_secant) < 1e-5 * abs(dp_secant), (device, dp, dp_secant)
    assert probe.tangent("pressure") is None  # the state moved: not the factorised one
    # A failed factorisation (MUMPS made to stop on ICNTL(23) = 1 MB) gives no tangent.
    options = PETSc.Options()
    options[f"{probe.prefix}mat_mumps_icntl_23"] = 1
    probe.ksp.reset()
    probe.ksp.setFromOptions()
    probe.negative_pivots(device="pressure")
    assert probe.ksp.getPC().getFailedReason() != 0
    assert probe.tangent("pressure") is None
    del options[f"{probe.prefix}mat_mumps_icntl_23"]
    probe.destroy()


def test_the_step_energy_check_tells_a_jump_between_branches_from_a_step_along_one():
    # PathFollower._energy_mismatch (the device cycle's steps): along one equilibrium branch
    # U_1 - U_0 = int p dV, which the trapezoidal rule gives to O(dV^3 p''); a step that ends
    # on another branch changes U by the energy a jump between them would release as well.
    # Measured (session 21, the reference dome on 2 ranks, before the check): a step of
    # -0.0092 mm^3 at the snap-back fold converged from 8.748 onto 10.670 mbar, U -7.28e-3 mJ
    # against the trapezoid's -8.9e-6 mJ, and the cycle went on without the snap (H 12.5
    # instead of 15.2 %). Not flagged: a linear branch (the trapezoid exact) and a step of
    # 0.7 of the way to a fold, p = p_f - b sqrt(V_f - V) (the fold guard's largest before
    # session 29, now 0.5; the trapezoid off by 0.24 % of int p dV there). Flagged since
    # session 31 (ENERGY_MISMATCH 0.25, was 0.5): a step across a narrow volume fold (map
    # point s = 0.75, t = 0.15 with Anderson-mixed chord iterations: V - V0 = 22.34 -> 28.21
    # mm^3, 4.311 -> 2.568 mbar, U up by 1.145e-3 mJ against int p dV 2.020e-3 mJ: 0.43),
    # where the cycle has a snap (at 24.6 mm^3, 6.8e-4 mJ released).
    step = PathFollower._energy_mismatch  # (V, p, U) before and after the step
    u_landed = 0.0832033
    jump = step((282.4868, 8.748e-4, u_landed + 7.28e-3), (282.4776, 1.0670e-3, u_landed))
    assert jump is not None
    assert jump[0] == pytest.approx(-7.28e-3, rel=1e-9)
    assert jump[1] == pytest.approx(-8.93e-6, rel=1e-3)
    u_far = 0.0117182
    narrow = step((187.7492, 4.311e-4, u_far - 1.145e-3), (193.6225, 2.568e-4, u_far))
    assert narrow is not None and narrow[1] == pytest.approx(2.020e-3, rel=1e-3)
    k, v_rest = 2e-4, 165.0  # linear branch p = k (V - V_rest), U = k (V - V_rest)^2 / 2
    branch = [(v, k * (v - v_rest), 0.5 * k * (v - v_rest) ** 2) for v in (200.0, 240.0)]
    assert step(*branch) is None
    p_f, b, v_f, d = 1e-3, 1e-4, 300.0, 1.0  # towards a fold at V_f from V_f - d

    def near_fold(v):
        # U relative to V_f - d: int p dV = p_f (V - V0) + (2/3) b ((V_f - V)^1.5 - d^1.5)
        return (
            v,
            p_f - b * math.sqrt(v_f - v),
            p_f * (v - v_f + d) + (2 / 3) * b * ((v_f - v) ** 1.5 - d**1.5),
        )

    assert step(near_fold(v_f - d), near_fold(v_f - 0.3 * d)) is None


class CountsAlongAPath:
    """A stand-in antisymmetric probe: the count at recorded state i is ``counts[i]``.

    The source problem's state array holds its index, as the real one holds the field.
    """

    def __init__(self, counts):
        self.counts = counts
        self.factorised = []  # the states factorised, in order
        self.source = SimpleNamespace(
            state=SimpleNamespace(x=SimpleNamespace(array=None)),
            pressure=SimpleNamespace(value=0.0),
        )

    def at(self, index: int):
        self.source.state.x.array = np.array([float(index)])
        self.source.pressure.value = 1e-3 * index

    def negative_pivots(self, field_block=None):
        return self.count_at(self.source.state.x.array, float(self.source.pressure.value))

    def count_at(self, values, pressure):
        index = int(values[0])
        assert pressure == pytest.approx(1e-3 * index)  # the state's own pressure
        self.factorised.append(index)
        return self.counts[index]


def run_schedule(counts, stride):
    """Record a path with the counts through MirrorSchedule: the records and the probe."""
    from workbench.stability import MirrorSchedule

    probe, records = CountsAlongAPath(counts), []
    schedule = MirrorSchedule(probe, records, stride)
    for index in range(len(counts)):
        probe.at(index)
        count, counted = schedule.count(index)
        records.append({"antisymmetric_negative_pivots": count, "antisymmetric_counted": counted})
    schedule.finish()
    return records, probe


def test_mirror_schedule_finds_the_unstable_window_exactly():
    # The reference cycle's pattern (71 states; n0 = 1779, one antisymmetric mode unstable at
    # states 41-44): every other state is factorised, plus the two states next to the
    # changes; the counts of all states are the exact ones.
    counts = [1779] * 41 + [1780] * 4 + [1779] * 26
    records, probe = run_schedule(counts, stride=2)
    assert [r["antisymmetric_negative_pivots"] for r in records] == counts
    assert probe.factorised == [*range(0, 43, 2), 41, 44, 46, 45, *range(48, 71, 2)]
    counted = [i for i, r in enumerate(records) if r["antisymmetric_counted"]]
    assert counted == sorted(probe.factorised) and len(counted) == 38
    # A last skipped state is counted at the end; stride 1 counts every state.
    records, probe = run_schedule([0, 0, 0, 0, 1], stride=3)
    assert probe.factorised == [0, 3, 4] and records[4]["antisymmetric_counted"] == 1
    assert [r["antisymmetric_negative_pivots"] for r in records] == [0, 0, 0, 0, 1]
    records, probe = run_schedule([0, 0, 1, 1, 1], stride=3)  # a change: both filled in
    assert probe.factorised == [0, 3, 1, 2, 4]
    assert [r["antisymmetric_negative_pivots"] for r in records] == [0, 0, 1, 1, 1]
    records, probe = run_schedule(counts, stride=1)
    assert probe.factorised == list(range(71))
    # What it cannot see: a mode unstable at one skipped state only (documented).
    records, _ = run_schedule([0, 1, 0], stride=2)
    assert [r["antisymmetric_negative_pivots"] for r in records] == [0, 0, 0]
