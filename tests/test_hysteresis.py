"""Device jumps and work from a traced path: synthetic S-curves with known answers."""

import numpy as np
import pytest

from workbench.hysteresis import device_cycle, loop_area


def s_curve(n=4001):
    # p(V) = V^3 - 3V + 3 on V in [-2, 2.2]: pressure max at V = -1 (p = 5), min at V = 1 (p = 1).
    v = np.linspace(-2.0, 2.2, n)
    return v, v**3 - 3 * v + 3


def test_loop_area_of_known_polygons():
    assert loop_area([0, 2, 2, 0], [0, 0, 1, 1]) == pytest.approx(2.0)
    assert loop_area([0, 0, 2, 2], [0, 1, 1, 0]) == pytest.approx(-2.0)
    t = np.linspace(0, 2 * np.pi, 20001)[:-1]
    assert loop_area(3 * np.cos(t), 2 * np.sin(t)) == pytest.approx(6 * np.pi, rel=1e-7)


def test_no_jumps_no_hysteresis():
    v = np.linspace(0, 1, 101)
    cycle = device_cycle(v, 1 + v**2, "pressure")
    assert cycle.jumps == []
    assert cycle.hysteresis_ratio == pytest.approx(0.0, abs=1e-12)
    assert cycle.work_in == pytest.approx(1 + 1 / 3, rel=1e-4)


def test_pressure_control_jumps_at_pressure_extrema():
    v, p = s_curve()
    cycle = device_cycle(v, p, "pressure")
    up, down = cycle.main_jump("loading"), cycle.main_jump("unloading")
    assert cycle.snap_through_pressure == pytest.approx(5.0, abs=1e-5)
    assert cycle.snap_back_pressure == pytest.approx(1.0, abs=1e-5)
    # Landing points: V^3 - 3V + 3 = 5 -> V = 2; = 1 -> V = -2.
    assert up.from_volume == pytest.approx(-1.0, abs=2e-3)
    assert up.to_volume == pytest.approx(2.0, abs=1e-5)
    assert down.to_volume == pytest.approx(-2.0, abs=1e-5)
    assert up.to_pressure == pytest.approx(up.from_pressure)
    assert down.to_pressure == pytest.approx(down.from_pressure)
    assert down.to_pressure == pytest.approx(1.0, abs=1e-5)
    # W_in - W_out = loop area between the two horizontal jumps:
    # \int_{-1}^{2} (5 - p) dV + \int_{-2}^{1} (p - 1) dV = 27/4 + 27/4.
    assert cycle.work_in - cycle.work_out == pytest.approx(13.5, rel=1e-5)
    assert 0 < cycle.hysteresis_ratio < 1


def test_volume_control_has_no_jump_on_a_curve_without_volume_folds():
    v, p = s_curve()
    cycle = device_cycle(v, p, "volume")
    assert cycle.jumps == []
    assert cycle.hysteresis_ratio == pytest.approx(0.0, abs=1e-9)


def test_volume_control_jumps_at_volume_limit_points():
    # A path that folds back in V: V = q^3 - 3q, p = 3 - q for q from -2.2 to 2.2. V has a
    # maximum 2 at q = -1 (p = 4) and a minimum -2 at q = 1 (p = 2); jumps at constant V land at
    # q = 2 (p = 1) and q = -2 (p = 5).
    q = np.linspace(-2.2, 2.2, 4001)
    v, p = q**3 - 3 * q, 3.0 - q
    cycle = device_cycle(v, p, "volume")
    up, down = cycle.main_jump("loading"), cycle.main_jump("unloading")
    assert up.from_volume == pytest.approx(2.0, abs=1e-5)
    assert up.from_pressure == pytest.approx(4.0, abs=2e-3)
    assert up.to_pressure == pytest.approx(1.0, abs=1e-4)
    assert down.from_pressure == pytest.approx(2.0, abs=2e-3)
    assert down.to_pressure == pytest.approx(5.0, abs=1e-4)
    # Loop area: the region between the branches cut by the vertical jumps (27/4 + 27/4).
    assert cycle.work_in - cycle.work_out == pytest.approx(13.5, rel=1e-4)


def test_gas_control_interpolates_between_volume_and_pressure_control():
    v, p = s_curve()
    v = v + 3.0  # positive volumes
    small = device_cycle(v, p, "gas", dead_volume=1e-6, p_atm=1e3)
    large = device_cycle(v, p, "gas", dead_volume=1e6, p_atm=0.0)
    # Stiff gas (tiny dead volume, high p_atm) behaves like volume control (no fold), a huge dead
    # volume like pressure control.
    assert small.jumps == []
    assert large.snap_through_pressure == pytest.approx(5.0, abs=1e-3)
    assert large.snap_back_pressure == pytest.approx(1.0, abs=1e-3)
    # Along a gas jump the gas amount is the same at both ends.
    up = large.main_jump("loading")
    m0 = up.from_pressure * (up.from_volume + 1e6)
    m1 = up.to_pressure * (up.to_volume + 1e6)
    assert m1 == pytest.approx(m0, rel=1e-9)


