"""The core solver against the exact thick-sphere inflation, and its invariants.

Octant of A = 1, B = 1.1 (mm), mu = 1 MPa; pressure maximum at V/V0 = 2.90, P = 0.11801 mu.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from petsc4py import PETSc

from workbench.bordered import SolveResult
from workbench.cavity import P_ATM, GasControl, VolumeControl
from workbench.config import SettingsError
from workbench.exact import thick_sphere_pressure
from workbench.problem import Formulation
from workbench.stability import InertiaProbe
from workbench.stepping import (
    PathFollower,
    StepSettings,
    _extrapolate_with_slopes,
    is_easy,
    predict_fold,
    predict_fold_from_rates,
)
from workbench.verify_sphere import SphereCase, build_problem, run_sphere

V0 = 4.0 / 3.0 * math.pi


def test_reference_cavity_volume_of_curved_mesh(comm):
    # Curved P2 octant: the Nanson volume of the undeformed mesh is 4/3 pi A^3 to 1e-5
    # (measured: 1.4e-5 at h = 0.2, 1.5e-6 at h = 0.1).
    problem, _ = build_problem(comm, SphereCase(size=0.1))
    assert problem.cavity_volume() == pytest.approx(V0, rel=1e-5)
    assert problem.cavity_pressure() == 0.0


def test_volume_control_through_pressure_maximum(comm):
    case = SphereCase(size=0.2, formulation="mixed", kappa_over_mu=1e4, steps=30)
    r = run_sphere(comm, case, show_progress=False)
    assert r["status"] == "complete"
    assert r["volume"][-1] == pytest.approx(3.5 * V0, rel=1e-10)
    # The path passes the maximum: pressure rises then falls.
    p = np.array(r["pressure"])
    assert 0 < np.argmax(p) < len(p) - 1
    # Error at the step nearest the exact maximum <= 1e-3 (measured 5.6e-5), everywhere <= 2e-3.
    assert abs(r["error_at_pmax"]) <= 1e-3
    assert r["max_abs_relative_error"] <= 2e-3
    # Energy balance: \int p dV (Simpson) equals the stored energy to 1e-4 of its maximum.
    assert r["energy_balance_error"] <= 1e-4
    # Every requested step was reached, with few Newton iterations on average.
    assert sum(r["requested"]) == case.steps + 1
    assert r["newton_iterations"] <= 4 * case.steps


def test_error_decreases_under_refinement(comm):
    # kappa/mu = 1e6 (mixed) so that the compressibility error (~ mu/kappa) does not mask the
    # discretisation error. Measured: 7.1e-5 (h = 0.4), 6.5e-6 (h = 0.1).
    errors = []
    for h in (0.4, 0.1):
        case = SphereCase(size=h, formulation="mixed", kappa_over_mu=1e6, steps=10)
        errors.append(abs(run_sphere(comm, case, show_progress=False)["error_at_pmax"]))
    assert errors[1] < 0.3 * errors[0]
    assert errors[1] < 2e-5


@pytest.mark.parametrize(
    "variant",
    [
        # P2-P0 (one p_s per cell). Measured: max error 2.81e-4 (P2-P1: 2.80e-4), energy
        # balance 2.4e-5. At the exact maximum the cellwise pressure is less accurate (10 steps:
        # 1.9e-4 at h = 0.4 and 2.1e-4 at h = 0.1, P2-P1 6e-6 and 1e-6): the octant has one cell
        # through the wall, and one constant per cell cannot follow the through-thickness
        # variation of the exact pressure.
        {"pressure_element": "P0"},
        # P2-P1 without the isochoric split (W_dev = mu/2 (tr C - 3 - 2 ln J)): the exact
        # solution is the incompressible limit of both splits. Measured: max error 2.81e-4
        # (split: 2.80e-4), energy balance 2.4e-5 (both).
        {"split": "none"},
    ],
    ids=["P2-P0", "unsplit"],
)
def test_mixed_variants_match_the_exact_sphere(comm, variant):
    # kappa/mu = 1e6, h = 0.4, 30 steps along the volume-controlled path.
    case = SphereCase(size=0.4, kappa_over_mu=1e6, steps=30, **variant)
    r = run_sphere(comm, case, show_progress=False)
    assert r["status"] == "complete"
    assert r["max_abs_relative_error"] <= 4e-4
    assert r["energy_balance_error"] <= 1e-4


def test_pressure_control_matches_volume_control_and_stops_at_the_maximum(comm):
    case = SphereCase(size=0.3, control="pressure", pressure_ratio=1.1, steps=11)
    r = run_sphere(comm, case, show_progress=False)
    assert r["status"] == "stopped"
    assert "pressure limit point" in r["message"]
    p_max = r["pressure_maximum_exact"]
    # It stops within 2e-3 of the exact maximum (the mesh's own maximum is ~1e-3 off).
    assert r["pressure"][-1] == pytest.approx(p_max, rel=2e-3)
    assert r["pressure"][-1] < p_max * 1.001
    # The same discrete problem under volume control, at the pressure-controlled volumes,
    # gives the same pressures to solver tolerance.
    volumes = np.array(r["volume"])[[3, 6, 9]]
    problem, _ = build_problem(comm, SphereCase(size=0.3, control="volume"))
    follower = PathFollower(problem, show_progress=False)
    path = follower.follow(volumes)
    got = path.array("pressure")[path.array("requested")]
    np.testing.assert_allclose(got, np.array(r["pressure"])[[3, 6, 9]], rtol=1e-8)


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_fold_prediction_is_exact_for_a_quadratic_path(direction):
    # c(s) = c* - direction (s - s*)^2 through three states ahead of the fold: c* and s* exact
    # (to round-off); the near-side arc length of a control value inverts c(s).
    arcs = [0.1, 0.25, 0.45]
    controls = [2.0 - direction * (s_ - 0.8) ** 2 for s_ in arcs]
    fold = predict_fold(arcs, controls)
    assert fold.control == pytest.approx(2.0, abs=1e-12)
    assert fold.arc == pytest.approx(0.8, abs=1e-12)
    assert fold.arc_at(2.0 - direction * 0.01) == pytest.approx(0.7, abs=1e-12)
    # A path that does not bend back (a straight line, or curving away) has no fold ahead.
    assert predict_fold(arcs, [3.0 * s_ for s_ in arcs]) is None
    assert predict_fold(arcs, [2.0 + direction * (s_ + 0.1) ** 2 for s_ in arcs]) is None


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_fold_prediction_from_two_tangents_is_exact_for_a_quadratic_path(direction):
    # The same path from two states and their rates |dc/ds| (as the tangents dx/dc give them):
    # c*, s* and the curvature exact to round-off; a path curving away has no fold ahead.
    arcs = [0.25, 0.45]
    controls = [2.0 - direction * (s_ - 0.8) ** 2 for s_ in arcs]
    rates = [2.0 * (0.8 - s_) for s_ in arcs]
    fold = predict_fold_from_rates(arcs, controls, rates)
    assert fold.control == pytest.approx(2.0, abs=1e-12)
    assert fold.arc == pytest.approx(0.8, abs=1e-12)
    assert fold.arc_at(2.0 - direction * 0.01) == pytest.approx(0.7, abs=1e-12)
    away = [2.0 + direction * (s_ + 0.1) ** 2 for s_ in arcs]
    assert predict_fold_from_rates(arcs, away, [2.0 * (s_ + 0.1) for s_ in arcs]) is None


def test_hermite_predictor_is_exact_for_cubic_paths():
    # x(c) cubic: the two-tangent (cubic Hermite) extrapolation is exact; x(c) quadratic: the
    # one-tangent version (through the last two states with the last slope) is exact.
    def cubic(c):
        return np.array([1.0 + 2.0 * c - c**2 + 0.5 * c**3, -(c**3)])

    def slope(c):
        return np.array([2.0 - 2.0 * c + 1.5 * c**2, -3.0 * c**2])

    history = [(0.3, cubic(0.3)), (0.5, cubic(0.5))]
    got = _extrapolate_with_slopes(history, [slope(0.3), slope(0.5)], 0.8)
    np.testing.assert_allclose(got, cubic(0.8), rtol=1e-13)
    quadratic = [(c, np.array([c**2 - 3.0 * c])) for c in (0.3, 0.5)]
    got = _extrapolate_with_slopes(quadratic, [None, np.array([2 * 0.5 - 3.0])], 0.8)
    np.testing.assert_allclose(got, [0.8**2 - 2.4], rtol=1e-13)
    assert _extrapolate_with_slopes(history, [slope(0.3), None], 0.8) is None


def test_fold_guard_finds_the_pressure_maximum_with_fewer_failed_steps(comm):
    # Pressure control up to 1.1 x the exact maximum: without the guard the maximum is found by
    # failed, halved steps; with it the steps shrink ahead of the predicted fold and one step
    # across confirms it. Both stop at the same maximum (2e-3, as above); the guard needs at most
    # half the failed solves (measured: 1 against 12 at min_step 1e-3 x the step).
    case = SphereCase(size=0.4, control="pressure", pressure_ratio=1.1, steps=11)
    runs = {
        guard: run_sphere(
            comm, case, step_settings=StepSettings(fold_guard=guard), show_progress=False
        )
        for guard in (False, True)
    }
    p_max = runs[True]["pressure_maximum_exact"]
    failed = {}
    for guard, r in runs.items():
        assert r["status"] == "stopped" and "pressure limit point" in r["message"]
        assert r["pressure"][-1] == pytest.approx(p_max, rel=2e-3)
        failed[guard] = r["solves"] - (len(r["pressure"]) - 1)
    assert runs[True]["pressure"][-1] == pytest.approx(runs[False]["pressure"][-1], rel=2e-4)
    assert failed[True] <= 0.5 * failed[False]


def test_the_probes_tangent_makes_the_fold_guard_cheaper(comm):
    # Pressure control of the sphere with the fold guard, the tangents from the stability
    # probe's factorisation (the device cycle's wiring): the same maximum as without them,
    # in fewer solves and Newton iterations (measured: 19 solves, 53 its against 21 and 61;
    # a sign error in the fold branch's dx/ds took 42 and 203).
    counts = {}
    for use in (False, True):
        case = SphereCase(size=0.4, control="pressure", pressure_ratio=1.1, steps=11)
        problem, _ = build_problem(comm, case)
        probe = InertiaProbe(problem)
        follower = PathFollower(
            problem,
            StepSettings(fold_guard=True),
            on_point=lambda pb, point, probe=probe: probe.negative_pivots(device="pressure"),
            show_progress=False,
            tangent=(lambda probe=probe: probe.tangent("pressure")) if use else None,
        )
        solves = []
        solve_at = follower._solve_at

        def counted(control, target, guess, solve_at=solve_at, solves=solves):
            ok, result, wall = solve_at(control, target, guess)
            solves.append(result.iterations)
            return ok, result, wall

        follower._solve_at = counted
        p_max = case.exact_maximum()[2]
        path = follower.follow(np.linspace(0.0, 1.1 * p_max, 12)[1:])
        assert path.status == "stopped" and path.fold_predicted
        assert "This is a pressure limit point" in path.message
        assert path.points[-1].pressure == pytest.approx(p_max, rel=2e-3)
        counts[use] = (len(solves), sum(solves), path.points[-1].pressure)
        probe.destroy()
    assert counts[True][2] == pytest.approx(counts[False][2], rel=1e-4)
    assert counts[True][0] <= counts[False][0] and counts[True][1] < counts[False][1]


def test_the_probes_gas_tangent_makes_gas_control_cheaper(comm):
    # Gas control of the sphere (V_dead = 50 V0) up to 0.9 of the way to its limit point m*
    # in 7 requested steps, the tangents from the probe's gas factorisation (the device
    # cycle's wiring) or none: the same end state (solver tolerance) in fewer Newton
    # iterations with them (measured: 7 states, 15 iterations against 19).
    counts, ends = {}, {}
    for use in (False, True):
        case = SphereCase(size=0.4, control="gas", dead_volume_ratio=50.0)
        problem, _ = build_problem(comm, case)
        gas = (problem.control.dead_volume, problem.control.p_atm)
        probe = InertiaProbe(problem)
        follower = PathFollower(
            problem,
            StepSettings(),
            on_point=lambda pb, point, probe=probe, gas=gas: probe.negative_pivots(
                device="gas", gas=gas
            ),
            show_progress=False,
            tangent=(lambda probe=probe: probe.tangent("gas")) if use else None,
        )
        probe.negative_pivots(device="gas", gas=gas)  # the rest state's tangent
        volumes = np.linspace(V0, 5.0 * V0, 4001)
        m = (thick_sphere_pressure(volumes, 1.0, 1.1, 1.0) + P_ATM) * (volumes + gas[0])
        m_rest, m_star = float(problem.control.target), float(np.max(m))
        path = follower.follow(np.linspace(m_rest, m_rest + 0.9 * (m_star - m_rest), 8)[1:])
        assert path.status == "complete"
        counts[use] = (len(path.points), sum(p.iterations for p in path.points))
        ends[use] = problem.cavity_volume()
        probe.destroy()
    assert ends[True] == pytest.approx(ends[False], rel=1e-9)
    assert counts[True][1] < counts[False][1]


def test_towards_a_fold_no_step_returns_to_a_control_that_failed(comm, monkeypatch):
    # Pressure control of the sphere with the fold guard, Newton made to fail above
    # p = 0.105 mu (a limit the guard cannot predict: it sees the true maximum 0.118 mu ahead).
    # Every solve's target and outcome is logged: after a failure, no step goes back to (or
    # past) a control that failed while more than 2 min_step are left (the code before this
    # rule tried 0.106211 twice in a row, 13 failures in 27 solves against 8 in 18), and the
    # stop is within min_step of the limit.
    wall, attempts = 0.105, []
    solve_at = PathFollower._solve_at

    def walled(self, control, target, guess):
        ok, result, wall_time = solve_at(self, control, target, guess)
        if target > wall:
            ok, result.reason = False, "no equilibrium above the wall"
        attempts.append((target, ok))
        return ok, result, wall_time

    monkeypatch.setattr(PathFollower, "_solve_at", walled)
    case = SphereCase(size=0.4, control="pressure", pressure_ratio=1.1, steps=11)
    r = run_sphere(comm, case, step_settings=StepSettings(fold_guard=True), show_progress=False)
    min_step = 1e-3 * r["pressure_maximum_exact"] * 1.1 / 11
    assert r["status"] == "stopped"
    assert wall - min_step < r["pressure"][-1] <= wall
    # The stop is reported as Newton failing short of the predicted maximum (0.118 mu, ~120
    # minimum steps ahead), not as the limit point.
    assert "minimum steps short of the limit point" in r["message"], r["message"]
    assert "This is a pressure limit point" not in r["message"]
    c, failed = 0.0, math.inf
    for target, ok in attempts:
        if failed - c > 2.0 * min_step:
            assert target < failed, (target, failed, c)
        if ok:
            c = target
        else:
            failed = min(failed, target)
    assert sum(not ok for _, ok in attempts) <= 10


def test_a_solver_failure_on_a_smooth_branch_is_not_called_a_limit_point(comm):
    # Volume control of the sphere (no limit point): past V = 1.25 V0 Newton is given a
    # tolerance it cannot reach, so every further step fails down to the minimum step. The stop
    # is reported as a solver failure: the last states do not bend back towards an extremum.
    problem, _ = build_problem(comm, SphereCase(size=0.4, control="volume"))
    v0 = problem.cavity_volume()

    def cripple(pb, point):
        if point.volume > 1.25 * v0:
            pb.system.snes.setTolerances(rtol=1e-30, atol=0.0, max_it=2)

    follower = PathFollower(problem, StepSettings(max_step=0.1 * v0), on_point=cripple,
                            show_progress=False)  # fmt: skip
    path = follower.follow([2.0 * v0])
    assert path.status == "stopped" and path.fold_predicted is False
    assert "solver failure" in path.message and "This is a volume limit point" not in path.message
    assert len(path.points) >= 3


def test_gas_control_follows_then_jumps_where_the_gas_cannot_hold(comm):
    # Isothermal gas, V_dead = 50 V0. Criterion: along the volume-controlled path the gas amount
    # m(V) = (p + p_atm)(V + V_dead) has a maximum m* (dm/dV = 0, at V/V0 = 3.69 on the exact
    # curve). Gas control follows the path up to m*, then jumps to the far equilibrium with the
    # same m (exact: V/V0 = 12.85).
    case = SphereCase(size=0.3, control="gas", dead_volume_ratio=50.0, steps=12)
    r = run_sphere(comm, case, show_progress=False)
    assert r["status"] == "complete"
    (jump,) = r["events"]
    volumes = np.linspace(V0, 20 * V0, 40001)
    m_exact = (thick_sphere_pressure(volumes, 1.0, 1.1, 1.0) + 0.101325) * (volumes + 50 * V0)
    i_fold = int(np.argmax(np.diff(m_exact) < 0))
    m_fold = m_exact[i_fold]
    assert jump["gas_amount"] == pytest.approx(m_fold, rel=2e-3)
    assert jump["from_volume"] == pytest.approx(volumes[i_fold], rel=0.05)
    m_from = (jump["from_pressure"] + 0.101325) * (jump["from_volume"] + 50 * V0)
    m_to = (jump["to_pressure"] + 0.101325) * (jump["to_volume"] + 50 * V0)
    # Same gas before and after the jump (solver tolerance), landing where the exact path has it.
    assert m_to == pytest.approx(jump["gas_amount"], rel=1e-9)
    assert m_from == pytest.approx(jump["gas_amount"], rel=1e-3)
    i_min = i_fold + int(np.argmin(m_exact[i_fold:]))  # past the unstable stretch of m(V)
    far = i_min + int(np.argmax(m_exact[i_min:] >= jump["gas_amount"]))
    assert jump["to_volume"] == pytest.approx(volumes[far], rel=5e-3)
    # Before the jump the gas path is on the exact curve.
    before = np.array(r["volume"]) <= jump["from_volume"]
    assert np.max(np.abs(np.array(r["relative_error"])[before])) < 5e-3


@pytest.mark.parametrize("control", ["volume", "gas"])
@pytest.mark.parametrize("kind", ["displacement", "mixed"])
def test_bordered_jacobian_matches_finite_differences(comm, kind, control):
    # J d = (F(x + e d) - F(x - e d)) / 2e for a random d with zero Dirichlet entries, at an
    # inflated state with p != 0 (checks K, the load stiffness -p V'' and the border).
    case = SphereCase(size=0.4, formulation=kind, kappa_over_mu=50.0)
    problem, _ = build_problem(comm, case)
    problem.control.target = 1.5 * V0
    assert problem.solve().converged
    if control == "gas":  # gas row: [m / (V + V_dead)^2 k V'^T, 1], off equilibrium by 1 %
        gas = GasControl(target=0.0, dead_volume=5 * V0)
        gas.target = 1.01 * gas.value_at(problem.cavity_volume(), problem.cavity_pressure())
        problem.control = gas
    system = problem.system
    x0 = problem.get_state()
    rng = np.random.default_rng(comm.rank)
    d = rng.standard_normal(x0.shape)
    d[system.bc_owned] = 0.0
    eps = 1e-6 * np.max(np.abs(x0[: system.n_owned]))
    dvec, jd, fp, fm = (system.x.duplicate() for _ in range(4))
    dvec.setArray(d)
    system.x.setArray(x0)
    system._jacobian_callback(None, system.x, system.A, system.A)
    system.A.mult(dvec, jd)
    for sign, out in ((1, fp), (-1, fm)):
        system.x.setArray(x0 + sign * eps * d)
        system._residual_callback(None, system.x, out)
    fd = (fp - fm) / (2 * eps)
    assert (jd - fd).norm() <= 1e-5 * jd.norm()
    problem.set_state(x0)


def test_bad_input_is_named(comm):
    with pytest.raises(SettingsError, match="sphere.size"):
        SphereCase(size=-0.1)
    with pytest.raises(SettingsError, match="sphere.outer_radius"):
        SphereCase(outer_radius=0.5)
    with pytest.raises(SettingsError, match="formulation.kind"):
        Formulation(kind="hybrid")
    with pytest.raises(SettingsError, match="formulation.degree"):
        Formulation(kind="mixed", degree=1)


def test_volume_target_unreachable_stops_cleanly(comm):
    # Volume control has no limit point here; an impossible Newton budget must give a clean
    # stop with a message (not a NaN or a traceback).
    problem, _ = build_problem(comm, SphereCase(size=0.4), snes_options={"snes_max_it": 1})
    path = PathFollower(problem, show_progress=False).follow([2.0 * V0])
    assert path.status == "stopped"
    assert "volume control cannot continue" in path.message
    assert np.isfinite(problem.cavity_pressure())
    assert isinstance(problem.system.snes, PETSc.SNES)
    assert isinstance(problem.control, VolumeControl)


def test_a_step_is_easy_by_fresh_jacobians_under_reuse_and_by_iterations_without():
    # With Jacobian reuse a chord iteration costs ~1/15 of a Newton one: a 6-iteration solve
    # with 2 fresh Jacobians is easy (the step grows), one with 3 is not; without reuse the
    # iteration count decides.
    reuse, plain = SimpleNamespace(reuse_ratio=0.5), SimpleNamespace(reuse_ratio=0.0)
    chord = SolveResult(True, "CONVERGED_FNORM_RELATIVE", 6, 1e-12, {"jacobians": 2})
    costly = SolveResult(True, "CONVERGED_FNORM_RELATIVE", 6, 1e-12, {"jacobians": 3})
    assert is_easy(reuse, chord, easy_iterations=4, easy_jacobians=2)
    assert not is_easy(reuse, costly, easy_iterations=4, easy_jacobians=2)
    assert not is_easy(plain, chord, easy_iterations=4, easy_jacobians=2)
    assert is_easy(plain, SolveResult(True, "", 4, 0.0), easy_iterations=4, easy_jacobians=2)


def test_fail_fast_stops_a_creeping_newton_at_twice_the_budget():
    # Each iteration with a fresh Jacobian halves the residual (the chord rule would rebuild
    # every time): past the budget (5) it goes on while it contracts, at twice the budget it
    # stops (measured on the default cycle: two such steps ran to snes_max_it = 60 and failed
    # anyway; their states took 40 and 33 LUs, with the cap 14 and 11).
    from petsc4py import PETSc

    reasons = run_convergence_test([0.5**its * 1e-3 for its in range(12)], all_fresh=True)
    iterating = PETSc.SNES.ConvergedReason.ITERATING
    assert reasons[:10] == [iterating] * 10  # the test of iteration k sees k Jacobians
    assert reasons[10] == PETSc.SNES.ConvergedReason.DIVERGED_MAX_IT


def run_convergence_test(
    norms: list[float], max_jacobians: int = 5, divtol: float = 1e4, all_fresh: bool = False
):
    """The solver's convergence test on a residual history (full steps, Jacobian reuse 0.5).

    Returns the reason after each norm (the test is not called past a stop). The Jacobian of
    an iteration is fresh where the chord rule says so (the residual did not halve), as the
    Jacobian callback decides, or always.
    """
    from petsc4py import PETSc

    from workbench.bordered import BorderedSystem

    system = SimpleNamespace(
        _norms=[], _steps=[], _fresh=[], max_jacobians=max_jacobians, reuse_ratio=0.5
    )
    system._keep_jacobian = lambda: BorderedSystem._keep_jacobian(system)
    snes = SimpleNamespace(
        getTolerances=lambda: (1e-10, 1e-12, 0.0, 60), getDivergenceTolerance=lambda: divtol
    )
    reasons = []
    for its, norm in enumerate(norms):
        reason = BorderedSystem._convergence_test(system, snes, its, (0.0, 0.0, norm))
        reasons.append(reason)
        if reason != PETSc.SNES.ConvergedReason.ITERATING:
            break
        system._fresh.append(all_fresh or not system._keep_jacobian())  # this iteration's
    return reasons


def test_a_residual_past_the_divergence_tolerance_stops_newton():
    # As SNES's own test does (snes_divtol, 1e4): measured on the reference cycle, a retried
    # solve went from 1.3 to 2.5e4 in two iterations, then on to 1e11.
    from petsc4py import PETSc

    reasons = run_convergence_test([1.3, 0.29, 2.5e4, 2.3e6])
    assert reasons == [PETSc.SNES.ConvergedReason.ITERATING] * 2 + [
        PETSc.SNES.ConvergedReason.DIVERGED_DTOL
    ]
    reasons = run_convergence_test([1.3, 0.29, 2.5e4, 2.3e6], divtol=-1.0)  # unlimited
    assert reasons[2] == PETSc.SNES.ConvergedReason.ITERATING


@pytest.mark.mpi
def test_anderson_mixing_of_chord_iterations_saves_jacobians_and_reaches_the_same_state(comm):
    # One step of the sphere (mixed P2-P1, kappa/mu = 1000) from rest, volume control,
    # Jacobian reuse 0.5 and at most 5 fresh Jacobians, as the actuator's scene solves. The
    # chord iterations mixed over 3 iterates (Anderson) reach the same state (the pressure to
    # 1e-9, measured 3e-12) with fewer fresh Jacobians or iterations: to 3 V0 5 -> 3 fresh
    # Jacobians (10 -> 11 iterations), to 1.3 V0 9 -> 7 iterations (2 fresh Jacobians each;
    # measured on 1 rank). Also under mpirun -n 2.
    counts = {}
    for target in (1.3, 3.0):
        for depth in (0, 3):
            problem, _ = build_problem(comm, SphereCase(size=0.4, formulation="mixed"))
            problem.system.enable_jacobian_reuse(0.5, 5, anderson_depth=depth)
            problem.control = VolumeControl(target=target * V0)
            result = problem.solve()
            assert result.converged
            assert problem.cavity_volume() == pytest.approx(target * V0, rel=1e-9)
            counts[target, depth] = (
                result.extra["jacobians"],
                result.iterations,
                problem.cavity_pressure(),
            )
        (plain_lu, plain_its, plain_p), (mixed_lu, mixed_its, mixed_p) = (
            counts[target, 0],
            counts[target, 3],
        )
        assert mixed_p == pytest.approx(plain_p, rel=1e-9)
        assert mixed_lu <= plain_lu and mixed_its <= plain_its + 1
    assert counts[3.0, 3][0] <= counts[3.0, 0][0] - 2
    assert counts[1.3, 3][1] <= counts[1.3, 0][1] - 2


def test_a_failed_factorisation_is_named_and_the_solver_recovers(comm):
    # MUMPS refusing the factorisation (ICNTL(23) = 1 MB of working memory: INFOG(1) = -19)
    # fails the solve with PETSc's and MUMPS' reason, after two retries with a fresh analysis;
    # once the limit is lifted the same system converges (the failed factor is not kept).
    problem, _ = build_problem(comm, SphereCase(size=0.4))
    system = problem.system
    options = PETSc.Options()
    prefix = system.snes.getOptionsPrefix()
    options[f"{prefix}mat_mumps_icntl_23"] = 1
    system.snes.getKSP().reset()  # the factor reads its options at the next set-up
    problem.control = VolumeControl(target=1.1 * V0)
    result = problem.solve()
    assert not result.converged and result.reason == "DIVERGED_LINEAR_SOLVE"
    assert "INFOG(1) = -19" in result.extra["factor_failure"]
    del options[f"{prefix}mat_mumps_icntl_23"]
    system.snes.getKSP().reset()
    result = problem.solve()
    assert result.converged and result.extra["factor_failure"] is None
    assert problem.cavity_volume() == pytest.approx(1.1 * V0, rel=1e-9)
    # A workspace error (INFOG(1) = -9, measured on the mirrored full model of the concentric
    # t = 0.4 dome near a fold, INFOG(2) = 98.9M entries missing) raises ICNTL(14) 4x, and
    # the next factorisation uses it.
    assert "ICNTL(14) raised to 800 %" in system._recover_factorisation(-9)
    assert "3200 %" in system._recover_factorisation(-9)
    assert system._recover_factorisation(-10) == "new analysis"
    problem.control = VolumeControl(target=1.2 * V0)
    assert problem.solve().converged
    assert system.snes.getKSP().getPC().getFactorMatrix().getMumpsIcntl(14) == 3200