def test_each_jump_releases_the_lobe_between_the_path_and_the_jump():
    # E = W_jump - int p dV along the path from the jump's start to its landing: the lobe
    # between the path and the jump, 27/4 for every jump of the S-curve under pressure control
    # (int_{-1}^{2} (5 - p) dV) and of the folded curve under volume control (int (p - 1) dq
    # terms of the same cubic). Gas control with a huge dead volume is pressure control; its
    # unloading work is the pressure device's too (it used the unloading walk's control, -m,
    # as the gas amount until session 21: W_out 0.447 against 6.446). Tolerance 1e-4 relative:
    # the trapezoidal rule on 4001 points (measured 3e-7).
    v, p = s_curve()
    q = np.linspace(-2.2, 2.2, 4001)
    pressure = device_cycle(v, p, "pressure")
    gas = device_cycle(v + 3.0, p, "gas", dead_volume=1e6, p_atm=0.0)
    volume = device_cycle(q**3 - 3 * q, 3.0 - q, "volume")
    for cycle in (pressure, gas, volume):
        assert len(cycle.jumps) == 2
        for jump in cycle.jumps:
            assert jump.energy_released == pytest.approx(6.75, rel=1e-4)
    assert gas.work_in == pytest.approx(pressure.work_in, rel=1e-4)
    assert gas.work_out == pytest.approx(pressure.work_out, rel=1e-4)
    # The loop is the energy the jumps release (dU = p dV along the path).
    for cycle in (pressure, volume):
        released = sum(j.energy_released for j in cycle.jumps)
        assert cycle.work_in - cycle.work_out == pytest.approx(released, rel=1e-4)


def test_the_main_jump_is_the_one_that_releases_the_most_energy():
    # Volume control on two folds in a row: the folded cubic (V = q^3 - 3q, p = 3 - q, a
    # pressure drop of 3 across its jump, E = 27/4), then the same fold shrunk 100x in V and
    # stretched 3x in p (a drop of 9, E = 27/4 x 0.03). The snap-through pressure is the
    # first's (p = 4 where it starts, V = 2), not that of the larger pressure change.
    q = np.linspace(-2.2, 2.2, 4001)
    v1, p1 = q**3 - 3 * q, 3.0 - q
    v2 = v1[-1] + 1.0 + 0.01 * (v1 - v1[0])
    p2 = p1[-1] + 3.0 * (p1 - p1[0])
    link = np.linspace(0.0, 1.0, 101)[1:-1]  # a straight stable stretch between them
    v = np.concatenate([v1, v1[-1] + link, v2])
    p = np.concatenate([p1, np.full_like(link, p1[-1]), p2])
    cycle = device_cycle(v, p, "volume")
    loading = [j for j in cycle.jumps if j.phase == "loading"]
    assert len(loading) == 2
    big, small = loading
    assert big.to_pressure - big.from_pressure == pytest.approx(-3.0, abs=1e-3)
    assert small.to_pressure - small.from_pressure == pytest.approx(-9.0, abs=1e-3)
    assert big.energy_released == pytest.approx(6.75, rel=1e-4)
    assert small.energy_released == pytest.approx(6.75 * 0.03, rel=1e-3)
    assert cycle.main_jump("loading") is big
    assert cycle.snap_through_pressure == pytest.approx(4.0, abs=2e-3)


def test_walk_positions_reproduce_the_device_paths():
    from workbench.hysteresis import along_path

    v, p = s_curve()
    cycle = device_cycle(v, p, "pressure")
    np.testing.assert_allclose(along_path(v, cycle.loading_positions), cycle.loading_volume)
    np.testing.assert_allclose(along_path(v, cycle.unloading_positions), cycle.unloading_volume)
    up = cycle.main_jump("loading")
    assert along_path(v, [up.landing_position])[0] == pytest.approx(up.to_volume)


def test_the_kick_at_a_limit_point_is_the_last_secant_scaled_to_fold_kick():
    # The runner's kick at a limit point (DeviceCycleRunner._secant_kick) on a stub problem:
    # the last secant's field part (the multiplier, entry n_owned, dropped), scaled so that its
    # largest displacement is snap.fold_kick (not snap.perturbation, the bifurcation's kick).
    from types import SimpleNamespace

    from workbench.device_cycle import CycleSettings, DeviceCycleRunner
    from workbench.relaxation import RelaxationSettings

    n = 4  # field entries; the last entry of a state is the multiplier
    problem = SimpleNamespace(
        system=SimpleNamespace(n_owned=n),
        max_displacement_change=lambda a, b: float(np.max(np.abs(a[:n] - b[:n]))),
    )
    runner = DeviceCycleRunner.__new__(DeviceCycleRunner)
    runner.problem = problem
    runner.settings = CycleSettings(relaxation=RelaxationSettings(fold_kick=0.1, perturbation=0.02))
    x_before = np.array([0.0, 1.0, 2.0, 3.0, 5.0])
    x_fold = np.array([0.4, 1.0, 1.8, 3.1, 7.0])
    kick = runner._secant_kick(x_fold, x_before)
    assert kick.shape == (n,)
    assert np.allclose(kick, (x_fold - x_before)[:n] * (0.1 / 0.4), rtol=1e-14)
    assert runner._secant_kick(x_fold, x_fold) is None
